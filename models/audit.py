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
    "DifferenceEstimate",
    "SessionEstimate",
    "StratumPlan",
    "StratumResiduals",
    "SystematicSampler",
    "WindowEstimate",
    "audit_budget",
    "difference_estimate",
    "plan_audits",
    "session_estimate",
    "session_pi",
    "split_prediction",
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


# ----------------------------------------------------------------------------------------------------------
# The session design (issue 21, docs/audit.md "A design the budget can pay for"): a handful of audits per
# *session*, not per window. Every task carries the model's predicted quality m_i (F(r) of Eq. 1 for a
# selected task, the staleness prediction A(d) of Sec. 5.2 / 5.4 for a skipped one); the audits estimate
# the mean residual e = y - m of each stratum, and the estimate is the mean prediction plus the stratified
# mean residual (a difference estimator): unbiased whatever the model, its variance from the residuals.


@dataclass
class SystematicSampler:
    """Which tasks to audit, as they stream in: one systematic sample per stratum (selected, skipped) with
    inclusion probability `pi[h]` (Madow's rule: the k-th task of stratum h is audited when the interval
    (u_h + k pi_h, u_h + (k + 1) pi_h] holds an integer, u_h ~ U(0, 1) drawn once). Every task of the
    stratum has probability exactly pi_h whatever the session's length, and a stratum of N_h tasks gets
    floor or ceil of N_h pi_h audits: a budget is spent evenly over the session without knowing its
    length. The sampler decides a task's audit before its quality is known, so the sample is independent
    of the residuals (the design's randomness is u alone, recorded as `start`)."""

    pi: dict[str, float]
    start: dict[str, float]
    seen: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STRATA, 0))

    @classmethod
    def create(cls, pi: Mapping[str, float] | float, rng: np.random.Generator) -> SystematicSampler:
        probs = dict.fromkeys(STRATA, float(pi)) if isinstance(pi, int | float) else dict(pi)
        bad = {k: v for k, v in probs.items() if k not in STRATA or not (0.0 <= v <= 1.0)}
        if bad or set(probs) != set(STRATA):
            raise ValueError(f"pi={probs} but expected a probability in [0, 1] for each of {STRATA}")
        return cls(probs, {h: float(rng.uniform()) for h in STRATA})

    def take(self, stratum: str, ids: Sequence[int]) -> list[int]:
        """The ids of `stratum`'s next tasks (in their order) that are audited; advances the stream."""
        if stratum not in STRATA:
            raise ValueError(f"{stratum=} but expected one of {STRATA}")
        p, u, k0 = self.pi[stratum], self.start[stratum], self.seen[stratum]
        out = [int(i) for k, i in enumerate(ids, k0) if math.floor(u + (k + 1) * p) > math.floor(u + k * p)]
        self.seen[stratum] = k0 + len(ids)
        return out

    def window(self, selected: Sequence[int], skipped: Sequence[int]) -> list[int]:
        """The audited ids of one window (its selected and its skipped tasks, each in time order)."""
        return sorted(self.take("selected", selected) + self.take("skipped", skipped))


def session_pi(budget: int, expected_tasks: int) -> float:
    """The inclusion probability that spends `budget` audits over about `expected_tasks` tasks."""
    if budget < 0 or expected_tasks < 0:
        raise ValueError(f"{budget=}, {expected_tasks=} but expected both >= 0")
    return 0.0 if expected_tasks == 0 else min(1.0, budget / expected_tasks)


@dataclass(frozen=True)
class StratumResiduals:
    """One stratum's share of the difference estimate: N_h tasks, n_h audits, their mean residual (None
    without an audit: the stratum then borrows the pooled one, `rule` "collapsed"), s_h^2 and where the
    variance came from (`rule`: sample, census, pooled, prior, bound, collapsed)."""

    name: str
    size: int
    audits: int
    predicted_mean: float
    residual_mean: float | None
    residual_var: float | None
    rule: str


@dataclass(frozen=True)
class DifferenceEstimate:
    """The difference (model-assisted) estimate of the mean delivered quality of `tasks` tasks: the
    model's `predicted_mean` plus the stratified mean residual of the audits. `se`, the `confidence`
    interval [low, high] (Student t, `df` Satterthwaite degrees of freedom) are None with fewer than two
    audits and no variance prior: one residual says nothing of its spread."""

    mean: float | None
    se: float | None
    low: float | None
    high: float | None
    df: float | None
    confidence: float
    audits: int
    tasks: int
    predicted_mean: float
    strata: tuple[StratumResiduals, ...]

    def covers(self, value: float) -> bool | None:
        if self.low is None or self.high is None:
            return None
        return self.low - 1e-12 <= value <= self.high + 1e-12


def difference_estimate(
    predicted: Mapping[int, float],
    strata: Mapping[int, str],
    audited: Mapping[int, float],
    confidence: float = CONFIDENCE,
    sd_prior: float | None = None,
    fpc: bool = True,
) -> DifferenceEstimate:
    """The delivered quality of the tasks in `predicted` (id -> the model's prediction m_i, clipped to
    [0, 1]) from the `audited` ones (id -> the F-score of what was delivered against its r = 1 audit).

    mean = (1/N) sum_i m_i + sum_h (N_h / N) ebar_h, ebar_h the mean residual y - m of stratum h's audits
    (`strata`: id -> "selected" / "skipped"). With each stratum sampled at a fixed rate independently of
    the residuals (`SystematicSampler`), E[ebar_h] is the stratum's mean residual, so the estimate is
    unbiased whatever m is; a good m only makes the residuals, and so the variance, small.
    se^2 = sum_h (N_h / N)^2 (1 - n_h / N_h) s_h^2 / n_h (no finite-population factor when `fpc` is
    False: a window's estimate borrows residuals of other windows). A stratum with one audit takes the
    pooled s^2 of the other stratum (df of that), else `sd_prior`^2 (say, the residual sd of the F(r) fit
    to the profiling reconstructions: those are not random audits and never enter the mean), else no
    interval. A stratum without an audit borrows the pooled mean residual ("collapsed": the estimate
    then leans on the two strata's residuals being alike, and the interval is widened by that stratum's
    own variance term, taken from the pooled s^2).
    """
    if not 0 < confidence < 1:
        raise ValueError(f"{confidence=} but expected 0 < confidence < 1")
    ids = set(predicted)
    outside = sorted(set(audited) - ids)
    if outside:
        raise ValueError(f"audited task ids {outside} have no prediction")
    missing = sorted(ids - set(strata))
    if missing:
        raise ValueError(f"task ids {missing[:10]} have no stratum")
    wrong = {i: h for i, h in strata.items() if i in ids and h not in STRATA}
    if wrong:
        raise ValueError(f"strata {dict(list(wrong.items())[:5])} but expected one of {STRATA}")
    bad = {i: q for i, q in audited.items() if not (0.0 <= q <= 1.0)}
    if bad:
        raise ValueError(f"audited qualities {bad} but expected F-scores in [0, 1]")
    m = {i: min(1.0, max(0.0, float(v))) for i, v in predicted.items()}
    N = len(m)
    pred_mean = sum(m.values()) / N if N else 0.0
    res = {h: [float(audited[i]) - m[i] for i in sorted(audited) if strata[i] == h] for h in STRATA}
    sizes = {h: sum(1 for i in m if strata[i] == h) for h in STRATA}
    means = {h: sum(m[i] for i in m if strata[i] == h) / sizes[h] if sizes[h] else 0.0 for h in STRATA}
    allres = [e for h in STRATA for e in res[h]]
    n = len(allres)
    if N == 0 or n == 0:
        empty = tuple(StratumResiduals(h, sizes[h], 0, means[h], None, None, "none") for h in STRATA)
        return DifferenceEstimate(None, None, None, None, None, confidence, n, N, pred_mean, empty)
    pooled_mean = sum(allres) / n
    sampled = [h for h in STRATA if len(res[h]) >= 2]
    pooled_df = sum(len(res[h]) - 1 for h in sampled)
    pooled_var = (
        sum((len(res[h]) - 1) * float(np.var(res[h], ddof=1)) for h in sampled) / pooled_df
        if pooled_df
        else (float(np.var(allres, ddof=1)) if n >= 2 else None)
    )
    pooled_df = pooled_df or (n - 1)
    rows: list[StratumResiduals] = []
    terms: list[tuple[float, float]] = []
    mean, known = pred_mean, True
    for h in STRATA:
        N_h, e = sizes[h], res[h]
        if N_h == 0:
            rows.append(StratumResiduals(h, 0, 0, 0.0, None, None, "empty"))
            continue
        W, n_h = N_h / N, len(e)
        ebar = sum(e) / n_h if n_h else pooled_mean
        mean += W * ebar
        f = n_h / N_h if fpc else 0.0
        if n_h and n_h >= N_h and fpc:
            rule, s2, df = "census", 0.0, math.inf
        elif n_h >= 2:
            rule, s2, df = "sample", float(np.var(e, ddof=1)), float(n_h - 1)
        elif pooled_var is not None:
            rule, s2, df = "pooled", pooled_var, float(pooled_df)
        elif sd_prior is not None:
            rule, s2, df = "prior", float(sd_prior) ** 2, math.inf
        else:
            rule, s2, df, known = "none", None, None, False
        if n_h == 0:  # collapsed: the borrowed mean residual carries the pooled sample's variance
            rule = f"collapsed-{rule}"
            n_eff = n
        else:
            n_eff = n_h
        if s2 is not None and df is not None:
            terms.append((W * W * (1 - f) * s2 / n_eff, df))
        rows.append(StratumResiduals(h, N_h, n_h, means[h], (sum(e) / n_h) if n_h else None, s2, rule))
    if not known:
        return DifferenceEstimate(mean, None, None, None, None, confidence, n, N, pred_mean, tuple(rows))
    var = sum(v for v, _ in terms)
    se = math.sqrt(var)
    df_all = _satterthwaite(terms)
    z = (
        float(stats.t.ppf(0.5 + confidence / 2, df_all))
        if math.isfinite(df_all)
        else float(stats.norm.ppf(0.5 + confidence / 2))
    )
    return DifferenceEstimate(
        mean, se, mean - z * se, mean + z * se, df_all, confidence, n, N, pred_mean, tuple(rows)
    )


def split_prediction(window_mean: float, selected_quality: float, n_selected: int, n_tasks: int) -> float:
    """A skipped task's predicted quality when the model predicts the window's mean (Eq. 1: A(d) F(r))
    and a selected task's (F(r)): what the skipped ones must average for the window to have that mean,
    in [0, 1]. With no skipped task, the window's mean."""
    if n_tasks <= n_selected:
        return min(1.0, max(0.0, window_mean))
    v = (window_mean * n_tasks - selected_quality * n_selected) / (n_tasks - n_selected)
    return min(1.0, max(0.0, v))
