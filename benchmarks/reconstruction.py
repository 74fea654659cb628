"""Reconstruction benchmark (issue 3): latency and quality of one task against the resizing ratio r.

- `rendered`: a rendered 5-camera task at 1280x720: per r the time per stage and points, and the F-score
  against the renderer's exact geometry (`fscore_vs_gt_at_r1` at the default tau, stated in the report);
- `rendered_1080p`: the time per task at r = 1 for 5 cameras at 1920x1080, beside the paper's 16.86 s
  (openMVG/openMVS on a GPU edge box, Table 1);
- `real`: a pose2sim_single task at full resolution: per r the time per stage, points and F-score against
  the golden r = 1 cloud; the fit F(r) = c - a exp(-b r) (paper Fig. 8) with its RMSE; and the staleness
  curve, the F-score of timestamp 0's r = 1 cloud against the golden clouds of later timestamps.

Issue 9 adds, with the foreground method chosen by the rig (`ReconConfig.method="auto"`) and the held-out
view score on (`ReconConfig.holdout`):
- `real.pose2sim_single`: `holdout_iou_at_r1`, the mean IoU of the held-out camera's silhouette over
  HOLDOUT_TIMESTAMPS (each of the 4 cameras left out in turn) where a person is in view; `person_height_m`,
  the vertical (Qualisys z) extent of a timestamp's foreground cloud, and the picture
  `results/pose2sim_person.png` (top and side view); `real.fit` is now the concave fit
  F(r) = c - a exp(-b r), a, b >= 0;
- `rendered.foreground_fscore_vs_gt_at_r1`: the foreground cloud (actors only) against `gt_actors`, on a
  moving rendered scene (the walker must leave the static background's median);
- `proxy_vs_fscore_correlation`: Pearson's r of the held-out proxy against the F-score against exact
  geometry, over rendered scenes x timestamps x ratios (and with skipped tasks scored on stale clouds); the
  rule was chosen on CORR_SCENES and is reported apart on CORR_VALIDATION_SCENES, with every candidate rule
  the choice weighed (`proxy.candidates`);
- `time_r05`: per-task time at r = 0.5 (pose2sim 540x960, rendered 5 x 1920x1080), stages apart, of the new
  pipeline and of today's (`method="stereo"`) in the same run.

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
# pose2sim timestamps whose held-out views are scored at r = 1: the r = 1 tasks the `real` part
# reconstructs anyway (its timestamp 0 and the staleness references), so they cost nothing more; ts mod 4
# takes every value over them: each of the 4 cameras is left out 2-4 times, from the first frame to the last.
HOLDOUT_TIMESTAMPS = (0, *STALENESS_AT)
PERSON_TIMESTAMP = 10  # the pose2sim timestamp of the committed picture and the height figure
# Rendered scenes for the foreground figures and the proxy/F correlation, at 960x540: 5 cameras on the
# `rendered` part's arc, and 4 around the action as pose2sim's (the room fits 4 on its surround circle),
# 13 frames at 1 fps over the whole course (the walker leaves the static background's median), scored at
# 3 timestamps x 3 ratios.
CORR_SCENES = (("walk", "arc", 5), ("walk", "surround", 4))
# Scenes that took no part in choosing the proxy's rule (session 5 chose it on CORR_SCENES): the rule's
# correlation is reported on them apart, as an out-of-sample check.
CORR_VALIDATION_SCENES = (
    ("handshake", "arc", 5),
    ("handshake", "surround", 4),
    ("pickup", "arc", 5),
    ("pickup", "surround", 4),
)
CORR_SIZE = (960, 540)
CORR_TIMESTAMPS = (1, 6, 11)
CORR_RATIOS = (1.0, 0.6, 0.3)
CORR_STALE_OFFSETS = (1, 3, 5)  # a skipped task s scored on the cloud of s - k (window_proxy's rule)
RENDER_FPS = 1.0
RENDER_TIMESTAMPS = 13


def _entry(rec: Any, score: float | None = None) -> dict[str, Any]:
    e = {
        "r": rec.r,
        "status": rec.status,
        "reason": rec.reason,
        "backend": rec.backend,
        "method": rec.details.get("method"),
        "stages": {k: round(float(v), 4) for k, v in rec.stages.items()},
        "points": rec.points,
        "sparse_points": rec.sparse_points,
        "reused": rec.reused,
    }
    hold = rec.details.get("holdout")
    if isinstance(hold, dict):
        e["holdout"] = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in hold.items()}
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
    """The concave fit F(r) = c - a exp(-b r) with a, b >= 0 (paper Fig. 8; F'' = -a b^2 exp(-b r) <= 0) by
    scipy's bounded curve_fit; returns a, b, c, the RMSE and a straight line's RMSE beside it."""
    from scipy.optimize import curve_fit

    r_arr, f_arr = np.asarray(r, float), np.asarray(f, float)

    def model(x: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
        return c - a * np.exp(-b * x)

    popt, _ = curve_fit(
        model,
        r_arr,
        f_arr,
        p0=(1.4, 4.8, 0.96),
        bounds=([0.0, 0.0, -np.inf], [np.inf, 100.0, np.inf]),
        maxfev=20000,
    )
    rmse = float(np.sqrt(np.mean((model(r_arr, *popt) - f_arr) ** 2)))
    lin = np.polyfit(r_arr, f_arr, 1)
    out: dict[str, Any] = {
        "model": "c - a exp(-b r), a >= 0, b >= 0 (concave)",
        "a": float(popt[0]),
        "b": float(popt[1]),
        "c": float(popt[2]),
        "rmse": rmse,
        "paper_rmse": PAPER_FIT_RMSE,
        "target_rmse": 0.02,
        "linear_rmse": float(np.sqrt(np.mean((np.polyval(lin, r_arr) - f_arr) ** 2))),
    }
    if popt[1] < 0.1:  # b -> 0 with a, c -> inf: the exponential has degenerated into a straight line
        out["note"] = "degenerate fit: F(r) is close to linear in r on this data (no saturation near r = 1)"
    return out


# ---------------------------------------------------------------------------------------------- configs
def configs() -> tuple[Any, Any, str | None]:
    """(the new configuration: the flow's preset (`reconstruct.DEFAULT_PRESET`) with the foreground method
    chosen by the rig and the held-out score on; today's pipeline: the same preset as it was before issue 9,
    stereo foreground, no sparse stage, no held-out score; why the new one is missing, or None)."""
    from dataclasses import fields, replace

    from edgerecon.tasks.recon.reconstruct import DEFAULT_PRESET, RECON_PRESETS, ReconConfig

    base = RECON_PRESETS[DEFAULT_PRESET]
    names = {f.name for f in fields(ReconConfig)}
    if not {"method", "holdout"} <= names:
        return None, base, f"ReconConfig has no {sorted({'method', 'holdout'} - names)} field yet"
    return (
        replace(base, method="auto", holdout=True),
        replace(base, method="stereo", sparse=False, holdout=False),
        None,
    )


def _task_folder(rec: Any) -> Path:
    return Path(rec.cloud).parent


def foreground_points(
    rec: Any, session: Any, config: Any, out_dir: Path
) -> tuple[np.ndarray, np.ndarray] | None:
    """The foreground cloud of a reconstructed task (world xyz, BGR): its `cloud.ply` less the cached static
    background that split mode appended to it (the same points, to the bit: found by a KD-tree at 1e-6 m).
    None for a failed task or one without a background (full mode)."""
    import open3d as o3d
    from edgerecon.tasks.recon.background import background_dir, background_ratio
    from scipy.spatial import cKDTree

    if rec.status != "ok" or rec.details.get("foreground") != "split":
        return None
    npz = background_dir(out_dir, background_ratio(rec.r), config.key(), session) / "cloud.npz"
    if not npz.is_file():
        return None
    pc = o3d.io.read_point_cloud(str(rec.cloud))
    xyz = np.asarray(pc.points, np.float64)
    bgr = np.clip(np.asarray(pc.colors)[:, ::-1] * 255.0 + 0.5, 0, 255).astype(np.uint8)
    with np.load(npz) as data:
        bg = np.asarray(data["xyz"], np.float64)
    if len(bg) == 0 or len(xyz) == 0:
        return xyz, bgr
    d, _ = cKDTree(bg).query(xyz, k=1, distance_upper_bound=1e-6)
    fg = ~np.isfinite(d)
    return xyz[fg], bgr[fg]


def _pearson(x: list[float], y: list[float]) -> float | None:
    if len(x) < 3 or np.std(x) == 0 or np.std(y) == 0:
        return None
    return float(np.corrcoef(x, y)[0, 1])


# ---------------------------------------------------------------------------------------------- rendered
def bench_rendered(
    work: Path, scenario: str, width: int, height: int, ratios: tuple[float, ...], config: Any = None
) -> dict:
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.quality import default_tau, fscore, reference_cloud, tau_rule
    from edgerecon.tasks.recon.reconstruct import reconstruct_task_safe
    from edgerecon.tasks.render.session import render_session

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
        rec = reconstruct_task_safe(session, session.timestamps[0], r, folder / "out", config=config)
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
        "config_key": None if config is None else config.key(),
        "per_ratio": per_ratio,
        "fscore_vs_gt_at_r1": r1["fscore"],
        "target_fscore": 0.8,
        "time_share": _time_share(per_ratio),
    }


def _render_moving(
    work: Path, scenario: str, layout: str, width: int, height: int, timestamps: int, cameras: int = 5
) -> Path:
    """A rendered session of `scenario` whose walker leaves the static background (RENDER_FPS)."""
    import inspect

    from edgerecon.tasks.render.session import render_session

    kw: dict[str, Any] = {}
    if "layout" in inspect.signature(render_session).parameters:
        kw["layout"] = layout
    elif layout != "arc":
        raise ValueError(f"render_session has no layout parameter: cannot render a {layout!r} rig")
    folder = work / f"moving-{scenario}-{layout}{cameras}-{width}x{height}-{timestamps}ts"
    return render_session(
        scenario,
        folder,
        cameras=cameras,
        timestamps=timestamps,
        width=width,
        height=height,
        fps=RENDER_FPS,
        **kw,
    )


def candidate_terms(session: Any, timestamp: int, folder: Path, config: Any, out: Path) -> dict[str, float]:
    """Every candidate proxy rule for the held-out cloud in `folder` scored in its camera's view at
    `timestamp` (its own task's, or a later one's for a skipped task): the rule in use (`consistent`), the
    same share after a per-channel gain fitted over the rendered pixels, the photometric error inside the
    mask and over every rendered pixel, the old product iou * (1 - photometric) and two F-like mixes with
    the recall. A diagnosis kept in the report so that the choice can be checked, not tuned, on scenes that
    took no part in it."""
    from edgerecon.tasks.recon import holdout as ho

    cloud = ho.read_holdout(folder)
    cam, image, mask = ho.eval_view(session, timestamp, cloud.camera, config, out, cloud.people)
    sil, colour = ho.splat(cloud.xyz, cloud.bgr, cam, voxel=cloud.voxel)
    vs = ho.score_view(cloud.xyz, cloud.bgr, cam, image, mask, voxel=cloud.voxel)
    ren, img = colour[sil].astype(np.float64), image[sil].astype(np.float64)
    gain = np.clip((ren * img).sum(0) / np.maximum((ren * ren).sum(0), 1e-9), 0.5, 2.0)
    gained = ho.photo_consistent_share(np.clip(ren * gain, 0, 255), img) if len(ren) else 0.0
    diff = np.abs(ren - img).mean(axis=1) / 255.0 if len(ren) else np.ones(1)

    def f_mix(a: float, b: float) -> float:
        return 2 * a * b / (a + b) if a + b > 0 else 0.0

    return {
        "consistent": vs.consistent,
        "consistent_gain": gained,
        "one_minus_photometric": 1.0 - vs.photometric,
        "one_minus_photometric_all": 1.0 - float(diff.mean()),
        "iou_x_photometric": vs.iou * (1.0 - vs.photometric),
        "f_consistent_recall": f_mix(vs.consistent, vs.recall),
        "f_gain_recall": f_mix(gained, vs.recall),
    }


CANDIDATES = (
    "consistent",
    "consistent_gain",
    "one_minus_photometric",
    "one_minus_photometric_all",
    "iou_x_photometric",
    "f_consistent_recall",
    "f_gain_recall",
)


def bench_proxy(
    work: Path,
    config: Any,
    scenes=CORR_SCENES + CORR_VALIDATION_SCENES,
    timestamps=CORR_TIMESTAMPS,
    ratios=CORR_RATIOS,
) -> dict:
    """On moving rendered scenes, per (scene, timestamp, r): the held-out proxy of the task's record, the
    foreground F (the task's foreground cloud against `gt_actors`) and the whole-scene F (cloud against
    `gt`), at the session's tau and at a person-scale tau; and for skipped tasks, the proxy of the cloud of
    s - k scored against s's view (`holdout.score_holdout`) beside its F against s's exact geometry.
    Returns the rows, Pearson's r over them and `foreground_fscore_vs_gt_at_r1` of the first scene."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.quality import default_tau, fscore, reference_cloud
    from edgerecon.tasks.recon.holdout import read_holdout, score_holdout
    from edgerecon.tasks.recon.reconstruct import reconstruct_task_safe

    rows: list[dict[str, Any]] = []
    stale: list[dict[str, Any]] = []
    scenes_out: dict[str, Any] = {}
    for scenario, layout, n_cams in scenes:
        name = f"{scenario}-{layout}{n_cams}"
        try:
            manifest = _render_moving(work, scenario, layout, *CORR_SIZE, RENDER_TIMESTAMPS, n_cams)
        except (TypeError, ValueError) as exc:
            scenes_out[name] = {"status": "skipped", "reason": str(exc)}
            continue
        session = CaptureSession.open(manifest)
        actors = Path(session.root) / "gt_actors"
        if not actors.is_dir():
            scenes_out[name] = {"status": "skipped", "reason": f"{actors} is absent (an older renderer)"}
            continue
        tau = default_tau(session)
        fine = tau / 4  # ~ the ground truth's 25 mm spacing: a person-scale threshold
        out = work / f"proxy-{name}"
        recs: dict[tuple[int, float], Any] = {}
        for ts in timestamps:
            for r in ratios:
                rec = reconstruct_task_safe(session, ts, r, out, config=config)
                recs[ts, r] = rec
                row: dict[str, Any] = {
                    "scene": name,
                    "timestamp": ts,
                    "r": r,
                    "status": rec.status,
                    "method": rec.details.get("method"),
                    "total_s": round(float(rec.stages.get("total_s", 0.0)), 3),
                }
                hold = rec.details.get("holdout") if rec.status == "ok" else None
                fg = foreground_points(rec, session, config, out)
                if rec.status == "ok":
                    row["fscore"] = fscore(rec.cloud, reference_cloud(session, ts), tau).fscore
                if fg is not None:
                    ref = actors / f"{ts:06d}.ply"
                    f_fg = fscore(fg[0], ref, tau)
                    row.update(fg_fscore=f_fg.fscore, fg_precision=f_fg.precision, fg_recall=f_fg.recall)
                    row["fg_fscore_fine"] = fscore(fg[0], ref, fine).fscore
                if isinstance(hold, dict):
                    row.update(
                        proxy=hold.get("proxy"),
                        iou=hold.get("iou"),
                        photometric=hold.get("photometric"),
                        recall=hold.get("recall"),
                        precision=hold.get("precision"),
                        camera=hold.get("camera"),
                    )
                    if (_task_folder(rec) / "holdout.npz").is_file():
                        row["candidates"] = candidate_terms(session, ts, _task_folder(rec), config, out)
                rows.append(row)
                logger.info("proxy %s: %s", name, row)
        # skipped tasks: the cloud of t stands in for t + k
        for (ts, r), rec in recs.items():
            if rec.status != "ok" or not (_task_folder(rec) / "holdout.npz").is_file():
                continue
            held = read_holdout(_task_folder(rec))
            fg = foreground_points(rec, session, config, out)
            for k in CORR_STALE_OFFSETS:
                s_ts = ts + k
                if s_ts not in session.timestamps:
                    continue
                vs = score_holdout(session, s_ts, held, config, out)
                row = {
                    "scene": name,
                    "cloud_of": ts,
                    "timestamp": s_ts,
                    "r": r,
                    "proxy": vs.proxy,
                    "iou": vs.iou,
                    "photometric": vs.photometric,
                    "recall": vs.recall,
                    "precision": vs.precision,
                    "candidates": candidate_terms(session, s_ts, _task_folder(rec), config, out),
                    "fscore": fscore(rec.cloud, reference_cloud(session, s_ts), tau).fscore,
                }
                if fg is not None:
                    row["fg_fscore"] = fscore(fg[0], actors / f"{s_ts:06d}.ply", tau).fscore
                    row["fg_fscore_fine"] = fscore(fg[0], actors / f"{s_ts:06d}.ply", fine).fscore
                stale.append(row)
        at1 = [x for x in rows if x["scene"] == name and x["r"] == 1.0]
        scenes_out[name] = {
            "image_size": list(CORR_SIZE),
            "cameras": len(session.cameras),
            "tau": tau,
            "tau_fine": fine,
            "methods": sorted({str(x["method"]) for x in at1}),
            "foreground_fscore_vs_gt_at_r1": _mean_of(at1, "fg_fscore"),
            "foreground_fscore_fine_at_r1": _mean_of(at1, "fg_fscore_fine"),
            "fscore_vs_gt_at_r1": _mean_of(at1, "fscore"),
            "holdout_iou_at_r1": _mean_of(at1, "iou"),
        }

    def corr(data: list[dict[str, Any]], key: str, term: str = "proxy") -> float | None:
        pairs = [(x[term], x[key]) for x in data if x.get(term) is not None and x.get(key) is not None]
        return _pearson([p for p, _ in pairs], [f for _, f in pairs]) if pairs else None

    def components(data: list[dict[str, Any]]) -> dict[str, Any]:
        """Pearson's r of each term of the proxy against the actors' F (session tau, person-scale tau),
        per scene and over all: which term carries the signal where (a diagnosis, not a figure to tune
        the proxy on: 9 tasks a scene)."""
        out: dict[str, Any] = {}
        for scene in [*sorted({x["scene"] for x in data}), None]:
            sel = [
                dict(x, one_minus_photometric=1.0 - x["photometric"])
                for x in data
                if x.get("photometric") is not None and (scene is None or x["scene"] == scene)
            ]
            out[scene or "all"] = {
                f"{term}_vs_{key}": corr(sel, key, term)
                for term in ("proxy", "iou", "recall", "one_minus_photometric")
                for key in ("fg_fscore", "fg_fscore_fine")
            }
        return out

    chosen_on = {f"{sc}-{lay}{n}" for sc, lay, n in CORR_SCENES}

    def candidates(data: list[dict[str, Any]]) -> dict[str, Any]:
        """Each candidate rule's Pearson's r against the actors' F, on the scenes it was chosen on, on the
        others (out of sample), over all, and per scene."""
        flat = [dict(x, **x["candidates"]) for x in data if x.get("candidates")]
        groups = {
            "chosen_on": [x for x in flat if x["scene"] in chosen_on],
            "validation": [x for x in flat if x["scene"] not in chosen_on],
            "all": flat,
        }
        groups.update({x: [y for y in flat if y["scene"] == x] for x in sorted({y["scene"] for y in flat})})
        return {
            term: {
                key: {g: corr(sel, key, term) for g, sel in groups.items()}
                for key in ("fg_fscore", "fg_fscore_fine")
            }
            for term in CANDIDATES
        }

    def per_method(data: list[dict[str, Any]]) -> dict[str, Any]:
        """Within each method, what the actors' F follows (its precision or its recall against the exact
        geometry) and what the proxy and the held-out view's silhouette recall follow: the diagnosis of
        why one rule cannot track F over both methods (stereo's F falls with the surface no two cameras
        see, which no single held-out view shows missing; the hull's with its fat phantom volume)."""
        out: dict[str, Any] = {}
        for method in sorted({str(x.get("method")) for x in data}):
            sel = [x for x in data if str(x.get("method")) == method and x.get("fg_recall") is not None]
            out[method] = {
                "tasks": len(sel),
                "fg_fscore_vs_fg_precision": corr(sel, "fg_fscore", "fg_precision"),
                "fg_fscore_vs_fg_recall": corr(sel, "fg_fscore", "fg_recall"),
                "proxy_vs_fg_fscore": corr(sel, "fg_fscore"),
                "holdout_recall_vs_fg_recall": corr(sel, "fg_recall", "recall"),
                "holdout_precision_vs_fg_precision": corr(sel, "fg_precision", "precision"),
                "proxy_mean": _mean_of(sel, "proxy"),
                "fg_fscore_mean": _mean_of(sel, "fg_fscore"),
            }
        return out

    validation = [x for x in rows if x["scene"] not in chosen_on]
    return {
        "scenes": scenes_out,
        "rule": "Pearson's r of the record's held-out proxy (the photo-consistent share of the rendered "
        "pixels, `holdout.score_view`) against the F-score of the actors against exact geometry, "
        "over scenes x timestamps x ratios; `with_skipped` adds skipped tasks scored on the stale "
        "cloud of an earlier task (window_proxy's rule); `validation`: the scenes that took no part "
        "in choosing the rule",
        "chosen_on": sorted(chosen_on),
        "proxy_vs_fscore_correlation": corr(rows, "fg_fscore"),
        "proxy_vs_fscore_correlation_validation": corr(validation, "fg_fscore"),
        "candidates": {"tasks": candidates(rows), "with_skipped": candidates(rows + stale)},
        "proxy_vs_fscore_correlation_detail": {
            "validation_foreground_tau": corr(validation, "fg_fscore"),
            "validation_foreground_fine_tau": corr(validation, "fg_fscore_fine"),
            "foreground_tau": corr(rows, "fg_fscore"),
            "foreground_fine_tau": corr(rows, "fg_fscore_fine"),
            "whole_scene_tau": corr(rows, "fscore"),
            "with_skipped_foreground_tau": corr(rows + stale, "fg_fscore"),
            "with_skipped_foreground_fine_tau": corr(rows + stale, "fg_fscore_fine"),
            "with_skipped_whole_scene_tau": corr(rows + stale, "fscore"),
            "tasks": len(rows),
            "skipped_pairs": len(stale),
        },
        "proxy_terms_vs_fscore": {"tasks": components(rows), "with_skipped": components(rows + stale)},
        "per_method": per_method(rows),
        "target_correlation": 0.8,
        "rows": rows,
        "skipped_rows": stale,
    }


def _mean_of(rows: list[dict[str, Any]], key: str) -> float | None:
    vals = [float(x[key]) for x in rows if x.get(key) is not None]
    return float(np.mean(vals)) if vals else None


# ---------------------------------------------------------------------------------------------- real
def bench_real(
    work: Path, ratios: tuple[float, ...], staleness_at: tuple[int, ...], timestamp: int, config: Any = None
) -> dict:
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.quality import default_tau, fscore, fscore_prepared, prepare, tau_rule
    from edgerecon.tasks.recon.reconstruct import reconstruct_task_safe

    session = CaptureSession.open(SHARED_DATA / "pose2sim_single")
    out = work / "pose2sim_single"
    tau = default_tau(session)
    recs = {
        r: reconstruct_task_safe(session, timestamp, r, out, config=config)
        for r in sorted(ratios, reverse=True)
    }
    gold = recs[1.0]
    if gold.status != "ok":
        return {
            "status": "failed",
            "reason": f"golden r = 1 reconstruction failed: {gold.reason}",
            "per_ratio": [_entry(rec) for rec in recs.values()],
        }
    per_ratio = []
    nexts = {}
    for r, rec in recs.items():
        score = fscore(rec.cloud, gold.cloud, tau).fscore if rec.status == "ok" else 0.0
        per_ratio.append(_entry(rec, score))
        # The next timestamp at the same r: what a task costs once per-r caches (the static background of
        # "split" mode) exist, i.e. every task of a session but its first.
        nxt = nexts[r] = reconstruct_task_safe(session, timestamp + 1, r, out, config=config)
        per_ratio[-1]["steady_total_s"] = nxt.stages.get("total_s") if nxt.status == "ok" else None
        per_ratio[-1]["steady_stages"] = {k: round(float(v), 4) for k, v in nxt.stages.items()}
        logger.info("pose2sim r=%g: %s", r, per_ratio[-1])
    fit_scene = fit_quality_vs_ratio([e["r"] for e in per_ratio], [e["fscore"] for e in per_ratio])
    fit = _foreground_fit(session, config, out, tau, {timestamp: recs, timestamp + 1: nexts})
    mine = prepare(gold.cloud, tau)
    stale = []
    for k in staleness_at:
        ts = timestamp + k
        if ts not in session.timestamps:
            continue
        ref = reconstruct_task_safe(session, ts, 1.0, out, config=config)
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
        "config_key": None if config is None else config.key(),
        "method": gold.details.get("method"),
        "per_ratio": per_ratio,
        "fit": fit,
        "fit_whole_scene": {
            **fit_scene,
            "rule": "the whole cloud (static background + people) of the first "
            "timestamp against its golden; the background steps with the ladder "
            "(static_background.background_ratio), not with r",
        },
        "staleness": stale,
        "time_share": _time_share(per_ratio),
    }


def _foreground_fit(
    session: Any, config: Any, out: Path, tau: float, recs: dict[int, dict[float, Any]]
) -> dict[str, Any]:
    """F(r) of the people: per timestamp the foreground cloud at each r (`foreground_points`) against the
    same timestamp's r = 1 foreground, at the session's tau; the concave fit on the mean over timestamps
    (the paper fits F(r) on averages over tasks, Fig. 8)."""
    from edgerecon.tasks.quality import fscore

    rows: dict[int, list[float]] = {}
    ratios = sorted(next(iter(recs.values())), reverse=True)
    for ts, by_r in recs.items():
        gold = foreground_points(by_r[1.0], session, config, out)
        if gold is None or len(gold[0]) == 0:
            continue
        fgs = {r: foreground_points(by_r[r], session, config, out) for r in ratios}
        rows[ts] = [
            fscore(fgs[r][0], gold[0], tau).fscore if fgs[r] is not None and len(fgs[r][0]) else 0.0
            for r in ratios
        ]
    if not rows:
        return {"status": "failed", "reason": "no foreground cloud at r = 1"}
    mean = np.mean(list(rows.values()), axis=0)
    return {
        **fit_quality_vs_ratio(list(ratios), [float(v) for v in mean]),
        "rule": "the people only (each cloud less the cached static background) against the r = 1 "
        "foreground of the same timestamp, mean over the timestamps",
        "ratios": list(ratios),
        "mean_fscore": [round(float(v), 4) for v in mean],
        "per_timestamp": {str(ts): [round(v, 4) for v in row] for ts, row in rows.items()},
    }


def person_extent(xyz: np.ndarray, up: int = 2) -> dict[str, float]:
    """The vertical extent of a foreground cloud (Qualisys world frame: z up, metres): robust ends (the
    0.5 and 99.5 percentiles, so a few stray voxels do not count) and the raw ones."""
    z = np.asarray(xyz, np.float64)[:, up]
    lo, hi = np.percentile(z, [0.5, 99.5])
    return {
        "height_m": float(hi - lo),
        "z_low": float(lo),
        "z_high": float(hi),
        "raw_height_m": float(z.max() - z.min()),
        "points": len(z),
    }


def plot_person(xyz: np.ndarray, bgr: np.ndarray, path: Path, title: str) -> Path:
    """Top (x-y) and side (x-z, y-z) views of a foreground cloud, in its own colours."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rgb = np.asarray(bgr, np.float64)[:, ::-1] / 255.0
    order = np.argsort(xyz[:, 2])  # higher points drawn last in the top view
    fig, axes = plt.subplots(1, 3, figsize=(13, 5))
    views = (
        ("top view (x-y)", 0, 1, order),
        ("side view (x-z)", 0, 2, np.argsort(-xyz[:, 1])),
        ("side view (y-z)", 1, 2, np.argsort(xyz[:, 0])),
    )
    for ax, (name, i, j, o) in zip(axes, views, strict=True):
        ax.scatter(xyz[o, i], xyz[o, j], c=rgb[o], s=1.5, marker=".", linewidths=0)
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
        ax.grid(True, lw=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def bench_real_holdout(
    work: Path,
    config: Any,
    timestamps: tuple[int, ...] = HOLDOUT_TIMESTAMPS,
    person_ts: int = PERSON_TIMESTAMP,
) -> dict:
    """pose2sim at r = 1 with the held-out score on: per timestamp the held-out camera's IoU, photometric
    error and proxy (from the task's record); their mean over the timestamps with a person in the held-out
    view; per camera; the person's height from the foreground cloud of `person_ts`, and its picture."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.recon.reconstruct import reconstruct_task_safe

    session = CaptureSession.open(SHARED_DATA / "pose2sim_single")
    out = work / "pose2sim_single"
    per_ts = []
    heights = []
    for ts in timestamps:
        rec = reconstruct_task_safe(session, ts, 1.0, out, config=config)
        e: dict[str, Any] = {
            "timestamp": ts,
            "status": rec.status,
            "reason": rec.reason,
            "method": rec.details.get("method"),
            "stages": {k: round(float(v), 3) for k, v in rec.stages.items()},
        }
        hold = rec.details.get("holdout") if rec.status == "ok" else None
        if isinstance(hold, dict):
            e.update(
                {
                    k: hold.get(k)
                    for k in (
                        "camera",
                        "iou",
                        "photometric",
                        "proxy",
                        "precision",
                        "recall",
                        "mask_px",
                        "rendered_px",
                    )
                }
            )
        fg = foreground_points(rec, session, config, out)
        if fg is not None and len(fg[0]):
            ext = person_extent(fg[0])
            e["height_m"] = ext["height_m"]
            heights.append(ext["height_m"])
            if ts == person_ts:
                picture = plot_person(
                    fg[0],
                    fg[1],
                    RESULTS / "pose2sim_person.png",
                    f"pose2sim_single timestamp {ts}, r = 1, method {e['method']}: "
                    f"foreground cloud ({ext['points']} points, height "
                    f"{ext['height_m']:.2f} m)",
                )
                e["picture"] = picture.name
                e["extent"] = ext
        per_ts.append(e)
        logger.info("pose2sim holdout ts=%d: %s", ts, e)
    # "a person in view": the held-out camera's foreground mask is not empty
    scored = [e for e in per_ts if e.get("iou") is not None and (e.get("mask_px") or 0) > 0]
    cams = sorted({str(e["camera"]) for e in scored})
    person = next((e for e in per_ts if e.get("timestamp") == person_ts), None)
    result: dict[str, Any] = {
        "ratio": 1.0,
        "timestamps": list(timestamps),
        "scored_timestamps": len(scored),
        "cameras_left_out": cams,
        "holdout_iou_at_r1": _mean_of(scored, "iou"),
        "holdout_photometric_at_r1": _mean_of(scored, "photometric"),
        "holdout_proxy_at_r1": _mean_of(scored, "proxy"),
        "holdout_iou_per_camera": {c: _mean_of([e for e in scored if e["camera"] == c], "iou") for c in cams},
        "target_iou": 0.7,
        "person_height_m": None,
        "person_height_rule": "z (Qualisys up axis) extent of the foreground cloud, 0.5-99.5 percentiles",
        "person_height_median_over_timestamps_m": float(np.median(heights)) if heights else None,
        "target_height_m": [1.5, 2.0],
        "per_timestamp": per_ts,
    }
    if person is None:  # the picture's timestamp is not among the scored ones: reconstruct it too
        rec = reconstruct_task_safe(session, person_ts, 1.0, out, config=config)
        fg = foreground_points(rec, session, config, out)
        ext = person_extent(fg[0]) if fg is not None and len(fg[0]) else None
        if fg is not None and ext is not None:
            plot_person(
                fg[0],
                fg[1],
                RESULTS / "pose2sim_person.png",
                f"pose2sim_single timestamp {person_ts}, r = 1: foreground cloud ({ext['points']} "
                f"points, height {ext['height_m']:.2f} m)",
            )
    else:
        ext = person.get("extent")
    if ext is not None:
        result.update(
            person_height_m=ext["height_m"],
            person_timestamp=person_ts,
            person_extent=ext,
            picture="pose2sim_person.png",
        )
    else:
        result["person_height_reason"] = "no foreground cloud written beside the task's cloud"
    return result


# ---------------------------------------------------------------------------------------------- timing
def bench_time_r05(work: Path, new: Any, today: Any, r: float = 0.5) -> dict:
    """Per-task time at r = 0.5, stages apart, of the new pipeline and today's, in the same run: on
    pose2sim (540x960) and on a rendered 5 x 1920x1080 walk. Each configuration reconstructs one task first
    (its per-r caches: the static background) and the next one is timed (the steady state)."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.recon.reconstruct import reconstruct_task_safe

    sessions: dict[str, Any] = {}
    if (SHARED_DATA / "pose2sim_single").is_dir():
        sessions["pose2sim_single"] = (CaptureSession.open(SHARED_DATA / "pose2sim_single"), (40, 41))
    # 5 frames at 1 fps of the walk out: the walker leaves the median background of so few frames
    sessions["rendered_1920x1080"] = (
        CaptureSession.open(_render_moving(work, "walk", "arc", 1920, 1080, 5)),
        (1, 2),
    )
    out: dict[str, Any] = {"r": r, "rule": "the second of two tasks at the same r (background cached)"}
    for name, (session, (warm, timed)) in sessions.items():
        row: dict[str, Any] = {
            "image_size": [
                session.camera(session.camera_ids[0], r).width,
                session.camera(session.camera_ids[0], r).height,
            ],
            "cameras": len(session.cameras),
        }
        for label, cfg in (("new", new), ("today_stereo", today)):
            if cfg is None:
                row[label] = {"status": "missing"}
                continue
            folder = work / f"time-{name}-{label}"
            first = reconstruct_task_safe(session, warm, r, folder, config=cfg)
            rec = reconstruct_task_safe(session, timed, r, folder, config=cfg)
            row[label] = {
                **_entry(rec),
                "timestamp": timed,
                "config_key": cfg.key(),
                "first_task_total_s": first.stages.get("total_s"),
            }
            logger.info("time r=%g %s %s: %s", r, name, label, row[label])
        if "stages" in row.get("new", {}) and "stages" in row.get("today_stereo", {}):
            row["new_over_today"] = round(
                row["new"]["stages"].get("total_s", 0.0)
                / max(row["today_stereo"]["stages"].get("total_s", 1e-9), 1e-9),
                3,
            )
        out[name] = row
    return out


def bench_1080p(work: Path, scenario: str) -> dict:
    """5 cameras at 1920x1080, r = 1, two timestamps: the default pipeline's first task (which builds the
    static background once per r in "split" mode), its second task (background reused: the steady state),
    and the second task again with the "full" preset (every task from scratch, as the paper's pipeline)."""
    from dataclasses import replace

    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.quality import default_tau, fscore, reference_cloud
    from edgerecon.tasks.recon.reconstruct import RECON_PRESETS, reconstruct_task_safe
    from edgerecon.tasks.render.session import render_session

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


PARTS = ("rendered", "rendered_1080p", "real", "holdout", "proxy", "time", "still", "masks")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=None, help="folder for task outputs (default: a temp folder)")
    p.add_argument("--fresh", action="store_true", help="delete the work folder first")
    p.add_argument("--scenario", default="walk")
    p.add_argument("--skip", default="", help=f"comma-separated parts to skip: {','.join(PARTS)}")
    p.add_argument("--merge", action="store_true", help="keep the parts of the existing report not rerun")
    p.add_argument("--staleness-at", default=",".join(map(str, STALENESS_AT)))
    args, _ = p.parse_known_args(argv)  # `python -m benchmarks reconstruction` passes its own name
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    skip = set(filter(None, args.skip.split(",")))
    work = args.work or Path(tempfile.mkdtemp(prefix="edgerecon-bench-recon-"))
    if args.fresh and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    new, today, missing = configs()
    config = new if new is not None else None  # the parts of today's report, now with the new method
    # The machine is shared: the load average says how much other work ran beside each part.
    report: dict[str, Any] = {
        "work": str(work),
        "load_avg_1min": {"start": os.getloadavg()[0]},
        "config": {
            "new": None if new is None else _describe(new),
            "today": _describe(today),
            "missing": missing,
        },
    }
    t0 = time.perf_counter()
    part_s: dict[str, float] = {}
    old_file = RESULTS / "reconstruction.json"
    old = json.loads(old_file.read_text()) if args.merge and old_file.is_file() else None

    def publish() -> None:
        """Write the report as it stands (after every part: a part cut short keeps the ones before it)."""
        out = {**report, "part_s": part_s, "wall_s": round(time.perf_counter() - t0, 1)}
        if old is not None:
            kept = {k: v for k, v in old.items() if k not in out and k not in ("machine", "merged")}
            loads = {**old.get("load_avg_1min", {}), **out["load_avg_1min"]}
            out = {**kept, **out, "load_avg_1min": loads, "merged": sorted(kept)}
        write_report("reconstruction", out)

    def timed(name: str, fn: Any, *a: Any) -> Any:
        t = time.perf_counter()
        try:
            res = fn(*a)
        except Exception as exc:  # one part's failure is reported; the other parts still run
            logger.exception("part %s failed", name)
            res = {"status": "error", "error": f"{type(exc).__name__}: {exc}"}
        part_s[name] = round(time.perf_counter() - t, 1)
        report["load_avg_1min"][f"after_{name}"] = os.getloadavg()[0]
        return res

    real_ok = (SHARED_DATA / "pose2sim_single").is_dir()
    # Issue 20's figures (benchmarks/still.py): the frozen scene on both rigs, the person masks' cost.
    from benchmarks.still import bench_masks, bench_still

    if "still" not in skip:
        report["still"] = timed("still", bench_still, work, config, RESULTS)
        publish()
    if "masks" not in skip:
        report["masks"] = (
            timed("masks", bench_masks, SHARED_DATA / "pose2sim_single")
            if real_ok
            else {"status": "skipped", "reason": "pose2sim_single is absent"}
        )
        publish()
    # Issue 9's figures first; `real` then reuses the r = 1 tasks of `holdout` (same folder, same config).
    if "holdout" not in skip:
        if not real_ok:
            pose = {"status": "skipped", "reason": "pose2sim_single is absent"}
        elif new is None:
            pose = {"status": "missing", "reason": missing}
        else:
            pose = timed("holdout", bench_real_holdout, work, new)
        report.setdefault("real", {})["pose2sim_single"] = pose
        publish()
    if "proxy" not in skip:
        if new is None:
            report["proxy_vs_fscore_correlation"] = None
            report["proxy"] = {"status": "missing", "reason": missing}
        else:
            px = timed("proxy", bench_proxy, work, new)
            report["proxy"] = px
            report["proxy_vs_fscore_correlation"] = px.get("proxy_vs_fscore_correlation")
        publish()
    if "time" not in skip:
        report["time_r05"] = timed("time", bench_time_r05, work, new, today)
        publish()
    if "real" not in skip:
        if real_ok:
            at = tuple(int(v) for v in args.staleness_at.split(",") if v)
            real = timed("real", bench_real, work, RATIOS_REAL, at, 0, config)
        else:
            real = {"status": "skipped", "reason": f"{SHARED_DATA / 'pose2sim_single'} is absent"}
        report["real"] = {
            **real,
            **(
                {"pose2sim_single": report["real"]["pose2sim_single"]}
                if "pose2sim_single" in report.get("real", {})
                else {}
            ),
        }
        publish()
    if "rendered" not in skip:
        report["rendered"] = timed(
            "rendered", bench_rendered, work, args.scenario, 1280, 720, RATIOS_RENDERED, config
        )
        px = report.get("proxy") or {}
        scene = next(iter(px.get("scenes", {})), None)
        report["rendered"].update(
            foreground_fscore_vs_gt_at_r1=px["scenes"][scene].get("foreground_fscore_vs_gt_at_r1")
            if scene
            else None,
            foreground_scene=scene,
            target_foreground_fscore=0.9,
        )
        publish()
    if "rendered_1080p" not in skip:
        report["rendered_1080p"] = timed("rendered_1080p", bench_1080p, work, args.scenario)
        publish()


def _describe(config: Any) -> dict[str, Any]:
    from edgerecon.tasks.recon.reconstruct import preset_name

    return {
        "key": config.key(),
        "preset": preset_name(config),
        "method": getattr(config, "method", "stereo"),
        "holdout": getattr(config, "holdout", False),
        "sparse": config.sparse,
        "foreground": config.foreground,
    }


if __name__ == "__main__":
    main()
