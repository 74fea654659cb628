"""The types the replay and the oracle share: the workload interface and the result of one replayed
strategy (a base module, so `oracle` needs nothing of `replay` and `replay` imports `oracle` plainly)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from ..curves import ServerModel
from .workloads import DDState


class Workload(Protocol):
    n_tasks: int
    b: float
    servers: tuple[ServerModel, ...]

    @property
    def f1(self) -> float: ...
    def select(
        self, start: int, X: int, d: float, cap: int | None, state: DDState
    ) -> tuple[int, list[int], DDState]: ...
    def quality(
        self, start: int, covered: int, selected: list[int], d: float, r: float, state: DDState
    ) -> float: ...
    def time_factor(self, selected: list[int], r: float) -> float: ...


@dataclass(frozen=True)
class ReplayResult:
    strategy: str
    A: float
    V: float
    n_tasks: int
    total_time_s: float
    profiling_s: float
    executed_tasks: int
    mean_r: float
    long_term_quality: float
    abs_quality_gap: float
    idle_server_s: float
    idle_dd_s: float
    epochs: int
    convergence: list[tuple[float, float]] = field(default_factory=list)  # (sim time, A-hat so far)
    prediction_error: list[float] = field(default_factory=list)  # |a_expected - a_observed| per epoch
    records: list[dict[str, Any]] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)  # P3 solve times
