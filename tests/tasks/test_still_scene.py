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


def test_frozen_copy_is_the_same_frame_everywhere(frozen):
    from edgerecon.tasks.capture.session import CaptureSession

    session = CaptureSession.open(frozen)
    cam = session.camera_ids[0]
    a, b = session.frame(cam, 0, 1.0), session.frame(cam, 2, 1.0)
    assert np.array_equal(a, b)
    with pytest.raises(FileExistsError):
        from edgerecon.tasks.render.session import freeze_session

        freeze_session(frozen, frozen.parent, 0)
