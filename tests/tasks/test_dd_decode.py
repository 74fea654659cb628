"""The DD reading a task's image frames on several threads at once (issue 22, "a DD that decodes less"):
the same selections, scores, re-checks and unreadable-frame records as reading them one by one, the
frames read off the caller's thread, and a forked child that still reads (it never waits on its
parent's threads)."""

from __future__ import annotations

import multiprocessing
import shutil
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from edgerecon.tasks import difference
from edgerecon.tasks.capture.session import CaptureSession
from edgerecon.tasks.difference import DifferenceDetector

THRESHOLDS = (0.005, 0.01, 0.02, 0.04)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from edgerecon.tasks.render.session import render_session

    out = tmp_path_factory.mktemp("walk_threads")
    # 161 px wide: padded BMP rows; 4 cameras on a pool of 3 threads: some threads read two frames.
    render_session("walk", out, cameras=4, timestamps=24, width=161, height=91)
    return out


@pytest.fixture
def pool() -> ThreadPoolExecutor:
    """A real pool of 3 threads, so that the reads are threaded on any machine (one core included)."""
    with ThreadPoolExecutor(3, thread_name_prefix="test-dd-read") as ex:
        yield ex


def _select_all(path: Path) -> dict[float, tuple[list[int], dict[int, float], int]]:
    session = CaptureSession.open(path)
    out = {}
    for d in THRESHOLDS:
        sel = DifferenceDetector(session).select(session.timestamps, d)
        out[d] = (sel.selected, sel.scores, sel.refined)
    return out


def test_threaded_reads_decide_as_serial_reads(rendered: Path, pool: ThreadPoolExecutor, monkeypatch) -> None:
    """Every selection, score and re-check count is the same whether a task's frames are read on a pool
    of threads or one after the other on the caller's thread."""
    monkeypatch.setattr(difference, "_read_pool", lambda: pool)
    threaded = _select_all(rendered)
    monkeypatch.setattr(difference, "_read_pool", lambda: None)
    serial = _select_all(rendered)
    assert threaded == serial
    assert sum(refined for _, _, refined in threaded.values()) > 0  # the full frames were read threaded too


def test_frames_are_read_on_the_pool(rendered: Path, pool: ThreadPoolExecutor, monkeypatch) -> None:
    """The detector hands each camera's frame to the pool: no frame is read on the caller's thread, and
    more than one thread reads."""
    monkeypatch.setattr(difference, "_read_pool", lambda: pool)
    session = CaptureSession.open(rendered)
    readers: list[str] = []
    for cam in session.camera_ids:
        src = session.sources[cam]
        inner = src.read_luma

        def spy(index: int, step: int = 1, inner=inner):
            readers.append(threading.current_thread().name)
            return inner(index, step)

        monkeypatch.setattr(src, "read_luma", spy)
    DifferenceDetector(session).select(session.timestamps, 0.01)
    assert len(readers) == len(session.timestamps) * len(session.camera_ids)
    assert threading.current_thread().name not in readers
    assert all(name.startswith("test-dd-read") for name in readers)
    assert len(set(readers)) > 1


def test_an_unreadable_frame_is_reported_as_when_read_in_order(
    rendered: Path, tmp_path: Path, pool: ThreadPoolExecutor, monkeypatch
) -> None:
    """Two cameras' frames of one task cut short: the task is recorded unreadable with the first of them
    in camera order (as reading them one by one reports it), and the window goes on."""
    copy = tmp_path / "session"
    shutil.copytree(rendered, copy)
    session = CaptureSession.open(copy)
    cams = session.camera_ids
    for cam in (cams[1], cams[3]):
        f = session.sources[cam].files[5]
        f.write_bytes(f.read_bytes()[:100])
    records = {}
    for name, p in (("threaded", pool), ("serial", None)):
        monkeypatch.setattr(difference, "_read_pool", lambda p=p: p)
        sel = DifferenceDetector(CaptureSession.open(copy)).select(session.timestamps, 0.01)
        assert 5 in sel.unreadable and 5 not in sel.selected and 5 not in sel.scores, name
        assert sel.consumed == session.timestamps, name
        records[name] = sel.unreadable
    assert records["threaded"] == records["serial"]
    assert records["threaded"][5]["camera"] == cams[1]


def _child_select(path: str, d: float) -> tuple[list[int], dict[int, float]]:
    session = CaptureSession.open(Path(path))
    sel = DifferenceDetector(session).select(session.timestamps, d)
    return sel.selected, sel.scores


def test_a_forked_child_reads_on_its_own_threads(rendered: Path) -> None:
    """The process's own pool once used, a forked child (a worker started by fork) gets a pool of its own:
    its selection completes and is the parent's. A pool inherited across the fork would never run the
    reads (its threads do not exist in the child) and the child would hang."""
    if difference._read_pool() is None:
        pytest.skip("one core: the frames are read on the caller's thread, there is no pool to inherit")
    session = CaptureSession.open(rendered)
    want = DifferenceDetector(session).select(session.timestamps, 0.01)
    assert difference._read_pool() is not None
    with multiprocessing.get_context("fork").Pool(1) as child:
        got = child.apply_async(_child_select, (str(rendered), 0.01)).get(timeout=120)
    assert got == (want.selected, want.scores)


def test_pool_reads_match_opencv_gray(rendered: Path, pool: ThreadPoolExecutor, monkeypatch) -> None:
    """The frames read on the pool are OpenCV's own gray decode: extremes, sample and full frame."""
    import cv2

    monkeypatch.setattr(difference, "_read_pool", lambda: pool)
    session = CaptureSession.open(rendered)
    dd = DifferenceDetector(session)
    for t in session.timestamps[:6]:
        for cam, lum in zip(session.camera_ids, dd.lumas(t), strict=True):
            g = cv2.imdecode(np.fromfile(str(session.sources[cam].files[t]), np.uint8), cv2.IMREAD_GRAYSCALE)
            assert (lum.lo, lum.hi) == (int(g.min()), int(g.max()))
            assert np.array_equal(lum.sample, g[2::4, 2::4])
        for cam, full in zip(session.camera_ids, dd.full(t), strict=True):
            g = cv2.imdecode(np.fromfile(str(session.sources[cam].files[t]), np.uint8), cv2.IMREAD_GRAYSCALE)
            assert np.array_equal(full.pixels, g)


def test_the_flows_dd_call_on_a_dask_worker_selects_as_here(rendered: Path) -> None:
    """The flow's own DD callable (`cluster.work.dd_window`) on a real Dask worker process with one
    thread, as the DD worker runs: its detector reads on its own process's pool and selects as here."""
    from distributed import Client, LocalCluster
    from edgerecon.cluster.work import dd_window

    session = CaptureSession.open(rendered)
    want = {d: DifferenceDetector(session).select(session.timestamps, d) for d in THRESHOLDS}
    with (
        LocalCluster(
            n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
        ) as cluster,
        Client(cluster) as client,
    ):
        futs = [
            client.submit(dd_window, str(rendered), session.timestamps, d, None, None, pure=False)
            for d in THRESHOLDS
        ]
        got = client.gather(futs)
    for d, sel in zip(THRESHOLDS, got, strict=True):
        assert sel["selected"] == want[d].selected, d
        assert {int(k): v for k, v in sel["scores"].items()} == want[d].scores, d
