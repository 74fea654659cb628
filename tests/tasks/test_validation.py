"""Bad capture sessions fail with the project's own errors, naming file, camera and timestamp.
One test per class of bad input, on small files written into tmp_path."""

from __future__ import annotations

import logging

import pytest
from edgerecon.tasks.capture.calibration import write_colmap_text
from edgerecon.tasks.capture.camera import Camera
from edgerecon.tasks.capture.session import CaptureSession
from edgerecon.tasks.errors import CalibrationError, SessionError
from sessionkit import camera, write_pngs, write_session, write_video


def _two_cameras(tmp_path, **top):
    write_video(tmp_path / "videos" / "a.mp4", 6)
    write_video(tmp_path / "videos" / "b.mp4", 6)
    return {
        "name": "tiny",
        **top,
        "cameras": [camera("a", "videos/a.mp4"), camera("b", "videos/b.mp4", x=0.5)],
    }


def test_missing_or_unreadable_video(tmp_path):
    data = _two_cameras(tmp_path)
    data["cameras"][1]["source"] = "videos/gone.mp4"
    with pytest.raises(SessionError, match=r"gone\.mp4") as err:
        CaptureSession.open(write_session(tmp_path, data))
    assert err.value.camera == "b" and err.value.file.endswith("session.toml")

    (tmp_path / "videos" / "junk.mp4").write_bytes(b"not a video at all" * 100)
    data["cameras"][1]["source"] = "videos/junk.mp4"
    with pytest.raises(SessionError, match="cannot be opened") as err:
        CaptureSession.open(write_session(tmp_path, data))
    assert err.value.camera == "b" and err.value.file.endswith("junk.mp4")


def test_truncated_video_is_caught_when_the_session_opens(tmp_path):
    # An AVI cut in half keeps its header (20 frames declared) but loses the second half of its frames.
    avi = write_video(tmp_path / "videos" / "a.avi", 20, fourcc="MJPG")
    avi.write_bytes(avi.read_bytes()[: avi.stat().st_size // 2])
    write_video(tmp_path / "videos" / "b.avi", 20, fourcc="MJPG")
    data = {"cameras": [camera("a", "videos/a.avi"), camera("b", "videos/b.avi", x=0.5)]}
    with pytest.raises(SessionError, match="declares 20 frames") as err:
        CaptureSession.open(write_session(tmp_path, data))
    first_bad = err.value.timestamp
    assert err.value.camera == "a" and err.value.file.endswith("a.avi") and 0 < first_bad < 20

    # With the trim policy the session keeps the frames that decode; asking past them names the frame.
    s = CaptureSession.open(write_session(tmp_path, {"frame_count_policy": "trim", **data}))
    assert len(s) == first_bad
    assert s.frame("a", first_bad - 1).shape == (48, 64, 3)
    with pytest.raises(SessionError) as err:
        s.sources["a"].read(first_bad)
    assert err.value.timestamp == first_bad and err.value.camera == "a"

    # An mp4 cut in half loses its index at the end of the file: it does not open at all.
    mp4 = write_video(tmp_path / "videos" / "c.mp4", 20)
    mp4.write_bytes(mp4.read_bytes()[: mp4.stat().st_size // 2])
    with pytest.raises(SessionError, match="truncated") as err:
        CaptureSession.open(write_session(tmp_path, {"cameras": [camera("c", "videos/c.mp4")]}))
    assert err.value.camera == "c"


def test_unequal_frame_counts_are_an_error_or_a_logged_trim(tmp_path, caplog):
    data = _two_cameras(tmp_path)
    write_video(tmp_path / "videos" / "b.mp4", 4)
    with pytest.raises(SessionError, match="unequal frame counts") as err:
        CaptureSession.open(write_session(tmp_path, data))
    assert err.value.camera == "b" and err.value.timestamp == 4 and err.value.file.endswith("b.mp4")

    with caplog.at_level(logging.WARNING, logger="edgerecon.tasks.capture.validate"):
        s = CaptureSession.open(write_session(tmp_path, {"frame_count_policy": "trim", **data}))
    assert s.timestamps == [0, 1, 2, 3]
    assert any("trimming to 4" in r.getMessage() for r in caplog.records)


def test_calibration_for_another_number_of_cameras(tmp_path):
    cams = [Camera.from_dict(camera(c, "", x=0.3 * i)) for i, c in enumerate(("a", "b", "c"))]
    write_colmap_text(cams, tmp_path / "model")
    data = _two_cameras(tmp_path, calibration={"format": "colmap", "path": "model"})
    for e in data["cameras"]:
        e.pop("K")
    with pytest.raises(CalibrationError, match=r"holds 3 cameras .* the session has 2 videos") as err:
        CaptureSession.open(write_session(tmp_path, data))
    assert err.value.file.endswith("model")


@pytest.mark.parametrize(
    ("key", "value"),
    [("K", [[float("nan"), 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]]), ("t", [0.0, float("inf"), 2.0])],
)
def test_nan_or_inf_in_a_calibration(tmp_path, key, value):
    data = _two_cameras(tmp_path)
    data["cameras"][1][key] = value
    with pytest.raises(CalibrationError, match=f"{key} holds NaN or inf") as err:
        CaptureSession.open(write_session(tmp_path, data))
    assert err.value.camera == "b" and err.value.file.endswith("session.toml")


def test_non_orthonormal_rotation(tmp_path):
    data = _two_cameras(tmp_path)
    data["cameras"][0]["R"] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.02], [0.0, 0.0, 1.0]]
    with pytest.raises(CalibrationError, match="not orthonormal") as err:
        CaptureSession.open(write_session(tmp_path, data))
    assert err.value.camera == "a"
    data["cameras"][0]["R"] = [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]  # a reflection
    with pytest.raises(CalibrationError, match="det = -1"):
        CaptureSession.open(write_session(tmp_path, data))


def test_image_size_not_matching_the_calibration(tmp_path):
    data = _two_cameras(tmp_path)
    data["cameras"][1].update(width=72, height=48)  # frames are 64 wide: 8 px narrower
    with pytest.raises(CalibrationError, match="frames are 64x48 but the calibration says 72x48") as err:
        CaptureSession.open(write_session(tmp_path, data))
    assert (err.value.camera, err.value.timestamp) == ("b", 0) and err.value.file.endswith("b.mp4")

    cx = data["cameras"][1]["K"][0][2]
    start = CaptureSession.open(write_session(tmp_path, {"size_policy": "crop", **data}))
    centre = CaptureSession.open(
        write_session(tmp_path, {"size_policy": "crop", "crop_anchor": "center", **data})
    )
    assert start.camera("b").width == 64 and start.camera("b").K[0, 2] == cx
    assert centre.camera("b").K[0, 2] == cx - 4
    assert start.frame("b", 0).shape == (48, 64, 3)

    data["cameras"][1].update(width=128)  # far larger than any crop explains
    with pytest.raises(CalibrationError, match="64x48 but the calibration says 128x48"):
        CaptureSession.open(write_session(tmp_path, {"size_policy": "crop", **data}))


def test_manifest_path_outside_the_session_folder(tmp_path):
    write_video(tmp_path / "outside.mp4", 6)
    folder = tmp_path / "session"
    data = _two_cameras(folder)
    data["cameras"][0]["source"] = "../outside.mp4"
    with pytest.raises(SessionError, match="leaves the session folder") as err:
        CaptureSession.open(write_session(folder, data))
    assert err.value.camera == "a"
    data["cameras"][0]["source"] = "videos/a.mp4"
    data["calibration"] = {"format": "colmap", "path": "../model"}
    with pytest.raises(SessionError, match="leaves the session folder"):
        CaptureSession.open(write_session(folder, data))


def test_empty_session(tmp_path):
    with pytest.raises(SessionError, match="no cameras"):
        CaptureSession.open(write_session(tmp_path / "none", {"name": "empty"}))
    folder = tmp_path / "noframes"
    (folder / "frames" / "a").mkdir(parents=True)
    write_pngs(folder / "frames" / "b", 3)
    data = {"cameras": [camera("a", "frames/a"), camera("b", "frames/b")]}
    with pytest.raises(SessionError, match="no frames") as err:
        CaptureSession.open(write_session(folder, data))
    assert err.value.camera == "a"
    write_pngs(folder / "frames" / "a", 3)
    assert CaptureSession.open(write_session(folder, data)).timestamps == [0, 1, 2]
