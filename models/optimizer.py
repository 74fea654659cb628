"""The per-epoch problems P3 (in advance) and P4 (delayed assignment) of Section 5.1, and `solve`.

P3:  min_{d, r, x, Z}  V Z - Q (A(d) F(r) - A) X          (P2's objective; P3 drops the constant Q A X)
     s.t. sum_k x_k = S(d) X  (C1),  r_min <= r <= r_max (C2),  d_min <= d <= d_max (C3),
          Z >= C_k(x_k, r),  0 <= x_k <= X integer,  1 <= sum_k x_k <= X (or `cap`)
          [A(d) F(r) >= quality_floor]   (ours, optional: the controller's horizon-aware floor)
P4:  min_{x, Z}  V Z   s.t. sum_k x_k = |I_DD|,  Z >= C_k(x_k, r),  0 <= x_k <= x_k^MAX integer

P3 has no server cap, as in the paper: |I_DD| <= sum_k x_k^MAX is the DD's stop rule (Sections 4.1, 5.3),
applied when the DD runs, and P4 assigns what it selected within x_k^MAX. So in P3 x_k ranges over 0..X
and C_k(x, r) is the fitted quadratic of Eq. 2 extrapolated beyond x_k^MAX (an expected count only).
An idle server (x_k = 0) takes no time: C_k(0, r) = 0 (P_k(0) = g3 would charge a setup time for no work).

Methods (`METHODS`):
- "gekko": GEKKO(remote=False) with APOPT and integer x, as the paper; a binary per server marks use.
- "exact": exact in d and x and to ~1e-6 in r. For a selected count n the constraint C1 fixes d = S^-1(n/X)
  (S strictly decreasing), so P3 is enumerated over n; the min-max assignment of n tasks at ratio r is exact:
  with every C_k non-decreasing in x, the optimal Z for n tasks is the n-th smallest value of the union
  {C_k(x, r): k, x >= 1} (an assignment is a prefix per server; the n smallest values form one), so one
  sort per ratio gives Z*(n, r) for every n. r is searched on a 0.001 grid (plus, with a quality floor,
  the floor's exact boundary ratio per n) and refined by a bounded scalar search.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar

from . import gekko_solver
from .curves import ServerModel, quality_factor, quality_vs_ratio, selected_share
from .problem import (
    METHODS,
    Decision,
    P3Problem,
    P4Problem,
    SolveResult,
    batch_times,
    effective_floor,
    p3_objective,
    reachable_quality,
    selected_range,
    threshold_for_count,
)

logger = logging.getLogger(__name__)

# The front end re-exports the problem types (problem.py) so callers import one module, as scipy.optimize.
__all__ = [
    "METHODS",
    "Decision",
    "P3Problem",
    "P4Problem",
    "SolveResult",
    "assign_at",
    "batch_times",
    "effective_floor",
    "minmax_z",
    "p3_objective",
    "reachable_quality",
    "selected_range",
    "solve",
    "threshold_for_count",
]


def solve(
    problem: P3Problem | P4Problem, method: str = "exact", start: Decision | None = None
) -> SolveResult:
    """Solve P3 or P4 with `method` (one of METHODS); `start` seeds GEKKO. Never returns None."""
    if method not in METHODS:
        raise ValueError(f"{method=} but expected one of {METHODS}")
    t0 = time.perf_counter()
    if method == "exact":
        res = _exact_p3(problem) if isinstance(problem, P3Problem) else _exact_p4(problem)
    else:
        if isinstance(problem, P3Problem):
            res = gekko_solver.solve_p3(problem, start)
        else:
            res = gekko_solver.solve_p4(problem, start)
    return SolveResult(**{**res, "method": method, "solve_ms": 1e3 * (time.perf_counter() - t0)})


# ---------------------------------------------------------------- exact


def _time_table(servers: tuple[ServerModel, ...], r: np.ndarray, n_max: int, extrapolate: bool) -> np.ndarray:
    """C[k, x-1, i] = C_k(x, r_i) for x = 1..n_max; inf beyond x_k^MAX unless `extrapolate` (P3: the
    fitted Eq. 2 beyond x_max); made non-decreasing in x.

    Eq. 2 is separable, C_k(x, r) = O_k(r) / O_k(1) * P_k(x): the table is an outer product."""
    m_all = max(n_max, 1)
    C = np.full((len(servers), m_all, len(r)), np.inf)
    for k, s in enumerate(servers):
        m = m_all if extrapolate else min(s.x_max, m_all)
        o = s.single_time(r) / s.norm
        P = s.batch_time_full(np.arange(1, m + 1, dtype=float))
        if np.all(o > 0):
            C[k, :m] = np.maximum.accumulate(P)[:, None] * o[None, :]
        else:  # O_k(r) <= 0 somewhere (a bad fit): no separable shortcut
            C[k, :m] = np.maximum.accumulate(P[:, None] * o[None, :], axis=0)
    return C


def minmax_z(
    servers: tuple[ServerModel, ...], r: np.ndarray, n_max: int, extrapolate: bool = False
) -> np.ndarray:
    """Z*[n, i]: least max_k C_k(x_k, r_i) over integer assignments of n = 0..n_max tasks (inf: none).

    Z*(n) is the n-th smallest of all C_k(x, r), x >= 1 (see the module docstring): one sort per ratio.
    x_k <= x_k^MAX unless `extrapolate`."""
    r = np.asarray(r, dtype=float)
    C = _time_table(servers, r, n_max, extrapolate)  # (K, n_max, R)
    K, xm, R = C.shape
    # rows contiguous; each row is K sorted runs, which the stable (merge) sort merges in O(n log K)
    srt = np.sort(C.transpose(2, 0, 1).reshape(R, K * xm), axis=1, kind="stable")
    Z = np.full((n_max + 1, R), np.inf)
    Z[0] = 0.0
    m = min(n_max, K * xm)
    Z[1 : m + 1] = srt[:, :m].T
    return Z


def assign_at(
    servers: tuple[ServerModel, ...], n: int, r: float, extrapolate: bool = False
) -> tuple[dict[str, int], float]:
    """The exact min-max assignment of n tasks at ratio r: (x per server, Z); x_k <= x_k^MAX unless
    `extrapolate` (P3's expected assignment)."""
    if n == 0:
        return {s.name: 0 for s in servers}, 0.0
    Z = float(minmax_z(servers, np.array([r]), n, extrapolate)[n, 0])
    if not math.isfinite(Z):
        raise ValueError(f"{n=} tasks do not fit servers with x_max {[s.x_max for s in servers]}")
    x = {}
    for s in servers:
        times = s.batch_time(np.arange(1, (n if extrapolate else min(n, s.x_max)) + 1), r)
        ok = np.nonzero(np.maximum.accumulate(times) <= Z * (1 + 1e-12))[0]
        x[s.name] = int(ok[-1] + 1) if ok.size else 0
    # Remove the surplus from the server that finishes last: Z never grows.
    by = {s.name: s for s in servers}
    while sum(x.values()) > n:
        k = max((k for k in x if x[k] > 0), key=lambda k: float(by[k].batch_time(x[k], r)))
        x[k] -= 1
    return x, max(batch_times(servers, x, r).values())


def _exact_p4(p: P4Problem) -> dict[str, Any]:
    x, Z = assign_at(p.servers, p.n, p.r)
    dec = Decision(r=p.r, x=x, Z=Z, n_selected=p.n)
    return dict(decision=dec, objective=p.V * Z, success=True, status="optimal", message="exact min-max")


def _infeasible(msg: str) -> dict[str, Any]:
    return dict(decision=None, objective=math.inf, success=False, status="infeasible", message=msg)


def _ratio_for_quality(p: P3Problem, target: np.ndarray) -> np.ndarray:
    """Smallest r with F(r) >= target (F increasing: a, b > 0); r_min when F(r_min) >= target, nan when
    F(r_max) < target."""
    fa, fb, fc = p.f
    lo, hi = p.r_bounds
    with np.errstate(divide="ignore", invalid="ignore"):
        r = -np.log((fc - target) / fa) / fb
    r = np.maximum(np.where(fc - target <= 0, np.inf, r), lo)  # inf: F never reaches the target
    return np.where(r <= hi * (1 + 1e-12), np.minimum(r, hi), np.nan)


def _exact_p3(p: P3Problem) -> dict[str, Any]:
    """P3 exactly (module docstring): over the counts n of C1 and a fine r grid, then r refined."""
    n_lo, n_hi = selected_range(p)
    relaxed = ""
    if n_lo > n_hi:
        if p.cap is not None and n_lo > p.cap:
            return _infeasible(f"C1 needs {n_lo}..{n_hi} selected tasks for window {p.window}: none fits")
        # S flat in d: no integer n lies in [S(d_max) X, S(d_min) X]; take the nearest integer
        n_lo = n_hi = max(1, min(p.max_selected, round(float(selected_share(p.d_bounds[0], p.w)) * p.window)))
        relaxed = ", C1 relaxed to the nearest integer"
    g = _P3Grid.build(p, n_lo, n_hi)
    obj, keep = g.objective()
    i_n, i_r, best_r, best = g.best(obj, keep)
    n, dn = int(g.ns[i_n]), float(g.d[i_n])
    best_r = g.refine(i_n, i_r, best_r, best)
    x, Z = assign_at(p.servers, n, best_r, extrapolate=True)
    aq = float(quality_factor(dn, p.j) * quality_vs_ratio(best_r, p.f))
    dec = Decision(r=best_r, x=x, Z=Z, n_selected=n, d=dn, expected_quality=aq)
    return dict(
        decision=dec,
        objective=p3_objective(p, dn, best_r, Z),
        success=True,
        status="optimal",
        message=f"exact over n={n_lo}..{n_hi} ({len(keep)} not pruned), {len(g.r)} ratios"
        + relaxed
        + ("" if g.floor is None else f", quality floor {g.floor:.4f}"),
    )


_STEP = 10  # fine ratios per cell of the coarse sub-grid of the branch and bound


@dataclass(frozen=True)
class _P3Grid:
    """P3 enumerated: the selected counts ns (C1 fixes d = S^-1(n/X) for each) on a 0.001 ratio grid r."""

    p: P3Problem
    r: np.ndarray  # the fine ratio grid over [r_min, r_max]
    ns: np.ndarray  # the selected counts n
    d: np.ndarray  # d per n
    qa: np.ndarray  # A(d) per n
    floor: float | None  # the effective quality floor
    r_floor: np.ndarray | None  # per n, the ratio where A(d) F(r) = floor (nan: never)

    @classmethod
    def build(cls, p: P3Problem, n_lo: int, n_hi: int) -> _P3Grid:
        """The grid of P3 over n = n_lo..n_hi and r in r_bounds."""
        lo, hi = p.r_bounds
        r = np.linspace(lo, hi, max(2, math.ceil((hi - lo) / 1e-3) + 1))
        ns = np.arange(n_lo, n_hi + 1)
        d = np.array([threshold_for_count(p, int(n)) for n in ns])
        qa = quality_factor(d, p.j)
        floor = effective_floor(p)
        r_floor = None
        if floor is not None:
            # the floor's boundary ratio per n (A(d) F(r) = floor) lies between grid points: evaluate it too
            with np.errstate(divide="ignore", invalid="ignore"):
                r_floor = _ratio_for_quality(p, floor / np.maximum(qa, 1e-12))
        return cls(p, r, ns, d, qa, floor, r_floor)

    def grid(self, rr: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """P3's objective on ns[rows] x rr (inf where the floor is not met)."""
        p = self.p
        top = int(self.ns[rows].max())
        Zt = minmax_z(p.servers, rr, top, extrapolate=True)[self.ns[rows]]
        a = self.qa[rows, None] * quality_vs_ratio(rr, p.f)[None, :]
        o = p.V * Zt - p.Q * (a - p.A) * p.window
        return o if self.floor is None else np.where(a >= self.floor, o, np.inf)

    def objective(self) -> tuple[np.ndarray, np.ndarray]:
        """P3's objective on ns x r (inf where pruned or below the floor) and the rows of ns not pruned."""
        p, lo = self.p, self.p.r_bounds[0]
        rc = self.r[::_STEP]
        every = np.arange(len(self.ns))
        mono = all(
            np.all(np.diff(s.single_time(self.r)) > 0) and float(s.single_time(lo)) > 0 for s in p.servers
        )
        oc = self.grid(rc, every)
        inc = float(np.min(oc))
        if mono and math.isfinite(inc) and len(rc) >= 2:
            return self._pruned(rc, oc, inc)
        return self.grid(self.r, every), every

    def _pruned(self, rc: np.ndarray, oc: np.ndarray, inc: float) -> tuple[np.ndarray, np.ndarray]:
        """The objective by branch and bound from the coarse objective ``oc`` on rc, incumbent ``inc``."""
        # Branch and bound over (n, ratio cell) on a coarse sub-grid rc = r[::10] (exact: bounds, no
        # heuristic). With every O_k increasing in r, Z*(n, r) is non-decreasing in r, so on a cell
        # [rc_i, rc_i+1]: objective >= V Z*(n, rc_i) - Q (A(d) F(rc_i+1) - A) X. The incumbent is the best
        # objective on the coarse points; only (n, cell) pairs whose bound beats it are evaluated finely.
        p, r, ns, qa = self.p, self.r, self.ns, self.qa
        obj = np.full((len(ns), len(r)), np.inf)
        Zc = minmax_z(p.servers, rc, int(ns[-1]), extrapolate=True)[ns]
        lb = p.V * Zc[:, :-1] - p.Q * (qa[:, None] * quality_vs_ratio(rc[1:], p.f)[None, :] - p.A) * p.window
        live = lb <= inc + 1e-9 * max(1.0, abs(inc))  # (n, cell)
        keep = np.arange(len(ns))[live.any(axis=1)]
        cells = np.nonzero(live[keep].any(axis=0))[0]
        cols = np.unique(
            np.concatenate(
                [np.arange(i * _STEP, min((i + 1) * _STEP, len(r) - 1) + 1) for i in map(int, cells)]
            )
        )
        sub = self.grid(r[cols], keep)
        cell_of = np.minimum(cols // _STEP, len(rc) - 2)
        sub = np.where(live[keep][:, cell_of], sub, np.inf)
        obj[np.ix_(keep, cols)] = sub
        obj[:, ::_STEP] = np.minimum(obj[:, ::_STEP], oc)
        return obj, keep

    def best(self, obj: np.ndarray, keep: np.ndarray) -> tuple[int, int, float, float]:
        """The least of ``obj``, or of a kept n at its floor boundary ratio: (i_n, i_r, r, value)."""
        i_n, i_r = (int(v) for v in np.unravel_index(int(np.argmin(obj)), obj.shape))
        best_r, best = float(self.r[i_r]), float(obj[i_n, i_r])
        if self.r_floor is None:
            return i_n, i_r, best_r, best
        p = self.p
        kb = keep[np.isfinite(self.r_floor[keep])]
        if kb.size:
            rb = self.r_floor[kb]
            Zb = minmax_z(p.servers, rb, int(self.ns[kb].max()), extrapolate=True)[
                self.ns[kb], np.arange(kb.size)
            ]
            ob = p.V * Zb - p.Q * (self.qa[kb] * quality_vs_ratio(rb, p.f) - p.A) * p.window
            k = int(np.argmin(ob))
            if ob[k] < best:
                i_n = int(kb[k])
                best_r, best = float(rb[k]), float(ob[k])
                i_r = int(np.searchsorted(self.r, best_r))
        return i_n, i_r, best_r, best

    def refine(self, i_n: int, i_r: int, best_r: float, best: float) -> float:
        """best_r (objective ``best``) refined by a bounded scalar search between r's neighbours of i_r."""
        p, r, floor = self.p, self.r, self.floor
        n, dn = int(self.ns[i_n]), float(self.d[i_n])
        lo = p.r_bounds[0]
        r_lo = lo if self.r_floor is None or not np.isfinite(self.r_floor[i_n]) else float(self.r_floor[i_n])

        def f(rr: float) -> float:
            if floor is not None and float(quality_factor(dn, p.j) * quality_vs_ratio(rr, p.f)) < floor:
                return math.inf
            return p3_objective(p, dn, rr, float(minmax_z(p.servers, np.array([rr]), n, True)[n, 0]))

        a_lo = max(float(r[max(i_r - 1, 0)]), r_lo)
        a_hi = float(r[min(i_r + 1, len(r) - 1)])
        if a_hi > a_lo:
            res = minimize_scalar(f, bounds=(a_lo, a_hi), method="bounded", options={"xatol": 1e-7})
            if res.success and res.fun < best:
                best_r = float(res.x)
        return best_r
