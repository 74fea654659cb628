"""Capture sessions: the known layouts open as they are, frames come resized with matching cameras,
and manifest cameras find their calibration."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from edgerecon.tasks.capture.calibration import write_colmap_text
from edgerecon.tasks.capture.camera import Camera
from edgerecon.tasks.capture.layouts import detect_layout
from edgerecon.tasks.capture.session import CaptureSession
from edgerecon.tasks.errors import CalibrationError, SessionError
from sessionkit import camera, write_pngs, write_session


@pytest.mark.shared_data
def test_pose2sim_folder_opens_without_a_manifest(pose2sim):
    s = CaptureSession.open(pose2sim)
    assert s.camera_ids == ["cam01", "cam02", "cam03", "cam04"] and len(s) == 100 and s.fps == 60.0
    # cam01/cam02 are 1080 wide against a 1088 calibration: taken as the left 1080 columns (logged).
    assert [(c.width, c.height) for c in s.cameras] == [
        (1080, 1920),
        (1080, 1920),
        (1088, 1920),
        (1088, 1920),
    ]
    task = s.task(50, 0.25)
    for cid, img in task.images.items():
        assert img.shape[:2] == (task.cameras[cid].height, task.cameras[cid].width)
    # Scene: what three cameras see from the floor (z = 0) up to a person's reach, not a fixed box.
    near, far = s.scene.depth_range
    assert 0.5 < near < 1.0 and 5.5 < far < 7.0
    assert s.scene.bbox_min[2] == 0.0 and s.scene.bbox_max[2] == 2.4


@pytest.mark.shared_data
def test_pose2sim_with_the_strict_size_policy_names_the_narrow_camera(pose2sim):
    data = detect_layout(pose2sim)
    del data["size_policy"]
    with pytest.raises(CalibrationError, match="size_policy = 'crop' would accept it") as err:
        CaptureSession.from_dict(data, root=pose2sim, manifest_path=None)
    assert err.value.camera == "cam01" and err.value.file.endswith("cam01.mp4")


@pytest.mark.shared_data
def test_caliscope_frames_come_upright_with_turned_cameras(caliscope):
    s = CaptureSession.open(caliscope)
    assert s.camera_ids == ["cam_0", "cam_1", "cam_2", "cam_3"] and len(s) == 48
    assert s.frame("cam_1", 0).shape == (1280, 720, 3) and s.frame("cam_0", 0).shape == (720, 1280, 3)
    raw = cv2.VideoCapture(str(caliscope / "videos" / "cam_2.mp4")).read()[1]
    np.testing.assert_array_equal(s.frame("cam_2", 0), cv2.rotate(raw, cv2.ROTATE_90_CLOCKWISE))
    assert s.frame("cam_1", 0, r=0.5).shape == (640, 360, 3) and s.camera("cam_1", 0.5).width == 360


@pytest.mark.shared_data
def test_middlebury_folder_is_sixteen_single_frame_cameras(middlebury):
    s = CaptureSession.open(middlebury)
    assert len(s.cameras) == 16 and s.timestamps == [0]
    task = s.task(0, 0.5)
    assert {img.shape for img in task.images.values()} == {(240, 320, 3)}
    assert s.scene.bbox_max == pytest.approx((0.028855, 0.181892, 0.062736))
    with pytest.raises(SessionError, match="timestamp 1 is not in the session"):
        s.frame("templeSR0001", 1)


def test_point_lands_at_the_same_relative_position_at_r_half(tmp_path):
    """A blob drawn where a 3D point projects at r = 1 is found, after resizing to r = 0.5, where the
    scaled camera projects the point (pixel centres map to pixel centres)."""
    size = (320, 240)
    cam = Camera.from_dict(camera("a", "frames/a", size=size))
    X = np.array([[0.37, -0.21, 1.3]])
    (tmp_path / "frames" / "a").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "frames" / "a" / "0000.png"), _blob_image(cam, X))
    s = CaptureSession.open(write_session(tmp_path, {"cameras": [camera("a", "frames/a", size=size)]}))
    for r in (1.0, 0.5):
        found = _centroid(s.frame("a", 0, r, gray=True))
        expected = s.camera("a", r).project(X)[0][0]
        assert np.abs(found - expected).max() < 0.1, (r, found, expected)  # naive cx * r is 0.25 px off


def _blob_image(cam, X, sigma=3.0):
    u, v = cam.project(X)[0][0]
    yy, xx = np.mgrid[0 : cam.height, 0 : cam.width]
    blob = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma**2))
    return np.repeat((blob * 255).astype(np.uint8)[..., None], 3, 2)


def _centroid(gray):
    img = gray.astype(np.float64)
    ys, xs = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    return np.array([(xs * img).sum(), (ys * img).sum()]) / img.sum()


@pytest.mark.parametrize("turns", [1, -1, 2])
def test_rotation_count_turns_frames_and_camera_together(tmp_path, turns):
    size = (96, 64)
    entry = camera("a", "frames/a", size=size, rotation_count=turns)
    X = np.array([[0.6, -0.3, 1.5]])
    raw = Camera.from_dict(camera("a", "frames/a", size=size))
    (tmp_path / "frames" / "a").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "frames" / "a" / "0000.png"), _blob_image(raw, X))
    s = CaptureSession.open(write_session(tmp_path, {"cameras": [entry]}))
    cam = s.camera("a")
    img = s.frame("a", 0, gray=True)
    assert img.shape == (cam.height, cam.width) == ((96, 64) if turns % 2 else (64, 96))
    assert np.abs(_centroid(img) - cam.project(X)[0][0]).max() < 0.1


def test_manifest_cameras_find_their_calibration_by_name_never_by_file_order(tmp_path):
    left = Camera.from_dict(camera("left", "", x=-0.5))
    right = Camera.from_dict(camera("right", "", x=0.5))
    write_colmap_text([left, right], tmp_path / "model")
    write_pngs(tmp_path / "frames" / "a", 2)
    write_pngs(tmp_path / "frames" / "b", 2)
    entries = [{"id": "a", "source": "frames/a"}, {"id": "b", "source": "frames/b"}]
    cal = {"format": "colmap", "path": "model"}

    # Names that match nothing in the file were once paired in file order; now an error listing both sides.
    with pytest.raises(CalibrationError, match=r"\['a', 'b'\].*vs the calibration's \['left', 'right'\]"):
        CaptureSession.open(write_session(tmp_path, {"calibration": cal, "cameras": entries}))

    entries[0]["calibration_id"], entries[1]["calibration_id"] = "right", "left"
    by_id = CaptureSession.open(write_session(tmp_path, {"calibration": cal, "cameras": entries}))
    assert by_id.camera("a").center == pytest.approx(right.center)
    assert by_id.camera("b").center == pytest.approx(left.center)

    entries[1]["calibration_id"] = "middle"
    with pytest.raises(CalibrationError, match=r"no cameras \['middle'\]"):
        CaptureSession.open(write_session(tmp_path, {"calibration": cal, "cameras": entries}))


def test_folder_in_no_known_layout_is_an_error(tmp_path):
    write_pngs(tmp_path / "somewhere", 2)
    with pytest.raises(SessionError, match="no known layout"):
        CaptureSession.open(tmp_path)
    with pytest.raises(SessionError, match="does not exist"):
        CaptureSession.open(tmp_path / "nothing.toml")


def test_inspect_prints_the_session_or_exits_2_with_the_message(tmp_path):
    from edgerecon.flows.cli import app
    from typer.testing import CliRunner

    write_pngs(tmp_path / "frames" / "a", 3)
    write_pngs(tmp_path / "frames" / "b", 3)
    manifest = write_session(
        tmp_path, {"name": "tiny", "cameras": [camera("a", "frames/a"), camera("b", "frames/b", x=0.5)]}
    )
    res = CliRunner().invoke(app, ["inspect", str(manifest)])
    assert res.exit_code == 0, res.output
    assert "session tiny: 2 cameras x 3 timestamps (0..2)" in res.output
    assert "centre (+0.500, +0.000, -2.000) m" in res.output and "image folder: frames/b" in res.output

    (tmp_path / "frames" / "b" / "0002.png").unlink()
    res = CliRunner().invoke(app, ["inspect", str(manifest)])
    assert res.exit_code == 2
    assert "unequal frame counts" in res.output and "Traceback" not in res.output
