"""Live-capture benchmark (issue 12): the session flow following a folder that the replayer fills at a
real-time rate, against the same session run from the finished folder, on one warm embedded cluster and
one Prefect server.

    python -m benchmarks live        -> benchmarks/results/live.json

Per scene (the rendered `walk`, exact geometry as references, A = 0.85; a slice of the real
`../shared/data/pose2sim_single`, no references, so the controller observes the held-out-view score and
A = 0.9 is read as a share of the first task's score at r = 1, `flows.quality_signal.observed_target`):
1. the replayer writes the slice as fast as it can into a folder (`finished`): the replayer's own top
   rate (`replay_max_rate_tasks_per_s`);
2. the session flow runs OFFLINE on that finished folder: its throughput over the session time after
   profiling, tasks / total_time_s (counted from the first epoch, profiling_s apart), is the rate this
   box sustains;
3. the rate chosen: `realtime` = 0.9 x min(that throughput, the replayer's top rate) timestamps per
   second, and `2x` twice it; at each the replayer feeds a fresh folder while the flow follows it
   (`follow=True`).
Per live run: latency_p50_s, latency_p95_s, latency_max_s (published_s - last_arrival_s over the
reconstructed tasks), model_age_mean_s/max_s, max_backlog_tasks, long_term_quality and its gap to A,
tasks_lost (fed timestamps no window covered: must be 0), epochs that traded quality for time; beside the
offline run's total time and quality. Environment: LIVE_BENCH_SCENES=walk,pose2sim_single,
LIVE_BENCH_TIMESTAMPS=40 (walk) / LIVE_BENCH_POSE_TIMESTAMPS=30.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from typing import Any

from benchmarks import common

V = 3.0
SCENES = ("walk", "pose2sim_single")
WINDOW_MAX = 8
BACKLOG_LIMIT = 20
WALK = {"cameras": 5, "width": 480, "height": 270, "fps": 10.0}  # 10 fps: the walker moves per frame
# pose2sim has no references: A is a share of its first task's held-out score at r = 1 (report: A_observed)
A_BY_SCENE = {"walk": 0.85, "pose2sim_single": 0.9}
RATE_SHARE = 0.9  # of the sustained throughput: a rate the box keeps up with


# What a live run's row copies further from its report's totals and [live] section (whose lists it counts).
LIVE_TOTALS = ("latency_p50_s", "latency_p95_s", "latency_max_s", "model_age_mean_s", "model_age_max_s")
LIVE = ("max_backlog_tasks", "backlog_limit", "end_reason", "arrival_rate_tasks_per_s")
LIVE_COUNTS = ("epochs_falling_behind", "epochs_traded", "late_frames", "tasks_missing_cameras")


def _flow(session: Path, out: Path, address: str, A: float, **kw: Any) -> dict[str, Any]:
    run = common.run_session_flow(
        session, out, address, A=A, V=V, window_max=WINDOW_MAX, backlog_limit=BACKLOG_LIMIT, **kw
    )
    rep = run.report
    if rep is None:
        return {"error": run.error, "flow_wall_s": run.wall_s}
    t = rep["totals"]
    row = {
        **run.row("failed", "worker_deaths"),
        "profiling_s": rep.get("profiling_s"),
        "quality_signal": rep.get("quality_signal"),
    }
    if "live" in rep:
        lv = rep["live"]
        row.update({k: t[k] for k in LIVE_TOTALS})
        row.update({k: lv[k] for k in LIVE})
        row.update({k: len(lv[k]) for k in LIVE_COUNTS})
    row["_report"] = rep
    return row


def _covered(rep: dict[str, Any]) -> set[int]:
    ts = sorted({int(t) for t in rep.get("_fed", [])})
    out: set[int] = set()
    for e in rep["epochs"]:
        out |= {t for t in ts if e["window_first"] <= t <= e["window_last"]}
    return out


def _source(name: str, root: Path, n_walk: int) -> tuple[Path, dict[str, Any]]:
    if name == "walk":
        return common.rendered_scene(
            "walk", root / "src-walk", n_walk, "exact geometry (copied by the replayer)", **WALK
        )
    src = common.shared_capture(name)
    return src, {"kind": "real", "path": str(src), "references": "none: held-out-view score"}


def _replay(src: Path, dst: Path, fps: float, n: int, fmt: str) -> tuple[threading.Thread, dict[str, Any]]:
    from edgerecon.tasks.capture.replay_capture import replay_capture

    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["result"] = replay_capture(
                str(src), dst, fps=fps, timestamps=n, frame_format=fmt, copy_reference=True
            )
        except BaseException as exc:  # reported in the row
            box["error"] = f"{type(exc).__name__}: {exc}"

    th = threading.Thread(target=run, daemon=True)
    th.start()
    deadline = time.time() + 120
    while not (dst / "session.toml").exists() and th.is_alive() and time.time() < deadline:
        time.sleep(0.05)
    return th, box


def _scene(name: str, root: Path, address: str, n: int, n_walk: int, save: Any) -> dict[str, Any]:
    src, info = _source(name, root, n_walk)
    fmt = "png" if name == "walk" else "jpg"  # 1080x1920 PNGs encode slower than real time here
    A = A_BY_SCENE[name]
    # 1. the finished folder, written as fast as the replayer can
    th, box = _replay(src, root / f"{name}-finished", 1000.0, n, fmt)
    th.join()
    if "error" in box:
        return {**info, "error": box["error"]}
    res = box["result"]
    span = max(res.finished_s - res.started_s, 1e-6)
    info.update(
        timestamps=len(res.timestamps),
        frame_format=fmt,
        replay_max_rate_tasks_per_s=len(res.timestamps) / span,
    )
    # 2. offline on the finished folder
    print(f"-- {name}: offline on the finished folder", flush=True)
    offline = _flow(root / f"{name}-finished", root / f"{name}-out-offline", address, A)
    offline.pop("_report", None)
    if "error" in offline:
        return {**info, "offline": offline}
    work_s = max(offline["total_time_s"], 1e-6)  # from the first epoch: profiling_s is apart
    throughput = offline["tasks"] / work_s
    rate = RATE_SHARE * min(throughput, info["replay_max_rate_tasks_per_s"])
    info["rate_choice"] = {
        "offline_throughput_tasks_per_s": throughput,
        "share": RATE_SHARE,
        "realtime_tasks_per_s": rate,
        "how": "0.9 x min(offline tasks / total_time_s (profiling apart), the replayer's top rate)",
    }
    runs: dict[str, Any] = {}
    row_of_scene = {**info, "A": A, "offline": offline, "live": runs}
    save(row_of_scene)
    for label, fps in (("realtime", rate), ("2x", 2 * rate)):
        print(f"-- {name}: live at {fps:.2f} timestamps/s ({label})", flush=True)
        live_dir = root / f"{name}-live-{label}"
        th, box = _replay(src, live_dir, fps, n, fmt)
        row = _flow(live_dir, root / f"{name}-out-{label}", address, A, follow=True)
        th.join(600)
        rep = row.pop("_report", None)
        if "error" in box or rep is None:
            runs[label] = {**row, "replay_error": box.get("error")}
            continue
        fed = box["result"].timestamps
        rep["_fed"] = list(fed)
        lost = sorted(set(fed) - _covered(rep))
        runs[label] = {
            **row,
            "feed_tasks_per_s": fps,
            "fed": len(fed),
            "tasks_lost": len(lost),
            "lost": lost,
            "replay_max_lag_s": box["result"].max_lag_s,
            "time_vs_offline": row["total_time_s"] / offline["total_time_s"],
            "quality_vs_offline": None
            if None in (row["long_term_quality"], offline["long_term_quality"])
            else row["long_term_quality"] - offline["long_term_quality"],
        }
        keys = ("latency_p50_s", "latency_p95_s", "max_backlog_tasks", "long_term_quality", "tasks_lost")
        print(json.dumps({k: runs[label].get(k) for k in keys}), flush=True)
        save(row_of_scene)
    return row_of_scene


def main() -> None:
    scenes = common.env_list("LIVE_BENCH_SCENES", SCENES)
    n_walk = int(os.environ.get("LIVE_BENCH_TIMESTAMPS", "40"))
    n_pose = int(os.environ.get("LIVE_BENCH_POSE_TIMESTAMPS", "30"))
    root = common.run_root("live")
    results: dict[str, Any] = {}
    t_all = time.perf_counter()
    with common.warm_box(root) as (_inv, cluster, _client):
        for name in scenes:
            try:

                def save(row: dict[str, Any], name: str = name) -> None:
                    results[name] = row
                    _write(results, t_all, complete=False)

                results[name] = _scene(
                    name, root, cluster.scheduler_address, n_walk if name == "walk" else n_pose, n_walk, save
                )
            except FileNotFoundError as exc:
                results[name] = {"skipped": str(exc)}
            _write(results, t_all, complete=False)  # a run cut short keeps the scenes it finished
    _write(results, t_all, complete=True)


def _write(results: dict[str, Any], t_all: float, *, complete: bool) -> None:
    lost = [r.get("tasks_lost") for s in results.values() for r in (s.get("live") or {}).values()]
    common.write_report(
        "live",
        {
            "complete": complete,
            "what": "session flow following a live folder (replay-capture) at the sustained rate and 2x, "
            "vs the same session from the finished folder; one warm embedded cluster (default inventory)",
            "V": V,
            "window_max": WINDOW_MAX,
            "backlog_limit": BACKLOG_LIMIT,
            "preset": "fast",
            "scenes": results,
            "tasks_lost_total": sum(x or 0 for x in lost),
            "benchmark_s": time.perf_counter() - t_all,
        },
    )
