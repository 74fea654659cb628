"""The Controller contract (plan/assign/observe, Fig. 6) and its convergence on the testbed profile."""

from __future__ import annotations

import dataclasses
import json

import pytest
from edgerecon.models.controller import Controller, ControllerConfig, ControllerOrderError, Observation
from edgerecon.models.fixed_schedule import FixedSchedule
from edgerecon.models.simulation.replay import replay
from edgerecon.models.simulation.workloads import TestbedWorkload
from edgerecon.models.testbed import authors_testbed

PF = authors_testbed()
SERVERS = list(PF["servers"])


def ctrl(**kw) -> Controller:
    total = kw.pop("total_tasks", 1000)
    return Controller(ControllerConfig(method=kw.pop("method", "exact"), **kw), SERVERS, total_tasks=total)


def obs(plan, quality=0.85, n=None):
    return Observation(
        plan.window_size,
        plan.expected_selected if n is None else n,
        quality,
        {"server-1": 10.0, "server-2": 9.0},
        plan.window_size / 5.0,
    )


def test_pipelined_order_plan_next_before_observe():
    c = ctrl()
    p1 = c.plan(1)
    c.assign(1, p1.expected_selected)
    p2 = c.plan(2)  # before observe(1): Q uses epoch 1's expected quality
    # Eq. 3 from the place-holder backlog Q^0 = Q^1 (issue 22; 0 in the paper's queue)
    assert p1.Q == c.placeholder > 0
    assert pytest.approx(max(0.0, c.placeholder + (0.85 - p1.expected_quality) * p1.window_size)) == p2.Q
    rec = c.observe(1, obs(p1, quality=0.30))
    assert rec.Q_after > p2.Q  # the observed quality is worse than expected: Q grows
    c.assign(2, p2.expected_selected)
    p3 = c.plan(3)
    assert pytest.approx(c.queue_value(before=3)) == p3.Q
    assert ctrl(horizon_placeholder=False).plan(1).Q == 0.0  # the paper's queue starts empty
    assert json.loads(json.dumps(dataclasses.asdict(rec)))["epoch"] == 1


def test_out_of_order_calls_raise_clear_errors():
    c = ctrl()
    with pytest.raises(ControllerOrderError, match="plan\\(2\\)"):
        c.plan(2)
    p1 = c.plan(1)
    with pytest.raises(ControllerOrderError, match="before assign"):
        c.observe(1, obs(p1))
    with pytest.raises(ControllerOrderError, match="before assign\\(1\\)"):
        c.plan(2)
    c.assign(1, p1.expected_selected)
    p2 = c.plan(2)
    c.assign(2, p2.expected_selected)
    with pytest.raises(ControllerOrderError, match="observe\\(1\\)"):
        c.plan(3)  # at most one epoch may be outstanding
    with pytest.raises(ControllerOrderError, match="next epoch to observe is 1"):
        c.observe(2, obs(p2))
    c.observe(1, obs(p1))
    with pytest.raises(ControllerOrderError, match="after observe"):
        c.assign(1, 3)


def test_sequential_needs_a_profile_and_the_previous_observation():
    c = ctrl(strategy="sequential")
    with pytest.raises(ControllerOrderError, match="profile"):
        c.plan(1)
    d = [0.005, 0.01, 0.02, 0.04, 0.08]
    c.profile(1, d, [1.0, 0.6, 0.2, 0.08, 0.06], [1.0, 0.97, 0.95, 0.9, 0.85])
    p1 = c.plan(1)
    c.assign(1, p1.expected_selected)
    c.profile(2, d, [1.0, 0.6, 0.2, 0.08, 0.06], [1.0, 0.97, 0.95, 0.9, 0.85])
    with pytest.raises(ControllerOrderError, match="observe\\(1\\)"):
        c.plan(2)


def test_assign_over_fewer_live_servers_and_overflow():
    c = ctrl()
    p1 = c.plan(1)
    a = c.assign(1, 6)
    assert sum(a.x.values()) == 6
    a = c.assign(1, 6, servers=["server-2"])  # server-1 was lost
    assert a.x == {"server-1": 0, "server-2": 6} and not a.overflow
    a = c.assign(1, 12, servers=["server-2"], window_size=p1.window_size)
    assert a.overflow and a.x["server-2"] == 12
    with pytest.raises(ValueError, match="subset"):
        c.assign(1, 3, servers=["server-9"])


@pytest.mark.parametrize("strategy, r", [("baseline", 0.5), ("traditional", 1.0)])
def test_fixed_schedule_replans_around_a_lost_server(strategy, r):
    sched = FixedSchedule(strategy, 0.85, r, SERVERS, total_tasks=1000)
    full = sched.plan(1)["window_size"]
    assert full == sum(s.x_max for s in SERVERS)
    # server-1 is lost mid-window: the whole window goes to server-2, beyond its x_max
    a = sched.assign(1, full, servers=["server-2"])
    assert a["x"] == {"server-1": 0, "server-2": full} and a["overflow"]
    # the next window is server-2's batch until server-1 is live again
    p2 = sched.plan(2)
    assert p2["window_size"] == SERVERS[1].x_max and p2["x"]["server-1"] == 0
    a = sched.assign(2, p2["window_size"], servers=["server-1", "server-2"])
    assert sum(a["x"].values()) == p2["window_size"] and not a["overflow"]
    assert sched.plan(3)["window_size"] == full


def test_gekko_failure_falls_back_to_exact_and_records_why():
    # S(d_min) X < 1: C1 as an equality has no solution for GEKKO; exact selects one task (S >= 1/X).
    c = ctrl(method="gekko", strategy="fixed", window_max=1, w0=(0.5, 50.0, 0.05))
    p = c.plan(1)
    assert p.solve.method == "exact" and p.solve.fallback and "gekko" in p.solve.fallback
    assert p.expected_selected == 1


def test_missing_quality_uses_expected_and_keeps_fit_status():
    c = ctrl()
    p1 = c.plan(1)
    c.assign(1, p1.expected_selected)
    rec = c.observe(1, obs(p1, quality=None))
    assert rec.observed_quality is None and rec.prediction_error is None
    q2 = max(0.0, c.placeholder + (0.85 - p1.expected_quality) * p1.window_size)
    assert rec.Q_after == pytest.approx(q2)
    assert rec.fit_S and rec.fit_A


def test_controller_converges_on_the_testbed_profile():
    """Done-when of issue 4: |A-hat - A| <= 0.01 at A = 0.85, V = 3 on the testbed profile (2000 tasks)."""
    wl = TestbedWorkload.from_profile(PF, n_tasks=2000, seed=0)
    res = replay(wl, "arbitrary", ControllerConfig(A=0.85, V=3.0, method="exact"))
    assert res.abs_quality_gap <= 0.01, res.long_term_quality
    assert sum(r["window_size"] for r in res.records) == 2000
    # over the second half of the session, A-hat stays near A (Fig. 16)
    tail = [q for t, q in res.convergence if t > 0.5 * res.total_time_s]
    assert max(abs(q - 0.85) for q in tail) < 0.02


def test_controller_with_gekko_drives_a_short_replay():
    wl = TestbedWorkload.from_profile(PF, n_tasks=200, seed=2)
    res = replay(wl, "fixed", ControllerConfig(A=0.85, V=3.0, method="gekko"))
    # the horizon caps windows at ceil(200 / horizon_epochs = 8) = 25 tasks: 8 windows, not 4 of 50
    assert res.epochs == 8 and sum(r["window_size"] for r in res.records) == 200
    assert all(r["plan_solve"]["method"] in ("gekko", "exact") for r in res.records)
    for r in res.records:  # both solvers ran; the used one is the winner's
        ps = r["plan_solve"]
        assert ps["winner"] in ("gekko", "exact", "tie") and ps["objective_exact"] is not None
        assert ps["method"] == ("exact" if ps["winner"] == "exact" else "gekko")


def test_observed_quality_factor_is_learned_as_A_not_a_over_F():
    """With per-task scores the flow observes A(d) directly (window quality over the quality of its
    reconstructed tasks): an error of the F(r) model is then not learned as a cost of skipping."""
    c = ctrl()
    p1 = c.plan(1)
    c.assign(1, p1.expected_selected)
    c.observe(1, dataclasses.replace(obs(p1, quality=0.5), quality_factor=0.99))
    assert c.Aq.observations[-1][1:] == (pytest.approx(p1.d), pytest.approx(0.99))
    c2 = ctrl()
    q1 = c2.plan(1)
    c2.assign(1, q1.expected_selected)
    c2.observe(1, obs(q1, quality=0.5))  # no factor: a / F(r), as before
    assert c2.Aq.observations[-1][2] < 0.99


def test_horizon_floor_never_asks_more_than_A_plus_slack():
    """A deficit that only the last few tasks could repay is left within the tolerance (Fig. 17)."""
    c = ctrl(total_tasks=60, A=0.85, horizon_slack=0.01)
    p1 = c.plan(1)
    c.assign(1, p1.expected_selected)
    c.observe(1, obs(p1, quality=0.70))  # far below A: the remaining tasks owe much more than A
    p2 = c.plan(2)
    c.assign(2, p2.expected_selected)
    p3 = c.plan(3)
    assert p3.owed_quality > 0.86
    assert p3.quality_floor <= 0.85 + 0.01 + 1e-9
