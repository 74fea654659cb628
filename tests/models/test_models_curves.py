"""Fitted models of Sections 4.2-4.3: fits recover known curves, failures keep the last weights."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from edgerecon.models.curves import (
    ServerModel,
    exp_decay,
    expected_quality,
    fit_exp_decay,
    fit_quadratic,
    fit_quality_vs_ratio,
    quality_vs_ratio,
    selected_share,
    smallest_ratio_for_quality,
    threshold_for_share,
)
from edgerecon.models.testbed import TESTBED_F, TESTBED_J, TESTBED_SERVERS, TESTBED_W
from numpy.testing import assert_allclose

J = TESTBED_J
F = TESTBED_F
S1 = TESTBED_SERVERS[0]


def test_fit_recovers_a_and_s_curves_with_noise():
    rng = np.random.default_rng(1)
    d = np.linspace(0.005, 0.08, 25)
    y = exp_decay(d, *J) + rng.normal(0, 1e-3, d.size)
    res = fit_exp_decay(d, y)
    assert res.ok, res.message
    assert_allclose(exp_decay(d, *res.weights), exp_decay(d, *J), atol=3e-3)
    s_true = (2.0, 60.0, 0.1)
    res = fit_exp_decay(d, exp_decay(d, *s_true))
    assert_allclose(res.weights, s_true, rtol=1e-4)


def test_fit_of_f_and_quadratics_recovers_coefficients():
    r = np.linspace(0.2, 1.0, 12)
    assert_allclose(fit_quality_vs_ratio(r, quality_vs_ratio(r, F)), F, rtol=1e-5)
    x = np.arange(1, 11)
    assert_allclose(fit_quadratic(x, S1.batch_time_full(x)), S1.g, rtol=1e-9)
    assert_allclose(fit_quadratic(r, S1.single_time(r)), S1.h, rtol=1e-9)


def test_ill_conditioned_fit_keeps_last_weights_and_says_so():
    last = (0.3, 10.0, 0.7)
    res = fit_exp_decay([0.02, 0.02, 0.02, 0.03], [0.9, 0.91, 0.9, 0.88], last=last)
    assert not res.ok and res.weights == last and "ill-conditioned" in res.message
    res = fit_exp_decay([0.01, 0.02, 0.03, 0.04], [np.nan, 0.9, 0.8, 0.7], last=last)
    assert not res.ok and res.weights == last


def test_s_is_clipped_and_inverse_matches():
    w = TESTBED_W
    assert selected_share(0.005, w) == 1.0
    assert selected_share(0.08, w, window=2) == 0.5  # clipped at 1/X
    d = threshold_for_share(0.2, w)
    assert_allclose(selected_share(d, w), 0.2)


def test_eq2_batch_time_uses_o_norm_and_idle_server_takes_no_time():
    assert float(S1.batch_time(0, 0.5)) == 0.0
    expect = S1.single_time(0.6) / 10.324 * S1.batch_time_full(5)
    assert_allclose(S1.batch_time(5, 0.6), expect)
    no_norm = ServerModel("s", S1.h, S1.g, 4, 10)
    assert_allclose(no_norm.batch_time(5, 1.0), S1.batch_time_full(5))  # O(r)/O(1) = 1 at r = 1


def test_expected_quality_is_eq1_and_baseline_ratio_meets_a():
    assert_allclose(expected_quality(0.03, 0.7, J, F), exp_decay(0.03, *J) * quality_vs_ratio(0.7, F))
    r = smallest_ratio_for_quality(0.85, F, (0.2, 0.95))
    assert_allclose(quality_vs_ratio(r, F), 0.85, atol=1e-9)
    assert smallest_ratio_for_quality(0.99, F, (0.2, 0.95)) == 0.95


def test_server_model_rejects_bad_limits():
    with pytest.raises(ValueError, match="x_max"):
        ServerModel("bad", S1.h, S1.g, 12, 10)


def test_a_steep_fall_far_from_zero_gives_a_fit_result_not_an_overflow():
    """Observations falling by 1e3 within 0.001 around d = 0.07 (a cold start with a wrong prior): the
    log-linear start's intercept log p1 is ~1000 there, beyond exp's range; the fit still answers."""
    res = fit_exp_decay([0.07, 0.0705, 0.071], [0.9, 1e-3, 2e-5])
    assert isinstance(res.ok, bool) and len(res.weights) == 3


# ------------------------------------------------------------ Eq. 2 corrected online (controller)
def _step_controller(**cfg):
    from edgerecon.models.controller import Controller, ControllerConfig

    cfg = ControllerConfig(strategy="fixed", window_max=40, method="exact", **cfg)
    return Controller(cfg, TESTBED_SERVERS)


def _run_epochs(c, epochs, factor):
    """Epochs whose every server takes factor(t) x its uncorrected C_k(x_k, r); the corrections after each."""
    from edgerecon.models.controller import Observation

    seen = []
    for t in epochs:
        p = c.plan(t)
        a = c.assign(t, 6)
        times = {n: factor(t) * float(c.servers[n].batch_time(x, p.r)) for n, x in a.x.items() if x > 0}
        c.observe(t, Observation(40, 6, 0.85, times, 8.0))
        seen.append(dict(c.time_correction))
    return seen


def test_time_correction_tracks_a_step_change_beyond_the_old_cap_of_two():
    """The load triples at epoch 6 (a box another job now shares): the correction follows it to 3.0 within
    a few epochs, not stopped at the former cap of 2.0, and the predicted epoch time follows too."""
    c = _step_controller()
    seen = _run_epochs(c, range(1, 13), lambda t: 1.0 if t <= 5 else 3.0)
    busy = [n for n in c.servers if any(r.x.get(n, 0) > 0 for r in c.records)]
    assert busy
    for n in busy:
        assert_allclose(seen[4][n], 1.0, rtol=1e-9)  # no error yet: no correction
        assert seen[6][n] > 2.0  # two epochs after the step: past the old cap
        assert_allclose(seen[-1][n], 3.0, rtol=0.05)  # seven after it: the step, but for 0.6^7 of its log
    errs = c.epoch_time_errors()
    # |Z - alpha| / alpha: 2/3 at the step, then shrinking every epoch, under 0.06 seven epochs on
    assert errs[5] > 0.6 and all(b < a for a, b in itertools.pairwise(errs[5:])) and errs[-1] < 0.06
    assert not c.warnings  # 3x is well inside the bounds: nothing to warn of


def test_time_correction_bound_is_a_warning_not_a_silent_cap():
    c = _step_controller(time_bounds=(0.5, 2.0))
    seen = _run_epochs(c, range(1, 6), lambda t: 5.0)
    busy = [n for n in c.servers if any(r.x.get(n, 0) > 0 for r in c.records)]
    assert all(seen[-1][n] == 2.0 for n in busy)
    assert any("above 2x" in w for w in c.warnings) and any(n in " ".join(c.warnings) for n in busy)


def test_one_outlier_epoch_moves_the_correction_by_at_most_the_innovation_bound():
    """Epoch 1 observes ~0 s (a task reused, not run: seen on pose2sim_single), then the servers take 1.5x
    their profile: the correction drops by at most the innovation bound (4x), not to the floor of 0.05,
    and then follows the real 1.5x."""
    c = _step_controller()
    seen = _run_epochs(c, range(1, 9), lambda t: 1e-4 if t == 1 else 1.5)
    busy = [n for n in c.servers if c.records[0].x.get(n, 0) > 0]
    assert busy
    for n in busy:
        assert_allclose(seen[0][n], 0.25, rtol=1e-9)  # exp(-log 4): the outlier's step, bounded
        assert_allclose(seen[-1][n], 1.5, rtol=0.05)
    assert not c.warnings
