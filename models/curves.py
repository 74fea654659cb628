"""The paper's fitted curves (Sections 4.2, 4.3) and their fitting with `scipy.optimize.curve_fit`.

S(d; w) = w1 exp(-w2 d) + w3        share of a window's tasks the DD selects, clipped to [1/X, 1]
A(d; j) = j1 exp(-j2 d) + j3        quality factor from skipping tasks (at r = 1)
F(r)    = c - a exp(-b r)           quality of one task at resizing ratio r (paper Fig. 8)
O_k(r)  = h1 r^2 + h2 r + h3        time of one task on server k at ratio r
P_k(x)  = g1 x^2 + g2 x + g3        time of x concurrent tasks on server k at r = 1
C_k(x, r) = O_k(r) / O_k(1) * P_k(x)   (Eq. 2; the testbed divides by o_norm instead of O_k(1))
a = A(d) F(r)                       expected window quality (Eq. 1)
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import OptimizeWarning, curve_fit

logger = logging.getLogger(__name__)

Weights = tuple[float, float, float]


def exp_decay(d: np.ndarray | float, p1: float, p2: float, p3: float) -> np.ndarray:
    """p1 exp(-p2 d) + p3, the shape of both S(d; w) and A(d; j)."""
    return p1 * np.exp(-p2 * np.asarray(d, dtype=float)) + p3


def selected_share(d: np.ndarray | float, w: Weights, window: int | None = None) -> np.ndarray:
    """S(d; w), clipped to [1/window, 1] (to [0, 1] without a window)."""
    lo = 0.0 if not window else 1.0 / window
    return np.clip(exp_decay(d, *w), lo, 1.0)


def quality_factor(d: np.ndarray | float, j: Weights) -> np.ndarray:
    """A(d; j): the quality factor that skipping at threshold d leaves (Section 4.2)."""
    return exp_decay(d, *j)


def quality_vs_ratio(r: np.ndarray | float, f: Weights) -> np.ndarray:
    """F(r) = c - a exp(-b r) with f = (a, b, c) as in testbed_profile.toml."""
    a, b, c = f
    return c - a * np.exp(-b * np.asarray(r, dtype=float))


def expected_quality(d: float, r: float, j: Weights, f: Weights) -> float:
    """Eq. 1: a = A(d; j) F(r)."""
    return float(quality_factor(d, j) * quality_vs_ratio(r, f))


def threshold_for_share(share: float, w: Weights) -> float:
    """The d at which S(d; w) = share (inverse of the unclipped curve); inf when share <= w3."""
    w1, w2, w3 = w
    if share <= w3:
        return math.inf
    return -math.log((share - w3) / w1) / w2


def smallest_ratio_for_quality(target: float, f: Weights, r_bounds: tuple[float, float]) -> float:
    """The smallest r in r_bounds with F(r) >= target (the baseline of Section 6.6); r_bounds[1] if none."""
    a, b, c = f
    lo, hi = r_bounds
    if c - target <= 0:
        return hi
    r = -math.log((c - target) / a) / b
    return float(min(max(r, lo), hi))


@dataclass(frozen=True)
class ServerModel:
    """One reconstruction server: h for O_k(r), g for P_k(x), x_opt/x_max (Section 4.3).

    The one server-profile type, from measurement to model: ``tasks.measure.profile.profile_machine`` and
    ``cluster.server_profiles`` produce it, the inventory reads it from its profile files
    (``cluster.inventory.load_profile``) and the controller plans with it.

    o_norm replaces O_k(1) in Eq. 2 when given (the authors' testbed constants use it). ``source`` says
    where it came from (a profile file, a cache file; "" when built in code). The measurement fields are
    what a profiling run timed (empty when the profile was read or given): ``times_s[i]`` one task alone
    at ``ratios[i]``, ``totals_s[j]`` ``xs[j]`` tasks at once at ``ref_ratio``.
    """

    name: str
    h: tuple[float, float, float]
    g: tuple[float, float, float]
    x_opt: int
    x_max: int
    o_norm: float | None = None
    source: str = ""
    ratios: tuple[float, ...] = ()
    times_s: tuple[float, ...] = ()
    xs: tuple[int, ...] = ()
    totals_s: tuple[float, ...] = ()
    ref_ratio: float | None = None

    def __post_init__(self) -> None:
        if self.x_max < 1 or not 0 <= self.x_opt <= self.x_max:
            raise ValueError(
                f"server {self.name}: {self.x_opt=}, {self.x_max=} but need 0 <= x_opt <= x_max >= 1"
            )
        if len(self.h) != 3 or len(self.g) != 3:
            raise ValueError(f"server {self.name}: {self.h=}, {self.g=} but expected three coefficients each")
        if self.o_norm is not None and not self.o_norm > 0:
            raise ValueError(f"server {self.name}: {self.o_norm=} but expected > 0")
        if not self.single_time(1.0) > 0:
            raise ValueError(f"server {self.name}: O(1) = {self.single_time(1.0)} but expected > 0")

    def single_time(self, r: np.ndarray | float) -> np.ndarray:
        """O_k(r): seconds of one task at ratio r."""
        h1, h2, h3 = self.h
        r = np.asarray(r, dtype=float)
        return h1 * r**2 + h2 * r + h3

    def batch_time_full(self, x: np.ndarray | float) -> np.ndarray:
        """P_k(x): seconds of x concurrent tasks at r = 1."""
        g1, g2, g3 = self.g
        x = np.asarray(x, dtype=float)
        return g1 * x**2 + g2 * x + g3

    @property
    def norm(self) -> float:
        return float(self.o_norm) if self.o_norm is not None else float(self.single_time(1.0))

    def batch_time(self, x: np.ndarray | float, r: np.ndarray | float) -> np.ndarray:
        """C_k(x, r) = O_k(r) / O_k(1) * P_k(x) (Eq. 2); 0 for x = 0 (an idle server takes no time)."""
        x = np.asarray(x, dtype=float)
        c = self.single_time(r) / self.norm * self.batch_time_full(x)
        return np.where(x > 0, c, 0.0)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ServerModel:
        """From a ``[[servers]]`` table (name, h, g, x_opt, x_max, optional o_norm)."""
        return cls(
            name=str(d["name"]),
            h=triple(d["h"]),
            g=triple(d["g"]),
            x_opt=int(d["x_opt"]),
            x_max=int(d["x_max"]),
            o_norm=None if d.get("o_norm") is None else float(d["o_norm"]),
        )


def triple(v: Sequence[float]) -> Weights:
    """Three coefficients as floats; a ValueError naming the value otherwise."""
    if len(v) != 3:
        raise ValueError(f"{v=} but expected three coefficients")
    return (float(v[0]), float(v[1]), float(v[2]))


@dataclass(frozen=True)
class FitResult:
    """Outcome of one curve fit: the weights in use afterwards and whether they are new."""

    weights: Weights
    ok: bool
    message: str
    n_points: int


# Bounds: both S and A decay in d (p1, p2 >= 0) towards a floor p3 that is a share or a quality
# factor (0 <= p3 <= 1.5); without the floor's bound clustered samples drift into degenerate fits.
_BOUNDS = ((0.0, 0.0, 0.0), (1e4, 2e3, 1.5))


def exp_decay_clipped(d: np.ndarray | float, p1: float, p2: float, p3: float) -> np.ndarray:
    """min(p1 exp(-p2 d) + p3, 1): S's shape where it saturates at 1 (every task selected)."""
    return np.minimum(exp_decay(d, p1, p2, p3), 1.0)


def fit_exp_decay(
    d: Sequence[float],
    y: Sequence[float],
    weights: Sequence[float] | None = None,
    last: Weights | None = None,
    max_cond: float = 1e12,
    clip_one: bool = False,
) -> FitResult:
    """Fit p1 exp(-p2 d) + p3 to (d, y) with curve_fit (bounded, weighted by `weights`).

    Returns the new weights with ok=True, or `last` with ok=False and the reason when the fit fails,
    is ill-conditioned (too few distinct d, singular or non-finite covariance) or has no `last` to keep.
    clip_one fits min(., 1) (for S, whose samples saturate at 1 for small d).
    """
    d_arr = np.asarray(d, dtype=float)
    y_arr = np.asarray(y, dtype=float)
    if d_arr.shape != y_arr.shape or d_arr.ndim != 1:
        raise ValueError(f"{d_arr.shape=} and {y_arr.shape=} but expected equal 1-D shapes")
    fallback: Weights = last if last is not None else (0.0, 0.0, float(np.mean(y_arr)) if len(y_arr) else 0.0)
    n = len(d_arr)
    if len(np.unique(np.round(d_arr, 9))) < 3:
        return FitResult(fallback, False, f"ill-conditioned: {len(np.unique(d_arr))} distinct d < 3", n)
    sigma = None
    if weights is not None:
        wt = np.asarray(weights, dtype=float)
        if wt.shape != d_arr.shape or np.any(wt <= 0):
            raise ValueError(
                f"{wt.shape=} with min {wt.min() if wt.size else None} but need positive, {d_arr.shape}"
            )
        sigma = 1.0 / np.sqrt(wt)
    # Several starts (log-linear estimate, the data's span, the last weights); keep the best weighted fit:
    # one start alone lands in shallow local minima when S falls steeply (testbed: w2 ~ 400).
    starts = [_start_loglinear(d_arr, y_arr), _start(d_arr, y_arr, None)]
    if last is not None:
        starts.append(_start(d_arr, y_arr, last))
    model = exp_decay_clipped if clip_one else exp_decay
    best, errors = None, []
    for p0 in starts:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", OptimizeWarning)
                p, pcov = curve_fit(
                    model, d_arr, y_arr, p0=p0, sigma=sigma, bounds=_BOUNDS, maxfev=5000, x_scale="jac"
                )
        except (RuntimeError, ValueError, OptimizeWarning) as exc:
            errors.append(str(exc))
            continue
        res = (y_arr - model(d_arr, *p)) / (1.0 if sigma is None else sigma)
        sse = float(np.sum(res**2))
        if best is None or sse < best[0]:
            best = (sse, p, pcov)
    if best is None:
        return FitResult(fallback, False, f"fit failed: {'; '.join(errors)}", n)
    _, p, pcov = best
    if not np.all(np.isfinite(p)) or not np.all(np.isfinite(pcov)):
        return FitResult(fallback, False, "ill-conditioned: non-finite covariance", n)
    # Conditioning of the correlation matrix: pcov itself mixes units (w1 ~ 400, w3 ~ 0.06).
    sd = np.sqrt(np.diag(pcov))
    cond = float(np.linalg.cond(pcov / np.outer(sd, sd))) if np.all(sd > 0) else math.inf
    if not cond < max_cond:
        return FitResult(fallback, False, f"ill-conditioned: cond(corr) = {cond:.3g}", n)
    return FitResult((float(p[0]), float(p[1]), float(p[2])), True, "ok", n)


def _start_loglinear(d: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """p3 just under the floor of y, then log(y - p3) = log p1 - p2 d by least squares on the
    unsaturated samples (y < 1); a fallback to `_start` when fewer than two remain."""
    hi = _BOUNDS[1]
    p3 = max(0.0, 0.95 * float(np.min(y)))
    keep = (y - p3 > 1e-6) & (y < 0.999)
    if np.count_nonzero(keep) < 2 or np.ptp(d[keep]) == 0:
        return _start(d, y, None)
    slope, icpt = np.polyfit(d[keep], np.log(y[keep] - p3), 1)
    p2 = float(min(max(-slope, 1e-3), hi[1] - 1))
    p1 = float(min(max(math.exp(min(icpt, math.log(hi[0]))), 1e-6), hi[0] - 1))  # exp overflows past ~709
    return (p1, p2, min(p3, hi[2] - 1e-6))


def _start(d: np.ndarray, y: np.ndarray, last: Weights | None) -> tuple[float, float, float]:
    """A starting point inside the bounds: the last weights, else a decay from the data's span."""
    lo, hi = _BOUNDS
    if last is not None:
        return tuple(float(min(max(v, lo[i] + 1e-9), hi[i] - 1e-9)) for i, v in enumerate(last))  # type: ignore[return-value]
    span = float(np.ptp(d)) or 1.0
    p3 = float(np.min(y))
    p2 = 3.0 / span
    p1 = max(float(np.max(y)) - p3, 1e-3) * math.exp(p2 * float(np.min(d)))
    return (min(p1, hi[0] - 1), min(p2, hi[1] - 1), p3)


def fit_quality_vs_ratio(r: Sequence[float], q: Sequence[float]) -> Weights:
    """Fit F(r) = c - a exp(-b r); returns (a, b, c). Raises RuntimeError when curve_fit fails."""

    def f(rr: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
        return c - a * np.exp(-b * rr)

    with warnings.catch_warnings():  # as few points as parameters: no covariance, which is not used here
        warnings.simplefilter("ignore", OptimizeWarning)
        p, _ = curve_fit(
            f,
            np.asarray(r, float),
            np.asarray(q, float),
            p0=(1.0, 4.0, 1.0),
            bounds=((0, 0, 0), (10, 50, 2)),
            maxfev=20000,
        )
    return (float(p[0]), float(p[1]), float(p[2]))


def fit_quadratic(u: Sequence[float], t: Sequence[float]) -> tuple[float, float, float]:
    """Least-squares t = q1 u^2 + q2 u + q3 (for O_k(r) and P_k(x) profiles); returns (q1, q2, q3)."""
    u_arr, t_arr = np.asarray(u, float), np.asarray(t, float)
    if len(np.unique(u_arr)) < 3:
        raise ValueError(f"{len(np.unique(u_arr))=} distinct points but a quadratic needs 3")
    q = np.polyfit(u_arr, t_arr, 2)
    return (float(q[0]), float(q[1]), float(q[2]))
