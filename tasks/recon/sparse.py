"""Sparse stage: SIFT features and exhaustive matching among one task's images, then triangulation with
the camera poses held fixed. pycolmap's counterpart of openMVG's `ComputeStructureFromKnownPoses`
(paper Section 5.1: the rig's poses are known, only structure is computed).

Inputs are validated by the caller (`reconstruct.validate_task`) before anything reaches pycolmap: COLMAP
may abort the process on inputs it does not expect, and on a Dask worker that is a lost worker.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from edgerecon.tasks.capture.camera import Camera

logger = logging.getLogger(__name__)

# glog's minimum level for pycolmap (0 INFO, 1 WARNING, 2 ERROR): COLMAP narrates every SIFT extraction,
# match and triangulation at INFO (~90 lines a task). glog reads GLOG_minloglevel when pycolmap is first
# imported; the CLI sets it (WARNING unless -v) and worker processes inherit it (cluster.local.worker_env).
GLOG_LEVEL_ENV = "GLOG_minloglevel"
QUIET_GLOG_LEVEL = "1"


def apply_glog_level() -> None:
    """Give pycolmap's glog the level ``GLOG_minloglevel`` names now, also where pycolmap was imported
    before the variable was set (a worker that imported it while warming up)."""
    import pycolmap

    level = os.environ.get(GLOG_LEVEL_ENV)
    if level is not None and level.strip().lstrip("-").isdigit():
        pycolmap.logging.minloglevel = int(level)


@dataclass
class SparseResult:
    """Triangulated points (N, 3) in the world frame, their mean reprojection error in pixels, the number of
    verified image pairs and inlier matches, and where the model was written."""

    xyz: np.ndarray
    reproj_error: float
    verified_pairs: int
    inlier_matches: int
    model_dir: Path


def colmap_camera(cam: Camera, camera_id: int):  # -> pycolmap.Camera
    """A pycolmap camera for an OpenCV-convention `Camera`. COLMAP puts pixel centres at +0.5 (its origin is
    the top-left corner of the top-left pixel), OpenCV at integers: the principal point moves by 0.5."""
    import pycolmap

    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2] + 0.5, cam.K[1, 2] + 0.5
    d = np.zeros(8)
    d[: min(8, cam.dist.size)] = cam.dist[:8]
    if not np.any(d):
        model, params = "PINHOLE", [fx, fy, cx, cy]
    elif not np.any(d[4:]):
        model, params = "OPENCV", [fx, fy, cx, cy, *d[:4]]
    else:  # OpenCV order k1 k2 p1 p2 k3 k4 k5 k6 is FULL_OPENCV's order
        model, params = "FULL_OPENCV", [fx, fy, cx, cy, *d]
    return pycolmap.Camera(
        model=model, width=int(cam.width), height=int(cam.height), params=params, camera_id=camera_id
    )


def known_pose_model(cameras: list[Camera], names: list[str]):  # -> pycolmap.Reconstruction
    """A reconstruction holding the cameras and registered images (one trivial rig per camera), no points."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    for k, (cam, name) in enumerate(zip(cameras, names, strict=True), start=1):
        rec.add_camera_with_trivial_rig(colmap_camera(cam, k))
        image = pycolmap.Image(name=name, camera_id=k, image_id=k)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(cam.R), cam.t))
    return rec


def write_database(rec, database: Path) -> None:
    """A COLMAP database whose cameras, rigs, frames and images carry the model's ids, so that feature
    extraction fills in keypoints for these images and triangulation finds them by id."""
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        for c in rec.cameras.values():
            db.write_camera(c, use_camera_id=True)
        for rig in rec.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for f in rec.frames.values():
            db.write_frame(f, use_frame_id=True)
        for im in rec.images.values():
            db.write_image(im, use_image_id=True)
    finally:
        db.close()


def triangulate_known_poses(
    images: dict[str, np.ndarray],
    cameras: dict[str, Camera],
    workdir: Path,
    *,
    max_features: int = 4096,
    max_image_size: int = -1,
    min_tri_angle: float = 1.5,
    num_threads: int = -1,
) -> SparseResult:
    """Extract SIFT, match exhaustively, triangulate with fixed poses. `images` and `cameras` are keyed by
    camera id (same keys, sizes already matching); `max_image_size` > 0 runs SIFT on images downscaled to
    that longest side (-1: full size). Writes the images, `database.db` and the binary model
    `sparse/` under `workdir`. Returns the points in the world frame (possibly none)."""
    import pycolmap

    apply_glog_level()
    ids = list(cameras)
    names = [f"{cid}.png" for cid in ids]
    img_dir = workdir / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    for cid, name in zip(ids, names, strict=True):
        cv2.imwrite(str(img_dir / name), images[cid], [cv2.IMWRITE_PNG_COMPRESSION, 1])
    rec = known_pose_model([cameras[c] for c in ids], names)
    database = workdir / "database.db"
    database.unlink(missing_ok=True)
    write_database(rec, database)

    device = pycolmap.Device.cpu
    ext = pycolmap.FeatureExtractionOptions()
    ext.sift.max_num_features = int(max_features)
    ext.max_image_size = int(max_image_size)  # SIFT on a downscaled copy; keypoints come back full-size
    ext.num_threads = num_threads
    pycolmap.extract_features(database, img_dir, image_names=names, extraction_options=ext, device=device)
    match = pycolmap.FeatureMatchingOptions()
    match.num_threads = num_threads
    pycolmap.match_exhaustive(database, matching_options=match, device=device)
    db = pycolmap.Database.open(database)
    try:
        verified, inliers = db.num_verified_image_pairs(), db.num_inlier_matches()
    finally:
        db.close()

    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = num_threads
    opts.fix_existing_frames = True
    # Wide-baseline rigs verify few pairs: keep the tracks seen by only two views.
    opts.triangulation.ignore_two_view_tracks = False
    opts.triangulation.min_angle = float(min_tri_angle)
    model_dir = workdir / "sparse"
    model_dir.mkdir(exist_ok=True)
    if verified == 0:
        rec.write(model_dir)
        return SparseResult(np.zeros((0, 3)), float("nan"), 0, 0, model_dir)
    out = pycolmap.triangulate_points(
        rec, database, img_dir, model_dir, options=opts, refine_intrinsics=False
    )
    xyz = np.array([p.xyz for p in out.points3D.values()], dtype=np.float64).reshape(-1, 3)
    err = float(out.compute_mean_reprojection_error()) if len(xyz) else float("nan")
    logger.info("sparse: %d verified pairs, %d inliers, %d points", verified, inliers, len(xyz))
    return SparseResult(xyz, err, int(verified), int(inliers), model_dir)


def depth_range_from_points(
    xyz: np.ndarray, cameras: list[Camera], *, min_points: int = 20
) -> tuple[float, float]:
    """The 2nd-98th percentile of the sparse points' depths over all cameras, widened by 25 % each way.
    Raises ValueError when fewer than `min_points` points lie in front of the cameras."""
    depths = []
    for cam in cameras:
        uv, z = cam.project(xyz)
        with np.errstate(invalid="ignore"):
            u, v = uv[:, 0], uv[:, 1]
            inside = (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        depths.append(z[inside])
    z = np.concatenate(depths) if depths else np.zeros(0)
    if z.size < min_points:
        raise ValueError(f"only {z.size} sparse points in view, need {min_points} to bound the depth range")
    lo, hi = np.percentile(z, [2, 98])
    return float(lo / 1.25), float(hi * 1.25)
