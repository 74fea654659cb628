"""Rig geometry from the calibrated cameras, and the decisions that follow from it: which foreground method
suits the rig (stereo between near neighbours, a visual hull on surround rigs, or both fused) and whether the
sparse stage pays. Pure functions of the cameras and the scene info: decided once per rig, never per task.

Thresholds (degrees), measured on the rigs this project sees (issue 9):
- STEREO_GOOD_ANGLE = 35: a neighbour pair whose optical axes are within it gives rectified SGBM enough
  overlap and little enough foreshortening. The rendered arc (20 degrees) reaches F ~0.9 with stereo; the
  pose2sim pairs (48.6 and 66.7 degrees) give scattered fragments and no person. Multi-view stereo practice
  puts useful triangulation angles under ~30-40 degrees (Furukawa & Ponce's PMVS and COLMAP's view
  selection favour small angles; SIFT's own invariance ends near 40 degrees of viewpoint change).
- HULL_MIN_SPREAD = 120: the cameras' directions seen from the point where the axes meet span at least
  this (two views at least this far apart around the subject): silhouettes from around bound a person
  (Laurentini's visual hull) without stereo's help.
- FUSED_MIN_SPREAD = 100: an arc of close neighbours that spans at least this gets the hull as well, the
  stereo points kept inside it. Below it, stereo alone. Measured on the rendered walk (5 cameras 20 degrees
  apart, 80 degrees of spread): fused scores the foreground better against the exact actor geometry (r = 1,
  640x360, timestamps 0/20/39: 0.80, 0.85, 0.61 fused against 0.54, 0.64, 0.49 stereo), but the whole scene
  worse and slower, because a hull from views 80 degrees around the subject stays fat along their common
  direction (960x540, timestamps 0/50: F 0.843-0.874 fused against 0.868-0.883 stereo at r = 0.5 and 1,
  precision 0.85-0.93 against 0.90-0.95; 0.47 s against 0.33 s a task at r = 0.5). The controller's quality
  is the whole scene's, and the demo's balance against the baseline went from 0.57 to 1.09 with fused on
  this arc, so an arc this narrow stays stereo; from 100 degrees the hull bounds the person from enough
  sides to pay.
- SIFT_MAX_ANGLE = 40: a camera whose nearest neighbour is further than this matches few SIFT features
  (pose2sim: 0-13 triangulated points a task).
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from edgerecon.tasks.capture.camera import Camera
from edgerecon.tasks.capture.layouts import axes_meeting_point, floor_face, seen_box, seen_count
from edgerecon.tasks.capture.session import SceneInfo, scene_bbox
from edgerecon.tasks.recon.config import ReconConfig
from edgerecon.tasks.recon.hull import PROBE_MAX, PROBE_STEP
from edgerecon.tasks.recon.stereo import StereoOptions

logger = logging.getLogger(__name__)

__all__ = [
    "BOUNDARY_MIN_AREA",
    "FUSED_MIN_SPREAD",
    "HULL_MIN_SPREAD",
    "METHODS",
    "SIFT_MAX_ANGLE",
    "STEREO_GOOD_ANGLE",
    "Rig",
    "axes_meeting_point",
    "boundary_warning",
    "capture_volume",
    "choose_method",
    "floor_face",
    "rig_geometry",
    "seen_count",
    "sparse_pays",
]

METHODS = ("stereo", "hull", "fused")
STEREO_GOOD_ANGLE = 35.0
HULL_MIN_SPREAD = 120.0
FUSED_MIN_SPREAD = 100.0
SIFT_MAX_ANGLE = 40.0
_VOLUME_SAMPLES = 40  # per axis, on the grid that finds the region seen by enough cameras
_NEAR = 0.1  # metres: a sample nearer a camera than this is not seen by it


@dataclass(frozen=True)
class Rig:
    """The geometry of a calibrated rig. Per camera (keyed by id): its nearest neighbour by centre
    distance, the angle between their optical axes (degrees) and the baseline (metres). `centre`: where
    the optical axes meet (least squares); `spread_deg`: the largest angle between two cameras' directions
    seen from `centre`; `volume`: (min, max) world corners of the capture volume and `volume_source`, how it
    was found (`capture_volume`); `floor`: the volume's face that feet stand on (`floor_face`: "-z" on
    pose2sim), None when the cameras agree on no down; `key`: the cache's key (cameras, scene, volume,
    min_views), what `boundary_warning` remembers a session by."""

    cameras: tuple[str, ...]
    neighbour: dict[str, str]
    neighbour_angle: dict[str, float]
    neighbour_baseline: dict[str, float]
    centre: np.ndarray
    spread_deg: float
    volume: tuple[np.ndarray, np.ndarray]
    volume_source: str
    min_views: int
    axis_angles: dict[str, float] = field(default_factory=dict)  # "a-b": degrees, every pair
    floor: str | None = None
    key: str = ""

    def to_dict(self) -> dict[str, Any]:
        """Plain numbers, for records and reports."""
        return {
            "cameras": list(self.cameras),
            "neighbour": dict(self.neighbour),
            "neighbour_angle_deg": {k: round(v, 2) for k, v in self.neighbour_angle.items()},
            "neighbour_baseline_m": {k: round(v, 3) for k, v in self.neighbour_baseline.items()},
            "centre": [round(float(v), 4) for v in self.centre],
            "spread_deg": round(self.spread_deg, 2),
            "volume_min": [round(float(v), 4) for v in self.volume[0]],
            "volume_max": [round(float(v), 4) for v in self.volume[1]],
            "volume_source": self.volume_source,
            "floor": self.floor,
            "min_views": self.min_views,
        }

    def depth_range(self, cameras: list[Camera]) -> tuple[float, float]:
        """The depths of the capture volume's corners over `cameras` (near at least 0.1 m)."""
        lo, hi = self.volume
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        z = np.concatenate([c.project(corners)[1] for c in cameras])
        return max(_NEAR, float(z.min())), float(max(z.max(), _NEAR * 2))


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    cos = float(a @ b) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-12)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def capture_volume(
    cameras: list[Camera], scene: SceneInfo | None, min_views: int, centre: np.ndarray | None = None
) -> tuple[tuple[np.ndarray, np.ndarray], str]:
    """The box where people can be, and how it was found. The session's `[scene] volume_min`/`volume_max`
    when it sets them, as they are (source "session.toml"). Otherwise the bounding box of the region seen
    by at least `min_views` cameras, intersected with the scene's bbox when it has one. The region is
    sampled on a grid over the scene's bbox, or without one over a cube around the axes' meeting point as
    wide as the farthest camera is from it. Rendered scenes give the whole room as bbox (every camera
    inside it); the seen region then cuts it down to where the views overlap. The known layouts give the
    rig's own box (`layouts.rig_box`: what three cameras see above the floor). Raises ValueError when no
    sample is seen by `min_views` cameras (the cameras share no view)."""
    if scene is not None and scene.volume_min is not None and scene.volume_max is not None:
        return (np.asarray(scene.volume_min, np.float64), np.asarray(scene.volume_max, np.float64)), (
            "session.toml"
        )
    centre = axes_meeting_point(cameras) if centre is None else np.asarray(centre, np.float64)
    box = scene_bbox(scene)
    if box is not None:
        lo, hi = box
        inside = [bool(np.all(c.center >= lo) and np.all(c.center <= hi)) for c in cameras]
        source = "room bbox ∩ seen" if all(inside) else "scene bbox ∩ seen"
    else:
        reach = max(float(np.linalg.norm(c.center - centre)) for c in cameras)
        lo, hi = centre - reach, centre + reach
        source = "seen around the axes' meeting point"
    volume = seen_box(cameras, lo, hi, min_views, _VOLUME_SAMPLES)  # one sample of margin, inside the box
    if volume is None:
        raise ValueError(
            f"no point of {lo.round(2).tolist()}..{hi.round(2).tolist()} is seen by "
            f"{min_views=} of the {len(cameras)} cameras"
        )
    return volume, source


_CACHE: dict[str, Rig] = {}
_CACHE_SIZE = 16


def _cache_key(cameras: list[Camera], scene: SceneInfo | None, min_views: int) -> str:
    h = hashlib.sha1()
    for c in cameras:
        h.update(c.id.encode())
        for arr in (c.K, c.R, c.t):
            h.update(np.asarray(arr, np.float64).tobytes())
        h.update(f"{c.width}x{c.height}".encode())
    box = None if scene is None else (scene.bbox_min, scene.bbox_max, scene.volume_min, scene.volume_max)
    h.update(repr(None if scene is None else (scene.depth_range, box)).encode())
    h.update(str(min_views).encode())
    return h.hexdigest()


def rig_geometry(cameras: list[Camera], scene: SceneInfo | None = None, *, min_views: int = 3) -> Rig:
    """The rig's geometry (`Rig`) from its calibrated cameras (full-size; angles do not depend on r).
    `min_views` (capped at the number of cameras) is how many cameras must see a point of the capture
    volume. Raises ValueError for fewer than two cameras. Computed once per rig and process (every task of
    a session asks for the same one)."""
    key = _cache_key(cameras, scene, min_views)
    if key not in _CACHE:
        if len(_CACHE) >= _CACHE_SIZE:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = _rig_geometry(cameras, scene, min_views, key)
    return _CACHE[key]


def _rig_geometry(cameras: list[Camera], scene: SceneInfo | None, min_views: int, key: str = "") -> Rig:
    if len(cameras) < 2:
        raise ValueError(f"a rig needs two cameras or more, got {[c.id for c in cameras]}")
    min_views = max(1, min(int(min_views), len(cameras)))
    ids = tuple(c.id for c in cameras)
    neighbour, angle, base, pairs = {}, {}, {}, {}
    for a in cameras:
        others = [b for b in cameras if b.id != a.id]
        b = min(others, key=lambda o: float(np.linalg.norm(a.center - o.center)))
        dist = float(np.linalg.norm(a.center - b.center))
        neighbour[a.id], angle[a.id], base[a.id] = b.id, _angle(a.optical_axis, b.optical_axis), dist
        for b2 in cameras:
            if ids.index(a.id) < ids.index(b2.id):
                pairs[f"{a.id}-{b2.id}"] = _angle(a.optical_axis, b2.optical_axis)
    centre = axes_meeting_point(cameras)
    dirs = [c.center - centre for c in cameras]
    spread = max(_angle(dirs[i], dirs[j]) for i in range(len(dirs)) for j in range(i + 1, len(dirs)))
    volume, source = capture_volume(cameras, scene, min_views, centre)
    floor = floor_face(cameras)
    return Rig(ids, neighbour, angle, base, centre, spread, volume, source, min_views, pairs, floor, key)


def choose_method(rig: Rig, stereo_opts: StereoOptions) -> tuple[str, str]:
    """("stereo" | "hull" | "fused", reason) from the rig's geometry (thresholds in the module's docstring).
    A camera has a usable stereo partner when its nearest neighbour's axis is within both STEREO_GOOD_ANGLE
    and the stereo path's own `max_pair_angle`. Every camera with one: stereo, or fused when the rig also
    spans FUSED_MIN_SPREAD around the subject (with three cameras or more); otherwise hull on a surround
    rig (spread >= HULL_MIN_SPREAD); a rig that is neither (two wide views on one side) keeps stereo where
    it has a pair at all, else hull."""
    limit = min(STEREO_GOOD_ANGLE, float(stereo_opts.max_pair_angle))
    good = [c for c in rig.cameras if rig.neighbour_angle[c] <= limit]
    surround = rig.spread_deg >= HULL_MIN_SPREAD and len(rig.cameras) >= 3
    wide = rig.spread_deg >= FUSED_MIN_SPREAD and len(rig.cameras) >= 3
    worst = max(rig.neighbour_angle.values())
    numbers = (
        f"{len(good)}/{len(rig.cameras)} cameras with a neighbour within {limit:g} deg "
        f"(widest neighbour {worst:.1f} deg), spread {rig.spread_deg:.1f} deg "
        f"(fused from {FUSED_MIN_SPREAD:g}, surround from {HULL_MIN_SPREAD:g})"
    )
    if len(good) == len(rig.cameras):
        if wide:
            return "fused", f"close neighbours around the subject, stereo inside the hull: {numbers}"
        return "stereo", f"narrow arc of close neighbours: {numbers}"
    if surround:
        return "hull", f"surround rig, too few close stereo pairs: {numbers}"
    any_pair = any(v <= float(stereo_opts.max_pair_angle) for v in rig.neighbour_angle.values())
    if any_pair:
        return "stereo", f"neither arc nor surround, stereo has a pair: {numbers}"
    return "hull", f"neither arc nor surround, no stereo pair: {numbers}"


def sparse_pays(rig: Rig, scene: SceneInfo | None, config: ReconConfig) -> tuple[bool, str]:
    """Whether the sparse stage (SIFT + triangulation with fixed poses) is worth running, and why. With
    known poses the dense CPU path takes only a depth range from it; that range is known without it from
    the config, the scene, or the rig's capture volume. It also does not pay where cameras are too far
    apart for SIFT to match (SIFT_MAX_ANGLE). `config.sparse` True or False forces the answer."""
    if isinstance(config.sparse, bool):
        return config.sparse, f"forced by config (sparse={config.sparse})"
    far = [c for c in rig.cameras if rig.neighbour_angle[c] > SIFT_MAX_ANGLE]
    if len(far) * 2 > len(rig.cameras):
        return False, (
            f"{len(far)}/{len(rig.cameras)} cameras have no neighbour within "
            f"{SIFT_MAX_ANGLE:g} deg "
            f"(nearest axes {min(rig.neighbour_angle.values()):.1f}-"
            f"{max(rig.neighbour_angle.values()):.1f} deg): SIFT would triangulate too few points"
        )
    if config.depth_range is not None:
        return False, "known poses and the config's depth range"
    if scene is not None and scene.depth_range is not None:
        return False, "known poses and the scene's depth range"
    if rig.volume_source != "seen around the axes' meeting point":
        return False, f"known poses and the depth range of the capture volume ({rig.volume_source})"
    return True, "no known depth range: the sparse points bound the disparities"


# m^2: a face cut over less than this (a 4.5 cm square, less than an arm's cross-section) is not warned of:
# a few stray voxels, not a person. On pose2sim_single's own volume the hull touches only the floor
# (feet: 0.0035 m^2 at r = 0.5, 0.0041 at r = 1, timestamp 10).
BOUNDARY_MIN_AREA = 0.002
_WARNED: dict[str, set[str]] = {}
_WARNED_LOCK = threading.Lock()


def boundary_warning(
    stats: dict[str, Any], rig: Rig, *, key: str | None = None, min_area: float = BOUNDARY_MIN_AREA
) -> str | None:
    """The one log line for a hull whose foreground the capture volume cuts off, from its stats'
    `boundary` (`hull.boundary`): per face touched over `min_area` m^2, not the floor (`Rig.floor`, where
    feet belong), the cameras whose silhouettes the face cuts, how far to grow it at least (the distance
    the silhouettes go on past it, plus PROBE_STEP, in 5 cm), and the session.toml keys to set, with values.
    A face no three cameras see past (`seen_beyond` 0) is named as a limit of the rig instead. Once per
    face and `key` (default the rig's key: its cameras, scene and volume) in this process; None when there
    is nothing new to say."""
    touched = {
        face: t
        for face, t in (stats.get("boundary") or {}).items()
        if face != rig.floor and float(t.get("area_m2", 0.0)) >= min_area
    }
    key = rig.key if key is None else key
    with _WARNED_LOCK:
        done = _WARNED.setdefault(key, set())
        new = {f: t for f, t in touched.items() if f not in done}
        done.update(new)
    if not new:
        return None
    lo, hi = (np.asarray(v, np.float64).copy() for v in rig.volume)
    parts, grown = [], []
    for face, t in sorted(new.items()):
        axis, sign = "xyz".index(face[1]), 1 if face[0] == "+" else -1
        cams = ", ".join(t.get("cameras") or []) or "no camera"
        beyond = float(t.get("beyond_m", 0.0))
        part = f"{face} face over {t['area_m2']:g} m^2 ({t['voxels']} voxels) in the views of {cams}"
        if float(t.get("seen_beyond", 1.0)) <= 0.0:
            parts.append(
                f"{part}; fewer than {rig.min_views} cameras see past it (the rig's view ends there: "
                "another camera or a smaller hull min_views would help, a larger volume would not)"
            )
            continue
        grow = math.ceil((beyond + PROBE_STEP) / 0.05 - 1e-9) * 0.05
        key_name = "volume_max" if sign > 0 else "volume_min"
        going = f"for all {PROBE_MAX:g} m probed" if beyond >= PROBE_MAX - 1e-9 else f"{beyond:.2f} m"
        parts.append(
            f"{part}, the silhouettes go on {going} past it: "
            f"grow {key_name} {face[1]} by at least {grow:.2f} m"
        )
        (hi if sign > 0 else lo)[axis] += sign * grow
        grown.append(face)
    lo, hi = np.floor(lo * 100.0) / 100.0, np.ceil(hi * 100.0) / 100.0  # centimetres, outwards
    now = f"now {_fmt(rig.volume[0])}..{_fmt(rig.volume[1])}, {rig.volume_source}"
    todo = (
        f"; in session.toml set [scene] volume_min = {_fmt(lo)}, volume_max = {_fmt(hi)} ({now})"
        if grown
        else f" ({now})"
    )
    return "capture volume cuts off foreground: " + "; ".join(parts) + todo


def _fmt(v: Any) -> str:
    return "[" + ", ".join(f"{float(x):.2f}" for x in np.asarray(v, np.float64)) + "]"
