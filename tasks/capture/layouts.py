"""Manifests for folders without a session.toml in a known layout, so that
`CaptureSession.open(folder)` works on them as they are (nothing is written into the folder).

Layouts: `pose2sim` (videos/*.mp4 + calibration/*.qca.txt), `caliscope` (camera_array.toml + videos/),
`middlebury` (*_par.txt + the images it names, one camera per image, one frame each).

The scene box of a layout without a known extent is the rig's own (`rig_box`): what at least
LAYOUT_MIN_VIEWS cameras see, above the floor where the layout knows it, so that the capture volume
(`tasks.recon.rig.capture_volume`) holds everyone the rig can reconstruct (issue 20). The former fixed box
around where the optical axes meet held a quarter of it on pose2sim_single (2 x 2 x 2 m = 8 m^3 of 33 m^3).
"""

from __future__ import annotations

import itertools
import logging
import re
from pathlib import Path
from typing import Any

import numpy as np
from edgerecon.tasks.capture.calibration import read_caliscope, read_middlebury, read_qualisys
from edgerecon.tasks.capture.camera import Camera
from edgerecon.tasks.errors import CalibrationError, SessionError

logger = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv")
LAYOUT_MIN_VIEWS = 3  # cameras that must see a point of a layout's scene box (the hull's own min_views)
# Metres above the floor a person reaches: a tall person's fingertips with the arms raised (about 1.33 x
# a height of 1.8 m). The rig's view ends first on pose2sim_single (no point above 2.34 m is seen by three).
PERSON_REACH = 2.4
_SEEN_STEP = 0.1  # metres: the grid on which a layout finds the region seen by enough cameras
_NEAR = 0.1  # metres: a point nearer a camera than this is not seen by it


def detect_layout(folder: str | Path) -> dict[str, Any]:
    """A manifest (as a dict, the schema of docs/session-format.md) for `folder` in a known layout."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SessionError("session folder does not exist", file=folder)
    videos = sorted(p for p in (folder / "videos").glob("*") if p.suffix.lower() in VIDEO_SUFFIXES)
    qca = sorted((folder / "calibration").glob("*.qca.txt"))
    if videos and qca:
        return pose2sim_manifest(folder, videos, qca[0])
    if videos and (folder / "camera_array.toml").is_file():
        return caliscope_manifest(folder, videos)
    par = sorted(folder.glob("*_par.txt"))
    if par:
        return middlebury_manifest(folder, par[0])
    raise SessionError(
        "folder holds no session.toml and no known layout (pose2sim: videos/ + calibration/*.qca.txt; "
        "caliscope: camera_array.toml + videos/; middlebury: *_par.txt + images)",
        file=folder,
    )


def pose2sim_manifest(folder: Path, videos: list[Path], qca: Path) -> dict[str, Any]:
    """Pose2Sim demo layout. Its 1080-wide videos are 8 px narrower than the 1088 px the calibration
    describes, so the manifest sets `size_policy = "crop"`. Scene: `rig_box` on the floor (z = 0,
    Qualisys z is up) up to PERSON_REACH. On pose2sim_single that is -3.13..1.34 x -1.51..1.57 x 0..2.4 m
    (4.47 x 3.08 x 2.4 m; the former fixed box, 2 x 2 x 2 m around the axes' meeting point, lies inside it),
    and its depth range (`_scene`) 0.67-6.28 m (was 1.48-5.08)."""
    cams = read_qualisys(qca)
    lo, hi = rig_box(cams, qca, floor=0.0)
    return {
        "name": folder.name,
        "fps": _video_fps(videos[0]),
        "layout": "pose2sim",
        "size_policy": "crop",
        "calibration": {"format": "qualisys", "path": str(qca.relative_to(folder))},
        "cameras": [{"id": v.stem, "source": str(v.relative_to(folder))} for v in videos],
        "scene": _scene(cams, lo, hi),
    }


def caliscope_manifest(folder: Path, videos: list[Path]) -> dict[str, Any]:
    """caliscope layout: videos/cam_<n>.mp4 match the cameras `cam_<n>` of camera_array.toml. Scene:
    `rig_box` without a floor (the calibration's world frame is the board's, not the room's)."""
    cams = read_caliscope(folder / "camera_array.toml")
    lo, hi = rig_box(cams, folder / "camera_array.toml")
    return {
        "name": folder.name,
        "fps": _video_fps(videos[0]),
        "layout": "caliscope",
        "calibration": {"format": "caliscope", "path": "camera_array.toml"},
        "cameras": [{"id": v.stem, "source": str(v.relative_to(folder))} for v in videos],
        "scene": _scene(cams, lo, hi),
    }


def middlebury_manifest(folder: Path, par: Path) -> dict[str, Any]:
    """Middlebury multi-view layout: one camera per image, a single frame each. The tight bounding box
    comes from the README when it gives one."""
    cams = read_middlebury(par)
    names = _middlebury_names(par)
    out: dict[str, Any] = {
        "name": folder.name,
        "fps": 1.0,
        "layout": "middlebury",
        "calibration": {"format": "middlebury", "path": par.name},
        "cameras": [{"id": c.id, "source": names[c.id]} for c in cams],
    }
    bbox = readme_bbox(folder / "README.txt")
    if bbox is not None:
        out["scene"] = _scene(cams, *bbox)
    return out


def _middlebury_names(par: Path) -> dict[str, str]:
    rows = [ln.split() for ln in par.read_text().splitlines() if ln.strip()]
    return {Path(r[0]).stem: r[0] for r in rows if len(r) > 1}


def readme_bbox(readme: Path) -> tuple[list[float], list[float]] | None:
    """The two corners `(x y z)` a Middlebury README gives for the bounding box, or None without one."""
    if not readme.is_file():
        return None
    num = r"(-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)"
    triples = re.findall(rf"\(\s*{num}\s+{num}\s+{num}\s*\)", readme.read_text(errors="replace"))
    if len(triples) < 2:
        return None
    a, b = (np.array([float(v) for v in t]) for t in triples[:2])
    return list(np.minimum(a, b)), list(np.maximum(a, b))


def axes_meeting_point(cams: list[Camera]) -> np.ndarray:
    """The least-squares closest point to the cameras' optical axes (lines through each centre)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c in cams:
        P = np.eye(3) - np.outer(c.optical_axis, c.optical_axis)
        A += P
        b += P @ c.center
    return np.linalg.solve(A, b)


def floor_face(cameras: list[Camera]) -> str | None:
    """The face of an axis-aligned volume that feet stand on: the world axis the cameras' mean image-down
    direction (the second row of R, OpenCV's y) lies within 30 degrees of, as "-z" / "-y" ...; None when
    it lies near none (cameras rolled every which way). Frames come upright (`rotation_count`), so a rig's
    image-down is the world's: pose2sim_single -z (cos 0.989), the rendered rooms -y (0.98-1.0)."""
    down = np.mean([np.asarray(c.R, np.float64)[1] for c in cameras], axis=0)
    norm = float(np.linalg.norm(down))
    if norm < 1e-9:
        return None
    down = down / norm
    axis = int(np.argmax(np.abs(down)))
    if abs(float(down[axis])) < np.cos(np.radians(30.0)):
        return None
    return f"{'-' if down[axis] < 0 else '+'}{'xyz'[axis]}"


def seen_count(cameras: list[Camera], X: np.ndarray) -> np.ndarray:
    """For each world point (N, 3), how many cameras see it: in front (beyond 0.1 m) and inside the image."""
    count = np.zeros(len(X), np.int32)
    for c in cameras:
        uv, z = c.project(X)
        count += c.sees(uv, z, _NEAR)
    return count


def seen_box(
    cameras: list[Camera], lo: np.ndarray, hi: np.ndarray, min_views: int, samples: int | list[int]
) -> tuple[np.ndarray, np.ndarray] | None:
    """The bounding box of the samples of a grid over the box `lo`..`hi` (`samples` per axis, or one count
    per axis) that at least `min_views` cameras see, grown by one sample step and never past `lo`..`hi`;
    None when no sample is seen by that many."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    n = [int(samples)] * 3 if isinstance(samples, int) else [int(k) for k in samples]
    axes = [np.linspace(lo[k], hi[k], max(n[k], 2)) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    seen = grid[seen_count(cameras, grid) >= min_views]
    if len(seen) == 0:
        return None
    step = np.array([a[1] - a[0] for a in axes])
    return np.maximum(seen.min(axis=0) - step, lo), np.minimum(seen.max(axis=0) + step, hi)


def rig_box(
    cams: list[Camera], calib: Path, *, floor: float | None = None
) -> tuple[list[float], list[float]]:
    """A scene box from the rig: the region seen by at least LAYOUT_MIN_VIEWS cameras (as many as there
    are, when fewer), found on a 0.1 m grid over a cube around the optical axes' meeting point as wide as
    the farthest camera is from it, and rounded out to centimetres. With a `floor` (the world coordinate
    of the floor along the up axis, `floor_face`) it runs from the floor to PERSON_REACH above it.
    A CalibrationError when no point is seen by that many cameras, or a floor is given and the cameras
    agree on no down."""
    centre = _meeting_point(cams, calib)
    reach = max(float(np.linalg.norm(c.center - centre)) for c in cams)
    lo, hi = centre - reach, centre + reach
    if floor is not None:
        face = floor_face(cams)
        if face is None:
            raise CalibrationError(
                f"the image-down directions of cameras {[c.id for c in cams]} agree on no world axis: the "
                "layout cannot tell where the floor is",
                file=calib,
            )
        up = "xyz".index(face[1])
        lo[up], hi[up] = (floor, floor + PERSON_REACH) if face[0] == "-" else (floor - PERSON_REACH, floor)
    min_views = min(LAYOUT_MIN_VIEWS, len(cams))
    samples = [int(np.ceil(e / _SEEN_STEP)) + 1 for e in hi - lo]
    box = seen_box(cams, lo, hi, min_views, samples)
    if box is None:
        raise CalibrationError(
            f"no point of {lo.round(2).tolist()}..{hi.round(2).tolist()} is seen by {min_views} of the "
            f"cameras {[c.id for c in cams]}: the layout cannot place its scene box",
            file=calib,
        )
    vlo, vhi = np.floor(box[0] * 100.0) / 100.0, np.ceil(box[1] * 100.0) / 100.0
    return [float(v) for v in np.maximum(vlo, lo)], [float(v) for v in np.minimum(vhi, hi)]


def _meeting_point(cams: list[Camera], calib: Path) -> np.ndarray:
    """`axes_meeting_point`, a CalibrationError when the axes are all parallel (no point is closest)."""
    try:
        centre = axes_meeting_point(cams)
    except np.linalg.LinAlgError as exc:
        raise CalibrationError(
            f"the optical axes of cameras {[c.id for c in cams]} are parallel: they meet nowhere, so the "
            "layout cannot place its scene box",
            file=calib,
        ) from exc
    if not np.all(np.isfinite(centre)):
        raise CalibrationError(f"the optical axes meet at {centre.tolist()}", file=calib)
    return centre


def _scene(cams: list[Camera], lo: list[float], hi: list[float]) -> dict[str, Any]:
    """Scene info for a box: depth range = the depths of the box's points (its corners and a 9 x 9 x 9
    grid) that each camera sees, over all cameras (at least 0.1 m); the corners' depths when no camera sees
    one. A rig's box reaches past some cameras' views: a corner beside a camera lies 0.15 m along its axis
    on pose2sim_single, the nearest point it sees 1.0 m."""
    corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
    grid = np.stack(np.meshgrid(*(np.linspace(a, b, 9) for a, b in zip(lo, hi, strict=True)), indexing="ij"))
    samples = grid.reshape(3, -1).T
    depths = []
    for c in cams:
        uv, z = c.project(samples)
        depths.append(z[c.sees(uv, z, _NEAR)])
    seen = np.concatenate(depths)
    if len(seen) == 0:
        seen = np.concatenate([c.project(corners)[1] for c in cams])
    near = max(_NEAR, float(seen.min()))
    return {
        "depth_range": [round(near, 3), round(max(float(seen.max()), 2 * _NEAR), 3)],
        "bbox_min": [round(float(v), 6) for v in lo],
        "bbox_max": [round(float(v), 6) for v in hi],
    }


def _video_fps(video: Path) -> float:
    import cv2

    cap = cv2.VideoCapture(str(video))
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    cap.release()
    return fps if fps > 0 else 25.0
