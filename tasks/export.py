"""Exports of a run's output folder that other tools open (issue 11): per reconstructed timestamp its
cloud as PLY, or a COLMAP text model of the rig with the known poses and the cloud as its 3D points.

Layout under the export folder (default ``OUT/export``)::

    ply/<ts:06d>.ply                          the task's cloud (a hard link where the filesystem allows)
    colmap/<ts:06d>/sparse/0/cameras.txt      one camera per rig camera, FULL resolution intrinsics
    colmap/<ts:06d>/sparse/0/images.txt       one image per camera: COLMAP's world-to-camera pose
    colmap/<ts:06d>/sparse/0/points3D.txt     the cloud: xyz, rgb, error 0, empty track
    colmap/<ts:06d>/images/<camera>.png       the frames (optional), at full resolution

The intrinsics are the calibration's at full resolution whatever r the cloud was reconstructed at: the
cloud is in the world frame, so it fits the full-resolution frames that COLMAP, nerfstudio and the like
read. ``sparse/0`` with ``images/`` beside it is the layout those tools expect. The model is written by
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

FORMATS = ("colmap", "ply")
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


def colmap_model(
    cameras: list[Any], names: list[str], points: np.ndarray, colors: np.ndarray | None
) -> Any:  # -> pycolmap.Reconstruction
    """A pycolmap reconstruction of the rig (cameras with their calibrated intrinsics and known poses,
    ``names`` the image names) holding ``points`` (N,3, world) with ``colors`` (N,3 uint8) as 3D points
    with error 0 and no track."""
    import pycolmap
    from edgerecon.tasks.recon.sparse import known_pose_model

    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{points.shape=} but expected (N,3)")
    rec = known_pose_model(cameras, names)
    cols = np.zeros((len(points), 3), np.uint8) if colors is None else np.asarray(colors, np.uint8)
    pts = np.asarray(points, np.float64)
    for xyz, rgb in zip(pts, cols, strict=True):
        pid = rec.add_point3D(xyz, pycolmap.Track(), rgb)
        rec.points3D[pid].error = 0.0
    return rec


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
    rec = colmap_model(list(session.cameras), names, pts, cols)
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
    return ExportedTask(ts, r, cloud, root, len(pts), False)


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
    """Export the reconstructed timestamps of OUT (all, or ``timestamps``) as ``fmt`` ("ply" or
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
