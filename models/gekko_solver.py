"""P3 and P4 with GEKKO (local APOPT, integer x), as the paper solves them (Section 5.1).

Each solve builds a fresh model in a temporary folder that `m.cleanup()` removes in every case.
A solve that raises or ends with APPSTATUS != 1 comes back with success=False and the solver's message.
"""

from __future__ import annotations

import logging
import math
from typing import Any

from gekko import GEKKO

from .curves import quality_factor, quality_vs_ratio
from .problem import (
    Decision,
    P3Problem,
    P4Problem,
    batch_times,
    effective_floor,
    p3_objective,
    selected_range,
)

logger = logging.getLogger(__name__)

_APOPT = [
    "minlp_maximum_iterations 1000",
    "minlp_max_iter_with_int_sol 200",
    "minlp_gap_tol 1.0e-5",
    "minlp_integer_tol 1.0e-4",
    "nlp_maximum_iterations 300",
    "minlp_branch_method 3",
]


def _model() -> GEKKO:
    m = GEKKO(remote=False)
    m.options.SOLVER = 1  # APOPT: mixed-integer NLP
    m.options.IMODE = 3
    m.solver_options = list(_APOPT)
    return m


def _server_terms(
    m: GEKKO, p: P3Problem | P4Problem, r: Any, x0: dict[str, int] | None
) -> tuple[list[Any], Any]:
    """GEKKO variables x_k (one per server) and Z >= C_k(x_k, r); ``r`` a number or a GEKKO variable."""
    xs, Z = [], m.Var(value=1.0, lb=0.0)
    for s in p.servers:
        # P3: x_k over 0..X with Eq. 2 extrapolated beyond x_max (no server cap, see optimizer.py);
        # P4: x_k <= x_max
        ub = max(p.max_selected, 1) if isinstance(p, P3Problem) else s.x_max
        v0 = s.x_opt if x0 is None else x0.get(s.name, s.x_opt)
        v0 = min(max(int(v0), 0), ub)
        x = m.Var(value=v0, lb=0, ub=ub, integer=True)
        y = m.Var(value=1 if v0 > 0 else 0, lb=0, ub=1, integer=True)  # server in use
        h1, h2, h3 = s.h
        g1, g2, g3 = s.g
        m.Equation(x <= ub * y)
        m.Equation(x >= y)
        # P_k with its constant g3 switched by y: C_k(0, r) = 0 for an idle server, and y enters
        # linearly (a tighter relaxation for APOPT's branch and bound than y * C_k).
        m.Equation((h1 * r**2 + h2 * r + h3) / s.norm * (g1 * x**2 + g2 * x + g3 * y) <= Z)
        xs.append(x)
    return xs, Z


def _run(m: GEKKO) -> tuple[bool, str]:
    try:
        m.solve(disp=False)
    except Exception as exc:  # GEKKO raises a bare Exception("@error: Solution Not Found")
        return False, f"gekko: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}"
    if m.options.APPSTATUS != 1:
        return False, f"gekko: APPSTATUS={m.options.APPSTATUS}"
    return True, "apopt"


def _fail(msg: str, status: str = "failed") -> dict[str, Any]:
    return dict(decision=None, objective=math.inf, success=False, status=status, message=msg)


def solve_p3(p: P3Problem, start: Decision | None = None) -> dict[str, Any]:
    n_lo, n_hi = selected_range(p)
    if n_lo > n_hi:
        return _fail(f"C1 needs {n_lo}..{n_hi} selected tasks for window {p.window}: none fits", "infeasible")
    m = _model()
    try:
        (dl, dh), (rl, rh) = p.d_bounds, p.r_bounds
        d0 = 0.5 * (dl + dh) if start is None or start.d is None else start.d
        r0 = 0.5 * (rl + rh) if start is None else start.r
        d = m.Var(value=d0, lb=dl, ub=dh)
        r = m.Var(value=r0, lb=rl, ub=rh)
        xs, Z = _server_terms(m, p, r, None if start is None else start.x)
        w1, w2, w3 = p.w
        j1, j2, j3 = p.j
        fa, fb, fc = p.f
        total = m.sum(xs) if len(xs) > 1 else xs[0]
        m.Equation(total == (w1 * m.exp(-w2 * d) + w3) * p.window)  # C1
        m.Equation(total >= 1)
        m.Equation(total <= p.max_selected)
        a = (j1 * m.exp(-j2 * d) + j3) * (fc - fa * m.exp(-fb * r))
        floor = effective_floor(p)
        if floor is not None:
            m.Equation(a >= floor)  # the controller's horizon-aware floor (models/README.md)
        m.Minimize(p.V * Z - p.Q * (a - p.A) * p.window)
        ok, msg = _run(m)
        if not ok:
            return _fail(msg)
        x = {s.name: round(v.value[0]) for s, v in zip(p.servers, xs, strict=True)}
        dv, rv = float(d.value[0]), float(r.value[0])
    finally:
        m.cleanup()
    z = max(batch_times(p.servers, x, rv).values())
    aq = float(quality_factor(dv, p.j) * quality_vs_ratio(rv, p.f))
    dec = Decision(r=rv, x=x, Z=z, n_selected=sum(x.values()), d=dv, expected_quality=aq)
    return dict(
        decision=dec, objective=p3_objective(p, dv, rv, z), success=True, status="optimal", message=msg
    )


def solve_p4(p: P4Problem, start: Decision | None = None) -> dict[str, Any]:
    if p.n == 0:
        dec = Decision(r=p.r, x={s.name: 0 for s in p.servers}, Z=0.0, n_selected=0)
        return dict(decision=dec, objective=0.0, success=True, status="optimal", message="nothing to assign")
    m = _model()
    try:
        xs, Z = _server_terms(m, p, p.r, None if start is None else start.x)
        m.Equation((m.sum(xs) if len(xs) > 1 else xs[0]) == p.n)
        m.Minimize(p.V * Z)
        ok, msg = _run(m)
        if not ok:
            return _fail(msg)
        x = {s.name: round(v.value[0]) for s, v in zip(p.servers, xs, strict=True)}
    finally:
        m.cleanup()
    if sum(x.values()) != p.n:
        return _fail(f"gekko: rounded x sums to {sum(x.values())}, not {p.n}")
    z = max(batch_times(p.servers, x, p.r).values())
    dec = Decision(r=p.r, x=x, Z=z, n_selected=p.n)
    return dict(decision=dec, objective=p.V * z, success=True, status="optimal", message=msg)
