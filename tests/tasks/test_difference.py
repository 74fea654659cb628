"""The difference detector (paper Sec. 4.2): the metric on real video, the fast implementation against the
reference, and the selection semantics on small synthetic frames."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from edgerecon.tasks.capture.session import CaptureSession
from edgerecon.tasks.difference import (
    DifferenceDetector,
    Selection,
    changed_fraction,
    changed_fraction_reference,
    normalise,
    prepare,
)
from typer.testing import CliRunner

POSE2SIM_TASKS = 41  # the first 41 timestamps are enough for the real-video checks


class MemoryFrames:
    """Decoded gray frames kept in memory: lets several detectors difference the same frames."""

    def __init__(self, frames: dict[str, list[np.ndarray]]) -> None:
        self.frames = frames
        self.camera_ids = list(frames)

    def frame(self, camera_id: str, timestamp: int, r: float = 1.0, *, gray: bool = False) -> np.ndarray:
        return self.frames[camera_id][timestamp]


@pytest.fixture(scope="module")
def pose2sim_gray() -> MemoryFrames:
    from sessionkit import shared_data

    session = CaptureSession.open(shared_data("pose2sim_single"))
    return MemoryFrames(
        {c: [session.frame(c, t, gray=True) for t in range(POSE2SIM_TASKS)] for c in session.camera_ids}
    )


def synthetic(n: int, speed: float = 2.0, cams: int = 2, size: tuple[int, int] = (96, 64)) -> MemoryFrames:
    """n frames per camera: a blurred random texture with a bright disk moving `speed` px per frame."""
    w, h = size
    out: dict[str, list[np.ndarray]] = {}
    for c in range(cams):
        rng = np.random.default_rng(c)
        base = cv2.GaussianBlur(rng.integers(30, 200, (h, w), dtype=np.uint8), (5, 5), 0)
        seq = []
        for i in range(n):
            img = base.copy()
            cv2.circle(img, (int(10 + speed * i) % w, h // 2), 8, 250, -1)
            seq.append(img)
        out[f"cam{c}"] = seq
    return MemoryFrames(out)


# ------------------------------------------------------------------------------ real video
def person_and_static(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two crops of equal area of a pose2sim frame: the middle of the upper half, where the person moves
    in every view, and the bottom strip (floor mats and the plate's edge), which stays still."""
    h, w = img.shape
    return img[h // 4 : h // 2, w // 4 : 3 * w // 4], img[7 * h // 8 :, :]


def test_moving_person_scores_higher_than_static_crop(pose2sim_gray: MemoryFrames) -> None:
    person, static = [], []
    for cam in pose2sim_gray.camera_ids:
        (pa, sa), (pb, sb) = (person_and_static(pose2sim_gray.frame(cam, t)) for t in (0, 30))
        person.append(changed_fraction_reference(normalise(pa), normalise(pb)))
        static.append(changed_fraction_reference(normalise(sa), normalise(sb)))
        # The fast metric on the same crops tells them apart just as well.
        assert changed_fraction(prepare(pa), prepare(pb)) > 5 * changed_fraction(prepare(sa), prepare(sb))
    assert np.mean(person) > 0.1
    assert np.mean(person) > 10 * np.mean(static), (person, static)


def test_score_grows_against_last_reconstructed_but_not_previous(pose2sim_gray: MemoryFrames) -> None:
    dd = DifferenceDetector(pose2sim_gray)
    against_first = [dd.score(0, k) for k in range(1, 21)]
    against_previous = [dd.score(k - 1, k) for k in range(1, 21)]
    assert against_first[0] < 0.01 < against_first[3]  # passes 0.01 a few frames after task 0
    assert against_first[-1] > 0.04
    assert all(b > a for a, b in zip(against_first, against_first[4:], strict=False))  # grows
    assert max(against_previous) < 0.012
    # Hence selection against the previous frame would keep nothing at d = 0.012; the DD does.
    assert len(dd.select(range(21), 0.012).selected) > 3


def test_fast_makes_the_reference_decisions_on_real_video(pose2sim_gray: MemoryFrames) -> None:
    reference = DifferenceDetector(pose2sim_gray, fast=False)
    fast = DifferenceDetector(pose2sim_gray)
    for d in (0.01, 0.04):
        ref_sel = reference.select(range(POSE2SIM_TASKS), d)
        fast_sel = fast.select(range(POSE2SIM_TASKS), d)
        assert fast_sel.selected == ref_sel.selected
        assert 1 < len(ref_sel.selected) < POSE2SIM_TASKS
    # At full resolution the table-driven metric is the reference's, to the last bit.
    exact = DifferenceDetector(pose2sim_gray, scale=1.0)
    for i, j in [(0, 1), (0, 7), (5, 40)]:
        assert exact.score(i, j) == reference.score(i, j)
    # The quarter-resolution sample estimates the full-resolution score closely.
    np.testing.assert_allclose(fast.score(0, 20), reference.score(0, 20), rtol=0.03)


def test_detector_reads_a_real_capture_session(pose2sim: Path) -> None:
    session = CaptureSession.open(pose2sim)
    sel = DifferenceDetector(session).select(session.timestamps[:12], 0.02)
    assert sel.selected[0] == 0 and len(sel.selected) >= 2
    assert sel.consumed == list(range(12))
    assert sel.decode_s > 0 and sel.diff_s > 0


# ------------------------------------------------------------------------------ metric
def test_fast_metric_is_bit_identical_to_reference_at_full_resolution() -> None:
    rng = np.random.default_rng(7)
    for k in range(6):
        a = rng.integers(0, 256, (40, 50), dtype=np.uint8)
        b = np.clip(a.astype(int) + rng.integers(-40, 40, a.shape), 0, 255).astype(np.uint8)
        if k == 1:
            b = (b // 3 + 60).astype(np.uint8)  # another min and max: another normalisation
        if k == 2:
            b[:] = 128  # a flat frame normalises to 0.1 everywhere
        ref = changed_fraction_reference(normalise(a), normalise(b))
        assert changed_fraction(prepare(a, 1.0), prepare(b, 1.0)) == ref
        assert 0.0 <= ref <= 1.0


def test_metric_ignores_exposure_but_sees_motion() -> None:
    frames = synthetic(6).frames["cam0"]
    darker = (frames[0].astype(np.float32) * 0.5 + 40).round().astype(np.uint8)  # gain and offset
    assert changed_fraction_reference(normalise(frames[0]), normalise(darker)) == 0.0
    assert changed_fraction(prepare(frames[0], 1.0), prepare(darker, 1.0)) == 0.0
    assert changed_fraction(prepare(frames[0], 1.0), prepare(frames[0], 1.0)) == 0.0
    assert changed_fraction_reference(normalise(frames[0]), normalise(frames[5])) > 0.01


def test_metric_rejects_bad_input() -> None:
    img = np.zeros((8, 8), np.uint8)
    with pytest.raises(ValueError, match="dtype"):
        prepare(img.astype(np.float32))
    with pytest.raises(ValueError, match="scale"):
        prepare(img, 0.0)
    with pytest.raises(ValueError, match="shape"):
        prepare(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="shape"):
        changed_fraction(prepare(img, 1.0), prepare(np.zeros((8, 9), np.uint8), 1.0))


# ------------------------------------------------------------------------------ selection
def test_first_task_is_always_selected() -> None:
    dd = DifferenceDetector(synthetic(8))
    sel = dd.select(range(8), 1.0)  # no score can exceed 1
    assert sel.selected == [0] and sel.reference_ts == 0
    assert sel.consumed == list(range(8))
    assert sorted(sel.scores) == list(range(1, 8))  # the first is selected without a comparison


def test_each_task_is_compared_with_the_last_selected() -> None:
    frames = synthetic(30, speed=0.5)
    dd = DifferenceDetector(frames)
    step = [dd.score(k - 1, k) for k in range(1, 30)]
    d = 2.5 * max(step)  # no single step crosses d: only accumulated motion does
    sel = dd.select(range(30), d)
    assert len(sel.selected) > 2
    last = 0
    for ts in range(1, 30):
        assert sel.scores[ts] == dd.score(last, ts)
        assert (ts in sel.selected) == (sel.scores[ts] > d)
        if ts in sel.selected:
            last = ts
    assert sel.reference_ts == sel.selected[-1] == last


def test_max_selected_ends_the_window_and_the_next_one_continues() -> None:
    frames = synthetic(40, speed=3.0)
    whole = DifferenceDetector(frames).select(range(40), 0.01)
    assert len(whole.selected) > 6
    dd = DifferenceDetector(frames)
    first = dd.select(range(40), 0.01, max_selected=3)
    assert len(first.selected) == 3
    assert first.consumed == list(range(first.selected[-1] + 1))
    assert first.reference_ts == first.selected[-1]
    rest = dd.select(range(first.consumed[-1] + 1, 40), 0.01, reference_ts=first.reference_ts)
    assert first.selected + rest.selected == whole.selected
    assert rest.consumed[-1] == 39


def test_selection_round_trips_through_json() -> None:
    sel = DifferenceDetector(synthetic(10)).select(range(10), 0.01)
    back = Selection.from_dict(json.loads(sel.to_json()))
    assert back == sel
    assert 0 < back.ratio <= 1


def test_select_rejects_bad_windows() -> None:
    dd = DifferenceDetector(synthetic(6))
    with pytest.raises(ValueError, match="threshold"):
        dd.select(range(6), -0.1)
    with pytest.raises(ValueError, match="increasing"):
        dd.select([0, 2, 1], 0.01)
    with pytest.raises(ValueError, match="reference_ts"):
        dd.select([2, 3], 0.01, reference_ts=2)
    with pytest.raises(ValueError, match="empty"):
        dd.select([], 0.01)
    with pytest.raises(ValueError, match="max_selected"):
        dd.select(range(6), 0.01, max_selected=0)
    assert dd.select([], 0.01, reference_ts=5).selected == []  # an empty later window is fine


# ------------------------------------------------------------------------------ CLI
def write_png_session(folder: Path, frames: MemoryFrames) -> Path:
    """A session.toml with inline cameras over PNG folders."""
    lines = ['name = "synthetic"', "fps = 10.0"]
    for cam in frames.camera_ids:
        seq = frames.frames[cam]
        (folder / cam).mkdir(parents=True)
        for i, img in enumerate(seq):
            cv2.imwrite(str(folder / cam / f"{i:04d}.png"), img)
        h, w = seq[0].shape
        lines += [
            "",
            "[[cameras]]",
            f'id = "{cam}"',
            f'source = "{cam}"',
            f"K = [[80.0, 0.0, {(w - 1) / 2}], [0.0, 80.0, {(h - 1) / 2}], [0.0, 0.0, 1.0]]",
            "dist = [0.0, 0.0, 0.0, 0.0, 0.0]",
            "R = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]",
            "t = [0.0, 0.0, 2.0]",
            f"width = {w}",
            f"height = {h}",
        ]
    manifest = folder / "session.toml"
    manifest.write_text("\n".join(lines) + "\n")
    return manifest


def test_cli_dd_prints_and_writes_the_selection(tmp_path: Path) -> None:
    from edgerecon.flows.cli import app

    frames = synthetic(12, speed=3.0)
    manifest = write_png_session(tmp_path / "s", frames)
    expected = DifferenceDetector(frames).select(range(12), 0.02)
    runner = CliRunner()
    for mode in ("--fast", "--reference"):
        out = tmp_path / f"sel{mode}.json"
        result = runner.invoke(app, ["dd", str(manifest), "--threshold", "0.02", "--out", str(out), mode])
        assert result.exit_code == 0, result.output
        assert f"selected {len(expected.selected)}" in result.output
        written = Selection.from_dict(json.loads(out.read_text()))
        assert written.selected == expected.selected
        assert written.consumed == list(range(12))
    bad = runner.invoke(app, ["dd", str(manifest), "--threshold", "2"])
    assert bad.exit_code != 0


# ------------------------------------------------------------------------------ issue 22: reading less
THRESHOLDS = (0.005, 0.01, 0.02, 0.04)


def todays_selection(
    frames: dict[str, list[np.ndarray]], ts: list[int], d: float
) -> tuple[list[int], dict[int, float]]:
    """The DD's rule before issue 22, written plainly with the float reference metric on fully decoded
    frames: each task's score against the last selected task over every 4th row and column from 2
    (normalised with the whole frame's min and max), re-scored on every pixel within 10 % of d."""
    from edgerecon.tasks.difference import normalise_levels

    def score(i: int, j: int, exact: bool) -> float:
        out = []
        for seq in frames.values():
            a, b = seq[i], seq[j]
            if exact:
                out.append(changed_fraction_reference(normalise(a), normalise(b)))
            else:
                na = normalise_levels(a[2::4, 2::4], int(a.min()), int(a.max()))
                nb = normalise_levels(b[2::4, 2::4], int(b.min()), int(b.max()))
                out.append(changed_fraction_reference(na, nb))
        return float(np.mean(out))

    ref, selected, scores = ts[0], [ts[0]], {}
    for t in ts[1:]:
        s = score(ref, t, exact=False)
        if abs(s - d) <= 0.1 * d:
            s = score(ref, t, exact=True)
        scores[t] = s
        if s > d:
            selected.append(t)
            ref = t
    return selected, scores


def opencv_gray(session: CaptureSession, ts: list[int]) -> dict[str, list[np.ndarray]]:
    """The frames as OpenCV's own decoder makes them gray (an image file: imdecode IMREAD_GRAYSCALE)."""
    from edgerecon.tasks.capture.frames import ImageFolderSource

    out = {}
    for cam in session.camera_ids:
        src = session.sources[cam]
        assert isinstance(src, ImageFolderSource)
        out[cam] = [cv2.imdecode(np.fromfile(str(src.files[t]), np.uint8), cv2.IMREAD_GRAYSCALE) for t in ts]
    return out


@pytest.fixture(scope="module")
def rendered_bmp(tmp_path_factory) -> CaptureSession:
    from edgerecon.tasks.render.session import render_session

    out = tmp_path_factory.mktemp("walk_bmp")
    # 161 px wide: every BMP row is padded (483 -> 484 bytes) and the SIMD conversions have a tail.
    render_session("walk", out, cameras=3, timestamps=40, width=161, height=91)
    return CaptureSession.open(out)


def test_bmp_frames_read_as_opencv_decodes_them_gray(rendered_bmp: CaptureSession) -> None:
    """The rendered BMP frames are read through the faster conversions, each checked on all 2**24
    colours against OpenCV's BMP gray decode, and are the same pixels, extremes and sample."""
    from edgerecon.tasks.capture import frames

    assert frames._bmp_shortcuts() == (True, True)  # the exhaustive check held on this OpenCV build
    ts = rendered_bmp.timestamps[:12]
    want = opencv_gray(rendered_bmp, ts)
    for cam in rendered_bmp.camera_ids:
        src = rendered_bmp.sources[cam]
        assert src.files[0].suffix == ".bmp"
        for t in ts:
            g = want[cam][t]
            lum = src.read_luma(t, 4)
            assert not lum.has_full  # the lazy path was taken
            assert (lum.lo, lum.hi) == (int(g.min()), int(g.max()))
            assert np.array_equal(lum.sample, g[2::4, 2::4])
            assert np.array_equal(lum.full(), g)
            assert np.array_equal(rendered_bmp.frame(cam, t, gray=True), g)


@pytest.mark.parametrize("candidates_max", [0, 2048])
@pytest.mark.parametrize("row_stripes", [False, True])
@pytest.mark.parametrize("top_down", [False, True])
def test_bmp_luma_on_hand_made_frames(
    tmp_path: Path, top_down: bool, row_stripes, candidates_max, monkeypatch
) -> None:
    """Random colours with the extremes in odd places, half the frame at an extreme, odd sizes, a
    top-down file, read whole or one row at a time, the pixels that may hold an extreme converted one by
    one or with their whole stripe: the same gray as OpenCV's decoder; a truncated BMP is still OpenCV's
    to refuse."""
    from edgerecon.tasks.capture import frames
    from edgerecon.tasks.capture.frames import imread, imread_luma
    from edgerecon.tasks.errors import SessionError

    monkeypatch.setattr(frames, "_CANDIDATES_MAX", candidates_max)
    if row_stripes:
        monkeypatch.setattr(frames, "_STRIPE_BYTES", 1)  # one row a stripe

    rng = np.random.default_rng(3)
    for k, (w, h) in enumerate([(37, 23), (64, 48), (101, 7), (96, 40)]):
        img = rng.integers(20, 236, (h, w, 3), dtype=np.uint8)
        img[h - 1, w - 1] = (255, 255, 255) if k != 1 else img[h - 1, w - 1]
        img[0, w // 2] = (0, 0, 1)
        if k == 1:
            img[: h // 2] = (250, 252, 251)  # half the frame at the brightest level
        ok, buf = cv2.imencode(".bmp", img)
        assert ok
        data = bytearray(buf.tobytes())
        if top_down:  # rows top to bottom, announced by a negative height
            row = (w * 3 + 3) // 4 * 4
            off = int.from_bytes(data[10:14], "little")
            rows = [data[off + i * row : off + (i + 1) * row] for i in range(h)]
            data[off:] = b"".join(reversed(rows))
            data[22:26] = (-h).to_bytes(4, "little", signed=True)
        path = tmp_path / f"f{k}.bmp"
        path.write_bytes(bytes(data))
        g = cv2.imdecode(np.frombuffer(bytes(data), np.uint8), cv2.IMREAD_GRAYSCALE)
        assert g.shape == (h, w)
        for step in (1, 2, 4):
            lum = imread_luma(path, step)
            s0 = step // 2
            assert (lum.lo, lum.hi, lum.width, lum.height) == (int(g.min()), int(g.max()), w, h)
            assert np.array_equal(lum.sample, g[s0::step, s0::step])
            assert np.array_equal(lum.full(), g)
        assert np.array_equal(imread(path, cv2.IMREAD_GRAYSCALE), g)
    cut = tmp_path / "cut.bmp"
    cut.write_bytes(path.read_bytes()[:80])
    with pytest.raises(SessionError):
        imread_luma(cut, 4)
    # The full frame is read again on demand: a file rewritten meanwhile is refused, not mixed in.
    lum = imread_luma(path, 4)
    path.write_bytes(path.read_bytes()[:-3] + b"\x00\x00\x00")
    os.utime(path, ns=(1, 1))
    with pytest.raises(SessionError, match="changed"):
        lum.full()


def test_decisions_are_todays_on_a_rendered_bmp_session(rendered_bmp: CaptureSession) -> None:
    """Old against new: the detector reading the session's files makes the decisions (and scores) of
    the pre-issue-22 rule on OpenCV's own gray frames, at thresholds where it re-checks often."""
    ts = rendered_bmp.timestamps
    frames = opencv_gray(rendered_bmp, ts)
    refined = 0
    for d in THRESHOLDS:
        sel = DifferenceDetector(rendered_bmp).select(ts, d)
        want_sel, want_scores = todays_selection(frames, ts, d)
        assert sel.selected == want_sel, d
        assert sel.scores == want_scores, d
        refined += sel.refined
    assert refined > 0  # the full-resolution re-check was exercised too


def test_decisions_are_todays_on_real_video(pose2sim_gray: MemoryFrames, pose2sim: Path) -> None:
    """Old against new on the real pose2sim capture, read from its videos by the detector."""
    session = CaptureSession.open(pose2sim)
    ts = list(range(POSE2SIM_TASKS))
    for d in THRESHOLDS:
        sel = DifferenceDetector(session).select(ts, d)
        want_sel, want_scores = todays_selection(pose2sim_gray.frames, ts, d)
        assert sel.selected == want_sel, d
        assert sel.scores == want_scores, d


def test_decisions_are_todays_on_turned_real_video(caliscope: Path) -> None:
    """Old against new on caliscope's webcams (two of them turned): frames through the session's
    gray read, as before."""
    session = CaptureSession.open(caliscope)
    ts = session.timestamps[:24]
    frames = {c: [session.frame(c, t, gray=True) for t in ts] for c in session.camera_ids}
    for d in THRESHOLDS:
        sel = DifferenceDetector(session).select(ts, d)
        want = todays_selection(frames, list(range(len(ts))), d)
        assert sel.selected == [ts[i] for i in want[0]], d
        assert sel.scores == {ts[i]: v for i, v in want[1].items()}, d


@pytest.mark.parametrize("candidates_max", [0, 2048])
@pytest.mark.parametrize("stripe_bytes", [1 << 19, 1])
def test_bmp_extremes_where_the_fast_gray_is_one_level_off(
    tmp_path: Path, stripe_bytes, candidates_max, monkeypatch
) -> None:
    """COLOR_BGR2GRAY finds the extremes only to within one level: a frame whose brightest pixel by it
    is not the brightest by OpenCV's BMP gray decode (and the same for the darkest) still gets the exact
    min and max, read whole or one row at a time (the true extremes then lie in other rows, read later
    than the fast gray's), the candidate pixels converted alone or with their stripe."""
    from edgerecon.tasks.capture import frames
    from edgerecon.tasks.capture.frames import imread_luma

    monkeypatch.setattr(frames, "_STRIPE_BYTES", stripe_bytes)
    monkeypatch.setattr(frames, "_CANDIDATES_MAX", candidates_max)

    v = np.arange(1 << 24, dtype=np.uint32)
    bgr = np.stack([v & 255, (v >> 8) & 255, v >> 16], axis=-1).astype(np.uint8).reshape(4096, 4096, 3)
    b, g, r = (bgr[..., i].astype(np.int32) for i in range(3))
    exact = ((1868 * b + 9617 * g + 4899 * r + 8192) >> 14).reshape(-1)
    fast = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.int32).reshape(-1)
    colours = bgr.reshape(-1, 3)

    def colour(exact_level: int, fast_level: int) -> np.ndarray:
        return colours[np.flatnonzero((exact == exact_level) & (fast == fast_level))[0]]

    img = np.full((20, 30, 3), 128, np.uint8)
    # Brightest by the fast gray: 201 (exactly 200), first in the scan; brightest exactly: 201 (fast 200).
    img[0, 0], img[19, 29] = colour(200, 201), colour(201, 200)
    # Darkest by the fast gray: 49 (exactly 50), first; darkest exactly: 49 (fast 50).
    img[0, 1], img[19, 28] = colour(50, 49), colour(49, 50)
    ok, buf = cv2.imencode(".bmp", img)
    assert ok
    path = tmp_path / "off_by_one.bmp"
    path.write_bytes(buf.tobytes())
    want = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    fast_img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    assert (int(fast_img.min()), int(fast_img.max())) == (49, 201)
    assert (int(want.min()), int(want.max())) == (49, 201)
    # The fast gray's own extremes sit where the exact level is one off: the scan must find the others.
    assert want.reshape(-1)[np.argmax(fast_img)] == 200 and want.reshape(-1)[np.argmin(fast_img)] == 50
    lum = imread_luma(path, 4)
    assert (lum.lo, lum.hi) == (49, 201)
    assert np.array_equal(lum.sample, want[2::4, 2::4])
