"""Manifests for folders without a session.toml in a known layout, so that
`CaptureSession.open(folder)` works on them as they are (nothing is written into the folder).

Layouts: `pose2sim` (videos/*.mp4 + calibration/*.qca.txt), `caliscope` (camera_array.toml + videos/),
`middlebury` (*_par.txt + the images it names, one camera per image, one frame each).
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
    describes, so the manifest sets `size_policy = "crop"`. Scene: a 2 m x 2 m x 2 m box standing on
    the floor (z = 0, Qualisys z is up) around the point where the optical axes meet (the force plates
    the person moves on); its depth range, about 1.5-5.1 m, follows from the box."""
    cams = read_qualisys(qca)
    centre = _meeting_point(cams, qca)
    lo = [centre[0] - 1.0, centre[1] - 1.0, 0.0]
    hi = [centre[0] + 1.0, centre[1] + 1.0, 2.0]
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
    """caliscope layout: videos/cam_<n>.mp4 match the cameras `cam_<n>` of camera_array.toml. Scene: a
    0.8 m cube around the point where the optical axes meet (where the board is waved)."""
    cams = read_caliscope(folder / "camera_array.toml")
    centre = _meeting_point(cams, folder / "camera_array.toml")
    return {
        "name": folder.name,
        "fps": _video_fps(videos[0]),
        "layout": "caliscope",
        "calibration": {"format": "caliscope", "path": "camera_array.toml"},
        "cameras": [{"id": v.stem, "source": str(v.relative_to(folder))} for v in videos],
        "scene": _scene(cams, list(centre - 0.4), list(centre + 0.4)),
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
    """Scene info for a box: depth range = the depths of its corners over all cameras (at least 0.1 m)."""
    corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
    depths = np.concatenate([c.project(corners)[1] for c in cams])
    near = max(0.1, float(depths.min()))
    return {
        "depth_range": [round(near, 3), round(float(depths.max()), 3)],
        "bbox_min": [round(float(v), 6) for v in lo],
        "bbox_max": [round(float(v), 6) for v in hi],
    }


def _video_fps(video: Path) -> float:
    import cv2

    cap = cv2.VideoCapture(str(video))
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    cap.release()
    return fps if fps > 0 else 25.0
