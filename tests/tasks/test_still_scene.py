"""Everyone in the scene (issue 20): a person who keeps still is in the cloud on every rig. The frozen scene
(every frame the same) has no motion at all, so whatever is of the person comes from the static scene."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from edgerecon.tasks.capture.session import CaptureSession
from edgerecon.tasks.recon.reconstruct import RECON_PRESETS, reconstruct_task


@pytest.fixture(scope="module", params=[("surround", 4), ("arc", 5)], ids=["surround", "arc"])
def frozen(request, tmp_path_factory) -> Path:
    from edgerecon.tasks.render.session import freeze_session, render_session

    layout, cameras = request.param
    out = tmp_path_factory.mktemp(f"frozen-{layout}")
    src = render_session(
        "walk", out / "src", cameras=cameras, timestamps=3, width=320, height=180, fps=1.0, layout=layout
    )
    return freeze_session(src, out / "frozen", 2)


def test_a_frozen_scene_keeps_its_actor(frozen, tmp_path):
    import open3d as o3d
    from scipy.spatial import cKDTree

    session = CaptureSession.open(frozen)
    rec = reconstruct_task(session, 1, 1.0, tmp_path, backend="cpu", config=RECON_PRESETS["fast"])
    assert rec.status == "ok", rec.reason
    cloud = np.asarray(o3d.io.read_point_cloud(str(rec.cloud)).points)
    actor = np.asarray(o3d.io.read_point_cloud(str(frozen.parent / "gt_actors" / "000001.ply")).points)
    near, _ = cKDTree(cloud).query(actor, k=1)
    # Measured at this size: 0.56 on the surround rig (before issue 20 no point at all: "too few dense
    # points"), 0.9 on the arc; the surround's static scene is matched with `background_stereo`'s wide pairs.
    assert float(np.mean(near < 0.05)) > 0.3, rec.details.get("background")
    assert rec.details["background"]["points"] > 0


def test_the_wide_background_also_matches_coarser(frozen, tmp_path):
    """`ReconConfig.background_scales`: on the surround rig the static scene is matched at half its ratio as
    well, which finds the actor's uniform patches that the full-size window misses (measured at this
    size: recall 0.54 without, 0.62 with); the arc's background is its ordinary stereo, at one scale."""
    from dataclasses import replace

    import open3d as o3d
    from scipy.spatial import cKDTree

    session = CaptureSession.open(frozen)
    actor = np.asarray(o3d.io.read_point_cloud(str(frozen.parent / "gt_actors" / "000001.ply")).points)
    recall, scales = {}, {}
    for extra in [(), (0.5,)]:
        cfg = replace(RECON_PRESETS["fast"], background_scales=extra)
        rec = reconstruct_task(session, 1, 1.0, tmp_path / f"s{len(extra)}", backend="cpu", config=cfg)
        assert rec.status == "ok", rec.reason
        near, _ = cKDTree(np.asarray(o3d.io.read_point_cloud(str(rec.cloud)).points)).query(actor, k=1)
        recall[extra], scales[extra] = float(np.mean(near < 0.05)), rec.details["background"]["scales"]
    if len(session.cameras) == 4:
        assert scales == {(): [1.0], (0.5,): [1.0, 0.5]}
        assert recall[(0.5,)] >= recall[()] + 0.03, recall
    else:
        assert scales == {(): [1.0], (0.5,): [1.0]}
        assert recall[(0.5,)] == recall[()]


def test_frozen_copy_is_the_same_frame_everywhere(frozen):
    from edgerecon.tasks.capture.session import CaptureSession

    session = CaptureSession.open(frozen)
    cam = session.camera_ids[0]
    a, b = session.frame(cam, 0, 1.0), session.frame(cam, 2, 1.0)
    assert np.array_equal(a, b)
    with pytest.raises(FileExistsError):
        from edgerecon.tasks.render.session import freeze_session

        freeze_session(frozen, frozen.parent, 0)


class _ExactSegmenter:
    """A person segmenter that knows the renderer's exact actor silhouettes (ray cast on the scene's
    meshes), keyed by the frame's bytes: the `PersonSegmenter` interface with a model that sees box-shaped
    actors, which the shipped selfie model does not."""

    name = "exact silhouettes (test)"

    def __init__(self, masks: dict[bytes, np.ndarray]) -> None:
        self._masks = masks

    def masks(self, image_bgr: np.ndarray) -> np.ndarray:
        return self._masks.get(np.ascontiguousarray(image_bgr).tobytes(), np.zeros(image_bgr.shape[:2], bool))


def _exact_masks(session: CaptureSession, t: float) -> dict[bytes, np.ndarray]:
    """The exact actor silhouettes of timestamp 1's frames (all alike in a frozen scene), keyed by the
    frame's bytes."""
    from sessionkit import exact_actor_masks

    task = session.task(1, 1.0)
    masks, _ = exact_actor_masks(task.cameras, "walk", t)
    return {np.ascontiguousarray(task.images[c]).tobytes(): m for c, m in masks.items()}


def test_a_person_segmenter_puts_the_still_actor_in_the_hull(frozen, tmp_path):
    """Masks that need no motion (issue 20): with a segmenter that sees the actor, the frozen surround
    scene's actor is carved as a hull of its own (`still_hull`) beside the static scene."""
    import open3d as o3d
    from edgerecon.tasks.recon import person_masks as pm
    from scipy.spatial import cKDTree

    session = CaptureSession.open(frozen)
    if len(session.cameras) != 4:
        pytest.skip("the arc reconstructs with stereo, its background keeps the still actor")
    pm.set_segmenter(_ExactSegmenter(_exact_masks(session, 2 / 1.0)))  # frozen at timestamp 2, 1 fps
    try:
        rec = reconstruct_task(session, 1, 1.0, tmp_path, backend="cpu", config=RECON_PRESETS["fast"])
    finally:
        pm.set_segmenter(None)
    assert rec.status == "ok" and rec.details["method"] == "hull", rec.reason
    assert rec.details["silhouettes"]["sources"] == ["motion", _ExactSegmenter.name]
    assert rec.details["still_hull"]["surface"] > 100
    cloud = np.asarray(o3d.io.read_point_cloud(str(rec.cloud)).points)
    actor = np.asarray(o3d.io.read_point_cloud(str(frozen.parent / "gt_actors" / "000001.ply")).points)
    near, _ = cKDTree(cloud).query(actor, k=1)
    assert float(np.mean(near < 0.05)) > 0.8, float(np.mean(near < 0.05))


def test_free_space_counts_the_views_that_see_through_a_point():
    """`stereo.see_through_count`: a view whose depth map holds a surface beyond a point sees through it
    (the point floats in the room); one whose surface is at the point, or that has no depth there, does
    not."""
    from edgerecon.tasks.recon.stereo import DepthView, see_through_count, support_count

    K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 50.0], [0.0, 0.0, 1.0]])
    wall = np.full((101, 101), 5.0)
    empty = np.full((101, 101), np.nan)
    views = [DepthView(K, np.eye(3), np.zeros(3), wall), DepthView(K, np.eye(3), np.zeros(3), empty)]
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 5.0], [0.0, 0.0, 5.4]])  # floating, on the wall, behind it
    assert see_through_count(pts, views, 0.05).tolist() == [1, 0, 0]
    assert support_count(pts, views, 0.05).tolist() == [0, 1, 0]
