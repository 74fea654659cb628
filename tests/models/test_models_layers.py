"""models/ is the innermost room: its import graph is acyclic and reaches nothing of the project outside
edgerecon.models, nor anything but the standard library, numpy, scipy and gekko (issue 13).

Every Import/ImportFrom node is read (module level, function level and under TYPE_CHECKING alike), so a
cycle cannot hide behind a function-local import."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

MODELS = Path(__file__).resolve().parents[2] / "models"
PACKAGE = "edgerecon.models"
ALLOWED_EXTERNAL = {"numpy", "scipy", "gekko"}


def _package_of(path: Path) -> str:
    """The package `path` sits in: PACKAGE for models/x.py, PACKAGE.simulation for models/simulation/x.py."""
    rel = path.parent.relative_to(MODELS) if path.parent.is_relative_to(MODELS) else Path()
    return ".".join([PACKAGE, *rel.parts])


def _module_of(path: Path) -> str:
    mod = path.relative_to(MODELS).with_suffix("").parts
    return ".".join([PACKAGE, *(mod[:-1] if mod[-1] == "__init__" else mod)])


def _imports(path: Path) -> set[str]:
    """Absolute module names imported anywhere in `path` (relative imports resolved against its package)."""
    package = _package_of(path)
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # `from . import x` / `from .pkg import sub` may name a submodule: keep both readings
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
    return out


def _graph() -> dict[str, set[str]]:
    # sub-packages included (simulation/); a sub-package's __init__ is a node too, since it re-exports
    files = {_module_of(p): p for p in MODELS.rglob("*.py") if p.parent != MODELS or p.stem != "__init__"}
    return {m: {i for i in _imports(p) if i in files} for m, p in files.items()}


def _outside(path: Path) -> set[str]:
    bad = set()
    for name in _imports(path):
        top = name.split(".")[0]
        if name == PACKAGE or name.startswith(PACKAGE + "."):
            continue
        if top in ALLOWED_EXTERNAL or top in sys.stdlib_module_names or top == "__future__":
            continue
        bad.add(name)
    return bad


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle as a path of module names, or None (depth-first search with colours)."""
    colour = dict.fromkeys(graph, 0)
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        colour[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if colour[n] == 1:
                return [*stack[stack.index(n) :], n]
            if colour[n] == 0 and (found := visit(n)):
                return found
        stack.pop()
        colour[m] = 2
        return None

    for m in sorted(graph):
        if colour[m] == 0 and (found := visit(m)):
            return found
    return None


def test_the_scan_sees_function_level_and_relative_imports(tmp_path: Path):
    src = tmp_path / "x.py"
    src.write_text("from . import a\nfrom .b import c\ndef f():\n    from ..tasks import e\n    import os\n")
    want = {"edgerecon.models.a", "edgerecon.models.b", "edgerecon.tasks", "edgerecon.tasks.e", "os"}
    assert want <= _imports(src)
    assert _cycle({"a": {"b"}, "b": {"a"}}) == ["a", "b", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_models_import_graph_is_acyclic():
    graph = _graph()
    assert len(graph) >= 10, f"scanned only {sorted(graph)} under {MODELS}"
    assert _cycle(graph) is None, f"import cycle in models/: {' -> '.join(_cycle(graph) or [])}"


def test_models_import_nothing_but_stdlib_numpy_scipy_gekko():
    bad = {str(p.relative_to(MODELS)): sorted(_outside(p)) for p in MODELS.rglob("*.py") if _outside(p)}
    assert not bad, f"models/ imports outside edgerecon.models and {sorted(ALLOWED_EXTERNAL)} + stdlib: {bad}"
