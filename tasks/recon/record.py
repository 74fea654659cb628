"""What a reconstructed task leaves on disk and where: `TaskRecord` (its `record.json`), the ratio grid that
names a task's folder (`quantise_ratio`, `task_dir`), and `read_record`. `tasks.recon.reconstruct` writes them
and re-exports this module's names; readers (`holdout`, `resume`, the flows) need only this.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

RECORD = "record.json"


@dataclass
class TaskRecord:
    """What one reconstruction attempt produced. `stages` holds seconds per stage (`read_s`, `sparse_s`,
    `dense_s`, `fuse_s`, `write_s`, `total_s`, ...); `details` holds the depth range, pairs and the like."""

    timestamp: int
    r: float
    status: str  # "ok" | "failed"
    reason: str | None
    backend: str
    stages: dict[str, float]
    points: int
    sparse_points: int
    cloud: str | None
    reused: bool
    worker: str | None = None
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TaskRecord:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


RATIO_STEP = 0.01  # ratios are reconstructed on this grid: the on-disk identity of a task is r<r:.2f>


def quantise_ratio(r: float) -> float:
    """The ratio actually reconstructed for a requested r: rounded to RATIO_STEP (at least one step).
    Without it, r = 0.3529 would reuse the outputs (and the cached background) of r = 0.35 although its
    images are a pixel larger."""
    if not (0.0 < r <= 1.0):
        raise ValueError(f"resizing ratio must be in (0, 1], got {r=}")
    return max(RATIO_STEP, round(round(float(r) / RATIO_STEP) * RATIO_STEP, 10))


def task_dir(out_dir: Path, timestamp: int, r: float) -> Path:
    """Where the outputs of (timestamp, r) live."""
    return Path(out_dir) / "tasks" / f"{int(timestamp):06d}" / f"r{quantise_ratio(r):.2f}"


def read_record(directory: Path) -> TaskRecord | None:
    """The record in a task directory, or None when there is none yet (a lookup, not a failure)."""
    p = Path(directory) / RECORD
    if not p.is_file():
        return None
    try:
        return TaskRecord.from_dict(json.loads(p.read_text()))
    except (OSError, ValueError, TypeError) as exc:
        logger.warning("unreadable record %s (%s): recomputing", p, exc)
        return None
