"""The scores of one window of tasks, whatever scored them (an F-score against references,
`quality.WindowQuality`, or a held-out view, `recon.holdout.WindowProxy`): the per-task scores, which
task's cloud scored each one and their mean, the observed quality a-hat^t of the epoch (Sec. 5.4)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Generic, TypeVar

Detail = TypeVar("Detail")


@dataclass
class WindowScores(Generic[Detail]):
    """Per-task scores of one window, their sources and their mean, with each task's detail."""

    scores: dict[int, float]
    source: dict[int, int | None]  # timestamp whose cloud scored each task (None: no cloud, score 0)
    mean: float
    details: dict[int, Detail | None] = field(default_factory=dict)
