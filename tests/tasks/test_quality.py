"""F-score and window quality: synthetic clouds with known answers, then real pose2sim reconstructions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from edgerecon.tasks.quality import default_tau, fscore, window_quality
from numpy.testing import assert_allclose

TAU = 0.02


def plane(n: int = 120, size: float = 1.0) -> np.ndarray:
    """A square grid on z = 0 with spacing size / n (finer than tau / 2)."""
    g = np.linspace(0.0, size, n)
    x, y = np.meshgrid(g, g)
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])


def test_identical_clouds_score_one():
    p = plane()
    fs = fscore(p, p, TAU)
    assert_allclose([fs.precision, fs.recall, fs.fscore], [1.0, 1.0, 1.0])


def test_cloud_shifted_by_two_tau_scores_zero():
    p = plane()
    fs = fscore(p + np.array([0.0, 0.0, 2 * TAU]), p, TAU)
    assert fs.fscore < 0.01


def test_half_missing_gives_recall_half_precision_one():
    p = plane(200, 4.0)  # big against tau: the band within tau of the cut is a small share
    half = p[p[:, 0] < 2.0]
    fs = fscore(half, p, TAU)
    assert_allclose(fs.precision, 1.0)
    assert_allclose(fs.recall, 0.5, atol=0.02)
    assert_allclose(fs.fscore, 2 * fs.precision * fs.recall / (fs.precision + fs.recall))


def test_empty_cloud_scores_zero_not_raise(tmp_path: Path):
    p = plane()
    assert fscore(np.zeros((0, 3)), p, TAU).fscore == 0.0
    assert fscore(p, np.zeros((0, 3)), TAU).fscore == 0.0


def test_ply_path_and_array_give_the_same_score(tmp_path: Path):
    import open3d as o3d

    p = plane()
    q = p + np.array([0.0, 0.0, 0.5 * TAU])
    path = tmp_path / "q.ply"
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(q)))
    assert_allclose(fscore(path, p, TAU).fscore, fscore(q, p, TAU).fscore)


def test_bad_inputs_name_the_value():
    with pytest.raises(ValueError, match="shape"):
        fscore(np.zeros((5, 2)), plane(), TAU)
    with pytest.raises(ValueError, match="tau"):
        fscore(plane(), plane(), 0.0)
    with pytest.raises(FileNotFoundError):
        fscore("/nonexistent/cloud.ply", plane(), TAU)


def test_default_tau_is_one_percent_of_bbox_diagonal():
    assert_allclose(default_tau(((0, 0, 0), (3, 4, 0))), 0.05)


def test_window_quality_skipped_task_uses_last_reconstructed_cloud():
    # Reference of timestamp t: the plane lifted by t * tau. A cloud scores 1 against its own
    # timestamp, and a stale cloud goes off as the scene moves on.
    refs = {t: plane() + np.array([0.0, 0.0, t * 0.6 * TAU]) for t in range(5)}
    clouds = {0: refs[0], 3: refs[3]}  # 1, 2 and 4 skipped
    wq = window_quality([0, 1, 2, 3, 4], clouds, refs, TAU)
    assert wq.source == {0: 0, 1: 0, 2: 0, 3: 3, 4: 3}
    assert_allclose([wq.scores[0], wq.scores[3]], [1.0, 1.0])
    assert wq.scores[1] == 1.0 and wq.scores[2] < 0.05  # 0.6 tau off still within tau; 1.2 tau is not
    assert wq.scores[4] == 1.0
    assert_allclose(wq.mean, np.mean(list(wq.scores.values())))


def test_window_quality_failed_task_scores_zero_and_keeps_older_cloud():
    refs = {t: plane() for t in range(3)}
    wq = window_quality([0, 1, 2], {0: refs[0], 1: None}, refs, TAU)
    assert wq.scores == {0: 1.0, 1: 0.0, 2: 1.0}
    assert wq.source == {0: 0, 1: None, 2: 0}


def test_window_quality_uses_previous_window_cloud_or_scores_zero():
    refs = {t: plane() for t in range(10, 12)}
    assert window_quality([10, 11], {}, refs, TAU).mean == 0.0
    wq = window_quality([10, 11], {}, refs, TAU, previous=(9, plane()))
    assert wq.scores == {10: 1.0, 11: 1.0} and wq.source == {10: 9, 11: 9}


# ---------------------------------------------------------------------------------------------- real capture
# pose2sim_single, 4 real cameras: golden = the cloud at GOLD_R (a small scale keeps the tests cheap),
# scored at the scene's default tau (1 % of its bounding-box diagonal).
GOLD_R = 0.3
LOW_RATIOS = (0.2, 0.1)


@pytest.fixture(scope="module")
def pose2sim_work(tmp_path_factory: pytest.TempPathFactory):
    from edgerecon.tasks.capture.session import CaptureSession
    from sessionkit import shared_data

    session = CaptureSession.open(shared_data("pose2sim_single"))
    return session, tmp_path_factory.mktemp("pose2sim")


def _cloud(session, ts: int, r: float, out: Path) -> Path:
    from edgerecon.tasks.recon.reconstruct import reconstruct_task

    rec = reconstruct_task(session, ts, r, out)
    assert rec.status == "ok", rec.reason
    return Path(rec.cloud)


def test_quality_falls_as_ratio_falls_on_pose2sim(pose2sim_work):
    session, out = pose2sim_work
    tau = default_tau(session)
    gold = _cloud(session, 0, GOLD_R, out)
    scores = [fscore(_cloud(session, 0, r, out), gold, tau).fscore for r in (GOLD_R, *LOW_RATIOS)]
    assert_allclose(scores[0], 1.0)
    assert scores[0] > scores[1] > scores[2], scores


def test_staleness_falls_with_distance_from_last_reconstruction_on_pose2sim(pose2sim_work):
    session, out = pose2sim_work
    tau = default_tau(session)
    clouds = {ts: _cloud(session, ts, GOLD_R, out) for ts in (0, 2, 60)}
    wq = window_quality([0, 2, 60], {0: clouds[0]}, clouds, tau)  # 2 and 60 skipped: scored with 0's cloud
    assert wq.source == {0: 0, 2: 0, 60: 0}
    assert wq.scores[0] == 1.0
    assert wq.scores[0] > wq.scores[2] > wq.scores[60], wq.scores


def test_prepared_references_are_made_with_the_session_and_score_the_same(tmp_path):
    """A rendered session carries its ground truth thinned at the default tau / 2, made once when it is
    rendered; scoring through it gives exactly the F-score of preparing the reference afresh."""
    import os

    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.quality import (
        default_tau,
        fscore,
        fscore_prepared,
        prepare,
        prepare_reference,
        prepared_path,
    )
    from edgerecon.tasks.render.session import render_session

    manifest = render_session("walk", tmp_path / "s", cameras=2, timestamps=3, width=160, height=90)
    sess = CaptureSession.open(manifest)
    tau = default_tau(sess)
    ref = sess.reference.cloud(1)
    cache = prepared_path(ref, tau)
    assert cache.is_file()  # made by the renderer
    other = sess.reference.cloud(0)
    cached = fscore_prepared(prepare(other, tau), prepare_reference(ref, tau), tau)
    assert cached == fscore(other, ref, tau)
    os.utime(ref)  # a reference rewritten after its cache: the cache is not used, and is made again
    before = cache.stat().st_mtime_ns
    prepare_reference(ref, tau)
    assert cache.stat().st_mtime_ns > before
