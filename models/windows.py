"""Window policies (Section 5.3) and the pipeline step of Fig. 6.

Both policies limit the DD to |I_DD| <= sum_k x_k^MAX (it closes the window when that many tasks are
selected). With pipelining, the DD of window t runs while the servers execute epoch t-1, so a step lasts
max(alpha^{t-1}, beta^t) and the faster side idles |beta^t - alpha^{t-1}|.

Live capture (issue 12): frames arrive at a rate lambda (tasks/s) while the box works, so the DD of the
next window can cover no more than the backlog B of arrived, not yet covered tasks plus what arrives
while it runs: X^{t+1} = min(alpha^t b, B + alpha^t lambda), the paper's X^{t+1} = alpha^t b (Sec. 4.1)
with the arrival rate as a further bound. `live_window` adds a bounded backlog on top.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass


class WindowPolicy(ABC):
    """A window policy (Section 5.3): how many tasks the DD covers next. `next_window` is the one entry
    point; each policy gives its rule (`_size`), capped here by the tasks that remain."""

    def next_window(
        self,
        prev_alpha_s: float | None,
        b: float,
        remaining: int,
        *,
        arrival_rate: float | None = None,
        backlog: int = 0,
    ) -> int:
        """Tasks the DD should cover next, given the last epoch's time `prev_alpha_s` (None before any),
        the DD speed `b` (tasks/s), the tasks that remain and, live, the arrival rate (tasks/s) and the
        backlog of arrived tasks the DD has not covered."""
        return max(0, min(self._size(prev_alpha_s, b, arrival_rate, backlog), remaining))

    @abstractmethod
    def _size(
        self, prev_alpha_s: float | None, b: float, arrival_rate: float | None, backlog: int
    ) -> int: ...


@dataclass(frozen=True)
class FixedWindow(WindowPolicy):
    """|I^t| <= |I|^m (Section 5.3.2): every window covers `size` tasks (fewer at the end)."""

    size: int = 50

    def __post_init__(self) -> None:
        if self.size < 1:
            raise ValueError(f"{self.size=} but expected >= 1")

    def _size(self, prev_alpha_s: float | None, b: float, arrival_rate: float | None, backlog: int) -> int:
        """`size`; `prev_alpha_s`, `b` and the arrivals do not matter here (live, the DD waits until `size`
        tasks have arrived)."""
        return self.size


@dataclass(frozen=True)
class ArbitraryWindow(WindowPolicy):
    """X^{t+1} = alpha^t b with beta^t >= beta^MIN (Section 5.3.1); `initial` before any alpha is known."""

    beta_min_s: float = 4.0
    initial: int = 50

    def __post_init__(self) -> None:
        if self.beta_min_s <= 0 or self.initial < 1:
            raise ValueError(f"{self.beta_min_s=}, {self.initial=} but expected > 0 and >= 1")

    def _size(self, prev_alpha_s: float | None, b: float, arrival_rate: float | None, backlog: int) -> int:
        """X^{t+1} = alpha^t b (Sec. 4.1) with beta >= beta^MIN (Sec. 5.3.1), `initial` before any alpha.
        Live (`arrival_rate` lambda in tasks/s given), also X^{t+1} <= B + floor(max(alpha^t, beta^MIN)
        lambda) with B = `backlog`, the arrived tasks the DD has not covered: it cannot select frames that
        have not arrived. Always >= 1 (the DD waits for the next task)."""
        if b <= 0:
            raise ValueError(f"DD speed {b=} but expected > 0 tasks/s")
        if prev_alpha_s is None:
            x = self.initial
        else:
            x = math.floor(max(prev_alpha_s, self.beta_min_s) * b + 1e-9)
        if arrival_rate is not None:
            x = min(x, _arrival_bound(prev_alpha_s, self.beta_min_s, arrival_rate, backlog))
        return max(x, 1)


def _arrival_bound(prev_alpha_s: float | None, beta_min_s: float, rate: float, backlog: int) -> int:
    if rate < 0 or backlog < 0:
        raise ValueError(f"arrival rate {rate=} and {backlog=} but expected >= 0")
    alpha = beta_min_s if prev_alpha_s is None else max(prev_alpha_s, beta_min_s)
    return backlog + math.floor(alpha * rate + 1e-9)


@dataclass(frozen=True)
class LiveWindow:
    """The next window of a live session and whether the box keeps up with the cameras.

    `size`: X^{t+1}; `bound`: what limited it ("dd": alpha b, "arrivals": B + alpha lambda, "initial",
    "remaining"); `backlog_after`: arrived tasks the DD will not have covered when the window closes
    (B + alpha lambda - X, >= 0); `falling_behind`: B + alpha lambda, the tasks that wait for the box
    during the next epoch, exceed `backlog_limit`; `max_alpha_s`: the longest epoch that keeps them within
    the limit, (limit - B) / lambda (<= 0: the backlog is over the limit already; without arrivals
    +inf, or -inf for a backlog over the limit).
    The controller meets `max_alpha_s` by trading quality (higher d, lower r) within A's budget."""

    size: int
    bound: str
    backlog_after: float
    falling_behind: bool
    max_alpha_s: float
    waiting: float = 0.0  # B + alpha lambda: the tasks that wait for the box during the next epoch
    backlog_limit: int = 0


@dataclass(frozen=True)
class Arrivals:
    """What a live session tells the controller's plan (`Controller.plan(epoch, arrivals)`): the arrival
    rate lambda (tasks/s; None before two tasks arrived), the backlog B (arrived tasks no DD window has
    covered yet) and its limit (a configuration value: `session_flow(backlog_limit=...)`)."""

    rate: float | None
    backlog: int
    backlog_limit: int

    def __post_init__(self) -> None:
        if self.backlog < 0 or self.backlog_limit < 1 or (self.rate is not None and self.rate < 0):
            raise ValueError(
                f"{self.rate=}, {self.backlog=}, {self.backlog_limit=}: expected rate >= 0, "
                "backlog >= 0, limit >= 1"
            )


def live_window(
    backlog: int,
    arrival_rate: float,
    b: float,
    backlog_limit: int,
    *,
    prev_alpha_s: float | None,
    beta_min_s: float = 4.0,
    initial: int = 50,
    remaining: int | None = None,
) -> LiveWindow:
    """The arbitrary window (Sec. 5.3.1) of a live session with a bounded backlog: X^{t+1} =
    min(alpha^t b, B + alpha^t lambda) with alpha^t >= beta^MIN (`initial` in place of alpha^t b before
    any alpha is known), B = `backlog` (arrived tasks not covered by the DD), lambda = `arrival_rate`
    (tasks/s), b the DD speed (tasks/s). See `LiveWindow` for what comes back."""
    if backlog_limit < 1:
        raise ValueError(f"{backlog_limit=} but expected >= 1 task")
    policy = ArbitraryWindow(beta_min_s=beta_min_s, initial=initial)
    left = remaining if remaining is not None else 10**12
    size = policy.next_window(prev_alpha_s, b, left, arrival_rate=arrival_rate, backlog=backlog)
    alpha = beta_min_s if prev_alpha_s is None else max(prev_alpha_s, beta_min_s)
    dd = initial if prev_alpha_s is None else math.floor(alpha * b + 1e-9)
    arrivals = _arrival_bound(prev_alpha_s, beta_min_s, arrival_rate, backlog)
    if size >= left:
        bound = "remaining"
    elif arrivals < dd:
        bound = "arrivals"
    else:
        bound = "initial" if prev_alpha_s is None else "dd"
    waiting = backlog + alpha * arrival_rate
    if arrival_rate > 0:
        max_alpha = (backlog_limit - backlog) / arrival_rate
    else:  # nothing arrives: any epoch keeps a backlog within the limit, none brings one over it back
        max_alpha = math.inf if backlog <= backlog_limit else -math.inf
    return LiveWindow(
        size=size,
        bound=bound,
        backlog_after=max(0.0, waiting - size),
        falling_behind=waiting > backlog_limit,
        max_alpha_s=max_alpha,
        waiting=waiting,
        backlog_limit=backlog_limit,
    )


def arrival_rate(arrivals_s: Sequence[float], *, last: int = 25) -> float | None:
    """Tasks per second from the arrival times of the latest tasks (their last frames, in any order):
    (n - 1) / (newest - oldest) over the `last` newest; None with fewer than two or no time between."""
    if last < 2:
        raise ValueError(f"{last=} but expected >= 2 arrivals")
    recent = sorted(arrivals_s)[-last:]
    if len(recent) < 2 or recent[-1] <= recent[0]:
        return None
    return (len(recent) - 1) / (recent[-1] - recent[0])


def pipeline_step(alpha_prev_s: float, beta_s: float) -> tuple[float, float, float]:
    """One step of Fig. 6: (duration, server idle, DD idle) when epoch t-1 runs beside the DD of t."""
    dur = max(alpha_prev_s, beta_s)
    return dur, dur - alpha_prev_s, dur - beta_s


def policy_for(strategy: str, window_max: int, beta_min_s: float, seq_window: int) -> WindowPolicy:
    """The window policy a controller strategy uses."""
    if strategy == "arbitrary":
        return ArbitraryWindow(beta_min_s=beta_min_s, initial=window_max)
    if strategy == "fixed":
        return FixedWindow(window_max)
    if strategy == "sequential":
        return FixedWindow(seq_window)
    raise ValueError(f"{strategy=} has no window policy")
