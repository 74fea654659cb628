"""Which quality the controller observes and on what scale (``flows.quality_signal``)."""

from __future__ import annotations

import pytest
from edgerecon.flows.quality_signal import observed_target, proxy_scale, resolve_signal


def test_auto_observes_references_when_there_are_some_else_audits():
    assert resolve_signal("auto", True) == "reference"
    assert resolve_signal("auto", False) == "audit"
    with pytest.raises(ValueError, match="no reference clouds"):
        resolve_signal("reference", False)


def test_a_on_the_held_out_score_is_a_share_of_the_first_task_at_r1():
    """On references A is read as it is; on the held-out-view proxy, as a share of the profile's score at
    its largest ratio; without a profile (or one that scored 0 there) A stays absolute."""
    prof = {"ratios": [0.2, 1.0, 0.5], "fscores": [0.1, 0.25, 0.2]}
    assert observed_target(0.9, "reference", prof) == (0.9, None)
    a, scale = observed_target(0.9, "proxy", prof)
    assert scale == 0.25 and a == pytest.approx(0.225)
    assert observed_target(0.9, "proxy", None) == (0.9, None)
    assert proxy_scale({"ratios": [1.0, 0.5], "fscores": [0.0, 0.3]}) is None
    assert proxy_scale({"ratios": [1.0], "fscores": []}) is None


def test_held_out_score_only_when_asked_or_without_references():
    from edgerecon.flows.quality_signal import holdout_wanted

    assert holdout_wanted(False, "reference", True) is False
    assert holdout_wanted(True, "reference", True) is True
    assert holdout_wanted(False, "audit", False) is True  # a session without references: the diagnostic
    assert holdout_wanted(False, "proxy", True) is True  # the controller observes it


def test_session_audits_spend_the_budget_and_estimate_from_residuals():
    from edgerecon.flows.quality_signal import SessionAudits

    aud = SessionAudits(0.1, seed=1, n_tasks=40)
    aud.start(session_time_s=100.0, audit_task_s=2.5)  # 10 % of 100 s at 2.5 s: 4 audits over 40 tasks
    assert aud.budget == 4 and aud.pi == 0.1
    picked = []
    for w in range(4):
        ids = list(range(10 * w, 10 * w + 10))
        picked += aud.window(ids[:3], ids[3:], [], 0.8, {"expected_quality": 0.8}, (0.0, 0.0, 0.9))
    assert 3 <= len(picked) <= 6  # floor or ceil of N_h pi in each stratum
    for ts in picked:
        aud.add(1, {"timestamp": ts, "fscore": aud.predicted[ts] - 0.1, "cloud": f"/x/{ts}.ply"}, "s", 1.0)
    s = aud.summary(0.85, total_time_s=100.0)
    assert s["audits"] == len(picked) and s["audit_share_of_time"] == len(picked) / 100.0
    # every residual is -0.1: the estimate is the mean prediction minus 0.1, with no spread
    assert s["estimated_long_term_quality"] == pytest.approx(s["predicted_long_term_quality"] - 0.1)
    none = SessionAudits(0.1, seed=1, n_tasks=40)
    none.start(session_time_s=100.0, audit_task_s=0.0)  # no server model to cost an audit: no audit
    assert none.budget == 0 and none.window([0], [1], [], 0.8, {}, None) == []
