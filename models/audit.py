"""Audits of delivered quality on a session without references (issue 21; design in docs/audit.md).

A session without references reconstructs a random sample of each window's tasks at r = 1 and scores
against each of those references what it delivered for that timestamp (its cloud at the epoch's r, or the
stale stand-in of a skipped task). This module is the pure part: which tasks to audit (`plan_audits`),
the window's quality estimate (`window_estimate`), the session's long-term estimate with its interval
(`session_estimate`) and how many audits a time share buys (`audit_budget`).

The quantity estimated is the paper's A-hat^T (Sec. 6.1) of the long-term constraint C4 (Sec. 4.4) that
the virtual queue of Eq. (3) (Sec. 5.1, models/queue.py) keeps: the task-weighted mean F-score against
r = 1 of what the session delivered.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy import stats

__all__ = [
    "CONFIDENCE",
    "STRATA",
    "AuditPlan",
    "SessionEstimate",
    "StratumPlan",
    "WindowEstimate",
    "audit_budget",
    "plan_audits",
    "session_estimate",
    "window_estimate",
]

STRATA = ("selected", "skipped")
CONFIDENCE = 0.95
Design = Literal["stratified", "simple", "none"]
VarianceRule = Literal["sample", "census", "prior", "pooled", "bound"]


@dataclass(frozen=True)
class StratumPlan:
    """One stratum of a window: its task ids (N_h of them) and the audited ones (n_h, drawn without
    replacement, each with inclusion probability n_h / N_h)."""

    name: str
    ids: tuple[int, ...]
    audited: tuple[int, ...]

    @property
    def size(self) -> int:
        return len(self.ids)

    @property
    def n(self) -> int:
        return len(self.audited)


@dataclass(frozen=True)
class AuditPlan:
    """Which tasks of one window to audit. `design` is "stratified" (selected / skipped strata),
    "simple" (too small a budget for one audit per non-empty stratum: a simple random sample of the
    whole window, every task with probability n / N) or "none" (no audit). `inclusion` maps each
    audited id to its inclusion probability; `sd_prior` (per stratum) feeds Neyman allocation and the
    variance of a stratum with one audit."""

    window_size: int
    budget: int
    design: Design
    strata: tuple[StratumPlan, ...]
    inclusion: dict[int, float]
    allocation: Literal["proportional", "neyman"]
    sd_prior: dict[str, float] | None = None

    @property
    def audited(self) -> tuple[int, ...]:
        return tuple(i for s in self.strata for i in s.audited)

    @property
    def audits(self) -> int:
        return len(self.inclusion)


@dataclass(frozen=True)
class WindowEstimate:
    """The window's delivered quality from its audits: `mean` (stratified estimator), `se` (with the
    finite-population correction), `df` (Satterthwaite degrees of freedom of se^2; inf when every
    variance term is known or zero). mean, se and df are None when `audits` == 0: the caller then uses
    the model's prediction. `variance_rule` says per stratum where its s_h^2 came from."""

    window_size: int
    audits: int
    mean: float | None
    se: float | None
    df: float | None
    design: Design
    variance_rule: dict[str, VarianceRule] = field(default_factory=dict)


@dataclass(frozen=True)
class SessionEstimate:
    """The long-term quality (task-weighted like A-hat) over the windows with audits, its standard error
    (windows independent), the `confidence` interval [low, high] (`interval`: "t" with `df` Satterthwaite
    degrees of freedom, or "normal" when df is infinite). It covers the `tasks_covered` tasks of the
    `windows_audited` audited windows, not the `tasks_total - tasks_covered` tasks of windows without an
    audit. mean, se, low, high, df are None when no window has an audit."""

    mean: float | None
    se: float | None
    low: float | None
    high: float | None
    df: float | None
    interval: Literal["t", "normal", "none"]
    confidence: float
    audits: int
    windows: int
    windows_audited: int
    tasks_covered: int
    tasks_total: int


def _check_ids(selected: Sequence[int], skipped: Sequence[int]) -> None:
    both = list(selected) + list(skipped)
    if len(set(both)) != len(both):
        dup = sorted({i for i in both if both.count(i) > 1})
        raise ValueError(f"task ids {dup} appear more than once in selected + skipped")


def _allocate(sizes: Sequence[int], weights: Sequence[float], n: int, floor: int) -> list[int]:
    """n units over strata of `sizes`: at least min(floor, N_h) each, then one at a time to the stratum
    furthest below its share n * w_h / sum w (largest deficit), never above N_h."""
    alloc = [min(floor, s) for s in sizes]
    total_w = sum(weights)
    ideal = [
        n * w / total_w if total_w > 0 else n * s / sum(sizes) for w, s in zip(weights, sizes, strict=True)
    ]
    while sum(alloc) < n:
        open_ = [h for h in range(len(sizes)) if alloc[h] < sizes[h]]
        h = max(open_, key=lambda k: (ideal[k] - alloc[k], sizes[k]))
        alloc[h] += 1
    return alloc


def plan_audits(
    selected: Sequence[int],
    skipped: Sequence[int],
    budget: int,
    rng: np.random.Generator,
    min_per_stratum: int = 1,
    sd_prior: Mapping[str, float] | None = None,
) -> AuditPlan:
    """Which of a window's tasks to audit: at most `budget`, stratified by selected / skipped.

    Allocation is proportional to stratum size N_h, or Neyman (N_h S_h) when `sd_prior` gives S_h for
    both strata; each non-empty stratum gets at least min(min_per_stratum, N_h) when the budget allows
    that for every non-empty stratum. When it does not (budget below sum_h min(min_per_stratum, N_h)
    over the non-empty strata), the plan is a simple random sample of the whole window, so that every task
    keeps the same inclusion probability n / N and the sample mean stays unbiased. Within a stratum the
    audited ids are drawn without replacement by `rng`.
    """
    if isinstance(budget, bool) or int(budget) != budget or budget < 0:
        raise ValueError(f"{budget=} but expected an integer >= 0")
    if min_per_stratum < 1:
        raise ValueError(f"{min_per_stratum=} but expected >= 1")
    _check_ids(selected, skipped)
    prior = None
    if sd_prior is not None:
        bad = {k: v for k, v in sd_prior.items() if k not in STRATA or not (math.isfinite(v) and v >= 0)}
        if bad:
            raise ValueError(f"{sd_prior=} but expected keys in {STRATA} with finite values >= 0 ({bad=})")
        prior = dict(sd_prior)
    groups = {"selected": tuple(int(i) for i in selected), "skipped": tuple(int(i) for i in skipped)}
    N = sum(len(g) for g in groups.values())
    n = min(int(budget), N)
    neyman = prior is not None and all(k in prior for k in STRATA)
    allocation: Literal["proportional", "neyman"] = "neyman" if neyman else "proportional"
    if n == 0:
        strata = tuple(StratumPlan(k, g, ()) for k, g in groups.items())
        return AuditPlan(N, int(budget), "none", strata, {}, allocation, prior)
    nonempty = [k for k, g in groups.items() if g]
    if n < sum(min(min_per_stratum, len(groups[k])) for k in nonempty):
        pool = np.array([i for g in groups.values() for i in g])
        pick = {int(i) for i in rng.choice(pool, size=n, replace=False)}
        strata = tuple(StratumPlan(k, g, tuple(i for i in g if i in pick)) for k, g in groups.items())
        return AuditPlan(
            N, int(budget), "simple", strata, {i: n / N for i in sorted(pick)}, allocation, prior
        )
    sizes = [len(groups[k]) for k in nonempty]
    weights = [len(groups[k]) * (prior[k] if neyman and prior else 1.0) for k in nonempty]
    alloc = dict(zip(nonempty, _allocate(sizes, weights, n, min_per_stratum), strict=True))
    strata_l, inclusion = [], {}
    for k, g in groups.items():
        n_h = alloc.get(k, 0)
        chosen = (
            tuple(sorted(int(i) for i in rng.choice(np.array(g), size=n_h, replace=False))) if n_h else ()
        )
        strata_l.append(StratumPlan(k, g, chosen))
        inclusion.update({i: n_h / len(g) for i in chosen})
    return AuditPlan(N, int(budget), "stratified", tuple(strata_l), inclusion, allocation, prior)


def _bound(N_h: int) -> float:
    """The largest S^2 (ddof 1) a population of N_h values in [0, 1] can have: N_h / (4 (N_h - 1))."""
    return N_h / (4.0 * (N_h - 1))


def _satterthwaite(terms: Sequence[tuple[float, float]]) -> float:
    """Degrees of freedom of a sum of variance terms (v, df): (sum v)^2 / sum v^2 / df; inf when no term
    has a finite df or the sum is 0."""
    tot = sum(v for v, _ in terms)
    den = sum(v * v / d for v, d in terms if math.isfinite(d) and v > 0)
    return math.inf if tot <= 0 or den <= 0 else tot * tot / den


def _check_qualities(plan: AuditPlan, qualities: Mapping[int, float]) -> None:
    ids = {i for s in plan.strata for i in s.ids}
    outside = sorted(set(qualities) - ids)
    if outside:
        raise ValueError(f"qualities for task ids {outside} that are not in the window ({sorted(ids)})")
    missing = sorted(set(plan.audited) - set(qualities))
    if missing:
        raise ValueError(f"no quality for audited task ids {missing}")
    bad = {i: q for i, q in qualities.items() if not (0.0 <= q <= 1.0)}
    if bad:
        raise ValueError(f"qualities {bad} but expected F-scores in [0, 1]")


def window_estimate(plan: AuditPlan, qualities: Mapping[int, float]) -> WindowEstimate:
    """The window's delivered quality from the audited tasks' `qualities` (F-score in [0, 1] against the
    task's r = 1 audit reference; ids outside the audited ones are allowed only inside the window and are
    ignored).

    Stratified design: mean = sum_h (N_h / N) ybar_h, se^2 = sum_h (N_h / N)^2 (1 - n_h / N_h) s_h^2 / n_h.
    Simple design: the sample mean, se^2 = (1 - n / N) s^2 / n over the window. A census stratum
    (n_h = N_h) adds no variance. A stratum with one audit of several tasks has no s_h; it takes, in this
    order (never a silent 0): the plan's sd_prior for it ("prior"), the pooled s^2 of the window's other
    strata with >= 2 audits ("pooled"), or the largest S^2 values in [0, 1] allow, N_h / (4 (N_h - 1))
    ("bound", conservative).
    """
    _check_qualities(plan, qualities)
    N = plan.window_size
    if plan.audits == 0:
        return WindowEstimate(N, 0, None, None, None, "none")
    if plan.design == "simple":
        groups = [StratumPlan("window", tuple(i for s in plan.strata for i in s.ids), plan.audited)]
    else:
        groups = [s for s in plan.strata if s.size]
    y = {s.name: np.array([float(qualities[i]) for i in s.audited]) for s in groups}
    sampled = [s for s in groups if s.n >= 2]
    pooled_df = sum(s.n - 1 for s in sampled)
    pooled = (
        sum((s.n - 1) * float(np.var(y[s.name], ddof=1)) for s in sampled) / pooled_df if pooled_df else None
    )
    mean, terms, rules = 0.0, [], {}
    for s in groups:
        W = s.size / N
        mean += W * float(np.mean(y[s.name]))
        rule: VarianceRule
        if s.n == s.size:
            rule, s2, df = "census", 0.0, math.inf
        elif s.n >= 2:
            rule, s2, df = "sample", float(np.var(y[s.name], ddof=1)), float(s.n - 1)
        elif plan.sd_prior is not None and s.name in plan.sd_prior:
            rule, s2, df = "prior", plan.sd_prior[s.name] ** 2, math.inf
        elif pooled is not None:
            rule, s2, df = "pooled", pooled, float(pooled_df)
        else:
            rule, s2, df = "bound", _bound(s.size), math.inf
        rules[s.name] = rule
        terms.append((W * W * (1 - s.n / s.size) * s2 / s.n, df))
    var = sum(v for v, _ in terms)
    return WindowEstimate(N, plan.audits, mean, math.sqrt(var), _satterthwaite(terms), plan.design, rules)


def session_estimate(windows: Sequence[WindowEstimate], confidence: float = CONFIDENCE) -> SessionEstimate:
    """The long-term delivered quality over the windows that have audits, weighted by their tasks as
    A-hat is (queue.long_term_quality: sum_t a^t |I^t| / sum_t |I^t|), with se^2 = sum_w (N_w / N)^2
    se_w^2 (independent windows, N the audited windows' tasks) and a `confidence` interval: Student t
    with the Satterthwaite df of that sum (few audits make s_h^2 uncertain, and a normal interval then
    undercovers), normal when df is infinite.

    Windows without audits are left out, not filled with the model's prediction: a prediction has an
    error of the size of the gap to A (0.04-0.10 between windows, Eq. 1) that a zero variance would hide,
    and it would bias an estimate that is otherwise design-unbiased. The estimate and the interval are
    therefore about the `tasks_covered` tasks of the audited windows; the report must show that share.
    """
    if not 0 < confidence < 1:
        raise ValueError(f"{confidence=} but expected 0 < confidence < 1")
    total = sum(w.window_size for w in windows)
    done = [w for w in windows if w.audits > 0 and w.mean is not None and w.se is not None]
    audits = sum(w.audits for w in windows)
    N = sum(w.window_size for w in done)
    if not done or N == 0:
        return SessionEstimate(
            None, None, None, None, None, "none", confidence, audits, len(windows), 0, 0, total
        )
    mean = sum(w.window_size * (w.mean or 0.0) for w in done) / N
    terms = [
        ((w.window_size / N) ** 2 * (w.se or 0.0) ** 2, w.df if w.df is not None else math.inf) for w in done
    ]
    se = math.sqrt(sum(v for v, _ in terms))
    df = _satterthwaite(terms)
    z = (
        float(stats.t.ppf(0.5 + confidence / 2, df))
        if math.isfinite(df)
        else float(stats.norm.ppf(0.5 + confidence / 2))
    )
    kind: Literal["t", "normal"] = "t" if math.isfinite(df) else "normal"
    return SessionEstimate(
        mean,
        se,
        mean - z * se,
        mean + z * se,
        df,
        kind,
        confidence,
        audits,
        len(windows),
        len(done),
        N,
        total,
    )


def audit_budget(session_time_s: float, share: float, audit_task_s: float) -> int:
    """How many audits fit in `share` (in [0, 1], the user's budget, default 10 % in the flow) of
    `session_time_s`, one audit (a task at r = 1) taking `audit_task_s`: floor(share * T / t_audit)."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"{share=} but expected a share in [0, 1]")
    if not (math.isfinite(session_time_s) and session_time_s >= 0):
        raise ValueError(f"{session_time_s=} but expected a finite time >= 0")
    if not (math.isfinite(audit_task_s) and audit_task_s > 0):
        raise ValueError(f"{audit_task_s=} but expected a finite time > 0")
    return math.floor(share * session_time_s / audit_task_s + 1e-9)
