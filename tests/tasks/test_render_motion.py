"""The rendered motion moves like the paper's captures: the difference detector (its own metric and
sequential selection) scores most consecutive frames under 0.012, with faster and slower phases, and
skips most tasks at d = 0.02; the actors stay in view of every camera of the default rig."""

from __future__ import annotations

import numpy as np
import pytest
from edgerecon.tasks.capture.session import CaptureSession
from edgerecon.tasks.difference import DifferenceDetector
from edgerecon.tasks.render.scene import actors_mesh
from edgerecon.tasks.render.session import render_session, rig_cameras

T = 100  # 4 s at 25 fps


@pytest.fixture(scope="module", params=["walk", "handshake"])
def session(request, tmp_path_factory) -> tuple[str, CaptureSession]:
    out = tmp_path_factory.mktemp(request.param)
    render_session(request.param, out, cameras=3, timestamps=T, width=160, height=90)
    return request.param, CaptureSession.open(out)


def test_consecutive_frames_change_little_with_faster_and_slower_phases(session):
    name, s = session
    dd = DifferenceDetector(s)
    scores = np.array([dd.score(ts - 1, ts, exact=True) for ts in range(1, T)])
    assert (scores < 0.012).mean() >= 0.8, (name, np.round(scores, 4).tolist())
    # Phases: the person stands (almost) still at times and walks at others.
    assert (scores < 0.003).sum() >= 10, name
    assert (scores > 0.005).sum() >= 20, name
    assert scores.max() < 0.03, name


@pytest.mark.parametrize("d", [0.02])
def test_the_dd_skips_most_tasks_at_d(session, d):
    name, s = session
    sel = DifferenceDetector(s).select(list(range(T)), d)
    assert len(sel.selected) <= T // 2, (name, sel.selected)
    # ... but not all of them: the motion is there to reconstruct.
    assert len(sel.selected) >= 8, (name, sel.selected)
    looser = DifferenceDetector(s).select(list(range(T)), 0.01)
    assert len(looser.selected) > len(sel.selected)


@pytest.mark.parametrize("scenario", ["walk", "handshake", "pickup"])
@pytest.mark.parametrize("seed", [0, 1])
def test_actors_stay_in_view_of_every_camera(scenario, seed):
    cams = rig_cameras(5, 640, 360, 20.0)
    for ts in range(0, 300, 2):  # 12 s: a whole cycle of walk and of handshake
        verts = actors_mesh(scenario, ts / 25.0, seed).vertices
        for cam in cams:
            uv, z = cam.project(verts)
            assert (z > 0.5).all()
            inside = (uv[:, 0] >= 2) & (uv[:, 0] <= 637) & (uv[:, 1] >= 2) & (uv[:, 1] <= 357)
            assert inside.all(), (scenario, seed, ts, cam.id)


@pytest.mark.parametrize("scenario", ["walk", "handshake"])
def test_motion_is_continuous_in_time(scenario):
    """No jumps anywhere in a cycle, nor where the cycle repeats: over 10 ms no pose parameter (metres,
    radians) changes by more than 0.05 (5 m/s, 5 rad/s)."""
    from edgerecon.tasks.render.scene import _POSES, Motion

    def flat(t: float) -> np.ndarray:
        poses = _POSES[scenario](t, Motion.from_seed(0))
        rows = []
        for p, _, _ in poses:  # the heading as a direction: a whole turn is no jump
            d = {**vars(p), "heading": (np.cos(p.heading), np.sin(p.heading))}
            rows.append(np.hstack(list(d.values())))
        return np.array(rows, dtype=float).ravel()

    ts = np.arange(0.0, 16.0, 0.01)
    params = np.array([flat(float(t)) for t in ts])
    jumps = np.abs(np.diff(params, axis=0)).max(axis=1)
    assert jumps.max() < 0.05, (scenario, ts[int(jumps.argmax())], jumps.max())


def test_walker_walks_at_a_walking_speed_then_sits():
    from edgerecon.tasks.render.scene import Motion, _course_state, _walk_course

    start, steps = _walk_course(Motion.from_seed(0))
    speeds = [_course_state(t, start, steps)[0].speed for t in np.arange(0, 12.0, 0.04)]
    assert 0.4 < max(speeds) < 1.0
    sits = [_course_state(t, start, steps)[0].sit for t in np.arange(0, 12.0, 0.04)]
    assert max(sits) == 1.0 and min(sits) == 0.0
