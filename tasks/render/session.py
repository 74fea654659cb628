"""Deterministic renderer of demo capture sessions (issue 2 §3).

`render_session(scenario, out_dir)` writes a complete session folder that `CaptureSession.open`
reads: `session.toml` (cameras inline), `frames/<cam>/<ts:06d>.bmp`, `gt/<ts:06d>.ply`, the exact
visible geometry of each timestamp (the union of every camera's ray hits, with colour),
`gt_actors/<ts:06d>.ply`, the same for the actors alone (foreground scores, visual hull tests),
plus `render.json` recording the parameters so a second call with the same ones does nothing.
The rig is an arc in front of the scene (`layout="arc"`) or cameras around the action centre
(`layout="surround"`).

Every pixel is a ray cast through its centre with open3d's `RaycastingScene` (CPU) against real
triangle meshes (tasks/render/scene.py), coloured by procedural, view-independent texture and
Lambertian shading (tasks/render/texture.py). The static room is cast once per camera; each
timestamp only re-casts the pixels inside the actors' projected bounding box.

Frames are written as uncompressed BMP by default: lossless, and at 640x360 it decodes in ~1 ms where
PNG takes 12-30 ms (OpenCV's decoder), which the DD (5 gray frames per task) and every reconstruction
pay on each read. It is 0.69 MB a frame at 640x360 (PNG: 0.42 MB); `frame_format="png"` writes PNG.
Sessions rendered as PNG by older versions still read: the manifest names the frame folders and
`ImageFolderSource` reads any image suffix.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from edgerecon.tasks.capture.camera import Camera
from edgerecon.tasks.render.gt import StaticGroundTruth, thin, write_ply
from edgerecon.tasks.render.scene import (
    ACTION_CENTRE,
    ROOM_MAX,
    ROOM_MIN,
    SCENARIOS,
    MeshSet,
    actors_mesh,
    check_scenario,
)
from edgerecon.tasks.render.scene import static_mesh as _static_mesh
from edgerecon.tasks.render.texture import Texture, shade, to_bgr8

logger = logging.getLogger(__name__)

__all__ = [
    "FRAME_FORMATS",
    "SCENARIOS",
    "Hits",
    "RenderParams",
    "auto_gt_voxel",
    "cast",
    "colour_hits",
    "freeze_session",
    "render_session",
    "rig_cameras",
    "scene_at",
]

RENDERER_VERSION = 8  # 8: gt_actors/ and the rig layout
LAYOUTS = ("arc", "surround")
FRAME_FORMATS = {"bmp": ".bmp", "png": ".png"}  # frame_format -> file suffix; both lossless
DEFAULT_FRAME_FORMAT = "bmp"
HFOV_DEG = 60.0
RIG_RADIUS = 3.6  # metres from the action centre, horizontally
RIG_HEIGHT = 1.7  # camera centres above the floor
SURROUND_RADIUS = 3.0  # metres: a surround rig's cameras from the action centre (the room is 7.2 x 7.8 m)
# metres: the automatic ground-truth spacing is never finer. 25 mm is under a quarter of the default
# F-score tau of these rooms (1 % of the room's ~11 m diagonal, 0.11 m), and `fscore` thins both clouds to
# tau / 2 before comparing, so a finer ground truth costs load time on the critical path of every scored
# window (0.15 s a task at 12.5 mm, 467k points at 640x360) and disk, never accuracy.
MIN_AUTO_GT_VOXEL = 0.025
_WALL_MARGIN = 0.25  # metres a camera keeps from the room's walls


@dataclass(frozen=True)
class RenderParams:
    """Everything a render depends on; recorded in render.json.

    gt_voxel: the ground-truth cloud keeps one exact hit point per cube of this side (metres), the
    one nearest the cube's centre; 0 keeps every hit of every camera. render_session's default is
    auto_gt_voxel(width).
    """

    scenario: str
    cameras: int = 5
    timestamps: int = 40
    width: int = 640
    height: int = 360
    fps: float = 25.0
    seed: int = 0
    spacing_deg: float = 20.0
    gt_voxel: float = MIN_AUTO_GT_VOXEL
    frame_format: str = DEFAULT_FRAME_FORMAT
    layout: str = "arc"
    version: int = RENDERER_VERSION

    def check(self) -> None:
        check_scenario(self.scenario)
        if self.cameras < 1:
            raise ValueError(f"{self.cameras=} but expected at least 1 camera")
        if self.timestamps < 1:
            raise ValueError(f"{self.timestamps=} but expected at least 1 timestamp")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"{self.width=}x{self.height=} but expected at least 8x8 pixels")
        if not self.fps > 0:
            raise ValueError(f"{self.fps=} but expected a positive frame rate")
        if self.cameras > 1 and not 0 < self.spacing_deg < 180:
            raise ValueError(f"{self.spacing_deg=} but expected an angle in (0, 180) degrees")
        if self.gt_voxel < 0:
            raise ValueError(f"{self.gt_voxel=} but expected >= 0 metres")
        if self.frame_format not in FRAME_FORMATS:
            raise ValueError(f"{self.frame_format=} but expected one of {', '.join(FRAME_FORMATS)}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"{self.layout=} but expected one of {', '.join(LAYOUTS)}")
        # every camera fits the room
        rig_cameras(self.cameras, self.width, self.height, self.spacing_deg, layout=self.layout)


# ---------------------------------------------------------------- the rig
def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-to-camera rotation (rows x, y, z of the OpenCV camera frame) looking from centre at target."""
    z = target - centre
    z /= np.linalg.norm(z)
    y = np.array([0.0, -1.0, 0.0])  # image down is world down
    y = y - z * (y @ z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return np.stack([x, y, z])


def _to_wall(az: float) -> float:
    """Horizontal distance from the action centre, at azimuth ``az`` (radians, 0 along +z), to the nearest
    wall less _WALL_MARGIN: the farthest a surround camera may stand in that direction."""
    d = np.array([np.sin(az), np.cos(az)])  # (x, z)
    c = ACTION_CENTRE[[0, 2]]
    lo, hi = ROOM_MIN[[0, 2]] + _WALL_MARGIN, ROOM_MAX[[0, 2]] - _WALL_MARGIN
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, (hi - c) / d, np.where(d < 0, (lo - c) / d, np.inf))
    return float(t.min()) * (1.0 - 1e-9)  # on the margin's line, not a rounding error past it


def rig_cameras(n: int, width: int, height: int, spacing_deg: float, *, layout: str = "arc") -> list[Camera]:
    """n cameras looking at the action centre, 60 degree horizontal field of view. `layout="arc"`: on an
    arc in front of the scene, RIG_RADIUS away, neighbouring optical axes exactly spacing_deg apart (3D
    angle). `layout="surround"`: evenly around the action centre (360 / n degrees of azimuth apart, the
    first 45 degrees off the room's axes), SURROUND_RADIUS away or nearer where a wall is nearer (the
    room is not centred on the action: its back wall is 2.6 m behind it), so any count fits; spacing_deg
    is not used. Raises ValueError when an arc's camera would leave the room."""
    if layout not in LAYOUTS:
        raise ValueError(f"{layout=} but expected one of {', '.join(LAYOUTS)}")
    radius = RIG_RADIUS if layout == "arc" else SURROUND_RADIUS
    elev = np.arctan2(RIG_HEIGHT - ACTION_CENTRE[1], radius)
    s = np.radians(spacing_deg)
    # Azimuth step that makes the 3D angle between neighbouring axes equal s (they share elevation).
    cos_az = (np.cos(s) - np.sin(elev) ** 2) / np.cos(elev) ** 2
    step = float(np.arccos(np.clip(cos_az, -1.0, 1.0)))
    fx = (width / 2.0) / np.tan(np.radians(HFOV_DEG) / 2.0)
    K = np.array([[fx, 0.0, (width - 1) / 2.0], [0.0, fx, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    cams = []
    for k in range(n):
        az = (k - (n - 1) / 2.0) * step if layout == "arc" else np.radians(45.0) + 2.0 * np.pi * k / n
        dist = radius if layout == "arc" else min(radius, _to_wall(float(az)))
        centre = ACTION_CENTRE + np.array(
            [dist * np.sin(az), RIG_HEIGHT - ACTION_CENTRE[1], dist * np.cos(az)]
        )
        if np.any(centre < ROOM_MIN + _WALL_MARGIN) or np.any(centre > ROOM_MAX - _WALL_MARGIN):
            raise ValueError(
                f"{n} cameras {spacing_deg} degrees apart put cam{k} at {np.round(centre, 2).tolist()}, "
                f"outside the room {ROOM_MIN.tolist()}..{ROOM_MAX.tolist()} ({layout=}): fewer cameras or "
                "less spacing"
            )
        R = _look_at(centre, ACTION_CENTRE.astype(np.float64))
        cams.append(Camera(f"cam{k}", K.copy(), np.zeros(5), R, -R @ centre, width, height))
    return cams


# ---------------------------------------------------------------- ray casting
@dataclass
class Hits:
    """First hits of a block of rays: depth along the camera axis (inf on a miss), world points,
    unoriented normals, rest points and material ids (rows where `hit`)."""

    depth: np.ndarray
    hit: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    rest: np.ndarray
    material: np.ndarray


def auto_gt_voxel(width: int) -> float:
    """The default ground-truth spacing: one pixel's footprint at the rig's distance (the rendered
    resolution: 6.5 mm at 640 px wide), but not finer than MIN_AUTO_GT_VOXEL."""
    fx = (width / 2.0) / np.tan(np.radians(HFOV_DEG) / 2.0)
    return float(round(max(RIG_RADIUS / fx, MIN_AUTO_GT_VOXEL), 6))


def _rays(cam: Camera, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rays (N, 6) through pixel coordinates (u, v), directions scaled so t_hit is camera depth."""
    M = cam.R.T @ np.linalg.inv(cam.K)  # pixel (u, v, 1) -> world direction with camera z = 1
    u = np.asarray(u, dtype=np.float64).reshape(-1, 1)
    v = np.asarray(v, dtype=np.float64).reshape(-1, 1)
    rays = np.empty((u.shape[0], 6), dtype=np.float32)
    rays[:, :3] = cam.center
    rays[:, 3:] = u * M[:, 0] + v * M[:, 1] + M[:, 2]
    return rays


def _scene(mesh: MeshSet):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.triangles, dtype=np.uint32)),
    )
    return scene


def cast(mesh: MeshSet, cam: Camera, u: np.ndarray, v: np.ndarray, scene=None) -> Hits:
    """Cast rays of `cam` through pixel coordinates u, v (same shape) against `mesh`."""
    import open3d as o3d

    scene = scene if scene is not None else _scene(mesh)
    rays = _rays(cam, np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64))
    ans = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    t_hit = ans["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t_hit)
    prim = ans["primitive_ids"].numpy()[hit].astype(np.int64)
    uv = ans["primitive_uvs"].numpy()[hit].astype(np.float64)
    tri = mesh.triangles[prim]
    # Embree's barycentrics: p = (1 - u - v) v0 + u v1 + v v2.
    w = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    rest = np.einsum("nk,nkd->nd", w, mesh.rest[tri])
    points = cam.center + t_hit[hit, None] * rays[hit, 3:].astype(np.float64)
    normals = ans["primitive_normals"].numpy()[hit]  # either orientation: shading is two-sided
    return Hits(
        depth=np.where(hit, t_hit, np.inf).reshape(np.shape(u)),
        hit=hit.reshape(np.shape(u)),
        points=points,
        normals=normals,
        rest=rest,
        material=mesh.material[prim],
    )


def colour_hits(
    texture: Texture, hits: Hits, select: np.ndarray | None = None, chunk: int = 1 << 18
) -> np.ndarray:
    """Shaded RGB (N, 3) in [0, 1] of the hit rows (optionally a boolean subset). Chunks run on a
    thread pool (numpy releases the GIL); each chunk is independent, so the result is deterministic."""
    rest, material, normals = hits.rest, hits.material, hits.normals
    if select is not None:
        rest, material, normals = rest[select], material[select], normals[select]
    out = np.empty((rest.shape[0], 3), dtype=np.float32)

    def run(i: int) -> None:
        sl = slice(i, i + chunk)
        out[sl] = shade(texture.colour(rest[sl], material[sl]), normals[sl])

    starts = range(0, rest.shape[0], chunk)
    if len(starts) <= 1:
        for i in starts:
            run(i)
    else:
        with ThreadPoolExecutor(max_workers=min(len(starts), os.cpu_count() or 1)) as pool:
            list(pool.map(run, starts))
    return out


def scene_at(scenario: str, t: float, seed: int = 0) -> MeshSet:
    """The whole scene (room, furniture and actors) posed at time t seconds, as one mesh."""
    return MeshSet.merge([_static_mesh(scenario), actors_mesh(scenario, t, seed)])


def _actor_box(mesh: MeshSet, cam: Camera) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (u0, v0, u1, v1), end-exclusive, that holds the mesh's projection; None if
    it is off-image. The whole image when a vertex is behind the camera."""
    uv, z = cam.project(mesh.vertices)
    if np.any(z <= 1e-3):
        return 0, 0, cam.width, cam.height
    u0 = max(int(np.floor(uv[:, 0].min())) - 1, 0)
    v0 = max(int(np.floor(uv[:, 1].min())) - 1, 0)
    u1 = min(int(np.ceil(uv[:, 0].max())) + 2, cam.width)
    v1 = min(int(np.ceil(uv[:, 1].max())) + 2, cam.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, v0, u1, v1


# ---------------------------------------------------------------- the session
def _same_render(out_dir: Path, params: RenderParams) -> bool:
    meta = out_dir / "render.json"
    if not meta.is_file():
        return False
    try:
        recorded = json.loads(meta.read_text()).get("params")
    except (OSError, json.JSONDecodeError):
        return False
    if recorded != asdict(params):
        return False
    frames_ok = all(
        len(list((out_dir / "frames" / f"cam{k}").glob("*" + FRAME_FORMATS[params.frame_format])))
        == params.timestamps
        for k in range(params.cameras)
    )
    return (
        frames_ok
        and (out_dir / "session.toml").is_file()
        and len(list((out_dir / "gt").glob("*.ply"))) == params.timestamps
        and len(list((out_dir / "gt_actors").glob("*.ply"))) == params.timestamps
    )


_OURS = ("frames", "gt", "gt_actors", "session.toml", "render.json")


def _warm_references(folder: Path) -> None:
    """The ground truth in the form every scored task compares (thinned at the session's default tau / 2,
    `quality.prepare_reference`), made once with the session rather than by every run that scores it."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.quality import default_tau, warm_references

    sess = CaptureSession.open(folder / "session.toml")
    if sess.reference is not None:
        warm_references([sess.reference.cloud(ts) for ts in sess.timestamps], default_tau(sess))


def _check_target(out_dir: Path, overwrite: bool) -> None:
    """Refuse a target that is a file, or a folder holding session files that no render wrote."""
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"{out_dir} exists and is not a folder")
    if out_dir.is_dir() and not overwrite and not (out_dir / "render.json").is_file():
        foreign = [n for n in _OURS if (out_dir / n).exists()]
        if foreign:
            raise FileExistsError(
                f"{out_dir} holds {foreign} that no render wrote; pass overwrite=True to replace them"
            )


def _publish(tmp: Path, out_dir: Path, params: RenderParams) -> None:
    """Move a finished render from tmp into out_dir. A rename is atomic when out_dir is absent or
    empty, so two processes rendering the same session at once both end with a complete one."""
    try:
        os.rename(tmp, out_dir)
        return
    except OSError:
        pass
    if _same_render(out_dir, params):  # someone else just published the same render
        shutil.rmtree(tmp)
        return
    (out_dir / "render.json").unlink(missing_ok=True)  # moved last: marks a complete render
    for name in _OURS:
        old = out_dir / name
        if old.is_dir():
            shutil.rmtree(old)
        elif old.exists():
            old.unlink()
    for name in _OURS:
        os.replace(tmp / name, out_dir / name)
    tmp.rmdir()


def render_session(
    scenario: str,
    out_dir: Path,
    *,
    cameras: int = 5,
    timestamps: int = 40,
    width: int = 640,
    height: int = 360,
    fps: float = 25.0,
    seed: int = 0,
    spacing_deg: float = 20.0,
    overwrite: bool = False,
    gt_voxel: float | None = None,
    frame_format: str = DEFAULT_FRAME_FORMAT,
    layout: str = "arc",
) -> Path:
    """Render `scenario` (one of SCENARIOS) into out_dir and return the path of its session.toml.

    Motion is a function of t = ts / fps seconds. If out_dir already holds a complete render with the
    same parameters it is returned untouched unless overwrite. gt_voxel (metres) thins the ground
    truth to one exact hit per voxel; None picks auto_gt_voxel(width), 0 keeps every hit.
    frame_format: "bmp" (default, fastest to decode) or "png" (smaller), both lossless. layout: "arc"
    (default) or "surround" (`rig_cameras`). The
    render is written to a temporary sibling folder and moved in when complete. Raises ValueError
    for an unknown scenario or a bad parameter, FileExistsError if out_dir holds session files
    that no render wrote (unless overwrite).
    """
    if gt_voxel is None:
        gt_voxel = auto_gt_voxel(width)
    params = RenderParams(
        scenario,
        cameras,
        timestamps,
        width,
        height,
        float(fps),
        seed,
        float(spacing_deg),
        float(gt_voxel),
        frame_format,
        layout,
    )
    params.check()
    out_dir = Path(out_dir)
    if not overwrite and _same_render(out_dir, params):
        logger.info("%s already holds this render; not re-rendering", out_dir)
        return out_dir / "session.toml"
    _check_target(out_dir, overwrite)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.rendering-", dir=out_dir.parent))
    try:
        _render_into(tmp, params)
        _warm_references(tmp)
        _publish(tmp, out_dir, params)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    logger.info(
        "rendered %s: %d cameras x %d timestamps at %dx%d into %s",
        scenario,
        cameras,
        timestamps,
        width,
        height,
        out_dir,
    )
    return out_dir / "session.toml"


def freeze_session(session_toml: Path, out_dir: Path, timestamp: int) -> Path:
    """A copy of a rendered session in which nothing moves: every camera's frame of every timestamp, and
    `gt/`, `gt_actors/` likewise, is the one of `timestamp` (hard links where the filesystem allows).
    A person who keeps still is then in every frame and in the median background (issue 20's frozen
    scene). Returns the copy's session.toml; `out_dir` must not exist yet."""
    src = Path(session_toml).parent
    out_dir = Path(out_dir)
    if out_dir.exists():
        raise FileExistsError(f"{out_dir} exists")
    out_dir.mkdir(parents=True)
    shutil.copyfile(src / "session.toml", out_dir / "session.toml")
    folders = [Path("gt"), Path("gt_actors")] + [
        p.relative_to(src) for p in sorted((src / "frames").iterdir()) if p.is_dir()
    ]
    for rel in folders:
        files = sorted(f for f in (src / rel).iterdir() if f.is_file())
        still = next((f for f in files if f.stem == f"{int(timestamp):06d}"), None)
        if still is None:
            raise ValueError(f"{src / rel} has no file for timestamp {timestamp}")
        (out_dir / rel).mkdir(parents=True)
        for f in files:
            target = out_dir / rel / (f.stem + still.suffix)
            try:
                os.link(still, target)
            except OSError:
                shutil.copyfile(still, target)
    (out_dir / "frozen.json").write_text(json.dumps({"source": str(src), "timestamp": int(timestamp)}))
    return out_dir / "session.toml"


def _render_into(out_dir: Path, params: RenderParams) -> None:
    """Write the whole session (frames, gt, session.toml, render.json last) into an empty folder."""
    p = params
    cams = rig_cameras(p.cameras, p.width, p.height, p.spacing_deg, layout=p.layout)
    footprint = RIG_RADIUS / cams[0].K[0, 0]
    texture = Texture.from_seed(p.seed, footprint)
    static = _static_mesh(p.scenario)
    static_scene = _scene(static)
    gt = StaticGroundTruth(p.gt_voxel)
    base_images, base_depth = [], []
    vv, uu = np.mgrid[0 : p.height, 0 : p.width].astype(np.float64)
    for cam in cams:
        hits = cast(static, cam, uu, vv, static_scene)
        if not hits.hit.all():
            raise RuntimeError(f"{cam.id}: {int((~hits.hit).sum())} rays leave the closed room")
        rgb = colour_hits(texture, hits)
        base_images.append(to_bgr8(rgb).reshape(p.height, p.width, 3))
        base_depth.append(hits.depth)
        gt.add_camera(hits.points, rgb)
    gt.finish()
    for cam in cams:
        (out_dir / "frames" / cam.id).mkdir(parents=True, exist_ok=True)
    (out_dir / "gt").mkdir(exist_ok=True)
    (out_dir / "gt_actors").mkdir(exist_ok=True)
    for ts in range(p.timestamps):
        _render_timestamp(out_dir, p, ts, cams, texture, gt, base_images, base_depth)
    all_depths = np.concatenate([d.ravel() for d in base_depth])
    (out_dir / "session.toml").write_text(
        _manifest_text(p, cams, (float(all_depths.min()), float(all_depths.max())))
    )
    (out_dir / "render.json").write_text(
        json.dumps({"params": asdict(p), "footprint_m": footprint}, indent=2)
    )


def _render_timestamp(
    out_dir: Path,
    params: RenderParams,
    ts: int,
    cams: list[Camera],
    texture: Texture,
    gt: StaticGroundTruth,
    base_images: list[np.ndarray],
    base_depth: list[np.ndarray],
) -> None:
    import cv2

    actors = actors_mesh(params.scenario, ts / params.fps, params.seed)
    scene = _scene(actors)
    occluded: list[np.ndarray] = []
    pts, col = [], []
    for k, cam in enumerate(cams):
        img = base_images[k].copy()
        box = _actor_box(actors, cam)
        if box is not None:
            u0, v0, u1, v1 = box
            vv, uu = np.mgrid[v0:v1, u0:u1].astype(np.float64)
            hits = cast(actors, cam, uu, vv, scene)
            front = hits.hit & (hits.depth < base_depth[k][v0:v1, u0:u1])
            sel = front[hits.hit]  # which of the hit rows are in front of the room
            rgb = colour_hits(texture, hits, sel)
            sub = img[v0:v1, u0:u1]
            sub[front] = to_bgr8(rgb)
            rows, cols = np.nonzero(front)
            occluded.append(k * params.width * params.height + (rows + v0) * params.width + (cols + u0))
            pts.append(hits.points[sel])
            col.append(rgb)
        suffix = FRAME_FORMATS[params.frame_format]
        options = [cv2.IMWRITE_PNG_COMPRESSION, 1] if suffix == ".png" else []
        if not cv2.imwrite(str(out_dir / "frames" / cam.id / f"{ts:06d}{suffix}"), img, options):
            raise OSError(f"could not write frame {ts} of {cam.id} into {out_dir}")
    s_pts, s_col = gt.visible(np.concatenate(occluded) if occluded else np.zeros(0, np.int64))
    a_pts, a_col = np.zeros((0, 3)), np.zeros((0, 3), np.float32)
    if pts:
        a_pts, a_col = thin(np.concatenate(pts), np.concatenate(col), params.gt_voxel)
        s_pts, s_col = np.concatenate([s_pts, a_pts]), np.concatenate([s_col, a_col])
    write_ply(out_dir / "gt" / f"{ts:06d}.ply", s_pts, s_col)
    write_ply(out_dir / "gt_actors" / f"{ts:06d}.ply", a_pts, a_col)


def _fmt(x: object) -> str:
    if isinstance(x, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_fmt(v) for v in x) + "]"
    if isinstance(x, (float, np.floating)):
        return repr(float(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return json.dumps(str(x))


def _manifest_text(params: RenderParams, cams: list[Camera], depth: tuple[float, float]) -> str:
    """session.toml per docs/session-format.md, cameras inline."""
    lines = [
        f"# Rendered by edgerecon.tasks.render.session ({params.scenario}, seed {params.seed}); "
        "see render.json",
        f"name = {_fmt(params.scenario)}",
        f"fps = {_fmt(params.fps)}",
        f"timestamps = {params.timestamps}",
        "",
    ]
    for cam in cams:
        d = cam.to_dict()
        lines += ["[[cameras]]", f"id = {_fmt(cam.id)}", f"source = {_fmt('frames/' + cam.id)}"]
        lines += [f"{key} = {_fmt(d[key])}" for key in ("K", "dist", "R", "t", "width", "height")]
        lines.append("")
    lines += ["[reference]", 'kind = "rendered"', 'path = "gt"', ""]
    lo, hi = max(0.05, 0.9 * depth[0]), 1.1 * depth[1]
    lines += [
        "[scene]",
        f"depth_range = {_fmt([lo, hi])}",
        f"bbox_min = {_fmt(ROOM_MIN)}",
        f"bbox_max = {_fmt(ROOM_MAX)}",
        "",
    ]
    return "\n".join(lines)
