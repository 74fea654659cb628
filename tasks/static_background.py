"""Static background once, changing foreground per task (ReconConfig(foreground="split")).

The rig and the room do not move: the per-pixel median of a few timestamps is each camera's background
frame (a moving person leaves it); its cloud is reconstructed once per ratio r and cached under
`out_dir/background/r<r:.2f>/`. Each task then matches only the pixels that differ from the background
(dilated), and its cloud is the cached background plus that foreground. The authors' earlier work split
scenes the same way; `benchmarks/` compares it with per-task full reconstruction.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from .errors import ReconstructionFailed, SessionError
from .session import CaptureSession, Task

if TYPE_CHECKING:
    from .reconstruct import ReconConfig

logger = logging.getLogger(__name__)


def _unique() -> str:
    """A temporary-file tag unique across processes AND threads (a worker runs several tasks at once)."""
    return f"{os.getpid()}.{threading.get_ident()}.{uuid.uuid4().hex[:8]}"

CACHE_VERSION = 2  # bump when what the cache holds changes


def background_dir(out_dir: Path, r: float) -> Path:
    return Path(out_dir) / "background" / f"r{float(r):.2f}"


def background_timestamps(session: CaptureSession, n: int) -> list[int]:
    """`n` timestamps spread evenly over the session (all of them when it has fewer)."""
    ts = session.timestamps
    idx = np.unique(np.linspace(0, len(ts) - 1, max(1, min(n, len(ts)))).round().astype(int))
    return [ts[i] for i in idx]


def background_frames(session: CaptureSession, r: float, config: ReconConfig,
                      out_dir: Path) -> dict[str, np.ndarray]:
    """Each camera's background at ratio r: the per-pixel median of its frames at
    `background_timestamps`. Cached as PNGs; returns BGR uint8 images keyed by camera id."""
    folder = background_dir(out_dir, r)
    files = {c: folder / f"{c}.png" for c in session.camera_ids}
    if all(p.is_file() for p in files.values()):
        return {c: cv2.imread(str(p), cv2.IMREAD_COLOR) for c, p in files.items()}
    folder.mkdir(parents=True, exist_ok=True)
    stamps = background_timestamps(session, config.background_timestamps)
    out = {}
    for cid in session.camera_ids:
        frames, errors = [], []
        for ts in stamps:  # one unreadable frame must not spoil the background of every task
            try:
                frames.append(session.frame(cid, ts, r))
            except SessionError as exc:
                errors.append(exc.reason)
        if not frames:
            raise ReconstructionFailed(stamps[0], "background frames unreadable", camera=cid, error=errors[0])
        img = np.median(np.stack(frames), axis=0).astype(np.uint8)
        tmp = folder / f".{cid}.{_unique()}.png"
        cv2.imwrite(str(tmp), img)
        os.replace(tmp, files[cid])
        out[cid] = img
    return out


def background_cloud(session: CaptureSession, r: float, depth_range: tuple[float, float], config: ReconConfig,
                     out_dir: Path) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """The background's world points (N, 3) and BGR colours, reconstructed once per (r, config), fused
    with the task's voxel and cached (`cloud.npz`, `info.json`). Returns them with the info (`build_s`,
    `points`, `cached`)."""
    from .reconstruct import _bbox
    from .stereo import auto_voxel, dense_cpu, fuse

    folder = background_dir(out_dir, r)
    npz, info_file = folder / "cloud.npz", folder / "info.json"
    key = config.key()
    if npz.is_file() and info_file.is_file():
        info = json.loads(info_file.read_text())
        if info.get("config_key") == key and info.get("version") == CACHE_VERSION:
            data = np.load(npz)
            return data["xyz"], data["bgr"], {**info, "cached": True}
    t = time.perf_counter()
    frames = background_frames(session, r, config, out_dir)
    cams = {c.id: session.camera(c.id, r) for c in session.cameras}
    try:
        dense = dense_cpu(frames, cams, depth_range, config.stereo, None, _bbox(session, config))
    except ValueError as exc:
        raise ReconstructionFailed(session.timestamps[0], "no usable camera pair", error=str(exc)) from exc
    voxel = config.voxel or auto_voxel(cams, depth_range, config.voxel_pixels)
    pcd = fuse(dense.xyz, dense.bgr, voxel, outlier_std=config.outlier_std)
    xyz = np.asarray(pcd.points, np.float64)
    bgr = np.clip(np.asarray(pcd.colors)[:, ::-1] * 255.0 + 0.5, 0, 255).astype(np.uint8)
    info = {"config_key": key, "version": CACHE_VERSION, "build_s": time.perf_counter() - t,
            "points": len(xyz), "timestamps": background_timestamps(session, config.background_timestamps)}
    tmp = folder / f".cloud.{_unique()}.npz"
    np.savez(tmp, xyz=xyz, bgr=bgr)
    os.replace(tmp, npz)
    tmp_info = folder / f".info.{_unique()}.json"
    tmp_info.write_text(json.dumps(info))
    os.replace(tmp_info, info_file)
    logger.info("background at r=%.2f: %d points in %.2f s", r, info["points"], info["build_s"])
    return xyz, bgr, {**info, "cached": False}


def foreground_masks(session: CaptureSession, task: Task, config: ReconConfig,
                     out_dir: Path) -> dict[str, np.ndarray]:
    """Per camera, the pixels whose colour differs from the background by more than
    `config.foreground_threshold` grey levels (in any channel), opened to drop noise and dilated by
    `config.foreground_dilate * r` pixels. Returns bool masks keyed by camera id."""
    bg = background_frames(session, task.r, config, out_dir)
    k = max(1, round(config.foreground_dilate * task.r))
    dilate = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))
    opener = np.ones((3, 3), np.uint8)
    masks = {}
    for cid, img in task.images.items():
        diff = cv2.absdiff(img, bg[cid])
        diff = diff.max(axis=2) if diff.ndim == 3 else diff
        m = (diff > config.foreground_threshold).astype(np.uint8)
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, opener)
        masks[cid] = cv2.dilate(m, dilate) > 0
    return masks
