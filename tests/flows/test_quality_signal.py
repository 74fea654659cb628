"""Which quality the controller observes and on what scale (``flows.quality_signal``)."""

from __future__ import annotations

import pytest
from edgerecon.flows.quality_signal import observed_target, proxy_scale, resolve_signal


def test_auto_observes_references_when_there_are_some_else_audits():
    assert resolve_signal("auto", True) == "reference"
    assert resolve_signal("auto", False) == "audit"
    with pytest.raises(ValueError, match="no reference clouds"):
        resolve_signal("reference", False)


def test_a_on_the_held_out_score_is_a_share_of_the_first_task_at_r1():
    """On references A is read as it is; on the held-out-view proxy, as a share of the profile's score at
    its largest ratio; without a profile (or one that scored 0 there) A stays absolute."""
    prof = {"ratios": [0.2, 1.0, 0.5], "fscores": [0.1, 0.25, 0.2]}
    assert observed_target(0.9, "reference", prof) == (0.9, None)
    a, scale = observed_target(0.9, "proxy", prof)
    assert scale == 0.25 and a == pytest.approx(0.225)
    assert observed_target(0.9, "proxy", None) == (0.9, None)
    assert proxy_scale({"ratios": [1.0, 0.5], "fscores": [0.0, 0.3]}) is None
    assert proxy_scale({"ratios": [1.0], "fscores": []}) is None
