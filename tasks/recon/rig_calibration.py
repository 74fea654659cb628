"""Calibrate a static rig whose poses are unknown: pycolmap incremental mapping on the frames of all cameras
at one or a few timestamps, then the same poses serve every task (the rig does not move).

Scale and frame convention of the result: the world frame is the first camera's frame (its R = I, t = 0)
and lengths are in units of the distance between the first two cameras' centres (that distance is 1).
SfM alone cannot know metres; multiply every t by the real baseline to get them.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from edgerecon.tasks.capture.camera import Camera
from edgerecon.tasks.capture.session import CaptureSession
from edgerecon.tasks.errors import CalibrationError, ReconstructionFailed

logger = logging.getLogger(__name__)


def _write_images(session: CaptureSession, timestamps: list[int], img_dir: Path) -> list[tuple[str, str]]:
    """Frames as `<camera>/<timestamp:06d>.png` after the same checks as a reconstruction task."""
    from edgerecon.tasks.recon.reconstruct import RECON_PRESETS, load_task

    names = []
    for ts in timestamps:
        task = load_task(session, ts, 1.0, RECON_PRESETS["default"])
        for cid, img in task.images.items():
            (img_dir / cid).mkdir(parents=True, exist_ok=True)
            name = f"{cid}/{ts:06d}.png"
            cv2.imwrite(str(img_dir / name), img)
            names.append((cid, name))
    return names


def _initial_model(session: CaptureSession, names: list[tuple[str, str]]):
    """A pycolmap model with the session's intrinsics (one camera per rig camera) and unposed images."""
    import pycolmap
    from edgerecon.tasks.recon.sparse import colmap_camera

    rec = pycolmap.Reconstruction()
    cam_ids = {}
    for k, cam in enumerate(session.cameras, start=1):
        rec.add_camera_with_trivial_rig(colmap_camera(cam, k))
        cam_ids[cam.id] = k
    for image_id, (cid, name) in enumerate(names, start=1):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=cam_ids[cid], image_id=image_id))
    return rec, cam_ids


def normalise_rig(cameras: list[Camera]) -> list[Camera]:
    """Express the cameras in the first camera's frame, scaled so the first two centres are 1 apart."""
    if len(cameras) < 2:
        raise CalibrationError(f"need at least two cameras to fix the scale, got {len(cameras)}")
    R0, t0 = cameras[0].R, cameras[0].t
    moved = [(c.R @ R0.T, c.t - (c.R @ R0.T) @ t0) for c in cameras]
    c1 = -moved[1][0].T @ moved[1][1]
    scale = float(np.linalg.norm(c1))
    if scale <= 1e-12:
        raise CalibrationError(
            "the first two cameras share a centre: the scale is undefined", camera=cameras[1].id
        )
    return [
        Camera(c.id, c.K, c.dist, R, t / scale, c.width, c.height, c.source_file)
        for c, (R, t) in zip(cameras, moved, strict=True)
    ]


def calibrate_rig(
    session: CaptureSession,
    timestamps: list[int],
    out_dir: Path,
    *,
    refine_intrinsics: bool = False,
    num_threads: int = -1,
) -> list[Camera]:
    """Poses of every camera of `session` from incremental SfM on its frames at `timestamps`; intrinsics are
    the session's (refined only with `refine_intrinsics`). Writes `out_dir/rig_calibration/` (the COLMAP
    model and `cameras.json`, `Camera.to_dict` entries). Returns the cameras in session order, in the
    convention of this module's docstring. Raises ReconstructionFailed for unusable frames and
    CalibrationError when some camera does not register."""
    import pycolmap
    from edgerecon.tasks.recon.sparse import write_database

    if not timestamps:
        raise ValueError(f"{timestamps=} but expected at least one timestamp")
    work = Path(out_dir) / "rig_calibration"
    shutil.rmtree(work, ignore_errors=True)
    img_dir = work / "images"
    names = _write_images(session, list(timestamps), img_dir)
    rec0, cam_ids = _initial_model(session, names)
    database = work / "database.db"
    write_database(rec0, database)
    _match(database, img_dir, [n for _, n in names], num_threads)
    opts = _mapping_options(refine_intrinsics, num_threads)
    models = pycolmap.incremental_mapping(database, img_dir, work / "sparse", options=opts)
    if not models:
        raise ReconstructionFailed(
            int(timestamps[0]), "rig calibration registered no images", timestamps=list(timestamps)
        )
    model = max(models.values(), key=lambda m: m.num_reg_images())
    cams = [
        _registered(model, cam, cam_ids[cam.id], refine_intrinsics, work, len(names))
        for cam in session.cameras
    ]
    cams = normalise_rig(cams)
    (work / "cameras.json").write_text(json.dumps([c.to_dict() for c in cams], indent=1))
    logger.info(
        "rig calibration: %d/%d images registered, %d points",
        model.num_reg_images(),
        len(names),
        model.num_points3D(),
    )
    return cams


def _match(database: Path, img_dir: Path, image_names: list[str], num_threads: int) -> None:
    """SIFT features of the images into `database`, matched exhaustively (a rig has few views)."""
    import pycolmap

    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = num_threads
    pycolmap.extract_features(
        database, img_dir, image_names=image_names, extraction_options=ext, device=pycolmap.Device.cpu
    )
    pycolmap.match_exhaustive(database, device=pycolmap.Device.cpu)


def _mapping_options(refine_intrinsics: bool, num_threads: int) -> Any:
    """Incremental mapping for a rig: one model, intrinsics fixed unless refined, smaller seeds."""
    import pycolmap

    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = num_threads
    opts.multiple_models = False
    opts.ba_refine_focal_length = refine_intrinsics
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = refine_intrinsics
    # A rig has few views, often far apart: accept smaller seeds and registrations than photo collections.
    opts.mapper.init_min_num_inliers = 50
    opts.mapper.init_min_tri_angle = 8.0
    opts.mapper.abs_pose_min_num_inliers = 15
    opts.triangulation.ignore_two_view_tracks = False
    return opts


def _registered(
    model: Any, cam: Camera, colmap_id: int, refine_intrinsics: bool, work: Path, n_images: int
) -> Camera:
    """`cam` with its pose from the SfM model (its first registered image by name) and, when refined, the
    model's intrinsics; CalibrationError when none of its images registered."""
    regs = [im for im in model.images.values() if im.camera_id == colmap_id and im.has_pose]
    if not regs:
        raise CalibrationError(
            f"camera did not register in the SfM model ({model.num_reg_images()} of {n_images} images "
            f"registered)",
            camera=cam.id,
        )
    pose = sorted(regs, key=lambda im: im.name)[0].cam_from_world()
    K = cam.K
    if refine_intrinsics:
        K = model.cameras[colmap_id].calibration_matrix()
        K[0, 2] -= 0.5  # COLMAP pixel centres at +0.5
        K[1, 2] -= 0.5
    return Camera(
        cam.id,
        K,
        cam.dist,
        pose.rotation.matrix(),
        np.asarray(pose.translation),
        cam.width,
        cam.height,
        str(work / "cameras.json"),
    )
