"""Window policies of Section 5.3 and the idle time of the pipeline step (Fig. 6)."""

from __future__ import annotations

import pytest
from edgerecon.models.windows import ArbitraryWindow, FixedWindow, pipeline_step


def test_fixed_window_is_capped_by_size_and_remaining_tasks():
    p = FixedWindow(50)
    assert p.next_window(123.0, 5.0, 1000) == 50
    assert p.next_window(None, 5.0, 17) == 17


def test_arbitrary_window_follows_alpha_times_b_with_beta_min():
    p = ArbitraryWindow(beta_min_s=4.0, initial=30)
    assert p.next_window(None, 5.0, 1000) == 30
    assert p.next_window(20.0, 5.0, 1000) == 100  # X = alpha b
    assert p.next_window(1.0, 5.0, 1000) == 20  # beta >= beta_min
    assert p.next_window(20.0, 5.0, 60) == 60
    with pytest.raises(ValueError, match="b="):
        p.next_window(20.0, 0.0, 10)


def test_pipeline_step_reports_idle_of_the_faster_side():
    assert pipeline_step(10.0, 4.0) == (10.0, 0.0, 6.0)  # DD waits 6 s
    assert pipeline_step(3.0, 8.0) == (8.0, 5.0, 0.0)  # servers wait 5 s
