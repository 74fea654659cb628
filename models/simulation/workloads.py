"""Workloads the replay runs on: plain data in, no I/O (the CLI reads files and hands dicts in).

A workload answers, for a window of tasks [start, start + X): which tasks the DD selects at threshold d
(`select`), the window's mean quality when the selected tasks run at ratio r (`quality`), and a factor on
the server models' C_k for the time those tasks really take (`time_factor`).

TestbedWorkload: the paper's testbed curves are the truth (a profile: `TestbedWorkload.from_profile`), plus
documented noise (`TestbedNoise`: drift, quality, time), drawn from the seed:
- Content drift like the paper's Walk (Fig. 7): the person alternates "walking" and "sitting" phases
  (150-400 tasks each, smoothed over 40 tasks). Slow motion filters more tasks and skipping hurts less:
  S_true(d, i) = w1 exp(-w2 kS(i) d) + w3 and A_true(d, i) = min(1, j1 exp(-j2 kA(i) d) + j3) with
  kS = 1 + drift (sitting) .. 1 - drift (walking), kA = 1 - drift .. 1 + drift.
- Task i is selected iff u_i < S_true(d, i), u_i ~ U(0, 1) (the first task of the session always).
- Task quality q_i = clip(A_true(d, i) F(r) + eta_i, 0, 1), eta an AR(1) process (phi = 0.98, stationary
  std `quality`) standing for the 0.04-0.10 error of Eq. 1 the paper reports between windows.
- Batch times: C_k(x_k, r) of the servers times (1 + mean zeta_i over the window's selected tasks),
  zeta_i ~ N(0, time).

TraceWorkload: a recorded `edgerecon-trace/1` (docs/trace-format.md). Ratios snap to the nearest recorded
one; a skipped task scores the staleness F-score of the last reconstructed task (0 beyond the reach); the
time factor is the selected tasks' mean recorded time at r over the all-task mean at r.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..curves import ServerModel, Weights, quality_vs_ratio
from ..testbed import profile_from

__all__ = ["DDState", "TestbedNoise", "TestbedWorkload", "TraceWorkload", "profile_from", "ratio_key"]


@dataclass(frozen=True)
class DDState:
    """The last reconstructed task (the DD compares against it) and the ratio it ran at."""

    last: int | None = None
    last_r: float = 1.0


@dataclass(frozen=True)
class TestbedNoise:
    """The documented noise of a TestbedWorkload (module docstring): content drift of up to `drift` on
    S and A, an AR(1) quality error of stationary std `quality`, a batch-time error of std `time`."""

    __test__ = False  # not a pytest class
    drift: float = 0.25
    quality: float = 0.03
    time: float = 0.08


@dataclass
class TestbedWorkload:
    """The paper's testbed (testbed_profile.toml values) with a Walk-like content process; seeded."""

    __test__ = False  # not a pytest class
    w: Weights
    j: Weights
    f: Weights
    servers: tuple[ServerModel, ...]
    b: float = 5.0
    n_tasks: int = 2000
    seed: int = 0
    noise: TestbedNoise = TestbedNoise()
    kS: np.ndarray = field(init=False, repr=False)
    kA: np.ndarray = field(init=False, repr=False)
    u: np.ndarray = field(init=False, repr=False)
    eta: np.ndarray = field(init=False, repr=False)
    zeta: np.ndarray = field(init=False, repr=False)

    @classmethod
    def from_profile(cls, pf: Mapping[str, Any], **fields: Any) -> TestbedWorkload:
        """The workload on profile `pf` (testbed.profile_from's dict): its curves w, j, f, servers and DD
        speed b; `fields` give the others (n_tasks, seed, noise) or another b."""
        return cls(pf["w"], pf["j"], pf["f"], pf["servers"], **{"b": pf["b"], **fields})

    def __post_init__(self) -> None:
        if self.n_tasks < 1 or self.b <= 0:
            raise ValueError(f"{self.n_tasks=}, {self.b=} but expected >= 1 tasks and b > 0")
        rng = np.random.default_rng(self.seed)
        n = self.n_tasks
        slow = np.zeros(n)
        i, phase = 0, int(rng.integers(2))
        while i < n:
            length = int(rng.integers(150, 401))
            slow[i : i + length] = phase
            i, phase = i + length, 1 - phase
        slow = np.convolve(np.pad(slow, 20, mode="edge"), np.ones(41) / 41, mode="valid")[:n]
        m = 2 * slow - 1  # +1 sitting, -1 walking
        self.kS = 1 + self.noise.drift * m
        self.kA = 1 - self.noise.drift * m
        self.u = rng.random(n)
        self.u[0] = -1.0  # the first task is always selected
        phi = 0.98
        e = rng.normal(0, self.noise.quality * math.sqrt(1 - phi**2), n)
        self.eta = np.empty(n)
        self.eta[0] = rng.normal(0, self.noise.quality)
        for k in range(1, n):
            self.eta[k] = phi * self.eta[k - 1] + e[k]
        self.zeta = rng.normal(0, self.noise.time, n)

    @property
    def f1(self) -> float:
        return float(quality_vs_ratio(1.0, self.f))

    def s_true(self, d: float, idx: np.ndarray) -> np.ndarray:
        w1, w2, w3 = self.w
        return np.clip(w1 * np.exp(-w2 * self.kS[idx] * d) + w3, 0, 1)

    def a_true(self, d: float, idx: np.ndarray) -> np.ndarray:
        j1, j2, j3 = self.j
        return np.minimum(1.0, j1 * np.exp(-j2 * self.kA[idx] * d) + j3)

    def select(
        self, start: int, X: int, d: float, cap: int | None, state: DDState
    ) -> tuple[int, list[int], DDState]:
        """(tasks covered, selected task indices, DD state after); the window closes at `cap` selections."""
        idx = np.arange(start, min(start + X, self.n_tasks))
        hit = self.u[idx] < self.s_true(d, idx) if d > 0 else np.ones(len(idx), bool)
        sel = idx[hit]
        covered = len(idx)
        if cap is not None and len(sel) > cap:
            sel = sel[:cap]
            covered = int(sel[-1] - start + 1)
        new = state if len(sel) == 0 else DDState(int(sel[-1]), state.last_r)
        return covered, [int(i) for i in sel], new

    def quality(
        self, start: int, covered: int, selected: list[int], d: float, r: float, state: DDState
    ) -> float:
        """Mean quality of window [start, start+covered) with d and r (d = 0: every task executed)."""
        idx = np.arange(start, start + covered)
        a = self.a_true(d, idx) if d > 0 else np.ones(len(idx))
        return float(np.mean(np.clip(a * quality_vs_ratio(r, self.f) + self.eta[idx], 0, 1)))

    def time_factor(self, selected: list[int], r: float) -> float:
        return 1.0 + float(np.mean(self.zeta[selected])) if selected else 1.0


def ratio_key(r: float) -> str:
    """The key a ratio has in a trace's `by_ratio` and `staleness` (docs/trace-format.md: "%g", 1.0 -> "1").

    Part of the format's data, like its field names; `tasks.measure.trace_format` writes the same keys."""
    return f"{float(r):g}"


@dataclass
class TraceWorkload:
    """A recorded trace (dict per docs/trace-format.md) replayed on the given server models."""

    trace: dict[str, Any]
    servers: tuple[ServerModel, ...]
    b: float = 5.0

    def __post_init__(self) -> None:
        t = self.trace
        self.ratios = sorted(float(r) for r in t["ratios"])
        self._key = {r: ratio_key(r) for r in self.ratios}
        self.n_tasks = len(t["tasks"])
        self.reach = int(t["dd"]["reach"])
        self.scores = t["dd"]["scores"]
        keys = [self._key[r] for r in self.ratios]
        self._time = np.array([[float(task["by_ratio"][k]["time_s"]) for k in keys] for task in t["tasks"]])
        self._fs = np.array([[float(task["by_ratio"][k]["fscore"]) for k in keys] for task in t["tasks"]])
        self._mean_time = self._time.mean(axis=0)

    @property
    def f1(self) -> float:
        return float(self._fs[:, -1].mean())

    def quality_curve(self) -> tuple[list[float], list[float]]:
        """Mean F-score per recorded ratio over all tasks (failed ones count 0): the data of the paper's
        Fig. 8, to which F(r) is fitted once per scene."""
        return list(self.ratios), [float(v) for v in self._fs.mean(axis=0)]

    def snap(self, r: float) -> float:
        return min(self.ratios, key=lambda q: abs(q - r))

    def _ri(self, r: float) -> int:
        return self.ratios.index(self.snap(r))

    def _score(self, last: int, j: int) -> float:
        k = j - last - 1
        row = self.scores[last]
        return math.inf if k >= len(row) or k >= self.reach else float(row[k])

    def select(
        self, start: int, X: int, d: float, cap: int | None, state: DDState
    ) -> tuple[int, list[int], DDState]:
        sel: list[int] = []
        last = state.last
        end = min(start + X, self.n_tasks)
        covered = end - start
        for j in range(start, end):
            if last is None or d <= 0 or self._score(last, j) > d:
                sel.append(j)
                last = j
                if cap is not None and len(sel) >= cap:
                    covered = j - start + 1
                    break
        return covered, sel, (state if not sel else DDState(sel[-1], state.last_r))

    def _stale(self, i: int, ri: float, j: int) -> float:
        task = self.trace["tasks"][i]
        k = j - i - 1
        if k >= self.reach:
            return 0.0
        st = task.get("staleness", {})
        key = self._key[self.snap(ri)]
        if key in st and k < len(st[key]):
            return float(st[key][k])
        one = st.get(self._key[self.ratios[-1]], [])
        if k >= len(one):
            return 0.0
        f1 = self._fs[i, -1]
        return float(one[k]) * (self._fs[i, self._ri(ri)] / f1 if f1 > 0 else 0.0)

    def task_qualities(
        self, start: int, covered: int, selected: list[int], r: float, state: DDState
    ) -> list[float]:
        """The delivered quality of each task of window [start, start+covered): a selected task's F-score
        at r, a skipped task's staleness F-score against the last reconstructed one (0 before any)."""
        chosen = set(selected)
        ri = self._ri(r)
        last, last_r = state.last, state.last_r
        out: list[float] = []
        for j in range(start, start + covered):
            if j in chosen:
                out.append(float(self._fs[j, ri]))
                last, last_r = j, r
            else:
                out.append(0.0 if last is None else self._stale(last, last_r, j))
        return out

    def quality(
        self, start: int, covered: int, selected: list[int], d: float, r: float, state: DDState
    ) -> float:
        q = self.task_qualities(start, covered, selected, r, state)
        return sum(q) / covered if covered else 0.0

    def time_factor(self, selected: list[int], r: float) -> float:
        if not selected:
            return 1.0
        ri = self._ri(r)
        return float(self._time[selected, ri].mean() / self._mean_time[ri])
