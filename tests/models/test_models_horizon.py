"""Issue "balance on real runs": P3 without the server cap, the DD's stop rule in the replay, the GEKKO warm
start and the GEKKO/exact arbitration, the horizon-aware quality floor on short sessions, the online C_k
correction and the controller's summary."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from edgerecon.models import optimizer
from edgerecon.models.controller import (
    Controller,
    ControllerConfig,
    Observation,
    config_for,
    converged_epoch,
    max_expected_quality,
    with_quality_curve,
)
from edgerecon.models.curves import quality_factor, quality_vs_ratio, selected_share
from edgerecon.models.optimizer import P3Problem, minmax_z, p3_objective, solve, threshold_for_count
from edgerecon.models.simulation.replay import replay
from edgerecon.models.simulation.workloads import TestbedWorkload, TraceWorkload
from edgerecon.models.testbed import authors_testbed

PF = authors_testbed()
SERVERS = tuple(PF["servers"])
CAP = sum(s.x_max for s in SERVERS)  # 18
TRACE = Path(__file__).resolve().parents[2] / "benchmarks" / "traces" / "pose2sim_single.json.gz"


def p3(X: int, Q: float, floor: float | None = None, V: float = 3.0) -> P3Problem:
    return P3Problem(
        SERVERS, X, Q, V, 0.85, PF["w"], PF["j"], PF["f"], PF["d_bounds"], PF["r_bounds"], quality_floor=floor
    )


def ctrl(**kw) -> Controller:
    total = kw.pop("total_tasks", 1000)
    return Controller(ControllerConfig(method=kw.pop("method", "exact"), **kw), SERVERS, total_tasks=total)


# ---------------------------------------------------------------- P3 without the server cap


@pytest.mark.parametrize("method", ["exact", "gekko"])
def test_p3_selects_beyond_the_servers_cap_on_a_large_window(method):
    """Paper's P3: only C1-C3 and Z >= C_k; |I_DD| <= sum x_max is the DD's stop rule, not P3's."""
    p = p3(X=300, Q=150.0)
    assert p.max_selected == 300
    dec = solve(p, method).decision
    assert dec.n_selected > CAP and sum(dec.x.values()) == dec.n_selected
    assert abs(float(selected_share(dec.d, PF["w"])) * 300 - dec.n_selected) < 1e-3  # C1
    if method == "exact":
        assert max(dec.x[s.name] - s.x_max for s in SERVERS) > 0  # C_k extrapolated beyond x_max


def test_exact_p3_uncapped_matches_brute_force():
    """Exact P3 with x_k in 0..X against enumeration of n, x and a dense r grid (X = 30)."""
    p = p3(X=30, Q=40.0)
    best = solve(p, "exact").objective
    for n in range(1, 31):
        d = threshold_for_count(p, n)
        if abs(float(selected_share(d, PF["w"])) * 30 - n) > 1e-6:
            continue
        for r in np.linspace(0.2, 0.95, 151):
            z = min(
                max(float(s.batch_time(v, r)) for s, v in zip(SERVERS, x, strict=True))
                for x in itertools.product(range(n + 1), repeat=2)
                if sum(x) == n
            )
            assert p3_objective(p, d, r, z) >= best - 1e-6


def test_quality_floor_is_met_at_least_cost_and_clamped_when_unreachable():
    p = p3(X=50, Q=0.0, floor=0.85)
    dec = solve(p, "exact").decision
    assert dec.expected_quality >= 0.85 - 1e-9
    best = solve(p, "exact").objective
    rs = np.linspace(0.2, 0.95, 301)
    Z = minmax_z(SERVERS, rs, 50, extrapolate=True)
    for n in range(3, 51):  # nothing on a dense grid that meets the floor is cheaper
        d = threshold_for_count(p, n)
        a = float(quality_factor(d, PF["j"])) * quality_vs_ratio(rs, PF["f"])
        ok = a >= 0.85
        if ok.any():
            assert float(np.min(3.0 * Z[n, ok])) >= best - 1e-6
    free = solve(p3(X=50, Q=0.0), "exact").decision
    assert free.expected_quality < 0.6 and dec.Z > free.Z  # without the floor: r_min
    g = solve(p, "gekko")
    assert g.success and g.decision.expected_quality >= 0.85 - 1e-6
    assert g.objective >= solve(p, "exact").objective - 1e-6
    hi = solve(p3(X=50, Q=0.0, floor=1.5), "exact")  # above anything reachable: the best quality
    assert hi.success and hi.decision.expected_quality == pytest.approx(
        float(quality_factor(PF["d_bounds"][0], PF["j"]) * quality_vs_ratio(PF["r_bounds"][1], PF["f"])),
        abs=1e-6,
    )


def test_replay_stops_the_dd_at_the_servers_cap():
    """The DD's stop rule: |I_DD| <= sum x_max; a capped window ends at the task that reached the cap."""
    wl = TestbedWorkload.from_profile(PF, b=20.0, n_tasks=600, seed=1)
    res = replay(wl, "arbitrary", ControllerConfig(A=0.9, V=3.0, method="exact"))
    start, capped = 0, 0
    for rec in res.records:
        idx = np.arange(start, start + rec["window_size"])
        hit = wl.u[idx] < wl.s_true(rec["d"], idx)
        assert rec["n_selected"] == int(hit.sum()) <= CAP  # the DD's rule over the window it covered
        # a window cut at the cap ends at the task that reached it (a full window may hold CAP by chance)
        capped += int(rec["n_selected"] == CAP and bool(hit[-1]))
        start += rec["window_size"]
    assert start == 600 and capped >= 1


# ---------------------------------------------------------------- warm start, arbitration


def test_gekko_is_warm_started_from_the_previous_plan(monkeypatch):
    starts = []
    real = optimizer.solve

    def spy(problem, method="exact", start=None):
        if method == "gekko" and isinstance(problem, P3Problem):
            starts.append(start)
        return real(problem, method, start)

    monkeypatch.setattr(optimizer, "solve", spy)
    c = ctrl(method="gekko", strategy="fixed", window_max=40, total_tasks=400)
    p1 = c.plan(1)
    c.assign(1, p1.expected_selected)
    p2 = c.plan(2)
    assert starts[0] is None and not p1.solve.warm_start
    assert p2.solve.warm_start and starts[1].d == p1.d and starts[1].r == p1.r and starts[1].x == p1.x


def test_both_solvers_run_and_the_better_objective_wins(monkeypatch):
    c = ctrl(method="gekko", strategy="fixed", window_max=40, total_tasks=400)
    p1 = c.plan(1)
    a1 = c.assign(1, p1.expected_selected)
    for info in (p1.solve, a1.solve):
        og, oe = info.objective_gekko, info.objective_exact
        assert oe is not None and info.solve_ms_exact and info.solve_ms_gekko
        tol = 1e-6 * max(1.0, abs(oe))
        want = "exact" if og is None or og > oe + tol else ("gekko" if og < oe - tol else "tie")
        assert info.winner == want and info.method == ("exact" if want == "exact" else "gekko")
    assert sum(c.solver_wins.values()) == 2
    # a GEKKO point worse than exact: exact wins and is used
    real = optimizer.solve

    def worse(problem, method="exact", start=None):
        res = real(problem, method, start)
        if method == "gekko" and isinstance(problem, P3Problem):
            d = dataclasses.replace(res.decision, r=problem.r_bounds[1], x={"server-1": 10, "server-2": 8})
            return dataclasses.replace(res, decision=d)
        return res

    monkeypatch.setattr(optimizer, "solve", worse)
    p2 = c.plan(2)
    assert p2.solve.winner == "exact" and p2.solve.method == "exact"
    assert p2.solve.objective_gekko > p2.solve.objective_exact
    assert c.solver_wins["exact"] >= 1 and sum(c.solver_wins.values()) == 3


# ---------------------------------------------------------------- horizon-aware floor


def test_epoch_one_plans_the_cheapest_point_expected_to_meet_A():
    # a short session (all of it the end game): the per-window floor A_owed binds at epoch 1
    on, off = ctrl(A=0.85, total_tasks=100).plan(1), ctrl(A=0.85, horizon=False).plan(1)
    assert on.owed_quality == pytest.approx(0.85) and on.quality_floor == pytest.approx(0.85)
    assert on.expected_quality == pytest.approx(0.85, abs=1e-6)  # the floor binds: cheapest meeting A
    assert off.owed_quality is None and off.expected_quality < 0.6  # Q = 0: the paper plans at r_min
    assert ctrl(total_tasks=None).plan(1).owed_quality is None  # unknown N: no horizon


def test_a_long_session_starts_at_the_place_holder_price_not_at_a_floor():
    """Before the end game P3 has no floor near A (V acts); the queue's place-holder Q^0 is the least Q at
    which epoch 1's P3 plans A, so epoch 1 still plans A, at the price C4 needs."""
    c = ctrl(A=0.85, total_tasks=1000)
    p = c.plan(1)
    cfg = c.config  # the deficit budget: A - kappa g (N - X - E) / X, far below A
    g = min(c.max_expected_quality() - 0.85, cfg.horizon_slack)
    budget = cfg.horizon_budget * g * (1000 - p.window_size - cfg.horizon_endgame_tasks)
    assert p.quality_floor == pytest.approx(0.85 - budget / p.window_size) and p.quality_floor < 0.7
    assert c.placeholder > 0 and abs(p.Q - c.placeholder) < 1e-9
    assert p.expected_quality >= 0.85 - 1e-9
    below = optimizer.P3Problem(
        c.models(),
        p.window_size,
        0.98 * c.placeholder,
        3.0,
        0.85,
        PF["w"],
        PF["j"],
        PF["f"],
        PF["d_bounds"],
        PF["r_bounds"],
        quality_floor=p.quality_floor,
    )
    assert solve(below, "exact").decision.expected_quality < 0.85  # a lower price plans below A
    for V in (1.0, 10.0):  # the place-holder scales with V: the same price Q / V, the same plan
        q = ctrl(A=0.85, total_tasks=1000, V=V)
        assert q.plan(1).r == pytest.approx(p.r, abs=2e-3) and q.placeholder / V == pytest.approx(
            c.placeholder / 3.0, rel=0.02
        )


def test_owed_quality_counts_observed_and_expected_epochs():
    c = ctrl(A=0.85, strategy="fixed", window_max=50, total_tasks=200)  # all of it the end game
    p1 = c.plan(1)
    c.assign(1, p1.expected_selected)
    p2 = c.plan(2)
    w1, w2 = p1.window_size, p2.window_size
    assert w1 == w2 == 25  # the horizon's window cap: ceil(200 / 8)
    c.observe(1, Observation(w1, p1.expected_selected, 0.70, {}, 10.0))
    c.assign(2, p2.expected_selected)
    p3_ = c.plan(3)
    owed = (0.85 * 200 - 0.70 * w1 - p2.expected_quality * w2) / (200 - w1 - w2)
    assert p3_.owed_quality == pytest.approx(owed)
    assert p3_.expected_quality >= p3_.owed_quality - 1e-6 > 0.85


def test_unreachable_A_is_reported():
    cfg = ControllerConfig(A=0.99, method="exact")
    best = max_expected_quality(cfg)
    assert best < 0.99
    c = Controller(cfg, SERVERS, total_tasks=100)
    assert not c.reachable and c.warnings and "unreachable" in c.warnings[0]
    p = c.plan(1)  # still plans: at the best expected quality
    assert p.expected_quality == pytest.approx(best, abs=2e-3) and "exceeds" in p.note
    assert ctrl(A=0.85).reachable and not ctrl(A=0.85).warnings


def test_converged_epoch():
    def rec(t, q, w=10):
        return {"epoch": t, "window_size": w, "observed_quality": q, "predicted_quality": 0.0}

    assert converged_epoch([rec(1, 0.7), rec(2, 0.9), rec(3, 0.95), rec(4, 0.85)], 0.85) == 3  # 0.85 from 3
    assert converged_epoch([rec(1, 0.85), rec(2, 0.86), rec(3, 0.84)], 0.85) == 1
    assert converged_epoch([rec(1, 0.85), rec(2, 0.5)], 0.85) is None
    assert converged_epoch([], 0.85) is None


@pytest.mark.parametrize("n", [40, 100])
@pytest.mark.parametrize("A", [0.8, 0.85, 0.9])
def test_short_sessions_meet_A(n, A):
    """Arb.V=3 on short TestbedWorkload sessions, seeds 0-3: |A-hat - A| <= 0.01."""
    for seed in range(4):
        wl = TestbedWorkload.from_profile(PF, n_tasks=n, seed=seed)
        res = replay(wl, "arbitrary", config_for(PF, A, 3.0, "exact", 50))
        assert sum(r["window_size"] for r in res.records) == n
        assert res.abs_quality_gap <= 0.01, (seed, res.long_term_quality)
        assert converged_epoch(res.records, A) is not None


@pytest.mark.parametrize(
    "A",
    [
        0.8,
        0.85,
        pytest.param(
            0.9,
            marks=pytest.mark.xfail(
                strict=True,
                reason="a known miss, |A-hat - A| = 0.0150 above A (models/README.md, Known limits): the "
                "trace's F(r) jumps from 0.74 at r = 0.5 to 0.98 at r = 0.6 with the background ladder, so "
                "no ratio between gives 0.9 and the controller ends above it",
            ),
        ),
    ],
)
def test_committed_trace_meets_A(A):
    """The committed pose2sim trace (100 tasks, re-recorded 2026-12-24 with issue 20's pipeline: person
    masks, the capture volume from the rig, tau 0.059 m from its larger box), F(r) fitted on it as the CLI
    does: measured |A-hat - A| = 0.0025 / 0.0091 / 0.0150 at A = 0.8 / 0.85 / 0.9 (0.9 a miss above A, kept
    as a strict xfail so that a fix shows)."""
    from edgerecon.tasks.measure.trace_format import read_trace

    wl = TraceWorkload(read_trace(TRACE), SERVERS, b=PF["b"])
    with contextlib.redirect_stdout(io.StringIO()):
        cfg = with_quality_curve(config_for(PF, A, 3.0, "exact", 50), *wl.quality_curve())
    res = replay(wl, "arbitrary", cfg)
    assert res.abs_quality_gap <= 0.01, res.long_term_quality


# ---------------------------------------------------------------- server models refitted online


def test_server_time_correction_and_summary():
    c = ctrl(strategy="fixed", window_max=40, total_tasks=400, time_window=3)
    for t in range(1, 6):
        p = c.plan(t)
        a = c.assign(t, 6)
        assert a.time_correction == p.time_correction
        slow = {
            n: (3.0 if n == "server-2" else 1.5) * float(c.servers[n].batch_time(x, p.r))
            for n, x in a.x.items()
        }
        rec = c.observe(t, Observation(40, 6, 0.85, slow, 8.0))
        assert rec.predicted_times == a.predicted_times and rec.time_correction == a.time_correction
        if t == 1:
            assert rec.time_correction == {"server-1": 1.0, "server-2": 1.0}
    cor = c.time_correction
    # no cap hides the error: server-2's 3x is corrected in full (the bounds are 0.05-20)
    assert cor["server-1"] == pytest.approx(1.5) and cor["server-2"] == pytest.approx(3.0)
    last = c.records[-1]
    assert last.predicted_times["server-1"] == pytest.approx(
        1.5 * float(c.servers["server-1"].batch_time(last.x["server-1"], last.r))
    )
    s = c.summary()
    assert json.loads(json.dumps(s)) == s
    assert s["epochs"] == 5 and s["solver_wins"] == {"gekko": 0, "exact": 0, "tie": 0}  # method exact
    errs = c.epoch_time_errors()
    assert s["epoch_time_prediction_median_rel_error"] == pytest.approx(float(np.median(errs)))
    assert errs[0] > 0.5 and errs[-1] < errs[0]  # the correction shrinks the epoch-time error
    assert math.isclose(s["long_term_quality"], 0.85) and s["converged_epoch"] == 1 and s["reachable"]


# ---------------------------------------------------------------- V as the paper has it (issue 22)


def test_V_orders_the_time_and_every_run_still_meets_A():
    """Before the end game P3 is the paper's drift-plus-penalty (no per-window floor), so V acts: with the
    servers the bound (DD at 20 tasks/s; at the testbed's 5 tasks/s the DD's 400 s bounds every run at
    A <= 0.85), A = 0.85, 2000 tasks, seeds 0-2, V = 1 takes longer than V = 10 (its price Q / V chases
    every observed error), and every run ends within 0.01 of A. The per-window floor of every P3
    (horizon_budget=None, the old rule) gives all V nearly the same time."""
    times: dict[tuple[float | None, float], float] = {}
    for budget in (0.25, None):
        for V in (1.0, 10.0):
            total = 0.0
            for seed in range(3):
                wl = TestbedWorkload.from_profile(PF, b=20.0, n_tasks=2000, seed=seed)
                cfg = dataclasses.replace(config_for(PF, 0.85, V, "exact", 50), horizon_budget=budget)
                res = replay(wl, "arbitrary", cfg)
                assert res.abs_quality_gap <= 0.01, (budget, V, seed, res.long_term_quality)
                total += res.total_time_s
            times[(budget, V)] = total
    # measured: 750 / 696 s over the three seeds (the per-window floor: 699 / 687 s)
    assert times[(0.25, 1.0)] > 1.05 * times[(0.25, 10.0)]  # V matters: V = 1 the slowest, as in Table 3
    assert abs(times[(None, 1.0)] - times[(None, 10.0)]) < 0.05 * times[(None, 10.0)]  # the floor: V idle
