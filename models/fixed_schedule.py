"""The comparison strategies of Section 6.6 that have no Lyapunov controller, as fixed schedules with the
controller's plan/assign/observe interface, so the real flow drives them like the controller:
``baseline`` (every task at the smallest r with F(r) >= A) and ``traditional`` (every task at r = 1);
neither runs the DD. Windows are one batch of sum_k x_k^MAX tasks, assigned by P4's exact min-max; after
a server is lost, of the servers the last assignment found alive (as the controller re-plans)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .curves import quality_vs_ratio, smallest_ratio_for_quality
from .optimizer import assign_at
from .strategies import FIXED_SCHEDULES
from .testbed import TESTBED_F, TESTBED_R_BOUNDS


def schedule_ratio(
    strategy: str, A: float, f: tuple[float, float, float], r_bounds: tuple[float, float] = TESTBED_R_BOUNDS
) -> float:
    """The constant r of a fixed schedule: 1 for ``traditional``, the smallest r with F(r) >= A for
    ``baseline`` (Sec. 6.6)."""
    if strategy not in FIXED_SCHEDULES:
        raise ValueError(f"{strategy=} but expected one of {FIXED_SCHEDULES}")
    return 1.0 if strategy == "traditional" else smallest_ratio_for_quality(A, f, r_bounds)


@dataclass
class FixedSchedule:
    """``baseline`` / ``traditional``: constant r, no DD, one batch of sum x_max tasks per window."""

    strategy: str
    A: float
    r: float
    servers: list[Any]
    total_tasks: int
    plans: dict[int, Any] = field(default_factory=dict)
    records: list[dict[str, Any]] = field(default_factory=list)
    f: tuple[float, float, float] = TESTBED_F  # F(r) weights, for the expected quality
    _sum_aX: float = 0.0
    _sum_X: int = 0
    _live: list[str] | None = None  # the servers of the last assignment (None: all)

    def plan(self, epoch: int, arrivals: Any = None) -> dict[str, Any]:
        # `arrivals` (live capture) does not change a fixed schedule: its window waits for X tasks.
        # A server lost at the last assignment is left out until it is live again.
        live = [s for s in self.servers if self._live is None or s.name in self._live] or self.servers
        X = sum(s.x_max for s in live)
        x, Z = assign_at(tuple(live), X, self.r)
        x = {s.name: x.get(s.name, 0) for s in self.servers}
        p = {
            "epoch": epoch,
            "d": 0.0,
            "r": self.r,
            "window_size": X,
            "expected_selected": X,
            "expected_quality": float(quality_vs_ratio(self.r, self.f)),
            "x": x,
            "Z": Z,
            "Q": 0.0,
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
        # More tasks than the live servers' x_max (a server lost mid-window): extrapolate C_k beyond
        # x_max so the batch still runs, as the controller's P4 does.
        overflow = n_selected > sum(s.x_max for s in live)
        x, Z = assign_at(tuple(live), n_selected, self.r, extrapolate=overflow)
        x = {s.name: x.get(s.name, 0) for s in self.servers}
        return {"epoch": epoch, "x": x, "Z": Z, "live": self._live, "overflow": overflow}

    def observe(self, epoch: int, obs: Any) -> dict[str, Any]:
        q = obs.quality if obs.quality is not None else self.plans[epoch]["expected_quality"]
        self._sum_aX += q * obs.window_size
        self._sum_X += obs.window_size
        rec = {
            "epoch": epoch,
            "long_term_quality": self._sum_aX / max(1, self._sum_X),
            "idle_s": 0.0,
            "Q_after": 0.0,
        }
        self.records.append(rec)
        return rec
