"""Random P3 instances and the GEKKO-versus-exact agreement study (issue 4: APOPT is a local solver)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..curves import ServerModel
from ..optimizer import P3Problem, solve
from ..testbed import TESTBED_F


def random_servers(rng: np.random.Generator, K: int) -> tuple[ServerModel, ...]:
    """K servers with increasing quadratic O_k and P_k around the testbed's magnitudes."""
    out = []
    for k in range(K):
        h = (float(rng.uniform(2, 8)), float(rng.uniform(1, 5)), float(rng.uniform(0, 0.5)))
        g = (float(rng.uniform(0.0, 0.2)), float(rng.uniform(1.5, 4.5)), float(rng.uniform(2, 9)))
        x_max = int(rng.integers(2, 11))
        out.append(ServerModel(f"s{k + 1}", h, g, int(rng.integers(1, x_max + 1)), x_max))
    return tuple(out)


def random_p3(rng: np.random.Generator, K: int) -> P3Problem:
    """A P3 instance: K servers, window 10..150, Q 0..150, V in {1, 3, 10}, random S and A weights."""
    w = (float(rng.uniform(1, 500)), float(rng.uniform(50, 400)), float(rng.uniform(0.02, 0.2)))
    j = (float(rng.uniform(0.1, 0.4)), float(rng.uniform(3, 20)), float(rng.uniform(0.6, 0.8)))
    return P3Problem(
        random_servers(rng, K),
        int(rng.integers(10, 151)),
        float(rng.uniform(0, 150)),
        float(rng.choice([1.0, 3.0, 10.0])),
        float(rng.uniform(0.75, 0.9)),
        w,
        j,
        TESTBED_F,
        (0.005, 0.08),
        (0.2, 0.95),
    )


@dataclass(frozen=True)
class Agreement:
    instances: int
    within: int  # GEKKO objective within tol of exact
    worse: int  # GEKKO worse by more than tol (a local optimum)
    better: int  # GEKKO better than exact by more than tol (would contradict exactness)
    failed: int  # GEKKO raised or reported no solution (the controller falls back to exact)
    max_gap: float
    gekko_ms: list[float]
    exact_ms: list[float]


def gap(obj_gekko: float, obj_exact: float) -> float:
    """Relative objective gap, scaled by max(|exact|, 1) since P3's objective can be near 0."""
    return (obj_gekko - obj_exact) / max(abs(obj_exact), 1.0)


def agreement(n: int, seed: int = 0, k_range: tuple[int, int] = (1, 5), tol: float = 1e-3) -> Agreement:
    """Solve n random instances (K uniform in k_range) with both methods and count agreement."""
    rng = np.random.default_rng(seed)
    within = worse = better = failed = 0
    max_gap = 0.0
    g_ms, e_ms = [], []
    for _ in range(n):
        K = int(rng.integers(k_range[0], k_range[1] + 1))
        while True:  # draw until C1 is feasible (S(d_max) X may exceed sum x_max)
            p = random_p3(rng, K)
            e = solve(p, "exact")
            if e.status != "infeasible":
                break
        g = solve(p, "gekko")
        e_ms.append(e.solve_ms)
        g_ms.append(g.solve_ms)
        if not e.success:
            raise RuntimeError(f"exact failed on a random instance: {e.message}")
        if not g.success:
            failed += 1
            continue
        gp = gap(g.objective, e.objective)
        max_gap = max(max_gap, gp)
        if gp < -tol:
            better += 1
        elif gp > tol:
            worse += 1
        else:
            within += 1
    return Agreement(n, within, worse, better, failed, max_gap, g_ms, e_ms)
