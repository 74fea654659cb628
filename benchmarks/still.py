"""Issue 20's parts of the reconstruction benchmark (`benchmarks/reconstruction.py` runs them as `still` and
`masks`): everyone in the scene.

- `still`: the frozen rendered scene, built as a new user would (`edgerecon render walk S --layout surround
  --cameras 4 --timestamps 30 --width 640 --height 360`, then every frame of every camera, `gt/` and
  `gt_actors/` replaced by timestamp 25's: `freeze_session`), on the surround rig and on the default arc; its
  task at timestamp 25 reconstructed at r = 1; `actor_recall_5cm`, the share of the exact actor points
  (`gt_actors`) with a cloud point within 5 cm (target >= 0.8 on both), the cloud's precision against the
  exact scene at 5 cm beside it, and a picture of the surround's person (`results/still_surround.png`, top
  and side views of the cloud within 1 m of the actor).
- `masks`: the person segmenter (`tasks/recon/person_masks.py`) on pose2sim_single's 1088x1920 / 1080x1920
  frames, one core: ms per frame, and what it installs (`install_mb`).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

STILL_TIMESTAMP = 25
STILL_LAYOUTS = (("surround", 4), ("arc", 5))
TARGET_RECALL = 0.8
RECALL_TAU = 0.05  # metres


def _cloud(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(path))
    xyz = np.asarray(pc.points, np.float64)
    bgr = np.clip(np.asarray(pc.colors)[:, ::-1] * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return xyz, bgr


def bench_still(work: Path, config: Any, results: Path) -> dict[str, Any]:
    """The frozen scene on both rigs (module docstring)."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.recon.reconstruct import reconstruct_task_safe
    from edgerecon.tasks.render.session import freeze_session, render_session
    from scipy.spatial import cKDTree

    from benchmarks.reconstruction import plot_person

    out: dict[str, Any] = {
        "recipe": "render walk, 640x360, 30 timestamps at 25 fps; every frame (and gt/, gt_actors/) replaced "
        f"by timestamp {STILL_TIMESTAMP}'s; its task at r = 1",
        "tau_m": RECALL_TAU,
        "target_actor_recall": TARGET_RECALL,
    }
    for layout, cameras in STILL_LAYOUTS:
        src = render_session(
            "walk",
            work / f"still-src-{layout}",
            cameras=cameras,
            timestamps=30,
            width=640,
            height=360,
            layout=layout,
        )
        frozen = work / f"still-{layout}"
        manifest = frozen / "session.toml"
        if not manifest.is_file():
            manifest = freeze_session(src, frozen, STILL_TIMESTAMP)
        session = CaptureSession.open(manifest)
        t = time.perf_counter()
        rec = reconstruct_task_safe(session, STILL_TIMESTAMP, 1.0, frozen / "out", config=config)
        row: dict[str, Any] = {
            "cameras": cameras,
            "status": rec.status,
            "reason": rec.reason,
            "method": rec.details.get("method"),
            "points": rec.points,
            "seconds": round(time.perf_counter() - t, 2),
            "background": {
                k: rec.details.get("background", {}).get(k) for k in ("points", "build_s", "note")
            },
        }
        if rec.status == "ok":
            xyz, bgr = _cloud(rec.cloud)
            actor, _ = _cloud(frozen / "gt_actors" / f"{STILL_TIMESTAMP:06d}.ply")
            scene, _ = _cloud(frozen / "gt" / f"{STILL_TIMESTAMP:06d}.ply")
            near, _ = cKDTree(xyz).query(actor, k=1)
            prec, _ = cKDTree(scene).query(xyz, k=1)
            row["actor_recall_5cm"] = round(float(np.mean(near < RECALL_TAU)), 4)
            row["precision_5cm"] = round(float(np.mean(prec < RECALL_TAU)), 4)
            if layout == "surround":
                centre = actor.mean(axis=0)
                around = np.linalg.norm((xyz - centre)[:, [0, 2]], axis=1) < 1.0  # y is up here
                pic = plot_person(
                    xyz[around][:, [0, 2, 1]] * [1, -1, 1],  # to z up for the picture's side views
                    bgr[around],
                    results / "still_surround.png",
                    f"frozen walk on the surround rig (4 cameras, 640x360, r = 1): the cloud within 1 m of "
                    f"the person who keeps still; actor recall at 5 cm {row['actor_recall_5cm']:.2f}",
                )
                row["picture"] = pic.name
        else:
            row["actor_recall_5cm"] = 0.0
        row["meets_target"] = row["actor_recall_5cm"] >= TARGET_RECALL
        out[layout] = row
        logger.info("still %s: %s", layout, row)
    return out


def bench_masks(data: Path, frames: tuple[int, ...] = (0, 25, 50, 75)) -> dict[str, Any]:
    """The person segmenter on one core over `frames` of every pose2sim_single camera: ms per frame (mean,
    max over frames of the best of 3 runs), the mask's share of the frame, and the installed files' MB."""
    import cv2
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.recon import person_masks as pm

    seg = pm.default_segmenter()
    if seg is None:
        return {"status": "skipped", "reason": f"no person-segmentation model at {pm.model_path()}"}
    folder = pm.model_path().parent
    files = [p for p in folder.iterdir() if p.is_file()]
    session = CaptureSession.open(data)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        ms, share, sizes = [], [], set()
        for cid in session.camera_ids:
            for ts in frames:
                img = session.frame(cid, ts, 1.0)
                sizes.add(f"{img.shape[1]}x{img.shape[0]}")
                runs = []
                for _ in range(3):
                    t = time.perf_counter()
                    m = seg.masks(img)
                    runs.append(1000.0 * (time.perf_counter() - t))
                ms.append(min(runs))
                share.append(float(m.mean()))
    finally:
        cv2.setNumThreads(threads)
    return {
        "segmenter": seg.name,
        "frames": len(ms),
        "frame_sizes": sorted(sizes),
        "threads": 1,
        "ms_per_frame_1088x1920": round(float(np.mean(ms)), 2),
        "ms_per_frame_max": round(float(np.max(ms)), 2),
        "target_ms": 30.0,
        "mask_share_mean": round(float(np.mean(share)), 4),
        "install_mb": round(sum(p.stat().st_size for p in files) / 1e6, 3),
        "installed_files": sorted(p.name for p in files),
        "download_mb_at_setup": "the mediapipe wheel (about 35.7 MB), read and deleted, never installed",
    }
