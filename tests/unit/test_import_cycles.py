"""scripts/import_cycles.py: no import circle among the project's modules, and a circle it is shown fails."""

import subprocess
import sys

from conftest import REPO

CHECK = REPO / "scripts" / "import_cycles.py"


def run(*roots, cwd=REPO):
    return subprocess.run([sys.executable, str(CHECK), *map(str, roots)], cwd=cwd, capture_output=True, text=True)


def test_the_project_has_no_import_cycle():
    done = run()
    assert done.returncode == 0, done.stderr
    assert "no cycle" in done.stdout


def test_a_cycle_through_a_lazy_import_fails_and_is_named(tmp_path):
    pkg = tmp_path / "root" / "pkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "cli.py").write_text("def main():\n    from pkg import verbs\n")  # lazy: still a circle
    (pkg / "verbs.py").write_text("from pkg.helpers import wait\n")
    (pkg / "helpers.py").write_text("from .cli import main\n")  # relative
    (pkg / "leaf.py").write_text("import pkg.helpers\n")  # outside the circle
    done = run(tmp_path / "root")
    assert done.returncode == 1
    cycle = done.stderr.split("import cycle: ")[1].split("  (")[0].split(" -> ")
    assert cycle[0] == cycle[-1] and set(cycle) == {"pkg.cli", "pkg.verbs", "pkg.helpers"}, done.stderr
    # each imports the next
    imports = {"pkg.cli": "pkg.verbs", "pkg.verbs": "pkg.helpers", "pkg.helpers": "pkg.cli"}
    assert all(imports[a] == b for a, b in zip(cycle, cycle[1:])), cycle

    (pkg / "helpers.py").write_text("def wait():\n    pass\n")  # the helpers' own module: no circle left
    done = run(tmp_path / "root")
    assert done.returncode == 0, done.stderr


def test_a_missing_root_is_named(tmp_path):
    done = run(tmp_path / "nowhere")
    assert done.returncode == 2 and "nowhere" in done.stderr
