"""The demo renderer: determinism, exact ground truth, motion, the rig, and the session it writes."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
from edgerecon.tasks.capture.session import CaptureSession
from edgerecon.tasks.render.scene import actors_mesh
from edgerecon.tasks.render.session import SCENARIOS, render_session, scene_at
from scipy.spatial import cKDTree

TINY = {"width": 160, "height": 90}


def _ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    pc = o3d.io.read_point_cloud(str(path))
    return np.asarray(pc.points), np.rint(np.asarray(pc.colors) * 255).astype(int)


def _cast(mesh, cam, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Independent re-cast through pixel coordinates with the manifest's K, R, t: hit points, depths."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles))
    d = np.linalg.solve(cam.K, np.stack([u, v, np.ones_like(u)]))  # camera frame, z = 1
    d_world = (cam.R.T @ d).T
    rays = np.hstack([np.tile(cam.center, (len(u), 1)), d_world]).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    return cam.center + t_hit[:, None] * d_world, t_hit


@pytest.fixture(scope="module")
def walk(tmp_path_factory) -> Path:
    return render_session("walk", tmp_path_factory.mktemp("walk"), timestamps=21, **TINY)


@pytest.fixture(scope="module")
def exact(tmp_path_factory) -> Path:
    """Handshake with every hit kept in the ground truth (gt_voxel = 0)."""
    return render_session(
        "handshake", tmp_path_factory.mktemp("exact"), timestamps=3, fps=2.0, gt_voxel=0.0, **TINY
    )


def test_unknown_scenario_names_the_valid_ones(tmp_path):
    with pytest.raises(ValueError, match="pickup, walk, handshake"):
        render_session("dance", tmp_path)
    assert SCENARIOS == ("pickup", "walk", "handshake")


@pytest.mark.parametrize(
    ("option", "match"),
    [({"spacing_deg": 40.0}, "outside the room"), ({"timestamps": 0}, "timestamps"), ({"fps": 0.0}, "fps")],
)
def test_bad_options_are_named(tmp_path, option, match):
    with pytest.raises(ValueError, match=match):
        render_session("walk", tmp_path / "x", **{**TINY, **option})
    assert not (tmp_path / "x").exists()


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    a = render_session("pickup", tmp_path / "a", timestamps=2, cameras=3, **TINY).parent
    b = render_session("pickup", tmp_path / "b", timestamps=2, cameras=3, **TINY).parent
    c = render_session("pickup", tmp_path / "c", timestamps=2, cameras=3, seed=1, **TINY).parent
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.suffix in (".bmp", ".ply"))
    assert len(files) == 3 * 2 + 2 * 2  # frames, gt and gt_actors
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    differ = [rel for rel in files if (a / rel).read_bytes() != (c / rel).read_bytes()]
    assert len(differ) == len(files)  # a new seed re-textures every frame and every cloud


def test_second_call_reuses_the_render_until_a_parameter_changes(tmp_path):
    manifest = render_session("walk", tmp_path, timestamps=2, cameras=2, **TINY)
    frame = tmp_path / "frames" / "cam0" / "000001.bmp"
    stamp = frame.stat().st_mtime_ns
    assert render_session("walk", tmp_path, timestamps=2, cameras=2, **TINY) == manifest
    assert frame.stat().st_mtime_ns == stamp
    render_session("walk", tmp_path, timestamps=3, cameras=2, **TINY)
    assert len(CaptureSession.open(tmp_path).timestamps) == 3
    assert json.loads((tmp_path / "render.json").read_text())["params"]["timestamps"] == 3
    render_session("walk", tmp_path, timestamps=3, cameras=2, overwrite=True, **TINY)
    assert (tmp_path / "frames" / "cam0" / "000001.bmp").stat().st_mtime_ns != stamp


def test_refuses_to_clobber_a_session_it_did_not_render(tmp_path):
    (tmp_path / "session.toml").write_text('name = "mine"\n')
    with pytest.raises(FileExistsError, match="overwrite"):
        render_session("walk", tmp_path, timestamps=1, cameras=1, **TINY)
    assert (tmp_path / "session.toml").read_text() == 'name = "mine"\n'


def test_capture_session_reads_the_render(walk):
    s = CaptureSession.open(walk.parent)
    assert s.name == "walk" and s.fps == 25.0 and s.timestamps == list(range(21))
    assert s.camera_ids == [f"cam{k}" for k in range(5)]
    task = s.task(20, r=0.5)
    for cid, img in task.images.items():
        assert img.shape == (task.cameras[cid].height, task.cameras[cid].width, 3) == (45, 80, 3)
    assert s.reference is not None and s.reference.kind == "rendered"
    assert all(s.reference.cloud(ts).is_file() for ts in s.timestamps)
    lo, hi = s.scene.depth_range
    pts = _ply(s.reference.cloud(0))[0]
    for cam in s.cameras:  # what a camera sees of the ground truth lies within the depth range
        uv, z = cam.project(pts)
        seen = (z > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < 159.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < 89.5)
        assert lo <= z[seen].min() and z[seen].max() <= hi


def test_every_pixel_is_in_the_ground_truth_at_its_pixel_with_its_colour(exact):
    """With gt_voxel = 0 the cloud is the union of every camera's hits: each pixel of each camera has
    a point that projects through the manifest's camera onto that pixel's centre with that colour."""
    s = CaptureSession.open(exact.parent)
    ts = 2  # t = 1 s: both actors in view
    pts, rgb = _ply(s.reference.cloud(ts))
    n_pix = 160 * 90
    assert pts.shape[0] == len(s.cameras) * n_pix
    for cam in s.cameras:
        img = s.frame(cam.id, ts)[:, :, ::-1].astype(int)
        uv, z = cam.project(pts)
        px = np.rint(uv)
        inside = (z > 0) & (px[:, 0] >= 0) & (px[:, 0] < 160) & (px[:, 1] >= 0) & (px[:, 1] < 90)
        centred = inside & (np.abs(uv - px).max(axis=1) < 0.02)
        col, row = px[centred, 0].astype(int), px[centred, 1].astype(int)
        same = (rgb[centred] == img[row, col]).all(axis=1)
        seen = np.zeros((90, 160), bool)
        seen[row[same], col[same]] = True
        assert seen.mean() > 0.999, (cam.id, seen.mean())


def test_ground_truth_is_the_exact_geometry_seen_by_recasting(exact):
    """Re-cast rays through the manifest's cameras against the scene posed at t: every hit has a
    ground-truth point within 0.1 mm, and no ground-truth point floats in front of a surface."""
    s = CaptureSession.open(exact.parent)
    ts = 2
    mesh = scene_at("handshake", ts / s.fps, seed=0)
    pts, _ = _ply(s.reference.cloud(ts))
    tree = cKDTree(pts)
    cam = s.cameras[1]
    vv, uu = np.mgrid[0:90:3, 0:160:3].astype(np.float64)
    hit, _ = _cast(mesh, cam, uu.ravel(), vv.ravel())
    uv, _ = cam.project(hit)
    np.testing.assert_allclose(uv, np.stack([uu.ravel(), vv.ravel()], 1), atol=0.5)
    assert tree.query(hit)[0].max() < 1e-4
    # Every GT point is on the first surface along the ray of any camera or behind it (occluded).
    uv, z = cam.project(pts)
    ok = (z > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < 159.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < 89.5)
    _, t_hit = _cast(mesh, cam, uv[ok, 0], uv[ok, 1])
    assert (t_hit <= z[ok] + 1e-3).all()  # never behind the first surface: ...
    visible = np.abs(t_hit - z[ok]) < 1e-3
    assert visible.mean() > 0.3  # ... and a good share of them is that first surface


def test_default_ground_truth_covers_what_the_cameras_see(walk):
    s = CaptureSession.open(walk.parent)
    voxel = json.loads((walk.parent / "render.json").read_text())["params"]["gt_voxel"]
    for ts in (0, 20):
        tree = cKDTree(_ply(s.reference.cloud(ts))[0])
        mesh = scene_at("walk", ts / s.fps)
        for cam in s.cameras[::2]:
            vv, uu = np.mgrid[0:90:2, 0:160:2].astype(np.float64)
            hit, _ = _cast(mesh, cam, uu.ravel(), vv.ravel())
            assert tree.query(hit)[0].max() < voxel * np.sqrt(3) + 1e-4


def test_the_walker_moves_and_the_room_does_not(walk):
    s = CaptureSession.open(walk.parent)
    for cam in s.cameras:
        a, b = s.frame(cam.id, 0).astype(int), s.frame(cam.id, 20).astype(int)
        changed = np.abs(a - b).max(axis=2) > 0
        region = np.zeros((90, 160), bool)
        for t in (0.0, 20 / s.fps):
            uv, _ = cam.project(actors_mesh("walk", t, 0).vertices)
            u0, v0 = np.clip(np.floor(uv.min(0)).astype(int) - 1, 0, None)
            u1, v1 = np.ceil(uv.max(0)).astype(int) + 2
            region[v0:v1, u0:u1] = True
        assert changed.sum() > 200, cam.id  # the actor covers hundreds of pixels
        assert not changed[~region].any(), cam.id  # outside the actor's boxes: identical pixels


def test_motion_depends_on_time_not_on_frame_rate(tmp_path):
    a = render_session("walk", tmp_path / "a", timestamps=6, fps=25.0, cameras=2, **TINY).parent
    b = render_session("walk", tmp_path / "b", timestamps=11, fps=50.0, cameras=2, **TINY).parent
    for cam in ("cam0", "cam1"):
        assert (a / "frames" / cam / "000005.bmp").read_bytes() == (
            b / "frames" / cam / "000010.bmp"
        ).read_bytes()
    assert (a / "frames" / "cam0" / "000005.bmp").read_bytes() != (
        b / "frames" / "cam0" / "000005.bmp"
    ).read_bytes()


@pytest.mark.parametrize("spacing", [20.0, 12.5])
def test_rig_is_an_arc_of_cameras_spacing_apart_looking_at_the_action(tmp_path, spacing):
    s = CaptureSession.open(render_session("walk", tmp_path, timestamps=1, spacing_deg=spacing, **TINY))
    axes = np.array([c.optical_axis for c in s.cameras])
    angles = np.degrees(np.arccos(np.clip((axes[1:] * axes[:-1]).sum(1), -1, 1)))
    np.testing.assert_allclose(angles, spacing, atol=0.5)
    centres = np.array([c.center for c in s.cameras])
    # The optical axes pass within 5 cm of one point 3-4 m in front of every camera.
    A = sum(np.eye(3) - np.outer(a, a) for a in axes)
    b = sum((np.eye(3) - np.outer(a, a)) @ c for a, c in zip(axes, centres, strict=True))
    meet = np.linalg.solve(A, b)
    for a, c in zip(axes, centres, strict=True):
        along = (meet - c) @ a
        assert 3.0 < along < 4.0
        assert np.linalg.norm(meet - c - along * a) < 0.05
    # Image size matches the calibration (CaptureSession.frame checks it on every read).
    assert cv2.imread(str(tmp_path / "frames" / "cam0" / "000000.bmp")).shape == (90, 160, 3)


def test_cli_renders_and_reports(tmp_path):
    from edgerecon.flows.cli import app
    from typer.testing import CliRunner

    runner = CliRunner()
    res = runner.invoke(
        app,
        [
            "render",
            "handshake",
            str(tmp_path),
            "--cameras",
            "2",
            "--timestamps",
            "2",
            "--width",
            "160",
            "--height",
            "90",
            "--spacing",
            "25",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "session.toml" in res.output and "2 cameras x 2 timestamps" in res.output
    assert len(CaptureSession.open(tmp_path).cameras) == 2
    # the frame names printed are the files written
    assert "cam0..cam1/000000.bmp .. 000001.bmp" in res.output and ".png" not in res.output
    assert (tmp_path / "frames" / "cam1" / "000001.bmp").is_file()
    bad = runner.invoke(app, ["render", "dance", str(tmp_path / "x")])
    assert bad.exit_code != 0 and "handshake" in bad.output


def test_surround_rig_takes_any_camera_count_inside_the_room():
    """The surround layout ignores the arc's spacing: 5 cameras (and any other count) stand evenly around
    the action centre, nearer where the room's back wall is nearer, all inside the room and looking at it."""
    from edgerecon.tasks.render.scene import ACTION_CENTRE, ROOM_MAX, ROOM_MIN
    from edgerecon.tasks.render.session import RenderParams, rig_cameras

    RenderParams("walk", cameras=5, layout="surround", spacing_deg=72.0).check()  # the CLI's default arc
    for n in (3, 5, 7, 12):
        cams = rig_cameras(n, 160, 90, 20.0, layout="surround")
        centres = np.array([c.center for c in cams])
        assert np.all(centres > ROOM_MIN) and np.all(centres < ROOM_MAX), (n, centres)
        az = np.degrees(np.arctan2(centres[:, 0], centres[:, 2] - ACTION_CENTRE[2])) % 360
        np.testing.assert_allclose(np.diff(az) % 360, 360 / n, atol=1e-6)  # evenly around
        for c in cams:  # each looks at the action centre
            ahead = c.R[2] @ (ACTION_CENTRE - c.center) / np.linalg.norm(ACTION_CENTRE - c.center)
            assert ahead > 0.999
    with pytest.raises(ValueError, match="less spacing"):  # an arc still refuses what leaves the room
        rig_cameras(9, 160, 90, 40.0, layout="arc")


def test_two_renders_of_the_same_session_at_once_leave_one_complete_session(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    out = tmp_path / "shared"
    with ThreadPoolExecutor(2) as pool:
        futures = [
            pool.submit(render_session, "walk", out, timestamps=2, cameras=2, **TINY) for _ in range(2)
        ]
        manifests = [f.result() for f in futures]
    assert manifests[0] == manifests[1] == out / "session.toml"
    assert CaptureSession.open(out).timestamps == [0, 1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shared"]  # no temporary folder left behind


def test_threaded_colouring_gives_the_same_pixels_as_one_chunk():
    from edgerecon.tasks.render.session import cast, colour_hits, rig_cameras
    from edgerecon.tasks.render.texture import Texture

    cam = rig_cameras(1, 160, 90, 20.0)[0]
    vv, uu = np.mgrid[0:90, 0:160].astype(np.float64)
    hits = cast(scene_at("pickup", 0.5), cam, uu, vv)
    texture = Texture.from_seed(3, footprint=0.02)
    one = colour_hits(texture, hits)
    many = colour_hits(texture, hits, chunk=1000)
    np.testing.assert_array_equal(one, many)
    assert one.std(axis=0).min() > 0.05  # textured, not flat


def test_png_frames_hold_the_same_pixels_and_still_read(tmp_path):
    """BMP (the default, fastest to decode) and PNG are both lossless; a PNG render (as older renderers
    wrote) reads through the manifest like any other."""
    a = render_session("handshake", tmp_path / "bmp", timestamps=2, cameras=2, **TINY)
    b = render_session("handshake", tmp_path / "png", timestamps=2, cameras=2, frame_format="png", **TINY)
    assert sorted(p.name for p in (b.parent / "frames" / "cam1").iterdir()) == ["000000.png", "000001.png"]
    assert sorted(p.name for p in (a.parent / "frames" / "cam1").iterdir()) == ["000000.bmp", "000001.bmp"]
    sa, sb = CaptureSession.open(a), CaptureSession.open(b)
    for cam in sa.camera_ids:
        for ts in sa.timestamps:
            np.testing.assert_array_equal(sa.frame(cam, ts), sb.frame(cam, ts))
    # The same render again is recognised whatever its format; another format renders anew.
    again = render_session("handshake", tmp_path / "png", timestamps=2, cameras=2, frame_format="png", **TINY)
    assert again == b
    with pytest.raises(ValueError, match="frame_format"):
        render_session("walk", tmp_path / "x", timestamps=1, frame_format="jpg", **TINY)
