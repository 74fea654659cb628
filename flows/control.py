"""The flow's side of the controller: build ``models.controller`` objects from the inventory.

There is ONE Lyapunov controller (``edgerecon.models.controller``); this module turns the inventory into
its ``ServerModel`` list and the flow's parameters into its ``ControllerConfig``. The two comparison
strategies of Sec. 6.6 that have no controller (``baseline``: every task of a window at one r, the
smallest whose measured F meets A, corrected between epochs from the observed quality; ``traditional``:
every task at r = 1; neither runs the DD) are ``models.fixed_schedule`` objects, driven through the same
plan/assign/observe calls.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from typing import Any, Protocol

from edgerecon.cluster.inventory import Inventory
from edgerecon.models.controller import Controller
from edgerecon.models.curves import ServerModel
from edgerecon.models.fixed_schedule import FixedSchedule
from edgerecon.models.strategies import FIXED_SCHEDULES, FLOW_STRATEGIES
from edgerecon.models.strategies import NOT_PIPELINED as _NOT_PIPELINED

logger = logging.getLogger(__name__)

STRATEGIES = FLOW_STRATEGIES  # the names live in models/strategies.py
# Strategies that run no difference detector: every task of a window is reconstructed (paper Sec. 6.6).
NO_DD = frozenset(FIXED_SCHEDULES)
# Strategies without the pipeline of Fig. 6: the DD of the next window waits for this window's tasks.
NOT_PIPELINED = frozenset(_NOT_PIPELINED)


def server_models(inv: Inventory) -> list[ServerModel]:
    """One ``ServerModel`` per inventory server (its profile's h, g, o_norm; inventory's x_opt, x_max)."""
    return list(inv.server_models())


def measured_points(quality_profile: dict[str, Any] | None) -> tuple[list[float], list[float]] | None:
    """The quality profile's measured (ratios, scores) when it measured any (None: no profile, a cached one
    without them, or only the self-reference F(1) = 1 left); the baseline reads its r from them."""
    if not quality_profile or not quality_profile.get("ratios"):
        return None
    ratios = [float(r) for r in quality_profile["ratios"]]
    scores = [float(s) for s in quality_profile.get("fscores") or []]
    if len(scores) != len(ratios) or not any(r < 1.0 or s < 1.0 for r, s in zip(ratios, scores, strict=True)):
        return None
    return ratios, scores


class Controlling(Protocol):
    """What the flow needs of a session's controller (``models.controller.Controller``, the paper's, or
    ``models.fixed_schedule.FixedSchedule``, the baselines'): P3 in advance, P4 on the DD's selection, the
    observation of a window. Their results are dataclasses or dicts (``flows.state.plain`` reads both).
    What only the paper's controller has (its ``config``, ``models()``, ``summary()``, ``assignments``) the
    flow reads where present."""

    def plan(self, epoch: int, arrivals: Any = None) -> Any: ...

    def assign(
        self,
        epoch: int,
        n_selected: int,
        servers: Sequence[str] | None = None,
        window_size: int | None = None,
    ) -> Any: ...

    def observe(self, epoch: int, obs: Any) -> Any: ...


def make_controller(
    inv: Inventory,
    *,
    A: float,
    V: float,
    strategy: str,
    window_max: int,
    total_tasks: int | None,
    method: str | None = None,
    dd_tasks_per_s: float | None = None,
    f: tuple[float, float, float] | None = None,
    quality_points: tuple[list[float], list[float]] | None = None,
) -> Controller | FixedSchedule:
    """A controller for one session over the inventory's servers: the Lyapunov ``Controller`` for
    arbitrary/fixed/sequential, a ``FixedSchedule`` for baseline/traditional. ``f``: the scene's fitted
    F(r) weights (a, b, c), else the controller's prior. ``total_tasks``: the session's length; None (a live
    session that does not announce it) only for the Controller, which then plans without its horizon.
    ``quality_points``: the quality profile's measured (ratios, scores), which ``baseline`` reads its r from
    (None: F(r) sampled)."""
    from edgerecon.models import controller as ctl

    if strategy not in STRATEGIES:
        raise ValueError(f"{strategy=} but expected one of {STRATEGIES}")
    if strategy in NO_DD:
        from edgerecon.models.fixed_schedule import fixed_schedule

        if total_tasks is None:
            raise ValueError(f"{strategy=} is a fixed schedule: it needs total_tasks, the session's length")
        cfg = ctl.ControllerConfig() if f is None else ctl.ControllerConfig(f=f)
        # the replay's schedule too: r from the measured points, corrected between epochs
        servers = server_models(inv)
        return fixed_schedule(strategy, A, servers, total_tasks, cfg.f, cfg.r_bounds, quality_points)
    if strategy == "sequential":
        raise ValueError(
            "strategy 'sequential' re-profiles S and A before every epoch (Seq.V); the real "
            "flow does not run that profiling: use it in `edgerecon replay`"
        )
    wanted: dict[str, Any] = {"A": A, "V": V, "strategy": strategy, "window_max": window_max}
    if method:
        wanted["method"] = method
    if dd_tasks_per_s:
        wanted["dd_tasks_per_s"] = float(dd_tasks_per_s)
    if f is not None:
        wanted["f"] = tuple(f)
    names = {f.name for f in dataclasses.fields(ctl.ControllerConfig)}
    config = ctl.ControllerConfig(**{k: v for k, v in wanted.items() if k in names})
    return ctl.Controller(config, server_models(inv), total_tasks=total_tasks)
