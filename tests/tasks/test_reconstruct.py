"""Known-pose reconstruction of one task (tasks/recon/reconstruct.py, sparse.py, stereo.py,
rig_calibration.py)
against a rendered scene with exact geometry and the real Middlebury temple with its published cameras."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from edgerecon.tasks.capture.session import CaptureSession
from edgerecon.tasks.errors import EdgereconError, ReconstructionFailed
from edgerecon.tasks.recon.reconstruct import (
    RECON_PRESETS,
    ReconConfig,
    TaskRecord,
    reconstruct_task,
    reconstruct_task_safe,
    resolve_backend,
    task_dir,
)
from edgerecon.tasks.recon.stereo import StereoOptions

# templeSparseRing views 6..11 (0-based 5..10): a chain 23 degrees apart in longitude (templeSR_ang.txt).
TEMPLE_VIEWS = [5, 6, 7, 8, 9, 10]
# The tight bounding box published in middlebury_temple/README.txt, metres.
TEMPLE_BBOX = (np.array([-0.073568, 0.021728, -0.012445]), np.array([0.028855, 0.181892, 0.062736]))


@pytest.fixture(scope="module")
def walk(tmp_path_factory) -> Path:
    """A rendered 5-camera session (cameras 20 degrees apart on an arc), 2 timestamps, 640x360."""
    from edgerecon.tasks.render.session import render_session

    out = tmp_path_factory.mktemp("walk")
    return render_session("walk", out / "session", cameras=5, timestamps=2, width=640, height=360)


def temple_session(src: Path, dst: Path, views: list[int]) -> CaptureSession:
    """A session of the temple photos with the published K [R t] (templeSR_par.txt) inline. Each camera is
    one view: its frame folder holds a copy of the one photo (a link that leaves the session folder is an
    error, `tasks.capture.validate`)."""
    lines = [ln.split() for ln in (src / "templeSR_par.txt").read_text().splitlines()[1:] if ln.strip()]
    dst.mkdir(parents=True, exist_ok=True)
    text = ['name = "temple"', "timestamps = 1", ""]
    for i in views:
        name, vals = lines[i][0], np.array(lines[i][1:], dtype=float)
        K, R, t = vals[:9].reshape(3, 3), vals[9:18].reshape(3, 3), vals[18:]
        folder = dst / f"cam{i:02d}"
        folder.mkdir(exist_ok=True)
        shutil.copy(src / name, folder / name)
        text += [
            "[[cameras]]",
            f'id = "cam{i:02d}"',
            f'source = "cam{i:02d}"',
            f"K = {K.tolist()}",
            f"R = {R.tolist()}",
            f"t = {t.tolist()}",
            "width = 640",
            "height = 480",
            "",
        ]
    lo, hi = TEMPLE_BBOX
    text += [
        "[scene]",
        "depth_range = [0.45, 0.75]",
        f"bbox_min = {lo.tolist()}",
        f"bbox_max = {hi.tolist()}",
    ]
    (dst / "session.toml").write_text("\n".join(text) + "\n")
    return CaptureSession.open(dst)


@pytest.mark.parametrize("preset", ["default", "full"])  # static background + foreground, and per-task full
def test_rendered_scene_reaches_fscore_08_at_r1(walk, tmp_path, preset):
    from edgerecon.tasks.quality import default_tau, fscore

    session = CaptureSession.open(walk)
    rec = reconstruct_task(session, 0, 1.0, tmp_path, backend="cpu", config=RECON_PRESETS[preset])
    assert rec.status == "ok" and rec.backend == "cpu" and not rec.reused
    assert Path(rec.cloud).is_file() and Path(rec.cloud).parent == task_dir(tmp_path, 0, 1.0)
    assert (task_dir(tmp_path, 0, 1.0) / "sparse").is_dir()
    assert {"sparse_s", "dense_s", "fuse_s", "total_s"} <= set(rec.stages)
    tau = default_tau(session.scene)  # 1 % of the bounding-box diagonal: 0.11 m for this room
    score = fscore(rec.cloud, session.reference.cloud(0), tau)
    assert score.fscore >= 0.8, score
    on_disk = TaskRecord.from_dict(json.loads((task_dir(tmp_path, 0, 1.0) / "record.json").read_text()))
    assert on_disk.points == rec.points and on_disk.status == "ok"


def test_quality_falls_with_r_on_rendered_scene(walk, tmp_path):
    from edgerecon.tasks.quality import default_tau, fscore

    session = CaptureSession.open(walk)
    tau = default_tau(session.scene)
    cfg = RECON_PRESETS["fast"]
    hi = reconstruct_task(session, 1, 1.0, tmp_path, backend="cpu", config=cfg)
    lo = reconstruct_task(session, 1, 0.25, tmp_path, backend="cpu", config=cfg)
    f_hi = fscore(hi.cloud, session.reference.cloud(1), tau).fscore
    f_lo = fscore(lo.cloud, session.reference.cloud(1), tau).fscore
    assert lo.points < hi.points
    assert f_lo < f_hi


def test_middlebury_temple_lands_in_its_bounding_box(middlebury, tmp_path):
    session = temple_session(middlebury, tmp_path / "temple", TEMPLE_VIEWS)
    # Neighbouring ring views overlap: ask a third view to agree, which removes the silhouette fattening
    # of SGBM against the black backdrop.
    cfg = ReconConfig(stereo=StereoOptions(min_views=3))
    rec = reconstruct_task(session, 0, 0.6, tmp_path / "out", backend="cpu", config=cfg)
    assert rec.sparse_points > 50  # SIFT works on this ring: the sparse stage is real
    import open3d as o3d

    pts = np.asarray(o3d.io.read_point_cloud(rec.cloud).points)
    assert len(pts) > 5000
    pad = 0.005  # 5 mm
    inside = np.all((pts >= TEMPLE_BBOX[0] - pad) & (pts <= TEMPLE_BBOX[1] + pad), axis=1)
    assert inside.mean() >= 0.9, f"{inside.mean():.3f} of {len(pts)} points inside the padded box"
    # And the cloud fills the box rather than a corner of it.
    extent = np.percentile(pts[inside], 98, axis=0) - np.percentile(pts[inside], 2, axis=0)
    assert np.all(extent > 0.5 * (TEMPLE_BBOX[1] - TEMPLE_BBOX[0]))


def _copy_session(walk: Path, dst: Path) -> Path:
    shutil.copytree(walk.parent, dst)
    return dst / "session.toml"


@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        ("black", "black frame"),
        ("flat", "textureless frame"),
        ("corrupt", "camera frame missing"),
    ],
)
def test_failure_classes_are_recorded(walk, tmp_path, damage, reason):
    manifest = _copy_session(walk, tmp_path / "s")
    frame = sorted((manifest.parent / "frames" / "cam2").iterdir())[1]  # camera cam2 at timestamp 1
    if damage == "black":
        cv2.imwrite(str(frame), np.zeros((360, 640, 3), np.uint8))
    elif damage == "flat":
        cv2.imwrite(str(frame), np.full((360, 640, 3), 128, np.uint8))
    else:
        frame.write_bytes(b"not a png")
    session = CaptureSession.open(manifest)
    out = tmp_path / "out"
    with pytest.raises(ReconstructionFailed) as exc:
        reconstruct_task(session, 1, 0.5, out, backend="cpu")
    assert exc.value.reason == reason and exc.value.task_id == 1
    record = json.loads((task_dir(out, 1, 0.5) / "record.json").read_text())
    assert record["status"] == "failed" and record["reason"] == reason
    safe = reconstruct_task_safe(session, 1, 0.5, out, backend="cpu", overwrite=True)
    assert safe.status == "failed" and safe.reason == reason and safe.cloud is None
    # The undamaged timestamp of the same session still reconstructs.
    assert reconstruct_task_safe(session, 0, 0.5, out, backend="cpu").status == "ok"


def test_too_few_points_is_a_recorded_failure(walk, tmp_path):
    session = CaptureSession.open(walk)
    cfg = ReconConfig(sparse=False, min_points=10**9)
    rec = reconstruct_task_safe(session, 0, 0.3, tmp_path, backend="cpu", config=cfg)
    assert rec.status == "failed" and rec.reason == "too few dense points"
    assert not (task_dir(tmp_path, 0, 0.3) / "cloud.ply").exists()


def test_second_call_reuses_the_record(walk, tmp_path):
    session = CaptureSession.open(walk)
    cfg = RECON_PRESETS["fast"]
    first = reconstruct_task(session, 0, 0.4, tmp_path, backend="cpu", config=cfg)
    cloud = Path(first.cloud)
    stamp = cloud.stat().st_mtime_ns
    second = reconstruct_task(session, 0, 0.4, tmp_path, backend="cpu", config=cfg)
    assert second.reused and second.points == first.points and second.stages == first.stages
    assert cloud.stat().st_mtime_ns == stamp  # nothing was recomputed or rewritten
    other = reconstruct_task(session, 0, 0.4, tmp_path, backend="cpu", config=ReconConfig(sparse=False))
    assert not other.reused  # a different configuration is not served from the old record
    again = reconstruct_task(session, 0, 0.4, tmp_path, backend="cpu", config=cfg, overwrite=True)
    assert not again.reused
    leftovers = [p.name for p in task_dir(tmp_path, 0, 0.4).parent.iterdir() if p.name.startswith(".")]
    assert leftovers == []  # no temporary directories are left behind


def test_ratios_off_the_grid_run_on_it_in_split_mode(walk, tmp_path):
    """The controller asks for any r (0.3529...). A ratio that shares its folder with a neighbour (r0.35)
    must reconstruct at that folder's ratio: its own images would be a pixel larger than the cached
    background and the record it reuses (a real failure seen in the flow: OpenCV's broadcast assertion)."""
    session = CaptureSession.open(walk)
    first = reconstruct_task(session, 0, 0.35, tmp_path, backend="cpu")
    assert first.status == "ok" and first.r == 0.35
    second = reconstruct_task(session, 1, 0.3529, tmp_path, backend="cpu")  # reuses r0.35's background
    assert second.status == "ok" and second.r == 0.35 and not second.reused
    assert task_dir(tmp_path, 1, 0.3529) == task_dir(tmp_path, 1, 0.35)


def test_forcing_cuda_without_cuda_is_a_clear_error():
    import pycolmap

    if pycolmap.has_cuda:
        pytest.skip("this pycolmap has CUDA")
    with pytest.raises(EdgereconError, match="has no CUDA"):
        resolve_backend("cuda")
    assert resolve_backend("auto") == "cpu"
    with pytest.raises(ValueError, match="backend"):
        resolve_backend("opencl")


def test_config_and_record_pickle_and_round_trip():
    for cfg in RECON_PRESETS.values():
        assert pickle.loads(pickle.dumps(cfg)) == cfg
    rec = TaskRecord(3, 0.5, "failed", "black frame", "cpu", {}, 0, 0, None, False, details={"camera": "c1"})
    assert TaskRecord.from_dict(json.loads(json.dumps(rec.to_dict()))) == rec
    assert pickle.loads(pickle.dumps(rec)) == rec
    with pytest.raises(ValueError, match="foreground"):
        ReconConfig(foreground="sometimes")


def test_rig_calibration_recovers_the_temple_ring(middlebury, tmp_path):
    from edgerecon.tasks.recon.rig_calibration import calibrate_rig, normalise_rig

    session = temple_session(middlebury, tmp_path / "temple", TEMPLE_VIEWS)
    cams = calibrate_rig(session, [0], tmp_path / "out")
    truth = normalise_rig(session.cameras)  # same convention: first camera's frame, first baseline = 1
    assert [c.id for c in cams] == session.camera_ids
    assert np.linalg.norm(cams[1].center - cams[0].center) == pytest.approx(1.0)
    for got, want in zip(cams, truth, strict=True):
        assert np.linalg.norm(got.center - want.center) < 0.06, got.id
        angle = np.degrees(np.arccos(np.clip((np.trace(got.R @ want.R.T) - 1) / 2, -1, 1)))
        assert angle < 1.5, got.id
    assert (tmp_path / "out" / "rig_calibration" / "cameras.json").is_file()


def test_split_mode_builds_the_background_once_and_keeps_quality(tmp_path):
    from edgerecon.tasks.quality import default_tau, fscore
    from edgerecon.tasks.render.session import render_session

    # 12 frames at 5 fps (2.4 s): the walker, slow and pausing, leaves the median background (6 frames at
    # 25 fps hold it in place, so the background would contain it and nothing would be foreground).
    manifest = render_session(
        "walk", tmp_path / "s", cameras=5, timestamps=12, width=480, height=270, fps=5.0
    )
    session = CaptureSession.open(manifest)
    tau = default_tau(session.scene)
    full_cfg = ReconConfig(sparse=False, foreground="full")
    full = reconstruct_task(session, 4, 1.0, tmp_path / "full", backend="cpu", config=full_cfg)
    split_cfg = ReconConfig(sparse=False, foreground="split")
    first = reconstruct_task(session, 3, 1.0, tmp_path / "split", backend="cpu", config=split_cfg)
    second = reconstruct_task(session, 4, 1.0, tmp_path / "split", backend="cpu", config=split_cfg)
    assert first.details["background"]["cached"] is False
    assert second.details["background"]["cached"] is True  # the static background is built once per r
    assert 0.0 < second.details["foreground_share"] < 0.5  # only the moving actor is matched again
    f_full = fscore(full.cloud, session.reference.cloud(4), tau).fscore
    f_split = fscore(second.cloud, session.reference.cloud(4), tau).fscore
    assert f_split >= f_full - 0.03, (f_split, f_full)
    assert f_split >= 0.8


def test_cuda_workspace_is_prepared_on_cpu(middlebury, tmp_path):
    """The CUDA path's CPU half: the known-pose model undistorts into a COLMAP dense workspace with a
    patch-match configuration naming every other view as a source (patch match itself needs a GPU)."""
    from edgerecon.tasks.recon.cuda_mvs import prepare_workspace
    from edgerecon.tasks.recon.reconstruct import load_task
    from edgerecon.tasks.recon.sparse import triangulate_known_poses

    session = temple_session(middlebury, tmp_path / "temple", TEMPLE_VIEWS[:3])
    task = load_task(session, 0, 0.5, ReconConfig())
    sp = triangulate_known_poses(task.images, task.cameras, tmp_path / "work")
    mvs = prepare_workspace(tmp_path / "work", sp.model_dir)
    assert sorted(p.name for p in (mvs / "images").iterdir()) == [f"cam{i:02d}.png" for i in TEMPLE_VIEWS[:3]]
    cfg = (mvs / "stereo" / "patch-match.cfg").read_text().splitlines()
    assert cfg[0] == "cam05.png" and cfg[1] == "cam06.png, cam07.png"


def test_tasks_at_ratios_of_one_ladder_step_share_one_background(tmp_path):
    """The controller moves r every epoch; the static background is built once per ladder step (the
    smallest ladder ratio at or above r) instead of once per distinct r."""
    from edgerecon.tasks.recon.background import BACKGROUND_LADDER, background_ratio
    from edgerecon.tasks.render.session import render_session

    assert [background_ratio(r) for r in (0.2, 0.25, 0.3, 0.5, 0.51, 0.99, 1.0)] == [
        0.25,
        0.25,
        0.5,
        0.5,
        0.75,
        1.0,
        1.0,
    ]
    assert list(BACKGROUND_LADDER) == sorted(BACKGROUND_LADDER) and BACKGROUND_LADDER[-1] == 1.0
    manifest = render_session(
        "walk", tmp_path / "s", cameras=3, timestamps=12, width=320, height=180, fps=5.0
    )
    session = CaptureSession.open(manifest)
    cfg = ReconConfig(sparse=False, foreground="split")
    a = reconstruct_task(session, 3, 0.3, tmp_path / "out", backend="cpu", config=cfg)
    b = reconstruct_task(session, 4, 0.45, tmp_path / "out", backend="cpu", config=cfg)
    assert a.status == b.status == "ok", (a.reason, b.reason)
    assert a.details["background"]["cached"] is False
    assert b.details["background"]["cached"] is True  # r = 0.45 reuses r = 0.3's (both on step 0.5)
    assert 0.0 < b.details["foreground_share"] < 0.5


def test_a_person_moving_in_place_leaves_the_still_background_but_not_the_median():
    """The 'still' background (issue 9): an object that sways about the middle of the frame covers it in
    most frames, so the plain median keeps it; each pixel's median over the frames where it did not move
    recovers the room behind it."""
    from edgerecon.tasks.recon.background import still_mask, still_median

    rng = np.random.default_rng(3)
    room = cv2.GaussianBlur(rng.integers(0, 256, (120, 160, 3), np.uint8), (0, 0), 2.0)
    frames = []
    for t in range(31):
        img = room.copy()
        x = 80 + round(30 * np.sin(2 * np.pi * t / 15))  # sways across the middle, back and forth
        cv2.rectangle(img, (x - 18, 30), (x + 18, 110), (40, 200, 230), -1)
        frames.append(img)
    still = [
        still_mask(f, [frames[max(i - 1, 0)], frames[min(i + 1, 30)]], 25.0) for i, f in enumerate(frames)
    ]
    sway = np.s_[30:110, 62:98]  # the pixels the object covers in most frames
    plain = np.median(np.stack(frames), axis=0).astype(np.uint8)
    ours = still_median(frames, still)
    err = lambda bg: float(np.abs(bg[sway].astype(int) - room[sway].astype(int)).mean())  # noqa: E731
    assert err(plain) > 30 and err(ours) < err(plain) / 3, (err(plain), err(ours))
    # a frame's still mask is false at the moving object's edges and true on the room away from it
    edge = 80 + round(30 * np.sin(2 * np.pi * 3 / 15)) + 18
    assert not still[3][70, edge] and not still[3][70, edge - 3] and still[3][5, 5]


def test_still_median_is_the_median_of_the_still_samples_and_the_plain_one_where_none_is():
    from edgerecon.tasks.recon.background import still_median

    rng = np.random.default_rng(7)
    for shape, n in (((40, 30, 3), 9), ((25, 20), 6)):
        frames = [rng.integers(0, 256, shape, np.uint8) for _ in range(n)]
        still = [rng.random(shape[:2]) > 0.6 for _ in range(n)]
        for s in still:
            s[:3] = False  # rows never still: the plain median
        samples = np.stack(frames).astype(float)
        keep = np.stack(still)
        keep = keep | ~keep.any(axis=0, keepdims=True)
        samples[~keep] = np.nan
        expected = np.nanmedian(samples, axis=0).astype(np.uint8)
        assert np.array_equal(still_median(frames, still), expected)
        assert np.array_equal(
            still_median(frames, still)[:3], np.median(np.stack(frames), axis=0).astype(np.uint8)[:3]
        )
