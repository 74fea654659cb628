"""A capture session: N calibrated cameras x T timestamps. The frames of one timestamp form a task.

A session is described by a `session.toml` manifest (spec in docs/session-format.md); paths in it
are relative to the manifest's folder and may not leave it. `CaptureSession.open` also accepts a
folder without a manifest in one of the known layouts (see `tasks.capture.layouts.detect_layout`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import tomllib
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from edgerecon.tasks.capture.calibration import cameras_and_turns
from edgerecon.tasks.capture.camera import Camera
from edgerecon.tasks.capture.frames import FrameSource, open_source, read_gray, resize
from edgerecon.tasks.capture.layouts import detect_layout
from edgerecon.tasks.capture.manifest import MANIFEST, box, camera_entries, inside, number, table, vector
from edgerecon.tasks.capture.validate import check_files_inside, fit_sizes, validate_sources
from edgerecon.tasks.errors import SessionError

logger = logging.getLogger(__name__)

# tasks.capture.live.view_spec: a live folder's view, opened by tasks.capture.live.open_view
LIVE_VIEW_MARK = "#live-view:"
# Openers of session paths that name a view rather than a folder, by the mark the path holds.
# `tasks.capture.live` registers its live-folder view here when it is imported: live builds on this module,
# so this module only knows the hook, never the opener.
_VIEW_OPENERS: dict[str, Callable[[str], CaptureSession]] = {}


def register_view_opener(mark: str, opener: Callable[[str], CaptureSession]) -> None:
    """Have `CaptureSession.open(path)` hand any `path` holding `mark` to `opener(path)`."""
    _VIEW_OPENERS[mark] = opener


@dataclass(frozen=True)
class SceneInfo:
    """What is known of the scene's extent: helps stereo bound its disparities and scores pick tau.
    `volume_min`/`volume_max`: the capture volume (where people can be), when the session sets it; else
    the rig finds it (`tasks.recon.rig.capture_volume`)."""

    depth_range: tuple[float, float] | None = None  # metres along each camera's axis
    bbox_min: tuple[float, float, float] | None = None
    bbox_max: tuple[float, float, float] | None = None
    volume_min: tuple[float, float, float] | None = None
    volume_max: tuple[float, float, float] | None = None


def scene_bbox(scene: SceneInfo | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The scene's bounding box as two float64 corners (min, max), or None when the scene has none."""
    if scene is None or scene.bbox_min is None or scene.bbox_max is None:
        return None
    return np.asarray(scene.bbox_min, np.float64), np.asarray(scene.bbox_max, np.float64)


@dataclass(frozen=True)
class ReferenceSpec:
    """Where the per-timestamp reference clouds are: `rendered` (exact geometry) or `golden`
    (the r = 1 reconstruction)."""

    kind: str
    path: Path

    def cloud(self, timestamp: int) -> Path:
        return self.path / f"{timestamp:06d}.ply"


@dataclass
class Task:
    """The frames of one timestamp, resized by r, with the cameras scaled to match."""

    timestamp: int
    r: float
    images: dict[str, np.ndarray]
    cameras: dict[str, Camera]


@dataclass
class CaptureSession:
    name: str
    root: Path
    cameras: list[Camera]
    sources: dict[str, FrameSource]
    timestamps: list[int]
    fps: float = 25.0
    scene: SceneInfo = field(default_factory=SceneInfo)
    reference: ReferenceSpec | None = None
    manifest_path: Path | None = None

    # ---------------------------------------------------------------- construction
    @classmethod
    def open(cls, path: str | Path) -> CaptureSession:
        """Open a session from its `session.toml`, or from a folder holding one or a known layout, or a
        view of a live folder (`tasks.capture.live.view_spec`: what the workers get while a live capture
        grows)."""
        for mark, opener in _VIEW_OPENERS.items():
            if mark in str(path):
                return opener(str(path))
        if LIVE_VIEW_MARK in str(path):
            raise SessionError(
                "a live view spec, but edgerecon.tasks.capture.live (its opener) is not imported", file=path
            )
        path = Path(path)
        if path.is_dir():
            manifest = path / MANIFEST
            if manifest.is_file():
                return cls.from_manifest(manifest)
            return cls.from_dict(detect_layout(path), root=path, manifest_path=None)
        if not path.exists():
            raise SessionError("session path does not exist", file=path)
        return cls.from_manifest(path)

    @classmethod
    def from_manifest(cls, manifest: Path) -> CaptureSession:
        try:
            data = tomllib.loads(Path(manifest).read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise SessionError(f"manifest cannot be read: {exc}", file=manifest) from exc
        return cls.from_dict(data, root=Path(manifest).parent, manifest_path=Path(manifest))

    @classmethod
    def from_dict(cls, data: dict[str, Any], root: Path, manifest_path: Path | None) -> CaptureSession:
        """A session from a manifest already parsed (`data`), paths relative to `root`. Any value of the
        wrong type or out of range is a `SessionError` naming the manifest (and the camera)."""
        root = Path(root).resolve()
        mfile = manifest_path or root
        if not isinstance(data, dict):
            raise SessionError(f"manifest is {type(data).__name__}, expected a table", file=mfile)
        cam_entries = camera_entries(data, mfile)
        cameras, turns = cameras_and_turns(data, root, mfile)
        sources: dict[str, FrameSource] = {}
        for entry, cam in zip(cam_entries, cameras, strict=True):
            src = inside(root, entry.get("source"), mfile, camera=cam.id)
            sources[cam.id] = open_source(src, cam.id, turns.get(cam.id, 0))
            check_files_inside(sources[cam.id], root, mfile)
        scene_d = table(data, "scene", mfile) or {}
        volume = box(scene_d, "volume_min", "volume_max", mfile)
        scene = SceneInfo(
            depth_range=vector(scene_d, "depth_range", 2, mfile),  # type: ignore[arg-type]
            bbox_min=vector(scene_d, "bbox_min", 3, mfile),  # type: ignore[arg-type]
            bbox_max=vector(scene_d, "bbox_max", 3, mfile),  # type: ignore[arg-type]
            volume_min=None if volume is None else volume[0],
            volume_max=None if volume is None else volume[1],
        )
        reference = None
        ref = table(data, "reference", mfile)
        if ref is not None:
            reference = ReferenceSpec(
                kind=str(ref.get("kind", "")), path=inside(root, ref.get("path"), mfile, must_exist=False)
            )
        session = cls(
            name=str(data.get("name", root.name)),
            root=root,
            cameras=cameras,
            sources=sources,
            timestamps=[],
            fps=number(data, "fps", 25.0, mfile, positive=True),
            scene=scene,
            reference=reference,
            manifest_path=manifest_path,
        )
        session.timestamps = validate_sources(sources, data, mfile)
        session.cameras = fit_sizes(cameras, sources, data, mfile)
        return session

    # ---------------------------------------------------------------- access
    @property
    def camera_ids(self) -> list[str]:
        return [c.id for c in self.cameras]

    def camera(self, camera_id: str, r: float = 1.0) -> Camera:
        for cam in self.cameras:
            if cam.id == camera_id:
                return cam if r == 1.0 else cam.scaled(r)
        raise SessionError(
            f"no camera {camera_id!r}; the session has {self.camera_ids}", file=self.manifest_path
        )

    def _check_request(self, camera_id: str, timestamp: int, cameras: Collection[str]) -> None:
        """A SessionError unless `timestamp` is in the session and `camera_id` among `cameras`."""
        if timestamp not in self._ts_set:
            raise SessionError(
                f"timestamp {timestamp} is not in the session (0..{len(self.timestamps) - 1})",
                file=self.manifest_path,
                camera=camera_id,
                timestamp=timestamp,
            )
        if camera_id not in cameras:
            raise SessionError(f"no camera {camera_id!r}", file=self.manifest_path, timestamp=timestamp)

    def frame(self, camera_id: str, timestamp: int, r: float = 1.0, *, gray: bool = False) -> np.ndarray:
        """The frame of one camera at one timestamp, resized by r (BGR uint8, or gray)."""
        self._check_request(camera_id, timestamp, self.sources)
        src = self.sources[camera_id]
        img = read_gray(src, timestamp) if gray else src.read(timestamp)
        cam = self.camera(camera_id)
        if (img.shape[1], img.shape[0]) != (cam.width, cam.height):
            raise SessionError(
                f"frame is {img.shape[1]}x{img.shape[0]} but the calibration says {cam.width}x{cam.height}",
                file=self.sources[camera_id].path,
                camera=camera_id,
                timestamp=timestamp,
            )
        return resize(img, r)

    def task(self, timestamp: int, r: float = 1.0) -> Task:
        """All cameras' frames of one timestamp at ratio r, with matching scaled cameras."""
        return Task(
            timestamp=timestamp,
            r=r,
            images={c.id: self.frame(c.id, timestamp, r) for c in self.cameras},
            cameras={c.id: (c if r == 1.0 else c.scaled(r)) for c in self.cameras},
        )

    @property
    def _ts_set(self) -> set[int]:
        return set(self.timestamps)

    def __len__(self) -> int:
        return len(self.timestamps)


def session_subset(session: CaptureSession, camera_ids: Sequence[str]) -> CaptureSession:
    """A view of any CaptureSession with only `camera_ids` (same frames, calibration, timestamps): what a
    task with a missing camera reconstructs from."""
    ids = list(camera_ids)
    unknown = [c for c in ids if c not in session.sources]
    if unknown or not ids:
        raise SessionError(
            f"cameras {unknown or ids} are not a non-empty subset of {session.camera_ids}",
            file=session.manifest_path,
        )
    keep = set(ids)
    return replace(
        session,
        cameras=[c for c in session.cameras if c.id in keep],
        sources={c: s for c, s in session.sources.items() if c in keep},
        timestamps=list(session.timestamps),
    )


def session_fingerprint(session: CaptureSession) -> dict[str, Any]:
    """What identifies a session's content without reading its frames: per camera its frame source
    (path relative to the session folder when inside it, and its size in bytes: the file's, or the sum of
    a folder's image files), a hash of the calibration, and the session's timestamps. `digest` is a short
    hash of all of it: two sessions with the same digest reconstruct to the same clouds."""
    root = Path(session.root)
    sources = []
    for cam in session.cameras:
        src = session.sources.get(cam.id)
        path = Path(getattr(src, "path", "")) if src is not None else Path()
        files = list(getattr(src, "files", None) or ([path] if path.is_file() else []))
        try:
            size = int(sum(Path(f).stat().st_size for f in files))
        except OSError:
            size = -1
        try:
            rel = str(path.resolve().relative_to(root))
        except ValueError:
            rel = str(path)
        sources.append(
            {
                "camera": cam.id,
                "path": rel,
                "bytes": size,
                "frames": len(files) if getattr(src, "files", None) else None,
            }
        )
    calib = hashlib.sha1()
    for cam in session.cameras:
        for arr in (cam.K, cam.dist, cam.R, cam.t):
            calib.update(np.round(np.asarray(arr, np.float64), 9).tobytes())
        calib.update(f"{cam.id}:{cam.width}x{cam.height}".encode())
    ts = [int(t) for t in session.timestamps]
    body = {"sources": sources, "calibration": calib.hexdigest()[:12], "timestamps": ts}
    digest = hashlib.sha1(json.dumps(body, sort_keys=True).encode()).hexdigest()[:12]
    return {"name": session.name, "digest": digest, **body}
