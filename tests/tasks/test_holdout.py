"""The held-out-view score (tasks/recon/holdout.py) on scenes whose answer is known: a textured sphere
rendered by
exact ray-sphere intersection (not by the splatting under test), and a rendered session whose actors'
meshes give their exact geometry."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from edgerecon.tasks.capture.camera import Camera
from edgerecon.tasks.recon.holdout import (
    EVAL_RATIO,
    HOLDOUT_NPZ,
    ViewScore,
    eval_view,
    holdout_camera,
    in_silhouettes,
    read_holdout,
    score_view,
    window_proxy,
    write_holdout,
)

RADIUS = 0.5  # metres: the sphere, centred at the origin
DISTANCE = 3.0  # camera centre to sphere centre
VOXEL = 0.015  # spacing of the sphere's points


def _texture(p: np.ndarray) -> np.ndarray:
    """A smooth colour of each surface point (N, 3) -> BGR uint8 (N, 3), view independent."""
    d = p / np.linalg.norm(p, axis=1, keepdims=True)
    c = np.stack(
        [
            128 + 90 * np.sin(3.0 * d[:, 0] + 1.0),
            128 + 90 * np.sin(2.5 * d[:, 1] - 0.5),
            128 + 90 * np.cos(2.0 * d[:, 2] + 2.0 * d[:, 0]),
        ],
        axis=1,
    )
    return np.clip(np.rint(c), 0, 255).astype(np.uint8)


def _camera(cid: str = "c0", yaw_deg: float = 20.0, size: tuple[int, int] = (320, 240)) -> Camera:
    """A camera DISTANCE from the origin, looking at it, turned `yaw_deg` about the vertical (y) axis."""
    w, h = size
    a = np.radians(yaw_deg)
    centre = np.array([DISTANCE * np.sin(a), -0.3, -DISTANCE * np.cos(a)])
    z = -centre / np.linalg.norm(centre)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    K = np.array([[300.0, 0.0, (w - 1) / 2 + 3.0], [0.0, 300.0, (h - 1) / 2 - 2.0], [0.0, 0.0, 1.0]])
    return Camera(cid, K, np.zeros(5), R, -R @ centre, w, h)


def _ray_traced(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """The sphere's exact view: per pixel centre, the ray's first hit on the sphere (analytic), giving the
    silhouette (H, W) bool and the image (H, W, 3) (a grey background outside)."""
    vv, uu = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
    pix = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=1)
    d = (pix @ np.linalg.inv(cam.K).T) @ cam.R  # ray directions in the world frame
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = cam.center
    b = d @ o
    disc = b * b - (o @ o - RADIUS**2)
    hit = disc >= 0
    s = -b[hit] - np.sqrt(disc[hit])
    image = np.full((uu.size, 3), 60, np.uint8)
    image[hit] = _texture(o + s[:, None] * d[hit])
    return hit.reshape(cam.height, cam.width), image.reshape(cam.height, cam.width, 3)


def _sphere_points(radius: float = RADIUS, spacing: float = VOXEL) -> np.ndarray:
    """Points on a sphere about `spacing` apart (a Fibonacci lattice)."""
    n = int(4 * np.pi * radius**2 / spacing**2)
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    theta = np.pi * (1 + 5**0.5) * k
    return radius * np.stack([np.cos(theta) * np.sin(phi), np.cos(phi), np.sin(theta) * np.sin(phi)], axis=1)


@pytest.fixture(scope="module")
def view() -> tuple[Camera, np.ndarray, np.ndarray]:
    cam = _camera()
    mask, image = _ray_traced(cam)
    return cam, image, mask


def test_the_exact_cloud_scores_iou_near_one_and_a_small_photometric_error(view):
    cam, image, mask = view
    pts = _sphere_points()
    s = score_view(pts, _texture(pts), cam, image, mask, voxel=VOXEL)
    assert isinstance(s, ViewScore) and s.camera == cam.id
    assert s.iou > 0.93, s
    assert s.precision > 0.93 and s.recall > 0.98, s  # a closed surface: no holes in the silhouette
    assert s.photometric < 0.03, s
    assert s.proxy == s.consistent > 0.95, s  # the rule: the photo-consistent share of the rendered pixels
    assert s.rendered_px > 0 and s.mask_px == int(mask.sum()) and s.points == len(pts)
    assert ViewScore.from_dict(json.loads(json.dumps(s.to_dict()))) == s


def test_a_shifted_or_scaled_cloud_scores_lower_the_larger_its_error(view):
    cam, image, mask = view
    pts = _sphere_points()
    col = _texture(pts)
    shifts = [0.0, 0.03, 0.08, 0.15, 0.3, 0.6, 1.3]
    moved = [pts + np.array([s, 0.05 * s, 0.0]) for s in shifts]
    by_shift = [score_view(p, col, cam, image, mask, voxel=VOXEL) for p in moved]
    scales = [1.0, 1.05, 1.15, 1.3, 1.6]
    by_scale = [score_view(pts * k, col, cam, image, mask, voxel=VOXEL) for k in scales]
    shrink = [1.0, 0.9, 0.75, 0.5]
    by_shrink = [score_view(pts * k, col, cam, image, mask, voxel=VOXEL) for k in shrink]
    for scores in (by_shift, by_scale, by_shrink):
        iou = [s.iou for s in scores]
        assert all(a > b for a, b in itertools.pairwise(iou)), iou
    # the proxy needs no mask: points off the surface land on pixels that show something else
    near = [s.proxy for s in by_shift[:5]]  # up to 0.3 m: the cloud still overlaps the sphere
    scaled = [s.proxy for s in by_scale]
    assert all(a > b for a, b in itertools.pairwise(near)) and near[-1] < 0.05, near
    assert all(a > b for a, b in itertools.pairwise(scaled)), scaled
    # a shrunken sphere covers less of the view, which only the silhouette sees (the recall: documented)
    assert all(a > b for a, b in itertools.pairwise([s.recall for s in by_shrink]))
    # a shift leaves the silhouette's size but moves the colours: the photometric error grows with it
    assert by_shift[2].photometric > 2 * by_shift[0].photometric, [s.photometric for s in by_shift]
    # entirely beside the sphere the silhouette says 0; the colours only match the grey background by chance
    assert by_shift[-1].iou == 0.0 and by_shift[-1].proxy < 0.3 * by_shift[0].proxy


def test_wrong_colours_raise_the_photometric_error_but_not_the_iou(view):
    cam, image, mask = view
    pts = _sphere_points()
    right = score_view(pts, _texture(pts), cam, image, mask, voxel=VOXEL)
    wrong = score_view(pts, 255 - _texture(pts), cam, image, mask, voxel=VOXEL)
    grey = score_view(pts, np.full((len(pts), 3), 128, np.uint8), cam, image, mask, voxel=VOXEL)
    assert wrong.iou == right.iou and grey.iou == right.iou
    assert wrong.photometric > grey.photometric > right.photometric + 0.1, (right, grey, wrong)
    assert max(wrong.proxy, grey.proxy) < 0.1 < 0.9 < right.proxy  # a colour that is not the view's fails


def test_occluded_points_do_not_paint_over_the_front_surface(view):
    cam, image, mask = view
    pts = _sphere_points()
    core = _sphere_points(0.8 * RADIUS)  # inside the sphere, wrongly coloured: hidden by the z-buffer
    both = np.concatenate([pts, core])
    col = np.concatenate([_texture(pts), np.zeros((len(core), 3), np.uint8)])
    front = score_view(pts, _texture(pts), cam, image, mask, voxel=VOXEL)
    s = score_view(both, col, cam, image, mask, voxel=VOXEL)
    assert s.iou == front.iou
    assert s.photometric == pytest.approx(front.photometric, abs=0.005)


def test_an_empty_or_invisible_cloud_scores_zero(view):
    cam, image, mask = view
    empty = score_view(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), cam, image, mask, voxel=VOXEL)
    assert (empty.iou, empty.proxy, empty.precision, empty.recall, empty.rendered_px) == (0, 0, 0, 0, 0)
    behind = score_view(
        _sphere_points() - 2 * cam.optical_axis * DISTANCE,
        _texture(_sphere_points()),
        cam,
        image,
        mask,
        voxel=VOXEL,
    )
    assert behind.rendered_px == 0 and behind.proxy == 0.0
    with pytest.raises(ValueError, match="voxel"):
        score_view(_sphere_points(), _texture(_sphere_points()), cam, image, mask, voxel=0.0)
    with pytest.raises(ValueError, match="camera is 320x240"):
        score_view(_sphere_points(), _texture(_sphere_points()), cam, image[:10], mask[:10], voxel=VOXEL)


def test_in_silhouettes_keeps_the_foreground_and_drops_the_room_around_it():
    cams = {c.id: c for c in (_camera("a", -25.0), _camera("b", 0.0), _camera("c", 30.0))}
    masks = {cid: _ray_traced(c)[0] for cid, c in cams.items()}
    sphere = _sphere_points()
    # a wall 1 m behind the sphere, seen around it: what stereo inside dilated masks brings along
    g = np.linspace(-1.5, 1.5, 120)
    wall = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    wall = np.concatenate([wall, np.full((len(wall), 1), 1.5)], axis=1)
    keep = in_silhouettes(np.concatenate([sphere, wall]), cams, masks)
    assert keep[: len(sphere)].mean() > 0.99
    # wall points only survive straight behind the sphere in every view: a sliver of the wall
    assert keep[len(sphere) :].mean() < 0.05
    one_view = in_silhouettes(wall, {"b": cams["b"]}, {"b": masks["b"]})
    assert one_view.mean() > keep[len(sphere) :].mean()  # fewer views carve less
    lenient = in_silhouettes(wall, cams, masks, max_misses=1)
    assert lenient.sum() >= keep[len(sphere) :].sum()
    with pytest.raises(ValueError, match="camera is 320x240"):
        in_silhouettes(sphere, cams, {"a": masks["a"][:10]})


def test_holdout_camera_rotates_over_every_camera():
    ids = ["cam03", "cam01", "cam04", "cam02"]
    picked = [holdout_camera(t, ids) for t in range(8)]
    assert picked[:4] == sorted(ids) and picked[4:] == picked[:4]
    assert holdout_camera(6, ids) == holdout_camera(2, tuple(reversed(ids)))  # order of ids is irrelevant
    with pytest.raises(ValueError, match="no camera"):
        holdout_camera(0, [])


def test_holdout_file_round_trip(tmp_path):
    pts = _sphere_points().astype(np.float32)
    write_holdout(tmp_path / HOLDOUT_NPZ, pts, _texture(pts), "cam02", 0.02)
    h = read_holdout(tmp_path)
    assert h.camera == "cam02" and h.voxel == 0.02 and h.xyz.dtype == np.float32 and h.bgr.dtype == np.uint8
    np.testing.assert_array_equal(h.xyz, pts)
    with pytest.raises(FileNotFoundError, match="holdout"):
        read_holdout(tmp_path / "nowhere")


# ---------------------------------------------------------------------------------------------- rendered
# The whole walk (out to the stool, seated, back) in 13 frames: the walker leaves the median background
# while walking (timestamps 0-1 and 11-12) and is far from where it sits (timestamp 6).
FPS = 1.0
ACTOR_VOXEL = 0.02
# Rendered frames are noise free: a low threshold keeps the parts of the walker whose texture is close to
# the wall's behind it (the default 25 grey levels, meant for camera noise, loses a third of its pixels).
THRESHOLD = 8.0


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.render.session import render_session

    root = tmp_path_factory.mktemp("holdout-walk")
    manifest = render_session("walk", root / "s", cameras=3, timestamps=13, width=480, height=270, fps=FPS)
    return CaptureSession.open(manifest), root


def _actor_points(ts: int) -> tuple[np.ndarray, np.ndarray]:
    """Points on the walker's exact surface at timestamp ts (its meshes, sampled by area), grey."""
    from edgerecon.tasks.render.scene import actors_mesh

    m = actors_mesh("walk", ts / FPS, 0)
    tri = m.vertices[m.triangles.astype(np.int64)]  # (M, 3 corners, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(ts)
    n = int(4 * area.sum() / ACTOR_VOXEL**2)
    pick = rng.choice(len(tri), n, p=area / area.sum())
    a, b = rng.random((2, n, 1))
    flip = a + b > 1  # fold the unit square onto the triangle
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    t = tri[pick]
    pts = t[:, 0] + a * (t[:, 1] - t[:, 0]) + b * (t[:, 2] - t[:, 0])
    return pts, np.full((len(pts), 3), 128, np.uint8)


def test_rendered_views_score_the_right_timestamp_above_a_wrong_one(walk):
    from edgerecon.tasks.recon.reconstruct import ReconConfig

    session, root = walk
    cfg = ReconConfig(sparse=False, foreground_threshold=THRESHOLD)
    for ts, other in ((0, 6), (12, 6)):
        cid = holdout_camera(ts, session.camera_ids)
        cam, image, mask = eval_view(session, ts, cid, cfg, root / "out")
        full = session.camera(cid)
        assert (cam.width, cam.height) == (round(full.width * EVAL_RATIO), round(full.height * EVAL_RATIO))
        assert image.shape == (cam.height, cam.width, 3) and mask.dtype == bool
        assert 0.001 < mask.mean() < 0.3, mask.mean()  # the walker, not the room
        right = score_view(*_actor_points(ts), cam, image, mask, voxel=ACTOR_VOXEL)
        wrong = score_view(*_actor_points(other), cam, image, mask, voxel=ACTOR_VOXEL)
        assert right.iou > 0.7, right
        assert right.iou > wrong.iou + 0.3, (right, wrong)


def _actor_cloud(session, ts: int) -> tuple[np.ndarray, np.ndarray]:
    """The walker's exact visible surface at timestamp ts with its rendered colours (`gt_actors/`), BGR."""
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(session.root / "gt_actors" / f"{ts:06d}.ply"))
    rgb = np.asarray(pc.colors)
    return np.asarray(pc.points), np.clip(np.rint(rgb[:, ::-1] * 255.0), 0, 255).astype(np.uint8)


def _task_folder(root, ts: int, pts, col, cid: str, recorded: float | None):
    """A task folder as the pipeline leaves it: record.json (with a held-out score when `recorded`) and
    holdout.npz. Returns the cloud path that the flow passes around."""
    from edgerecon.tasks.recon.reconstruct import RECORD, TaskRecord, task_dir

    folder = task_dir(root, ts, 0.5)
    folder.mkdir(parents=True, exist_ok=True)
    details = (
        {}
        if recorded is None
        else {"holdout": {"camera": cid, "iou": 0.5, "photometric": 0.1, "proxy": recorded}}
    )
    rec = TaskRecord(
        ts, 0.5, "ok", None, "cpu", {}, len(pts), 0, str(folder / "cloud.ply"), False, details=details
    )
    (folder / RECORD).write_text(json.dumps(rec.to_dict()))
    write_holdout(folder / HOLDOUT_NPZ, pts, col, cid, ACTOR_VOXEL)
    return folder / "cloud.ply"


def test_window_proxy_scores_skipped_tasks_with_the_stale_cloud(walk):
    from edgerecon.tasks.recon.reconstruct import ReconConfig

    session, root = walk
    cfg = ReconConfig(sparse=False, foreground_threshold=THRESHOLD)
    out = root / "run"
    cid = holdout_camera(0, session.camera_ids)
    fresh = _task_folder(out, 0, *_actor_cloud(session, 0), cid, recorded=None)
    noted = _task_folder(
        out, 10, *_actor_cloud(session, 10), holdout_camera(10, session.camera_ids), recorded=0.4321
    )
    window = [0, 1, 6, 10, 11, 12]
    wp = window_proxy(session, window, {0: fresh, 10: noted, 11: None}, None, cfg, out)
    assert wp.source == {0: 0, 1: 0, 6: 0, 10: 10, 11: None, 12: 10}
    assert wp.scores[10] == 0.4321 and wp.recorded[10] and not wp.recorded[0]  # the record's own score
    assert wp.scores[11] == 0.0  # failed
    own = wp.details[0]
    assert own is not None and own.camera == cid and own.iou > 0.7, own
    assert wp.details[6] is not None and wp.details[6].camera == cid  # scored in the cloud's own camera
    assert wp.scores[0] > wp.scores[1] > wp.scores[6]  # the walker moves on: the stale cloud scores lower
    assert wp.mean == pytest.approx(np.mean(list(wp.scores.values())))
    # the window before any reconstruction: a skipped task with no cloud scores 0
    early = window_proxy(session, [0, 1], {}, None, cfg, out)
    assert early.scores == {0: 0.0, 1: 0.0} and early.mean == 0.0
    # the last task before the window stands in for its first skipped tasks
    cont = window_proxy(session, [1], {}, (0, fresh), cfg, out)
    assert cont.source == {1: 0} and cont.scores[1] == pytest.approx(wp.scores[1])
    with pytest.raises(FileNotFoundError, match="holdout"):
        window_proxy(session, [4], {4: out / "tasks" / "missing" / "cloud.ply"}, None, cfg, out)
    # a held-out view that failed in the pipeline: recorded, no holdout.npz; it and its stand-ins score 0
    from edgerecon.tasks.recon.reconstruct import RECORD, task_dir

    broken = _task_folder(out, 4, *_actor_points(4), "cam0", recorded=None)
    (broken.parent / HOLDOUT_NPZ).unlink()
    rec = json.loads((broken.parent / RECORD).read_text())
    rec["details"]["holdout"] = {"camera": "cam0", "error": "ValueError: no silhouettes for the hull"}
    (task_dir(out, 4, 0.5) / RECORD).write_text(json.dumps(rec))
    bad = window_proxy(session, [4, 5], {4: broken}, None, cfg, out)
    assert bad.scores == {4: 0.0, 5: 0.0} and bad.source == {4: 4, 5: 4}
    assert set(bad.errors) == {4, 5} and "silhouettes" in bad.errors[5]
