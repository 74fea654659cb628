"""A session's targets A and V have their defaults in one place (``models/defaults.py``): no other module
of the product writes a number as the default of a parameter or field named A or V, and the places that
offer them (the controller's configuration, the session flow, the command line) show that one value."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ROOMS = ("models", "cluster", "tasks", "flows")
NAMES = {"A", "V"}
# P4's V scales an objective with no queue term (its argmin does not depend on it): not the session's V
ALLOWED = {("models/problem.py", "V")}


def _number(node: ast.expr | None) -> bool:
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        node = node.operand
    return isinstance(node, ast.Constant) and isinstance(node.value, int | float)


def _numeric_defaults(tree: ast.AST):
    """(name, line) of every parameter or class field named A or V whose default is a number."""
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            a = node.args
            pos = [*a.posonlyargs, *a.args]
            pairs = list(zip(pos[len(pos) - len(a.defaults) :], a.defaults, strict=True))
            pairs += [(k, d) for k, d in zip(a.kwonlyargs, a.kw_defaults, strict=True) if d is not None]
            yield from ((arg.arg, arg.lineno) for arg, d in pairs if arg.arg in NAMES and _number(d))
        elif isinstance(node, ast.ClassDef):
            for st in node.body:
                if (
                    isinstance(st, ast.AnnAssign)
                    and isinstance(st.target, ast.Name)
                    and st.target.id in NAMES
                    and _number(st.value)
                ):
                    yield st.target.id, st.lineno


def test_no_module_but_the_defaults_writes_a_or_v_as_a_number():
    found = []
    for room in ROOMS:
        for path in sorted((ROOT / room).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel == "models/defaults.py":
                continue
            for name, line in _numeric_defaults(ast.parse(path.read_text())):
                if (rel, name) not in ALLOWED:
                    found.append(f"{rel}:{line}: {name}")
    assert not found, found


def test_the_check_sees_a_numeric_default():
    tree = ast.parse("def f(x, A=0.9, *, V: float = 2):\n    pass\nclass C:\n    A: float = 0.8\n")
    assert sorted(_numeric_defaults(tree)) == [("A", 1), ("A", 4), ("V", 1)]


def test_the_offered_defaults_are_the_one_value():
    from edgerecon.flows.cli import control, run
    from edgerecon.flows.session_flow import session_flow
    from edgerecon.models.controller import ControllerConfig
    from edgerecon.models.defaults import DEFAULT_A, DEFAULT_V

    assert (ControllerConfig().A, ControllerConfig().V) == (DEFAULT_A, DEFAULT_V)
    params = inspect.signature(session_flow.fn).parameters
    assert (params["A"].default, params["V"].default) == (DEFAULT_A, DEFAULT_V)
    for fn in (run.run, run.demo, control.replay):
        p = inspect.signature(fn).parameters
        assert (p["A"].default, p["V"].default) == (DEFAULT_A, DEFAULT_V), fn.__name__
