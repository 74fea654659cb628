"""Audits of delivered quality (models/audit.py, docs/audit.md): the sampler, the estimators, the budget."""

from __future__ import annotations

import contextlib
import io
import math
from pathlib import Path

import numpy as np
import pytest
from edgerecon.models.audit import (
    AuditPlan,
    DifferenceEstimate,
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
from edgerecon.models.controller import config_for, with_quality_curve
from edgerecon.models.simulation.audit_replay import (
    audit_coverage,
    audit_replay,
    difference_replay,
    replay_predictions,
    replay_windows,
)
from edgerecon.models.simulation.replay import ReplayResult, replay
from edgerecon.models.simulation.workloads import TraceWorkload
from edgerecon.models.testbed import authors_testbed
from hypothesis import given, settings
from hypothesis import strategies as st


def _window(rng: np.random.Generator, start: int, n_sel: int, n_skip: int) -> dict[int, float]:
    """A synthetic window with known per-task qualities: selected tasks near F(r) ~ 0.9, skipped ones
    lower and more spread (staleness grows with the distance to the last reconstructed task)."""
    sel = np.clip(rng.normal(0.9, 0.03, n_sel), 0, 1)
    skip = np.clip(0.88 - 0.02 * np.arange(1, n_skip + 1) + rng.normal(0, 0.05, n_skip), 0, 1)
    return {start + i: float(q) for i, q in enumerate(np.concatenate([sel, skip]))}


def _split(q: dict[int, float], n_sel: int) -> tuple[list[int], list[int]]:
    ids = sorted(q)
    return ids[:n_sel], ids[n_sel:]


def _estimate(plan: AuditPlan, q: dict[int, float]) -> WindowEstimate:
    return window_estimate(plan, {i: q[i] for i in plan.audited})


def test_stratified_estimate_is_unbiased():
    q = _window(np.random.default_rng(7), 0, 6, 19)
    sel, skip = _split(q, 6)
    truth = float(np.mean(list(q.values())))
    est, ses = [], []
    for seed in range(2000):
        plan = plan_audits(sel, skip, 8, np.random.default_rng(seed))  # 2 selected, 6 skipped
        w = _estimate(plan, q)
        est.append(w.mean)
        ses.append(w.se)
    # the Monte-Carlo error of the mean of 2000 estimates is sd / sqrt(2000)
    mc = float(np.std(est)) / math.sqrt(len(est))
    assert abs(float(np.mean(est)) - truth) < 4 * mc, (np.mean(est), truth, mc)
    # and se estimates the sampling sd (within 15 %: s_h^2 is unbiased, se slightly low through sqrt)
    assert float(np.mean(np.square(ses))) == pytest.approx(float(np.var(est)), rel=0.15)


def test_simple_design_is_unbiased_when_the_budget_is_below_the_strata():
    q = _window(np.random.default_rng(3), 0, 3, 10)
    sel, skip = _split(q, 3)
    truth = float(np.mean(list(q.values())))
    est = [_estimate(plan_audits(sel, skip, 1, np.random.default_rng(s)), q).mean for s in range(4000)]
    mc = float(np.std(est)) / math.sqrt(len(est))
    assert abs(float(np.mean(est)) - truth) < 4 * mc


def _session(seed: int, windows: int = 8) -> tuple[float, list]:
    rng = np.random.default_rng(seed)
    qs, ests = [], []
    for w in range(windows):
        n_sel, n_skip = int(rng.integers(3, 12)), int(rng.integers(10, 30))
        q = _window(rng, 100 * w, n_sel, n_skip)
        sel, skip = _split(q, n_sel)
        plan = plan_audits(sel, skip, 6, rng)
        qs.append(q)
        ests.append(_estimate(plan, q))
    allq = [v for q in qs for v in q.values()]
    return float(np.mean(allq)), ests


def test_session_interval_coverage_on_synthetic_sessions():
    hits = []
    for seed in range(300):
        truth, ests = _session(seed)
        s = session_estimate(ests)
        assert s.windows_audited == 8 and s.tasks_covered == s.tasks_total
        hits.append(s.low <= truth <= s.high)
    cover = float(np.mean(hits))
    assert 0.90 <= cover <= 0.98, cover


def test_session_weighting_is_by_tasks_like_a_hat():
    ests = [
        window_estimate(plan_audits([0], [1, 2, 3], 4, np.random.default_rng(0)), {0: 1, 1: 1, 2: 1, 3: 1})
    ]
    ests.append(window_estimate(plan_audits([10], [], 1, np.random.default_rng(0)), {10: 0.5}))
    s = session_estimate(ests)
    assert s.mean == pytest.approx((4 * 1.0 + 1 * 0.5) / 5)
    assert s.se == 0.0 and s.low == s.high == s.mean  # two census windows: known exactly


@settings(max_examples=200, deadline=None)
@given(
    n_sel=st.integers(0, 30),
    n_skip=st.integers(0, 60),
    budget=st.integers(0, 100),
    m=st.integers(1, 3),
    seed=st.integers(0, 2**32 - 1),
)
def test_budget_is_never_exceeded_and_both_strata_are_sampled(n_sel, n_skip, budget, m, seed):
    sel, skip = list(range(n_sel)), list(range(1000, 1000 + n_skip))
    plan = plan_audits(sel, skip, budget, np.random.default_rng(seed), min_per_stratum=m)
    assert plan.audits <= budget and plan.audits == min(budget, n_sel + n_skip)
    assert len(set(plan.audited)) == plan.audits and set(plan.audited) <= set(sel) | set(skip)
    nonempty = [s for s in plan.strata if s.size]
    if budget >= sum(min(m, s.size) for s in nonempty) and nonempty:
        assert plan.design == "stratified"
        assert all(s.n >= min(m, s.size) for s in nonempty)
        for s in plan.strata:
            assert all(plan.inclusion[i] == pytest.approx(s.n / s.size) for i in s.audited)
    elif plan.audits:
        assert plan.design == "simple"
        assert all(p == pytest.approx(plan.audits / (n_sel + n_skip)) for p in plan.inclusion.values())


def test_allocation_is_proportional_and_neyman_with_a_prior():
    sel, skip = list(range(10)), list(range(10, 40))
    prop = plan_audits(sel, skip, 8, np.random.default_rng(0))
    assert [s.n for s in prop.strata] == [2, 6] and prop.allocation == "proportional"
    ney = plan_audits(sel, skip, 8, np.random.default_rng(0), sd_prior={"selected": 0.3, "skipped": 0.05})
    # N_h S_h: 10 x 0.3 = 3 against 30 x 0.05 = 1.5: two thirds to the selected stratum
    assert [s.n for s in ney.strata] == [5, 3] and ney.allocation == "neyman"


def test_a_window_without_audits_is_reported_as_such():
    plan = plan_audits([1, 2], [3, 4, 5], 0, np.random.default_rng(0))
    w = window_estimate(plan, {})
    assert (w.audits, w.mean, w.se, w.df, w.design) == (0, None, None, None, "none")
    assert window_estimate(plan_audits([], [], 5, np.random.default_rng(0)), {}).audits == 0
    s = session_estimate([w])
    assert s.mean is None and s.low is None and s.interval == "none" and s.windows_audited == 0
    good = window_estimate(plan_audits([7], [8], 2, np.random.default_rng(0)), {7: 0.9, 8: 0.8})
    s = session_estimate([w, good])
    assert (s.windows, s.windows_audited, s.tasks_covered, s.tasks_total) == (2, 1, 2, 7)


def test_single_audit_strata_never_get_a_silent_zero_variance():
    rng = np.random.default_rng(1)
    plan = plan_audits([0, 1, 2], list(range(3, 13)), 2, rng)  # one audit per stratum
    q = dict.fromkeys(plan.audited, 0.8)
    w = window_estimate(plan, q)
    assert w.variance_rule == {"selected": "bound", "skipped": "bound"} and w.se > 0.1
    plan = plan_audits([0, 1, 2], list(range(3, 13)), 4, rng)  # 1 selected (of 3), 3 skipped
    q = {i: 0.7 + 0.05 * k for k, i in enumerate(plan.audited)}
    w = window_estimate(plan, q)
    assert w.variance_rule == {"selected": "pooled", "skipped": "sample"} and w.se > 0
    plan = plan_audits([0, 1, 2], list(range(3, 13)), 4, rng, sd_prior={"selected": 0.02})
    w = window_estimate(plan, {i: 0.8 for i in plan.audited})
    assert w.variance_rule["selected"] == "prior" and w.se > 0
    census = plan_audits([0], [1, 2], 3, rng)
    assert window_estimate(census, {0: 0.9, 1: 0.5, 2: 0.6}).se == 0.0  # all tasks audited: exact


def test_audit_budget():
    assert audit_budget(100.0, 0.1, 2.5) == 4
    assert audit_budget(100.0, 0.0, 2.5) == 0
    assert audit_budget(30.0, 0.1, 3.0) == 1  # exactly one, not 0.9999...
    for share in (-0.01, 1.01, math.nan):
        with pytest.raises(ValueError, match="share"):
            audit_budget(100.0, share, 1.0)
    with pytest.raises(ValueError, match="audit_task_s"):
        audit_budget(100.0, 0.1, 0.0)
    with pytest.raises(ValueError, match="session_time_s"):
        audit_budget(-1.0, 0.1, 1.0)


def test_bad_input_is_an_error_with_the_value():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="budget=-1"):
        plan_audits([1], [2], -1, rng)
    with pytest.raises(ValueError, match=r"\[2\] appear more than once"):
        plan_audits([1, 2], [2], 1, rng)
    with pytest.raises(ValueError, match="min_per_stratum=0"):
        plan_audits([1], [2], 1, rng, min_per_stratum=0)
    with pytest.raises(ValueError, match="sd_prior"):
        plan_audits([1], [2], 1, rng, sd_prior={"selected": -1.0})
    plan = plan_audits([1, 2], [3, 4], 2, rng)
    full = dict.fromkeys(plan.audited, 0.5)
    with pytest.raises(ValueError, match=r"\[9\] that are not in the window"):
        window_estimate(plan, {**full, 9: 0.5})
    with pytest.raises(ValueError, match="no quality for audited"):
        window_estimate(plan, {})
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        window_estimate(plan, {**full, plan.audited[0]: 1.2})
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        window_estimate(plan, {**full, plan.audited[0]: math.nan})
    with pytest.raises(ValueError, match="confidence"):
        session_estimate([], confidence=1.0)


# ---------------------------------------------------------------- the committed pose2sim trace

TRACE = Path(__file__).resolve().parents[2] / "benchmarks" / "traces" / "pose2sim_single.json.gz"


@pytest.fixture(scope="module")
def trace_replay() -> tuple[TraceWorkload, ReplayResult]:
    from edgerecon.tasks.measure.trace_format import read_trace

    pf = authors_testbed()
    wl = TraceWorkload(read_trace(TRACE), tuple(pf["servers"]), b=pf["b"])
    with contextlib.redirect_stdout(io.StringIO()):
        cfg = with_quality_curve(config_for(pf, 0.85, 3.0, "exact", 50), *wl.quality_curve())
    return wl, replay(wl, "arbitrary", cfg)


def test_replay_windows_reproduce_the_records(trace_replay):
    wl, res = trace_replay
    wins = replay_windows(wl, res)
    assert [len(w.selected) for w in wins] == [r["n_selected"] for r in res.records]
    assert sum(w.size for w in wins) == wl.n_tasks
    truth = sum(w.mean * w.size for w in wins) / wl.n_tasks
    assert truth == pytest.approx(res.long_term_quality, abs=1e-12)


def test_trace_interval_coverage_over_50_seeds(trace_replay):
    """Four audits a window (32 of 100 tasks): coverage 0.98 over seeds 0-49 (0.961 over 1000 seeds)."""
    wl, res = trace_replay
    cov = audit_coverage(wl, res, range(50), per_window=4)
    assert cov.estimated == 50 and cov.windows_audited == cov.windows == 8
    assert 0.90 <= cov.coverage <= 0.98, cov
    assert abs(cov.mean_estimate - cov.true_long_term_quality) < 0.01


def test_a_ten_percent_budget_buys_no_audit_on_the_trace(trace_replay):
    """The replayed session lasts 42.8 s and one audit at r = 1 takes 8.0 s on the faster server: 10 %
    buys floor(0.53) = 0 audits, and the report says so (no estimate, no interval), rather than a number."""
    wl, res = trace_replay
    out = audit_replay(wl, res, 0, share=0.1)
    assert out.budget == 0 and out.estimate.mean is None and out.covers is None
    assert out.true_long_term_quality == pytest.approx(res.long_term_quality)
    part = audit_replay(wl, res, 0, share=0.5)  # 2 audits: 2 of 8 windows, the interval says so
    assert part.budget == 2 and part.estimate.windows_audited == 2 and part.estimate.tasks_covered == 26


# ---------------------------------------------------------------- the session design (difference estimator)


Stream = list[tuple[list[int], list[int], dict[int, float]]]


def _stream(rng: np.random.Generator, windows: int = 8) -> Stream:
    """A synthetic session streamed window by window: (selected ids, skipped ids, every task's quality)."""
    out, start = [], 0
    for _ in range(windows):
        n_sel, n_skip = int(rng.integers(1, 5)), int(rng.integers(5, 20))
        q = _window(rng, start, n_sel, n_skip)
        sel, skip = _split(q, n_sel)
        out.append((sel, skip, q))
        start += n_sel + n_skip
    return out


def _predict(stream, bias_sel: float, bias_skip: float) -> tuple[dict[int, float], dict[int, str]]:
    """A deliberately wrong model: selected tasks predicted 0.9 + bias_sel, skipped ones 0.8 + bias_skip."""
    pred, strata = {}, {}
    for sel, skip, _ in stream:
        pred.update(dict.fromkeys(sel, 0.9 + bias_sel))
        pred.update(dict.fromkeys(skip, 0.8 + bias_skip))
        strata.update(dict.fromkeys(sel, "selected"))
        strata.update(dict.fromkeys(skip, "skipped"))
    return pred, strata


def _run_design(stream, pred, strata, budget: int, seed: int) -> tuple[float, DifferenceEstimate]:
    truth_q = {i: v for _, _, q in stream for i, v in q.items()}
    sampler = SystematicSampler.create(session_pi(budget, len(truth_q)), np.random.default_rng(seed))
    audited = {}
    for sel, skip, q in stream:
        audited.update({i: q[i] for i in sampler.window(sel, skip)})
    return float(np.mean(list(truth_q.values()))), difference_estimate(pred, strata, audited)


def test_the_sampler_gives_every_task_its_probability_and_spends_the_budget():
    ids = list(range(37))
    hits = np.zeros(len(ids))
    for seed in range(4000):
        s = SystematicSampler.create(0.15, np.random.default_rng(seed))
        got = s.take("skipped", ids[:10]) + s.take("skipped", ids[10:])  # streamed in two windows
        assert len(got) in (math.floor(37 * 0.15), math.ceil(37 * 0.15))
        hits[got] += 1
    assert np.allclose(hits / 4000, 0.15, atol=4 * math.sqrt(0.15 * 0.85 / 4000))


@pytest.mark.parametrize("bias", [(0.0, 0.0), (-0.08, 0.12)])
def test_the_difference_estimate_is_unbiased_whatever_the_model(bias):
    stream = _stream(np.random.default_rng(11))
    pred, strata = _predict(stream, *bias)
    runs = [_run_design(stream, pred, strata, 12, seed) for seed in range(2000)]
    truth = runs[0][0]
    est = np.array([e.mean for _, e in runs])
    mc = float(np.std(est)) / math.sqrt(len(est))
    assert abs(float(est.mean()) - truth) < 4 * mc, (est.mean(), truth, mc)
    # the model alone is off by what bias says: the audits correct it
    assert abs(runs[0][1].predicted_mean - truth) > (0.05 if bias[1] else 0.0)


def test_the_difference_interval_covers_over_seeds():
    """Fresh synthetic sessions (qualities redrawn each seed), 10 audits of ~100 tasks, a biased model."""
    covers = []
    for seed in range(400):
        stream = _stream(np.random.default_rng(1000 + seed))
        pred, strata = _predict(stream, 0.03, -0.06)
        truth, e = _run_design(stream, pred, strata, 10, seed)
        covers.append(e.covers(truth))
    cov = float(np.mean([c for c in covers if c is not None]))
    assert 0.90 <= cov <= 0.99, cov


def test_one_audit_gives_an_estimate_but_no_interval_unless_a_prior():
    pred = {0: 0.9, 1: 0.8, 2: 0.8}
    strata = {0: "selected", 1: "skipped", 2: "skipped"}
    e = difference_estimate(pred, strata, {1: 0.7})
    assert e.mean == pytest.approx((0.9 + 0.8 + 0.8) / 3 - 0.1) and e.se is None and e.covers(0.5) is None
    p = difference_estimate(pred, strata, {1: 0.7}, sd_prior=0.05)
    assert p.se is not None and p.low < p.mean < p.high
    assert {s.name: s.rule for s in p.strata} == {"selected": "collapsed-prior", "skipped": "prior"}
    with pytest.raises(ValueError, match="no prediction"):
        difference_estimate(pred, strata, {9: 0.5})
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        difference_estimate(pred, strata, {1: 1.5})


def test_split_prediction_keeps_the_window_mean():
    v = split_prediction(0.8, 0.95, 3, 10)
    assert (0.95 * 3 + v * 7) / 10 == pytest.approx(0.8)
    assert split_prediction(0.9, 0.9, 4, 4) == 0.9 and 0.0 <= split_prediction(0.1, 1.0, 5, 6) <= 1.0


def test_session_design_on_the_trace_is_unbiased_and_covers(trace_replay):
    """About eight audits over the whole 100-task session (pi = 0.08 in both strata): coverage over 50
    seeds >= 0.90 (the SRS variance is conservative for a systematic sample), mean estimate within 0.01."""
    wl, res = trace_replay
    wins = replay_windows(wl, res)
    with contextlib.redirect_stdout(io.StringIO()):
        cfg = with_quality_curve(config_for(authors_testbed(), 0.85, 3.0, "exact", 50), *wl.quality_curve())
    pred, strata = replay_predictions(res, wins, cfg.f)
    runs = [difference_replay(wins, pred, strata, 8, s) for s in range(50)]
    assert all(7 <= r.audits <= 9 for r in runs)  # floor or ceil of N_h pi in each of the two strata
    cov = np.mean([r.covers for r in runs])
    assert cov >= 0.90, cov
    assert abs(np.mean([r.estimate.mean for r in runs]) - runs[0].true_long_term_quality) < 0.01
