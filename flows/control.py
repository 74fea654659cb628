"""The flow's side of the controller: build ``models.controller`` objects from the inventory.

There is ONE Lyapunov controller (``edgerecon.models.controller``); this module turns the inventory into
its ``ServerModel`` list and the flow's parameters into its ``ControllerConfig``. The two comparison
strategies of Sec. 6.6 that have no controller (``baseline``: every task at the smallest r with
F(r) >= A; ``traditional``: every task at r = 1; neither runs the DD) are fixed schedules, driven through
the same plan/assign/observe calls and built from ``models`` functions (P4's exact assignment).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Any

from edgerecon.cluster.inventory import Inventory

logger = logging.getLogger(__name__)

STRATEGIES = ("arbitrary", "fixed", "sequential", "baseline", "traditional")
# Strategies that run no difference detector: every task of a window is reconstructed (paper Sec. 6.6).
NO_DD = frozenset({"baseline", "traditional"})
# Strategies without the pipeline of Fig. 6: the DD of the next window waits for this window's tasks.
NOT_PIPELINED = frozenset({"sequential", "traditional"})


def server_models(inv: Inventory) -> list[Any]:
    """One ``ServerModel`` per inventory server (its profile's h, g, o_norm; inventory's x_opt, x_max)."""
    from edgerecon.models.curves import ServerModel

    return [ServerModel(name=s.name, h=s.profile.h, g=s.profile.g, x_opt=s.x_opt, x_max=s.x_max,
                        o_norm=s.profile.o_norm) for s in inv.servers]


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
    _sum_aX: float = 0.0
    _sum_X: int = 0

    def plan(self, epoch: int) -> dict[str, Any]:
        from edgerecon.models.curves import quality_vs_ratio
        from edgerecon.models.optimizer import assign_at

        X = sum(s.x_max for s in self.servers)
        x, Z = assign_at(tuple(self.servers), X, self.r)
        p = {"epoch": epoch, "d": 0.0, "r": self.r, "window_size": X, "expected_selected": X,
             "expected_quality": float(quality_vs_ratio(self.r, _f())), "x": x, "Z": Z, "Q": 0.0}
        self.plans[epoch] = p
        return p

    def assign(self, epoch: int, n_selected: int, servers: list[str] | None = None,
               window_size: int | None = None) -> dict[str, Any]:
        from edgerecon.models.optimizer import assign_at

        live = [s for s in self.servers if servers is None or s.name in servers]
        if not live:
            raise ValueError(f"{servers=} names none of {[s.name for s in self.servers]}")
        x, Z = assign_at(tuple(live), n_selected, self.r)
        return {"epoch": epoch, "x": {s.name: x.get(s.name, 0) for s in self.servers}, "Z": Z}

    def observe(self, epoch: int, obs: Any) -> dict[str, Any]:
        q = obs.quality if obs.quality is not None else self.plans[epoch]["expected_quality"]
        self._sum_aX += q * obs.window_size
        self._sum_X += obs.window_size
        rec = {"epoch": epoch, "long_term_quality": self._sum_aX / max(1, self._sum_X), "idle_s": 0.0,
               "Q_after": 0.0}
        self.records.append(rec)
        return rec


def _f() -> Any:
    from edgerecon.models.controller import TESTBED_F

    return TESTBED_F


def make_controller(inv: Inventory, *, A: float, V: float, strategy: str, window_max: int,
                    total_tasks: int, method: str | None = None, dd_tasks_per_s: float | None = None) -> Any:
    """A controller for one session over the inventory's servers: the Lyapunov ``Controller`` for
    arbitrary/fixed/sequential, a ``FixedSchedule`` for baseline/traditional."""
    from edgerecon.models import controller as ctl

    if strategy not in STRATEGIES:
        raise ValueError(f"{strategy=} but expected one of {STRATEGIES}")
    if strategy in NO_DD:
        from edgerecon.models.curves import smallest_ratio_for_quality

        cfg = ctl.ControllerConfig()
        r = 1.0 if strategy == "traditional" else smallest_ratio_for_quality(A, cfg.f, cfg.r_bounds)
        return FixedSchedule(strategy, A, r, server_models(inv), total_tasks)
    if strategy == "sequential":
        raise ValueError("strategy 'sequential' re-profiles S and A before every epoch (Seq.V); the real "
                         "flow does not run that profiling: use it in `edgerecon replay`")
    wanted: dict[str, Any] = {"A": A, "V": V, "strategy": strategy, "window_max": window_max}
    if method:
        wanted["method"] = method
    if dd_tasks_per_s:
        wanted["dd_tasks_per_s"] = float(dd_tasks_per_s)
    names = {f.name for f in dataclasses.fields(ctl.ControllerConfig)}
    config = ctl.ControllerConfig(**{k: v for k, v in wanted.items() if k in names})
    return ctl.Controller(config, server_models(inv), total_tasks=total_tasks)
