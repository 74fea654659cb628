"""Every bad input answered (issue 10): each class gives the project's own error naming the file, camera
and timestamp, and exit status 2 from the CLI, never a traceback. Then property-based tests: mutated
manifests and calibration files either open or raise the project's error, nothing else.

`EDGERECON_HYPOTHESIS_EXAMPLES` sets the examples per property test (default 60); `benchmarks/fuzz.py`
runs the same tests with >= 1000."""

from __future__ import annotations

import collections
import math
import os
import shutil
import struct
import tempfile
import zlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from edgerecon.flows.cli import app
from edgerecon.tasks.capture.calibration import (
    read_caliscope,
    read_colmap_text,
    read_middlebury,
    read_qualisys,
    write_colmap_text,
)
from edgerecon.tasks.capture.camera import Camera
from edgerecon.tasks.capture.session import CaptureSession
from edgerecon.tasks.capture.validate import check_frames
from edgerecon.tasks.difference import DifferenceDetector
from edgerecon.tasks.errors import CalibrationError, SessionError
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sessionkit import H, W, camera, write_pngs, write_session
from typer.testing import CliRunner

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data"


# ------------------------------------------------------------------------------------------ builders
def _session(folder: Path, n: int = 4, **top: Any) -> dict[str, Any]:
    """Two PNG-folder cameras a, b of n frames, cameras inline: a valid manifest as a dict."""
    write_pngs(folder / "frames" / "a", n)
    write_pngs(folder / "frames" / "b", n)
    return {"name": "tiny", **top, "cameras": [camera("a", "frames/a"), camera("b", "frames/b", x=0.5)]}


def _open(folder: Path, data: dict[str, Any]) -> CaptureSession:
    return CaptureSession.open(write_session(folder, data))


def _qualisys_xml(cams: list[Camera], **fov_over: str) -> str:
    """A Qualisys .qca.txt for `cams` in its conventions (1/64 px, mm, rotation by column, y up)."""
    flip = np.diag([1.0, -1.0, -1.0])
    out = ["<?xml version='1.0' encoding='ASCII'?>", "<calibration>", "<cameras>"]
    for c in cams:
        M = (flip @ c.R).T  # camera-to-world rotation; r11 r12 r13 is its first column
        tr = {f"r{j}{i}": repr(float(M[i - 1, j - 1])) for i in (1, 2, 3) for j in (1, 2, 3)}
        x, y, z = c.center * 1000.0
        fov = {"left": "0", "top": "0", "right": str(c.width - 1), "bottom": str(c.height - 1), **fov_over}
        intr = {
            "focalLengthU": c.K[0, 0],
            "focalLengthV": c.K[1, 1],
            "centerPointU": c.K[0, 2],
            "centerPointV": c.K[1, 2],
        }
        intr = {k: float(v) * 64 for k, v in intr.items()}
        x, y, z = (float(v) for v in (x, y, z))
        out += [
            f'<camera active="1" serial="{c.id}">',
            "<fov_video " + " ".join(f'{k}="{v}"' for k, v in fov.items()) + "/>",
            "<transform "
            + " ".join(f'{k}="{v}"' for k, v in tr.items())
            + f' x="{x!r}" y="{y!r}" z="{z!r}"/>',
            "<intrinsic " + " ".join(f'{k}="{v!r}"' for k, v in intr.items()) + "/>",
            "</camera>",
        ]
    return "\n".join([*out, "</cameras>", "</calibration>"]) + "\n"


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f'"{k}" = {_toml_value(x)}' for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")


def _caliscope_toml(entries: dict[str, dict[str, Any]]) -> str:
    lines = []
    for key, e in entries.items():
        lines += [f"[cameras.{key}]", *(f"{k} = {_toml_value(v)}" for k, v in e.items()), ""]
    return "\n".join(lines)


def _caliscope_entry(cid: int, x: float = 0.0, **over: Any) -> dict[str, Any]:
    e = {
        "cam_id": cid,
        "size": [W, H],
        "rotation_count": 0,
        "error": 0.3,
        "matrix": [[60.0, 0.0, (W - 1) / 2], [0.0, 60.0, (H - 1) / 2], [0.0, 0.0, 1.0]],
        "distortions": [0.0] * 5,
        "translation": [-x, 0.0, 2.0],
        "rotation": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    }
    e.update(over)
    return e


def _png_with_header_size(path: Path, w: int, h: int) -> None:
    """Rewrite a PNG's IHDR (with a valid CRC) so that its header claims w x h pixels."""
    data = path.read_bytes()
    body = b"IHDR" + struct.pack(">II", w, h) + data[24:29]
    crc = struct.pack(">I", zlib.crc32(body))
    path.write_bytes(data[:8] + struct.pack(">I", 13) + body + crc + data[33:])


def _cli(*args: str):
    res = CliRunner().invoke(app, list(args))
    assert "Traceback" not in res.output, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    return res


# ------------------------------------------------------------------------------- wrong-typed values
WRONG_TYPED = {
    "fps string": (lambda d: d.update(fps="fast"), "fps = 'fast'", None),
    "fps nan": (lambda d: d.update(fps=float("nan")), "fps = nan", None),
    "cameras string": (lambda d: d.update(cameras="cam0"), "cameras = 'cam0'", None),
    "K string": (lambda d: d["cameras"][1].update(K="500 0 32"), "K = '500 0 32'", "b"),
    "width string": (lambda d: d["cameras"][0].update(width="64"), "width = '64'", "a"),
    "timestamps string": (lambda d: d.update(timestamps="0:3"), "timestamps must be", None),
    "timestamp strings": (lambda d: d.update(timestamps=["0", "1"]), "integer frame indices, got '0'", None),
    "rotation_count string": (
        lambda d: d["cameras"][1].update(rotation_count="one"),
        "rotation_count = 'one'",
        "b",
    ),
    "rotation_count 7": (
        lambda d: d["cameras"][1].update(rotation_count=7),
        "rotation_count = 7 but expected an integer in [-3, 3]",
        "b",
    ),
    "max_crop_px beyond the frame": (
        lambda d: (d.update(size_policy="crop", max_crop_px=10**6), d["cameras"][0].update(width=100000)),
        "max_crop_px = 1000000 but expected at most half of camera a's calibrated 100000x",
        "a",
    ),
    "scene string": (lambda d: d.update(scene={"depth_range": "near"}), "depth_range = 'near'", None),
    "volume half": (
        lambda d: d.update(scene={"volume_min": [0.0, 0.0, 0.0]}),
        "volume_min is set but volume_max is not",
        None,
    ),
    "volume inverted": (
        lambda d: d.update(scene={"volume_min": [0.0, 1.0, 0.0], "volume_max": [1.0, 0.5, 1.0]}),
        "volume_min = [0.0, 1.0, 0.0] is not below volume_max = [1.0, 0.5, 1.0]",
        None,
    ),
    "volume strings": (
        lambda d: d.update(scene={"volume_min": ["a", 0, 0], "volume_max": [1, 1, 1]}),
        "volume_min = ['a', 0, 0] but expected 3 finite numbers",
        None,
    ),
    "dist 3 terms": (lambda d: d["cameras"][0].update(dist=[0.1, 0.0, 0.0]), "dist has 3 terms", "a"),
}


@pytest.mark.parametrize("case", list(WRONG_TYPED))
def test_wrong_typed_manifest_value_is_a_session_error_naming_it(tmp_path, case):
    mutate, message, cam = WRONG_TYPED[case]
    data = _session(tmp_path)
    mutate(data)
    manifest = write_session(tmp_path, data)
    with pytest.raises(SessionError, match=message.replace("(", r"\(").replace("[", r"\[")) as err:
        CaptureSession.open(manifest)
    assert err.value.file == str(manifest) and err.value.camera == cam
    res = _cli("inspect", str(manifest))
    assert res.exit_code == 2 and "error: " in res.output and "session.toml" in res.output


def test_string_caliscope_rotation_count_names_file_and_camera(tmp_path):
    calib = tmp_path / "camera_array.toml"
    entries = {"0": _caliscope_entry(0), "1": _caliscope_entry(1, rotation_count="x")}
    calib.write_text(_caliscope_toml(entries))
    with pytest.raises(CalibrationError, match="rotation_count = 'x'") as err:
        read_caliscope(calib)
    assert err.value.camera == "cam_1" and err.value.file == str(calib)
    data = _session(tmp_path, calibration={"format": "caliscope", "path": "camera_array.toml"})
    data["cameras"] = [{"id": "cam_0", "source": "frames/a"}, {"id": "cam_1", "source": "frames/b"}]
    res = _cli("inspect", str(write_session(tmp_path, data)))
    assert res.exit_code == 2 and "rotation_count = 'x'" in res.output and "camera=cam_1" in res.output


@pytest.mark.parametrize("bound", ["inf", "-inf", "nan", "1e400", "wide"])
def test_qualisys_fov_video_bound_not_finite(tmp_path, bound):
    cams = [Camera.from_dict(camera(c, "", x=0.4 * i)) for i, c in enumerate(("cam01", "cam02"))]
    calib = tmp_path / "Calib.qca.txt"
    calib.write_text(_qualisys_xml(cams))
    assert [c.id for c in read_qualisys(calib)] == ["cam01", "cam02"]  # the writer is right
    text = calib.read_text().replace(f'right="{W - 1}"', f'right="{bound}"', 1)
    calib.write_text(text)
    with pytest.raises(CalibrationError, match="fov_video right=") as err:  # was OverflowError
        read_qualisys(calib)
    assert err.value.camera == "cam01" and err.value.file == str(calib)


@pytest.mark.shared_data
def test_qualisys_inf_bound_on_the_real_calibration(tmp_path):
    src = SHARED / "pose2sim_single" / "calibration" / "Calib.qca.txt"
    if not src.is_file():
        pytest.skip(f"shared data {src} is absent")
    calib = tmp_path / "Calib.qca.txt"
    text = src.read_text()
    at = text.index("<fov_video ")
    calib.write_text(text[:at] + text[at:].replace('right="1087"', 'right="inf"', 1))
    with pytest.raises(CalibrationError, match="not finite") as err:
        read_qualisys(calib)
    assert err.value.camera == "cam01"


# -------------------------------------------------------------------------------------- frames
def test_png_whose_header_claims_40000_square_is_refused_before_decoding(tmp_path):
    data = _session(tmp_path)
    _png_with_header_size(tmp_path / "frames" / "b" / "0002.png", 40000, 40000)
    manifest = write_session(tmp_path, data)
    s = CaptureSession.open(manifest)  # opening reads frame 0 only
    with pytest.raises(SessionError, match="header claims 40000x40000") as err:
        s.frame("b", 2)
    assert (err.value.camera, err.value.timestamp) == ("b", 2) and err.value.file.endswith("0002.png")
    res = _cli("inspect", str(manifest))
    assert res.exit_code == 2 and "40000x40000" in res.output and "timestamp=2" in res.output

    _png_with_header_size(tmp_path / "frames" / "a" / "0000.png", 40000, 40000)
    with pytest.raises(SessionError, match="header claims") as err:
        CaptureSession.open(manifest)
    assert (err.value.camera, err.value.timestamp) == ("a", 0)


def test_frame_symlink_leading_out_of_the_session_is_an_error(tmp_path):
    folder = tmp_path / "session"
    data = _session(folder)
    outside = tmp_path / "elsewhere.png"
    shutil.copy(folder / "frames" / "b" / "0001.png", outside)
    (folder / "frames" / "b" / "0001.png").unlink()
    (folder / "frames" / "b" / "0001.png").symlink_to(outside)
    manifest = write_session(folder, data)
    with pytest.raises(SessionError, match="outside the session folder") as err:
        CaptureSession.open(manifest)
    assert (err.value.camera, err.value.timestamp) == ("b", 1) and err.value.file.endswith("0001.png")
    assert _cli("inspect", str(manifest)).exit_code == 2
    # A link that stays inside the session folder is fine.
    (folder / "frames" / "b" / "0001.png").unlink()
    (folder / "frames" / "b" / "0001.png").symlink_to(folder / "frames" / "a" / "0001.png")
    assert CaptureSession.open(manifest).timestamps == [0, 1, 2, 3]


def test_unreadable_frame_mid_session_found_by_inspect_and_a_failed_task_for_the_dd(tmp_path):
    data = _session(tmp_path, n=6)
    bad = tmp_path / "frames" / "b" / "0003.png"
    bad.write_bytes(bad.read_bytes()[:60])  # truncated: the header survives, the pixels do not
    manifest = write_session(tmp_path, data)
    s = CaptureSession.open(manifest)
    (problem,) = check_frames(s)
    assert (problem.camera, problem.timestamp, problem.file) == ("b", 3, str(bad))
    res = _cli("inspect", str(manifest))
    assert res.exit_code == 2 and "camera=b, timestamp=3" in res.output

    sel = DifferenceDetector(s).select(s.timestamps, 0.0)  # d = 0: every readable task is selected
    assert sel.selected == [0, 1, 2, 4, 5] and sel.consumed == [0, 1, 2, 3, 4, 5]
    assert sel.unreadable[3]["camera"] == "b" and sel.unreadable[3]["file"] == str(bad)
    assert type(sel).from_dict(sel.to_dict()).unreadable == sel.unreadable
    # The session's very first task unreadable: the first readable one opens the session.
    shutil.copy(bad, tmp_path / "frames" / "a" / "0000.png")
    sel = DifferenceDetector(s).select([0, 1, 2], 0.0)
    assert sel.selected == [1, 2] and set(sel.unreadable) == {0}


def test_duplicate_timestamps_are_an_error_naming_the_timestamp(tmp_path):
    manifest = write_session(tmp_path, _session(tmp_path, timestamps=[0, 1, 1, 2]))
    with pytest.raises(SessionError, match="timestamp 1 is repeated") as err:
        CaptureSession.open(manifest)
    assert err.value.timestamp == 1 and err.value.file == str(manifest)
    res = _cli("inspect", str(manifest))
    assert res.exit_code == 2 and "repeated" in res.output
    manifest = write_session(tmp_path, _session(tmp_path, timestamps=[2, 0]))
    with pytest.raises(SessionError, match="out of order") as err:
        CaptureSession.open(manifest)
    assert err.value.timestamp == 0


# --------------------------------------------------------------------------------------- the CLI
@pytest.mark.parametrize("ratio", ["0", "-0.5", "1.5", "nan"])
def test_reconstruct_ratio_outside_0_1_exits_2(tmp_path, ratio):
    manifest = write_session(tmp_path, _session(tmp_path))
    res = _cli("reconstruct", str(manifest), "-t", "0", "-r", ratio, "--out", str(tmp_path / "out"))
    assert res.exit_code == 2 and "resizing ratio lies in" in res.output
    assert not (tmp_path / "out").exists()


def test_reconstruct_timestamp_not_in_the_session_exits_2_before_writing(tmp_path):
    manifest = write_session(tmp_path, _session(tmp_path))
    res = _cli("reconstruct", str(manifest), "-t", "99", "--out", str(tmp_path / "out"))
    assert res.exit_code == 2 and "timestamp 99 is not in the session" in res.output
    assert "timestamp=99" in res.output and "session.toml" in res.output
    assert not (tmp_path / "out").exists()  # no failed record for a task that does not exist
    res = _cli("gold", str(manifest), "--timestamps", "1,99", "--out", str(tmp_path / "gold"))
    assert res.exit_code == 2 and not (tmp_path / "gold").exists()


# -------------------------------------------------------------------------------- calibration swap
def test_colmap_name_mismatch_is_an_error_listing_both_sides(tmp_path):
    a, b = (Camera.from_dict(camera(c, "", x=x)) for c, x in (("a", -0.5), ("x", 0.5)))
    write_colmap_text([b, a], tmp_path / "model")  # file order differs from the manifest's
    data = _session(tmp_path, calibration={"format": "colmap", "path": "model"})
    data["cameras"] = [{"id": "a", "source": "frames/a"}, {"id": "b", "source": "frames/b"}]
    manifest = write_session(tmp_path, data)
    # Before: paired by file order, "a" got x's pose although its name matched exactly.
    with pytest.raises(CalibrationError, match=r"no cameras \['b'\]") as err:
        CaptureSession.open(manifest)
    msg = str(err.value)
    assert "['a', 'b']" in msg and "['x', 'a']" in msg and err.value.camera == "b"
    res = _cli("inspect", str(manifest))
    assert res.exit_code == 2 and "never by order" in res.output
    data["cameras"][1]["calibration_id"] = "x"
    s = _open(tmp_path, data)
    assert s.camera("a").center == pytest.approx(a.center) and s.camera("b").center == pytest.approx(b.center)


def test_caliscope_name_mismatch_is_an_error_listing_both_sides(tmp_path):
    (tmp_path / "camera_array.toml").write_text(
        _caliscope_toml({"0": _caliscope_entry(0), "1": _caliscope_entry(1, x=0.5)})
    )
    data = _session(tmp_path, calibration={"format": "caliscope", "path": "camera_array.toml"})
    data["cameras"] = [{"id": "cam_0", "source": "frames/a"}, {"id": "cam_5", "source": "frames/b"}]
    with pytest.raises(CalibrationError, match=r"\['cam_0', 'cam_5'\].*\['cam_0', 'cam_1'\]") as err:
        _open(tmp_path, data)
    assert err.value.camera == "cam_5" and err.value.file.endswith("camera_array.toml")
    data["cameras"][1]["id"] = "cam_1"
    assert _open(tmp_path, data).camera("cam_1").center == pytest.approx([0.5, 0.0, -2.0])


def test_console_script_exits_2_without_a_traceback(tmp_path):
    import subprocess
    import sys

    manifest = write_session(tmp_path, _session(tmp_path, fps="fast"))
    exe = Path(sys.executable).with_name("edgerecon")
    if not exe.is_file():
        pytest.skip(f"{exe} is not installed")
    res = subprocess.run([str(exe), "inspect", str(manifest)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "Traceback" not in res.stderr and "fps = 'fast'" in res.stderr


# ===================================================================================== properties
EXAMPLES = int(os.environ.get("EDGERECON_HYPOTHESIS_EXAMPLES", "60"))
RUNS: collections.Counter[str] = collections.Counter()  # examples run and their outcome, per target
_BASE = Path(tempfile.mkdtemp(prefix="edgerecon-fuzz-"))
PROPERTY = settings(
    max_examples=EXAMPLES,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)

HOSTILE = st.one_of(
    st.sampled_from(
        [
            float("nan"),
            float("inf"),
            -float("inf"),
            1e308,
            -1e308,
            10**30,
            -(10**30),
            0,
            -1,
            0.5,
            1e-300,
            "",
            "abc",
            "1",
            "nan",
            True,
            False,
            [],
            {},
            [[]],
            [1, 2],
            ["a", "b"],
            [[1.0, 0.0], [0.0, 1.0]],
            [float("nan")] * 3,
            {"a": 1},
            "frames/a",
            "../x",
            "\x00",
            {"format": "qualisys", "path": "frames/a/0000.png"},
            {"format": "middlebury", "path": "frames"},
            {"format": "caliscope", "path": "session.toml"},
            {"format": "colmap", "path": "frames/a"},
            {"format": 5},
            {"kind": "golden", "path": "../.."},
            {"depth_range": [1.0, "x"]},
        ]
    ),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=5),
    st.lists(st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3), min_size=2, max_size=4),
)
HOSTILE_TEXT = st.one_of(
    st.sampled_from(
        [
            "nan",
            "inf",
            "-inf",
            "1e400",
            "-1e400",
            "1e308",
            "0",
            "-1",
            "",
            "x",
            "1e-320",
            "99999999999999999999999",
            "0x10",
            "1_000",
        ]
    ),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(2**70), 2**70).map(str),
    st.text(alphabet=st.characters(blacklist_categories=["Cs", "Cc"]), max_size=8),
)


def _outcome(target: str, fn, *args: Any) -> None:
    """Run `fn`: it returns, or raises the project's error; anything else fails the property."""
    RUNS[f"{target}:examples"] += 1
    try:
        fn(*args)
    except SessionError:
        RUNS[f"{target}:error"] += 1
    else:
        RUNS[f"{target}:ok"] += 1


def _fresh(name: str) -> Path:
    return Path(tempfile.mkdtemp(prefix=f"{name}-", dir=_BASE))


def _mutate_dict(draw, d: dict[str, Any], keys: list[str]) -> None:
    key = draw(st.sampled_from(keys))
    if draw(st.integers(0, 4)) == 0:
        d.pop(key, None)
    else:
        d[key] = draw(HOSTILE)


@st.composite
def _mutated_text(draw, text: str) -> str:
    """`text` with a few of its numbers/words replaced by hostile ones, lines dropped or the file cut."""
    import re

    tokens = re.split(r"(\s+|[=\"<>/\[\],{}])", text)
    spots = [i for i, t in enumerate(tokens) if t and not t.isspace() and t not in '="<>/[],{}']
    numbers = [i for i in spots if re.fullmatch(r"-?[\d.]+(e-?\d+)?", tokens[i])]
    for _ in range(draw(st.integers(1, 3))):
        pool = numbers if numbers and draw(st.booleans()) else spots  # values are where the bugs live
        if pool:
            tokens[draw(st.sampled_from(pool))] = draw(HOSTILE_TEXT)
    out = "".join(tokens)
    cut = draw(st.integers(0, 6))
    if cut == 0:
        out = out[: draw(st.integers(0, len(out)))]
    elif cut == 1:
        lines = out.splitlines()
        if lines:
            lines.pop(draw(st.integers(0, len(lines) - 1)))
        out = "\n".join(lines)
    return out


# A small valid session (PNG folders, inline cameras) and calibration files, built once.
_SESSION = _BASE / "session"
_MANIFEST = _session(_SESSION, n=3)
_CAMS = [Camera.from_dict(camera(c, "", x=0.4 * i)) for i, c in enumerate(("a", "b"))]
_QUALISYS = _qualisys_xml(_CAMS)
_CALISCOPE = _caliscope_toml({"0": _caliscope_entry(0), "1": _caliscope_entry(1, x=0.5, rotation_count=1)})
_MIDDLEBURY = "2\n" + "".join(
    f"{c.id}.png " + " ".join(repr(float(v)) for v in (*c.K.ravel(), *c.R.ravel(), *c.t)) + "\n"
    for c in _CAMS
)
write_colmap_text(_CAMS, _BASE / "colmap")
_COLMAP = {n: (_BASE / "colmap" / n).read_text() for n in ("cameras.txt", "images.txt")}
CAM_KEYS = ["id", "source", "K", "dist", "R", "t", "width", "height", "rotation_count", "calibration_id"]
TOP_KEYS = [
    "name",
    "fps",
    "timestamps",
    "cameras",
    "calibration",
    "scene",
    "reference",
    "frame_count_policy",
    "size_policy",
    "crop_anchor",
    "max_crop_px",
]


def _shared(*parts: str) -> str | None:
    p = SHARED.joinpath(*parts)
    return p.read_text() if p.is_file() else None


@PROPERTY
@given(st.data())
def test_property_manifest_opens_or_raises_session_error(data):
    import copy

    d = copy.deepcopy(_MANIFEST)
    for _ in range(data.draw(st.integers(1, 3))):
        if data.draw(st.booleans()):
            _mutate_dict(data.draw, d, TOP_KEYS)
        elif isinstance(d.get("cameras"), list) and d["cameras"] and isinstance(d["cameras"][0], dict):
            _mutate_dict(data.draw, data.draw(st.sampled_from(d["cameras"])), CAM_KEYS)
    _outcome("manifest", CaptureSession.from_dict, d, _SESSION, _SESSION / "session.toml")


@PROPERTY
@given(_mutated_text(write_session(_BASE / "text", {**_MANIFEST}).read_text()))
def test_property_manifest_text_opens_or_raises_session_error(text):
    folder = _BASE / "text"
    if not (folder / "frames").exists():
        shutil.copytree(_SESSION / "frames", folder / "frames")
    (folder / "session.toml").write_text(text)
    _outcome("manifest_text", CaptureSession.open, folder / "session.toml")


@PROPERTY
@given(st.data())
def test_property_qualisys_reads_or_raises_calibration_error(data):
    base = _QUALISYS
    real = _shared("pose2sim_single", "calibration", "Calib.qca.txt")
    if real is not None and data.draw(st.booleans()):
        base = real
    path = _fresh("qualisys") / "Calib.qca.txt"
    path.write_text(data.draw(_mutated_text(base)))
    _outcome("qualisys", read_qualisys, path)


@PROPERTY
@given(st.data())
def test_property_caliscope_reads_or_raises_calibration_error(data):
    import tomllib

    real = _shared("caliscope_4cam", "camera_array.toml")
    base = real if real is not None and data.draw(st.booleans()) else _CALISCOPE
    path = _fresh("caliscope") / "camera_array.toml"
    if data.draw(st.booleans()):  # mutate values through the parsed TOML, so types change too
        d = tomllib.loads(base)
        entries = d.get("cameras", {})
        for _ in range(data.draw(st.integers(1, 3))):
            entry = entries[data.draw(st.sampled_from(sorted(entries)))]
            _mutate_dict(data.draw, entry, [*entry, "ignore", "cam_id"])
        path.write_text(_caliscope_toml(entries))
    else:
        path.write_text(data.draw(_mutated_text(base)))

    def both(p: Path) -> None:
        read_caliscope(p)
        read_caliscope(p, turned=False)

    _outcome("caliscope", both, path)


@PROPERTY
@given(st.data())
def test_property_middlebury_reads_or_raises_calibration_error(data):
    folder = _fresh("middlebury")
    real = _shared("middlebury_temple", "templeSR_par.txt")
    if real is not None and data.draw(st.booleans()):
        path = folder / "templeSR_par.txt"
        path.write_text(data.draw(_mutated_text(real)))
        _outcome("middlebury", read_middlebury, path, (640, 480))
        return
    for c in _CAMS:
        cv2.imwrite(str(folder / f"{c.id}.png"), np.zeros((H, W, 3), np.uint8))
    path = folder / "x_par.txt"
    path.write_text(data.draw(_mutated_text(_MIDDLEBURY)))
    _outcome("middlebury", read_middlebury, path)


@PROPERTY
@given(st.data())
def test_property_colmap_reads_or_raises_calibration_error(data):
    folder = _fresh("colmap")
    which = data.draw(st.sampled_from(sorted(_COLMAP)))
    for name, text in _COLMAP.items():
        (folder / name).write_text(data.draw(_mutated_text(text)) if name == which else text)
    _outcome("colmap", read_colmap_text, folder)


@pytest.fixture(scope="module", autouse=True)
def _clean_base():
    yield
    shutil.rmtree(_BASE, ignore_errors=True)


def test_a_live_frame_whose_header_claims_40000_square_is_refused_before_decoding(tmp_path):
    """A live camera folder's frames are read as the offline ones are: the header's size first."""
    import cv2
    from edgerecon.tasks.capture.live import TimestampFolderSource

    folder = tmp_path / "cam"
    folder.mkdir()
    good, bad = folder / "000000.png", folder / "000001.png"
    for p in (good, bad):
        cv2.imwrite(str(p), np.zeros((8, 12, 3), np.uint8))
    _png_with_header_size(bad, 40000, 40000)
    src = TimestampFolderSource(folder, "a", {0: good, 1: bad})
    assert src.read(0).shape == (8, 12, 3)
    with pytest.raises(SessionError, match="header claims 40000x40000") as err:
        src.read(1)
    assert (err.value.camera, err.value.timestamp) == ("a", 1) and err.value.file.endswith("000001.png")
