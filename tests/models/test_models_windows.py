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


def test_arbitrary_window_is_bounded_by_arrivals_when_live():
    p = ArbitraryWindow(beta_min_s=4.0, initial=30)
    # 20 s epoch, DD at 5 tasks/s could cover 100, but only 2 tasks/s arrive: 10 waiting + 40
    assert p.next_window(20.0, 5.0, 1000, arrival_rate=2.0, backlog=10) == 50
    assert p.next_window(20.0, 5.0, 1000, arrival_rate=50.0, backlog=10) == 100  # the DD bounds it
    assert p.next_window(None, 5.0, 1000, arrival_rate=2.0) == 8  # beta_min 4 s of arrivals < initial
    assert p.next_window(1.0, 5.0, 1000, arrival_rate=0.0) == 1  # nothing arrives: wait for one task
    assert p.next_window(20.0, 5.0, 1000, arrival_rate=None) == p.next_window(20.0, 5.0, 1000)
    with pytest.raises(ValueError, match="rate=-1"):
        p.next_window(20.0, 5.0, 1000, arrival_rate=-1.0)


def test_live_window_reports_falling_behind_and_the_longest_epoch_that_keeps_up():
    from edgerecon.models.windows import live_window

    ok = live_window(0, 2.0, 5.0, 100, prev_alpha_s=20.0)
    assert (ok.size, ok.bound, ok.backlog_after, ok.falling_behind) == (40, "arrivals", 0.0, False)
    assert ok.max_alpha_s == 50.0  # 100 tasks at 2 tasks/s
    # the DD (1 task/s) is slower than the cameras (3 tasks/s): the backlog grows past the limit
    slow = live_window(30, 3.0, 1.0, 50, prev_alpha_s=10.0)
    assert (slow.size, slow.bound, slow.backlog_after, slow.falling_behind) == (10, "dd", 50.0, True)
    assert slow.max_alpha_s == pytest.approx(20 / 3)
    over = live_window(80, 3.0, 10.0, 50, prev_alpha_s=10.0)
    assert over.falling_behind and over.max_alpha_s < 0  # over the limit already: shed or speed up now
    assert live_window(0, 2.0, 5.0, 100, prev_alpha_s=20.0, remaining=7).bound == "remaining"
    assert live_window(0, 0.0, 5.0, 100, prev_alpha_s=None).max_alpha_s == float("inf")
    with pytest.raises(ValueError, match="backlog_limit=0"):
        live_window(0, 2.0, 5.0, 0, prev_alpha_s=None)


def test_arrival_rate_from_the_latest_arrivals():
    from edgerecon.models.windows import arrival_rate

    assert arrival_rate([0.0, 0.5, 1.0, 1.5]) == 2.0
    assert arrival_rate([9.0, 0.0, 10.0, 10.5, 11.0], last=3) == 2.0  # only the newest three count
    assert arrival_rate([3.0]) is None and arrival_rate([2.0, 2.0]) is None
