"""Replay a strategy over a workload in simulated time (Fig. 6); pure (workloads are plain data).

Strategies (`STRATEGIES`):
- "arbitrary" / "fixed" (Arb.V / Fixed.V): the Controller, pipelined. The DD of window t+1 runs while the
  servers execute epoch t; a step lasts max(alpha^t, beta^{t+1}) and the faster side idles. Arbitrary's DD
  scans until the servers finish (beta^{t+1} = max(alpha^t, beta^MIN)), fixed's scans |I|^m tasks.
  Both close a window once sum_k x_k^MAX tasks are selected. One initial profiling costs delta.
- "sequential" (Seq.V): no pipelining; every epoch profiles S and A on its window (cost delta), then DD,
  then execution: a step lasts delta + beta + alpha.
- "baseline" (Section 6.6): every task of a window at one r, first the smallest whose measured F meets A,
  then corrected between epochs from the observed quality (fixed_schedule.py), no DD, batches of sum x^MAX.
- "traditional": every task at r = 1, no DD, batches of sum x^MAX.
- "oracle": hindsight lower bound (oracle.py).
total_time_s excludes profiling (Table 3 lists it as "+ n x delta"); profiling_s has it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from ..controller import Controller, ControllerConfig, Observation
from ..fixed_schedule import fixed_schedule
from ..learning import profiling_plan
from ..strategies import CONTROLLED, NOT_PIPELINED, REPLAY_STRATEGIES
from ..windows import pipeline_step
from .oracle import oracle
from .replay_types import ReplayResult, Workload
from .workloads import DDState

__all__ = ["STRATEGIES", "ReplayResult", "Workload", "replay"]

STRATEGIES = REPLAY_STRATEGIES  # what the replay runs (strategies.py)


@dataclass
class _TaskMean:
    """A mean over tasks: each window adds its value once for each of the tasks it counts."""

    total: float = 0.0
    tasks: int = 0

    def add(self, value: float, tasks: int) -> None:
        self.total += value * tasks
        self.tasks += tasks

    @property
    def mean(self) -> float:
        return self.total / self.tasks if self.tasks else float("nan")


@dataclass
class _Tally:
    """The replay so far: the simulated clock and idle times (Fig. 6), the window quality over the tasks
    covered (the long-term quality A-hat), r over the tasks executed, and A-hat after each window."""

    clock: float = 0.0
    idle_srv: float = 0.0
    idle_dd: float = 0.0
    quality: _TaskMean = field(default_factory=_TaskMean)
    ratio: _TaskMean = field(default_factory=_TaskMean)
    conv: list[tuple[float, float]] = field(default_factory=list)  # (clock, A-hat so far)

    def window(self, covered: int, quality: float, n: int, r: float) -> None:
        self.quality.add(quality, covered)
        self.ratio.add(r, n)
        self.conv.append((self.clock, self.quality.mean))

    @property
    def covered(self) -> int:
        return self.quality.tasks


def _true_times(wl: Workload, x: dict[str, int], selected: list[int], r: float) -> dict[str, float]:
    fac = wl.time_factor(selected, r)
    by = {s.name: s for s in wl.servers}
    return {k: float(by[k].batch_time(v, r)) * fac for k, v in x.items()}


def _result(
    strategy: str,
    cfg: ControllerConfig,
    wl: Workload,
    t: _Tally,
    prof: float,
    epochs: int,
    ctrl: Controller | None = None,
) -> ReplayResult:
    q = t.quality.mean
    recs = ctrl.to_dicts() if ctrl else []
    errs = [r["prediction_error"] for r in recs if r["prediction_error"] is not None]
    solves = [r["plan_solve"]["solve_ms"] for r in recs]
    return ReplayResult(
        strategy,
        cfg.A,
        cfg.V,
        wl.n_tasks,
        t.clock,
        prof,
        t.ratio.tasks,
        t.ratio.mean,
        q,
        abs(q - cfg.A),
        t.idle_srv,
        t.idle_dd,
        epochs,
        t.conv,
        errs,
        recs,
        solves,
    )


def replay(
    wl: Workload,
    strategy: str,
    config: ControllerConfig | None = None,
    delta_s: float = 10.0,
    profile_per_server: int = 5,
    initial_profile: bool = True,
    quality_points: tuple[list[float], list[float]] | None = None,
    correct_baseline: bool = True,
) -> ReplayResult:
    """Run `strategy` over workload `wl`; `config` gives A, V, method, bounds (strategy is overridden).

    initial_profile=False starts the pipelined strategies from config's w0/j0 without profiling (cold start).
    quality_points: the measured F(r) points (ratios, scores) the baseline reads its r from (None: config's
    F(r) sampled); correct_baseline=False keeps the baseline's epoch-1 r (no between-epoch correction).
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"{strategy=} but expected one of {STRATEGIES}")
    cfg = config or ControllerConfig()
    if strategy in CONTROLLED:
        cfg = dataclasses.replace(cfg, strategy=strategy, dd_tasks_per_s=wl.b)
        return _controlled(wl, cfg, delta_s, profile_per_server, initial_profile)
    if strategy == "oracle":
        return oracle(wl, cfg)
    return _fixed_schedule(wl, cfg, strategy, quality_points, correct_baseline)


def _profile(
    wl: Workload, cfg: ControllerConfig, start: int, X: int, per_server: int
) -> tuple[list[float], list[float], list[float]]:
    plan = profiling_plan(cfg.d_bounds, [s.name for s in wl.servers], per_server)
    ds = sorted(d for v in plan.values() for d in v)
    share, qf = [], []
    for d in ds:
        cov, sel, _ = wl.select(start, X, d, None, DDState())
        share.append(len(sel) / max(cov, 1))
        qf.append(wl.quality(start, cov, sel, d, 1.0, DDState()) / wl.f1)
    return ds, share, qf


@dataclass(frozen=True)
class _Window:
    epoch: int
    d: float
    r: float
    start: int
    covered: int
    selected: list[int]
    before: DDState  # DD state before the window (the trace's staleness needs it)
    beta: float  # DD time of the window


def _dd(
    wl: Workload, ctrl: Controller, t: int, pos: int, X: int | None, state: DDState, cap: int
) -> tuple[_Window, DDState]:
    """Plan epoch t (P3), run the DD over the window: (_Window, DD state after)."""
    plan = ctrl.plan(t)
    cov, sel, after = wl.select(pos, plan.window_size if X is None else X, plan.d, cap, state)
    if sel:
        after = dataclasses.replace(after, last_r=plan.r)
    return _Window(t, plan.d, plan.r, pos, cov, sel, state, cov / wl.b), after


def _execute(wl: Workload, ctrl: Controller, w: _Window) -> dict[str, float]:
    """P4 for the window's selected tasks; returns the true server times."""
    asg = ctrl.assign(w.epoch, len(w.selected), window_size=w.covered)
    return _true_times(wl, asg.x, w.selected, w.r)


def _controlled(
    wl: Workload, cfg: ControllerConfig, delta_s: float, per_server: int, initial_profile: bool = True
) -> ReplayResult:
    ctrl = Controller(cfg, wl.servers, total_tasks=wl.n_tasks)
    cap = sum(s.x_max for s in wl.servers)
    tally, prof, state = _Tally(), 0.0, DDState()
    if not cfg.pipelined:
        t = 1
        while not ctrl.finished:
            ctrl.profile(t, *_profile(wl, cfg, tally.covered, cfg.seq_window, per_server))
            prof += delta_s
            w, state = _dd(wl, ctrl, t, tally.covered, None, state, cap)
            times = _execute(wl, ctrl, w)
            tally.clock += w.beta + max(times.values(), default=0.0)
            _observe(ctrl, wl, tally, w, times)
            t += 1
        return _result(cfg.strategy, cfg, wl, tally, prof, len(ctrl.records), ctrl)
    if initial_profile:
        ctrl.profile(0, *_profile(wl, cfg, 0, cfg.window_max, per_server))
        prof += delta_s
    cur, state = _dd(wl, ctrl, 1, 0, None, state, cap)
    pos = cur.covered
    tally.clock += cur.beta  # the first window: servers wait for the DD
    tally.idle_srv += cur.beta
    times = _execute(wl, ctrl, cur)
    while True:
        alpha = max(times.values(), default=0.0)
        nxt = None
        if not ctrl.finished:  # plan t+1 before observing t (Section 5.1)
            X = None
            if cfg.strategy == "arbitrary":  # the DD scans until the servers finish: beta = alpha
                X = max(1, math.floor(max(alpha, cfg.beta_min_s) * wl.b + 1e-9))
                if ctrl.window_cap is not None:  # the controller's horizon cap (short sessions)
                    X = min(X, ctrl.window_cap)
            nxt, state = _dd(wl, ctrl, cur.epoch + 1, pos, X, state, cap)
            pos += nxt.covered
        step, idle_srv, idle_dd = pipeline_step(alpha, nxt.beta) if nxt else (alpha, 0.0, 0.0)
        tally.clock += step
        tally.idle_srv += idle_srv
        tally.idle_dd += idle_dd
        _observe(ctrl, wl, tally, cur, times)
        if nxt is None:
            break
        cur, times = nxt, _execute(wl, ctrl, nxt)
    return _result(cfg.strategy, cfg, wl, tally, prof, len(ctrl.records), ctrl)


def _observe(ctrl: Controller, wl: Workload, tally: _Tally, w: _Window, times: dict[str, float]) -> None:
    q = wl.quality(w.start, w.covered, w.selected, w.d, w.r, w.before)
    ctrl.observe(w.epoch, Observation(w.covered, len(w.selected), q, times, w.beta))
    tally.window(w.covered, q, len(w.selected), w.r)


def _fixed_schedule(
    wl: Workload,
    cfg: ControllerConfig,
    strategy: str,
    points: tuple[list[float], list[float]] | None = None,
    correct: bool = True,
) -> ReplayResult:
    """``baseline`` / ``traditional``: the flow's schedule (fixed_schedule.py) driven through plan/assign/
    observe in the flow's order (baseline is pipelined: plan t+1 before observe t; traditional is not),
    every task of a window at the window's ratio in batches of sum x^MAX (min-max assignment), no DD."""
    sched = fixed_schedule(strategy, cfg.A, wl.servers, wl.n_tasks, cfg.f, cfg.r_bounds, points, correct)
    pipelined = strategy not in NOT_PIPELINED
    tally = _Tally()
    pos, epochs = 0, 0
    pending: tuple[int, Observation] | None = None  # the window planned-ahead waits to be observed
    while pos < wl.n_tasks:
        epochs += 1
        p = sched.plan(epochs)
        if pending is not None:
            sched.observe(*pending)
        n, r = min(p["window_size"], wl.n_tasks - pos), p["r"]
        x = sched.assign(epochs, n)["x"]
        sel = list(range(pos, pos + n))
        times = _true_times(wl, x, sel, r)
        tally.clock += max(times.values())
        q = wl.quality(pos, n, sel, 0.0, r, DDState(pos - 1 if pos else None, r))
        pending = (epochs, Observation(n, n, q, times))
        if not pipelined:
            sched.observe(*pending)
            pending = None
        tally.window(n, q, n, r)
        pos += n
    if pending is not None:
        sched.observe(*pending)
    return _result(strategy, cfg, wl, tally, 0.0, epochs)
