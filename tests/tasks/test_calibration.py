"""Calibration importers on the real files: each test fails on a wrong convention (units, row/column
order, camera-frame flip, turn direction, pixel-centre offset)."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pycolmap
import pytest
from edgerecon.tasks.capture.calibration import (
    caliscope_turns,
    read_caliscope,
    read_colmap_text,
    read_middlebury,
    read_qualisys,
    write_colmap_text,
)
from edgerecon.tasks.capture.layouts import axes_meeting_point, readme_bbox
from edgerecon.tasks.capture.session import CaptureSession

pytestmark = pytest.mark.shared_data


def _axis_distances(cams, X):
    return [
        float(np.linalg.norm((np.eye(3) - np.outer(c.optical_axis, c.optical_axis)) @ (X - c.center)))
        for c in cams
    ]


def test_qualisys_optical_axes_meet_in_front_of_every_camera(pose2sim):
    cams = read_qualisys(pose2sim / "calibration" / "Calib.qca.txt")
    assert [c.id for c in cams] == ["cam01", "cam02", "cam03", "cam04"]
    X = axes_meeting_point(cams)
    # Column/row order or the pi flip about x wrong: the axes miss each other by metres or point away.
    assert max(_axis_distances(cams, X)) < 0.12
    depths = [float(c.project(X[None])[1][0]) for c in cams]
    assert all(3.0 < d < 4.0 for d in depths), depths
    for c in cams:  # 1/64-pixel units: the meeting point lands well inside the 1088x1920 image
        uv, _ = c.project(X[None], distort=True)
        assert 0.1 * c.width < uv[0, 0] < 0.9 * c.width and 0.1 * c.height < uv[0, 1] < 0.9 * c.height
        assert 1600 < c.K[0, 0] < 1750 and (c.width, c.height) == (1088, 1920)


def test_middlebury_bounding_box_projects_inside_every_image(middlebury):
    cams = read_middlebury(middlebury / "templeSR_par.txt")
    assert len(cams) == 16
    lo, hi = readme_bbox(middlebury / "README.txt")
    assert lo == pytest.approx([-0.073568, 0.021728, -0.012445])
    corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
    for c in cams:
        uv, z = c.project(corners)
        assert np.all(z > 0), c.id
        assert np.all((uv >= 0) & (uv < [c.width, c.height])), (c.id, uv)


def _charuco_corners(image):
    board = cv2.aruco.CharucoBoard(
        (4, 5), 0.054, 0.054 * 0.75, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000)
    )
    params = cv2.aruco.DetectorParameters()
    params.detectInvertedMarker = True  # charuco.toml: inverted = true
    det = cv2.aruco.CharucoDetector(board)
    det.setDetectorParameters(params)
    corners, ids, _, _ = det.detectBoard(image)
    return {} if ids is None else {int(i): corners.reshape(-1, 2)[k] for k, i in enumerate(ids.ravel())}


def _undistorted(cam, uv):
    return cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist, P=cam.K).reshape(-1, 2)


def test_caliscope_board_region_is_seen_consistently_in_turned_views(caliscope):
    """Triangulate the ChArUco corners from two views of the upright (turned) frames; they reproject
    into a third view where it sees them, and the waving region projects inside every view."""
    s = CaptureSession.open(caliscope)
    cams = {c.id: c for c in s.cameras}
    checked = 0
    for ts, (a, b, third) in ((2, ("cam_0", "cam_2", None)), (30, ("cam_0", "cam_3", "cam_2"))):
        det = {cid: _charuco_corners(s.frame(cid, ts)) for cid in (a, b, third) if cid}
        common = sorted(set(det[a]) & set(det[b]))
        assert len(common) >= 4, (ts, {k: len(v) for k, v in det.items()})
        ua = _undistorted(cams[a], np.array([det[a][i] for i in common]))
        ub = _undistorted(cams[b], np.array([det[b][i] for i in common]))
        Xh = cv2.triangulatePoints(cams[a].P, cams[b].P, ua.T, ub.T)
        X = (Xh[:3] / Xh[3]).T
        for cid, u in ((a, ua), (b, ub)):
            assert np.abs(cams[cid].project(X)[0] - u).max() < 3.0
        if third:
            seen = [i for i in common if i in det[third]]
            assert len(seen) >= 3
            uv, _ = cams[third].project(X[[common.index(i) for i in seen]], distort=True)
            # A turn the wrong way or a wrong K transform would put these hundreds of pixels off.
            assert np.abs(uv - np.array([det[third][i] for i in seen])).max() < 15.0
            checked += 1
        for c in s.cameras:
            uv, z = c.project(X.mean(axis=0, keepdims=True))
            assert z[0] > 0 and 0 <= uv[0, 0] < c.width and 0 <= uv[0, 1] < c.height, (ts, c.id, uv, z)
    assert checked == 1


def test_caliscope_turns_make_every_view_upright(caliscope):
    path = caliscope / "camera_array.toml"
    assert caliscope_turns(path) == {"cam_0": 0, "cam_1": -1, "cam_2": 1, "cam_3": 0}
    raw = {c.id: c for c in read_caliscope(path, turned=False)}
    turned = {c.id: c for c in read_caliscope(path)}
    ups = np.array([-c.R[1] for c in turned.values()])  # image "up" (-y) in world coordinates
    assert np.all(ups @ ups.mean(axis=0) / np.linalg.norm(ups.mean(axis=0)) > 0.9), ups
    assert (turned["cam_1"].width, turned["cam_1"].height) == (720, 1280)
    for cid in turned:  # a turn moves neither the camera centre nor its axis
        assert np.allclose(turned[cid].center, raw[cid].center)
        assert np.allclose(turned[cid].optical_axis, raw[cid].optical_axis)


def test_colmap_round_trip_of_middlebury_cameras(middlebury, tmp_path):
    cams = read_middlebury(middlebury / "templeSR_par.txt")
    back = read_colmap_text(write_colmap_text(cams, tmp_path / "model"))
    assert [c.id for c in back] == [c.id for c in cams]
    for a, b in zip(cams, back, strict=True):
        np.testing.assert_allclose(b.K, a.K, atol=1e-9)
        np.testing.assert_allclose(b.R, a.R, atol=1e-9)
        np.testing.assert_allclose(b.t, a.t, atol=1e-12)
        assert (b.width, b.height) == (a.width, a.height)


@pytest.mark.parametrize(
    ("model", "params"),
    [
        ("SIMPLE_PINHOLE", [500.0, 320.0, 240.0]),
        ("PINHOLE", [500.0, 520.0, 330.0, 230.0]),
        ("SIMPLE_RADIAL", [500.0, 320.0, 240.0, 0.05]),
        ("RADIAL", [500.0, 320.0, 240.0, 0.05, -0.02]),
        ("OPENCV", [500.0, 510.0, 320.0, 240.0, 0.1, -0.05, 0.002, -0.001]),
        ("FULL_OPENCV", [500.0, 510.0, 320.0, 240.0, 0.1, -0.05, 0.002, -0.001, 0.01, 0.02, -0.01, 0.005]),
    ],
)
def test_colmap_model_written_by_pycolmap_projects_like_pycolmap(tmp_path, model, params):
    rng = np.random.default_rng(7)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(model=model, width=640, height=480, params=params, camera_id=1)
    )
    R = cv2.Rodrigues(rng.normal(size=3) * 0.5)[0]
    t = rng.normal(size=3)
    rec.add_image_with_trivial_frame(
        pycolmap.Image(name="view.png", camera_id=1, image_id=1), pycolmap.Rigid3d(np.hstack([R, t[:, None]]))
    )
    rec.write_text(str(tmp_path))
    (cam,) = read_colmap_text(tmp_path)
    assert cam.id == "view"
    img = rec.image(1)
    Xc = np.column_stack([rng.uniform(-0.4, 0.4, (20, 2)), rng.uniform(2.0, 4.0, 20)])
    X = (Xc - t) @ R  # world points in front of the camera
    ours, z = cam.project(X, distort=True)
    assert np.all(z > 0)
    theirs = np.array([img.project_point(x) for x in X])
    np.testing.assert_allclose(ours + 0.5, theirs, atol=1e-6)  # COLMAP's pixel centres sit at +0.5
