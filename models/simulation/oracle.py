"""Hindsight oracle: the lower bound every replay report quotes.

It knows every task's true selection, quality and time factor. For a partition of the session into
windows of W tasks it evaluates, per window, every (d, r) on a grid: the selected count n(d) (the window
must fit one batch, n <= sum x^MAX), the exact min-max time alpha = Z*(n, r) x the true time factor, and
the true window quality. It then solves

    min sum_w max(alpha_w, beta_w)   s.t.  sum_w q_w |I_w| >= A sum_w |I_w|      (C4 of P1)

by Lagrangian relaxation (each window takes argmin time - lambda q |I_w|; bisection on the smallest
lambda >= 0 that meets C4), and keeps the best W. Pipelined time per Fig. 6: beta_1 + sum max(alpha_w,
beta_{w+1}) + alpha_last. On a trace, each window's DD starts fresh (its first task is a reference).
"""

from __future__ import annotations

import numpy as np

from ..controller import ControllerConfig
from ..optimizer import minmax_z
from .replay_types import ReplayResult, Workload
from .workloads import DDState

WINDOWS = (20, 30, 50, 75, 100)


def _tables(
    wl: Workload, cfg: ControllerConfig, W: int, ds: np.ndarray, rs: np.ndarray, Zt: np.ndarray, cap: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    starts = list(range(0, wl.n_tasks, W))
    nW, nD, nR = len(starts), len(ds), len(rs)
    T = np.full((nW, nD, nR), np.inf)
    q = np.zeros((nW, nD, nR))
    n = np.zeros((nW, nD), int)
    size = np.zeros(nW)
    for i, s in enumerate(starts):
        Wl = min(W, wl.n_tasks - s)
        size[i] = Wl
        for a, d in enumerate(ds):
            cov, sel, _ = wl.select(s, Wl, float(d), None, DDState())
            n[i, a] = len(sel)
            if len(sel) > cap:
                continue
            for b, r in enumerate(rs):
                q[i, a, b] = wl.quality(s, cov, sel, float(d), float(r), DDState())
                T[i, a, b] = Zt[len(sel), b] * wl.time_factor(sel, float(r))
    return T, q, n, size


def _choose(
    T: np.ndarray, q: np.ndarray, size: np.ndarray, beta: np.ndarray, lam: float
) -> tuple[np.ndarray, np.ndarray]:
    cost = np.maximum(T, beta[:, None, None]) - lam * q * size[:, None, None]
    flat = cost.reshape(len(size), -1).argmin(axis=1)
    a, b = np.unravel_index(flat, T.shape[1:])
    return a, b


def oracle(
    wl: Workload, cfg: ControllerConfig, windows: tuple[int, ...] = WINDOWS, n_d: int = 16, n_r: int = 31
) -> ReplayResult:
    """The best hindsight plan over fixed windows; returns a ReplayResult (strategy "oracle")."""
    cap = sum(s.x_max for s in wl.servers)
    ds = np.linspace(*cfg.d_bounds, n_d)
    rs = np.linspace(*cfg.r_bounds, n_r)
    Zt = minmax_z(tuple(wl.servers), rs, cap)
    best = None
    for W in windows:
        T, q, n, size = _tables(wl, cfg, W, ds, rs, Zt, cap)
        beta = size / wl.b
        need = cfg.A * size.sum()
        idx = np.arange(len(size))

        def quality_at(
            lam: float,
            T: np.ndarray = T,
            q: np.ndarray = q,
            size: np.ndarray = size,
            beta: np.ndarray = beta,
            idx: np.ndarray = idx,
        ) -> tuple[float, np.ndarray, np.ndarray]:
            a, b = _choose(T, q, size, beta, lam)
            return float((q[idx, a, b] * size).sum()), a, b

        lo, hi = 0.0, 1.0
        while quality_at(hi)[0] < need and hi < 1e6:
            hi *= 2
        if quality_at(lo)[0] < need:
            for _ in range(50):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if quality_at(mid)[0] < need else (lo, mid)
            lam = hi
        else:
            lam = lo
        qs, a, b = quality_at(lam)
        alpha = T[idx, a, b]
        total = beta[0] + float(np.maximum(alpha[:-1], beta[1:]).sum()) + float(alpha[-1])
        executed = int(n[idx, a].sum())
        mean_r = float((rs[b] * n[idx, a]).sum() / max(executed, 1))
        if best is None or total < best[0]:
            best = (total, W, executed, mean_r, qs / size.sum(), len(size))
    if best is None:
        raise ValueError(f"{windows=} but expected at least one window size")
    total, W, executed, mean_r, qual, epochs = best
    return ReplayResult(
        "oracle",
        cfg.A,
        cfg.V,
        wl.n_tasks,
        total,
        0.0,
        executed,
        mean_r,
        qual,
        abs(qual - cfg.A),
        0.0,
        0.0,
        epochs,
        records=[{"window": W}],
    )
