"""Static background once, changing foreground per task (ReconConfig(foreground="split")).

The rig and the room do not move: each camera's background frame is the per-pixel median of a few
timestamps (`ReconConfig.background="median"`) or, by default ("still"), each pixel's median over those of
them in which it did not move (`still_median`): a person who moves about in place covers the middle of the
frame in most frames and stays in a plain median, but not in the frames where that pixel is still. Its
cloud is reconstructed once per ratio r and configuration and cached under
`out_dir/background/<config key>/r<r:.2f>/`. What is cached depends only on the session (its frames'
sources, calibration and timestamps: `session.session_fingerprint`) and the configuration, never on
which task built it first: the frames are `background_timestamps` of the whole session, the depth range is
`background_depth_range` (config, scene, default; not a task's sparse points), and a cache written for
another session, configuration or depth range is rebuilt. Each task then matches only the pixels that
differ from the background (dilated), and its cloud is the cached background plus that foreground. The
authors' earlier work split scenes the same way; `benchmarks/` compares it with per-task full reconstruction.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from edgerecon.tasks.atomic import atomic_path, write_image_atomic, write_json_atomic
from edgerecon.tasks.capture.camera import Camera
from edgerecon.tasks.capture.frames import resize
from edgerecon.tasks.capture.session import CaptureSession, Task, session_fingerprint
from edgerecon.tasks.errors import ReconstructionFailed, SessionError
from edgerecon.tasks.recon import person_masks as pm
from edgerecon.tasks.recon.config import ReconConfig
from edgerecon.tasks.recon.hull import fill_silhouette
from edgerecon.tasks.recon.stereo import StereoOptions, auto_voxel, dense_cpu, fuse, select_pairs

logger = logging.getLogger(__name__)

# The cache's files: compact JSON, readable by every worker's user, not fsynced (a lost cache is rebuilt).
_CACHE_JSON: dict[str, Any] = {"indent": None, "newline": False, "durable": False, "private": False}


CACHE_VERSION = 3  # bump when what the cache holds changes
# The static background is built at the smallest of these ratios at or above a task's r and serves every
# task up to it: the controller picks r per epoch from a continuum, and one background build per distinct
# r (each a full stereo pass over the room) would cost the adaptive strategies far more than a fixed r.
# The background is static, so a finer one is only better; the task's own pixels stay at its r.
BACKGROUND_LADDER = (0.25, 0.5, 0.75, 1.0)


def background_ratio(r: float) -> float:
    """The ladder ratio whose background serves a task at ratio r (BACKGROUND_LADDER)."""
    return next((x for x in BACKGROUND_LADDER if x >= float(r) - 1e-9), 1.0)


FRAMES_INFO = "frames.json"


# Where backgrounds are kept when set (the environment of the worker processes): one folder shared by
# every run of the same session, as the demo and the session benchmark do for the runs they compare (a
# rig's static background is built once; each cache entry is checked against its session, configuration
# and depth range, so a folder can hold several). Unset: `<out_dir>/background`, one per output folder.
ENV_BACKGROUND_DIR = "EDGERECON_BACKGROUND_DIR"


def background_dir(
    out_dir: Path, r: float, config_key: str | None = None, session: CaptureSession | None = None
) -> Path:
    """The cache folder of the background at ratio r for one configuration (`ReconConfig.key()`): under
    `out_dir/background`, or under $EDGERECON_BACKGROUND_DIR/<session digest> when that is set."""
    shared = os.environ.get(ENV_BACKGROUND_DIR)
    if shared and session is not None:
        base = Path(shared) / session_fingerprint(session)["digest"]
    else:
        base = Path(out_dir) / "background"
    return (base if config_key is None else base / config_key) / f"r{float(r):.2f}"


def background_depth_range(session: CaptureSession, config: ReconConfig) -> tuple[float, float]:
    """The depth range the background is matched over: the config's, else the scene's, else the config's
    default. Never a task's sparse range, so the cached background is the same whichever task builds it."""
    rng = config.depth_range or session.scene.depth_range or config.default_depth_range
    return float(rng[0]), float(rng[1])


def _frames_stamp(session: CaptureSession, config: ReconConfig) -> dict[str, Any]:
    """What the cached background frames were made from (compared before they are reused)."""
    return {
        "version": CACHE_VERSION,
        "session": session_fingerprint(session)["digest"],
        "timestamps": background_timestamps(session, config.background_timestamps),
    }


def background_timestamps(session: CaptureSession, n: int) -> list[int]:
    """`n` timestamps spread evenly over the session (all of them when it has fewer)."""
    ts = session.timestamps
    idx = np.unique(np.linspace(0, len(ts) - 1, max(1, min(n, len(ts)))).round().astype(int))
    return [ts[i] for i in idx]


def background_frames(
    session: CaptureSession, r: float, config: ReconConfig, out_dir: Path
) -> dict[str, np.ndarray]:
    """Each camera's background at ratio r: the per-pixel median of its frames at
    `background_timestamps`. Cached as PNGs; returns BGR uint8 images keyed by camera id."""
    folder = background_dir(out_dir, r, config.key(), session)
    files = {c: folder / f"{c}.png" for c in session.camera_ids}
    stamp = _frames_stamp(session, config)
    info_file = folder / FRAMES_INFO
    if _read_json(info_file) == stamp and (cached := _read_images(files)) is not None:
        return cached
    folder.mkdir(parents=True, exist_ok=True)
    stamps = stamp["timestamps"]
    out = {}
    for cid in session.camera_ids:
        frames, still, errors = [], [], []
        for ts in stamps:  # one unreadable frame must not spoil the background of every task
            try:
                frame = session.frame(cid, ts, r)
                if config.background == "still":
                    still.append(
                        still_mask(
                            frame, _neighbour_frames(session, cid, ts, r, config), config.foreground_threshold
                        )
                    )
                frames.append(frame)
            except SessionError as exc:
                errors.append(exc.reason)
        if not frames:
            raise ReconstructionFailed(stamps[0], "background frames unreadable", camera=cid, error=errors[0])
        img = still_median(frames, still) if still else np.median(np.stack(frames), axis=0).astype(np.uint8)
        write_image_atomic(files[cid], img, durable=False, private=False)
        out[cid] = img
    write_json_atomic(info_file, stamp, **_CACHE_JSON)
    return out


MOTION_SIDE = 480  # pixels: motion is found on frames brought to at most this longest side
# A moving body's uniform interior (skin, a shirt) shows no change from frame to frame: motion is grown by a
# disc of this share of the image diagonal, so the whole body counts as moving where its edges do.
MOTION_GROW_SHARE = 0.04


def _neighbour_frames(
    session: CaptureSession, cid: str, ts: int, r: float, config: ReconConfig
) -> list[np.ndarray]:
    """The frames of camera `cid` `config.background_motion_s` before and after `ts` (at least one
    timestamp away; those that exist and read)."""
    order = session.timestamps
    i = order.index(ts)
    step = max(1, round(config.background_motion_s * float(session.fps)))
    out = []
    for j in {max(i - step, 0), min(i + step, len(order) - 1)} - {i}:
        try:
            out.append(session.frame(cid, order[j], r))
        except SessionError:
            continue
    return out


def still_mask(frame: np.ndarray, neighbours: list[np.ndarray], threshold: float) -> np.ndarray:
    """Where `frame` (BGR) did not move: no neighbouring frame (same size) differs from it there by more
    than `threshold` grey levels in any channel, after the motion is grown by `MOTION_GROW_SHARE`. Found
    at most `MOTION_SIDE` pixels long and brought back to the frame's size; bool. No neighbour: all still."""
    h, w = frame.shape[:2]
    scale = min(1.0, MOTION_SIDE / max(h, w))
    size = (max(1, round(w * scale)), max(1, round(h * scale)))

    def small(img: np.ndarray) -> np.ndarray:
        return cv2.resize(img, size, interpolation=cv2.INTER_AREA) if scale < 1.0 else img

    f = small(frame)
    moving: np.ndarray = np.zeros(f.shape[:2], np.uint8)  # declared: numpy reads this shape as tuple[()]
    for nb in neighbours:
        d = cv2.absdiff(f, small(nb))
        moving |= ((d.max(axis=2) if d.ndim == 3 else d) > threshold).astype(np.uint8)
    k = max(3, round(MOTION_GROW_SHARE * float(np.hypot(*moving.shape))) | 1)
    moving = cv2.dilate(moving, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    if scale < 1.0:
        moving = cv2.resize(moving, (w, h), interpolation=cv2.INTER_NEAREST)
    return moving == 0


def still_median(frames: list[np.ndarray], still: list[np.ndarray], rows: int = 128) -> np.ndarray:
    """Each pixel's median over the frames in which it is still (LaBGen's idea: Laugraud, Piérard & Van
    Droogenbroeck 2017, the median of the samples that motion detection calls background); the plain
    median where a pixel is still in none. `frames`: same-size uint8 images; `still`: one bool mask each.
    The median of the kept samples is read from a sort with the others pushed past 255 (no NaN median: a
    sort of small integers is several times faster); `rows` image rows at a time bound the memory."""
    if len(still) != len(frames):
        raise ValueError(f"{len(frames)} frames but {len(still)} still masks")
    stack = np.stack(frames)
    keep = np.stack(still)
    if keep.shape != stack.shape[:3]:
        raise ValueError(f"still masks {keep.shape[1:]} but frames {stack.shape[1:3]}")
    out = np.empty(stack.shape[1:], np.uint8)
    for y in range(0, stack.shape[1], rows):
        k = keep[:, y : y + rows]
        k = k | ~k.any(axis=0, keepdims=True)  # never still: every frame counts (the plain median)
        vals = stack[:, y : y + rows].astype(np.uint16)
        vals[~k] = 256  # past every sample: sorted to the end
        vals.sort(axis=0)
        n = k.sum(axis=0)  # kept samples per pixel, >= 1
        shape = (1, *n.shape) + (1,) * (vals.ndim - 3)  # broadcasts over the colour channels
        lo, hi = ((n - 1) // 2).reshape(shape), (n // 2).reshape(shape)
        mid = np.take_along_axis(vals, lo, axis=0)[0] + np.take_along_axis(vals, hi, axis=0)[0]
        out[y : y + rows] = mid // 2  # as np.median(...).astype(np.uint8): the middle two's mean, floored
    return out


def _read_images(files: dict[str, Path]) -> dict[str, np.ndarray] | None:
    """The cached BGR images keyed as `files`; None when one is missing or does not decode (built again)."""
    out: dict[str, np.ndarray] = {}
    for key, path in files.items():
        img = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
        if img is None:
            return None
        out[key] = img
    return out


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def background_cloud(
    session: CaptureSession, r: float, depth_range: tuple[float, float], config: ReconConfig, out_dir: Path
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """The background's world points (N, 3) and BGR colours, reconstructed once per (r, config), fused
    with the task's voxel and cached (`cloud.npz`, `info.json`). Returns them with the info (`build_s`,
    `points`, `cached`)."""
    key = config.key()
    folder = background_dir(out_dir, r, key, session)
    npz, info_file = folder / "cloud.npz", folder / "info.json"
    stamp = _frames_stamp(session, config)
    depth = [float(depth_range[0]), float(depth_range[1])]
    if npz.is_file() and info_file.is_file():
        info = _read_json(info_file) or {}
        if (
            info.get("config_key") == key
            and info.get("version") == CACHE_VERSION
            and info.get("session") == stamp["session"]
            and info.get("depth_range") == depth
        ):
            data = np.load(npz)
            return data["xyz"], data["bgr"], {**info, "cached": True}
    t = time.perf_counter()
    frames = background_frames(session, r, config, out_dir)
    cams = {c.id: session.camera(c.id, r) for c in session.cameras}
    note = None
    opts = _background_stereo(cams, config)
    if opts is not config.stereo and opts is not None:
        note = (
            f"no camera pair within {config.stereo.max_pair_angle} degrees: the static scene matched with "
            f"the wider pairs of background_stereo (within {opts.max_pair_angle} degrees)"
        )
    scales: list[float] = [1.0]
    if opts is not None:
        bbox = config.bbox(session.scene)
        dense = dense_cpu(frames, cams, depth_range, opts, None, bbox)
        xyz_parts, bgr_parts = [dense.xyz], [dense.bgr]
        if note is not None:  # the wide pairs: also matched coarser, where uniform patches defeat the window
            for s in config.background_scales:
                small = {c: resize(img, s) for c, img in frames.items()}
                coarse = dense_cpu(
                    small, {c: cam.scaled(s) for c, cam in cams.items()}, depth_range, opts, None, bbox
                )
                xyz_parts.append(coarse.xyz)
                bgr_parts.append(coarse.bgr)
                scales.append(float(s))
        voxel = config.voxel or auto_voxel(cams, depth_range, config.voxel_pixels)
        pcd = fuse(
            np.concatenate(xyz_parts), np.concatenate(bgr_parts), voxel, outlier_std=config.outlier_std
        )
        xyz = np.asarray(pcd.points, np.float64)
        bgr = np.clip(np.asarray(pcd.colors)[:, ::-1] * 255.0 + 0.5, 0, 255).astype(np.uint8)
    else:  # no pair even for the wide background stereo: the room stays empty, the foreground is the hull's
        xyz, bgr = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        widest = max(config.stereo.max_pair_angle, getattr(config.background_stereo, "max_pair_angle", 0.0))
        note = f"no camera pair within {widest} degrees: no background points"
    info = {
        "config_key": key,
        "version": CACHE_VERSION,
        "build_s": time.perf_counter() - t,
        "points": len(xyz),
        "timestamps": stamp["timestamps"],
        "session": stamp["session"],
        "depth_range": depth,
        "note": note,
        "scales": scales,
    }
    with atomic_path(npz) as tmp:
        np.savez(tmp, xyz=xyz, bgr=bgr)
    write_json_atomic(info_file, info, **_CACHE_JSON)
    logger.info("background at r=%.2f: %d points in %.2f s", r, info["points"], info["build_s"])
    return xyz, bgr, {**info, "cached": False}


def _background_stereo(cams: dict[str, Camera], config: ReconConfig) -> StereoOptions | None:
    """The stereo options the static scene is matched with: the task's own where they pair cameras, else
    the wider `config.background_stereo` where those do (a surround rig), else None (no pair at all)."""
    if select_pairs(cams, config.stereo):
        return config.stereo
    wide = config.background_stereo
    return wide if wide is not None and select_pairs(cams, wide) else None


SILHOUETTE_SHARE = 0.03  # closing disc and search margin of `refine_silhouette`, share of the image diagonal
SILHOUETTE_SIDE = 480  # pixels: GrabCut runs on the person's box brought to at most this longest side


def refine_silhouette(
    image: np.ndarray,
    mask: np.ndarray,
    *,
    share: float = SILHOUETTE_SHARE,
    side: int = SILHOUETTE_SIDE,
    iterations: int = 2,
) -> np.ndarray:
    """The whole silhouette from a difference mask with holes: GrabCut (Rother, Kolmogorov & Blake 2004,
    colour models + graph cut) seeded by the mask. A person who barely moves over the session stays partly
    in the median background, and the difference to it leaves only the parts that moved; the pixels that
    differ are certain foreground, the closed and filled mask probable foreground, a margin of `share` of
    the image diagonal around it probable background, the rest certain background. Everything runs on the
    box around the seeds brought to at most `side` pixels long (the result is brought back to the image's
    size); seeded, so the same inputs give the same mask. Returns a bool mask of the image's size."""
    m = np.asarray(mask, bool)
    if not m.any():
        return m
    margin = max(3, round(share * float(np.hypot(*m.shape))))
    ys, xs = np.nonzero(m)
    y0, y1 = max(int(ys.min()) - 2 * margin, 0), min(int(ys.max()) + 2 * margin + 1, m.shape[0])
    x0, x1 = max(int(xs.min()) - 2 * margin, 0), min(int(xs.max()) + 2 * margin + 1, m.shape[1])
    box = m[y0:y1, x0:x1].astype(np.uint8)
    img = image[y0:y1, x0:x1]
    img = img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    scale = min(1.0, side / max(box.shape))
    if scale < 1.0:
        size = (max(1, round(box.shape[1] * scale)), max(1, round(box.shape[0] * scale)))
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        box = (cv2.resize(box * 255, size, interpolation=cv2.INTER_AREA) > 0).astype(np.uint8)
    k = max(3, round(margin * scale) | 1)
    small = box > 0
    filled = fill_silhouette(small, k / float(np.hypot(*small.shape)))
    region = cv2.dilate(filled.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0
    seeds: np.ndarray = np.full(small.shape, cv2.GC_BGD, np.uint8)  # declared: as in still_mask
    seeds[region] = cv2.GC_PR_BGD
    seeds[filled] = cv2.GC_PR_FGD
    seeds[small] = cv2.GC_FGD
    if (seeds == cv2.GC_BGD).any() or (seeds == cv2.GC_PR_BGD).any():
        cv2.setRNGSeed(0)  # GrabCut's k-means draws from OpenCV's RNG
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        no_rect = (0, 0, 0, 0)  # read only with GC_INIT_WITH_RECT; the seeds are the mask
        cv2.grabCut(np.ascontiguousarray(img), seeds, no_rect, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    fg = ((seeds == cv2.GC_FGD) | (seeds == cv2.GC_PR_FGD)).astype(np.uint8)
    if scale < 1.0:
        fg = cv2.resize(fg, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
    out = np.zeros(m.shape, bool)
    out[y0:y1, x0:x1] = fg > 0
    return out | m


def difference_masks(
    session: CaptureSession, task: Task, config: ReconConfig, out_dir: Path
) -> dict[str, np.ndarray]:
    """Per camera, the pixels whose colour differs from the static background by more than
    `config.foreground_threshold` grey levels (in any channel), opened to drop noise: bool masks keyed by
    camera id, undilated and not completed (`foreground_masks` grows or completes them)."""
    bg = background_frames(session, background_ratio(task.r), config, out_dir)
    opener = np.ones((3, 3), np.uint8)
    masks = {}
    for cid, img in task.images.items():
        ref = bg[cid]
        if ref.shape[:2] != img.shape[:2]:  # the ladder's background, brought to this task's size
            ref = cv2.resize(ref, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_AREA)
        diff = cv2.absdiff(img, ref)
        diff = diff.max(axis=2) if diff.ndim == 3 else diff
        m = (diff > config.foreground_threshold).astype(np.uint8)
        masks[cid] = cv2.morphologyEx(m, cv2.MORPH_OPEN, opener) > 0
    return masks


# metres: the least extent of a person (head and shoulders; a body lying end-on) that a person-mask
# component must have at the far end of the capture volume to count as a still person (`still_people_masks`)
PERSON_MIN_EXTENT = 0.5


def still_people_masks(
    task: Task, masks: dict[str, np.ndarray], config: ReconConfig, far: float | None = None
) -> tuple[dict[str, np.ndarray] | None, dict[str, Any]]:
    """What the person segmenter adds to the motion `masks` of the task's frames, when `config.person_masks`
    is on and the model is installed: the person components that motion does not hold and that are at
    least PERSON_MIN_EXTENT long at depth `far` (`person_masks.still_people`). Returns those masks (None
    when the segmenter did not run) and what ran, for the record: `sources` (["motion"] or ["motion",
    <segmenter>]), `person_share` (the mean share of a frame the person masks hold), `added_share` (what
    they add to the motion masks), `person_s`; or `person` saying why the segmenter did not run."""
    if not config.person_masks:
        return None, {"sources": ["motion"], "person": "off (ReconConfig.person_masks)"}
    seg = pm.default_segmenter()
    if seg is None:
        return None, {"sources": ["motion"], "person": f"no model at {pm.model_path()}"}
    t = time.perf_counter()
    people = pm.person_masks({c: task.images[c] for c in masks}, seg) or {}
    info: dict[str, Any] = {"sources": ["motion", seg.name], "person_s": round(time.perf_counter() - t, 4)}
    info["person_share"] = round(float(np.mean([m.mean() for m in people.values()])), 4)
    least = None
    if far is not None and far > 0:
        least = {c: float(task.cameras[c].K[0, 0]) * PERSON_MIN_EXTENT / far for c in people}
    people = pm.still_people(masks, people, min_size_px=least)
    info["added_share"] = round(float(np.mean([(p & ~masks[c]).mean() for c, p in people.items()])), 4)
    return people, info


def with_people(
    task: Task, masks: dict[str, np.ndarray], config: ReconConfig, far: float | None = None
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The motion masks united with `still_people_masks` (the held-out view's judge: a person who keeps
    still is foreground too), and the record of what ran."""
    people, info = still_people_masks(task, masks, config, far)
    return (masks if people is None else pm.union_masks(masks, people)), info


def grow_masks(masks: dict[str, np.ndarray], config: ReconConfig, r: float) -> dict[str, np.ndarray]:
    """The masks dilated by `config.foreground_dilate * r` pixels: the margin stereo matches within."""
    k = max(1, round(config.foreground_dilate * r))
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))
    return {cid: cv2.dilate(m.astype(np.uint8), grow) > 0 for cid, m in masks.items()}


def foreground_masks(
    session: CaptureSession,
    task: Task,
    config: ReconConfig,
    out_dir: Path,
    *,
    dilate: bool = True,
    silhouette: str | None = None,
) -> dict[str, np.ndarray]:
    """Per camera, the difference masks (`difference_masks`), dilated (`grow_masks`) when `dilate`: stereo
    wants the margin, silhouettes (visual hull, held-out-view scores) want the undilated mask, completed by
    `refine_silhouette` when `config.silhouette == "grabcut"` (`silhouette` overrides it for one call).
    Returns bool masks keyed by camera id."""
    plain = difference_masks(session, task, config, out_dir)
    if dilate:
        return grow_masks(plain, config, task.r)
    if (silhouette or getattr(config, "silhouette", "difference")) == "grabcut":
        return {cid: refine_silhouette(task.images[cid], m) for cid, m in plain.items()}
    return plain
