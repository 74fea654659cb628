"""Whole-session checks run when a session opens. Each failure names file, camera and timestamp.

Policies (manifest keys, docs/session-format.md):
- `frame_count_policy`: "error" (default) or "trim": cameras with unequal frame counts, or a video that
  declares more frames than it decodes (truncated), are cut to the frames all cameras hold (logged).
- `size_policy`: "strict" (default) or "crop": a frame up to `max_crop_px` (default 16) narrower/shorter
  than its calibration is taken as a window of the calibrated image; `crop_anchor` "start" (default: the
  window starts at the calibrated image's top-left, so cx, cy stay) or "center" (cx, cy move by half the
  difference). Logged.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from itertools import pairwise
from pathlib import Path
from typing import Any, Protocol

from edgerecon.tasks.capture.camera import Camera
from edgerecon.tasks.capture.frames import FrameSource, read_gray
from edgerecon.tasks.capture.manifest import integer, is_int, show
from edgerecon.tasks.errors import CalibrationError, SessionError

logger = logging.getLogger(__name__)
_CROPS_SAID: set[tuple[object, ...]] = set()  # the crops `fit_sizes` has logged in this process

FRAME_COUNT_POLICIES = ("error", "trim")
SIZE_POLICIES = ("strict", "crop")
CROP_ANCHORS = ("start", "center")


class FrameSet(Protocol):
    """What the frame checks read of a session (a `CaptureSession` is one): its cameras' frame sources, its
    timestamps and each camera's calibration. The checks take this, not a session, so that the session
    module builds on them and not the other way round. Read-only (properties), so that a session's own
    dict and list satisfy the Mapping and Sequence."""

    @property
    def sources(self) -> Mapping[str, FrameSource]: ...

    @property
    def timestamps(self) -> Sequence[int]: ...

    def camera(self, camera_id: str, r: float = 1.0) -> Camera: ...


def validate_sources(sources: Mapping[str, FrameSource], data: dict[str, Any], manifest: Path) -> list[int]:
    """Check the frame counts of a session's `sources` (camera id -> source) and return its timestamps."""
    policy = _choice(data, "frame_count_policy", FRAME_COUNT_POLICIES, manifest)
    counts = {cid: frame_count(src, policy) for cid, src in sources.items()}
    if not counts:
        raise SessionError("session names no cameras (empty session)", file=manifest)
    empty = [cid for cid, n in counts.items() if n == 0]
    if empty:
        raise SessionError(
            f"session holds no frames (empty session): frame counts {counts}", file=manifest, camera=empty[0]
        )
    n = min(counts.values())
    if len(set(counts.values())) > 1:
        short = min(counts, key=lambda c: counts[c])
        if policy != "trim":
            raise SessionError(
                f"cameras have unequal frame counts {counts}; timestamp {n} is missing from camera {short}. "
                f"Set frame_count_policy = 'trim' to use the first {n}",
                file=sources[short].path,
                camera=short,
                timestamp=n,
            )
        logger.warning(
            "cameras have unequal frame counts %s; trimming to %d (frame_count_policy=trim)", counts, n
        )
    return _timestamps(data.get("timestamps"), n, manifest)


def frame_count(src: FrameSource, policy: str) -> int:
    """Frames a source really holds. A video that declares more than it decodes is truncated: an
    error naming the first frame that does not decode, or (policy "trim") its decodable count, logged."""
    inner = getattr(src, "inner", src)
    n = len(src)
    declared = getattr(inner, "declared_frames", n)
    if n < declared:
        msg = f"video declares {declared} frames but only {n} decode: truncated or corrupt from frame {n} on"
        if policy != "trim":
            raise SessionError(
                msg + "; frame_count_policy = 'trim' uses the frames that decode",
                file=src.path,
                camera=src.camera,
                timestamp=n,
            )
        logger.warning(
            "%s [file=%s, camera=%s]; trimmed (frame_count_policy=trim)", msg, src.path, src.camera
        )
    return n


def _timestamps(ts: object, n: int, manifest: Path) -> list[int]:
    if ts is None:
        return list(range(n))
    if is_int(ts):
        count = int(ts)  # type: ignore[call-overload]
        if not 0 < count <= n:
            raise SessionError(
                f"manifest asks for {count} timestamps but the sources hold {n}",
                file=manifest,
                timestamp=count,
            )
        return list(range(count))
    if not isinstance(ts, list) or not ts:
        raise SessionError(
            f"timestamps must be a positive count or a non-empty list of frame indices, got {show(ts)}",
            file=manifest,
        )
    not_int = [t for t in ts if not is_int(t)]
    if not_int:
        raise SessionError(
            f"timestamps must be integer frame indices, got {show(not_int[0])} in {show(ts)}", file=manifest
        )
    out = [int(t) for t in ts]
    bad = [t for t in out if not 0 <= t < n]
    if bad:
        raise SessionError(
            f"timestamps {bad} are outside the sources' 0..{n - 1}", file=manifest, timestamp=bad[0]
        )
    # The DD compares each task with the last selected one and every record is keyed by timestamp:
    # a repeated or backwards timestamp has no meaning there.
    for a, b in pairwise(out):
        if b <= a:
            what = "repeated" if a == b else f"out of order (after {a})"
            raise SessionError(
                f"timestamp {b} is {what}: timestamps must be strictly increasing", file=manifest, timestamp=b
            )
    return out


def check_frames(session: FrameSet, limit: int | None = None) -> list[SessionError]:
    """Decode every image frame of the session (gray, as the DD reads it) and check its size against
    the calibration: the problems found, each a SessionError naming file, camera and timestamp (at
    most `limit`). Video frames are not decoded again: opening the session already ran a grab loop
    over them. Costs one decode per image; `edgerecon inspect` runs it, opening a session does not."""
    problems: list[SessionError] = []
    for cid, src in session.sources.items():
        if getattr(getattr(src, "inner", src), "kind", "") == "video":
            continue
        cam = session.camera(cid)
        for ts in session.timestamps:
            try:
                img = read_gray(src, ts)
            except SessionError as exc:
                problems.append(exc)
            else:
                if (img.shape[1], img.shape[0]) != (cam.width, cam.height):
                    problems.append(
                        SessionError(
                            f"frame is {img.shape[1]}x{img.shape[0]} but the calibration says "
                            f"{cam.width}x{cam.height}",
                            file=frame_file(src, ts),
                            camera=cid,
                            timestamp=ts,
                        )
                    )
            if limit is not None and len(problems) >= limit:
                return problems
    return problems


def frame_file(src: FrameSource, ts: int) -> Path:
    """The file that holds frame `ts` of `src`: an image folder's image, else the source's path."""
    files = getattr(getattr(src, "inner", src), "files", None)
    return Path(files[ts]) if files is not None and 0 <= ts < len(files) else Path(src.path)


def check_files_inside(src: FrameSource, root: Path, manifest: Path) -> None:
    """Every frame file of `src` (an image folder's files may be symlinks) resolves inside the session
    folder `root`: one that leads out of it is an error, as a manifest path that leaves it is."""
    inner = getattr(src, "inner", src)
    for ts, f in enumerate(getattr(inner, "files", ())):
        target = Path(f).resolve()
        if not target.is_relative_to(root):
            raise SessionError(
                f"frame file is a link to {target}, outside the session folder {root}",
                file=f,
                camera=src.camera,
                timestamp=ts,
            )


def fit_sizes(
    cameras: list[Camera], sources: dict[str, FrameSource], data: dict[str, Any], manifest: Path
) -> list[Camera]:
    """The cameras, each checked against the size of its source's frames (after any turns); under
    `size_policy = "crop"` a slightly smaller frame is taken as a window of the calibrated image."""
    policy = _choice(data, "size_policy", SIZE_POLICIES, manifest)
    anchor = _choice(data, "crop_anchor", CROP_ANCHORS, manifest)
    max_crop = integer(data, "max_crop_px", 16, manifest, minimum=0)
    # A window of less than half the calibrated image is not a crop but another camera (the default 16
    # is not checked: it is no one's choice, and a tiny sensor's frames must still match exactly).
    for cam in cameras if "max_crop_px" in data else []:
        if 2 * max_crop > min(cam.width, cam.height):
            raise SessionError(
                f"max_crop_px = {max_crop} but expected at most half of camera {cam.id}'s calibrated "
                f"{cam.width}x{cam.height} ({min(cam.width, cam.height) // 2})",
                file=manifest,
                camera=cam.id,
            )
    out = []
    for cam in cameras:
        src = sources[cam.id]
        w, h = src.size()
        if (w, h) == (cam.width, cam.height):
            out.append(cam)
            continue
        dw, dh = cam.width - w, cam.height - h
        fits = 0 <= dw <= max_crop and 0 <= dh <= max_crop
        if policy != "crop" or not fits:
            hint = " (size_policy = 'crop' would accept it)" if fits else ""
            raise CalibrationError(
                f"frames are {w}x{h} but the calibration says {cam.width}x{cam.height}{hint}",
                file=src.path,
                camera=cam.id,
                timestamp=0,
            )
        left, top = (dw // 2, dh // 2) if anchor == "center" else (0, 0)
        # What the session asked for (size_policy = "crop"), said once per process: every worker and every
        # stage opens the session again (14 WARNING lines on one pose2sim run before).
        said = (str(manifest), cam.id, w, h, cam.width, cam.height, left, top)
        if said not in _CROPS_SAID:
            _CROPS_SAID.add(said)
            logger.info(
                "camera %s: frames %dx%d inside the calibrated %dx%d, window at (%d, %d) "
                "(size_policy=crop, crop_anchor=%s)",
                *(cam.id, w, h, cam.width, cam.height, left, top, anchor),
            )
        out.append(cam.cropped(left, top, w, h))
    return out


def _choice(data: dict[str, Any], key: str, allowed: tuple[str, ...], manifest: Path) -> str:
    value = data.get(key, allowed[0])
    if value not in allowed:
        raise SessionError(f"{key} = {show(value)} is not one of {list(allowed)}", file=manifest)
    return str(value)
