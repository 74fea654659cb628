"""Reconstruction benchmark (issue 3): latency and quality of one task against the resizing ratio r.

- `rendered`: a rendered 5-camera task at 1280x720: per r the time per stage and points, and the F-score
  against the renderer's exact geometry (`fscore_vs_gt_at_r1` at the default tau, stated in the report);
- `rendered_1080p`: the time per task at r = 1 for 5 cameras at 1920x1080, beside the paper's 16.86 s
  (openMVG/openMVS on a GPU edge box, Table 1);
- `real`: a pose2sim_single task at full resolution: per r the time per stage, points and F-score against
  the golden r = 1 cloud; the fit F(r) = c - a exp(-b r) (paper Fig. 8) with its RMSE; and the staleness
  curve, the F-score of timestamp 0's r = 1 cloud against the golden clouds of later timestamps.

Run: `.venv/bin/python -m benchmarks reconstruction` (or `python benchmarks/reconstruction.py`).
Every figure is measured in the run; task outputs are kept in a work folder so a rerun reuses them unless
`--fresh` (reused timings are the ones recorded when the task ran).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import RESULTS, SHARED_DATA, write_report

logger = logging.getLogger(__name__)

PAPER_SECONDS_R1 = 16.86  # paper Table 1, Pickup at scale 1, openMVG/openMVS on a GPU edge box
PAPER_FIT_RMSE = 0.003
RATIOS_RENDERED = (1.0, 0.8, 0.6, 0.4, 0.2)
RATIOS_REAL = (1.0, 0.8, 0.6, 0.5, 0.4, 0.3, 0.2)
STALENESS_AT = (1, 2, 3, 5, 10, 20, 30, 50, 75, 99)


def _entry(rec: Any, score: float | None = None) -> dict[str, Any]:
    e = {
        "r": rec.r,
        "status": rec.status,
        "reason": rec.reason,
        "backend": rec.backend,
        "stages": {k: round(float(v), 4) for k, v in rec.stages.items()},
        "points": rec.points,
        "sparse_points": rec.sparse_points,
        "reused": rec.reused,
    }
    if score is not None:
        e["fscore"] = score
    return e


def _time_share(entries: list[dict[str, Any]]) -> dict[str, float]:
    """Share of the summed total time that each stage took, over the entries given."""
    sums: dict[str, float] = {}
    for e in entries:
        for k, v in e["stages"].items():
            if k != "total_s":
                sums[k] = sums.get(k, 0.0) + v
    total = sum(sums.values()) or 1.0
    return {k: round(v / total, 3) for k, v in sorted(sums.items(), key=lambda kv: -kv[1])}


def fit_quality_vs_ratio(r: list[float], f: list[float]) -> dict[str, float]:
    """F(r) = c - a exp(-b r) by scipy's curve_fit (paper Fig. 8); returns a, b, c and the RMSE."""
    from scipy.optimize import curve_fit

    r_arr, f_arr = np.asarray(r, float), np.asarray(f, float)

    def model(x: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
        return c - a * np.exp(-b * x)

    popt, _ = curve_fit(model, r_arr, f_arr, p0=(1.4, 4.8, 0.96), maxfev=20000)
    rmse = float(np.sqrt(np.mean((model(r_arr, *popt) - f_arr) ** 2)))
    lin = np.polyfit(r_arr, f_arr, 1)
    out = {
        "a": float(popt[0]),
        "b": float(popt[1]),
        "c": float(popt[2]),
        "rmse": rmse,
        "paper_rmse": PAPER_FIT_RMSE,
        "linear_rmse": float(np.sqrt(np.mean((np.polyval(lin, r_arr) - f_arr) ** 2))),
    }
    if popt[1] < 0.1:  # b -> 0 with a, c -> inf: the exponential has degenerated into a straight line
        out["note"] = "degenerate fit: F(r) is close to linear in r on this data (no saturation near r = 1)"
    return out


def bench_rendered(work: Path, scenario: str, width: int, height: int, ratios: tuple[float, ...]) -> dict:
    from edgerecon.tasks.quality import default_tau, fscore, reference_cloud, tau_rule
    from edgerecon.tasks.reconstruct import reconstruct_task_safe
    from edgerecon.tasks.render import render_session
    from edgerecon.tasks.session import CaptureSession

    folder = work / f"rendered-{scenario}-{width}x{height}"
    manifest = folder / "session.toml"
    t = time.perf_counter()
    if not manifest.is_file():
        manifest = render_session(scenario, folder, cameras=5, timestamps=1, width=width, height=height)
    render_s = time.perf_counter() - t
    session = CaptureSession.open(manifest)
    tau = default_tau(session)
    gt = reference_cloud(session, session.timestamps[0])
    per_ratio = []
    for r in ratios:
        rec = reconstruct_task_safe(session, session.timestamps[0], r, folder / "out")
        score = fscore(rec.cloud, gt, tau) if rec.status == "ok" else None
        e = _entry(rec, score.fscore if score else 0.0)
        if score:
            e["precision"], e["recall"] = score.precision, score.recall
        per_ratio.append(e)
        logger.info("rendered %dx%d r=%g: %s", width, height, r, e)
    r1 = next(e for e in per_ratio if e["r"] == 1.0)
    return {
        "scenario": scenario,
        "cameras": 5,
        "image_size": [width, height],
        "render_s": round(render_s, 2),
        "tau": tau,
        "tau_rule": tau_rule(session),
        "reference": "rendered exact geometry",
        "per_ratio": per_ratio,
        "fscore_vs_gt_at_r1": r1["fscore"],
        "target_fscore": 0.8,
        "time_share": _time_share(per_ratio),
    }


def bench_real(work: Path, ratios: tuple[float, ...], staleness_at: tuple[int, ...], timestamp: int) -> dict:
    from edgerecon.tasks.quality import default_tau, fscore, fscore_prepared, prepare, tau_rule
    from edgerecon.tasks.reconstruct import reconstruct_task_safe
    from edgerecon.tasks.session import CaptureSession

    session = CaptureSession.open(SHARED_DATA / "pose2sim_single")
    out = work / "pose2sim_single"
    tau = default_tau(session)
    recs = {r: reconstruct_task_safe(session, timestamp, r, out) for r in sorted(ratios, reverse=True)}
    gold = recs[1.0]
    if gold.status != "ok":
        return {
            "status": "failed",
            "reason": f"golden r = 1 reconstruction failed: {gold.reason}",
            "per_ratio": [_entry(rec) for rec in recs.values()],
        }
    per_ratio = []
    for r, rec in recs.items():
        score = fscore(rec.cloud, gold.cloud, tau).fscore if rec.status == "ok" else 0.0
        per_ratio.append(_entry(rec, score))
        # The next timestamp at the same r: what a task costs once per-r caches (the static background of
        # "split" mode) exist, i.e. every task of a session but its first.
        nxt = reconstruct_task_safe(session, timestamp + 1, r, out)
        per_ratio[-1]["steady_total_s"] = nxt.stages.get("total_s") if nxt.status == "ok" else None
        per_ratio[-1]["steady_stages"] = {k: round(float(v), 4) for k, v in nxt.stages.items()}
        logger.info("pose2sim r=%g: %s", r, per_ratio[-1])
    fit = fit_quality_vs_ratio([e["r"] for e in per_ratio], [e["fscore"] for e in per_ratio])
    mine = prepare(gold.cloud, tau)
    stale = []
    for k in staleness_at:
        ts = timestamp + k
        if ts not in session.timestamps:
            continue
        ref = reconstruct_task_safe(session, ts, 1.0, out)
        score = fscore_prepared(mine, prepare(ref.cloud, tau), tau).fscore if ref.status == "ok" else None
        stale.append(
            {
                "timestamp": ts,
                "offset": k,
                "fscore": score,
                "reference_status": ref.status,
                "reference_total_s": ref.stages.get("total_s"),
            }
        )
        logger.info("staleness of %d at +%d: %s", timestamp, k, score)
    return {
        "session": "pose2sim_single",
        "timestamp": timestamp,
        "cameras": len(session.cameras),
        "image_size": [session.cameras[0].width, session.cameras[0].height],
        "tau": tau,
        "tau_rule": tau_rule(session),
        "reference": "golden (r = 1 cloud of the same timestamp)",
        "per_ratio": per_ratio,
        "fit": fit,
        "staleness": stale,
        "time_share": _time_share(per_ratio),
    }


def bench_1080p(work: Path, scenario: str) -> dict:
    """5 cameras at 1920x1080, r = 1, two timestamps: the default pipeline's first task (which builds the
    static background once per r in "split" mode), its second task (background reused: the steady state),
    and the second task again with the "full" preset (every task from scratch, as the paper's pipeline)."""
    from dataclasses import replace

    from edgerecon.tasks.quality import default_tau, fscore, reference_cloud
    from edgerecon.tasks.reconstruct import RECON_PRESETS, reconstruct_task_safe
    from edgerecon.tasks.render import render_session
    from edgerecon.tasks.session import CaptureSession

    folder = work / f"rendered-{scenario}-1920x1080-2ts"
    session = CaptureSession.open(
        render_session(scenario, folder, cameras=5, timestamps=2, width=1920, height=1080)
    )
    tau = default_tau(session)
    runs = {}
    full = replace(RECON_PRESETS["default"], foreground="full")
    for label, ts, config, out in (
        ("first_task", 0, None, "out"),
        ("steady_task", 1, None, "out"),
        ("full_mode_task", 1, full, "out-full"),
    ):
        rec = reconstruct_task_safe(session, ts, 1.0, folder / out, config=config)
        score = fscore(rec.cloud, reference_cloud(session, ts), tau).fscore if rec.status == "ok" else 0.0
        runs[label] = {**_entry(rec, score), "timestamp": ts, "mode": rec.details.get("foreground")}
        logger.info("1080p %s: %s", label, runs[label])
    steady = runs["steady_task"]["stages"].get("total_s", float("inf"))
    return {
        "cameras": 5,
        "image_size": [1920, 1080],
        "r": 1.0,
        "tau": tau,
        "time_per_task_s": steady,
        "time_per_task_full_mode_s": runs["full_mode_task"]["stages"].get("total_s"),
        "paper_s": PAPER_SECONDS_R1,
        "paper_setup": "openMVG/openMVS, GPU edge box (paper Table 1, Pickup, scale 1)",
        "beats_paper": steady < PAPER_SECONDS_R1,
        "runs": runs,
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=None, help="folder for task outputs (default: a temp folder)")
    p.add_argument("--fresh", action="store_true", help="delete the work folder first")
    p.add_argument("--scenario", default="walk")
    p.add_argument("--skip", default="", help="comma-separated parts to skip: rendered,rendered_1080p,real")
    p.add_argument("--merge", action="store_true", help="keep the parts of the existing report not rerun")
    p.add_argument("--staleness-at", default=",".join(map(str, STALENESS_AT)))
    args, _ = p.parse_known_args(argv)  # `python -m benchmarks reconstruction` passes its own name
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    skip = set(filter(None, args.skip.split(",")))
    work = args.work or Path(tempfile.mkdtemp(prefix="edgerecon-bench-recon-"))
    if args.fresh and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    # The machine is shared: the load average says how much other work ran beside each part.
    report: dict[str, Any] = {"work": str(work), "load_avg_1min": {"start": os.getloadavg()[0]}}
    t0 = time.perf_counter()
    if "rendered" not in skip:
        report["rendered"] = bench_rendered(work, args.scenario, 1280, 720, RATIOS_RENDERED)
        report["load_avg_1min"]["after_rendered"] = os.getloadavg()[0]
    if "rendered_1080p" not in skip:
        report["rendered_1080p"] = bench_1080p(work, args.scenario)
        report["load_avg_1min"]["after_rendered_1080p"] = os.getloadavg()[0]
    if "real" not in skip:
        if (SHARED_DATA / "pose2sim_single").is_dir():
            at = tuple(int(v) for v in args.staleness_at.split(",") if v)
            report["real"] = bench_real(work, RATIOS_REAL, at, 0)
            report["load_avg_1min"]["after_real"] = os.getloadavg()[0]
        else:
            report["real"] = {"status": "skipped", "reason": f"{SHARED_DATA / 'pose2sim_single'} is absent"}
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    old = RESULTS / "reconstruction.json"
    if args.merge and old.is_file():
        kept = {k: v for k, v in json.loads(old.read_text()).items() if k not in report and k != "machine"}
        loads = {**json.loads(old.read_text()).get("load_avg_1min", {}), **report["load_avg_1min"]}
        report = {**kept, **report, "load_avg_1min": loads, "merged": sorted(kept)}
    write_report("reconstruction", report)


if __name__ == "__main__":
    main()
