"""The import graph inside `tasks/` has no cycle, and `tasks/` never imports the rooms above it.

Every import counts: module level and function level, relative or absolute, inside `if TYPE_CHECKING:` too,
since a cycle hidden behind a function-local or typing-only import is still one idea split across two
modules that each need the other.
"""

from __future__ import annotations

import ast
from pathlib import Path

TASKS = Path(__file__).resolve().parents[2] / "tasks"
PACKAGE = "edgerecon.tasks"
UPPER_ROOMS = ("edgerecon.flows", "edgerecon.cluster")


def _module(path: Path) -> str:
    """The dotted name of a file of `tasks/` below the room: `recon/holdout.py` -> `recon.holdout`, a
    sub-package's `__init__.py` -> the sub-package."""
    parts = list(path.relative_to(TASKS).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imported(node: ast.Import | ast.ImportFrom, path: Path) -> list[str]:
    """The dotted names an import statement in the file `path` of `tasks/` refers to (relative ones
    resolved against the file's package)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if node.level:
        package = [*PACKAGE.split("."), *path.relative_to(TASKS).parent.parts]
        base = package[: len(package) - (node.level - 1)]
        target = ".".join([*base, node.module] if node.module else base)
    else:
        target = node.module or ""
    # `from . import holdout` names a module; `from .session import Task` names one through its module.
    return [target, *(f"{target}.{alias.name}" for alias in node.names)]


def import_graph() -> tuple[dict[str, set[str]], list[tuple[str, str]]]:
    """(module -> the `tasks` modules it imports, [(module, name)] of imports from the upper rooms); modules
    by their dotted names below `tasks` (`recon.holdout`), sub-packages' files included."""
    files = sorted(TASKS.rglob("*.py"))
    modules = {_module(p) for p in files}
    graph: dict[str, set[str]] = {}
    upward: list[tuple[str, str]] = []
    prefix = PACKAGE + "."
    for path in files:
        me = _module(path)
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if not isinstance(node, ast.Import | ast.ImportFrom):
                continue
            for name in _imported(node, path):
                if name.startswith(UPPER_ROOMS):
                    upward.append((me, name))
                if not name.startswith(prefix):
                    continue
                parts = name[len(prefix) :].split(".")
                # the longest module the dotted name starts with (a name inside it, or the module itself)
                hit = next(
                    (".".join(parts[:k]) for k in range(len(parts), 0, -1) if ".".join(parts[:k]) in modules),
                    None,
                )
                if hit is not None:
                    deps.add(hit)
        deps.discard(me)
        if "." in me:  # a module's own sub-package (its __init__) is not an edge of the graph
            deps.discard(me.rsplit(".", 1)[0])
        graph[me] = deps
    return graph, upward


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of `graph` as [a, b, ..., a], or None when it is acyclic (depth-first, three colours)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start)):
            return found
    return None


def test_the_scan_sees_function_level_and_type_checking_imports():
    graph, _ = import_graph()
    # Function-local imports (`quality` imports `reconstruct` inside `make_gold`), TYPE_CHECKING ones
    # (`quality`'s `ReconConfig`) and module imports (`reconstruct`'s `holdout`) all show as edges, and
    # the scan reaches into the sub-packages.
    assert "recon.reconstruct" in graph["quality"]
    assert "recon.config" in graph["quality"]
    assert "recon.holdout" in graph["recon.reconstruct"]
    assert {"capture.session", "recon.background", "render.session", "measure.profile"} <= set(graph)


def test_find_cycle_reports_the_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_tasks_import_graph_is_acyclic():
    graph, _ = import_graph()
    cycle = find_cycle(graph)
    assert cycle is None, f"import cycle in tasks/: {' -> '.join(cycle or [])}"


def test_tasks_import_nothing_from_flows_or_cluster():
    _, upward = import_graph()
    assert upward == [], f"tasks/ imports the rooms above it: {upward}"
