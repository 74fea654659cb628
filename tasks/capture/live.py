"""A live capture session: a folder that a camera gateway (or `tasks.capture.replay_capture`) fills while the
cameras film. The folder contract is in docs/live.md:

    session.toml                     written first; cameras' `source` = their frame folders; a [live] table
    frames/<cam>/<ts:06d>.<ext>      one image per camera and timestamp, each written atomically
    END                              written last: the capture is over (JSON, {"reason": ...})

`LiveSession` polls such a folder and hands out *ready tasks*, in timestamp order, each once. The rule
(`ready_tasks`, a pure function of the arrivals, the clock and `LiveConfig`) is: a timestamp is ready
when every camera not known to be absent has delivered its frame, or `camera_timeout_s` after its first
frame arrived (then it names the cameras missing); a camera that missed a task is absent until it
delivers a frame of a timestamp not yet handed out, so later tasks do not wait for a stopped camera
again. The session ends at the END marker, after `idle_timeout_s` without a new frame, or once every one
of `expected_timestamps` is handed out; `end_reason` says which.

Arrival times are the box's clock (`steady_clock()`, injectable) at the poll that first saw the file, not
its mtime: a file becomes visible only when complete (renamed into place), a gateway's clock may differ
from the box's, and a copy (`rsync -t`) keeps old mtimes. The figure then includes the poll delay
(at most `poll_interval_s`), which is what the box really waited. That clock reads as the wall clock when
the session opens and then advances with `time.monotonic()`: a wall-clock step (NTP, a clock set by hand)
neither ends the session early nor holds a timeout back.
"""

from __future__ import annotations

import json
import logging
import time
import tomllib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from edgerecon.tasks.capture.calibration import cameras_and_turns
from edgerecon.tasks.capture.camera import Camera
from edgerecon.tasks.capture.frames import IMAGE_SUFFIXES, FrameSource, ImageFiles, RotatedSource, imread
from edgerecon.tasks.capture.manifest import MANIFEST, inside
from edgerecon.tasks.capture.session import (
    LIVE_VIEW_MARK,
    CaptureSession,
    ReferenceSpec,
    SceneInfo,
    register_view_opener,
)
from edgerecon.tasks.capture.validate import fit_sizes
from edgerecon.tasks.errors import SessionError

logger = logging.getLogger(__name__)

END_MARKER = "END"
END_REASONS = ("end-marker", "idle-timeout", "all-expected")
READY_WHY = ("complete", "camera-timeout", "cameras-absent", "session-end")


@dataclass(frozen=True)
class LiveConfig:
    """The [live] table of a live session.toml. `camera_timeout_s`: how long after a timestamp's first
    frame the others may come; `idle_timeout_s`: no new frame for this long ends the session;
    `expected_timestamps`: the capture's length if known (the session ends when all are handed out);
    `poll_interval_s`: how often `LiveSession.follow` looks at the folder."""

    camera_timeout_s: float = 2.0
    idle_timeout_s: float = 30.0
    expected_timestamps: int | None = None
    poll_interval_s: float = 0.1

    def __post_init__(self) -> None:
        if not (self.camera_timeout_s > 0 and self.idle_timeout_s > 0 and self.poll_interval_s > 0):
            raise ValueError(
                f"{self.camera_timeout_s=}, {self.idle_timeout_s=}, {self.poll_interval_s=}: expected > 0"
            )
        if self.expected_timestamps is not None and self.expected_timestamps < 1:
            raise ValueError(f"{self.expected_timestamps=} but expected >= 1 or None")

    @classmethod
    def from_table(cls, table: Mapping[str, Any], manifest: Path | None = None) -> LiveConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(table) - known)
        if unknown:
            raise SessionError(f"[live] has unknown keys {unknown}; known: {sorted(known)}", file=manifest)
        try:
            return cls(**dict(table))
        except (TypeError, ValueError) as exc:
            raise SessionError(f"[live] is invalid: {exc}", file=manifest) from exc

    def to_table(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}


@dataclass(frozen=True)
class ReadyTask:
    """One timestamp handed out: the cameras whose frames it has and those missing, when its first and
    last frames arrived, when it was handed out (`ready_s`) and why (one of READY_WHY)."""

    timestamp: int
    cameras_present: tuple[str, ...]
    missing: tuple[str, ...]
    first_arrival_s: float
    last_arrival_s: float
    ready_s: float
    why: str


def steady_clock(
    wall: Callable[[], float] = time.time, monotonic: Callable[[], float] = time.monotonic
) -> Callable[[], float]:
    """A clock that reads `wall()` when made and then advances with `monotonic()`: epoch seconds that a
    report can set beside file and worker times, and differences (timeouts, latencies within the
    session) that a step of the wall clock does not change."""
    wall0, mono0 = wall(), monotonic()
    return lambda: wall0 + (monotonic() - mono0)


def ready_tasks(
    pending: Mapping[int, Mapping[str, float]],
    cameras: Sequence[str],
    now: float,
    config: LiveConfig,
    *,
    absent: Iterable[str] = (),
    final: bool = False,
) -> list[ReadyTask]:
    """The tasks ready at `now`, in timestamp order. `pending`: per timestamp not yet handed out, the
    arrival time of each camera's frame that came. A timestamp is ready when every camera not in `absent`
    has delivered ("complete", or "cameras-absent" if absent ones are missing), when `camera_timeout_s`
    has passed since its first frame ("camera-timeout"), or at the session's end (`final`:
    "session-end"). A camera missing from a task handed out is absent for the later ones unless it has
    a frame in one of them. Release stops at the first timestamp not ready, so tasks come out in order."""
    order = sorted(ts for ts, got in pending.items() if got)
    later: dict[int, set[str]] = {}  # cameras with a frame in a pending timestamp after ts
    seen: set[str] = set()
    for ts in reversed(order):
        later[ts] = set(seen)
        seen |= set(pending[ts])
    gone = set(absent)
    out = []
    for ts in order:
        got = pending[ts]
        first, last = min(got.values()), max(got.values())
        present = tuple(c for c in cameras if c in got)
        missing = tuple(c for c in cameras if c not in got)
        if all(c in got for c in cameras if c not in gone):
            why = "cameras-absent" if missing else "complete"
        elif now - first >= config.camera_timeout_s:
            why = "camera-timeout"
        elif final:
            why = "session-end"
        else:
            break
        out.append(ReadyTask(ts, present, missing, first, last, now, why))
        gone = (gone | set(missing)) - later[ts]  # a camera that missed this task is not waited for again
    return out


class Readiness:
    """The readiness state between polls, without I/O: frames seen (`observe`) and tasks handed out
    (`release`). Frames of a timestamp already handed out are `late` and never make a second task."""

    def __init__(self, cameras: Sequence[str], config: LiveConfig) -> None:
        self.cameras = tuple(cameras)
        self.config = config
        self.pending: dict[int, dict[str, float]] = {}
        self.released_up_to = -1
        self.absent: set[str] = set()
        self.late: list[tuple[int, str]] = []
        self.last_new_s: float | None = None

    def observe(self, frames: Iterable[tuple[int, str]], now: float) -> int:
        """Record frames (timestamp, camera) first seen at `now`; returns how many were new."""
        new = 0
        for ts, cam in frames:
            if cam not in self.cameras:
                raise ValueError(f"frame of camera {cam!r} at {ts=}, but the session has {self.cameras}")
            new += 1
            if ts <= self.released_up_to:
                self.late.append((ts, cam))
                logger.warning("camera %s delivered timestamp %d after it was handed out; ignored", cam, ts)
                continue
            self.pending.setdefault(ts, {}).setdefault(cam, now)
            self.absent.discard(cam)
        if new:
            self.last_new_s = now
        return new

    def release(self, now: float, *, final: bool = False) -> list[ReadyTask]:
        tasks = ready_tasks(self.pending, self.cameras, now, self.config, absent=self.absent, final=final)
        for task in tasks:
            del self.pending[task.timestamp]
            self.released_up_to = task.timestamp
            self.absent.update(task.missing)
        # As in ready_tasks: a camera with a frame still pending has delivered since.
        self.absent -= {c for got in self.pending.values() for c in got}
        return tasks


@dataclass
class FrameIndex:
    """The frames of one camera's folder by timestamp (the number in the file name)."""

    folder: Path
    files: dict[int, Path] = field(default_factory=dict)

    def scan(self) -> list[int]:
        """New timestamps since the last scan. Temporary names (hidden, `.tmp`) are not frames."""
        if not self.folder.is_dir():
            return []
        new = []
        for entry in self.folder.iterdir():
            ts = frame_timestamp(entry.name)
            if ts is not None and ts not in self.files:
                self.files[ts] = entry
                new.append(ts)
        return sorted(new)


def frame_timestamp(name: str) -> int | None:
    """The timestamp a frame file name gives (`000012.jpg` -> 12); None for anything else."""
    stem, dot, suffix = name.partition(".")
    if not dot or not stem.isdigit() or f".{suffix.lower()}" not in IMAGE_SUFFIXES:
        return None
    return int(stem)


class LiveSession:
    """A growing session folder, polled. `ready(now)` scans the folder once and returns the tasks that
    became ready; `finished` and `end_reason` say whether and why the session ended; `session(...)` is a
    `CaptureSession` over the frames seen (any subset of cameras), for the reconstruction and the DD."""

    def __init__(
        self,
        root: Path,
        data: dict[str, Any],
        manifest: Path,
        config: LiveConfig,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.root = Path(root).resolve()
        self.data = data
        self.manifest = manifest
        self.config = config
        self.clock = clock = clock or steady_clock()
        self.name = str(data.get("name", self.root.name))
        self.fps = float(data.get("fps", 25.0))
        cameras, self._turns = cameras_and_turns(data, self.root, manifest)
        self._cameras = {c.id: c for c in cameras}
        self._fitted: dict[str, Camera] = {}
        self.camera_ids = [c.id for c in cameras]
        self.index: dict[str, FrameIndex] = {}
        for entry, cam in zip(data.get("cameras") or [], cameras, strict=True):
            src = inside(self.root, entry.get("source"), manifest, camera=cam.id, must_exist=False)
            if src.exists() and not src.is_dir():
                raise SessionError(
                    "live mode follows image folders; a video file or stream must be spooled into one "
                    "first (tasks.capture.live_streams.StreamSpool)",
                    file=src,
                    camera=cam.id,
                )
            self.index[cam.id] = FrameIndex(src)
        self.state = Readiness(self.camera_ids, config)
        self.state.last_new_s = clock()
        self.tasks: list[ReadyTask] = []
        self.end_reason: str | None = None
        self.end_marker: dict[str, Any] | None = None
        # Set by a resumed run before its first poll: stamp the frames found then with their mtime.
        self.arrivals_from_mtime = False

    @classmethod
    def open(
        cls, path: str | Path, *, clock: Callable[[], float] | None = None, config: LiveConfig | None = None
    ) -> LiveSession:
        """Follow the live session at `path` (its folder or session.toml). `config` replaces the
        manifest's [live] table; `clock` the session's `steady_clock()`. A missing manifest is a
        SessionError: the gateway writes it first."""
        path = Path(path)
        manifest = path / MANIFEST if path.is_dir() or not path.suffix else path
        try:
            data = tomllib.loads(manifest.read_text())
        except FileNotFoundError as exc:
            raise SessionError("live session has no manifest (yet)", file=manifest) from exc
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise SessionError(f"manifest cannot be read: {exc}", file=manifest) from exc
        if not data.get("cameras"):
            raise SessionError("session names no cameras (empty session)", file=manifest)
        cfg = config or LiveConfig.from_table(data.get("live", {}), manifest)
        return cls(manifest.parent, data, manifest, cfg, clock)

    # ---------------------------------------------------------------- polling
    @property
    def finished(self) -> bool:
        return self.end_reason is not None

    @property
    def late_frames(self) -> list[tuple[int, str]]:
        return list(self.state.late)

    def ready(self, now: float | None = None) -> list[ReadyTask]:
        """One poll at `now` (default: the clock): new frames, then the tasks ready in timestamp order,
        each handed out once. At the end every pending timestamp comes out; afterwards always []."""
        if self.finished:
            return []
        now = self.clock() if now is None else now
        marker = self.root / END_MARKER
        ended = marker.is_file()  # before the scan: every frame written before END is then seen
        frames = [(ts, cam) for cam, idx in self.index.items() for ts in idx.scan()]
        if self.arrivals_from_mtime and frames:
            # A resumed run: the frames already there came while no box watched; their arrival is the
            # file's time (never later than now), so their latency is not understated.
            self.arrivals_from_mtime = False
            new = 0
            for ts, cam in sorted(frames):
                t = min(now, self.index[cam].files[ts].stat().st_mtime)
                new += self.state.observe([(ts, cam)], t)
            self.state.last_new_s = now
        else:
            new = self.state.observe(sorted(frames), now)
        idle = not new and now - (self.state.last_new_s or now) >= self.config.idle_timeout_s
        tasks = self.state.release(now, final=ended or idle)
        self.tasks += tasks
        if ended:
            self.end_marker = _read_marker(marker)
            self._end("end-marker")
        elif idle:
            self._end("idle-timeout")
        elif self._all_expected():
            self._end("all-expected")
        return tasks

    def follow(self, sleep: Callable[[float], None] = time.sleep) -> Iterator[ReadyTask]:
        """Every task until the session ends, polling every `poll_interval_s`."""
        while not self.finished:
            yield from self.ready()
            if not self.finished:
                sleep(self.config.poll_interval_s)

    def _all_expected(self) -> bool:
        n = self.config.expected_timestamps
        return n is not None and self.state.released_up_to >= n - 1 and not self.state.pending

    def _end(self, reason: str) -> None:
        self.end_reason = reason
        logger.info(
            "live session %s ended (%s) after %d tasks, %d late frames",
            self.name,
            reason,
            len(self.tasks),
            len(self.state.late),
        )

    # ---------------------------------------------------------------- sessions for the work
    def session(
        self, camera_ids: Sequence[str] | None = None, timestamps: Sequence[int] | None = None
    ) -> CaptureSession:
        """A CaptureSession over the frames seen so far: the cameras `camera_ids` (default all) and the
        `timestamps` (default every one handed out). A frame a camera did not deliver is a SessionError
        at access, naming camera and timestamp."""
        ids = list(self.camera_ids if camera_ids is None else camera_ids)
        unknown = [c for c in ids if c not in self._cameras]
        if unknown or not ids:
            raise SessionError(
                f"cameras {unknown or ids} are not a non-empty subset of {self.camera_ids}",
                file=self.manifest,
            )
        ts = sorted(t.timestamp for t in self.tasks) if timestamps is None else list(timestamps)
        sources = {cid: self.source(cid, dict(self.index[cid].files)) for cid in ids}
        return CaptureSession(timestamps=ts, **self.session_fields(sources))

    def source(self, cid: str, files: dict[int, Path], counted: Sequence[int] | None = None) -> FrameSource:
        """Camera `cid`'s frame files (timestamp -> path) as a source, turned as its calibration says.
        `counted`: the timestamps whose files the source lists (`files`: what a session's fingerprint, and
        so the background's cache key, counts); all of them when None."""
        src = TimestampFolderSource(self.index[cid].folder, cid, files)
        if counted is not None:
            src.files = [files[t] for t in counted]
        turns = self._turns.get(cid, 0)
        return RotatedSource(src, turns) if turns % 4 else src

    def session_fields(self, sources: dict[str, FrameSource]) -> dict[str, Any]:
        """What a `CaptureSession` over `sources` (camera id -> source) takes from this folder: all but its
        timestamps."""
        return {
            "name": self.name,
            "root": self.root,
            "cameras": [self._fit(cid, src) for cid, src in sources.items()],
            "sources": sources,
            "fps": self.fps,
            "scene": _scene(self.data),
            "reference": _reference(self.data, self.root, self.manifest),
            "manifest_path": self.manifest,
        }

    def task_session(self, task: ReadyTask) -> CaptureSession:
        """The session of one task: its timestamp and the cameras that delivered it."""
        return self.session(task.cameras_present, [task.timestamp])

    def _fit(self, cid: str, src: FrameSource) -> Camera:
        # The calibrated size against the first frame, once per camera (crop policy as offline).
        if cid not in self._fitted:
            self._fitted[cid] = fit_sizes([self._cameras[cid]], {cid: src}, self.data, self.manifest)[0]
        return self._fitted[cid]


class TimestampFolderSource(ImageFiles):
    """A camera's growing frame folder, indexed by the timestamp in each file's name (not by position:
    a frame the gateway dropped leaves a gap instead of shifting every later frame)."""

    kind = "live image folder"

    def __init__(self, path: Path, camera: str, files: Mapping[int, Path]) -> None:
        super().__init__(path, camera)
        self.by_ts = dict(files)
        self.files = [self.by_ts[t] for t in sorted(self.by_ts)]

    def __len__(self) -> int:
        return len(self.by_ts)

    def _imread(self, index: int, flag: int) -> np.ndarray:
        path = self.by_ts.get(index)
        if path is None:
            raise SessionError(
                f"camera delivered no frame {index} ({len(self.by_ts)} frames so far)",
                file=self.path,
                camera=self.camera,
                timestamp=index,
            )
        # The offline sources' read: the header's size is checked before decoding (a hostile frame)
        return imread(path, flag, camera=self.camera, timestamp=index)

    def size(self) -> tuple[int, int]:
        if not self.by_ts:
            raise SessionError("camera has delivered no frame yet", file=self.path, camera=self.camera)
        img = self.read(min(self.by_ts))
        return img.shape[1], img.shape[0]


def _scene(data: Mapping[str, Any]) -> SceneInfo:
    d = data.get("scene", {})
    return SceneInfo(
        depth_range=tuple(d["depth_range"]) if "depth_range" in d else None,
        bbox_min=tuple(d["bbox_min"]) if "bbox_min" in d else None,
        bbox_max=tuple(d["bbox_max"]) if "bbox_max" in d else None,
    )


def _reference(data: Mapping[str, Any], root: Path, manifest: Path) -> ReferenceSpec | None:
    ref = data.get("reference")
    if ref is None:
        return None
    path = inside(root, ref.get("path"), manifest, must_exist=False)
    return ReferenceSpec(kind=str(ref.get("kind", "")), path=path)


def _read_marker(path: Path) -> dict[str, Any]:
    """The END marker's content: JSON with a `reason`; a plain-text marker's text is the reason."""
    text = path.read_text(errors="replace").strip()
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        return {"reason": text or "unspecified"}
    return data if isinstance(data, dict) else {"reason": str(data)}


# ---------------------------------------------------------------- views for the workers
# A live folder grows while the box works, so the workers cannot open it once and cache it: every window
# hands them a *view spec*, a string naming the folder, the cameras and the newest timestamp the view
# covers (`view_spec`). `open_view` (a worker's `_session`) opens it as a `LiveView`: a CaptureSession
# over the frames of those cameras up to that timestamp.
VIEW_MARK = LIVE_VIEW_MARK
# The static background (split mode: a per-pixel median over `session.timestamps`) of a live session can
# only come from frames already filmed. A view's `timestamps` are its *basis*: its first 1, 3, 9, 27, ...
# timestamps (the largest power of three it has), so the background, keyed by the view's fingerprint, is
# rebuilt a few times (log3 of the session's length) rather than at every window; every frame up to the
# view's newest timestamp is readable.
BASIS_GROWTH = 3


def view_spec(root: str | Path, cameras: Sequence[str], upto: int) -> str:
    """The string a worker opens with `open_view`: folder `root`, `cameras`, timestamps <= `upto`."""
    if not cameras:
        raise ValueError(f"a live view needs at least one camera, got {cameras!r}")
    bad = [c for c in cameras if not c or any(ch in c for ch in ",;=")]
    if bad:
        raise ValueError(f"camera ids {bad} cannot be named in a view spec (',', ';', '=')")
    return f"{Path(root).resolve() / MANIFEST}{VIEW_MARK}cams={','.join(cameras)};upto={int(upto)}"


def is_view_spec(path: str) -> bool:
    return VIEW_MARK in str(path)


def parse_view_spec(spec: str) -> tuple[Path, list[str], int]:
    """(manifest, cameras, upto) of a `view_spec` string; ValueError for anything else."""
    manifest, mark, rest = str(spec).partition(VIEW_MARK)
    fields_ = dict(kv.split("=", 1) for kv in rest.split(";") if "=" in kv)
    if not mark or "cams" not in fields_ or "upto" not in fields_:
        raise ValueError(f"{spec=} is not a live view spec (expected <manifest>{VIEW_MARK}cams=..;upto=N)")
    return Path(manifest), [c for c in fields_["cams"].split(",") if c], int(fields_["upto"])


@dataclass
class LiveView(CaptureSession):
    """A CaptureSession over a live folder's frames (`open_view`): `timestamps` is the view's basis (see
    BASIS_GROWTH), `readable` every timestamp whose frames all its cameras delivered up to the view's
    newest."""

    readable: frozenset[int] = frozenset()

    @property
    def _ts_set(self) -> set[int]:
        return set(self.readable)


def basis_size(n: int, growth: int = BASIS_GROWTH) -> int:
    """The largest power of `growth` that is <= n (n >= 1): how many first timestamps a view's basis has."""
    if n < 1:
        raise ValueError(f"{n=} but a view needs at least one timestamp")
    size = 1
    while size * growth <= n:
        size *= growth
    return size


def open_view(spec: str) -> LiveView:
    """The `LiveView` a `view_spec` names (a worker's session of one window or task). A camera that has
    delivered no frame up to the view's newest timestamp, or a view with no complete timestamp, is a
    SessionError."""
    manifest, cams, upto = parse_view_spec(spec)
    live = LiveSession.open(manifest)
    for cid in cams:
        if cid not in live.index:
            raise SessionError(f"view names camera {cid!r}; the session has {live.camera_ids}", file=manifest)
        live.index[cid].scan()
    have = [{t for t in live.index[c].files if t <= upto} for c in cams]
    readable = sorted(set.intersection(*have)) if have else []
    if not readable:
        raise SessionError(f"cameras {cams} share no delivered timestamp up to {upto}", file=manifest)
    basis = readable[: basis_size(len(readable))]
    sources = {
        cid: live.source(cid, {t: p for t, p in live.index[cid].files.items() if t <= upto}, counted=basis)
        for cid in cams
    }
    return LiveView(timestamps=list(basis), readable=frozenset(readable), **live.session_fields(sources))


# `CaptureSession.open(view_spec(...))` opens a view through this hook (session.py cannot import this module).
register_view_opener(VIEW_MARK, open_view)
