"""Frames read safely from several threads (issue: the 2-thread worker aborted on every video session,
FFmpeg's `fctx->async_lock` assertion, when two threads shared one cv2.VideoCapture).

The threaded reads run in a child process, so that a decoder abort (SIGABRT) is reported as a failure
with its signal instead of killing the test runner."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from sessionkit import camera, frames, write_session, write_video

THREADED_READ = textwrap.dedent(
    """
    import hashlib, random, sys
    from concurrent.futures import ThreadPoolExecutor
    from edgerecon.tasks.capture.session import CaptureSession

    path, n_threads, rounds = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    single = CaptureSession.open(path)
    ts = single.timestamps[: min(len(single.timestamps), 24)]
    cams = single.camera_ids
    want = {(c, t): hashlib.sha1(single.frame(c, t).tobytes()).hexdigest() for c in cams for t in ts}
    shared = CaptureSession.open(path)  # one session shared by every thread, as a worker caches it
    jobs = [(c, t) for _ in range(rounds) for c in cams for t in ts]
    random.Random(0).shuffle(jobs)

    def read(job):
        c, t = job
        return job, hashlib.sha1(shared.frame(c, t).tobytes()).hexdigest()

    with ThreadPoolExecutor(n_threads) as pool:
        bad = [job for job, h in pool.map(read, jobs) if h != want[job]]
    print(f"{len(jobs)} reads, {len(bad)} wrong")
    sys.exit(1 if bad else 0)
    """
)


def _threaded(session: Path, threads: int = 4, rounds: int = 3) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", THREADED_READ, str(session), str(threads), str(rounds)],
        capture_output=True,
        text=True,
        timeout=600,
    )


def _video_session(tmp_path: Path) -> Path:
    cams = []
    for i in range(2):
        write_video(tmp_path / f"cam{i}.mp4", 30)
        cams.append(camera(f"cam{i}", f"cam{i}.mp4", x=0.2 * i))
    return write_session(tmp_path, {"name": "vid", "fps": 10.0, "cameras": cams})


def test_one_video_session_read_from_many_threads(tmp_path: Path) -> None:
    proc = _threaded(_video_session(tmp_path))
    assert proc.returncode == 0, f"rc {proc.returncode}: {proc.stdout}{proc.stderr[-2000:]}"


@pytest.mark.shared_data
@pytest.mark.slow
def test_real_h264_capture_read_from_many_threads(pose2sim: Path) -> None:
    """The capture on which the 2-thread worker aborted 8-10 times a session."""
    proc = _threaded(pose2sim, threads=4, rounds=1)
    assert proc.returncode == 0, f"rc {proc.returncode} (negative: a signal): {proc.stderr[-2000:]}"


def test_one_video_session_read_from_several_workers_at_once(tmp_path: Path) -> None:
    """Two worker processes with two threads each read the same frames through the workers' cached
    session (cluster.work), as the DD worker and the servers do during a run."""
    import hashlib

    from distributed import Client, LocalCluster
    from edgerecon.tasks.capture.session import CaptureSession

    path = _video_session(tmp_path)
    single = CaptureSession.open(path)
    jobs = [(c, t) for c in single.camera_ids for t in single.timestamps] * 2
    want = {j: hashlib.sha1(single.frame(*j).tobytes()).hexdigest() for j in set(jobs)}

    def read(job: tuple[str, int], session_path: str) -> str:
        import hashlib

        from edgerecon.cluster.work import _session

        return hashlib.sha1(_session(session_path).frame(*job).tobytes()).hexdigest()

    with (
        LocalCluster(
            n_workers=2, threads_per_worker=2, processes=True, host="127.0.0.1", dashboard_address=None
        ) as cluster,
        Client(cluster) as client,
    ):
        futs = client.map(read, jobs, session_path=str(path), pure=False)
        got = client.gather(futs)
        restarts = sum(1 for _ in client.scheduler_info()["workers"]) - 2
    assert [want[j] for j in jobs] == got
    assert restarts == 0


def test_one_bmp_session_differenced_from_many_threads(tmp_path: Path) -> None:
    """The DD's lazy BMP reads (issue 22) from four threads sharing one session, as a worker's threads
    share its cached session: every thread gets the single-threaded selection and scores."""
    from concurrent.futures import ThreadPoolExecutor

    import cv2
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.difference import DifferenceDetector

    size = (96, 64)
    cams = []
    for i in range(2):
        folder = tmp_path / f"cam{i}"
        folder.mkdir()
        for k, img in enumerate(frames(24, size, seed=i)):
            assert cv2.imwrite(str(folder / f"{k:04d}.bmp"), img)
        cams.append(camera(f"cam{i}", f"cam{i}", size=size, x=0.2 * i))
    path = write_session(tmp_path, {"name": "bmp", "fps": 10.0, "cameras": cams})
    ts = list(range(24))
    want = [DifferenceDetector(CaptureSession.open(path)).select(ts, d) for d in (0.002, 0.01)]
    assert len(want[0].selected) > 2  # the moving square is seen

    shared = CaptureSession.open(path)

    def run(k: int) -> tuple[list[int], dict[int, float]]:
        sel = DifferenceDetector(shared).select(ts, (0.002, 0.01)[k % 2])
        return sel.selected, sel.scores

    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(run, range(16)))
    assert all(g == (want[k % 2].selected, want[k % 2].scores) for k, g in enumerate(got))
