"""A full disk and an output that cannot be written: ingest, record, the
trainer and the benchmarks' result writer fail with one clear error naming the
path, and leave nothing half-written (nothing under the final name, no
temporary beside it; record keeps what it had flushed in its hidden partial
folder, which ingest --recover reads).

Four ways to fail a write, each a real one in a real subprocess:
  * ``fsize``: RLIMIT_FSIZE (SIGXFSZ ignored, so write() returns EFBIG);
  * ``full``: a tmpfs of a few KiB mounted on the output folder (ENOSPC);
  * ``readonly``: a read-only tmpfs there (EROFS; tests run as root, where
    chmod stops nothing);
  * ``file``: the output's folder is a file (ENOTDIR).
The mounts are made in a mount namespace of the command's own (``unshare -m``),
so they vanish with it; what the output folder held is listed from inside
before it exits."""

import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rosutil import ros_node, spin_until
from std_msgs.msg import String

from conftest import CONFIG, REPO
from oil_nodes import procs
from oil_nodes.ingest import ingest

MODES = ["fsize", "full", "readonly", "file"]
WHY = {"fsize": "file size limit", "full": "no space left", "readonly": "read-only file system",
       "file": "is a file, not a folder"}
BAG = REPO / "bags" / "reacher_mixed_mcap"


def limited(mode: str, folder: Path, cmd: list, size: int = 16384, **popen) -> tuple[subprocess.Popen, Path]:
    """Start ``cmd`` so that writes into ``folder`` fail as ``mode`` says; returns the process, and the
    file that will list what ``folder`` held at its end (one name a line)."""
    listing = folder.with_name(folder.name + ".listing")
    cmd = [str(c) for c in cmd]
    preexec = None
    if mode == "fsize":
        folder.mkdir(parents=True, exist_ok=True)

        def preexec():
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))
    elif mode == "file":
        folder.write_text("a file where the output folder should be\n")
    else:
        folder.mkdir(parents=True, exist_ok=True)
        opts = f"size={size}" + (",ro" if mode == "readonly" else "")
        script = f'mount -t tmpfs -o {opts} oil-test "$0" || exit 99; "$@"; rc=$?; ls -A "$0" > "$0.listing"; exit $rc'
        cmd = ["unshare", "-m", "sh", "-c", script, str(folder)] + cmd
    return subprocess.Popen(cmd, preexec_fn=preexec, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            **popen), listing


def left_in(mode: str, folder: Path, listing: Path) -> list[str]:
    if mode in ("full", "readonly"):
        assert listing.is_file(), "the mount namespace did not run (unshare -m and mount need root here)"
        return listing.read_text().split()
    return sorted(os.listdir(folder)) if folder.is_dir() else []


def finish(proc: subprocess.Popen, timeout_s: float = 120) -> str:
    out, _ = proc.communicate(timeout=timeout_s)
    assert proc.returncode != 99, "could not mount a tmpfs here"
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("ds") / "reacher_mixed.oilds"
    ingest([BAG], CONFIG / "reacher.yaml", path)
    return path


@pytest.mark.parametrize("mode", MODES)
def test_ingest(tmp_path, mode):
    folder = tmp_path / "out"
    out = folder / "r.oilds"
    proc, listing = limited(mode, folder, [procs.executable_path("ingest"), BAG, "--task", "reacher", "-o", out])
    log = finish(proc)
    assert proc.returncode == 1, log
    assert f"error: dataset {out}: cannot write it" in log and WHY[mode] in log.lower(), log
    assert "Traceback" not in log
    assert left_in(mode, folder, listing) == []


def test_trainer(tmp_path, dataset):
    """Every mode at once (the trainer takes seconds to start; they run side by side)."""
    runs = {}
    for mode in MODES:
        folder = tmp_path / mode / "out"
        folder.parent.mkdir()
        out = folder / "bc.safetensors"
        params = {"dataset": dataset, "algorithm": "bc", "output": out, "config.steps": 60, "checkpoint_every": 20,
                  "config.hidden": [256, 256]}
        cmd = [procs.executable_path("trainer"), "--ros-args"]
        for key, value in params.items():
            cmd += ["-p", f"{key}:={procs.ros_value(value)}"]
        runs[mode] = (folder, *limited(mode, folder, cmd))
    for mode, (folder, proc, listing) in runs.items():
        log = finish(proc)
        assert proc.returncode == 1, (mode, log)
        # The first write is the periodic checkpoint at step 20.
        assert f"error: checkpoint {folder / 'bc.resume.safetensors'}: cannot write it" in log, (mode, log)
        assert WHY[mode] in log.lower() and "Traceback" not in log, (mode, log)
        assert left_in(mode, folder, listing) == [], mode


RESULTS = """
import sys
sys.path.insert(0, {benchmarks!r})
from pathlib import Path
from common import update_results
try:
    update_results(Path({path!r}), lambda doc: doc.update(big="x" * 100_000), {{}})
except OSError as exc:
    sys.exit(f"error: {{exc}}")
"""


@pytest.mark.parametrize("mode", ["fsize", "file"])
def test_benchmark_results(tmp_path, mode):
    folder = tmp_path / "results"
    path = folder / "bench.json"
    if mode == "fsize":
        folder.mkdir()
        path.write_text(json.dumps({"before": 1}))
    code = RESULTS.format(benchmarks=str(REPO / "benchmarks"), path=str(path))
    proc, listing = limited(mode, folder, [sys.executable, "-c", code])
    log = finish(proc)
    assert proc.returncode == 1 and f"results {path}: cannot write it" in log and WHY[mode] in log.lower(), log
    if mode == "fsize":  # the results from before are as they were; only the lock file is new
        assert json.loads(path.read_text()) == {"before": 1}
        assert left_in(mode, folder, listing) == [".bench.json.lock", "bench.json"]


@pytest.mark.parametrize("mode", ["fsize", "full"])
def test_record(tmp_path, ros_domain, mode):
    folder = tmp_path / "bags"
    bag = folder / "run"
    cmd = [procs.executable_path("record"), "--ros-args", "-p", f"output:={bag}",
           "-p", "extra_topics:=['/oil_test/big:std_msgs/msg/String']"]
    proc, listing = limited(mode, folder, cmd, size=256 * 1024)
    payload = String(data="x" * 8192)
    with ros_node("publisher", ros_domain) as (node, executor):
        pub = node.create_publisher(String, "/oil_test/big", 10)
        assert spin_until(executor, lambda: pub.get_subscription_count() > 0 or proc.poll() is not None, 30)
        deadline = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < deadline:  # until the disk fills and it stops
            pub.publish(payload)
            executor.spin_once(timeout_sec=0.002)
    log = finish(proc, 30)
    assert proc.returncode == 1, log
    assert f"error: bag {bag}: cannot write it" in log and WHY[mode] in log.lower(), log
    # No bag under its name; what was flushed before the disk filled is kept aside, for ingest --recover.
    assert f"what was recorded until then is in {folder / '.run.partial'}" in log, log
    assert left_in(mode, folder, listing) == [".run.partial"]
