"""Weight updates of Section 5.2: profiling partitions, forgetting refits, falling prediction error."""

from __future__ import annotations

import numpy as np
from edgerecon.models.curves import exp_decay
from edgerecon.models.learning import CurveLearner, profiling_plan
from edgerecon.models.testbed import TESTBED_J

PRIOR = TESTBED_J  # the authors' A(d)
TRUTH = (0.15, 25.0, 0.82)  # the scene differs from the prior


def test_profiling_plan_shares_the_threshold_range_among_servers():
    plan = profiling_plan((0.005, 0.08), ["a", "b", "c"], per_server=2)
    ds = sorted(d for v in plan.values() for d in v)
    assert [len(v) for v in plan.values()] == [2, 2, 2]
    assert ds[0] == 0.005 and abs(ds[-1] - 0.08) < 1e-12 and len(set(ds)) == 6


def _error(learner: CurveLearner) -> float:
    d = np.linspace(0.005, 0.08, 50)
    return float(np.mean(np.abs(exp_decay(d, *learner.weights) - exp_decay(d, *TRUTH))))


def test_prediction_error_falls_as_observations_accumulate():
    rng = np.random.default_rng(5)
    learner = CurveLearner(PRIOR, forgetting=0.9, anchor_weight=0.05)
    learner.anchor_prior((0.005, 0.08))
    errors = [_error(learner)]
    for epoch in range(1, 41):
        d = float(rng.uniform(0.005, 0.08))
        learner.add(epoch, d, float(exp_decay(d, *TRUTH) + rng.normal(0, 0.01)))
        learner.refit(epoch)
        errors.append(_error(learner))
    assert errors[3] < errors[0]
    assert np.mean(errors[-10:]) < 0.5 * errors[0]
    assert np.mean(errors[-10:]) < np.mean(errors[1:6])


def test_forgetting_follows_a_drifting_scene():
    rng = np.random.default_rng(6)
    fast = CurveLearner(PRIOR, forgetting=0.7, anchor_weight=0.01)
    slow = CurveLearner(PRIOR, forgetting=1.0, anchor_weight=0.01)
    for lr in (fast, slow):
        lr.anchor_prior((0.005, 0.08))
    for epoch in range(1, 61):
        truth = PRIOR if epoch <= 30 else TRUTH  # the content changes half way
        d = float(rng.uniform(0.005, 0.08))
        y = float(exp_decay(d, *truth) + rng.normal(0, 0.005))
        for lr in (fast, slow):
            lr.add(epoch, d, y)
            lr.refit(epoch)
    assert _error(fast) < _error(slow)


def test_failed_refit_keeps_weights_and_reports():
    learner = CurveLearner(PRIOR)
    learner.add(1, 0.02, 0.9)
    res = learner.refit(1)  # no anchors, one observation: ill-conditioned
    assert not res.ok and learner.weights == PRIOR and "ill-conditioned" in res.message
