"""Run-time weight updates of S(d; w) and A(d; j) (Section 5.2).

Initial profiling splits [d_min, d_max] into partitions shared among the K servers (`profiling_plan`);
its samples become *anchors*. Every observed epoch adds one sample (d^t, s^t) for S and (d^t, a^t / F(r^t))
for A (Eq. 1 read backwards). Refits weigh an observation `age` epochs old by `forgetting ** age`
(exponential forgetting: content drifts, Fig. 7) and each profiling anchor by a constant `anchor_weight`,
so the curve keeps its shape over the whole d range even when recent epochs cluster around one d. Without
profiling, the prior weights enter as epoch-0 samples and fade like any other observation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .curves import FitResult, Weights, exp_decay, fit_exp_decay


def profiling_plan(
    d_bounds: tuple[float, float], servers: Sequence[str], per_server: int = 2
) -> dict[str, list[float]]:
    """Split [d_min, d_max] into K * per_server thresholds and deal them out to the servers in turn.

    The partition is geometric: S(d) falls from 1 to its floor at small d (testbed: by d ~ 0.03), so a
    linear split would put most profiling runs on the flat tail.
    """
    if not servers or per_server < 1:
        raise ValueError(f"{servers=}, {per_server=} but need at least one server and one threshold each")
    n = max(3, len(servers) * per_server)
    ds = np.geomspace(max(d_bounds[0], 1e-4), d_bounds[1], n)
    plan: dict[str, list[float]] = {s: [] for s in servers}
    for i, d in enumerate(ds):
        plan[servers[i % len(servers)]].append(float(d))
    return plan


@dataclass
class CurveLearner:
    """Weights of one exponential-decay curve, refitted from anchors and forgotten observations."""

    weights: Weights
    forgetting: float = 0.85
    anchor_weight: float = 1.0
    clip_one: bool = False  # fit min(., 1)
    share: bool = False  # the curve is a share (S): its prior samples are capped at 1
    anchors: list[tuple[float, float]] = field(default_factory=list)
    observations: list[tuple[int, float, float]] = field(default_factory=list)
    last_fit: FitResult | None = None

    def __post_init__(self) -> None:
        if not 0 < self.forgetting <= 1 or self.anchor_weight <= 0:
            raise ValueError(
                f"{self.forgetting=}, {self.anchor_weight=} but need 0 < forgetting <= 1, anchor > 0"
            )

    def anchor_prior(self, d_bounds: tuple[float, float], n: int = 8) -> None:
        """Seed with the current weights at n thresholds, as observations of epoch 0: without profiling
        the prior shapes the first fits and then fades with the forgetting factor like any old sample."""
        ds = np.linspace(d_bounds[0], d_bounds[1], n)
        ys = np.minimum(exp_decay(ds, *self.weights), 1.0) if self.share else exp_decay(ds, *self.weights)
        self.observations = [(0, float(d), float(y)) for d, y in zip(ds, ys, strict=True)] + [
            o for o in self.observations if o[0] != 0
        ]

    def profile(self, d: Sequence[float], y: Sequence[float], replace: bool = False) -> FitResult:
        """Fit on profiling samples; they become the anchors. `replace` also drops all observations."""
        if len(d) != len(y):
            raise ValueError(f"{len(d)=} but {len(y)=}")
        if replace:
            self.observations.clear()
        res = fit_exp_decay(d, y, last=self.weights, clip_one=self.clip_one)
        self.last_fit = res
        if res.ok:
            self.weights = res.weights
            self.anchors = list(zip(map(float, d), map(float, y), strict=True))
        return res

    def add(self, epoch: int, d: float, y: float) -> None:
        self.observations.append((int(epoch), float(d), float(y)))

    def refit(self, epoch: int) -> FitResult:
        """Refit from anchors and observations as of `epoch`; keeps the last weights when the fit fails."""
        pts = [(d, y, self.anchor_weight) for d, y in self.anchors]
        pts += [(d, y, self.forgetting ** max(epoch - e, 0)) for e, d, y in self.observations]
        pts = [p for p in pts if p[2] > 1e-6]
        if not pts:
            res = FitResult(self.weights, False, "no samples", 0)
        else:
            d, y, wt = zip(*pts, strict=True)
            res = fit_exp_decay(d, y, weights=wt, last=self.weights, clip_one=self.clip_one)
        self.last_fit = res
        if res.ok:
            self.weights = res.weights
        return res

    def predict(self, d: float) -> float:
        return float(exp_decay(d, *self.weights))
