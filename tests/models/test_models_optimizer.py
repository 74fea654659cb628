"""P3/P4 (Section 5.1): feasibility, exactness against brute force, the solve front end, GEKKO vs exact."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from edgerecon.models.curves import selected_share
from edgerecon.models.optimizer import METHODS, P3Problem, P4Problem, assign_at, batch_times, solve
from edgerecon.models.simulation.instances import agreement, random_p3, random_servers
from edgerecon.models.testbed import TESTBED_F as F
from edgerecon.models.testbed import TESTBED_J as J
from edgerecon.models.testbed import TESTBED_SERVERS as SERVERS
from edgerecon.models.testbed import TESTBED_W as W


def p3(Q: float, X: int = 100, V: float = 3.0) -> P3Problem:
    return P3Problem(SERVERS, X, Q, V, 0.85, W, J, F, (0.005, 0.08), (0.2, 0.95))


def brute_z(servers, n: int, r: float) -> float:
    best = np.inf
    for x in itertools.product(*[range(s.x_max + 1) for s in servers]):
        if sum(x) == n:
            best = min(best, max(float(s.batch_time(v, r)) for s, v in zip(servers, x, strict=True)))
    return best


@pytest.mark.parametrize("method", METHODS)
def test_p3_decision_is_feasible(method):
    p = p3(Q=40.0)
    res = solve(p, method)
    assert res.success, res.message
    dec = res.decision
    assert p.d_bounds[0] - 1e-9 <= dec.d <= p.d_bounds[1] + 1e-9
    assert p.r_bounds[0] - 1e-9 <= dec.r <= p.r_bounds[1] + 1e-9
    assert all(0 <= dec.x[s.name] <= s.x_max for s in SERVERS)
    n = sum(dec.x.values())
    assert n == dec.n_selected
    assert abs(float(selected_share(dec.d, W)) * p.window - n) < 1e-3  # C1
    assert pytest.approx(max(batch_times(SERVERS, dec.x, dec.r).values())) == dec.Z
    assert res.solve_ms > 0


def test_larger_queue_buys_quality_with_time():
    low, high = solve(p3(Q=5.0)).decision, solve(p3(Q=150.0)).decision
    assert high.expected_quality > low.expected_quality
    assert high.Z > low.Z


def test_exact_p4_matches_brute_force_on_random_servers():
    rng = np.random.default_rng(3)
    for _ in range(40):
        servers = random_servers(rng, int(rng.integers(1, 4)))
        n = int(rng.integers(0, sum(s.x_max for s in servers) + 1))
        r = float(rng.uniform(0.2, 1.0))
        x, z = assign_at(servers, n, r)
        assert sum(x.values()) == n
        assert z == pytest.approx(brute_z(servers, n, r), rel=1e-12)


def test_exact_p3_is_no_worse_than_a_dense_grid():
    p = p3(Q=60.0, X=80)
    best = solve(p, "exact").objective
    from edgerecon.models.optimizer import p3_objective, threshold_for_count

    for n in range(1, 19):
        d = threshold_for_count(p, n)
        if abs(float(selected_share(d, W)) * p.window - n) > 1e-6:
            continue
        for r in np.linspace(0.2, 0.95, 301):
            z = brute_z(SERVERS, n, r)
            assert p3_objective(p, d, r, z) >= best - 1e-6


def test_p4_assigns_exactly_the_selected_tasks_on_any_subset_of_servers():
    for method in METHODS:
        res = solve(P4Problem(SERVERS[1:], 7, 0.6), method)
        assert res.success and res.decision.x == {"server-2": 7}
        res = solve(P4Problem(SERVERS, 0, 0.6), method)
        assert res.decision.Z == 0.0 and sum(res.decision.x.values()) == 0


def test_infeasible_and_invalid_inputs_are_reported():
    # only an explicit cap below S(d_max) X makes P3 infeasible (no server cap in P3)
    res = solve(P3Problem(SERVERS, 400, 10.0, 3.0, 0.85, W, J, F, (0.005, 0.08), (0.2, 0.95), cap=5))
    assert not res.success and res.status == "infeasible" and res.decision is None
    with pytest.raises(ValueError, match="method"):
        solve(p3(1.0), "simplex")
    with pytest.raises(ValueError, match="n="):
        P4Problem(SERVERS, 19, 0.5)


def test_gekko_cleans_up_its_temporary_folders(tmp_path, monkeypatch):
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    for _ in range(2):
        assert solve(p3(20.0), "gekko").success
        assert solve(P4Problem(SERVERS, 9, 0.7), "gekko").success
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_gekko_never_beats_exact_on_random_instances():
    """40 random P3 instances, K = 1..3. APOPT is local and, with x_k over 0..X in P3 (no server cap),
    often stops at a worse point (measured: 34 of 60 within 0.1%, 23 worse, 3 failed); the controller
    therefore runs both and keeps the better. Exact must never lose (exactness)."""
    a = agreement(40, seed=11, k_range=(1, 3))
    assert a.better == 0, f"GEKKO beat exact on {a.better} instances: exact is not exact"
    assert a.within + a.worse + a.failed == a.instances
    assert a.within >= 0.3 * a.instances, a


def test_random_instances_are_valid_p3():
    p = random_p3(np.random.default_rng(0), 5)
    assert len(p.servers) == 5 and 10 <= p.window <= 150
