"""Audits on a replayed trace session (issue 21): the coverage check of models/audit.py on real data; pure.

A replay's records give per epoch d, r and the tasks the window covered; the trace's DD is deterministic,
so the selected ids are derived again with the workload's own `select` (checked against the records'
n_selected and observed quality: a mismatch is an error, never a silent guess). Each task's delivered
quality is `TraceWorkload.task_qualities` (selected: F-score at r against r = 1; skipped: the staleness
F-score of the last reconstructed task, 0 before any), which is what an audit at r = 1 would score.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..audit import (
    DifferenceEstimate,
    SessionEstimate,
    SystematicSampler,
    WindowEstimate,
    audit_budget,
    difference_estimate,
    plan_audits,
    session_estimate,
    session_pi,
    split_prediction,
    window_estimate,
)
from ..curves import Weights, quality_vs_ratio
from .replay_types import ReplayResult
from .workloads import DDState, TraceWorkload

__all__ = [
    "AuditCoverage",
    "AuditReplay",
    "DifferenceReplay",
    "ReplayWindow",
    "apportion",
    "audit_coverage",
    "audit_replay",
    "difference_replay",
    "replay_predictions",
    "replay_windows",
]


@dataclass(frozen=True)
class ReplayWindow:
    """One replayed epoch's window: its selected and skipped task ids and every task's delivered quality."""

    epoch: int
    r: float
    selected: tuple[int, ...]
    skipped: tuple[int, ...]
    qualities: dict[int, float]

    @property
    def size(self) -> int:
        return len(self.qualities)

    @property
    def mean(self) -> float:
        return sum(self.qualities.values()) / self.size if self.size else 0.0


@dataclass(frozen=True)
class AuditReplay:
    """One seed's audits on a replay: the true long-term quality of the whole session and of the audited
    windows (what the interval claims to cover), the estimate, the window estimates and the audits spent."""

    true_long_term_quality: float
    true_audited_quality: float | None
    estimate: SessionEstimate
    windows: tuple[WindowEstimate, ...]
    budget: int

    @property
    def covers(self) -> bool | None:
        """Whether the interval holds the whole session's true value (None without an estimate); 1e-12 of
        slack for the rounding of a census window, whose interval is a point."""
        e = self.estimate
        if e.low is None or e.high is None:
            return None
        return e.low - 1e-12 <= self.true_long_term_quality <= e.high + 1e-12


def replay_windows(wl: TraceWorkload, res: ReplayResult, tol: float = 1e-9) -> list[ReplayWindow]:
    """The windows of a controlled replay on `wl`, from its records (d, r, window_size per epoch)."""
    if not res.records:
        raise ValueError(f"{res.strategy=} has no epoch records (only the controlled strategies have them)")
    out, start, state = [], 0, DDState()
    for rec in res.records:
        cov, d, r = int(rec["window_size"]), float(rec["d"]), float(rec["r"])
        got, sel, after = wl.select(start, cov, d, None, state)
        q = wl.task_qualities(start, got, sel, r, state)
        observed = rec["observed_quality"]
        mean = sum(q) / got if got else 0.0
        if got != cov or len(sel) != rec["n_selected"] or observed is None or abs(mean - observed) > tol:
            raise ValueError(
                f"epoch {rec['epoch']}: the trace gives {got} tasks, {len(sel)} selected, quality {mean} but "
                f"the record has {cov}, {rec['n_selected']}, {observed}: records and workload disagree"
            )
        ids = range(start, start + got)
        chosen = set(sel)
        out.append(
            ReplayWindow(
                int(rec["epoch"]),
                r,
                tuple(sel),
                tuple(i for i in ids if i not in chosen),
                dict(zip(ids, q, strict=True)),
            )
        )
        state = dataclasses.replace(after, last_r=r) if sel else after
        start += got
    return out


def apportion(total: int, sizes: Sequence[int]) -> list[int]:
    """`total` audits over windows in proportion to their sizes (largest remainder, earlier window first
    on ties): how a session budget becomes per-window budgets."""
    if total < 0:
        raise ValueError(f"{total=} but expected >= 0")
    n = sum(sizes)
    if n == 0:
        return [0] * len(sizes)
    ideal = [total * s / n for s in sizes]
    out = [math.floor(x) for x in ideal]
    order = sorted(range(len(sizes)), key=lambda k: (-(ideal[k] - out[k]), k))
    for k in order[: total - sum(out)]:
        out[k] += 1
    return out


def audit_replay(
    wl: TraceWorkload,
    res: ReplayResult,
    seed: int,
    share: float = 0.1,
    audit_task_s: float | None = None,
    per_window: int | None = None,
    windows: Sequence[ReplayWindow] | None = None,
) -> AuditReplay:
    """Audit replay `res` of `wl` with seed `seed`: a budget of `share` of the session's simulated time
    (`res.total_time_s`), one audit costing `audit_task_s` (default: the fastest server's time for one
    task at r = 1, the trace's mean time factor being 1), apportioned to the windows by size; or
    `per_window` audits in every window. Sampled with `plan_audits`, estimated with `window_estimate`
    and `session_estimate` (models/audit.py)."""
    wins = list(windows) if windows is not None else replay_windows(wl, res)
    if per_window is not None:
        budgets = [per_window] * len(wins)
    else:
        t = audit_task_s if audit_task_s is not None else min(float(s.batch_time(1, 1.0)) for s in wl.servers)
        budgets = apportion(audit_budget(res.total_time_s, share, t), [w.size for w in wins])
    rng = np.random.default_rng(seed)
    ests = []
    for w, b in zip(wins, budgets, strict=True):
        plan = plan_audits(w.selected, w.skipped, b, rng)
        ests.append(window_estimate(plan, {i: w.qualities[i] for i in plan.audited}))
    n_all = sum(w.size for w in wins)
    truth = sum(w.mean * w.size for w in wins) / n_all
    done = [w for w, e in zip(wins, ests, strict=True) if e.audits > 0]
    n_done = sum(w.size for w in done)
    audited = sum(w.mean * w.size for w in done) / n_done if n_done else None
    return AuditReplay(truth, audited, session_estimate(ests), tuple(ests), sum(e.audits for e in ests))


@dataclass(frozen=True)
class AuditCoverage:
    """`audit_replay` over `seeds`: the share of seeds whose interval holds the true long-term quality
    (over the seeds with an estimate: `estimated` of them), the mean estimate, interval width and audits."""

    seeds: tuple[int, ...]
    true_long_term_quality: float
    estimated: int
    coverage: float | None
    mean_estimate: float | None
    mean_width: float | None
    audits: float
    windows: int
    windows_audited: float


def audit_coverage(
    wl: TraceWorkload,
    res: ReplayResult,
    seeds: Sequence[int],
    share: float = 0.1,
    audit_task_s: float | None = None,
    per_window: int | None = None,
) -> AuditCoverage:
    """The coverage of the session interval over `seeds` (arguments as `audit_replay`)."""
    wins = replay_windows(wl, res)
    runs = [audit_replay(wl, res, s, share, audit_task_s, per_window, wins) for s in seeds]
    est = [r for r in runs if r.covers is not None]
    means = [r.estimate.mean for r in est if r.estimate.mean is not None]
    widths = [
        r.estimate.high - r.estimate.low
        for r in est
        if r.estimate.high is not None and r.estimate.low is not None
    ]
    return AuditCoverage(
        tuple(seeds),
        runs[0].true_long_term_quality if runs else float("nan"),
        len(est),
        sum(bool(r.covers) for r in est) / len(est) if est else None,
        float(np.mean(means)) if means else None,
        float(np.mean(widths)) if widths else None,
        float(np.mean([r.budget for r in runs])) if runs else 0.0,
        len(wins),
        float(np.mean([r.estimate.windows_audited for r in runs])) if runs else 0.0,
    )


@dataclass(frozen=True)
class DifferenceReplay:
    """One seed of the session design on a replay: the true long-term quality, the difference estimate
    (models/audit.py, `difference_estimate`) and the audits it spent."""

    true_long_term_quality: float
    estimate: DifferenceEstimate
    audits: int

    @property
    def covers(self) -> bool | None:
        return self.estimate.covers(self.true_long_term_quality)


def replay_predictions(
    res: ReplayResult, wins: Sequence[ReplayWindow], f: Weights
) -> tuple[dict[int, float], dict[int, str]]:
    """Each task's predicted quality as the controller had it when it planned the task's epoch: a selected
    task F(r) (Eq. 1's quality_vs_ratio with the run's weights `f`), a skipped one what the epoch's
    predicted window mean (A(d) F(r)) leaves for it (`split_prediction`); and each task's stratum."""
    pred: dict[int, float] = {}
    strata: dict[int, str] = {}
    for rec, w in zip(res.records, wins, strict=True):
        fr = float(np.clip(quality_vs_ratio(w.r, f), 0.0, 1.0))
        skip = split_prediction(float(rec["predicted_quality"]), fr, len(w.selected), w.size)
        pred.update(dict.fromkeys(w.selected, fr))
        pred.update(dict.fromkeys(w.skipped, skip))
        strata.update(dict.fromkeys(w.selected, "selected"))
        strata.update(dict.fromkeys(w.skipped, "skipped"))
    return pred, strata


def difference_replay(
    wins: Sequence[ReplayWindow],
    pred: Mapping[int, float],
    strata: Mapping[int, str],
    budget: int,
    seed: int,
) -> DifferenceReplay:
    """The session design with `budget` audits over the replay's windows and seed `seed`: a
    `SystematicSampler` at pi = budget / N in both strata, the tasks streaming in window by window."""
    n_all = sum(w.size for w in wins)
    sampler = SystematicSampler.create(session_pi(budget, n_all), np.random.default_rng(seed))
    audited: dict[int, float] = {}
    for w in wins:
        for i in sampler.window(w.selected, w.skipped):
            audited[i] = w.qualities[i]
    truth = sum(w.mean * w.size for w in wins) / n_all
    return DifferenceReplay(truth, difference_estimate(pred, strata, audited), len(audited))
