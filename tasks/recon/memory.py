"""How much memory one reconstruction task needs, estimated before it is dispatched (issue 23, item 4).

A worker whose task outgrows its memory limit is paused at 80 % and terminated by its nanny at 95 %: the
session then stalls or loses the task to a bare ``KilledWorker``. The flow compares this estimate with the
worker's limit first and refuses a task that cannot fit, naming the numbers and the setting to raise.

The estimate is the worker's resident baseline (Python, numpy, OpenCV, open3d and pycolmap imported, the
session open) plus the task's frames at ratio r (every camera's frame, ``width * r`` by ``height * r``,
3 bytes a pixel) times a factor for the working set of the dense stage (stereo's cost volumes and depth
maps, the hull's voxel grid, the masks, the fused cloud).

Measured (``ru_maxrss`` of a fresh process that imported the libraries, ``cluster.work.warm``, then ran
``reconstruct_task`` once, ``fast`` preset, CPU, one thread; rendered scenes, 2026-12-24, see
``MEASURED``): the baseline is 280-300 MiB; the peak above it divided by the frames' bytes is the factor,
12.7-27.4 for stereo and hull alike (the small frames' fixed costs give the largest). Both are rounded up
(the baseline to 384 MiB, the factor to the largest measured times 1.5), so the estimate errs towards a
refusal only where a task would come close to the limit anyway. (The issue's fountain-P11 at r = 1, 11
frames of 3072x2048, 3.4 GB, is 16x its frames.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

MIB = 1024**2

# What the constants come from: "scene layout cameras x WxH r method" -> (peak resident MiB above the
# baseline, that peak / the frames' bytes). Baselines measured 279-293 MiB.
MEASURED: dict[str, tuple[float, float]] = {
    "walk arc 3 x 320x180 r=1 stereo": (13.6, 27.4),
    "walk arc 3 x 960x540 r=0.5 stereo": (20.4, 18.3),
    "walk arc 3 x 960x540 r=1 stereo": (56.5, 12.7),
    "pickup arc 3 x 960x540 r=1 stereo": (56.7, 12.7),
    "pickup arc 3 x 1920x1080 r=1 stereo": (273.2, 15.4),
    "walk surround 4 x 960x540 r=1 hull": (143.8, 24.2),
    "pickup surround 4 x 1920x1080 r=1 hull": (364.8, 15.4),
}

BASELINE_BYTES = 384 * MIB  # measured 280-300 MiB resident after the imports, rounded up
WORKING_SET_FACTOR = 42.0  # measured up to 27.4x the frames' bytes (MEASURED), times 1.5
BYTES_PER_PIXEL = 3


@dataclass(frozen=True)
class MemoryEstimate:
    """A task's estimated peak resident memory on a worker, and what it is made of."""

    bytes: int
    frames_bytes: int
    cameras: int
    width: int
    height: int
    r: float

    def describe(self) -> str:
        """``1.23 GiB (5 cameras of 960x540 frames at r = 1.00)``."""
        return (
            f"{self.bytes / 1024**3:.2f} GiB ({self.cameras} cameras of {self.width}x{self.height} frames "
            f"at r = {self.r:.2f})"
        )


def estimate_task_memory(session: Any, r: float) -> MemoryEstimate:
    """The estimated peak memory of one task of ``session`` (anything with ``cameras`` that have ``width``
    and ``height``: a ``CaptureSession`` or a live view) at ratio ``r``; ValueError for r outside (0, 1]."""
    if not (0.0 < r <= 1.0):
        raise ValueError(f"resizing ratio must be in (0, 1], got {r=}")
    cams = list(session.cameras)
    frames = sum(math.ceil(c.width * r) * math.ceil(c.height * r) * BYTES_PER_PIXEL for c in cams)
    largest = max(cams, key=lambda c: c.width * c.height) if cams else None
    return MemoryEstimate(
        bytes=int(BASELINE_BYTES + WORKING_SET_FACTOR * frames),
        frames_bytes=int(frames),
        cameras=len(cams),
        width=int(largest.width) if largest else 0,
        height=int(largest.height) if largest else 0,
        r=float(r),
    )
