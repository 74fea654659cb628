"""Window policies (Section 5.3) and the pipeline step of Fig. 6.

Both policies limit the DD to |I_DD| <= sum_k x_k^MAX (it closes the window when that many tasks are
selected). With pipelining, the DD of window t runs while the servers execute epoch t-1, so a step lasts
max(alpha^{t-1}, beta^t) and the faster side idles |beta^t - alpha^{t-1}|.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class FixedWindow:
    """|I^t| <= |I|^m (Section 5.3.2): every window covers `size` tasks (fewer at the end)."""

    size: int = 50

    def __post_init__(self) -> None:
        if self.size < 1:
            raise ValueError(f"{self.size=} but expected >= 1")

    def next_window(self, prev_alpha_s: float | None, b: float, remaining: int) -> int:
        """Tasks the DD should cover next; `prev_alpha_s` and `b` do not matter here."""
        return max(0, min(self.size, remaining))


@dataclass(frozen=True)
class ArbitraryWindow:
    """X^{t+1} = alpha^t b with beta^t >= beta^MIN (Section 5.3.1); `initial` before any alpha is known."""

    beta_min_s: float = 4.0
    initial: int = 50

    def __post_init__(self) -> None:
        if self.beta_min_s <= 0 or self.initial < 1:
            raise ValueError(f"{self.beta_min_s=}, {self.initial=} but expected > 0 and >= 1")

    def next_window(self, prev_alpha_s: float | None, b: float, remaining: int) -> int:
        if b <= 0:
            raise ValueError(f"DD speed {b=} but expected > 0 tasks/s")
        if prev_alpha_s is None:
            x = self.initial
        else:
            x = math.floor(max(prev_alpha_s, self.beta_min_s) * b + 1e-9)
        return max(0, min(max(x, 1), remaining))


def pipeline_step(alpha_prev_s: float, beta_s: float) -> tuple[float, float, float]:
    """One step of Fig. 6: (duration, server idle, DD idle) when epoch t-1 runs beside the DD of t."""
    dur = max(alpha_prev_s, beta_s)
    return dur, dur - alpha_prev_s, dur - beta_s


def policy_for(strategy: str, window_max: int, beta_min_s: float, seq_window: int):
    """The window policy a controller strategy uses."""
    if strategy == "arbitrary":
        return ArbitraryWindow(beta_min_s=beta_min_s, initial=window_max)
    if strategy == "fixed":
        return FixedWindow(window_max)
    if strategy == "sequential":
        return FixedWindow(seq_window)
    raise ValueError(f"{strategy=} has no window policy")
