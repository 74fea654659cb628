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
    # their compute is counted, but no reconstruction waited for them: they added no wall time
    assert s["audits"] == len(picked) and s["audit_seconds"] == len(picked)
    assert s["audit_added_s"] == 0.0 and s["audit_share_of_time"] == 0.0
    # every residual is -0.1: the estimate is the mean prediction minus 0.1, with no spread
    assert s["estimated_long_term_quality"] == pytest.approx(s["predicted_long_term_quality"] - 0.1)
    none = SessionAudits(0.1, seed=1, n_tasks=40)
    none.start(session_time_s=100.0, audit_task_s=0.0)  # no server model to cost an audit: no audit
    assert none.budget == 0 and none.window([0], [1], [], 0.8, {}, None) == []


def _server(name: str, x_max: int, t1: float):
    """A server whose one task at r = 1 takes t1 alone, x tasks at once t1 (0.5 + 0.5 x), O(r) linear."""
    from edgerecon.models.curves import ServerModel

    return ServerModel(name, (0.0, t1, 0.0), (0.0, 0.5 * t1, 0.5 * t1), x_opt=x_max, x_max=x_max)


def test_audits_go_to_the_idle_servers_first_and_the_rest_is_charged():
    """Eq. 2-3: the epoch lasts Z = max_k C_k; a server busy less than Z idles, and an audit that ends
    within Z there costs no wall time. An audit that fits nowhere is charged what it lengthens Z by."""
    from edgerecon.flows.quality_signal import place_audits

    fast, slow = _server("fast", 2, 2.0), _server("slow", 2, 4.0)
    x, r = {"fast": 2, "slow": 2}, 1.0
    Z = max(float(fast.batch_time(2, r)), float(slow.batch_time(2, r)))  # 6 s, the slow server's
    assert Z == 6.0 and float(fast.batch_time(2, r)) == 3.0
    slots = place_audits(3, [fast, slow], x, r, Z)
    # fast is full (x = x_max): an audit waits for the batch (3 s) and takes C(1, 1) = 2 s: ends at 5 <= 6
    assert (slots[0].server, slots[0].idle, slots[0].finish_s) == ("fast", True, 5.0)
    # the next one ends at 7 on fast or 10 on slow: charged 1 s, and the epoch now lasts 7 s
    assert (slots[1].server, slots[1].idle, slots[1].extra_s) == ("fast", False, 1.0)
    assert slots[2].server == "fast" and slots[2].extra_s == 2.0
    # a free slot (x below x_max): the audit adds its marginal time P(x + 1) - P(x) beside the batch
    free = place_audits(1, [_server("big", 4, 2.0)], {"big": 1}, 0.5, Z=2.0)
    assert free[0].finish_s == 1.0 + 1.0 and free[0].idle  # batch 0.5 x 2 = 1 s, marginal 1 s
    # the box runs audits 3x slower than the model says: nothing fits
    assert not place_audits(1, [fast, slow], x, r, Z, scale=3.0)[0].idle
    assert place_audits(2, [], x, r, Z) == []
    # a server the plan leaves empty is spare: it takes one audit, however long, at no wall time
    spare = place_audits(2, [fast, _server("empty", 2, 4.0)], {"fast": 2}, r, Z=3.0)
    assert (spare[0].server, spare[0].idle, spare[0].spare, spare[0].finish_s) == ("empty", True, True, 4.0)
    assert not spare[1].spare and spare[1].server == "fast" and spare[1].extra_s == 2.0  # ends at 5
    # after the last window nothing reconstructs: no server is spare, the first audit costs its time
    tail = place_audits(2, [_server("empty", 2, 4.0), _server("other", 2, 4.0)], {}, r, Z=0.0, spare=False)
    assert [(t.idle, t.extra_s) for t in tail] == [(False, 4.0), (True, 0.0)]  # the second beside it
    # an audit still running there: no longer spare, and it counts as one more task at r = 1
    busy = place_audits(1, [_server("empty", 2, 4.0)], {}, r, Z=3.0, running={"empty": 1})
    assert not busy[0].spare and busy[0].finish_s == 4.0 + 2.0  # P(2) - P(1) = 2 s beside it
    with pytest.raises(ValueError, match="Z="):
        place_audits(1, [fast], x, r, float("nan"))


def test_the_wall_time_audits_add_is_what_the_reconstructions_waited():
    """A task that started only once an audit freed its server's slot waited for it; the epoch is
    lengthened by what that shifts its slowest server, not by the audits' own seconds."""
    from edgerecon.flows.quality_signal import added_seconds

    recon = [
        {"server": "a", "start": 100.0, "end": 104.0},
        {"server": "a", "start": 103.0, "end": 107.0},  # waited 3 s for the audit on "a" (98-103)
        {"server": "b", "start": 100.0, "end": 106.0},
    ]
    audits = [{"server": "a", "start": 98.0, "end": 103.0}, {"server": "b", "start": 106.0, "end": 110.0}]
    # without the wait "a" ends at 104, "b" at 106: the epoch went from 106 to 107
    assert added_seconds(recon, audits) == pytest.approx(1.0)
    # an audit beside the batch in a free slot, or after it, delays nothing
    assert added_seconds(recon[:1] + recon[2:], audits) == 0.0
    assert added_seconds([], audits) == 0.0


def test_the_design_counts_the_idle_audits_and_the_budget_governs_the_added_time():
    from edgerecon.flows.quality_signal import SessionAudits

    aud = SessionAudits(0.1, seed=2, n_tasks=40)
    aud.start(session_time_s=100.0, audit_task_s=2.5, idle_per_epoch=2, epochs=5)
    # 4 audits on 10 % of the time and 2 in each of the 4 epochs that have one after them
    assert (aud.budget, aud.idle_expected, aud.pi) == (4, 8, pytest.approx(12 / 40))
    # before any task is covered: share x the first estimate, or what has passed when longer
    assert aud.budget_s(50.0) == pytest.approx(10.0) and aud.budget_s(300.0) == pytest.approx(30.0)
    aud.charged_s = 2.0
    aud.note_recon(
        3, [{"server": "a", "start": 10.0, "end": 16.0}, {"server": "a", "start": 14.0, "end": 20.0}]
    )
    aud.add(1, {"timestamp": 5, "fscore": 0.9}, "selected", 5.0, server="a", start=9.0, end=14.0)
    aud.tail_s = 1.5
    aud.window(list(range(10)), [], [], 0.8, {"expected_quality": 0.8}, None)  # 10 of 40 tasks covered
    assert aud.budget_s(30.0) == pytest.approx(0.1 * 30.0 * 40 / 10)  # projected from the pace
    # the reconstruction on "a" waited 4 s for the audit; the tail adds 1.5 s; more than predicted
    assert aud.added_by_epoch() == {3: pytest.approx(4.0)} and aud.spent_s() == pytest.approx(5.5)
    s = aud.summary(0.85, total_time_s=55.0)
    assert s["audit_share_of_time"] == pytest.approx(0.1) and s["audit_added_s"] == pytest.approx(5.5)
    off = SessionAudits(0.0, seed=2, n_tasks=40)
    off.start(session_time_s=100.0, audit_task_s=2.5, idle_per_epoch=2, epochs=5)  # share 0: no audits
    assert off.pi == 0.0 and off.window([0, 1], [2, 3], [], 0.8, {}, None) == []


def test_late_audits_leave_the_session_estimate_unbiased():
    """Audits that come in windows later (idle slots of later epochs, the tail) change nothing of which
    tasks were sampled: the session's estimate is the same in any order of arrival, and over random
    starts its mean is the true long-term quality (0.721), where the model alone says 0.80."""
    import numpy as np
    from edgerecon.flows.quality_signal import SessionAudits

    n, width = 60, 10
    truth = {i: 0.75 + 0.15 * np.sin(i / 9.0) - (0.1 if i % width < 3 else 0.0) for i in range(n)}
    estimates = []
    for seed in range(400):
        runs = []
        for late in (False, True):
            aud = SessionAudits(0.1, seed=seed, n_tasks=n)
            aud.start(session_time_s=100.0, audit_task_s=2.5, idle_per_epoch=1, epochs=6)  # pi 9 / 60
            queued = []
            for w in range(n // width):
                ids = list(range(w * width, (w + 1) * width))
                picked = aud.window(ids[:3], ids[3:], [], 0.8, {"expected_quality": 0.8}, None)
                queued += [(w, ts) for ts in picked]
                if not late:  # each window's audits in before the next window
                    for ww, ts in [q for q in queued if q[0] == w]:
                        aud.add(ww, {"timestamp": ts, "fscore": truth[ts]}, aud.strata[ts], 1.0)
            if late:  # all of them after the last window, last first
                for ww, ts in reversed(queued):
                    aud.add(ww, {"timestamp": ts, "fscore": truth[ts]}, aud.strata[ts], 1.0)
            runs.append(aud.estimate().mean)
        assert runs[0] == pytest.approx(runs[1], abs=1e-12)
        estimates.append(runs[1])
    true_mean = sum(truth.values()) / n
    est = np.asarray(estimates, dtype=float)
    assert abs(est.mean() - true_mean) <= 4 * est.std(ddof=1) / np.sqrt(len(est)) + 1e-3, (
        est.mean(),
        true_mean,
    )
