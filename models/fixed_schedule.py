"""The comparison strategies of Section 6.6 that have no Lyapunov controller, as fixed schedules with the
controller's plan/assign/observe interface, so the real flow and the replay drive them alike (the same
code, `fixed_schedule()` builds them): ``baseline`` (every task of a window at one fixed r, the smallest
whose *measured* F meets A) and ``traditional`` (every task at r = 1); neither runs the DD. Windows are one
batch of sum_k x_k^MAX tasks, assigned by P4's exact min-max; after a server is lost, of the servers the
last assignment found alive (as the controller re-plans).

The baseline's r (Sec. 6.6: "a specific resolution that just satisfies the quality requirement", read off
F(r) of Fig. 8) comes from the profile's measured points, linearly interpolated between measured ratios
(`MeasuredCurve`), not from the concave fit: the fit is pulled up by the point F(1) = 1 (a task at r = 1
scored against its own r = 1 reference) and reads F(0.69) = 0.849 where 0.809 was measured at 0.7. The
point itself stays among the measured ones: against references made by the same pipeline at r = 1
(``edgerecon gold``) every task at r = 1 scores 1, so it is the r = 1 end of the measured range, and the
chord from the last ratio below it to it lies under a concave F (a ratio read there meets A or more).
Left out (as the earlier rule did), a scene whose F at 0.7 is below A could never get a larger r:
pose2sim_single's baseline stayed at 0.7 and ended at 0.763 for A = 0.85. Between epochs it is corrected
as a careful operator would correct a fixed-resolution run from the quality they see
(`BaselineCorrection`): no DD threshold, no optimizer, one r per window, within the measured r range.
``traditional`` stays at r = 1 (the full-resolution reference; it over-delivers A by design and is not
corrected)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .curves import quality_vs_ratio
from .optimizer import assign_at
from .strategies import FIXED_SCHEDULES
from .testbed import TESTBED_F, TESTBED_R_BOUNDS


@dataclass(frozen=True)
class MeasuredCurve:
    """F(r) as measured: the points (ratio, score), sorted by ratio, linearly interpolated between them and
    held at the end points (`quality`)."""

    ratios: tuple[float, ...]
    scores: tuple[float, ...]

    def __post_init__(self) -> None:
        r = np.asarray(self.ratios, float)
        s = np.asarray(self.scores, float)
        if r.shape != s.shape or r.ndim != 1 or r.size < 1:
            raise ValueError(f"{self.ratios=} and {self.scores=} but expected equal, non-empty lists")
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(s))) or np.any(r <= 0):
            raise ValueError(f"{self.ratios=}, {self.scores=} but expected finite scores at ratios > 0")
        if np.any(np.diff(r) <= 0):
            raise ValueError(f"{self.ratios=} but expected distinct ratios in increasing order")

    @classmethod
    def from_profile(cls, ratios: Sequence[float], scores: Sequence[float]) -> MeasuredCurve:
        """The measured points of a quality profile (any order), the r = 1 one included (the module
        docstring); a profile with no point below r = 1 says nothing of F and is refused."""
        pts = sorted((float(r), float(s)) for r, s in zip(ratios, scores, strict=True))
        if not any(r < 1.0 for r, _ in pts):
            raise ValueError(f"{ratios=}, {scores=}: no measured point below r = 1")
        return cls(tuple(p[0] for p in pts), tuple(p[1] for p in pts))

    @classmethod
    def from_fit(
        cls, f: tuple[float, float, float], r_bounds: tuple[float, float], step: float = 0.05
    ) -> MeasuredCurve:
        """A fitted F(r) sampled every `step` over r_bounds: the measurement where a workload's truth is a
        fitted curve (the replay's TestbedWorkload)."""
        lo, hi = r_bounds
        r = np.linspace(lo, hi, max(2, math.ceil((hi - lo) / step) + 1))
        return cls(tuple(float(v) for v in r), tuple(float(v) for v in quality_vs_ratio(r, f)))

    def quality(self, r: float) -> float:
        """The measured F at r: linear between measured ratios, the end point's score beyond them."""
        return float(np.interp(r, self.ratios, self.scores))

    def ratio_for(self, target: float, r_range: tuple[float, float]) -> float:
        """The smallest r in r_range whose interpolated measured F meets `target`; r_range[1] if none."""
        lo, hi = r_range
        knots = [lo] + [r for r in self.ratios if lo < r < hi] + [hi]
        if self.quality(lo) >= target:
            return float(lo)
        for a, b in itertools.pairwise(knots):
            qa, qb = self.quality(a), self.quality(b)
            if qb >= target:  # qa < target: F is linear on [a, b] (no knot inside), the crossing exact
                return float(a + (target - qa) / (qb - qa) * (b - a))
        return float(hi)

    def r_range(self, r_bounds: tuple[float, float]) -> tuple[float, float]:
        """The measured ratios' span within r_bounds (r_bounds when they do not overlap)."""
        lo, hi = max(r_bounds[0], self.ratios[0]), min(r_bounds[1], self.ratios[-1])
        return (lo, hi) if lo <= hi else r_bounds


@dataclass
class BaselineCorrection:
    """How a careful operator keeps a fixed-resolution run on A, between epochs, from the quality observed.

    Two integral steps, both on observed gaps: (1) the measured curve's bias, b += gain (observed -
    (F_meas(r) + b)) per observed window (the curve is one task's profile, the scene is every task);
    (2) the quality dialled in is what the remaining tasks owe for the session to end at A,
    (A N - sum of the windows so far, observed where known, else expected) / (tasks left), bounded to
    A +- slack. r is then the smallest measured ratio whose F_meas + b meets it, within the measured
    r range. The epoch-1 r is the plain measured-point rule (b = 0, owed = A)."""

    gain: float = 0.5
    slack: float = 0.05
    bias: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.gain <= 1 or self.slack < 0:
            raise ValueError(f"{self.gain=}, {self.slack=} but expected 0 <= gain <= 1 and slack >= 0")

    def learn(self, observed: float, measured: float) -> None:
        self.bias += self.gain * (observed - (measured + self.bias))


@dataclass
class _Window:
    size: int
    r: float
    observed: float | None = None


@dataclass
class FixedSchedule:
    """``baseline`` / ``traditional``: one r per window, no DD, one batch of sum x_max tasks per window.

    r is the initial ratio; with a `curve` (``baseline``) every plan re-reads it through `correction`."""

    strategy: str
    A: float
    r: float
    servers: list[Any]
    total_tasks: int
    plans: dict[int, Any] = field(default_factory=dict)
    records: list[dict[str, Any]] = field(default_factory=list)
    f: tuple[float, float, float] = TESTBED_F  # F(r) weights, for the expected quality without a curve
    curve: MeasuredCurve | None = None
    r_range: tuple[float, float] = TESTBED_R_BOUNDS
    correction: BaselineCorrection | None = None
    _sum_aX: float = 0.0
    _sum_X: int = 0
    _live: list[str] | None = None  # the servers of the last assignment (None: all)
    _windows: dict[int, _Window] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.strategy not in FIXED_SCHEDULES:
            raise ValueError(f"{self.strategy=} but expected one of {FIXED_SCHEDULES}")
        if self.total_tasks < 1:
            raise ValueError(f"{self.total_tasks=} but expected >= 1")

    def expected(self, r: float) -> float:
        """The quality expected of a window at r: the measured curve plus the learned bias, else F(r)."""
        if self.curve is None:
            return float(quality_vs_ratio(r, self.f))
        b = self.correction.bias if self.correction is not None else 0.0
        return float(min(max(self.curve.quality(r) + b, 0.0), 1.0))

    def owed(self) -> float:
        """The mean quality the tasks not yet planned owe for the session to end at A (A itself when none
        are left): windows observed count their quality, the others their expected one."""
        done = sum(w.size for w in self._windows.values())
        rem = self.total_tasks - done
        if rem <= 0:
            return self.A
        ws = self._windows.values()
        got = sum(w.size * (w.observed if w.observed is not None else self.expected(w.r)) for w in ws)
        return (self.A * self.total_tasks - got) / rem

    def next_ratio(self) -> float:
        """The ratio of the next window: r itself without a curve or a correction (a plain fixed schedule)."""
        if self.curve is None or self.correction is None:
            return self.r
        c = self.correction
        aim = min(max(self.owed(), self.A - c.slack), self.A + c.slack)
        return self.curve.ratio_for(aim - c.bias, self.r_range)

    def plan(self, epoch: int, arrivals: Any = None) -> dict[str, Any]:
        # `arrivals` (live capture) does not change a fixed schedule: its window waits for X tasks.
        # A server lost at the last assignment is left out until it is live again.
        live = [s for s in self.servers if self._live is None or s.name in self._live] or self.servers
        X = sum(s.x_max for s in live)
        owed = None if self.correction is None else self.owed()
        r = self.next_ratio()
        x, Z = assign_at(tuple(live), X, r)
        x = {s.name: x.get(s.name, 0) for s in self.servers}
        done = sum(w.size for w in self._windows.values())
        self._windows[epoch] = _Window(max(0, min(X, self.total_tasks - done)), r)
        p = {
            "epoch": epoch,
            "d": 0.0,
            "r": r,
            "window_size": X,
            "expected_selected": X,
            "expected_quality": self.expected(r),
            "x": x,
            "Z": Z,
            "Q": 0.0,
            "owed_quality": owed,
            "bias": None if self.correction is None else self.correction.bias,
        }
        self.plans[epoch] = p
        return p

    def assign(
        self, epoch: int, n_selected: int, servers: list[str] | None = None, window_size: int | None = None
    ) -> dict[str, Any]:
        live = [s for s in self.servers if servers is None or s.name in servers]
        if not live:
            raise ValueError(f"{servers=} names none of {[s.name for s in self.servers]}")
        self._live = [s.name for s in live]
        r = self.plans[epoch]["r"] if epoch in self.plans else self.r
        if epoch in self._windows:
            self._windows[epoch].size = int(window_size if window_size is not None else n_selected)
        # More tasks than the live servers' x_max (a server lost mid-window): extrapolate C_k beyond
        # x_max so the batch still runs, as the controller's P4 does.
        overflow = n_selected > sum(s.x_max for s in live)
        x, Z = assign_at(tuple(live), n_selected, r, extrapolate=overflow)
        x = {s.name: x.get(s.name, 0) for s in self.servers}
        return {"epoch": epoch, "x": x, "Z": Z, "live": self._live, "overflow": overflow}

    def observe(self, epoch: int, obs: Any) -> dict[str, Any]:
        plan = self.plans[epoch]
        q = obs.quality if obs.quality is not None else plan["expected_quality"]
        w = self._windows.get(epoch)
        if w is not None:
            w.size = int(obs.window_size)
            if obs.quality is not None and math.isfinite(obs.quality):
                w.observed = float(obs.quality)
                if self.correction is not None and self.curve is not None:
                    self.correction.learn(w.observed, self.curve.quality(w.r))
        self._sum_aX += q * obs.window_size
        self._sum_X += obs.window_size
        rec = {
            "epoch": epoch,
            "r": plan["r"],
            "predicted_quality": plan["expected_quality"],
            "observed_quality": obs.quality,
            "long_term_quality": self._sum_aX / max(1, self._sum_X),
            "idle_s": 0.0,
            "Q_after": 0.0,
        }
        self.records.append(rec)
        return rec


def schedule_ratio(
    strategy: str,
    A: float,
    f: tuple[float, float, float],
    r_bounds: tuple[float, float] = TESTBED_R_BOUNDS,
    curve: MeasuredCurve | None = None,
) -> float:
    """The epoch-1 r of a fixed schedule: 1 for ``traditional``; for ``baseline`` the smallest r whose
    measured F meets A (Sec. 6.6), from `curve` (default: F(r) sampled, `MeasuredCurve.from_fit`)."""
    if strategy not in FIXED_SCHEDULES:
        raise ValueError(f"{strategy=} but expected one of {FIXED_SCHEDULES}")
    if strategy == "traditional":
        return 1.0
    c = curve if curve is not None else MeasuredCurve.from_fit(f, r_bounds)
    return c.ratio_for(A, c.r_range(r_bounds))


def fixed_schedule(
    strategy: str,
    A: float,
    servers: Sequence[Any],
    total_tasks: int,
    f: tuple[float, float, float],
    r_bounds: tuple[float, float],
    points: tuple[Sequence[float], Sequence[float]] | None = None,
    correct: bool = True,
) -> FixedSchedule:
    """The schedule the flow and the replay both run. ``points``: the quality profile's (ratios, scores)
    (None: F(r) sampled); ``correct``: the between-epoch correction of ``baseline`` (False: r stays)."""
    if strategy not in FIXED_SCHEDULES:
        raise ValueError(f"{strategy=} but expected one of {FIXED_SCHEDULES}")
    if strategy == "traditional":
        return FixedSchedule(strategy, A, 1.0, list(servers), total_tasks, f=f)
    curve = MeasuredCurve.from_profile(*points) if points is not None else MeasuredCurve.from_fit(f, r_bounds)
    rng = curve.r_range(r_bounds)
    r = curve.ratio_for(A, rng)
    return FixedSchedule(
        strategy,
        A,
        r,
        list(servers),
        total_tasks,
        f=f,
        curve=curve,
        r_range=rng,
        correction=BaselineCorrection() if correct else None,
    )
