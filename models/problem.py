"""The per-epoch problems P3 and P4 of Section 5.1 as data, their result types, and the evaluation both
solvers share (the base module of `optimizer` and `gekko_solver`, as scipy.optimize keeps its result types
apart from the methods). The problems and their constraints are stated in optimizer.py's docstring."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .curves import (
    ServerModel,
    Weights,
    quality_factor,
    quality_vs_ratio,
    selected_share,
    threshold_for_share,
)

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
    cap: int | None = None  # optional extra limit on sum x (the controller passes none: see the docstring)
    quality_floor: float | None = None  # A(d) F(r) >= floor; clamped to what the problem can reach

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
        """Largest sum x: the window (C1 with S <= 1), or `cap` when given. No server cap (paper's P3)."""
        return self.window if self.cap is None else min(self.window, self.cap)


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
    extra: dict[str, Any] = field(default_factory=dict)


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
    """The smallest d with S(d) X = n (C1), within d_bounds; d_min when S does not depend on d.

    n = X: S is clipped at 1, so every d up to S^-1(1) selects the whole window; the smallest (d_min) has
    the best A(d) at the same cost."""
    w1, w2, _ = p.w
    if w1 <= 0 or w2 <= 0 or n >= p.window:
        return p.d_bounds[0]
    d = threshold_for_share(n / p.window, p.w)
    return float(min(max(d, p.d_bounds[0]), p.d_bounds[1]))


def reachable_quality(p: P3Problem) -> float:
    """The best expected quality A(d(n)) F(r) P3 can plan for window X (n over the feasible counts)."""
    n_lo, n_hi = selected_range(p)
    if n_lo > n_hi:
        return -math.inf
    d = np.array([threshold_for_count(p, n) for n in range(n_lo, n_hi + 1)])
    fr = quality_vs_ratio(np.linspace(p.r_bounds[0], p.r_bounds[1], 76), p.f)
    return float(np.max(quality_factor(d, p.j)) * np.max(fr))


def effective_floor(p: P3Problem) -> float | None:
    """The quality floor in force: p.quality_floor clamped to reachable_quality(p) (never infeasible)."""
    if p.quality_floor is None:
        return None
    return float(min(p.quality_floor, reachable_quality(p) - 1e-9))
