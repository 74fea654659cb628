"""Replay a recorded session into a folder as a camera gateway would write it while filming (issue 12).

`replay_capture(session, out_dir, fps=F)` writes the folder contract of docs/live.md: `session.toml`
first (the same calibration, cameras inline, pointing at `frames/<cam>`, with a [live] table), then for
the i-th timestamp ts, at t0 + i / F, each camera's frame `frames/<cam>/<ts:06d>.<ext>` (atomically: a
temporary name, then os.replace), and last the `END` marker with the reason. A camera can stop at a timestamp
(`stop_camera`, `stop_at`), the marker can be left out (a gateway that died), and the replay can be
stopped from another thread (`stop`). The frames are the session's as `CaptureSession.frame` gives them
(turned and cropped to match the calibration written), so the replayed folder reconstructs like the
original.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
from edgerecon.tasks.atomic import write_bytes_atomic
from edgerecon.tasks.capture.live import END_MARKER, LiveConfig, steady_clock
from edgerecon.tasks.capture.session import MANIFEST, CaptureSession

logger = logging.getLogger(__name__)

FRAME_FORMATS = ("png", "jpg")
JPEG_QUALITY = 95


class Clock(Protocol):
    """What the replay needs of a clock: `SteadyClock` (the default), or a fake one in tests."""

    def time(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...


class SteadyClock:
    """`time.sleep` and `steady_clock()`'s time: a schedule that a step of the wall clock neither hurries
    (forward: every frame at once) nor holds back (back: a pause as long as the step)."""

    def __init__(self) -> None:
        self.time = steady_clock()

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)


@dataclass(frozen=True)
class ReplayResult:
    """What a replay wrote. `stopped`: per stopped camera, its first timestamp not written; `max_lag_s`:
    the most a timestamp's frames came after their schedule (decoding and encoding slower than `fps`
    shows here); `end_reason`: the reason in the END marker, or None without one."""

    out_dir: Path
    manifest: Path
    cameras: tuple[str, ...]
    timestamps: tuple[int, ...]
    frames_written: int
    started_s: float
    finished_s: float
    max_lag_s: float
    stopped: dict[str, int] = field(default_factory=dict)
    end_reason: str | None = None
    end_marker: Path | None = None


def replay_capture(
    session: CaptureSession | str | Path,
    out_dir: str | Path,
    *,
    fps: float,
    stop_camera: str | None = None,
    stop_at: int | None = None,
    start_delay_s: float = 0.0,
    clock: Clock | None = None,
    end_marker: bool = True,
    frame_format: str = "png",
    timestamps: int | None = None,
    live: LiveConfig | None = None,
    copy_reference: bool = False,
    stop: threading.Event | None = None,
) -> ReplayResult:
    """Write `session` (a CaptureSession or its path) into `out_dir` at `fps` timestamps per second.

    `stop_camera` writes no frame from timestamp `stop_at` on (both or neither); `start_delay_s` waits
    between the manifest and the first frame; `timestamps` replays only the first that many; `live` is
    the [live] table written (default: expected_timestamps = the count replayed, a camera timeout of
    5 frame periods, at least 0.5 s, an idle timeout of 10 s or more); `copy_reference` copies the
    session's reference clouds to `<out_dir>/reference` (for tests and benchmarks: a gateway has none);
    `stop` (set by another thread) ends the replay early, writing the marker with reason "stopped".
    `out_dir` must not hold a session already. Errors: ValueError for a bad argument, SessionError for
    a session that cannot be read."""
    src = session if isinstance(session, CaptureSession) else CaptureSession.open(session)
    _check_args(src, fps, stop_camera, stop_at, frame_format, timestamps)
    out = Path(out_dir)
    if (out / MANIFEST).exists() or (out / END_MARKER).exists():
        raise FileExistsError(f"{out} holds a session already; replay into an empty folder")
    run = _Replay(src, out, fps, clock or SteadyClock(), frame_format, stop_camera, stop_at, stop)
    ts_list = list(src.timestamps[: timestamps or len(src.timestamps)])
    manifest = run.write_manifest(ts_list, live, copy_reference)
    run.release(ts_list, start_delay_s)
    marker = run.write_end_marker() if end_marker else None
    result = run.result(manifest, marker)
    logger.info(
        "replayed %s: %d timestamps, %d frames at %g fps into %s (max lag %.3f s, end: %s)",
        *(src.name, len(run.done), run.written, fps, out, run.max_lag, result.end_reason or "no marker"),
    )
    return result


@dataclass
class _Replay:
    """One `replay_capture` in progress: what it replays, where and how, and what it has released so far
    (`t0` the schedule's start, the frames written, the largest lag, the timestamps done, the END reason)."""

    src: CaptureSession
    out: Path
    fps: float
    clock: Clock
    frame_format: str
    stop_camera: str | None
    stop_at: int | None
    stop: threading.Event | None
    t0: float = 0.0
    written: int = 0
    max_lag: float = 0.0
    reason: str = "complete"
    done: list[int] = field(default_factory=list)

    @property
    def stopped(self) -> dict[str, int]:
        """The stopped camera and its first timestamp not written; empty when no camera stops."""
        if self.stop_camera is None or self.stop_at is None:
            return {}
        return {self.stop_camera: self.stop_at}

    def write_manifest(self, ts_list: list[int], live: LiveConfig | None, copy_reference: bool) -> Path:
        """session.toml, first (with the [live] table `live`, else the default for the rate and the count
        replayed), the reference clouds when asked, and the cameras' empty frame folders."""
        contiguous = ts_list == list(range(len(ts_list)))
        cfg = live or default_live_config(self.fps, len(ts_list) if contiguous else None)
        reference = _copy_reference(self.src, self.out) if copy_reference else None
        manifest = write_atomic(self.out / MANIFEST, manifest_text(self.src, cfg, reference).encode())
        for cam in self.src.camera_ids:
            (self.out / "frames" / cam).mkdir(parents=True, exist_ok=True)
        return manifest

    def release(self, ts_list: list[int], start_delay_s: float) -> None:
        """Release the frames of `ts_list` on schedule, the i-th timestamp at t0 + i / fps. Each
        timestamp's frames are decoded and encoded ahead, while the previous one waits for its due time
        (one thread per camera: a video source decodes sequentially per thread and OpenCV frees the GIL)."""
        with ExitStack() as stack:
            pools = {
                cam: stack.enter_context(ThreadPoolExecutor(1, thread_name_prefix=f"replay-{cam}"))
                for cam in self.src.camera_ids
            }
            ahead = self._encode_ahead(pools, ts_list[0])
            first = {c: f.result() for c, f in ahead.items()}  # the schedule starts once they are ready
            self.clock.sleep(start_delay_s)
            self.t0 = self.clock.time()
            for i, ts in enumerate(ts_list):
                if self.stop is not None and self.stop.is_set():
                    self.reason = "stopped"
                    break
                encoded = first if i == 0 else {c: f.result() for c, f in ahead.items()}
                if i + 1 < len(ts_list):
                    ahead = self._encode_ahead(pools, ts_list[i + 1])
                self._write_when_due(ts, self.t0 + i / self.fps, encoded)

    def _encode_ahead(self, pools: dict[str, ThreadPoolExecutor], ts: int) -> dict[str, Future[bytes]]:
        """The frames of `ts` of every camera still filming, submitted for decoding and encoding."""
        off = {self.stop_camera} if self.stop_at is not None and ts >= self.stop_at else set()
        return {c: pools[c].submit(self._encoded, c, ts) for c in self.src.camera_ids if c not in off}

    def _encoded(self, cam: str, ts: int) -> bytes:
        return encode_frame(self.src.frame(cam, ts), self.frame_format)

    def _write_when_due(self, ts: int, due: float, encoded: dict[str, bytes]) -> None:
        """Wait until `due`, then write the frames of `ts`; the lag after `due` is recorded."""
        wait = due - self.clock.time()
        if wait > 0:
            self.clock.sleep(wait)
        for cam, data in encoded.items():
            write_atomic(self.out / "frames" / cam / f"{ts:06d}.{self.frame_format}", data)
            self.written += 1
        self.max_lag = max(self.max_lag, self.clock.time() - due)
        self.done.append(ts)

    def write_end_marker(self) -> Path:
        """The END marker: the reason, the timestamps and frames written, the stopped camera if any."""
        info: dict[str, Any] = {"reason": self.reason, "timestamps": len(self.done), "frames": self.written}
        if self.stopped:
            info["stopped"] = self.stopped
        return write_atomic(self.out / END_MARKER, (json.dumps(info) + "\n").encode())

    def result(self, manifest: Path, marker: Path | None) -> ReplayResult:
        return ReplayResult(
            out_dir=self.out,
            manifest=manifest,
            cameras=tuple(self.src.camera_ids),
            timestamps=tuple(self.done),
            frames_written=self.written,
            started_s=self.t0,
            finished_s=self.clock.time(),
            max_lag_s=self.max_lag,
            stopped=self.stopped,
            end_reason=self.reason if marker is not None else None,
            end_marker=marker,
        )


def default_live_config(fps: float, timestamps: int | None) -> LiveConfig:
    """The [live] table a replay writes unless told: a camera is late after 5 frame periods (>= 0.5 s),
    the session idle after 10 s or 20 frame periods; `expected_timestamps` when they are 0..n-1."""
    period = 1.0 / fps
    return LiveConfig(
        camera_timeout_s=max(0.5, 5 * period),
        idle_timeout_s=max(10.0, 20 * period),
        expected_timestamps=timestamps,
    )


def encode_frame(image: Any, frame_format: str) -> bytes:
    """A frame as the bytes of a `frame_format` file (png lossless, jpg at JPEG_QUALITY)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if frame_format == "jpg" else []
    ok, buf = cv2.imencode(f".{frame_format}", image, params)
    if not ok:
        raise ValueError(f"frame of shape {image.shape} cannot be encoded as {frame_format}")
    return buf.tobytes()


def write_frame(path: Path, image: Any, frame_format: str) -> Path:
    """One frame, encoded and renamed into place: a reader never sees half a file."""
    return write_atomic(path, encode_frame(image, frame_format))


def write_atomic(path: Path, data: bytes) -> Path:
    """`data` renamed into place as a live folder needs it (`tasks.atomic`, hidden temporary name): neither
    private (a box running as another user than the gateway reads the frames) nor durable (an fsync per
    frame costs more than a frame period on a slow disk; a frame needs to appear whole, not to survive a
    power cut)."""
    return write_bytes_atomic(path, data, durable=False, private=False)


def manifest_text(session: CaptureSession, live: LiveConfig, reference: str | None = None) -> str:
    """session.toml of the replayed folder: cameras inline (as the session sees its frames), scene,
    fps, the [live] table; `reference` a folder of reference clouds inside it, if copied."""
    lines = [
        f"# Live replay of {session.name} (edgerecon replay-capture); frames arrive in frames/<camera>/",
        f"name = {toml_value(session.name)}",
        f"fps = {toml_value(float(session.fps))}",
        "",
        "[live]",
        *(f"{k} = {toml_value(v)}" for k, v in live.to_table().items()),
        "",
    ]
    for cam in session.cameras:
        d = cam.to_dict()
        lines += ["[[cameras]]", f"id = {toml_value(cam.id)}", f"source = {toml_value('frames/' + cam.id)}"]
        lines += [f"{key} = {toml_value(d[key])}" for key in ("K", "dist", "R", "t", "width", "height")]
        lines.append("")
    sc = session.scene
    scene = {"depth_range": sc.depth_range, "bbox_min": sc.bbox_min, "bbox_max": sc.bbox_max}
    if any(v is not None for v in scene.values()):
        lines += ["[scene]", *(f"{k} = {toml_value(list(v))}" for k, v in scene.items() if v is not None), ""]
    if reference is not None and session.reference is not None:
        kind = toml_value(session.reference.kind)
        lines += ["[reference]", f"kind = {kind}", f"path = {toml_value(reference)}", ""]
    return "\n".join(lines)


def _copy_reference(session: CaptureSession, out: Path) -> str | None:
    ref = session.reference
    if ref is None or not ref.path.is_dir():
        logger.warning("session %s has no reference folder to copy", session.name)
        return None
    shutil.copytree(ref.path, out / "reference", dirs_exist_ok=True)
    return "reference"


def _check_args(
    session: CaptureSession,
    fps: float,
    stop_camera: str | None,
    stop_at: int | None,
    frame_format: str,
    timestamps: int | None,
) -> None:
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"{fps=} but expected a positive frame rate")
    if (stop_camera is None) != (stop_at is None):
        raise ValueError(f"{stop_camera=}, {stop_at=}: give both or neither")
    if stop_camera is not None and stop_camera not in session.camera_ids:
        raise ValueError(f"{stop_camera=} is not one of {session.camera_ids}")
    if stop_at is not None and stop_at < 0:
        raise ValueError(f"{stop_at=} but expected >= 0")
    if frame_format not in FRAME_FORMATS:
        raise ValueError(f"{frame_format=} is not one of {FRAME_FORMATS}")
    if timestamps is not None and not 0 < timestamps <= len(session.timestamps):
        raise ValueError(f"{timestamps=} but the session has {len(session.timestamps)}")


def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write {v!r} into session.toml")
        return repr(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")
