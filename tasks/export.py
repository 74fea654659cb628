"""Exports of a run's output folder that other tools open (issue 11): per reconstructed timestamp its
cloud as PLY or LAS, or a COLMAP text model of the rig with the known poses and the cloud as its 3D points.

Layout under the export folder (default ``OUT/export``)::

    ply/<ts:06d>.ply                          the task's cloud (a hard link where the filesystem allows)
    las/<ts:06d>.las                          the cloud as LAS 1.2, point format 2: xyz (mm), 16-bit RGB
    colmap/<ts:06d>/sparse/0/cameras.txt      one camera per rig camera, FULL resolution intrinsics
    colmap/<ts:06d>/sparse/0/images.txt       one image per camera: COLMAP's world-to-camera pose, 2D points
    colmap/<ts:06d>/sparse/0/points3D.txt     the cloud: xyz, rgb, reprojection error, track
    colmap/<ts:06d>/images/<camera>.png       the frames (optional), at full resolution

The intrinsics are the calibration's at full resolution whatever r the cloud was reconstructed at: the
cloud is in the world frame, so it fits the full-resolution frames that COLMAP, nerfstudio and the like
read. Each 3D point carries its track (the images that see it, with its pixel: ``observations``), so
COLMAP's GUI, which hides points seen by fewer than 3 images, shows them. ``sparse/0`` with ``images/``
beside it is the layout those tools expect. The model is written by
pycolmap (``Reconstruction.write_text``; pycolmap 4 adds ``rigs.txt`` and ``frames.txt``, trivial rigs,
which older readers ignore). Steps are idempotent: an export already there is kept unless ``overwrite``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from edgerecon.tasks.atomic import atomic_path, publish_dir
from edgerecon.tasks.capture import live as _live  # noqa: F401 (registers the opener of live views: a live run's session_path)
from edgerecon.tasks.errors import SessionError

logger = logging.getLogger(__name__)

FORMATS = ("colmap", "ply", "las")
MODEL_FILES = ("cameras.txt", "images.txt", "points3D.txt")


@dataclass(frozen=True)
class ExportedTask:
    """One exported timestamp: its cloud's source, its r and what was written (a PLY file or a model
    folder), whether it was already there."""

    timestamp: int
    r: float
    cloud: Path
    path: Path
    points: int
    kept: bool
    left_out: int = 0  # colmap: points seen by fewer than MIN_TRACK images, not in the model


def reconstructed_clouds(out_dir: str | Path) -> dict[int, tuple[float, Path]]:
    """Per timestamp the (r, cloud.ply) that the run stands by: the report's ``ok`` tasks (the file under
    OUT first: OUT may have been copied from another box), else, without a report, the newest
    ``record.json`` of each timestamp under ``OUT/tasks``."""
    out = Path(out_dir)
    found: dict[int, tuple[float, Path]] = {}
    report = _read_json(out / "report.json")
    if report is not None:
        for t in report.get("tasks", []):
            if t.get("status") != "ok":
                continue
            ts, r = int(t["timestamp"]), round(float(t["r"]), 2)
            path = _cloud_file(out, ts, r, t.get("cloud"))
            if path is not None:
                found[ts] = (r, path)
        return found
    for ts_dir in sorted((out / "tasks").glob("[0-9]" * 6)):
        recs = sorted((p.stat().st_mtime_ns, p) for p in ts_dir.glob("r*/record.json"))
        for _, rec_path in reversed(recs):
            rec = _read_json(rec_path)
            if rec and rec.get("status") == "ok":
                path = _cloud_file(out, int(ts_dir.name), float(rec["r"]), rec.get("cloud"))
                if path is not None:
                    found[int(ts_dir.name)] = (round(float(rec["r"]), 2), path)
                    break
    return found


def session_of(out_dir: str | Path, session: str | Path | None = None) -> Any:
    """The capture session of a run (``session``, else the path its report names) as a CaptureSession.
    Raises SessionError naming what was tried when it cannot be opened."""
    from edgerecon.tasks.capture.session import CaptureSession

    path = session
    if path is None:
        report = _read_json(Path(out_dir) / "report.json") or {}
        path = report.get("session_path")
    if not path:
        raise SessionError(
            f"{out_dir} has no report.json naming its session: pass the session's path", file=str(out_dir)
        )
    return CaptureSession.open(path)


def export_ply(cloud: Path, ts: int, r: float, dest: Path, *, overwrite: bool = False) -> ExportedTask:
    """``dest/ply/<ts>.ply``: the cloud, hard-linked (copied across filesystems)."""
    target = dest / "ply" / f"{ts:06d}.ply"
    kept = target.exists() and not overwrite
    if not kept:
        with atomic_path(target) as tmp:
            try:
                os.link(cloud, tmp)
            except OSError:  # another filesystem, or one without hard links
                shutil.copyfile(cloud, tmp)
    return ExportedTask(ts, r, cloud, target, _ply_vertices(target), kept)


LAS_SCALE_M = 0.001  # LAS stores integer coordinates: millimetres, finer than any cloud's spacing here


def export_las(cloud: Path, ts: int, r: float, dest: Path, *, overwrite: bool = False) -> ExportedTask:
    """``dest/las/<ts>.las``: the cloud as LAS 1.2, point format 2 (xyz at ``LAS_SCALE_M``, RGB scaled to
    16 bits), written by laspy: what Potree's converter and CloudCompare read."""
    import laspy
    from edgerecon.tasks.recording import read_cloud

    target = dest / "las" / f"{ts:06d}.las"
    if target.exists() and not overwrite:
        with laspy.open(target) as kept:
            return ExportedTask(ts, r, cloud, target, int(kept.header.point_count), True)
    pts, cols = read_cloud(cloud)
    xyz = np.asarray(pts, np.float64)
    header = laspy.LasHeader(point_format=2, version="1.2")
    header.scales = np.full(3, LAS_SCALE_M)
    header.offsets = np.floor(xyz.min(axis=0)) if len(xyz) else np.zeros(3)
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if cols is not None:  # 8-bit colour to LAS's 16 bits: 255 -> 65535
        rgb = np.asarray(cols, np.uint16) * 257
        las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    with atomic_path(target) as tmp:
        las.write(str(tmp))
    return ExportedTask(ts, r, cloud, target, len(xyz), False)


# A point is occluded in a camera when a point of the cloud lies in front of it on the same pixel by more
# than this (metres, or this share of its depth if larger): the cloud's own surface noise is below it.
OCCLUSION_TOL_M = 0.03
OCCLUSION_TOL_REL = 0.01
MIN_TRACK = 2  # a COLMAP point is a triangulation: seen by at least two images


def observations(camera: Any, points: np.ndarray, *, occlusion: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Where ``camera`` (``tasks.capture.camera.Camera``, full resolution) sees ``points`` (N,3, world):
    a mask of the points in front of it that project inside its frame and, with ``occlusion``, are the
    nearest on their pixel (a z-buffer of the cloud at the camera's resolution, ``OCCLUSION_TOL_*``), and
    their pixels (M,2) in COLMAP's convention (the top-left corner of the image at 0, 0: OpenCV's + 0.5)."""
    import cv2

    pts = np.asarray(points, np.float64)
    z = pts @ camera.R[2] + camera.t[2]
    ahead = z > 1e-6
    # the pinhole projection first: a distortion polynomial folds far-off points back into the frame
    cam_pts = pts[ahead] @ camera.R.T + camera.t
    pin = cam_pts[:, :2] / cam_pts[:, 2:] @ camera.K[:2, :2].T + camera.K[:2, 2]
    w, h = camera.width, camera.height
    near = (pin[:, 0] > -0.5 * w) & (pin[:, 0] < 1.5 * w) & (pin[:, 1] > -0.5 * h) & (pin[:, 1] < 1.5 * h)
    idx = np.flatnonzero(ahead)[near]
    uv = np.zeros((0, 2))
    if len(idx):
        rvec, _ = cv2.Rodrigues(camera.R)
        proj, _ = cv2.projectPoints(pts[idx], rvec, camera.t, camera.K, camera.dist)
        uv = proj.reshape(-1, 2) + 0.5
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    idx, uv = idx[inside], uv[inside]
    if occlusion and len(idx):
        pix = np.floor(uv[:, 1]).astype(np.int64) * w + np.floor(uv[:, 0]).astype(np.int64)
        zbuf = np.full(w * h, np.inf)
        np.minimum.at(zbuf, pix, z[idx])
        front = zbuf[pix]
        seen = z[idx] <= front + np.maximum(OCCLUSION_TOL_M, OCCLUSION_TOL_REL * front)
        idx, uv = idx[seen], uv[seen]
    mask = np.zeros(len(pts), bool)
    mask[idx] = True
    pixels = np.zeros((len(pts), 2))
    pixels[idx] = uv
    return mask, pixels[mask]


def colmap_model(
    cameras: list[Any],
    names: list[str],
    points: np.ndarray,
    colors: np.ndarray | None,
    *,
    occlusion: bool = True,
    min_track: int = MIN_TRACK,
) -> tuple[Any, int]:  # -> (pycolmap.Reconstruction, points left out)
    """A pycolmap reconstruction of the rig (cameras with their calibrated intrinsics and known poses,
    ``names`` the image names) holding ``points`` (N,3, world) with ``colors`` (N,3 uint8) as 3D points
    with their tracks: each point's 2D observation on every image that sees it (``observations``), so that
    COLMAP's GUI, which hides points seen by fewer than 3 images by default, shows them. A point seen by
    fewer than ``min_track`` images is left out (the PLY export keeps every point). Returns the model and
    how many points were left out."""
    import pycolmap
    from edgerecon.tasks.recon.sparse import known_pose_model

    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{points.shape=} but expected (N,3)")
    rec = known_pose_model(cameras, names)
    cols = np.zeros((len(points), 3), np.uint8) if colors is None else np.asarray(colors, np.uint8)
    pts = np.asarray(points, np.float64)
    seen = [observations(cam, pts, occlusion=occlusion) for cam in cameras]
    keep = np.sum([m for m, _ in seen], axis=0) >= min_track if seen else np.zeros(len(pts), bool)
    # per image: the kept points it sees, in point order; point2D_idx[k][i] is point i's index there
    point2D_idx = []
    for k, (mask, uv) in enumerate(seen, start=1):
        on = keep[mask]
        rec.images[k].points2D = pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in uv[on]])
        where = np.full(len(pts), -1, np.int64)
        where[np.flatnonzero(mask)[on]] = np.arange(int(on.sum()))
        point2D_idx.append(where)
    table = np.stack(point2D_idx, axis=1) if point2D_idx else np.zeros((len(pts), 0), np.int64)
    for i in np.flatnonzero(keep):
        track = pycolmap.Track()
        for j in np.flatnonzero(table[i] >= 0):  # image j + 1 (known_pose_model's ids)
            track.add_element(int(j) + 1, int(table[i, j]))
        rec.add_point3D(pts[i], track, cols[i])
    rec.update_point_3d_errors()  # the reprojection error of each point over its track (~0: exact)
    return rec, int(len(pts) - keep.sum())


def export_colmap(
    session: Any, cloud: Path, ts: int, r: float, dest: Path, *, images: bool = True, overwrite: bool = False
) -> ExportedTask:
    """``dest/colmap/<ts>/sparse/0`` (cameras.txt, images.txt, points3D.txt) and, with ``images``, the
    frames of ``ts`` in ``dest/colmap/<ts>/images``. Returns what was written."""
    from edgerecon.tasks.recording import read_cloud

    root = dest / "colmap" / f"{ts:06d}"
    model = root / "sparse" / "0"
    names = [f"{cam.id}.png" for cam in session.cameras]
    done = all((model / f).exists() for f in MODEL_FILES) and (
        not images or all((root / "images" / n).exists() for n in names)
    )
    if done and not overwrite:
        return ExportedTask(ts, r, cloud, root, _model_points(model), True)
    pts, cols = read_cloud(cloud)
    rec, dropped = colmap_model(list(session.cameras), names, pts, cols)
    tmp = root.with_name(f".{root.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "sparse" / "0").mkdir(parents=True)
    rec.write_text(str(tmp / "sparse" / "0"))
    if images:
        import cv2

        (tmp / "images").mkdir()
        for cam, name in zip(session.cameras, names, strict=True):
            if not cv2.imwrite(str(tmp / "images" / name), session.frame(cam.id, ts)):
                raise OSError(f"could not write {tmp / 'images' / name}")
    publish_dir(tmp, root)  # an older export of this timestamp is replaced whole, never left half-written
    return ExportedTask(ts, r, cloud, root, len(pts) - dropped, False, dropped)


def export(
    out_dir: str | Path,
    fmt: str,
    *,
    timestamps: list[int] | None = None,
    dest: str | Path | None = None,
    session: str | Path | None = None,
    images: bool = True,
    overwrite: bool = False,
) -> list[ExportedTask]:
    """Export the reconstructed timestamps of OUT (all, or ``timestamps``) as ``fmt`` ("ply", "las" or
    "colmap") into ``dest`` (default ``OUT/export``). A requested timestamp that the run did not
    reconstruct is an error naming those it did."""
    if fmt not in FORMATS:
        raise ValueError(f"{fmt=} but expected one of {FORMATS}")
    out = Path(out_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"no output folder {out}")
    clouds = reconstructed_clouds(out)
    if timestamps is None:
        chosen = sorted(clouds)
    else:
        missing = [t for t in timestamps if t not in clouds]
        if missing:
            raise SessionError(
                f"timestamps {missing} were not reconstructed in {out} (reconstructed: "
                f"{_span(sorted(clouds))})",
                file=str(out),
            )
        chosen = list(dict.fromkeys(timestamps))
    target = Path(dest) if dest is not None else out / "export"
    sess = session_of(out, session) if fmt == "colmap" and chosen else None
    done = []
    for ts in chosen:
        r, cloud = clouds[ts]
        if fmt == "ply":
            done.append(export_ply(cloud, ts, r, target, overwrite=overwrite))
        elif fmt == "las":
            done.append(export_las(cloud, ts, r, target, overwrite=overwrite))
        else:
            done.append(export_colmap(sess, cloud, ts, r, target, images=images, overwrite=overwrite))
    return done


def _span(ts: list[int]) -> str:
    if not ts:
        return "none"
    return f"{ts[0]}..{ts[-1]}" if ts == list(range(ts[0], ts[-1] + 1)) else str(ts[:12])


def _cloud_file(out: Path, ts: int, r: float, cloud: str | None) -> Path | None:
    local = out / "tasks" / f"{ts:06d}" / f"r{r:.2f}" / "cloud.ply"
    if local.exists():
        return local
    return Path(cloud) if cloud and Path(cloud).exists() else None


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return dict(json.loads(path.read_text()))
    except FileNotFoundError:
        return None
    except (json.JSONDecodeError, OSError) as exc:
        logger.warning("skipping %s: %s", path, exc)
        return None


def _ply_vertices(path: Path) -> int:
    """The vertex count a PLY header declares."""
    with open(path, "rb") as fh:
        for raw in fh:
            line = raw.strip()
            if line.startswith(b"element vertex"):
                return int(line.split()[2])
            if line == b"end_header":
                break
    return 0


def _model_points(model: Path) -> int:
    with open(model / "points3D.txt") as fh:
        for line in fh:
            if line.startswith("# Number of points:"):
                return int(line.split(":")[1].split(",")[0])
    return 0
