"""Fail if this project's own modules import each other in a circle (`make lint` runs it).

    python scripts/import_cycles.py [ROOT ...]   (default: src/oil_nodes src/oil_msgs scripts)

Every import statement counts, at module level or inside a function: a lazy
import only hides a circle until the function runs. Each ROOT is a folder on
the import path (src/oil_nodes holds the package oil_nodes, scripts/ the
ros2_shim package); imports of anything outside them are ignored. Why by hand:
ruff has no cycle rule, and the tools that have one (import-linter, pydeps)
would be a dependency for some 60 lines of the standard library's ast and
graphlib.
"""

from __future__ import annotations

import ast
import sys
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

DEFAULT_ROOTS = ("src/oil_nodes", "src/oil_msgs", "scripts")


def modules_under(roots: list[Path]) -> dict[str, Path]:
    """{dotted module name: its file} for every .py file under the roots."""
    found = {}
    for root in roots:
        for path in sorted(root.rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            if parts:
                found[".".join(parts)] = path
    return found


def imported_names(module: str, path: Path) -> set[str]:
    """The dotted names an import statement of the module names (``from a import b``: a.b and a)."""
    names = set()
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the module's package, up level - 1
                base = package[: len(package) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            names.add(prefix)
            names.update(f"{prefix}.{alias.name}" for alias in node.names)
    return names


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """{module: the project's modules it imports}; a name resolves to its longest prefix that is a module."""

    def resolve(name: str) -> str | None:
        parts = name.split(".")
        for k in range(len(parts), 0, -1):
            if ".".join(parts[:k]) in modules:
                return ".".join(parts[:k])
        return None

    graph = {}
    for module, path in modules.items():
        targets = {resolve(name) for name in imported_names(module, path)}
        graph[module] = {t for t in targets if t is not None and t != module}
    return graph


def main(argv: list[str] | None = None) -> int:
    roots = [Path(r) for r in (argv if argv else DEFAULT_ROOTS)]
    missing = [str(r) for r in roots if not r.is_dir()]
    if missing:
        print(f"import_cycles: no such folder: {', '.join(missing)}", file=sys.stderr)
        return 2
    modules = modules_under(roots)
    graph = import_graph(modules)
    try:
        TopologicalSorter(graph).prepare()
    except CycleError as exc:
        cycle = exc.args[1][::-1]  # graphlib lists each node before those that import it
        print("import cycle: " + " -> ".join(cycle) + "  (each imports the next)", file=sys.stderr)
        return 1
    edges = sum(len(t) for t in graph.values())
    print(f"import_cycles: {len(modules)} modules, {edges} imports among them, no cycle")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
