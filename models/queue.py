"""The virtual quality queue (Eq. 3, Section 5.4).

Q^t = [Q^{t-1} - (a^{t-1} - A) |I^{t-1}|]^+

Because of pipelining (Fig. 6) the quality of epoch t-1 is not known when epoch t+1 is planned, so an
epoch enters the queue with its *expected* quality (Eq. 1) and is corrected with the *observed* quality
once its F-scores are in. The queue is re-folded from the first epoch on every read, so a late correction
propagates through the [.]^+ exactly as if it had been known in time.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class _Entry:
    window: int
    expected: float
    observed: float | None = None

    @property
    def quality(self) -> float:
        return self.expected if self.observed is None else self.observed


@dataclass
class VirtualQueue:
    """Q per Eq. 3 for the long-term constraint C4 with requirement A."""

    A: float
    entries: dict[int, _Entry] = field(default_factory=dict)

    def push(self, epoch: int, window: int, expected: float) -> None:
        """Enter epoch `epoch` (covering `window` tasks) with its expected quality."""
        if window < 0:
            raise ValueError(f"{window=} but expected >= 0")
        if self.entries and epoch != max(self.entries) + 1 and epoch not in self.entries:
            raise ValueError(f"{epoch=} but the queue holds epochs up to {max(self.entries)}")
        old = self.entries.get(epoch)
        self.entries[epoch] = _Entry(window, float(expected), None if old is None else old.observed)

    def correct(self, epoch: int, observed: float, window: int | None = None) -> None:
        """Replace epoch's expected quality (and window, when given) by the observed one."""
        if epoch not in self.entries:
            raise KeyError(f"epoch {epoch} was never pushed; pushed: {sorted(self.entries)}")
        e = self.entries[epoch]
        e.observed = float(observed)
        if window is not None:
            e.window = int(window)

    def value(self, before: int | None = None) -> float:
        """Q at the beginning of epoch `before` (after every pushed epoch when None)."""
        q = 0.0
        for t in sorted(self.entries):
            if before is not None and t >= before:
                break
            e = self.entries[t]
            q = max(q - (e.quality - self.A) * e.window, 0.0)
        return q

    def long_term_quality(self) -> float:
        """Window-weighted mean quality so far (observed where known): the paper's A-hat."""
        tot = sum(e.window for e in self.entries.values())
        if tot == 0:
            return float("nan")
        return sum(e.quality * e.window for e in self.entries.values()) / tot
