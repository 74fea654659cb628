"""Virtual queue of Eq. 3: expected quality in advance, corrected with the observed one (Section 5.4)."""

from __future__ import annotations

import pytest
from edgerecon.models.queue import VirtualQueue


def test_queue_grows_on_deficit_and_is_never_negative():
    q = VirtualQueue(A=0.85)
    q.push(1, 50, expected=0.80)
    assert q.value() == pytest.approx(2.5)  # (0.85 - 0.80) * 50
    q.push(2, 40, expected=0.95)
    assert q.value() == 0.0  # [2.5 - 0.1 * 40]^+
    assert q.value(before=2) == pytest.approx(2.5)


def test_correction_with_observed_quality_refolds_the_queue():
    q = VirtualQueue(A=0.85)
    q.push(1, 50, expected=0.80)
    q.push(2, 50, expected=0.86)
    assert q.value() == pytest.approx(2.0)
    q.correct(1, observed=0.90, window=60)  # better than expected: the deficit vanishes
    assert q.value(before=2) == 0.0
    assert q.value() == 0.0
    assert q.long_term_quality() == pytest.approx((0.90 * 60 + 0.86 * 50) / 110)
    with pytest.raises(KeyError):
        q.correct(5, 0.9)
