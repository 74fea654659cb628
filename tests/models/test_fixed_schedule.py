"""Issue 22, "a fair baseline": ``baseline`` reads its r off the profile's measured points (interpolated
between them, never the concave fit that F(1) = 1 pulls up) and corrects it between epochs from the
observed quality, in the replay as in the flow (both build it with ``fixed_schedule``)."""

from __future__ import annotations

import pytest
from edgerecon.models.controller import Observation, config_for
from edgerecon.models.curves import fit_quality_vs_ratio, quality_vs_ratio, smallest_ratio_for_quality
from edgerecon.models.fixed_schedule import MeasuredCurve, fixed_schedule, schedule_ratio
from edgerecon.models.simulation.replay import replay
from edgerecon.models.simulation.workloads import TestbedWorkload
from edgerecon.models.testbed import authors_testbed

PF = authors_testbed()
SERVERS = tuple(PF["servers"])
# A profile like the capture: the r = 1 task scored against its own r = 1 reference (1.0).
RATIOS = [1.0, 0.7, 0.5, 0.35, 0.2]
SCORES = [1.0, 0.809, 0.74, 0.62, 0.40]


def test_the_measured_rule_interpolates_between_measured_ratios():
    c = MeasuredCurve.from_profile(RATIOS, SCORES)
    assert c.ratios == (0.2, 0.35, 0.5, 0.7, 1.0)  # r = 1 is the measured range's end
    assert c.quality(0.6) == pytest.approx((0.74 + 0.809) / 2)
    r = c.ratio_for(0.78, c.r_range(PF["r_bounds"]))
    assert r == pytest.approx(0.5 + (0.78 - 0.74) / (0.809 - 0.74) * 0.2)
    assert c.quality(r) == pytest.approx(0.78)
    assert c.ratio_for(0.3, (0.2, 0.7)) == 0.2  # met at the smallest measured ratio
    # the fit, pulled up by F(1) = 1, reads a smaller r for the same A: the bias of issue 22
    f = fit_quality_vs_ratio(RATIOS, SCORES)
    assert smallest_ratio_for_quality(0.78, f, PF["r_bounds"]) < r - 0.02


def test_an_A_above_every_ratio_below_1_is_read_on_the_chord_to_r1():
    """pose2sim_single's case: F(0.7) = 0.809 < A = 0.85. The r = 1 point (every task at r = 1 scores 1
    against references made at r = 1) ends the measured range, so the rule reads r on the chord from 0.7 to
    it; left out, r could never pass 0.7 and the baseline ended 0.09 below A."""
    c = MeasuredCurve.from_profile(RATIOS, SCORES)
    r = c.ratio_for(0.85, c.r_range((0.2, 1.0)))
    assert r == pytest.approx(0.7 + (0.85 - 0.809) / (1.0 - 0.809) * 0.3) and 0.7 < r < 1.0
    other = MeasuredCurve.from_profile(RATIOS, [0.9, *SCORES[1:]])  # r = 1 against another reference
    r_other = other.ratio_for(0.85, other.r_range((0.2, 1.0)))
    assert r_other == pytest.approx(0.7 + (0.85 - 0.809) / 0.091 * 0.3)
    assert other.ratio_for(0.95, other.r_range((0.2, 1.0))) == 1.0  # not met: the largest measured ratio
    with pytest.raises(ValueError, match="below r = 1"):
        MeasuredCurve.from_profile([1.0], [1.0])


def test_the_flow_and_the_replay_start_from_the_same_rule():
    s = fixed_schedule("baseline", 0.78, SERVERS, 100, PF["f"], PF["r_bounds"], (RATIOS, SCORES))
    assert s.plan(1)["r"] == pytest.approx(
        MeasuredCurve.from_profile(RATIOS, SCORES).ratio_for(0.78, (0.2, 1.0))
    )
    assert schedule_ratio("baseline", 0.78, PF["f"], PF["r_bounds"], s.curve) == pytest.approx(s.r)
    # without a profile the fitted F(r) sampled: the old rule to the sampling's chord error
    plain = fixed_schedule("baseline", 0.85, SERVERS, 100, PF["f"], PF["r_bounds"])
    assert plain.r == pytest.approx(smallest_ratio_for_quality(0.85, PF["f"], PF["r_bounds"]), abs=5e-3)
    assert fixed_schedule("traditional", 0.85, SERVERS, 100, PF["f"], PF["r_bounds"]).plan(1)["r"] == 1.0


def test_the_correction_raises_r_when_the_scene_scores_below_the_profile():
    s = fixed_schedule("baseline", 0.78, SERVERS, 180, PF["f"], PF["r_bounds"], (RATIOS, SCORES))
    r1 = s.plan(1)["r"]
    s.assign(1, 18)
    s.observe(1, Observation(18, 18, 0.74, {}))  # 0.04 below what the profile promised at r1
    r2 = s.plan(2)["r"]
    assert r2 > r1 and s.correction.bias == pytest.approx(-0.02)
    assert r2 <= s.r_range[1]  # within the measured range


def _biased_points(bias: float) -> tuple[list[float], list[float]]:
    """The workload's F(r) measured `bias` too high (one task's profile flatters the scene, as in issue
    22), with the self-reference point at r = 1."""
    rs = [0.2, 0.35, 0.5, 0.7]
    return [*rs, 1.0], [float(quality_vs_ratio(r, PF["f"])) + bias for r in rs] + [1.0]


@pytest.mark.parametrize("A", [0.8, 0.85])
def test_the_corrected_baseline_ends_within_001_of_A_in_a_replay(A):
    """TestbedWorkload, 400 tasks, seeds 0-2, the profile 0.04 too optimistic: the uncorrected fixed r ends
    more than 0.02 below A, the corrected one within 0.01, each window at one r in the measured range."""
    cfg = config_for(PF, A, 3.0, "exact", 50)
    pts = _biased_points(0.04)
    for seed in range(3):
        wl = TestbedWorkload.from_profile(PF, n_tasks=400, seed=seed)
        fixed = replay(wl, "baseline", cfg, quality_points=pts, correct_baseline=False)
        corrected = replay(wl, "baseline", cfg, quality_points=pts)
        assert fixed.long_term_quality < A - 0.02, (seed, fixed.long_term_quality)
        assert corrected.abs_quality_gap <= 0.01, (seed, corrected.long_term_quality)
        assert corrected.executed_tasks == 400  # no DD: every task runs
        assert 0.2 <= corrected.mean_r <= 0.7 and corrected.mean_r > fixed.mean_r


def test_the_flow_hands_the_profile_points_to_the_baseline():
    """The flow builds its schedule with ``flows.control.make_controller`` from the run's quality profile
    record (``measured_points``): the same ``fixed_schedule`` as the replay, from the same points."""
    from edgerecon.cluster.inventory import load_inventory
    from edgerecon.flows.control import make_controller, measured_points

    prof = {"ratios": RATIOS, "fscores": SCORES}
    assert measured_points(prof) == (RATIOS, SCORES)
    assert measured_points(None) is None and measured_points({"ratios": [1.0], "fscores": [1.0]}) is None
    inv = load_inventory()
    kw = dict(A=0.78, V=3.0, window_max=50, total_tasks=40)
    sched = make_controller(inv, strategy="baseline", quality_points=measured_points(prof), **kw)
    same = fixed_schedule(
        "baseline", 0.78, inv.server_models(), 40, PF["f"], PF["r_bounds"], (RATIOS, SCORES)
    )
    assert sched.plan(1)["r"] == pytest.approx(same.plan(1)["r"]) and sched.curve == same.curve
