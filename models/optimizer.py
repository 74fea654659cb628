"""The per-epoch problems P3 (in advance) and P4 (delayed assignment) of Section 5.1, and `solve`.

P3:  min_{d, r, x, Z}  V Z - Q (A(d) F(r) - A) X          (P2's objective; P3 drops the constant Q A X)
     s.t. sum_k x_k = S(d) X  (C1),  r_min <= r <= r_max (C2),  d_min <= d <= d_max (C3),
          Z >= C_k(x_k, r),  0 <= x_k <= x_k^MAX integer,  1 <= sum_k x_k <= min(X, cap)
P4:  min_{x, Z}  V Z   s.t. sum_k x_k = |I_DD|,  Z >= C_k(x_k, r),  0 <= x_k <= x_k^MAX integer

An idle server (x_k = 0) takes no time: C_k(0, r) = 0 (P_k(0) = g3 would charge a setup time for no work).

Methods (`METHODS`):
- "gekko": GEKKO(remote=False) with APOPT and integer x, as the paper; a binary per server marks use.
- "exact": exact in d and x and to ~1e-6 in r. For a selected count n the constraint C1 fixes d = S^-1(n/X)
  (S strictly decreasing), so P3 is enumerated over n; the min-max assignment of n tasks at ratio r is exact:
  the optimal Z is the smallest breakpoint C_k(x, r) at which the servers' largest feasible x_k cover n
  (exact for C_k increasing in x). r is searched on a 0.001 grid and refined by a bounded scalar search.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize_scalar

from .curves import (
    ServerModel,
    Weights,
    quality_factor,
    quality_vs_ratio,
    selected_share,
    threshold_for_share,
)

logger = logging.getLogger(__name__)

METHODS = ("gekko", "exact")


@dataclass(frozen=True)
class P3Problem:
    """In-advance problem for a planned window of X tasks with queue length Q."""

    servers: tuple[ServerModel, ...]
    window: int
    Q: float
    V: float
    A: float
    w: Weights
    j: Weights
    f: Weights
    d_bounds: tuple[float, float]
    r_bounds: tuple[float, float]
    cap: int | None = None  # extra limit on sum x (e.g. the DD's |I_DD| <= sum x_max)

    def __post_init__(self) -> None:
        if not self.servers:
            raise ValueError("P3 needs at least one server")
        if self.window < 1:
            raise ValueError(f"{self.window=} but expected >= 1")
        if not 0 < self.r_bounds[0] <= self.r_bounds[1] <= 1:
            raise ValueError(f"{self.r_bounds=} but expected 0 < r_min <= r_max <= 1")
        if not 0 <= self.d_bounds[0] <= self.d_bounds[1]:
            raise ValueError(f"{self.d_bounds=} but expected 0 <= d_min <= d_max")

    @property
    def max_selected(self) -> int:
        m = min(self.window, sum(s.x_max for s in self.servers))
        return m if self.cap is None else min(m, self.cap)


@dataclass(frozen=True)
class P4Problem:
    """Delayed assignment of the n tasks the DD actually selected, at the planned ratio r."""

    servers: tuple[ServerModel, ...]
    n: int
    r: float
    V: float = 1.0

    def __post_init__(self) -> None:
        if not self.servers:
            raise ValueError("P4 needs at least one server")
        cap = sum(s.x_max for s in self.servers)
        if not 0 <= self.n <= cap:
            raise ValueError(f"{self.n=} but the servers take 0..{cap} tasks")


@dataclass(frozen=True)
class Decision:
    """d (None for P4), r, x per server name, Z = max_k C_k(x_k, r), selected count, expected quality."""

    r: float
    x: dict[str, int]
    Z: float
    n_selected: int
    d: float | None = None
    expected_quality: float | None = None


@dataclass(frozen=True)
class SolveResult:
    decision: Decision | None
    objective: float
    success: bool
    status: str  # "optimal", "infeasible", "failed"
    message: str
    method: str
    solve_ms: float
    extra: dict = field(default_factory=dict)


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
        from .gekko_solver import solve_p3, solve_p4

        res = solve_p3(problem, start) if isinstance(problem, P3Problem) else solve_p4(problem, start)
    return SolveResult(**{**res, "method": method, "solve_ms": 1e3 * (time.perf_counter() - t0)})


# ---------------------------------------------------------------- shared evaluation


def batch_times(servers: tuple[ServerModel, ...], x: dict[str, int], r: float) -> dict[str, float]:
    """C_k(x_k, r) per server name."""
    return {s.name: float(s.batch_time(x.get(s.name, 0), r)) for s in servers}


def p3_objective(p: P3Problem, d: float, r: float, Z: float) -> float:
    """V Z - Q (A(d) F(r) - A) X, the objective both methods are compared on."""
    a = float(quality_factor(d, p.j) * quality_vs_ratio(r, p.f))
    return p.V * Z - p.Q * (a - p.A) * p.window


def selected_range(p: P3Problem) -> tuple[int, int]:
    """Feasible selected counts n (C1 with d in d_bounds): n_lo..n_hi, empty when n_lo > n_hi."""
    X = p.window
    s_hi = float(selected_share(p.d_bounds[0], p.w))  # S is non-increasing in d
    s_lo = float(selected_share(p.d_bounds[1], p.w))
    n_lo = max(1, math.ceil(s_lo * X - 1e-9))
    # S is clipped to [1/X, 1]: at least one task is always selected
    n_hi = min(p.max_selected, max(1, math.floor(s_hi * X + 1e-9)))
    return n_lo, n_hi


def threshold_for_count(p: P3Problem, n: int) -> float:
    """The d with S(d) X = n (C1), within d_bounds; d_min when S does not depend on d."""
    w1, w2, _ = p.w
    if w1 <= 0 or w2 <= 0:
        return p.d_bounds[0]
    d = threshold_for_share(n / p.window, p.w)
    return float(min(max(d, p.d_bounds[0]), p.d_bounds[1]))


# ---------------------------------------------------------------- exact


def _time_table(servers: tuple[ServerModel, ...], r: np.ndarray) -> np.ndarray:
    """C[k, x-1, i] = C_k(x, r_i) for x = 1..max x_max, inf beyond x_k^MAX, made non-decreasing in x."""
    xm = max(s.x_max for s in servers)
    C = np.full((len(servers), xm, len(r)), np.inf)
    for k, s in enumerate(servers):
        xs = np.arange(1, s.x_max + 1, dtype=float)[:, None]
        C[k, : s.x_max] = s.batch_time(xs, r[None, :])
    return np.maximum.accumulate(C, axis=1)


def minmax_z(servers: tuple[ServerModel, ...], r: np.ndarray, n_max: int) -> np.ndarray:
    """Z*[n, i]: least max_k C_k(x_k, r_i) over integer assignments of n = 0..n_max tasks (inf: none)."""
    C = _time_table(servers, r)  # (K, xm, R)
    K, xm, R = C.shape
    cand = np.sort(C.reshape(K * xm, R).T, axis=1)  # (R, M) breakpoints
    # coverage[i, m] = sum_k #{x: C[k, x, i] <= cand[i, m]} = servers' largest feasible x_k summed
    cover = (C.transpose(2, 0, 1)[:, None, :, :] <= cand[:, :, None, None]).sum(axis=(2, 3))
    Z = np.full((n_max + 1, R), np.inf)
    Z[0] = 0.0
    for n in range(1, n_max + 1):
        ok = cover >= n
        has = ok.any(axis=1)
        idx = np.argmax(ok, axis=1)
        Z[n, has] = cand[np.arange(R), idx][has]
    return Z


def assign_at(servers: tuple[ServerModel, ...], n: int, r: float) -> tuple[dict[str, int], float]:
    """The exact min-max assignment of n tasks at ratio r: (x per server, Z)."""
    if n == 0:
        return {s.name: 0 for s in servers}, 0.0
    Z = float(minmax_z(servers, np.array([r]), n)[n, 0])
    if not math.isfinite(Z):
        raise ValueError(f"{n=} tasks do not fit servers with x_max {[s.x_max for s in servers]}")
    x = {}
    for s in servers:
        times = s.batch_time(np.arange(1, s.x_max + 1), r)
        ok = np.nonzero(np.maximum.accumulate(times) <= Z * (1 + 1e-12))[0]
        x[s.name] = int(ok[-1] + 1) if ok.size else 0
    # Remove the surplus from the server that finishes last: Z never grows.
    by = {s.name: s for s in servers}
    while sum(x.values()) > n:
        k = max((k for k in x if x[k] > 0), key=lambda k: float(by[k].batch_time(x[k], r)))
        x[k] -= 1
    return x, max(batch_times(servers, x, r).values())


def _exact_p4(p: P4Problem) -> dict:
    x, Z = assign_at(p.servers, p.n, p.r)
    dec = Decision(r=p.r, x=x, Z=Z, n_selected=p.n)
    return dict(decision=dec, objective=p.V * Z, success=True, status="optimal", message="exact min-max")


def _infeasible(msg: str) -> dict:
    return dict(decision=None, objective=math.inf, success=False, status="infeasible", message=msg)


def _exact_p3(p: P3Problem) -> dict:
    n_lo, n_hi = selected_range(p)
    if n_lo > n_hi:
        return _infeasible(f"C1 needs {n_lo}..{n_hi} selected tasks for window {p.window}: none fits")
    lo, hi = p.r_bounds
    r = np.linspace(lo, hi, max(2, math.ceil((hi - lo) / 1e-3) + 1))
    Zt = minmax_z(p.servers, r, n_hi)
    ns = np.arange(n_lo, n_hi + 1)
    d = np.array([threshold_for_count(p, int(n)) for n in ns])
    a = quality_factor(d, p.j)[:, None] * quality_vs_ratio(r, p.f)[None, :]
    obj = p.V * Zt[n_lo : n_hi + 1] - p.Q * (a - p.A) * p.window
    i_n, i_r = (int(v) for v in np.unravel_index(int(np.argmin(obj)), obj.shape))
    n, dn = int(ns[i_n]), float(d[i_n])
    best_r, best = float(r[i_r]), float(obj[i_n, i_r])

    def f(rr: float) -> float:
        return p3_objective(p, dn, rr, float(minmax_z(p.servers, np.array([rr]), n)[n, 0]))

    res = minimize_scalar(
        f,
        bounds=(float(r[max(i_r - 1, 0)]), float(r[min(i_r + 1, len(r) - 1)])),
        method="bounded",
        options={"xatol": 1e-7},
    )
    if res.success and res.fun < best:
        best_r, best = float(res.x), float(res.fun)
    x, Z = assign_at(p.servers, n, best_r)
    aq = float(quality_factor(dn, p.j) * quality_vs_ratio(best_r, p.f))
    dec = Decision(r=best_r, x=x, Z=Z, n_selected=n, d=dn, expected_quality=aq)
    return dict(
        decision=dec,
        objective=p3_objective(p, dn, best_r, Z),
        success=True,
        status="optimal",
        message=f"exact over n={n_lo}..{n_hi}, {len(r)} ratios",
    )
