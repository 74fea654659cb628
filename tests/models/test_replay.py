"""Replay (Fig. 6 timing) of every strategy, the trace workload on a trace the test writes, and the CLI."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from edgerecon.flows.cli import app
from edgerecon.models.controller import ControllerConfig
from edgerecon.models.curves import smallest_ratio_for_quality
from edgerecon.models.simulation.replay import STRATEGIES, replay
from edgerecon.models.simulation.workloads import DDState, TestbedWorkload, TraceWorkload
from edgerecon.models.testbed import authors_testbed
from edgerecon.tasks.measure.trace_format import FORMAT, read_trace, write_trace
from typer.testing import CliRunner

PF = authors_testbed()
CFG = ControllerConfig(A=0.85, V=3.0, method="exact")


def _testbed(n: int = 400, seed: int = 3) -> TestbedWorkload:
    return TestbedWorkload.from_profile(PF, n_tasks=n, seed=seed)


@pytest.fixture(scope="module")
def results():
    wl = _testbed()
    return {s: replay(wl, s, CFG) for s in STRATEGIES}


def test_every_strategy_covers_the_session(results):
    for s, r in results.items():
        assert r.n_tasks == 400 and 0 < r.executed_tasks <= 400, s
        assert r.total_time_s > 0 and np.isfinite(r.long_term_quality), s
        if r.records and s != "oracle":
            assert sum(rec["window_size"] for rec in r.records) == 400, s


def test_strategies_differ_as_the_paper_says(results):
    base, trad = results["baseline"], results["traditional"]
    assert base.executed_tasks == trad.executed_tasks == 400
    # baseline: the measured rule (here F(r) sampled) at first, then corrected to end at A (issue 22)
    uncorrected = replay(_testbed(), "baseline", CFG, correct_baseline=False)
    assert uncorrected.mean_r == pytest.approx(
        smallest_ratio_for_quality(0.85, PF["f"], PF["r_bounds"]), abs=5e-3
    )
    assert base.abs_quality_gap <= 0.01 < uncorrected.abs_quality_gap  # this seed's noise: 0.87 uncorrected
    assert trad.mean_r == 1.0 and trad.total_time_s > base.total_time_s
    for s in ("arbitrary", "fixed", "sequential"):
        assert results[s].executed_tasks < 400  # the DD skips similar tasks
        assert results[s].total_time_s < base.total_time_s
        assert results["oracle"].total_time_s <= results[s].total_time_s
    seq = results["sequential"]
    assert seq.profiling_s == pytest.approx(10.0 * seq.epochs)  # Seq.V re-profiles every epoch
    assert results["arbitrary"].profiling_s == 10.0
    assert results["oracle"].long_term_quality >= 0.85 - 1e-9  # C4 holds in hindsight


def test_pipelined_time_is_dd_parallel_to_execution(results):
    r = results["fixed"]
    recs = r.records
    # Fig. 6: first DD alone, then max(alpha_t, beta_t+1) per step, then the last execution
    expect = (
        recs[0]["dd_time_s"]
        + sum(max(a["alpha_s"], b["dd_time_s"]) for a, b in itertools.pairwise(recs))
        + recs[-1]["alpha_s"]
    )
    assert r.total_time_s == pytest.approx(expect)
    assert r.idle_server_s + r.idle_dd_s > 0


def _trace(n: int = 40, reach: int = 6) -> dict:
    rng = np.random.default_rng(0)
    motion = np.where(np.arange(n) < n // 2, 0.02, 0.005)  # fast, then slow
    tasks, scores = [], []
    for i in range(n):
        scores.append([float(motion[i] * (k + 1)) for k in range(min(reach, n - i - 1))])
        by = {
            "1": {
                "time_s": 10.0 + float(rng.uniform(-1, 1)),
                "stages": {},
                "points": 1000,
                "fscore": 0.95,
                "status": "ok",
                "reason": None,
            },
            "0.5": {
                "time_s": 4.0,
                "stages": {},
                "points": 400,
                "fscore": 0.80,
                "status": "ok",
                "reason": None,
            },
        }
        stale = [0.95 - 0.04 * (k + 1) for k in range(min(reach, n - i - 1))]
        tasks.append({"timestamp": i, "by_ratio": by, "staleness": {"1": stale}})
    return {
        "format": FORMAT,
        "session": "synthetic",
        "created": "2026-12-13T16:00:00Z",
        "cameras": 4,
        "ratios": [1.0, 0.5],
        "timestamps": list(range(n)),
        "dd": {"reach": reach, "scores": scores},
        "tasks": tasks,
        "tau": 0.02,
        "reference": "golden",
    }


def test_trace_workload_follows_the_spec(tmp_path):
    path = write_trace(tmp_path / "t.json", _trace())
    wl = TraceWorkload(read_trace(path), PF["servers"])
    # DD: from task 0, scores 0.02 (k+1): with d = 0.05 the first above is k = 2 (task 3)
    cov, sel, state = wl.select(0, 8, 0.05, None, DDState())
    assert sel == [0, 3, 6] and cov == 8 and state.last == 6
    q = wl.quality(0, 8, sel, 0.05, 1.0, DDState())
    stale = [0.91, 0.87]
    expect = (3 * 0.95 + 2 * sum(stale) + stale[0]) / 8  # tasks 1,2 / 4,5 stale on 0 / 3; task 7 on 6
    assert q == pytest.approx(expect)
    # a ratio without a staleness list falls back to the "1" list times fscore(r) / fscore(1)
    q05 = wl.quality(0, 2, [0], 0.05, 0.5, DDState())
    assert q05 == pytest.approx((0.80 + 0.91 * 0.80 / 0.95) / 2)
    assert wl.time_factor([0, 1], 0.5) == pytest.approx(1.0)  # every task takes 4 s at r = 0.5


def test_replay_on_a_trace_runs_every_strategy(tmp_path):
    path = write_trace(tmp_path / "t.json.gz", _trace())
    wl = TraceWorkload(read_trace(path), PF["servers"])
    cfg = ControllerConfig(A=0.8, V=3.0, method="exact", window_max=10, seq_window=10)
    res = {s: replay(wl, s, cfg) for s in STRATEGIES}
    assert res["baseline"].executed_tasks == 40
    assert res["arbitrary"].executed_tasks < 40
    # 40 tasks are too few for the queue to converge, so only the oracle is held to C4 here
    assert res["oracle"].long_term_quality >= 0.8 - 1e-9
    assert res["oracle"].total_time_s < res["baseline"].total_time_s < res["traditional"].total_time_s


def test_replay_cli_prints_a_summary(tmp_path):
    runner = CliRunner()
    out = runner.invoke(
        app, ["replay", "--strategy", "arbitrary,baseline", "--tasks", "300"], env={"COLUMNS": "200"}
    )
    assert out.exit_code == 0, out.output
    assert "arbitrary" in out.output and "baseline" in out.output
    path = write_trace(tmp_path / "t.json", _trace())
    js = tmp_path / "r.json"
    out = runner.invoke(
        app,
        ["replay", "--trace", str(path), "--A", "0.8", "--window", "10", "--json", str(js)],
        env={"COLUMNS": "200"},
    )
    assert out.exit_code == 0, out.output
    assert '"strategy": "arbitrary"' in js.read_text()
    out = runner.invoke(app, ["replay", "--strategy", "greedy"])
    assert out.exit_code != 0 and "unknown" in out.output
