"""Session benchmark (issue "balance on real runs"): the REAL session flow, not the replay, on one warm
embedded cluster and one Prefect server, for `arbitrary`, `fixed`, `baseline` and `traditional` at
A = 0.85, V = 3, on (a) the rendered `walk` at 100 timestamps, (b) the real capture
`../shared/data/pose2sim_single` (100 tasks, golden references made first by `make_gold` with the flow's
configuration) and (c) the rendered `handshake`. Every strategy of a scene runs in the same benchmark run
on the same warm cluster, so the ratios are what to compare across machines.

    python -m benchmarks session        -> benchmarks/results/session.json

Environment (for a shorter run): SESSION_BENCH_SCENES=walk,pose2sim_single,handshake (default all three),
SESSION_BENCH_STRATEGIES=arbitrary,fixed,baseline,traditional, SESSION_BENCH_TIMESTAMPS=100.

Per scene and strategy: total_time_s (from the first epoch's start; profiling_s apart; no cluster start),
long_term_quality, abs_quality_gap, reconstructed, orchestration_share,
epoch_time_prediction_median_rel_error, worker_deaths; per scene arbitrary_over_baseline and
arbitrary_over_fixed. Targets: arbitrary_over_baseline <= 0.5 with abs_quality_gap <= 0.01 on (a) and (b),
orchestration_share <= 0.02, prediction error <= 0.2. A run in which a worker died is not a valid figure:
worker_deaths is recorded for every run.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from edgerecon.models.strategies import SESSION_STRATEGIES

from benchmarks import common

A, V = 0.85, 3.0
STRATEGIES = SESSION_STRATEGIES  # every strategy the session flow offers
SCENES = ("walk", "pose2sim_single", "handshake")
WINDOW_MAX = 8  # |I|^m of `fixed` and the first window of `arbitrary`
RENDER = {"cameras": 5, "width": 960, "height": 540}  # the demo's default scene


# What a strategy's row copies further from its report: totals that may be absent, and what the report
# says about the session's profiles.
OPTIONAL_TOTALS = (
    "epoch_time_prediction_median_rel_error",
    "converged_epoch",
    "worker_deaths",
    "solver_wins",
)
REPORT = ("profiling_s", "quality_profile", "quality_reachable", "dd_tasks_per_s")


def _session(
    manifest: Path, out: Path, strategy: str, address: str, references: str | None
) -> dict[str, Any]:
    run = common.run_session_flow(
        manifest, out, address, strategy=strategy, A=A, V=V, window_max=WINDOW_MAX, references=references
    )
    rep = run.report
    if rep is None:
        return {"strategy": strategy, "error": run.error, "flow_wall_s": run.wall_s}
    t = rep["totals"]
    return {
        "strategy": strategy,
        **run.row("selected", "reused", "failed", "orchestration_share"),
        **{k: t.get(k) for k in OPTIONAL_TOTALS},
        **{k: rep.get(k) for k in REPORT},
    }


def _scene(name: str, root: Path, n: int) -> tuple[Path, str | None, dict[str, Any]]:
    """(session path, golden reference folder or None, what the scene is)."""
    if name in ("walk", "handshake"):
        manifest, info = common.rendered_scene(name, root / name, n, "exact geometry", **RENDER)
        return manifest, None, info
    return common.real_scene(name, root, n)


def main() -> None:
    from edgerecon.flows.session_flow import profile_once

    scenes = common.env_list("SESSION_BENCH_SCENES", SCENES)
    strategies = common.env_list("SESSION_BENCH_STRATEGIES", STRATEGIES)
    n = int(os.environ.get("SESSION_BENCH_TIMESTAMPS", "100"))
    root = common.run_root("session")  # its cache: the first session profiles the box
    # one static background per scene and ladder step for all its runs (the workers inherit this)
    os.environ.setdefault("EDGERECON_BACKGROUND_DIR", str(root / "backgrounds"))
    results: dict[str, Any] = {}
    t_all = time.perf_counter()
    with common.warm_box(root) as (inv, cluster, client):
        for name in scenes:
            try:
                manifest, refs, info = _scene(name, root, n)
            except (FileNotFoundError, ValueError) as exc:
                results[name] = {"skipped": str(exc)}
                continue
            # What every run of this scene reuses, measured once before them and reported apart (as
            # Table 3's "+ 1 x delta"): the servers' profiles (once per box) and the scene's F(r).
            prof = profile_once(client, inv, manifest, root / name / "profile", references=refs)
            info["profiling"] = {
                "seconds": prof["seconds"],
                "servers_measured": prof["servers"].get("measured"),
                "quality_profile": prof["quality"],
            }
            runs = {}
            for s in strategies:
                print(f"-- {name} / {s}", flush=True)
                runs[s] = _session(manifest, root / name / f"out-{s}", s, cluster.scheduler_address, refs)
                print(
                    json.dumps(
                        {
                            k: runs[s].get(k)
                            for k in (
                                "total_time_s",
                                "long_term_quality",
                                "abs_quality_gap",
                                "reconstructed",
                                "worker_deaths",
                            )
                        }
                    ),
                    flush=True,
                )
            ratios = {}
            arb = runs.get("arbitrary", {})
            for other in ("baseline", "fixed", "traditional"):
                o = runs.get(other, {})
                if arb.get("total_time_s") and o.get("total_time_s"):
                    ratios[f"arbitrary_over_{other}"] = arb["total_time_s"] / o["total_time_s"]
            results[name] = {"scene": info, "strategies": runs, "ratios": ratios}
            _write(results, strategies, time.perf_counter() - t_all, complete=False)
    _write(results, strategies, time.perf_counter() - t_all, complete=True)
    print(json.dumps({k: v.get("ratios", v) for k, v in results.items()}, indent=1))


def _write(results: dict[str, Any], strategies: list[str], wall_s: float, complete: bool) -> None:
    report = {
        "what": "the real session flow (Prefect + Dask, embedded heterogeneous cluster) per scene and "
        "strategy at A = 0.85, V = 3; all strategies of a scene on one warm cluster in one run",
        "A": A,
        "V": V,
        "window_max": WINDOW_MAX,
        "inventory": "cluster/default_inventory.toml",
        "scenes": results,
        "targets": {
            "arbitrary_over_baseline": 0.5,
            "abs_quality_gap": 0.01,
            "orchestration_share": 0.02,
            "epoch_time_prediction_median_rel_error": 0.2,
            "worker_deaths": 0,
        },
        "strategies": strategies,
        "complete": complete,
        "benchmark_wall_s": wall_s,
        "definitions": {
            "total_time_s": "session flow from its first epoch's start to its last observation; its own "
            "profiling before that (the DD-speed measurement, the look-ups of the server and F(r) "
            "profiles) is its profiling_s, apart; those profiles are measured once per scene before "
            "the strategies (scenes.*.scene.profiling, as the paper's '+ 1 x delta')",
            "abs_quality_gap": "|Â - A|, Â the window-weighted mean of the observed F-scores",
            "epoch_time_prediction_median_rel_error": "median over epochs with work of |Z - alpha| / alpha, "
            "Z the P4-assigned predicted slowest-server time",
        },
    }
    common.write_report("session", report)


if __name__ == "__main__":
    main()
