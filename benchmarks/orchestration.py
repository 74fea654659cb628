"""Orchestration benchmark (issue 5): what Prefect + Dask cost on the embedded cluster, and the rendered
`walk` session end to end with `arbitrary` (V = 3, A = 0.85) against `traditional` and `baseline`, all in
ONE run on the same cluster and the same Prefect server (ratios are what to compare across machines).

    python -m benchmarks orchestration        -> benchmarks/results/orchestration.json

Figures:
- per_task_overhead_ms: the marginal wall per empty task dispatched the way the epoch flow does it (a
  Prefect stage task fanning out plain Dask tasks pinned by resource tag, ``cluster.dispatch``; slope
  between N/2 and N tasks) minus a direct in-process call of the same function. ``stage_amortised_ms``
  adds the flow and stage task runs spread over the tasks. Also recorded: a bare ``Client.submit`` round
  trip with the restriction, and a Prefect task run per task through ``DaskTaskRunner`` (the design it
  avoids).
- per_epoch_overhead_s: an empty epoch-shaped subflow run (named ``bench/epoch-i``) inside a parent
  flow: what an epoch's Prefect view costs (off the critical path since issue 22, ``flows.engine``); and
  the measured orchestration per epoch of the real sessions.
- epoch_boundary: what the servers wait at an epoch boundary beyond the work (``epoch_gaps``), the real
  flow's against the same boundary through plain ``Client.submit`` on the same cluster (target: the flow
  at most 0.05 s over it).
- orchestration_share: time the session flow spent outside stage bodies (Prefect subflow/task runs,
  artifacts, logs: epoch wall minus its critical path of stage bodies), over the session's total time.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from edgerecon.models.strategies import SessionStrategy

from benchmarks.common import run_session_flow, warm_box, write_report

N_TASKS = 60
N_RUNNER_TASKS = 8
N_EPOCHS = 5
SCENE = {"cameras": 5, "timestamps": 40, "width": 640, "height": 360}  # the renderer's default scene
# the benchmark's choice among the session flow's strategies (models/strategies.py), in report order
STRATEGIES: tuple[SessionStrategy, ...] = ("arbitrary", "traditional", "baseline")


def noop(i: int = 0) -> int:
    return i


def _per_task(client: Any) -> dict[str, float]:
    from edgerecon.cluster import dispatch, plan
    from prefect import flow, task
    from prefect.cache_policies import NO_CACHE

    t0 = time.perf_counter()
    for i in range(N_TASKS):
        dispatch.timed_call(noop, i)
    direct_ms = (time.perf_counter() - t0) / N_TASKS * 1e3

    t0 = time.perf_counter()
    for i in range(N_TASKS):
        client.submit(dispatch.timed_call, noop, i, resources={"recon-server-1": 1}, pure=False).result()
    submit_ms = (time.perf_counter() - t0) / N_TASKS * 1e3

    @task(cache_policy=NO_CACHE, persist_result=False)
    def fan_out(n: int) -> float:
        pl = plan.placements({"server-1": n}, list(range(n)))
        t = time.perf_counter()
        dispatch.run_placements(client, lambda ts: (noop, (ts,), {}), pl, lambda *_: {}, timeout_s=120)
        return time.perf_counter() - t

    @flow(name="bench-fan-out", persist_result=False)
    def fan_flow(sizes: list[int]) -> list[float]:
        return [fan_out(n) for n in sizes]

    fan_flow([4])  # warm the flow/task definitions and the workers
    t0 = time.perf_counter()
    small, large = fan_flow([N_TASKS // 2, N_TASKS])
    flow_wall = time.perf_counter() - t0
    # Marginal cost of one more task through a stage (slope between two batch sizes): what the flow pays
    # per reconstruction; and the whole flow + stage run amortised over the N tasks, for comparison.
    marginal_ms = (large - small) / (N_TASKS - N_TASKS // 2) * 1e3
    amortised_ms = flow_wall / (N_TASKS + N_TASKS // 2) * 1e3
    return {
        "direct_call_ms": direct_ms,
        "client_submit_ms": submit_ms,
        "stage_marginal_ms": marginal_ms,
        "stage_amortised_ms": amortised_ms,
        "per_task_overhead_ms": marginal_ms - direct_ms,
    }


def _prefect_task_per_task(address: str) -> float:
    """ms per Prefect task run submitted through DaskTaskRunner with the same resource restriction."""
    import dask
    from prefect import flow, task
    from prefect.cache_policies import NO_CACHE
    from prefect_dask import DaskTaskRunner

    @task(cache_policy=NO_CACHE, persist_result=False)
    def noop_task(i: int) -> int:
        return i

    @flow(name="bench-dask-task-runner", task_runner=DaskTaskRunner(address=address), persist_result=False)
    def runner_flow(n: int) -> float:
        with dask.annotate(resources={"recon-server-1": 1}):
            noop_task.submit(0).result()  # warm-up
            t = time.perf_counter()
            futs = [noop_task.submit(i) for i in range(n)]
            [f.result() for f in futs]
        return time.perf_counter() - t

    return runner_flow(N_RUNNER_TASKS) / N_RUNNER_TASKS * 1e3


def _empty_epochs() -> dict[str, float]:
    from prefect import flow

    @flow(name="bench-epoch", flow_run_name="bench/epoch-{i}", persist_result=False)
    def empty_epoch(i: int) -> int:
        return i

    walls: list[float] = []

    @flow(name="bench-session", persist_result=False)
    def parent() -> None:
        for i in range(N_EPOCHS + 1):
            t = time.perf_counter()
            empty_epoch(i)
            walls.append(time.perf_counter() - t)

    parent()
    w = walls[1:]  # the first registers the flow
    return {"mean_s": statistics.mean(w), "median_s": statistics.median(w)}


def epoch_gaps(report: dict[str, Any]) -> list[float]:
    """Per epoch boundary, how long the servers waited beyond what the work made them wait: the first task
    start of epoch t+1 minus the later of epoch t's last task end and the end of the DD that selected
    window t+1 (the records' worker clocks), minus P4's solve of epoch t+1 where it ran on the path (the
    controller's arithmetic, not orchestration). What a Prefect call on the critical path would add to."""
    by: dict[int, list[dict[str, Any]]] = {}
    for t in report["tasks"]:
        if t.get("start") is not None and not t.get("reused"):
            by.setdefault(int(t["epoch"]), []).append(t)
    eps = {int(e["epoch"]): e for e in report["epochs"]}
    out = []
    for e, nxt in zip(sorted(eps), sorted(eps)[1:], strict=False):
        if e not in by or nxt not in by or not eps[e].get("dd_next"):
            continue
        ready = max(max(t["end"] for t in by[e]), float(eps[e]["dd_next"]["end"]))
        on_path = not eps[nxt].get("assign_ahead")  # else solved while epoch t reconstructed
        solve = float((eps[nxt].get("assign_solve") or {}).get("solve_ms") or 0.0) / 1e3 if on_path else 0.0
        out.append(min(t["start"] for t in by[nxt]) - ready - solve)
    return out


def _plain_gaps(client: Any, sizes: list[int]) -> list[float]:
    """The same boundary through plain ``Client.submit``: a batch of empty timed tasks per server (the
    flow's restriction), all results in, the next batch submitted at once; next first start minus last end."""
    from edgerecon.cluster import dispatch

    gaps, last_end = [], None
    for i, n in enumerate(sizes):
        futs = [
            client.submit(
                dispatch.timed_call,
                noop,
                j,
                resources={f"recon-{s}": 1},
                pure=False,
                key=f"plain-{i}-{s}-{j}",
            )
            for s in ("server-1", "server-2")
            for j in range(n)
        ]
        outs = client.gather(futs)
        if last_end is not None:
            gaps.append(min(o["start"] for o in outs) - last_end)
        last_end = max(o["end"] for o in outs)
    return gaps


def _session(manifest: Path, out: Path, strategy: str, address: str) -> dict[str, Any]:
    run = run_session_flow(manifest, out, address, strategy=strategy, A=0.85, V=3.0, window_max=8)
    if run.report is None:
        raise RuntimeError(f"{strategy} session failed: {run.error}")
    t = run.report["totals"]
    gaps = epoch_gaps(run.report)
    return {
        "strategy": strategy,
        **run.row("reused", "idle_s", "orchestration_s", "orchestration_share"),
        "orchestration_per_epoch_s": t["orchestration_s"] / max(1, len(run.report["epochs"])),
        "epoch_gap_median_s": statistics.median(gaps) if gaps else None,
        "epoch_gap_max_s": max(gaps) if gaps else None,
        "epoch_sizes": [int(e["selected"]) for e in run.report["epochs"]],
        "prefect_lag_s": t.get("prefect_lag_s"),
    }


def main() -> None:
    from edgerecon.tasks.render.session import render_session

    root = Path(tempfile.mkdtemp(prefix="edgerecon-bench-orch-"))
    with warm_box(root) as (_inv, cluster, client):
        per_task = _per_task(client)
        runner_ms = _prefect_task_per_task(cluster.scheduler_address)
        epochs = _empty_epochs()
        manifest = render_session("walk", root / "walk", **SCENE)
        runs = [_session(manifest, root / f"out-{s}", s, cluster.scheduler_address) for s in STRATEGIES]
        # the arbitrary session's batch sizes, through plain Client.submit on the same cluster
        sizes = [max(1, (n + 1) // 2) for n in runs[0]["epoch_sizes"]]
        plain = _plain_gaps(client, sizes)
    by = {r["strategy"]: r for r in runs}
    arb = by["arbitrary"]
    report = {
        "what": "Prefect + Dask orchestration on the embedded heterogeneous cluster (2 servers + DD)",
        "scene": {"scenario": "walk", **SCENE},
        "per_task_overhead_ms": per_task["per_task_overhead_ms"],
        "per_task": {**per_task, "dask_task_runner_prefect_task_ms": runner_ms, "n_tasks": N_TASKS},
        "per_epoch_overhead_s": epochs["median_s"],
        "per_epoch": {
            "empty_epoch_flow_run": epochs,
            "session_orchestration_per_epoch_s": {
                r["strategy"]: r["orchestration_per_epoch_s"] for r in runs
            },
        },
        "orchestration_share": arb["orchestration_share"],
        # the critical-path cost of one epoch boundary, the flow's against plain Client.submit's
        "epoch_boundary": {
            "flow_gap_median_s": arb["epoch_gap_median_s"],
            "flow_gap_max_s": arb["epoch_gap_max_s"],
            "plain_submit_gap_median_s": statistics.median(plain) if plain else None,
            "flow_over_plain_s": (
                arb["epoch_gap_median_s"] - statistics.median(plain)
                if plain and arb["epoch_gap_median_s"] is not None
                else None
            ),
        },
        "strategies": runs,
        "ratios": {
            "arbitrary_over_traditional": arb["total_time_s"] / by["traditional"]["total_time_s"],
            "arbitrary_over_baseline": arb["total_time_s"] / by["baseline"]["total_time_s"],
        },
        "targets": {"per_task_overhead_ms": 20.0, "orchestration_share": 0.02, "flow_over_plain_s": 0.05},
        "definitions": {
            "total_time_s": "session flow from the first epoch's start to the last epoch's end (cluster "
            "start-up excluded; all strategies on the same warm cluster)",
            "orchestration_share": "sum over epochs of (the engine's epoch wall - its critical path of "
            "stage bodies) / total_time_s, for `arbitrary` (flows.engine: Prefect's flow runs, tables and "
            "partial report are written beside it, their lag is `prefect_lag_s`)",
            "epoch_boundary": "per boundary: first task start of epoch t+1 - max(last task end of t, end "
            "of the DD of window t+1) - P4's solve (benchmarks.orchestration.epoch_gaps); plain: the same "
            "through Client.submit of empty tasks",
            "abs_quality_gap": "|Â - A|, Â the window-weighted mean of the observed F-scores",
        },
    }
    write_report("orchestration", report)
    print(
        json.dumps(
            {
                k: report[k]
                for k in (
                    "per_task_overhead_ms",
                    "per_epoch_overhead_s",
                    "orchestration_share",
                    "epoch_boundary",
                    "ratios",
                )
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
