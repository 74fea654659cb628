"""Visual hull on rendered surround scenes with exact geometry, the rig's method choice and the sparse
decision, and the hull inside the task pipeline (method auto on a surround rig)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from edgerecon.tasks.capture.session import CaptureSession, SceneInfo
from edgerecon.tasks.recon.hull import HullOptions, visual_hull
from edgerecon.tasks.recon.reconstruct import RECON_PRESETS
from edgerecon.tasks.recon.rig import choose_method, rig_geometry, sparse_pays
from sessionkit import exact_actor_masks

FPS = 1.0  # one frame a second: the walker moves between background frames, so the median is the room


@pytest.fixture(scope="module")
def surround(tmp_path_factory) -> Path:
    from edgerecon.tasks.render.session import render_session

    out = tmp_path_factory.mktemp("surround")
    return render_session(
        "walk", out / "session", cameras=4, timestamps=12, width=320, height=180, fps=FPS, layout="surround"
    )


def _exact_silhouettes(task, ts: float):
    """Per camera, the pixels where the actors are nearer than the room, and the actors' ray-cast scene."""
    return exact_actor_masks(task.cameras, "walk", ts / FPS)


@pytest.mark.parametrize("ts", [0, 5])
def test_hull_lies_on_the_actor_and_covers_it(surround, ts):
    import open3d as o3d

    session = CaptureSession.open(surround)
    rig = rig_geometry(session.cameras, session.scene)
    task = session.task(ts, 1.0)
    masks, actor_scene = _exact_silhouettes(task, ts)
    hull = visual_hull(task.images, task.cameras, masks, rig.volume, HullOptions())
    v = hull.voxel
    assert len(hull.xyz) > 500 and hull.stats["carved"], hull.stats
    # Precision: a hull voxel's centre lies on the actor's surface within a voxel for most points. A
    # 4-view hull is the largest shape consistent with the silhouettes (Laurentini): where no camera sees
    # a concavity edge-on a few voxels of excess remain, which photo-consistency carving trims.
    d = actor_scene.compute_distance(o3d.core.Tensor(hull.xyz.astype(np.float32))).numpy() / v
    assert np.median(d) <= 1.0, np.percentile(d, [50, 90, 100])
    assert np.percentile(d, 90) <= 3.0, np.percentile(d, [50, 90, 100])
    assert d.max() <= 8.0, np.percentile(d, [50, 90, 100])
    # Coverage: the exact visible actor points (gt_actors) lie within two voxels of the hull.
    gt = o3d.io.read_point_cloud(str(surround.parent / "gt_actors" / f"{ts:06d}.ply"))
    assert len(gt.points) > 500
    ours = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(hull.xyz))
    cover = np.asarray(gt.compute_point_cloud_distance(ours)) / v
    assert np.mean(cover <= 2.0) >= 0.9, np.percentile(cover, [50, 90, 99])
    # Colours come from the cameras that see each voxel: close to the exact colours of the actor.
    gtc = np.asarray(gt.colors)[:, ::-1] * 255.0
    tree = o3d.geometry.KDTreeFlann(gt)
    near = [tree.search_knn_vector_3d(p, 1)[1][0] for p in hull.xyz[:: max(1, len(hull.xyz) // 300)]]
    err = np.abs(hull.bgr[:: max(1, len(hull.xyz) // 300)].astype(float) - gtc[near]).mean()
    assert err < 40.0, err


def test_lower_r_gives_a_coarser_hull_of_the_same_actor(surround):
    session = CaptureSession.open(surround)
    rig = rig_geometry(session.cameras, session.scene)
    out = {}
    for r in (1.0, 0.5):
        task = session.task(3, r)
        masks, _ = _exact_silhouettes(task, 3)
        out[r] = visual_hull(task.images, task.cameras, masks, rig.volume, HullOptions())
    assert out[0.5].voxel == pytest.approx(2 * out[1.0].voxel, rel=0.02)
    assert len(out[0.5].xyz) < 0.6 * len(out[1.0].xyz)
    for k in range(3):  # the same person: the extents agree within two coarse voxels
        a, b = np.ptp(out[1.0].xyz[:, k]), np.ptp(out[0.5].xyz[:, k])
        assert abs(a - b) <= 2 * out[0.5].voxel + 1e-9, (k, a, b)


def test_no_foreground_gives_an_empty_hull(surround):
    session = CaptureSession.open(surround)
    rig = rig_geometry(session.cameras, session.scene)
    task = session.task(0, 0.5)
    masks = {c: np.zeros((cam.height, cam.width), bool) for c, cam in task.cameras.items()}
    hull = visual_hull(task.images, task.cameras, masks, rig.volume)
    assert len(hull.xyz) == 0 and hull.stats["occupied"] == 0


# ------------------------------------------------------------------------------------ rig decisions
def _room() -> SceneInfo:
    from edgerecon.tasks.render.scene import ROOM_MAX, ROOM_MIN

    return SceneInfo((0.5, 10.0), tuple(ROOM_MIN), tuple(ROOM_MAX))


def test_the_rendered_arc_chooses_stereo_and_the_surround_the_hull():
    from edgerecon.tasks.render.scene import ACTION_CENTRE, ROOM_MAX, ROOM_MIN
    from edgerecon.tasks.render.session import rig_cameras

    opts = RECON_PRESETS["fast"].stereo
    arc = rig_geometry(rig_cameras(5, 320, 180, 20.0), _room())
    assert choose_method(arc, opts)[0] == "stereo"  # 80 degrees of spread: below FUSED_MIN_SPREAD
    narrow = rig_geometry(rig_cameras(5, 320, 180, 10.0), _room())
    assert choose_method(narrow, opts)[0] == "stereo"  # 40 degrees: the hull would bound little
    assert max(arc.neighbour_angle.values()) == pytest.approx(20.0, abs=0.01)
    ring = rig_geometry(rig_cameras(4, 320, 180, 20.0, layout="surround"), _room())
    method, reason = choose_method(ring, opts)
    assert method == "hull", reason
    assert "86.2" in reason  # the numbers it decided on
    lo, hi = ring.volume  # the room is the scene's box: the volume is where the views overlap, inside it
    assert np.all(lo >= ROOM_MIN) and np.all(hi <= ROOM_MAX)
    assert np.all(lo < ACTION_CENTRE) and np.all(hi > ACTION_CENTRE)
    assert np.prod(hi - lo) < 0.5 * np.prod(ROOM_MAX - ROOM_MIN)
    assert ring.volume_source.startswith("room")


def test_pose2sim_rig_chooses_the_hull_and_skips_sparse(pose2sim):
    session = CaptureSession.open(pose2sim)
    rig = rig_geometry(session.cameras, session.scene)
    method, reason = choose_method(rig, RECON_PRESETS["fast"].stereo)
    assert method == "hull", reason
    assert sorted(round(a) for a in rig.neighbour_angle.values()) == [49, 49, 67, 67]
    assert np.linalg.norm(rig.centre - np.array([-0.943, -0.022, 0.591])) < 0.01
    from dataclasses import replace

    auto = replace(RECON_PRESETS["default"], sparse="auto")
    pays, why = sparse_pays(rig, session.scene, auto)
    assert not pays and "SIFT" in why


def test_sparse_pays_only_without_a_known_depth_range():
    from dataclasses import replace

    from edgerecon.tasks.render.session import rig_cameras

    auto = replace(RECON_PRESETS["default"], sparse="auto")
    cams = rig_cameras(5, 320, 180, 20.0)
    assert sparse_pays(rig_geometry(cams, _room()), _room(), auto)[0] is False
    bare = SceneInfo()
    pays, why = sparse_pays(rig_geometry(cams, bare), bare, auto)
    assert pays and "no known depth range" in why
    forced = replace(auto, sparse=True)
    assert sparse_pays(rig_geometry(cams, _room()), _room(), forced)[0] is True
    ranged = replace(auto, depth_range=(1.0, 8.0))
    assert sparse_pays(rig_geometry(cams, bare), bare, ranged)[0] is False


# ------------------------------------------------------------------------------------ in the pipeline
def test_auto_on_a_surround_rig_runs_the_hull_and_scores_the_held_out_view(surround, tmp_path):
    from edgerecon.tasks.recon.holdout import HOLDOUT_NPZ, read_holdout
    from edgerecon.tasks.recon.reconstruct import reconstruct_task, task_dir

    session = CaptureSession.open(surround)
    cfg = RECON_PRESETS["fast"]
    assert cfg.method == "auto" and cfg.holdout
    rec = reconstruct_task(session, 5, 0.5, tmp_path, backend="cpu", config=cfg)
    d = rec.details
    assert rec.status == "ok" and d["method"] == "hull", d.get("method_reason")
    assert "surround" in d["method_reason"]
    assert d["sparse_decision"]["run"] is False and rec.stages["sparse_s"] == 0.0
    assert d["hull"]["surface"] > 100 and {"hull_s", "holdout_s"} <= set(rec.stages)
    hold = d["holdout"]
    assert "error" not in hold, hold
    assert hold["camera"] in session.camera_ids and hold["camera"] != ""
    assert 0.3 < hold["iou"] <= 1.0 and 0.0 <= hold["photometric"] < 0.5, hold
    cloud = read_holdout(task_dir(tmp_path, 5, 0.5) / HOLDOUT_NPZ)
    assert cloud.camera == hold["camera"] and len(cloud.xyz) > 50


def test_full_mode_falls_back_to_stereo_and_says_why(surround, tmp_path):
    from dataclasses import replace

    from edgerecon.tasks.recon.reconstruct import reconstruct_task

    session = CaptureSession.open(surround)
    fast = RECON_PRESETS["fast"]  # pairs 86 degrees apart, allowed here so that stereo has pairs to match
    cfg = replace(
        fast,
        foreground="full",
        method="hull",
        min_points=10,
        stereo=replace(fast.stereo, max_pair_angle=90.0),
    )
    rec = reconstruct_task(session, 2, 0.25, tmp_path, backend="cpu", config=cfg)
    assert rec.details["method"] == "stereo" and "split" in rec.details["method_reason"]
    assert "error" in rec.details["holdout"]


@pytest.fixture(scope="module")
def arc(tmp_path_factory) -> Path:
    from edgerecon.tasks.render.session import render_session

    out = tmp_path_factory.mktemp("arc")
    return render_session("walk", out / "session", cameras=5, timestamps=12, width=480, height=270, fps=FPS)


def _actor_precision(session_toml: Path, out: Path, config, ts: int) -> tuple[float, int]:
    """Share of the task's foreground points within tau of the exact visible actors (`gt_actors`)."""
    import open3d as o3d
    from edgerecon.tasks.quality import default_tau
    from edgerecon.tasks.recon.background import background_dir, background_ratio
    from edgerecon.tasks.recon.reconstruct import reconstruct_task
    from scipy.spatial import cKDTree

    session = CaptureSession.open(session_toml)
    rec = reconstruct_task(session, ts, 1.0, out, config=config)
    assert rec.status == "ok" and rec.details["method"] == "stereo", rec.details.get("method_reason")
    xyz = np.asarray(o3d.io.read_point_cloud(str(rec.cloud)).points)
    with np.load(background_dir(out, background_ratio(1.0), config.key(), session) / "cloud.npz") as data:
        bg = np.asarray(data["xyz"], np.float64)
    d, _ = cKDTree(bg).query(xyz, k=1, distance_upper_bound=1e-6)
    fg = xyz[~np.isfinite(d)]  # the task's own points: the cloud less the cached static background
    gt = np.asarray(o3d.io.read_point_cloud(str(session_toml.parent / "gt_actors" / f"{ts:06d}.ply")).points)
    near, _ = cKDTree(gt).query(fg, k=1)
    return float(np.mean(near <= default_tau(session))), len(fg)


def test_stereo_foreground_is_silhouette_consistent(arc, tmp_path):
    """Stereo matches inside dilated masks; the silhouette filter keeps the points inside every seeing
    camera's mask, and those lie on the actors (precision against the exact visible actor geometry)."""
    from dataclasses import replace

    base = replace(RECON_PRESETS["fast"], method="auto", holdout=False)
    filtered, n_f = _actor_precision(arc, tmp_path / "on", base, 6)
    unfiltered, n_u = _actor_precision(arc, tmp_path / "off", replace(base, silhouette_filter=False), 6)
    assert n_f > 200 and n_u > n_f
    assert filtered >= 0.85, (filtered, unfiltered)
    assert filtered > unfiltered + 0.1, (filtered, unfiltered)
