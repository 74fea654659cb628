"""Machine profiles: the O(r) and P(x) fits, and a tiny real profiling run read back as TOML."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from edgerecon.tasks.measure.profile import choose_x, fit_quadratic
from numpy.testing import assert_allclose


def test_fit_quadratic_recovers_the_paper_server_curve():
    h = (6.186904829165969, 4.124880732440143, 0.1140477326972007)  # paper server-1 O(r)
    r = np.linspace(0.2, 1.0, 6)
    assert_allclose(fit_quadratic(r, h[0] * r**2 + h[1] * r + h[2]), h, rtol=1e-6)


def test_fit_quadratic_needs_three_points():
    with pytest.raises(ValueError, match="at least 3"):
        fit_quadratic([0.2, 0.4], [1.0, 2.0])


def test_choose_x_picks_best_throughput_and_largest_useful_count():
    xs = [1, 2, 3, 4]
    totals = [10.0, 12.0, 20.0, 44.0]  # per task: 10, 6, 6.7, 11
    assert choose_x(xs, totals) == (2, 3)


def test_tiny_profile_run_writes_a_profile_the_inventory_reads(tmp_path: Path):
    from edgerecon.cluster.inventory import load_profile
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.measure.profile import profile_machine
    from edgerecon.tasks.recon.reconstruct import RECON_PRESETS
    from edgerecon.tasks.render.session import render_session

    session = CaptureSession.open(
        render_session("walk", tmp_path / "walk", cameras=5, timestamps=3, width=320, height=180)
    )
    out = tmp_path / "profile.toml"
    prof = profile_machine(
        session,
        out,
        ratios=(0.5, 0.75, 1.0),
        xs=(1, 2, 3),
        ref_ratio=0.5,
        name="here",
        config=replace(RECON_PRESETS["fast"], foreground="full"),
    )
    server = load_profile(out, "here")  # what the cluster inventory reads
    assert server.h == prof.h and server.g == prof.g and server.o_norm == prof.o_norm
    assert 1 <= server.x_opt <= server.x_max <= 3
    # Three points, three parameters: the fit passes through what was measured.
    assert_allclose(np.polyval(prof.h, np.array(prof.ratios)), prof.times_s, rtol=1e-2)
    assert_allclose(prof.o_norm, sum(prof.h))
    assert prof.o_norm > 0 and all(t > 0 for t in prof.totals_s)  # no wall-clock ordering: shared CPUs
