"""The difference detector (DD) of paper Sections 4.1-4.2: which tasks of a window are worth reconstructing.

The metric, as the paper's authors compute it: each grayscale frame is min-max normalised to [0.1, 1]
as float32; a pixel has changed where ((b - a) / (b + a))^2 > 0.0075; a camera's score is the fraction
of changed pixels and a task's score the mean over its cameras. A task is always compared with the
frames of the last *reconstructed* (selected) task, never with the previous frame, so slow motion
accumulates until it crosses the threshold d.

Two implementations:
- the plain full-resolution reference (`normalise`, `changed_fraction_reference`), float32 as the
  authors wrote it, kept for the tests and the benchmark;
- the fast one (`prepare`, `changed_fraction`). For two 8-bit frames the test above depends only on
  the pair of grey levels, so it is evaluated once per grey level of the reference frame (a 256-entry
  table of the unchanged interval of the other frame's levels) and applied with `cv2.LUT`/`compare`:
  bit-identical to the reference at full resolution. At `scale` < 1 the same test runs on a strided
  sample of the pixels (every 1/scale-th row and column, min/max from the full frame), an unbiased
  estimate of the changed fraction (area averaging would smooth noise away and bias it low). In
  `select`, a sampled score within `refine` (relative) of d is recomputed exactly, so the decisions
  are the reference's.

What the fast one reads (issue 22): each task's frames once, as `frames.Luma` (the whole frame's min and
max, the sample, every pixel only on demand). A `CaptureSession`'s image-folder frames come straight from
the source, the cameras of a task on a pool of threads (one a core: OpenCV and file reads release the
GIL; `_read_pool`); a plain 24-bit BMP (the renderer's format) is then read in one pass of stripes that
finds its exact extremes and sample, so the full-resolution frame is made only for a re-check near d;
other sources (video: one capture per thread, decoded in order) give their decoded gray frame on the
caller's thread. The reference's per-pixel unchanged interval (`unchanged_bounds`) is kept while it stays
the reference. The re-check itself is kept: a strided sample bounds nothing about the pixels it skips, so
no sampled score proves on which side of d the exact one lies. A bound from every pixel's fast gray
(within one level of the exact luma) does, and was tried: kept with each frame, it settled 12 of the 42
re-checks of the rendered 1080p benchmark, yet the DD ran slower (86-149 against 125-206 tasks/s in
alternating runs): a new 2 MB array a frame costs more than those re-checks.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from itertools import pairwise
from typing import Any, Protocol

import cv2
import numpy as np
from edgerecon.tasks.capture.frames import Luma, luma_of
from edgerecon.tasks.errors import SessionError

logger = logging.getLogger(__name__)

NORM_LOW = 0.1  # normalised range [NORM_LOW, 1]: b + a >= 0.2, so the ratio below is always defined
CHANGE_THRESHOLD = 0.0075  # a pixel changed where ((b - a) / (b + a))^2 exceeds this
DEFAULT_SCALE = 0.25
DEFAULT_REFINE = 0.1


class GrayFrames(Protocol):
    """What the detector needs of a session: `CaptureSession` is one."""

    @property
    def camera_ids(self) -> list[str]: ...

    def frame(self, camera_id: str, timestamp: int, r: float = 1.0, *, gray: bool = False) -> np.ndarray: ...


def _check_gray(gray: np.ndarray) -> None:
    if not isinstance(gray, np.ndarray) or gray.ndim != 2 or gray.size == 0:
        shape = getattr(gray, "shape", None)
        raise ValueError(f"{shape=} but expected a non-empty 2-D grayscale image (H, W)")


# ------------------------------------------------------------------------------ reference metric
def normalise(gray: np.ndarray) -> np.ndarray:
    """Reference normalisation (paper Sec. 4.2): per image (g - min) / (max - min) * 0.9 + 0.1, float32.

    Takes a 2-D grayscale image of any numeric dtype; returns float32 of the same shape in [0.1, 1].
    A flat image maps to 0.1 everywhere (its normalisation is otherwise 0 / 0).
    """
    _check_gray(gray)
    g = gray.astype(np.float32)
    lo, hi = float(g.min()), float(g.max())
    if hi <= lo:
        return np.full(g.shape, NORM_LOW, dtype=np.float32)
    return ((g - lo) / (hi - lo) * np.float32(1.0 - NORM_LOW) + np.float32(NORM_LOW)).astype(np.float32)


def changed_fraction_reference(a: np.ndarray, b: np.ndarray) -> float:
    """Reference metric: the fraction of pixels where ((b - a) / (b + a))^2 > 0.0075.

    Takes two normalised images (`normalise`) of one shape; returns a float in [0, 1].
    """
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"{a.shape=} and {b.shape=} but expected two 2-D images of one shape")
    ratio = (b - a) / (b + a)
    return float(np.mean(ratio * ratio > CHANGE_THRESHOLD))


# ------------------------------------------------------------------------------ fast metric
@dataclass(frozen=True)
class Prepared:
    """An 8-bit frame ready for `changed_fraction`: its (possibly strided) pixels and the min and max
    grey level of the full-resolution frame, which fix its normalisation."""

    pixels: np.ndarray
    lo: int
    hi: int
    step: int = 1

    @property
    def nbytes(self) -> int:
        return int(self.pixels.nbytes)


def prepare(gray: np.ndarray, scale: float = DEFAULT_SCALE) -> Prepared:
    """Prepare an 8-bit grayscale frame: min/max of the full frame, pixels sampled every round(1/scale).

    Takes a 2-D uint8 image and a scale in (0, 1] (1 keeps every pixel, without a copy); returns a
    `Prepared`.
    """
    _check_gray(gray)
    if gray.dtype != np.uint8:
        raise ValueError(
            f"{gray.dtype=} but the fast metric expects 8-bit grayscale (use normalise for others)"
        )
    if not (0.0 < scale <= 1.0):
        raise ValueError(f"{scale=} but expected a scale in (0, 1]")
    lo, hi, _, _ = cv2.minMaxLoc(gray)
    step = max(1, round(1.0 / scale))
    # Start inside each step x step block rather than on its corner: the sample then covers the frame evenly.
    pixels = gray if step == 1 else np.ascontiguousarray(gray[step // 2 :: step, step // 2 :: step])
    return Prepared(pixels=pixels, lo=int(lo), hi=int(hi), step=step)


@lru_cache(maxsize=4096)
def _unchanged_interval(lo_a: int, hi_a: int, lo_b: int, hi_b: int) -> tuple[np.ndarray, np.ndarray]:
    """For every grey level of frame a, the first and last grey level of frame b that do NOT count as
    changed, evaluated with the reference's own float32 arithmetic (so the decision is bit-identical).
    The ratio (b - a) / (b + a) grows with b, so the unchanged levels form one interval."""
    levels = np.arange(256, dtype=np.uint8)
    a = normalise_levels(levels, lo_a, hi_a)[:, None]
    b = normalise_levels(levels, lo_b, hi_b)[None, :]
    ratio = (b - a) / (b + a)
    unchanged = ~(ratio * ratio > CHANGE_THRESHOLD)
    some = unchanged.any(axis=1)
    first = np.where(some, unchanged.argmax(axis=1), 255)
    last = np.where(some, 255 - unchanged[:, ::-1].argmax(axis=1), 254)  # first 255, last 254: all changed
    return first.astype(np.uint8), last.astype(np.uint8)


def normalise_levels(levels: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """`normalise` applied to grey levels with a frame's min and max: the same float32 operations."""
    g = levels.astype(np.float32)
    if hi <= lo:
        return np.full(g.shape, NORM_LOW, dtype=np.float32)
    return ((g - float(lo)) / float(hi - lo) * np.float32(1.0 - NORM_LOW) + np.float32(NORM_LOW)).astype(
        np.float32
    )


def changed_fraction(a: Prepared, b: Prepared) -> float:
    """Fast metric: the fraction of (sampled) pixels where ((b - a) / (b + a))^2 > 0.0075 after each
    frame's min-max normalisation. Takes two `Prepared` of one shape and step; returns a float in [0, 1]."""
    _check_pair(a, b)
    return _changed_share(unchanged_bounds(a, b.lo, b.hi), b)


def _check_pair(a: Prepared, b: Prepared) -> None:
    if a.pixels.shape != b.pixels.shape or a.step != b.step:
        raise ValueError(
            f"{a.pixels.shape=} (step {a.step}) and {b.pixels.shape=} (step {b.step}) "
            "but expected one shape and step"
        )


def unchanged_bounds(a: Prepared, lo_b: int, hi_b: int) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel of frame a, the least and greatest grey level of the other frame (whose min and max are
    lo_b, hi_b) that does not count as changed: what a reference frame contributes to every comparison
    with frames of that min and max, so the detector computes it once per reference."""
    first, last = _unchanged_interval(a.lo, a.hi, lo_b, hi_b)
    return cv2.LUT(a.pixels, first), cv2.LUT(a.pixels, last)


def _changed_share(bounds: tuple[np.ndarray, np.ndarray], b: Prepared) -> float:
    # b is unchanged where first <= b <= last (one inRange); the changed count is the rest, as an integer.
    size = b.pixels.size
    return (size - cv2.countNonZero(cv2.inRange(b.pixels, bounds[0], bounds[1]))) / size


# ------------------------------------------------------------------------------ selection
@dataclass(frozen=True)
class Selection:
    """What the DD decided over one window.

    `selected`: the tasks to reconstruct, in order. `scores`: every consumed task's score against
    the reference it was compared with (the first task of a session, selected without a reference,
    has none). `consumed`: the timestamps the window used up (all of them unless `max_selected`
    ended it early); the next window starts after the last. `reference_ts`: the last selected task,
    the reference for the next window. `decode_s` / `diff_s`: seconds spent decoding frames and
    differencing them. `refined`: sampled scores recomputed at full resolution near d.
    `unreadable`: consumed tasks with a frame that did not read, each with the `camera`, `file` and
    `reason`: that task's failure (never selected, never a reference), not the session's.
    """

    selected: list[int]
    scores: dict[int, float]
    consumed: list[int]
    reference_ts: int
    threshold: float
    decode_s: float = 0.0
    diff_s: float = 0.0
    refined: int = 0
    unreadable: dict[int, dict[str, Any]] = field(default_factory=dict)

    @property
    def ratio(self) -> float:
        """The paper's s^t = |I_DD| / |I| over the consumed tasks (0 for an empty window)."""
        return len(self.selected) / len(self.consumed) if self.consumed else 0.0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["scores"] = {str(k): v for k, v in self.scores.items()}
        d["unreadable"] = {str(k): v for k, v in self.unreadable.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Selection:
        return cls(
            selected=[int(x) for x in d["selected"]],
            scores={int(k): float(v) for k, v in d["scores"].items()},
            consumed=[int(x) for x in d["consumed"]],
            reference_ts=int(d["reference_ts"]),
            threshold=float(d["threshold"]),
            decode_s=float(d.get("decode_s", 0.0)),
            diff_s=float(d.get("diff_s", 0.0)),
            refined=int(d.get("refined", 0)),
            unreadable={int(k): dict(v) for k, v in d.get("unreadable", {}).items()},
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


class DifferenceDetector:
    """Scores and selects the tasks of a session (anything with `camera_ids` and `frame(..., gray=True)`).

    `fast=True` (default): the table-driven metric on a sample of `scale` of the linear resolution,
    with scores within `refine` * d of d recomputed at full resolution in `select`; `fast=False`: the
    plain full-resolution reference. Each task's frames are read once, as `Luma` (a `CaptureSession`'s
    BMP frames only as far as the sample and the frame's extremes need until a re-check asks for every
    pixel); the samples of the last `cache_tasks` tasks are kept, so scoring pairs (i, i+1..i+50) reads
    each task once, and whole frames for a few recent tasks and the current reference. What the
    reference contributes to a comparison (`unchanged_bounds`) is computed once per reference and
    min/max of the other frame. `decode_s` and `diff_s` accumulate the time spent.
    """

    def __init__(
        self,
        session: GrayFrames,
        *,
        fast: bool = True,
        scale: float = DEFAULT_SCALE,
        refine: float = DEFAULT_REFINE,
        cache_tasks: int = 64,
    ) -> None:
        if not (0.0 < scale <= 1.0):
            raise ValueError(f"{scale=} but expected a scale in (0, 1]")
        if not (math.isfinite(refine) and refine >= 0.0):
            raise ValueError(f"{refine=} but expected a relative band >= 0")
        if cache_tasks < 2:
            raise ValueError(f"{cache_tasks=} but expected at least 2 (a reference and a current task)")
        if not session.camera_ids:
            raise ValueError("the session has no cameras to difference")
        self.session = session
        self.fast = fast
        self.scale = scale if fast else 1.0
        self.step = max(1, round(1.0 / self.scale))  # `prepare`'s sampling step
        self.refine = refine
        self.decode_s = 0.0
        self.diff_s = 0.0
        self.refined = 0
        self._readers = [_luma_reader(session, cam) for cam in session.camera_ids]
        # A task's image files are read on several threads at once (OpenCV and file reads release the
        # GIL); other sources (a video's captures are per thread, decoded in order) on the caller's.
        self._threaded = len(self._readers) > 1 and all(r is not None for r in self._readers)
        self._sampled: _Lru = _Lru(cache_tasks)
        self._luma: _Lru = _Lru(cache_tasks if not fast else 3)
        self._pinned: tuple[int, list[Luma]] | None = None
        self._bounds: dict[tuple[int, int, int, int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._bounds_ref: int | None = None

    # ------------------------------------------------------------------ frames
    def lumas(self, ts: int) -> list[Luma]:
        """The task's frames as `Luma`, one per camera (read once, cached)."""
        if self._pinned is not None and self._pinned[0] == ts:
            return self._pinned[1]
        hit = self._luma.get(ts)
        if hit is not None:
            return hit
        t0 = time.perf_counter()
        cams = list(enumerate(self.session.camera_ids))
        pool = _read_pool() if self._threaded else None
        if pool is None:
            frames = [self._read(k, cam, ts) for k, cam in cams]
        else:
            # In camera order: the first camera whose frame does not read raises, as read one by one.
            frames = [f.result() for f in [pool.submit(self._read, k, cam, ts) for k, cam in cams]]
        self.decode_s += time.perf_counter() - t0
        self._luma.put(ts, frames)
        return frames

    def _read(self, k: int, cam: str, ts: int) -> Luma:
        reader = self._readers[k]
        lum = reader(ts, self.step) if reader is not None else None
        if lum is None:
            gray = self.session.frame(cam, ts, gray=True)
            prepare(gray, 1.0)  # the same checks (and errors) as before the frames came as Luma
            lum = luma_of(gray, self.step)
        return lum

    def full(self, ts: int) -> list[Prepared]:
        """The task's full-resolution 8-bit gray frames, one per camera (decoded once, cached)."""
        lumas = self.lumas(ts)
        if not all(lum.has_full for lum in lumas):
            t0 = time.perf_counter()
            pool = _read_pool() if self._threaded else None
            if pool is None:
                for lum in lumas:
                    lum.full()
            else:
                for f in [pool.submit(lum.full) for lum in lumas]:
                    f.result()
            self.decode_s += time.perf_counter() - t0
        return [Prepared(pixels=lum.full(), lo=lum.lo, hi=lum.hi) for lum in lumas]

    def sampled(self, ts: int) -> list[Prepared]:
        """The task's frames sampled at `scale` (the full frames when scale is 1), cached."""
        if self.scale == 1.0:
            return self.full(ts)
        hit = self._sampled.get(ts)
        if hit is not None:
            return hit
        frames = [Prepared(pixels=lum.sample, lo=lum.lo, hi=lum.hi, step=self.step) for lum in self.lumas(ts)]
        self._sampled.put(ts, frames)
        return frames

    def pin(self, ts: int) -> None:
        """Keep the frames of `ts` (the current reference) out of the LRU's reach."""
        self._pinned = (ts, self.lumas(ts))

    # ------------------------------------------------------------------ scores
    def score(self, reference_ts: int, ts: int, *, exact: bool = False) -> float:
        """The score of task `ts` against task `reference_ts`: the mean over cameras of the changed
        pixel fraction (paper Sec. 4.2), in [0, 1]. Sampled at `scale` unless `exact` or not fast."""
        if not self.fast:
            ref, cur = self.full(reference_ts), self.full(ts)
            t0 = time.perf_counter()
            # The plain reference normalises both frames for every pair, as the authors' code does.
            fr = [
                changed_fraction_reference(normalise(a.pixels), normalise(b.pixels))
                for a, b in zip(ref, cur, strict=True)
            ]
        else:
            full = exact or self.scale == 1.0
            ref, cur = (
                (self.full(reference_ts), self.full(ts))
                if full
                else (self.sampled(reference_ts), self.sampled(ts))
            )
            t0 = time.perf_counter()
            fr = [
                _changed_share(self._reference_bounds(reference_ts, k, a, b, full), b)
                for k, (a, b) in enumerate(zip(ref, cur, strict=True))
            ]
        self.diff_s += time.perf_counter() - t0
        return float(np.mean(fr))

    def _reference_bounds(
        self, reference_ts: int, k: int, a: Prepared, b: Prepared, full: bool
    ) -> tuple[np.ndarray, np.ndarray]:
        """`unchanged_bounds` of camera k's reference frame for b's min and max, kept while the
        reference is the same task (a window compares many tasks with one reference)."""
        _check_pair(a, b)
        if self._bounds_ref != reference_ts:  # a new reference: a new dict (no shared one is mutated)
            self._bounds, self._bounds_ref = {}, reference_ts
        bounds, key = self._bounds, (reference_ts, k, int(full), b.lo, b.hi)
        hit = bounds.get(key)
        if hit is None:
            hit = bounds[key] = unchanged_bounds(a, b.lo, b.hi)
        return hit

    def exceeds(self, reference_ts: int, ts: int, d: float) -> tuple[bool, float]:
        """The DD decision for one pair: (score > d, score). A sampled score within `refine` * d of d
        is recomputed at full resolution, so the decision is the reference implementation's."""
        s = self.score(reference_ts, ts)
        if self.fast and self.scale < 1.0 and abs(s - d) <= self.refine * d:
            s = self.score(reference_ts, ts, exact=True)
            self.refined += 1
        return s > d, s

    def select(
        self,
        timestamps: Sequence[int],
        d: float,
        reference_ts: int | None = None,
        max_selected: int | None = None,
    ) -> Selection:
        """Select the tasks of one window at threshold d (paper Sec. 4.1, DD: I^t -> I^t_DD).

        Takes strictly increasing `timestamps` after `reference_ts`; with `reference_ts` None the
        window opens the session and its first task is always selected. A task is selected when its
        score against the current reference exceeds d, and then becomes the reference. With
        `max_selected` (the cap |I_DD| <= sum_k x_k^MAX of Sec. 5.3) the window ends at the task that
        fills the cap. Returns a `Selection`.
        """
        ts_list = _window_timestamps(timestamps, d, reference_ts, max_selected)
        window = _Window(self, float(d), max_selected)
        if reference_ts is None:
            ts_list = window.open_session(ts_list)
        else:
            window.take_reference(int(reference_ts))
        window.scan(ts_list)
        logger.debug("DD d=%.4f: %d of %d tasks selected", d, len(window.selected), len(window.consumed))
        return window.selection()


_POOLS: dict[int, ThreadPoolExecutor] = {}


def _read_pool() -> ThreadPoolExecutor | None:
    """The threads that read a task's frames, one per core this process may use (at most 8): None on a
    single core. One pool per process id, so that a forked child never waits on its parent's threads."""
    affinity = getattr(os, "sched_getaffinity", None)  # Linux: the cores this process may run on
    n = min(8, len(affinity(0)) if affinity is not None else os.cpu_count() or 1)
    if n < 2:
        return None
    pid = os.getpid()
    pool = _POOLS.get(pid)
    if pool is None:
        pool = _POOLS.setdefault(pid, ThreadPoolExecutor(n, thread_name_prefix="edgerecon-dd-read"))
    return pool


def _luma_reader(session: GrayFrames, cam: str) -> Callable[[int, int], Luma | None] | None:
    """Camera `cam`'s frames as `Luma` straight from its source, where the session is a `CaptureSession`
    whose source reads them so (an image folder): None otherwise, and the reader answers None for a
    timestamp the session lacks or a frame of the wrong size, so that `session.frame` raises its own
    error for those."""
    sources = getattr(session, "sources", None)
    camera = getattr(session, "camera", None)
    src = sources.get(cam) if isinstance(sources, dict) else None
    read = getattr(src, "read_luma", None)
    if read is None or camera is None:
        return None
    cal = camera(cam)
    size, timestamps = (cal.width, cal.height), frozenset(getattr(session, "timestamps", ()))

    def reader(ts: int, step: int) -> Luma | None:
        if ts not in timestamps:
            return None
        lum: Luma = read(ts, step)
        return lum if (lum.width, lum.height) == size else None

    return reader


def _window_timestamps(
    timestamps: Sequence[int], d: float, reference_ts: int | None, max_selected: int | None
) -> list[int]:
    """The window's timestamps as ints, once `select`'s arguments are checked (ValueError with the value)."""
    if not (math.isfinite(d) and 0.0 <= d <= 1.0):
        raise ValueError(f"{d=} but expected a difference threshold in [0, 1]")
    if max_selected is not None and max_selected < 1:
        raise ValueError(f"{max_selected=} but expected at least 1 (or None for no cap)")
    ts_list = [int(t) for t in timestamps]
    if any(b <= a for a, b in pairwise(ts_list)):
        raise ValueError(f"timestamps={ts_list[:8]}... but expected them strictly increasing")
    if reference_ts is not None and ts_list and ts_list[0] <= reference_ts:
        raise ValueError(f"{reference_ts=} but the window starts at {ts_list[0]}: it must come after")
    if reference_ts is None and not ts_list:
        raise ValueError("an empty window cannot open a session (no task to select first)")
    return ts_list


@dataclass
class _Window:
    """One `DifferenceDetector.select` in progress: the current reference (`ref`, set before the scan),
    what the window decided so far, and the detector's time and refine counters when it began."""

    detector: DifferenceDetector
    d: float
    max_selected: int | None
    ref: int = -1
    selected: list[int] = field(default_factory=list)
    scores: dict[int, float] = field(default_factory=dict)
    consumed: list[int] = field(default_factory=list)
    unreadable: dict[int, dict[str, Any]] = field(default_factory=dict)
    counters: tuple[float, float, int] = field(init=False)

    def __post_init__(self) -> None:
        det = self.detector
        self.counters = (det.decode_s, det.diff_s, det.refined)

    def take_reference(self, ts: int) -> None:
        """Task `ts` becomes the reference (its full frames pinned)."""
        self.detector.pin(ts)
        self.ref = ts

    def open_session(self, ts_list: list[int]) -> list[int]:
        """Select the session's first readable task (Sec. 4.1: 1 <= |I_DD|) as the reference; the tasks
        left to scan (none when `max_selected` is 1). SessionError when no task of the window reads."""
        while ts_list:
            first = ts_list.pop(0)
            self.consumed.append(first)
            try:
                self.take_reference(first)
            except SessionError as exc:
                self.unreadable[first] = _unreadable(exc, first)
                continue
            self.selected.append(first)
            return [] if self.max_selected == 1 else ts_list
        bad = self.unreadable[self.consumed[0]]
        raise SessionError(
            f"no task of the session's first window {self.consumed[0]}..{self.consumed[-1]} has readable "
            f"frames: {bad['reason']}",
            file=bad["file"],
            camera=bad["camera"],
            timestamp=self.consumed[0],
        )

    def scan(self, ts_list: list[int]) -> None:
        """Score each task against the current reference: one over d is selected and becomes the
        reference; the window ends at the task that fills `max_selected`."""
        for ts in ts_list:
            self.consumed.append(ts)
            try:
                take, self.scores[ts] = self.detector.exceeds(self.ref, ts, self.d)
            except SessionError as exc:
                # One unreadable frame is that task's failure: record it and go on with the window.
                self.unreadable[ts] = _unreadable(exc, ts)
                logger.warning("DD: task %d skipped, a frame does not read: %s", ts, exc)
                continue
            if take:
                self.selected.append(ts)
                self.take_reference(ts)
                if self.max_selected is not None and len(self.selected) >= self.max_selected:
                    break

    def selection(self) -> Selection:
        det, (decode0, diff0, refined0) = self.detector, self.counters
        return Selection(
            selected=self.selected,
            scores=self.scores,
            consumed=self.consumed,
            reference_ts=self.ref,
            threshold=self.d,
            decode_s=det.decode_s - decode0,
            diff_s=det.diff_s - diff0,
            refined=det.refined - refined0,
            unreadable=self.unreadable,
        )


def _unreadable(exc: SessionError, ts: int) -> dict[str, Any]:
    return {"camera": exc.camera, "file": exc.file, "timestamp": ts, "reason": exc.reason}


class _Lru:
    """A small LRU of per-task frame lists, bounded by a task count."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._d: OrderedDict[int, list[Any]] = OrderedDict()

    def get(self, ts: int) -> list[Any] | None:
        if ts in self._d:
            self._d.move_to_end(ts)
            return self._d[ts]
        return None

    def put(self, ts: int, frames: list[Any]) -> None:
        self._d[ts] = frames
        self._d.move_to_end(ts)
        while len(self._d) > self.size:
            self._d.popitem(last=False)
