"""The Lyapunov controller of Section 5: one object per capture session.

The real flow and the replay drive it identically. Per epoch t (Fig. 6, Section 5.4):

    plan(t)                      before the DD of window t: P3 in advance (Q uses the *expected* quality
                                 of epoch t-1, whose results are not in yet); d, r, window size X^t
    assign(t, n, servers=None)   after the DD of window t selected n tasks: P4 over the live servers
                                 (may be called again for the same t with fewer servers)
    observe(t, obs)              when epoch t's results are in: corrects Q with the observed quality,
                                 refits S and A, returns the epoch's record

Pipelined strategies ("arbitrary", "fixed") may plan t+1 before observing t, but not before t-1 is
observed; "sequential" (no pipelining, Seq.V) needs observe(t-1) and a fresh `profile(t, ...)` before
plan(t). Any other order raises ControllerOrderError naming what is missing.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

from edgerecon.tasks.errors import EdgereconError

from .curves import ServerModel, Weights, quality_vs_ratio, selected_share
from .learning import CurveLearner
from .optimizer import METHODS, P3Problem, P4Problem, SolveResult, solve
from .queue import VirtualQueue
from .windows import policy_for

logger = logging.getLogger(__name__)

STRATEGIES = ("arbitrary", "fixed", "sequential")

# The authors' weights (testbed_profile.toml), the starting point before any profiling.
TESTBED_W: Weights = (433.2065980970387, 408.7275458459142, 0.05795142659749864)
TESTBED_J: Weights = (0.27063058434591275, 11.464543751691759, 0.7587960488106064)
TESTBED_F: Weights = (1.3690845352745729, 4.812264580079275, 0.956047986254025)


class ControllerOrderError(EdgereconError):
    """plan/assign/observe/profile called out of the order the module docstring gives."""


@dataclass(frozen=True)
class ControllerConfig:
    A: float = 0.85
    V: float = 3.0
    strategy: str = "arbitrary"
    window_max: int = 50  # |I|^m of Fixed.V; the first window of Arb.V
    seq_window: int = 100  # Seq.V window: 2000 tasks in 20 epochs (Table 3: 20 x delta)
    beta_min_s: float = 4.0
    dd_tasks_per_s: float = 5.0  # b
    d_bounds: tuple[float, float] = (0.005, 0.08)
    r_bounds: tuple[float, float] = (0.2, 0.95)
    method: str = "gekko"
    w0: Weights = TESTBED_W
    j0: Weights = TESTBED_J
    f: Weights = TESTBED_F
    forgetting: float = 0.85  # observation weight per epoch of age (learning.py)
    anchor_weight: float = 1.0  # weight of each profiling sample in every refit
    clip_s: bool = False  # fit S as min(., 1) (flat where saturated: often singular)
    refit: bool = True  # refit S and A from observations (Section 5.2); False keeps the profiled weights

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise ValueError(f"{self.strategy=} but expected one of {STRATEGIES}")
        if self.method not in METHODS:
            raise ValueError(f"{self.method=} but expected one of {METHODS}")
        if not 0 < self.A <= 1 or self.V < 0:
            raise ValueError(f"{self.A=}, {self.V=} but expected 0 < A <= 1 and V >= 0")

    @property
    def pipelined(self) -> bool:
        return self.strategy != "sequential"


@dataclass(frozen=True)
class SolveInfo:
    method: str
    success: bool
    status: str
    message: str
    solve_ms: float
    fallback: str | None = None  # why "exact" replaced the configured method


@dataclass(frozen=True)
class Plan:
    epoch: int
    d: float
    r: float
    window_size: int  # tasks the DD should cover
    expected_selected: int
    expected_quality: float
    x: dict[str, int]
    Z: float
    Q: float
    objective: float
    solve: SolveInfo
    note: str = ""


@dataclass(frozen=True)
class Assignment:
    epoch: int
    n_selected: int
    window_size: int
    servers: list[str]
    x: dict[str, int]
    Z: float
    solve: SolveInfo
    overflow: bool = False  # more tasks than the live servers' x_max: limits lifted, times extrapolated


@dataclass(frozen=True)
class Observation:
    window_size: int
    n_selected: int
    quality: float | None  # observed mean quality of the window; None: no reference, expected is used
    server_times: dict[str, float] = field(default_factory=dict)
    dd_time_s: float = 0.0


@dataclass(frozen=True)
class EpochRecord:
    epoch: int
    strategy: str
    d: float
    r: float
    window_planned: int
    window_size: int
    n_selected: int
    n_skipped: int
    expected_selected: int
    x: dict[str, int]
    Z_planned: float
    Z_assigned: float
    alpha_s: float  # observed max server time
    dd_time_s: float
    idle_s: float  # |beta^t - alpha^{t-1}| (pipelined), 0 for sequential
    server_times: dict[str, float]
    predicted_quality: float
    observed_quality: float | None
    prediction_error: float | None
    Q_plan: float
    Q_after: float
    long_term_quality: float
    fit_S: str
    fit_A: str
    w: Weights
    j: Weights
    plan_solve: SolveInfo
    assign_solve: SolveInfo
    overflow: bool


class Controller:
    """Plans d, r, x per epoch for one session; see the module docstring for the call order."""

    def __init__(
        self, config: ControllerConfig, servers: Sequence[ServerModel], total_tasks: int | None = None
    ):
        if not servers:
            raise ValueError("a controller needs at least one server")
        names = [s.name for s in servers]
        if len(set(names)) != len(names):
            raise ValueError(f"server names {names} are not unique")
        if total_tasks is not None and total_tasks < 1:
            raise ValueError(f"{total_tasks=} but expected >= 1")
        self.config = config
        self.servers = {s.name: s for s in servers}
        self.total_tasks = total_tasks
        self.policy = policy_for(config.strategy, config.window_max, config.beta_min_s, config.seq_window)
        self.queue = VirtualQueue(config.A)
        self.S = CurveLearner(
            config.w0, config.forgetting, config.anchor_weight, clip_one=config.clip_s, share=True
        )
        self.Aq = CurveLearner(config.j0, config.forgetting, config.anchor_weight)
        self.S.anchor_prior(config.d_bounds)
        self.Aq.anchor_prior(config.d_bounds)
        self.plans: dict[int, Plan] = {}
        self.assignments: dict[int, Assignment] = {}
        self.records: list[EpochRecord] = []
        self._profiled: set[int] = set()
        self._fit_msgs: tuple[str, str] = ("prior", "prior")

    # ------------------------------------------------------------ state

    @property
    def covered(self) -> int:
        """Tasks covered by the windows of the epochs assigned so far."""
        return sum(a.window_size for a in self.assignments.values())

    @property
    def remaining(self) -> int | None:
        return None if self.total_tasks is None else self.total_tasks - self.covered

    @property
    def finished(self) -> bool:
        return self.remaining is not None and self.remaining <= 0

    @property
    def last_observed(self) -> int:
        return len(self.records)

    # ------------------------------------------------------------ profiling

    def profile(
        self, epoch: int, d: Sequence[float], share: Sequence[float], quality_factor: Sequence[float]
    ) -> str:
        """Fit S and A on profiling samples (s and a at r = 1 per threshold d; Section 5.2).

        Pipelined strategies profile once with epoch=0 before plan(1); sequential re-profiles before
        every plan(t) with epoch=t and forgets all earlier samples. Returns the fit status.
        """
        if epoch in self.plans:
            raise ControllerOrderError(f"profile({epoch}) after plan({epoch})")
        fs = self.S.profile(d, share, replace=not self.config.pipelined)
        fa = self.Aq.profile(d, quality_factor, replace=not self.config.pipelined)
        self._profiled.add(epoch)
        self._fit_msgs = (fs.message, fa.message)
        return f"S: {fs.message}; A: {fa.message}"

    # ------------------------------------------------------------ plan (P3)

    def plan(self, epoch: int) -> Plan:
        """Solve P3 for epoch `epoch` before its DD runs; returns d, r, window size and expected x."""
        self._check_plan(epoch)
        prev = self.assignments.get(epoch - 1)
        remaining = self.remaining if self.remaining is not None else 10**9
        alpha = prev.Z if prev is not None else None
        X = self.policy.next_window(alpha, self.config.dd_tasks_per_s, remaining)
        if X < 1:
            raise ControllerOrderError(f"plan({epoch}): no tasks remain of {self.total_tasks}")
        Q = self.queue.value(before=epoch)
        note = ""
        res = self._solve_p3(X, Q, start=self.plans.get(epoch - 1))
        if res[0].status == "infeasible":
            # S(d_max) X exceeds what the servers take in one batch: shrink the window until C1 fits.
            cap = sum(s.x_max for s in self.servers.values())
            s_lo = float(selected_share(self.config.d_bounds[1], self.S.weights))
            X2 = max(1, min(X, math.floor(cap / max(s_lo, 1e-9))))
            note = f"window {X} -> {X2}: S(d_max) X exceeded sum x_max = {cap}"
            X = X2
            res = self._solve_p3(X, Q, start=None)
        sr, info = res
        dec = sr.decision
        if dec is None or dec.d is None or dec.expected_quality is None:
            raise EdgereconError(f"plan({epoch}): P3 unsolved for window {X}: {sr.message}")
        plan = Plan(
            epoch,
            dec.d,
            dec.r,
            X,
            dec.n_selected,
            dec.expected_quality,
            dict(dec.x),
            dec.Z,
            Q,
            sr.objective,
            info,
            note,
        )
        self.plans[epoch] = plan
        self.queue.push(epoch, X, dec.expected_quality)
        return plan

    def _solve_p3(self, X: int, Q: float, start: Plan | None) -> tuple[SolveResult, SolveInfo]:
        c = self.config
        p = P3Problem(
            tuple(self.servers.values()),
            X,
            Q,
            c.V,
            c.A,
            self.S.weights,
            self.Aq.weights,
            c.f,
            c.d_bounds,
            c.r_bounds,
        )
        return self._solve(p, None)

    def _solve(self, p: P3Problem | P4Problem, start) -> tuple[SolveResult, SolveInfo]:
        """Solve with the configured method; on GEKKO failure fall back to exact and say why."""
        res = solve(p, self.config.method, start)
        fallback = None
        if not res.success and self.config.method != "exact":
            fallback = f"{res.method} {res.status}: {res.message}"
            logger.info("falling back to exact: %s", fallback)
            res = solve(p, "exact")
        return res, SolveInfo(res.method, res.success, res.status, res.message, res.solve_ms, fallback)

    def _check_plan(self, epoch: int) -> None:
        expected = len(self.plans) + 1
        if epoch != expected:
            raise ControllerOrderError(f"plan({epoch}) but the next epoch to plan is {expected}")
        if epoch > 1 and epoch - 1 not in self.assignments:
            raise ControllerOrderError(f"plan({epoch}) before assign({epoch - 1})")
        need = epoch - 2 if self.config.pipelined else epoch - 1
        if need >= 1 and self.last_observed < need:
            raise ControllerOrderError(f"plan({epoch}) before observe({need}) ({self.config.strategy})")
        if not self.config.pipelined and epoch not in self._profiled:
            raise ControllerOrderError(f"plan({epoch}): sequential needs profile({epoch}, ...) first")

    # ------------------------------------------------------------ assign (P4)

    def assign(
        self,
        epoch: int,
        n_selected: int,
        servers: Sequence[str] | None = None,
        window_size: int | None = None,
    ) -> Assignment:
        """Solve P4: assign the n tasks the DD selected in window `epoch` to the named live servers.

        window_size: tasks the DD actually covered (default: the plan's). Callable again for the same
        epoch (e.g. after a worker is lost) until observe(epoch).
        """
        if epoch not in self.plans:
            raise ControllerOrderError(f"assign({epoch}) before plan({epoch})")
        if epoch <= self.last_observed:
            raise ControllerOrderError(f"assign({epoch}) after observe({epoch})")
        plan = self.plans[epoch]
        names = list(self.servers) if servers is None else list(servers)
        unknown = [n for n in names if n not in self.servers]
        if not names or unknown:
            raise ValueError(f"{servers=} but expected a non-empty subset of {list(self.servers)}")
        X = plan.window_size if window_size is None else int(window_size)
        if not 0 <= n_selected <= max(X, 1) or X < 0:
            raise ValueError(f"{n_selected=} with {window_size=} but expected 0 <= n_selected <= window")
        live = tuple(self.servers[n] for n in names)
        overflow = n_selected > sum(s.x_max for s in live)
        if overflow:  # lift x_max so the batch still runs; C_k is extrapolated beyond x_max
            live = tuple(
                ServerModel(s.name, s.h, s.g, s.x_opt, max(s.x_max, n_selected), s.o_norm) for s in live
            )
        res, info = self._solve(P4Problem(live, n_selected, plan.r, self.config.V), None)
        if res.decision is None:
            raise EdgereconError(f"assign({epoch}): P4 unsolved: {res.message}")
        x = {n: res.decision.x.get(n, 0) for n in self.servers}
        a = Assignment(epoch, n_selected, X, names, x, res.decision.Z, info, overflow)
        self.assignments[epoch] = a
        self.queue.push(epoch, X, plan.expected_quality)
        return a

    # ------------------------------------------------------------ observe

    def observe(self, epoch: int, obs: Observation) -> EpochRecord:
        """Record epoch's results: correct Q with the observed quality, refit S and A; returns the record."""
        if epoch != self.last_observed + 1:
            raise ControllerOrderError(
                f"observe({epoch}) but the next epoch to observe is {self.last_observed + 1}"
            )
        if epoch not in self.assignments:
            raise ControllerOrderError(f"observe({epoch}) before assign({epoch})")
        if obs.window_size < 0 or not 0 <= obs.n_selected <= max(obs.window_size, 1):
            raise ValueError(f"{obs.window_size=}, {obs.n_selected=} but expected 0 <= n_selected <= window")
        if obs.quality is not None and not math.isfinite(obs.quality):
            raise ValueError(f"{obs.quality=} but expected a finite number or None")
        plan, asg = self.plans[epoch], self.assignments[epoch]
        q_used = plan.expected_quality if obs.quality is None else float(obs.quality)
        self.queue.correct(epoch, q_used, window=obs.window_size)
        fit_s, fit_a = self._refit(epoch, plan, obs)
        alpha = max(obs.server_times.values(), default=0.0)
        prev = self.records[-1] if self.records else None
        idle = abs(obs.dd_time_s - prev.alpha_s) if (prev is not None and self.config.pipelined) else 0.0
        err = None if obs.quality is None else abs(plan.expected_quality - obs.quality)
        rec = EpochRecord(
            epoch=epoch,
            strategy=self.config.strategy,
            d=plan.d,
            r=plan.r,
            window_planned=plan.window_size,
            window_size=obs.window_size,
            n_selected=obs.n_selected,
            n_skipped=obs.window_size - obs.n_selected,
            expected_selected=plan.expected_selected,
            x=dict(asg.x),
            Z_planned=plan.Z,
            Z_assigned=asg.Z,
            alpha_s=alpha,
            dd_time_s=obs.dd_time_s,
            idle_s=idle,
            server_times=dict(obs.server_times),
            predicted_quality=plan.expected_quality,
            observed_quality=obs.quality,
            prediction_error=err,
            Q_plan=plan.Q,
            Q_after=self.queue.value(before=epoch + 1),
            long_term_quality=self.queue.long_term_quality(),
            fit_S=fit_s,
            fit_A=fit_a,
            w=self.S.weights,
            j=self.Aq.weights,
            plan_solve=plan.solve,
            assign_solve=asg.solve,
            overflow=asg.overflow,
        )
        self.records.append(rec)
        return rec

    def _refit(self, epoch: int, plan: Plan, obs: Observation) -> tuple[str, str]:
        if not self.config.pipelined or not self.config.refit:  # Seq.V profiles instead
            return self._fit_msgs
        if obs.window_size > 0:
            self.S.add(epoch, plan.d, obs.n_selected / obs.window_size)
        if obs.quality is not None:
            fr = float(quality_vs_ratio(plan.r, self.config.f))
            if fr > 0:
                self.Aq.add(epoch, plan.d, obs.quality / fr)  # Eq. 1: A(d) = a / F(r)
        fs, fa = self.S.refit(epoch), self.Aq.refit(epoch)
        return (
            fs.message if fs.ok else f"kept last weights: {fs.message}",
            fa.message if fa.ok else f"kept last weights: {fa.message}",
        )

    # ------------------------------------------------------------ summary

    def long_term_quality(self) -> float:
        return self.queue.long_term_quality()

    def to_dicts(self) -> list[dict]:
        """The records as plain dicts (JSON-able)."""
        return [asdict(r) for r in self.records]
