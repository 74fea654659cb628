"""The capture volume from the rig (issue 20): what three cameras see above the floor holds a person off the
axes' meeting point, a session can set its own, and a hull the volume cuts says so once, naming the face,
the cameras and how far to grow it."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from edgerecon.tasks.capture.layouts import floor_face, rig_box
from edgerecon.tasks.capture.session import CaptureSession
from edgerecon.tasks.recon.hull import visual_hull
from edgerecon.tasks.recon.rig import boundary_warning, rig_geometry
from sessionkit import exact_actor_masks

FPS = 1.0  # the walker crosses the room over the session: off the meeting point by up to 1.3 m


@pytest.fixture(scope="module")
def surround(tmp_path_factory) -> Path:
    from edgerecon.tasks.render.session import render_session

    out = tmp_path_factory.mktemp("volume")
    return render_session(
        "walk", out / "session", cameras=4, timestamps=12, width=320, height=180, fps=FPS, layout="surround"
    )


def _with_scene(manifest: Path, name: str, scene: str) -> CaptureSession:
    """The rendered session with its [scene] table replaced by `scene` (a sibling manifest: same frames)."""
    text = manifest.read_text()
    text = text[: text.index("[scene]")] + scene
    path = manifest.with_name(name)
    path.write_text(text)
    return CaptureSession.open(path)


def _actors(manifest: Path, timestamps: list[int]) -> np.ndarray:
    import open3d as o3d

    clouds = [
        o3d.io.read_point_cloud(str(manifest.parent / "gt_actors" / f"{ts:06d}.ply")) for ts in timestamps
    ]
    return np.concatenate([np.asarray(c.points) for c in clouds])


def _inside(X: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    lo, hi = np.asarray(box[0]), np.asarray(box[1])
    return np.all((lo <= X) & (hi >= X), axis=1)


def _volume(x_max: float) -> str:
    """A [scene] table that sets the capture volume: the rendered room's floor, cut at x = `x_max`."""
    return f"[scene]\nvolume_min = [-1.9, 0.0, -1.9]\nvolume_max = [{x_max:.3f}, 1.9, 1.9]\n"


def _exact_silhouettes(task, ts: float) -> dict[str, np.ndarray]:
    """Per camera, the pixels where the actors are nearer than the room (ray cast on the scene meshes)."""
    return exact_actor_masks(task.cameras, "walk", ts / FPS)[0]


def test_the_volume_from_the_rig_holds_an_actor_off_the_meeting_point(surround):
    session = _with_scene(surround, "no-room.toml", "[scene]\n")  # as a real capture: no room box
    actors = _actors(surround, session.timestamps)
    rig = rig_geometry(session.cameras, session.scene)
    # A fixed 2 m box on the floor around where the axes meet (the layouts' former rule) cuts the walker.
    centre = rig.centre
    fixed = (np.array([centre[0] - 1, 0.0, centre[2] - 1]), np.array([centre[0] + 1, 2.0, centre[2] + 1]))
    assert not _inside(actors, fixed).all()
    assert rig.volume_source == "seen around the axes' meeting point"
    assert _inside(actors, rig.volume).all(), (actors.min(0), actors.max(0), rig.volume)
    # The layouts' rule: what three cameras see from the floor (y = 0, the rendered room's y is up) to a
    # person's reach holds every actor point too, and the rig's volume inside it as well.
    assert floor_face(session.cameras) == "-y" and rig.floor == "-y"
    lo, hi = rig_box(session.cameras, surround, floor=0.0)
    assert lo[1] == 0.0 and _inside(actors, (lo, hi)).all(), (actors.min(0), actors.max(0), lo, hi)
    boxed = _with_scene(surround, "rig-box.toml", f"[scene]\nbbox_min = {lo}\nbbox_max = {hi}\n")
    assert _inside(actors, rig_geometry(boxed.cameras, boxed.scene).volume).all()


def test_a_volume_too_small_is_reported_once_with_the_face_cameras_and_growth(surround):
    ts = 0
    x_cut = float(np.median(_actors(surround, [ts])[:, 0]))  # through the walker: +x cuts off its half
    small = _with_scene(surround, "small.toml", _volume(x_cut))
    rig = rig_geometry(small.cameras, small.scene)
    assert rig.volume_source == "session.toml" and rig.volume[1][0] == pytest.approx(x_cut, abs=1e-3)
    # Another volume in the same process: the rig's cache tells it from the first.
    wider = _with_scene(surround, "wider.toml", _volume(x_cut + 0.5))
    assert rig_geometry(wider.cameras, wider.scene).volume[1][0] == pytest.approx(x_cut + 0.5, abs=1e-3)
    task = small.task(ts, 1.0)
    hull = visual_hull(task.images, task.cameras, _exact_silhouettes(task, ts), rig.volume)
    touched = hull.stats["boundary"]
    assert set(touched) <= {"+x", "-y"}, touched  # the cut, and the floor under the feet
    cut = touched["+x"]
    assert cut["voxels"] > 50 and cut["cameras"] and cut["beyond_m"] > 0.1 and cut["seen_beyond"] > 0.5, cut
    line = boundary_warning(hull.stats, rig)
    assert line is not None and "+x face" in line and "-y" not in line, line
    assert re.search(r"in the views of cam\d", line) and "grow volume_max x by at least" in line, line
    # Following it, the walker fits: the volume_max it suggests reaches past the actor along x.
    suggested = re.search(r"volume_max = \[([-\d.]+),", line)
    assert suggested is not None and float(suggested.group(1)) >= _actors(surround, [ts])[:, 0].max(), line
    assert boundary_warning(hull.stats, rig) is None  # once per session (rig key) and face


def test_the_task_record_names_the_face_its_volume_cuts(surround, tmp_path):
    from edgerecon.tasks.recon.reconstruct import RECON_PRESETS, reconstruct_task

    ts = 5
    x_cut = float(np.median(_actors(surround, [ts])[:, 0]))
    session = _with_scene(surround, "cut.toml", _volume(x_cut))
    rec = reconstruct_task(session, ts, 1.0, tmp_path, backend="cpu", config=RECON_PRESETS["fast"])
    assert rec.status == "ok" and rec.details["method"] == "hull", rec.reason
    assert rec.details["rig"]["volume_source"] == "session.toml" and rec.details["rig"]["floor"] == "-y"
    cut = rec.details["hull"]["boundary"]["+x"]
    assert cut["voxels"] > 0 and cut["cameras"], rec.details["hull"]


def test_a_hull_inside_its_volume_warns_of_nothing(surround):
    session = _with_scene(surround, "room-only.toml", "[scene]\n")
    rig = rig_geometry(session.cameras, session.scene)
    task = session.task(5, 0.5)
    hull = visual_hull(task.images, task.cameras, _exact_silhouettes(task, 5), rig.volume)
    assert set(hull.stats["boundary"]) <= {"-y"}, hull.stats["boundary"]  # feet on the floor only
    assert boundary_warning(hull.stats, rig) is None


@pytest.mark.shared_data
def test_pose2sim_volume_is_what_three_cameras_see_above_the_floor(pose2sim):
    session = CaptureSession.open(pose2sim)
    rig = rig_geometry(session.cameras, session.scene)
    lo, hi = rig.volume
    # The former fixed 2 x 2 x 2 m box on the floor around where the axes meet lies inside it.
    old_lo = np.array([rig.centre[0] - 1.0, rig.centre[1] - 1.0, 0.0])
    old_hi = np.array([rig.centre[0] + 1.0, rig.centre[1] + 1.0, 2.0])
    assert np.all(lo <= old_lo) and np.all(hi >= old_hi), (lo, hi)
    assert lo[2] == 0.0 and rig.floor == "-z"
    np.testing.assert_allclose(hi - lo, [4.47, 3.08, 2.4], atol=0.1)
    # Every grid point the box leaves out is seen by fewer than three cameras.
    from edgerecon.tasks.recon.rig import seen_count

    axes = [np.linspace(a - 1.0, b + 1.0, 25) for a, b in zip(lo, hi, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    grid = grid[(grid[:, 2] >= 0.0) & (grid[:, 2] <= 2.4)]
    assert np.all(seen_count(session.cameras, grid[~_inside(grid, rig.volume)]) < 3)
