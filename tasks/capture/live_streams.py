"""Video files that grow and network streams, turned into the live folder contract (docs/live.md) by
spooling: one thread per camera decodes its source with OpenCV's FFMPEG backend and writes each frame as
`<spool>/frames/<cam>/<ts:06d>.png` (atomically), numbered in decode order; `LiveSession` then follows the
spool folder like any gateway's.

What works (measured with OpenCV 5.1 / FFmpeg 63 here; see docs/live.md):
- a finished video file of any codec OpenCV reads;
- a growing file in a format that needs no index: MJPEG (concatenated JPEGs), and by the same demuxer
  logic MPEG-TS. A capture that reached the end of such a file does not see what is appended later, so the
  spooler reopens it and skips (`grab`) the frames it has (the index seeks of CAP_PROP_POS_FRAMES do not
  work on these files); the last frame read is held back until a later one decodes or the file stops
  growing, as it may be half-written;
- network streams OpenCV's FFMPEG backend opens (rtsp://, http:// MJPEG): read until they fail, then
  reconnected; numbering continues, so frames lost while reconnecting shift that camera against the others
  (a real rig needs hardware sync or the stream's timestamps).
What does not: a growing mp4/mov (its moov index is written at the end; OpenCV cannot open the file until
the writer closes it), and OpenCV's own VideoWriter output while it is open (it buffers: the file stays
empty until release).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from edgerecon.tasks.capture.live import END_MARKER, LiveConfig
from edgerecon.tasks.capture.replay_capture import write_atomic, write_frame
from edgerecon.tasks.errors import SessionError

logger = logging.getLogger(__name__)


def is_stream(source: str) -> bool:
    """Whether a manifest `source` names a network stream (a URL) rather than a path."""
    return "://" in source


@dataclass
class SpoolResult:
    """What one camera's spooler wrote: `frames` in decode order, `reopens` of the source, and why it
    ended: "stopped" (asked to), "idle" (no new frame for `idle_timeout_s`) or "unopenable"."""

    camera: str
    frames: int = 0
    reopens: int = 0
    end_reason: str | None = None
    errors: list[str] = field(default_factory=list)


def spool_video(
    source: str | Path,
    camera: str,
    folder: Path,
    *,
    stop: threading.Event | None = None,
    idle_timeout_s: float = 10.0,
    retry_s: float = 0.2,
    turns: int = 0,
    frame_format: str = "png",
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> SpoolResult:
    """Decode `source` (a video path or a stream URL) into `folder/<ts:06d>.<frame_format>` until `stop`
    is set or no new frame came for `idle_timeout_s`; reopens the source after each end (a growing file,
    a dropped stream). `turns` quarter turns clockwise are applied as the manifest's `rotation_count`."""
    folder.mkdir(parents=True, exist_ok=True)
    src = str(source)
    stream = is_stream(src)
    result = SpoolResult(camera)
    held: np.ndarray | None = None  # a file's last frame read: it may be half-written, so not yet written
    last_new = clock()
    while True:
        cap = cv2.VideoCapture(src, cv2.CAP_FFMPEG)
        opened, read, before = cap.isOpened(), 0, int(held is not None)
        if opened:
            skip = 0 if stream else result.frames
            while skip and cap.grab():
                skip -= 1
            prev, held = held, None  # read again: complete now if the file grew past it
            while not (stop is not None and stop.is_set()):
                ok, frame = cap.read()
                if not ok or frame is None:
                    break
                read += 1
                if stream:
                    _write(folder, result, frame, turns, frame_format)
                    continue
                if held is not None:
                    _write(folder, result, held, turns, frame_format)
                held = frame
            if held is None:  # nothing read (stopped, or no more data): keep what was held
                held = prev
        cap.release()
        if read > before:
            last_new = clock()
        stopped = stop is not None and stop.is_set()
        if stopped or clock() - last_new >= idle_timeout_s:
            if held is not None:  # the file stopped growing: its last frame is complete
                _write(folder, result, held, turns, frame_format)
            if stopped:
                result.end_reason = "stopped"
            else:
                result.end_reason = "unopenable" if result.frames == 0 and not opened else "idle"
            return result
        result.reopens += 1
        sleep(retry_s)


_ROTATE = {1: cv2.ROTATE_90_CLOCKWISE, 2: cv2.ROTATE_180, 3: cv2.ROTATE_90_COUNTERCLOCKWISE}


def _write(folder: Path, result: SpoolResult, frame: np.ndarray, turns: int, fmt: str) -> None:
    img = frame if turns % 4 == 0 else cv2.rotate(frame, _ROTATE[turns % 4])
    write_frame(folder / f"{result.frames:06d}.{fmt}", img, fmt)
    result.frames += 1


class StreamSpool:
    """Spool every camera of a session whose sources are videos or streams into a live folder: a
    session.toml with the cameras inline (as calibrated, turns applied), the frames, and END once every
    spooler ended. `manifest` is what `LiveSession.open` follows; `stop()` ends it early."""

    def __init__(self, manifest: Path, spool_root: Path, live: LiveConfig | None = None) -> None:
        import tomllib

        from edgerecon.tasks.capture.calibration import cameras_and_turns
        from edgerecon.tasks.capture.replay_capture import manifest_text, toml_value
        from edgerecon.tasks.capture.session import CaptureSession, SceneInfo, inside

        manifest = Path(manifest)
        data: dict[str, Any] = tomllib.loads(manifest.read_text())
        root = manifest.parent.resolve()
        cameras, turns = cameras_and_turns(data, root, manifest)
        self.live = live or LiveConfig.from_table(data.get("live", {}), manifest)
        self.root = Path(spool_root)
        self.stop_event = threading.Event()
        self.results: dict[str, SpoolResult] = {}
        sources = {}
        for entry, cam in zip(data.get("cameras") or [], cameras, strict=True):
            raw = str(entry.get("source", ""))
            path = raw if is_stream(raw) else inside(root, raw, manifest, camera=cam.id)
            if not is_stream(raw) and Path(path).is_dir():
                raise SessionError("an image folder needs no spooling: follow it directly", file=path)
            sources[cam.id] = path
        view = CaptureSession(
            name=str(data.get("name", root.name)),
            root=root,
            cameras=cameras,  # turned already: the spooler turns the frames to match
            sources={},
            timestamps=[],
            fps=float(data.get("fps", 25.0)),
            scene=SceneInfo(**{k: tuple(v) for k, v in data.get("scene", {}).items()}),
        )
        text = manifest_text(view, self.live)
        for key in ("size_policy", "crop_anchor", "max_crop_px"):
            if key in data:
                text = f"{key} = {toml_value(data[key])}\n" + text
        self.manifest = write_atomic(self.root / "session.toml", text.encode())
        self.threads = [
            threading.Thread(
                target=self._run, args=(cid, src, turns.get(cid, 0)), name=f"spool-{cid}", daemon=True
            )
            for cid, src in sources.items()
        ]
        self._left = len(self.threads)
        self._lock = threading.Lock()
        for th in self.threads:
            th.start()

    def _run(self, cid: str, src: str | Path, turns: int) -> None:
        try:
            res = spool_video(
                src,
                cid,
                self.root / "frames" / cid,
                stop=self.stop_event,
                # Half the session's idle timeout: a source that stopped is given up, and END written,
                # before the followed session's own idle timer could end it first (a race otherwise).
                idle_timeout_s=self.live.idle_timeout_s / 2,
                turns=turns,
            )
        except Exception as exc:  # recorded: one camera's failure must not kill the others' spooling
            logger.exception("spooling camera %s from %s failed", cid, src)
            res = SpoolResult(cid, end_reason="error", errors=[repr(exc)])
        with self._lock:
            self.results[cid] = res
            self._left -= 1
            last = self._left == 0
        if last:
            import json

            info = {"reason": "streams ended", "cameras": {c: r.end_reason for c, r in self.results.items()}}
            write_atomic(self.root / END_MARKER, (json.dumps(info) + "\n").encode())

    def stop(self) -> None:
        self.stop_event.set()

    def join(self, timeout: float | None = None) -> None:
        for th in self.threads:
            th.join(timeout)
