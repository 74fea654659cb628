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

import dataclasses
import logging
import math
import statistics
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from . import optimizer  # the solver front end: the P3/P4 types and `solve` (as scipy.optimize)
from .curves import ServerModel, Weights, fit_quality_vs_ratio, quality_factor, quality_vs_ratio
from .defaults import DEFAULT_A, DEFAULT_V
from .errors import EdgereconError
from .learning import CurveLearner
from .queue import VirtualQueue
from .strategies import CONTROLLED
from .testbed import TESTBED_B, TESTBED_D_BOUNDS, TESTBED_F, TESTBED_J, TESTBED_R_BOUNDS, TESTBED_W
from .windows import ArbitraryWindow, Arrivals, LiveWindow, live_window, policy_for

logger = logging.getLogger(__name__)

STRATEGIES = CONTROLLED  # what the Controller runs (strategies.py)


class ControllerOrderError(EdgereconError):
    """plan/assign/observe/profile called out of the order the module docstring gives."""


@dataclass(frozen=True)
class ControllerConfig:
    A: float = DEFAULT_A
    V: float = DEFAULT_V
    strategy: str = "arbitrary"
    window_max: int = 50  # |I|^m of Fixed.V; the first window of Arb.V
    seq_window: int = 100  # Seq.V window: 2000 tasks in 20 epochs (Table 3: 20 x delta)
    beta_min_s: float = 4.0
    dd_tasks_per_s: float = TESTBED_B  # b
    d_bounds: tuple[float, float] = TESTBED_D_BOUNDS
    r_bounds: tuple[float, float] = TESTBED_R_BOUNDS
    method: str = "gekko"
    w0: Weights = TESTBED_W  # the authors' weights (testbed.py): the start before any profiling
    j0: Weights = TESTBED_J
    f: Weights = TESTBED_F
    forgetting: float = 0.85  # observation weight per epoch of age (learning.py)
    anchor_weight: float = 1.0  # weight of each profiling sample in every refit
    clip_s: bool = False  # fit S as min(., 1) (flat where saturated: often singular)
    refit: bool = True  # refit S and A from observations (Section 5.2); False keeps the profiled weights
    # Horizon-aware quality floor (models/README.md): with total_tasks known, P3 also requires
    # A(d) F(r) >= the quality the remaining tasks still owe. False: the paper's P3 alone.
    horizon: bool = True
    # ... and the windows cover at most ceil(N / horizon_epochs) tasks, so a short session has epochs
    # whose observations still reach later plans (with pipelining, plan t+2 sees observe t)
    horizon_epochs: int = 8
    horizon_min_window: int = 5  # ... but never below this many tasks (tiny sessions stay few epochs)
    # ... and the floor never asks a window for more than A + horizon_slack: a deficit that only a few
    # last tasks could repay (at r near 1) is not forced onto them (models/README.md, item 13).
    horizon_slack: float = 0.05
    # ... and it is an end-game rule, not a per-window floor (issue 22): P3 is the paper's, V included,
    # while the deficit stays repayable, D^{t+1} <= horizon_budget min(best - A, horizon_slack) (N - covered
    # after the window); the floor is the least quality that keeps it so, and at the session's last window
    # it is A_owed. None: the per-window floor A(d) F(r) >= A_owed of every P3 (V then takes no part).
    horizon_budget: float | None = 0.25
    # ... and the queue starts from a place-holder backlog Q^0 (issue 22): the least Q at which epoch 1's P3
    # plans A, so the price of quality Q / V starts where C4 needs it instead of at 0 (which plans r_min
    # and runs up a deficit of the order of V before Q has grown). Eq. 3 then runs from Q^0.
    horizon_placeholder: bool = True
    # ... both only before the end game: the last `horizon_endgame_tasks` tasks (a whole short session) have
    # the per-window floor A_owed, which keeps short sessions within 0.01 of A (models/README.md, item 6).
    horizon_endgame_tasks: int = 200
    # Online bias correction of the quality model: A(d) times the median observed / predicted quality
    # of the last `time_window` observed epochs, bounded to `quality_bounds` (models/README.md).
    quality_correction: bool = False
    quality_bounds: tuple[float, float] = (0.8, 1.25)
    # Online correction of the server models: C_k times exp of the recursive least-squares estimate (a
    # constant, forgetting `time_forgetting` per epoch that gave server k work) of log(observed /
    # predicted), each innovation bounded to +-log(time_innovation) (one outlier, e.g. a reused task of
    # ~0 s, moves it by at most that factor; a real step is followed in a few epochs), and the factor
    # bounded to `time_bounds`: wide, so the bound never hides a model error (a hit is a warning).
    time_correction: bool = True
    time_window: int = 8  # epochs of the quality correction's median
    time_forgetting: float = 0.6
    time_innovation: float = 4.0
    time_bounds: tuple[float, float] = (0.05, 20.0)

    def __post_init__(self) -> None:
        if self.horizon_epochs < 1:
            raise ValueError(f"{self.horizon_epochs=} but expected >= 1")
        if self.horizon_budget is not None and not 0 <= self.horizon_budget < 1:
            raise ValueError(f"{self.horizon_budget=} but expected None or 0 <= budget < 1")
        if self.time_window < 1 or not 0 < self.time_bounds[0] <= 1 <= self.time_bounds[1]:
            raise ValueError(f"{self.time_window=}, {self.time_bounds=} but need >= 1 and lo <= 1 <= hi")
        if not 0 <= self.time_forgetting < 1 or not self.time_innovation > 1:
            raise ValueError(f"{self.time_forgetting=}, {self.time_innovation=} but need [0, 1) and > 1")
        if self.strategy not in STRATEGIES:
            raise ValueError(f"{self.strategy=} but expected one of {STRATEGIES}")
        if self.method not in optimizer.METHODS:
            raise ValueError(f"{self.method=} but expected one of {optimizer.METHODS}")
        if not 0 < self.A <= 1 or self.V < 0:
            raise ValueError(f"{self.A=}, {self.V=} but expected 0 < A <= 1 and V >= 0")

    @property
    def pipelined(self) -> bool:
        return self.strategy != "sequential"


def config_for(pf: dict[str, Any], A: float, V: float, method: str, window: int) -> ControllerConfig:
    """A ControllerConfig on profile `pf` (testbed.profile_from's dict): its bounds, weights and DD speed."""
    return ControllerConfig(
        A=A,
        V=V,
        method=method,
        window_max=window,
        d_bounds=pf["d_bounds"],
        r_bounds=pf["r_bounds"],
        w0=pf["w"],
        j0=pf["j"],
        f=pf["f"],
        dd_tasks_per_s=pf["b"],
    )


def with_quality_curve(
    cfg: ControllerConfig, ratios: Sequence[float], scores: Sequence[float]
) -> ControllerConfig:
    """`cfg` with F(r) fitted once on per-ratio F-scores (as the paper fits it once per scene, Fig. 8), e.g.
    a trace's `quality_curve()`. Raises RuntimeError when the fit fails."""
    return dataclasses.replace(cfg, f=fit_quality_vs_ratio(ratios, scores))


@dataclass(frozen=True)
class SolveInfo:
    method: str
    success: bool
    status: str
    message: str
    solve_ms: float
    fallback: str | None = None  # why "exact" replaced the configured method
    warm_start: bool = False  # GEKKO started from the previous epoch's decision
    # method "gekko": both solvers ran; the better objective won ("tie" within 1e-6: gekko's is used)
    winner: str | None = None
    objective_gekko: float | None = None  # None: GEKKO failed (or did not run)
    objective_exact: float | None = None
    solve_ms_gekko: float | None = None
    solve_ms_exact: float | None = None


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
    owed_quality: float | None = None  # horizon: mean quality the remaining tasks owe (None: off)
    quality_floor: float | None = None  # the floor P3 was given (owed, clamped to what is reachable)
    time_correction: dict[str, float] = field(default_factory=dict)  # C_k factors in force
    # Live capture (issue 12): the arrival-bounded window (models.windows.live_window) and, when the box
    # fell behind, the quality traded for time (`traded`, the V factor, Z and expected quality before).
    live: dict[str, Any] | None = None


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
    predicted_times: dict[str, float] = field(default_factory=dict)  # corrected C_k(x_k, r) per server
    time_correction: dict[str, float] = field(default_factory=dict)  # C_k factors in force


@dataclass(frozen=True)
class Observation:
    window_size: int
    n_selected: int
    quality: float | None  # observed mean quality of the window; None: no reference, expected is used
    server_times: dict[str, float] = field(default_factory=dict)
    dd_time_s: float = 0.0
    # The window's mean quality over the mean quality of its reconstructed tasks, when the per-task scores
    # are known: A(d) observed directly (Eq. 1 splits a into A(d) for skipping and F(r) for the ratio), so
    # an error of the F(r) model is not learned as a cost of skipping. None: A is refitted from a / F(r).
    quality_factor: float | None = None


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
    predicted_times: dict[str, float] = field(default_factory=dict)  # C_k(x_k, r) when assigned
    time_correction: dict[str, float] = field(default_factory=dict)  # factors in force when assigned
    owed_quality: float | None = None
    quality_floor: float | None = None


def max_expected_quality(config: ControllerConfig, j: Weights | None = None) -> float:
    """The best expected quality the models allow: max_d A(d; j) x max_r F(r) over the bounds (Eq. 1);
    j defaults to the config's prior j0. A above this is unreachable."""
    d = np.linspace(config.d_bounds[0], config.d_bounds[1], 151)
    r = np.linspace(config.r_bounds[0], config.r_bounds[1], 151)
    return float(
        np.max(quality_factor(d, config.j0 if j is None else j)) * np.max(quality_vs_ratio(r, config.f))
    )


def _get(rec: Any, key: str) -> Any:
    return rec[key] if isinstance(rec, dict) else getattr(rec, key)


def converged_epoch(records: Sequence[Any], A: float, tol: float = 0.01) -> int | None:
    """The epoch from which the running window-weighted mean quality (observed, else predicted) stays
    within A +- tol to the end; None when the last one is outside. Records: EpochRecords or their dicts."""
    tot = qsum = 0.0
    inside: list[tuple[int, bool]] = []
    for rec in records:
        q = _get(rec, "observed_quality")
        q = _get(rec, "predicted_quality") if q is None else q
        w = _get(rec, "window_size")
        tot += w
        qsum += q * w
        inside.append((int(_get(rec, "epoch")), tot > 0 and abs(qsum / tot - A) <= tol))
    first = None
    for ep, ok in reversed(inside):
        if not ok:
            break
        first = ep
    return first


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
        self.solver_wins: dict[str, int] = {"gekko": 0, "exact": 0, "tie": 0}  # over all P3/P4 solves
        self._time_ratios: dict[str, list[float]] = {n: [] for n in self.servers}  # observed / C_k
        self._quality_ratios: list[float] = []  # observed / model-predicted window quality
        self._raw_quality: dict[int, float] = {}  # per planned epoch, A(d) F(r) without the correction
        self.placeholder: float = 0.0  # Q^0, the queue's place-holder backlog (set by plan(1))
        self.warnings: list[str] = []
        if not self.reachable:
            self._warn(self._unreachable_message())

    # ------------------------------------------------------------ reachability, server corrections

    def max_expected_quality(self) -> float:
        """max A(d) F(r) with the current (corrected) A(d) weights (the prior before any profiling)."""
        return max_expected_quality(self.config, self.quality_weights())

    @property
    def quality_correction(self) -> float:
        """The factor on A(d) in force: median observed / predicted window quality over the last
        time_window observed epochs, bounded to quality_bounds; 1 before any observation or when off."""
        c = self.config
        rs = self._quality_ratios[-c.time_window :]
        v = statistics.median(rs) if (rs and c.quality_correction) else 1.0
        return float(min(max(v, c.quality_bounds[0]), c.quality_bounds[1]))

    def quality_weights(self) -> Weights:
        """A(d)'s weights with the quality correction: k A(d) = (k j1) exp(-j2 d) + k j3."""
        k = self.quality_correction
        j1, j2, j3 = self.Aq.weights
        return (k * j1, j2, k * j3)

    @property
    def window_cap(self) -> int | None:
        """Horizon: the most tasks one window covers, max(horizon_min_window, ceil(N / horizon_epochs));
        None when off."""
        c = self.config
        if not c.horizon or self.total_tasks is None:
            return None
        return max(1, c.horizon_min_window, math.ceil(self.total_tasks / c.horizon_epochs))

    @property
    def reachable(self) -> bool:
        """Whether A is reachable at all with the current A(d) and F(r): F(r_max) A(d_min) >= A."""
        return self.max_expected_quality() >= self.config.A

    def _unreachable_message(self) -> str:
        c = self.config
        return (
            f"A = {c.A:g} is unreachable with the current A(d) weights: the best expected quality is "
            f"A(d_min) F(r_max) = "
            f"{self.max_expected_quality():.4f} (d_min = {c.d_bounds[0]:g}, r_max = {c.r_bounds[1]:g}); "
            "every epoch will plan at that best quality and still fall short"
        )

    def _warn(self, msg: str) -> None:
        if msg not in self.warnings:
            self.warnings.append(msg)
            logger.warning(msg)

    @property
    def time_correction(self) -> dict[str, float]:
        """Per server, the factor on C_k in force (Eq. 2 corrected online): exp of the recursive
        least-squares estimate of log(observed / predicted) over the epochs with work there, forgetting
        time_forgetting per epoch, each innovation bounded to +-log(time_innovation); the factor bounded
        to time_bounds (a hit is a warning: the profile is off by more than the bound); 1 before any
        observation or when off."""
        c = self.config
        out = {}
        lim = math.log(c.time_innovation)
        for n, rs in self._time_ratios.items():
            est = weight = 0.0
            for ratio in rs if c.time_correction else ():
                weight = c.time_forgetting * weight + 1.0
                est += min(max(math.log(ratio) - est, -lim), lim) / weight
            v = math.exp(est)
            lo, hi = c.time_bounds
            if not lo <= v <= hi:
                self._warn(
                    f"server {n}: its observed epoch times are {'above' if v > hi else 'below'} "
                    f"{hi if v > hi else lo:g}x its profile's, the time correction's bound: its "
                    "predictions are off by more than the bound (re-profile it)"
                )
            out[n] = float(min(max(v, lo), hi))
        return out

    def models(self, names: Sequence[str] | None = None) -> tuple[ServerModel, ...]:
        """The server models with the time correction applied: C_k' = c_k C_k (o_norm' = O_k(1) / c_k)."""
        cor = self.time_correction
        return tuple(
            ServerModel(s.name, s.h, s.g, s.x_opt, s.x_max, s.norm / cor[s.name])
            for n, s in self.servers.items()
            if names is None or n in names
        )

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

    def plan(self, epoch: int, arrivals: Arrivals | None = None) -> Plan:
        """Solve P3 for epoch `epoch` before its DD runs; returns d, r, window size and expected x.
        `arrivals` (live capture): the arrival rate and backlog bound the window (`live_window`), and when
        the backlog would outgrow its limit P3 is solved again with a larger V (time weighs more) until the
        epoch fits `max_alpha_s`, never below A's budget (`_trade`). None: offline, the paper's plan."""
        self._check_plan(epoch)
        prev = self.assignments.get(epoch - 1)
        remaining = self.remaining if self.remaining is not None else 10**9
        alpha = prev.Z if prev is not None else None
        X = self.policy.next_window(alpha, self.config.dd_tasks_per_s, remaining)
        lw = None
        if arrivals is not None:
            lw = live_window(
                arrivals.backlog,
                arrivals.rate or 0.0,
                self.config.dd_tasks_per_s,
                arrivals.backlog_limit,
                prev_alpha_s=alpha,
                beta_min_s=self.config.beta_min_s,
                initial=self.config.window_max,
                remaining=remaining,
            )
            if isinstance(self.policy, ArbitraryWindow) and arrivals.rate is not None:
                X = lw.size  # X^{t+1} = min(alpha^t b, B + alpha^t lambda) (Sec. 4.1 + arrivals)
        if self.window_cap is not None:
            X = min(X, self.window_cap)
        if X < 1:
            raise ControllerOrderError(f"plan({epoch}): no tasks remain of {self.total_tasks}")
        owed, floor, note = self._owed(epoch, X)
        if epoch == 1 and self._long_session and owed is not None:
            self.placeholder = self._place_holder(X, floor)
        Q = self.queue_value(before=epoch)
        cor = self.time_correction
        sr, info = self._solve_p3(X, Q, start=self.plans.get(epoch - 1), floor=floor)
        live = None
        if lw is not None:
            sr, info, live = self._trade(epoch, X, Q, floor, sr, info, lw)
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
            owed,
            floor,
            cor,
            live,
        )
        self.plans[epoch] = plan
        k = self.quality_correction
        self._raw_quality[epoch] = dec.expected_quality / k if k > 0 else dec.expected_quality
        self.queue.push(epoch, X, dec.expected_quality)
        return plan

    def _trade(
        self,
        epoch: int,
        X: int,
        Q: float,
        floor: float | None,
        sr: optimizer.SolveResult,
        info: SolveInfo,
        lw: LiveWindow,
    ) -> tuple[optimizer.SolveResult, SolveInfo, dict[str, Any]]:
        """Live: when the tasks waiting for the box (B + alpha lambda) exceed the backlog limit, solve P3
        again with V x 2, 4, 8, 16 (the time term V Z of P3 weighs more against Q (A(d)F(r) - A) X) until
        the planned epoch Z fits `lw.max_alpha_s`. A's budget: the quality floor stays the horizon's owed
        quality, or A itself when the session's length is unknown; the virtual queue Q (Eq. 3) repays what
        the traded window lacks. Returns the plan kept and what was traded."""
        live: dict[str, Any] = {**asdict(lw), "traded": False, "V_factor": 1.0}
        dec = sr.decision
        if not lw.falling_behind or dec is None or lw.max_alpha_s >= dec.Z:
            return sr, info, live
        budget = floor if floor is not None else self.config.A
        before = {"Z": dec.Z, "r": dec.r, "d": dec.d, "expected_quality": dec.expected_quality}
        best, best_info, k_used = sr, info, 1.0
        for k in (2.0, 4.0, 8.0, 16.0):
            cand, cinfo = self._solve_p3(
                X, Q, start=self.plans.get(epoch - 1), floor=budget, V=self.config.V * k
            )
            cd = cand.decision
            if cd is None or cd.expected_quality is None or cd.expected_quality < budget - 1e-6:
                continue
            if best.decision is None or cd.Z < best.decision.Z - 1e-9:
                best, best_info, k_used = cand, cinfo, k
            if lw.max_alpha_s >= cd.Z:
                break
        if k_used > 1.0:
            live.update(traded=True, V_factor=k_used, before=before, quality_budget=budget)
            assert best.decision is not None
            logger.warning(
                "epoch %d: the box falls behind the cameras (%.1f tasks would wait, limit %.0f): quality "
                "traded for time within A's budget (>= %.3f): V x %g, r %.2f -> %.2f, d %.4f -> %.4f, "
                "Z %.2f -> %.2f s (keeps the backlog: <= %.2f s), expected quality %.3f -> %.3f",
                epoch,
                lw.waiting,
                float(lw.backlog_limit),
                budget,
                k_used,
                dec.r,
                best.decision.r,
                dec.d or 0.0,
                best.decision.d or 0.0,
                dec.Z,
                best.decision.Z,
                lw.max_alpha_s,
                dec.expected_quality or 0.0,
                best.decision.expected_quality or 0.0,
            )
        return best, best_info, live

    @property
    def _long_session(self) -> bool:
        """Whether the session starts before its end game: the place-holder backlog is for those only."""
        c = self.config
        return (
            c.horizon_placeholder
            and self.total_tasks is not None
            and self.total_tasks > c.horizon_endgame_tasks
        )

    def queue_value(self, before: int | None = None) -> float:
        """Q at the beginning of epoch `before`: Eq. 3 folded from the place-holder backlog Q^0 (0 without
        it, the paper's queue), observed qualities where known, expected (Eq. 1) otherwise."""
        q = self.placeholder
        for t in sorted(self.queue.entries):
            if before is not None and t >= before:
                break
            e = self.queue.entries[t]
            q = max(q - (e.quality - self.config.A) * e.window, 0.0)
        return q

    def _place_holder(self, X: int, floor: float | None) -> float:
        """Q^0: the least Q (bisection, exact P3) at which P3 for the first window of X tasks plans an
        expected quality >= A; the largest Q tried (2^20 V) when A is out of reach. With the place-holder the
        drift-plus-penalty starts at the price of quality C4 needs (the place-holder backlog of Lyapunov
        optimisation) and V only sets how far that price moves with the deficit."""
        c = self.config

        def quality(Q: float) -> float:
            dec = optimizer.solve(self._p3(X, Q, c.V, floor), "exact").decision
            return -math.inf if dec is None or dec.expected_quality is None else dec.expected_quality

        lo, hi = 0.0, max(c.V, 1e-6)
        while quality(hi) < c.A - 1e-9:
            lo, hi = hi, 2 * hi
            if hi > 2**20 * max(c.V, 1e-6):
                return lo
        if quality(lo) >= c.A - 1e-9:
            return lo
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if quality(mid) >= c.A - 1e-9 else (mid, hi)
            if hi - lo <= 1e-3 * hi:
                break
        return hi

    def _owed(self, epoch: int, X: int | None = None) -> tuple[float | None, float | None, str]:
        """Horizon-aware floor (ours, models/README.md): the mean quality the remaining tasks owe,
        A_owed = (A N - sum_{t' < t} a^{t'} |I^{t'}|) / (N - sum_{t' < t} |I^{t'}|), a^{t'} observed where
        known and expected (Eq. 1) otherwise. It is C4 of (P1), sum_t a^t X^t >= A sum_t X^t, restated for
        the tasks still to come. The floor given to P3 (`_floor`) is clamped to max A(d) F(r) and to
        A + horizon_slack; returns (A_owed, floor, note)."""
        c, N = self.config, self.total_tasks
        if not c.horizon or N is None:
            return None, None, ""
        past = [e for t, e in self.queue.entries.items() if t < epoch]
        rem = N - sum(e.window for e in past)
        if rem <= 0:
            return None, None, ""
        deficit = c.A * (N - rem) - sum(e.quality * e.window for e in past)
        owed = c.A + deficit / rem
        best = self.max_expected_quality()
        if best < c.A:
            self._warn(self._unreachable_message())
        note = ""
        if owed > best:
            note = f"owed quality {owed:.4f} exceeds the best expected {best:.4f}: planning at the best"
        floor = min(self._floor(owed, deficit, rem, X, best), best, c.A + c.horizon_slack)
        return float(owed), (float(floor) if floor > 0 else None), note

    def _floor(self, owed: float, deficit: float, rem: int, X: int | None, best: float) -> float:
        """The quality P3 must plan for this window of X tasks. horizon_budget None: A_owed (every window
        pays its share, so P3's own trade-off, V, never acts). Else the end-game rule: the deficit D after
        the window, D + (A - a) X, may not exceed kappa g (rem - X), what the tasks after it can repay at
        g = min(best - A, horizon_slack) above A with a margin kappa = horizon_budget; so
        a >= A + (D - kappa g (rem - X)) / X, which is A_owed at the last window (rem = X) and well below
        A while the deficit is small: there P3 is the paper's drift-plus-penalty (Sec. 5.1, Eq. 3-6)."""
        c = self.config
        if c.horizon_budget is None or X is None or rem <= c.horizon_endgame_tasks:
            return owed
        X = max(1, min(X, rem))
        g = max(0.0, min(best - c.A, c.horizon_slack))
        return c.A + (deficit - c.horizon_budget * g * max(0, rem - X - c.horizon_endgame_tasks)) / X

    def _p3(self, X: int, Q: float, V: float, floor: float | None) -> optimizer.P3Problem:
        """P3 (Sec. 5.1) for a window of X tasks at backlog Q and balance V, with the current fits."""
        c = self.config
        return optimizer.P3Problem(
            self.models(),
            X,
            Q,
            V,
            c.A,
            self.S.weights,
            self.quality_weights(),
            c.f,
            c.d_bounds,
            c.r_bounds,
            quality_floor=floor,
        )

    def _solve_p3(
        self, X: int, Q: float, start: Plan | None, floor: float | None = None, V: float | None = None
    ) -> tuple[optimizer.SolveResult, SolveInfo]:
        c = self.config
        p = self._p3(X, Q, c.V if V is None else V, floor)
        warm = None
        if start is not None:  # the previous epoch's decision seeds GEKKO
            warm = optimizer.Decision(
                start.r, dict(start.x), start.Z, start.expected_selected, start.d, start.expected_quality
            )
        return self._solve(p, warm)

    @staticmethod
    def _objective(p: optimizer.P3Problem | optimizer.P4Problem, dec: optimizer.Decision) -> float:
        """The objective both solvers are judged on: P3's V Z - Q (A(d) F(r) - A) X, P4's V Z, with Z
        recomputed from the decision's x."""
        z = max(optimizer.batch_times(p.servers, dec.x, dec.r).values(), default=0.0)
        if isinstance(p, optimizer.P3Problem):
            assert dec.d is not None
            return optimizer.p3_objective(p, dec.d, dec.r, z)
        return p.V * z

    def _solve(
        self, p: optimizer.P3Problem | optimizer.P4Problem, start: optimizer.Decision | None
    ) -> tuple[optimizer.SolveResult, SolveInfo]:
        """Solve with the configured method. "gekko": GEKKO (warm-started) AND exact, the better objective
        wins (ties: GEKKO, the paper's solver); GEKKO failing leaves exact, and says why."""
        if self.config.method == "exact":
            res = optimizer.solve(p, "exact")
            return res, SolveInfo(res.method, res.success, res.status, res.message, res.solve_ms)
        g = optimizer.solve(p, "gekko", start)
        e = optimizer.solve(p, "exact")
        og = self._objective(p, g.decision) if g.success and g.decision is not None else None
        if og is not None and isinstance(p, optimizer.P3Problem) and p.quality_floor is not None:
            fl = optimizer.effective_floor(p)
            assert g.decision is not None and g.decision.expected_quality is not None
            if fl is not None and g.decision.expected_quality < fl - 1e-6:
                og = None  # GEKKO's point misses the floor: not a feasible P3 point
        oe = self._objective(p, e.decision) if e.success and e.decision is not None else None
        fallback = None
        if og is None:
            fallback = f"gekko {g.status}: {g.message}" if not g.success else "gekko: quality floor missed"
            logger.info("using exact: %s", fallback)
            res, winner = e, "exact"
        elif oe is None:
            res, winner = g, "gekko"
        else:
            tol = 1e-6 * max(1.0, abs(oe))
            winner = "gekko" if og < oe - tol else ("tie" if og <= oe + tol else "exact")
            res = e if winner == "exact" else g
        self.solver_wins[winner] += 1
        info = SolveInfo(
            res.method,
            res.success,
            res.status,
            res.message,
            res.solve_ms,
            fallback,
            warm_start=start is not None,
            winner=winner,
            objective_gekko=og,
            objective_exact=oe,
            solve_ms_gekko=g.solve_ms,
            solve_ms_exact=e.solve_ms,
        )
        return res, info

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
        live = self.models(names)
        cor = self.time_correction
        overflow = n_selected > sum(s.x_max for s in live)
        if overflow:  # lift x_max so the batch still runs; C_k is extrapolated beyond x_max
            live = tuple(
                ServerModel(s.name, s.h, s.g, s.x_opt, max(s.x_max, n_selected), s.o_norm) for s in live
            )
        warm = optimizer.Decision(
            plan.r, {n: plan.x.get(n, 0) for n in names}, plan.Z, plan.expected_selected
        )
        res, info = self._solve(optimizer.P4Problem(live, n_selected, plan.r, self.config.V), warm)
        if res.decision is None:
            raise EdgereconError(f"assign({epoch}): P4 unsolved: {res.message}")
        x = {n: res.decision.x.get(n, 0) for n in self.servers}
        pred = {n: float(t) for n, t in optimizer.batch_times(live, x, plan.r).items()}
        a = Assignment(epoch, n_selected, X, names, x, res.decision.Z, info, overflow, pred, cor)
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
        self._observe_times(plan, asg, obs)
        raw = self._raw_quality.get(epoch, 0.0)
        if obs.quality is not None and raw > 0:
            self._quality_ratios.append(float(obs.quality) / raw)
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
            Q_after=self.queue_value(before=epoch + 1),
            long_term_quality=self.queue.long_term_quality(),
            fit_S=fit_s,
            fit_A=fit_a,
            w=self.S.weights,
            j=self.Aq.weights,
            plan_solve=plan.solve,
            assign_solve=asg.solve,
            overflow=asg.overflow,
            predicted_times=dict(asg.predicted_times),
            time_correction=dict(asg.time_correction),
            owed_quality=plan.owed_quality,
            quality_floor=plan.quality_floor,
        )
        self.records.append(rec)
        return rec

    def _observe_times(self, plan: Plan, asg: Assignment, obs: Observation) -> None:
        """One observed/predicted ratio per server that had work, against the *uncorrected* C_k (Eq. 2),
        so the correction estimates the model's bias and does not compound."""
        for n, t in obs.server_times.items():
            xk = asg.x.get(n, 0)
            if n not in self.servers or xk <= 0 or not (t > 0 and math.isfinite(t)):
                continue
            base = float(self.servers[n].batch_time(xk, plan.r))
            if base > 0:
                self._time_ratios[n].append(t / base)

    def _refit(self, epoch: int, plan: Plan, obs: Observation) -> tuple[str, str]:
        if not self.config.pipelined or not self.config.refit:  # Seq.V profiles instead
            return self._fit_msgs
        if obs.window_size > 0:
            self.S.add(epoch, plan.d, obs.n_selected / obs.window_size)
        if obs.quality_factor is not None and math.isfinite(obs.quality_factor):
            self.Aq.add(epoch, plan.d, float(obs.quality_factor))
        elif obs.quality is not None:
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

    def to_dicts(self) -> list[dict[str, Any]]:
        """The records as plain dicts (JSON-able)."""
        return [asdict(r) for r in self.records]

    def epoch_time_errors(self) -> list[float]:
        """|predicted max_k C_k - observed alpha| / observed alpha per observed epoch with work."""
        return [
            abs(r.Z_assigned - r.alpha_s) / r.alpha_s
            for r in self.records
            if r.n_selected > 0 and r.alpha_s > 0
        ]

    def summary(self) -> dict[str, Any]:
        """The session in one JSON-able dict (the flow copies it into its report)."""
        c = self.config
        errs = self.epoch_time_errors()
        q = self.long_term_quality() if self.records else None
        return {
            "strategy": c.strategy,
            "method": c.method,
            "A": c.A,
            "V": c.V,
            "horizon": bool(c.horizon and self.total_tasks is not None),
            "total_tasks": self.total_tasks,
            "epochs": len(self.records),
            "tasks_covered": sum(r.window_size for r in self.records),
            "tasks_executed": sum(r.n_selected for r in self.records),
            "long_term_quality": q,
            "abs_quality_gap": None if q is None else abs(q - c.A),
            "converged_epoch": converged_epoch(self.records, c.A),
            "reachable": self.reachable,
            "max_expected_quality": self.max_expected_quality(),
            "warnings": list(self.warnings),
            "solver_wins": dict(self.solver_wins),
            "epoch_time_prediction_median_rel_error": float(statistics.median(errs)) if errs else None,
            "time_correction": self.time_correction,
            "quality_correction": self.quality_correction,
        }
