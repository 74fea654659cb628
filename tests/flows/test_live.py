"""Live capture (issue 12): the replayer writes a gateway's folder, `LiveSession` polls it into ready
tasks; the readiness rule and the latency figures as pure functions. No assertion reads the wall clock:
timing goes through injected clocks, and the threads are waited on through observable conditions."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from edgerecon.models.latency import age_at, end_to_end_latency, model_age
from edgerecon.tasks.capture.live import (
    END_MARKER,
    LiveConfig,
    LiveSession,
    Readiness,
    frame_timestamp,
    ready_tasks,
    steady_clock,
)
from edgerecon.tasks.capture.replay_capture import replay_capture
from edgerecon.tasks.capture.session import CaptureSession, session_subset
from edgerecon.tasks.errors import SessionError
from hypothesis import given, settings
from hypothesis import strategies as st
from sessionkit import camera, write_session, write_video

CAMS = ("cam0", "cam1", "cam2")
T = 8


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """A tiny rendered walk: 3 cameras x 8 timestamps at 160x90."""
    from edgerecon.tasks.render.session import render_session

    root = tmp_path_factory.mktemp("live-src")
    manifest = render_session("walk", root / "walk", cameras=3, timestamps=T, width=160, height=90)
    return CaptureSession.open(manifest)


class InstantClock:
    """A clock whose sleep only moves its time: a replay with it writes everything at once."""

    def __init__(self) -> None:
        self.t = 0.0

    def time(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += max(0.0, seconds)


class SteppedClock:
    """A clock the test moves: `sleep` blocks the replaying thread until `advance_to` passes its end.
    `sleeps` counts the blocking sleeps begun, so the test can wait until the replayer has written a
    timestamp and waits for the next."""

    def __init__(self) -> None:
        self.t = 0.0
        self.sleeps = 0
        self.cv = threading.Condition()

    def time(self) -> float:
        with self.cv:
            return self.t

    def sleep(self, seconds: float) -> None:
        with self.cv:
            end = self.t + seconds
            if end <= self.t:
                return
            self.sleeps += 1
            self.cv.notify_all()
            if not self.cv.wait_for(lambda: self.t >= end, timeout=30):
                raise TimeoutError(f"test clock never reached {end}")

    def wake(self) -> None:
        with self.cv:
            self.cv.notify_all()

    def advance_to(self, t: float) -> None:
        with self.cv:
            self.t = t
            self.cv.notify_all()

    def wait_for_sleep(self, count: int, thread: threading.Thread) -> None:
        with self.cv:
            ok = self.cv.wait_for(lambda: self.sleeps >= count or not thread.is_alive(), timeout=30)
        if not ok:
            raise TimeoutError(f"replayer never began sleep {count}")


def _thread(target, on_exit=None, **kw) -> tuple[threading.Thread, dict]:
    box: dict = {}

    def run():
        try:
            box["result"] = target(**kw)
        except BaseException as exc:  # the test re-raises it
            box["error"] = exc
        finally:
            if on_exit is not None:
                on_exit()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th, box


def _wait_until(cond, what: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError(f"never happened: {what}")
        time.sleep(0.005)


# ------------------------------------------------------------------ the replayer and the poller together


@pytest.mark.timeout(60)
def test_replayed_timestamps_become_ready_once_in_order_with_all_cameras(rendered, tmp_path):
    out = tmp_path / "live"
    cfg = LiveConfig(camera_timeout_s=30.0, idle_timeout_s=60.0, poll_interval_s=0.005)
    th, box = _thread(replay_capture, session=rendered, out_dir=out, fps=100.0, live=cfg)
    _wait_until(lambda: (out / "session.toml").exists() or not th.is_alive(), "session.toml written")
    live = LiveSession.open(out)
    tasks = []
    for task in live.follow(sleep=lambda s: time.sleep(s)):
        tasks.append(task)
    th.join(30)
    if "error" in box:
        raise box["error"]
    assert [t.timestamp for t in tasks] == list(range(T))
    assert all(t.cameras_present == CAMS and t.missing == () and t.why == "complete" for t in tasks)
    assert all(t.first_arrival_s <= t.last_arrival_s <= t.ready_s for t in tasks)
    assert live.end_reason == "end-marker" and live.end_marker["reason"] == "complete"
    assert live.ready() == [] and live.late_frames == []
    # the finished folder is an ordinary session holding the same pixels (png is lossless)
    offline = CaptureSession.open(out)
    assert offline.timestamps == rendered.timestamps and offline.camera_ids == list(CAMS)
    view = live.task_session(tasks[3])
    for cam in CAMS:
        np.testing.assert_array_equal(view.frame(cam, 3), rendered.frame(cam, 3))
        np.testing.assert_array_equal(offline.frame(cam, 7), rendered.frame(cam, 7))
    assert [c.to_dict() for c in offline.cameras] == [c.to_dict() for c in rendered.cameras]


@pytest.mark.timeout(60)
def test_stopped_camera_is_named_missing_after_the_timeout_and_the_session_ends(rendered, tmp_path):
    out, fps, stop_at = tmp_path / "live", 10.0, 4
    clock = SteppedClock()
    cfg = LiveConfig(camera_timeout_s=0.15, idle_timeout_s=60.0)  # 1.5 frame periods
    th, box = _thread(
        replay_capture,
        session=rendered,
        out_dir=out,
        fps=fps,
        stop_camera="cam1",
        stop_at=stop_at,
        clock=clock,
        live=cfg,
        on_exit=clock.wake,
    )
    _wait_until(lambda: (out / "session.toml").exists() or not th.is_alive(), "session.toml written")
    live = LiveSession.open(out, clock=clock.time)
    ready_at: dict[int, float] = {}
    for i in range(T):
        assert not live.finished
        clock.advance_to(i / fps)
        clock.wait_for_sleep(i + 1, th)  # frames of timestamp i written, the replayer waits for i + 1
        for task in live.ready():
            ready_at[task.timestamp] = clock.time()
            assert task.ready_s == clock.time()
    th.join(30)
    if "error" in box:
        raise box["error"]
    assert live.end_reason == "end-marker"  # seen at the last poll: the replayer ended after frame 7
    tasks = {t.timestamp: t for t in live.tasks}
    assert [t.timestamp for t in live.tasks] == list(range(T))
    for ts in range(stop_at):
        assert tasks[ts].missing == () and ready_at[ts] == pytest.approx(ts / fps)
    late = tasks[stop_at]
    assert late.missing == ("cam1",) and late.cameras_present == ("cam0", "cam2")
    assert late.why == "camera-timeout" and ready_at[stop_at] == pytest.approx((stop_at + 2) / fps)
    for ts in range(stop_at + 1, T):  # cam1 is known absent now: no second wait
        assert tasks[ts].missing == ("cam1",) and tasks[ts].why == "cameras-absent"
        assert ready_at[ts] == pytest.approx(max(ts, stop_at + 2) / fps)
    assert json.loads((out / END_MARKER).read_text())["stopped"] == {"cam1": stop_at}
    view = live.task_session(late)
    assert view.camera_ids == ["cam0", "cam2"] and view.timestamps == [stop_at]
    with pytest.raises(SessionError, match="no frame 6") as err:
        live.session(["cam1"], [6]).frame("cam1", 6)
    assert err.value.camera == "cam1" and err.value.timestamp == 6


def test_idle_timeout_ends_a_session_without_marker_and_releases_what_waits(rendered, tmp_path):
    out = tmp_path / "live"
    cfg = LiveConfig(camera_timeout_s=100.0, idle_timeout_s=5.0)
    result = replay_capture(
        rendered,
        out,
        fps=25.0,
        stop_camera="cam2",
        stop_at=6,
        end_marker=False,
        clock=InstantClock(),
        live=cfg,
    )
    assert result.end_marker is None and not (out / END_MARKER).exists() and result.frames_written == 22
    t0 = 1000.0
    live = LiveSession.open(out, clock=lambda: t0)
    first = live.ready(t0)
    assert [t.timestamp for t in first] == list(range(6))
    assert live.ready(t0 + 4.9) == [] and not live.finished
    rest = live.ready(t0 + 5.0)
    assert live.end_reason == "idle-timeout" and live.end_marker is None
    assert [(t.timestamp, t.missing, t.why) for t in rest] == [
        (6, ("cam2",), "session-end"),  # then absent
        (7, ("cam2",), "cameras-absent"),
    ]


@pytest.mark.parametrize("jump_s", [120.0, -120.0])
def test_a_wall_clock_jump_neither_ends_a_live_session_nor_holds_its_idle_timeout(rendered, tmp_path, jump_s):
    """Issue 23: the box's clock set 120 s forward (or back) mid-session. The session's clock
    (`steady_clock`, its default) reads the wall clock once and then follows the monotonic one: the idle
    timeout neither fires at the jump nor waits it out."""
    out = tmp_path / "live"
    replay_capture(rendered, out, fps=25.0, end_marker=False, clock=InstantClock(), timestamps=2)
    cfg = LiveConfig(camera_timeout_s=100.0, idle_timeout_s=5.0)
    assert [t.timestamp for t in LiveSession.open(out, config=cfg).ready()] == [0, 1]  # the default clock
    wall, mono = [1000.0], [0.0]
    live = LiveSession.open(out, config=cfg, clock=steady_clock(lambda: wall[0], lambda: mono[0]))
    first = live.ready()
    assert [t.timestamp for t in first] == [0, 1] and first[0].ready_s == 1000.0
    wall[0] += jump_s
    mono[0] += 4.9
    assert live.ready() == [] and not live.finished
    mono[0] += 0.1
    assert live.ready() == [] and live.end_reason == "idle-timeout"


def test_expected_timestamps_end_the_session_when_all_are_handed_out(rendered, tmp_path):
    out = tmp_path / "live"
    replay_capture(rendered, out, fps=25.0, end_marker=False, clock=InstantClock(), timestamps=4)
    live = LiveSession.open(out, clock=lambda: 0.0)
    assert live.config.expected_timestamps == 4
    assert [t.timestamp for t in live.ready(0.0)] == [0, 1, 2, 3]
    assert live.end_reason == "all-expected"


def test_replay_refuses_bad_arguments_and_an_occupied_folder(rendered, tmp_path):
    with pytest.raises(ValueError, match="stop_camera='cam9'"):
        replay_capture(rendered, tmp_path / "a", fps=5.0, stop_camera="cam9", stop_at=2)
    with pytest.raises(ValueError, match="give both"):
        replay_capture(rendered, tmp_path / "a", fps=5.0, stop_camera="cam1")
    with pytest.raises(ValueError, match="fps=0"):
        replay_capture(rendered, tmp_path / "a", fps=0.0)
    replay_capture(rendered, tmp_path / "b", fps=1000.0, clock=InstantClock(), timestamps=1)
    with pytest.raises(FileExistsError):
        replay_capture(rendered, tmp_path / "b", fps=1000.0, clock=InstantClock())


def test_live_session_refuses_a_missing_manifest_bad_live_table_and_a_video_source(tmp_path):
    with pytest.raises(SessionError, match="no manifest"):
        LiveSession.open(tmp_path / "nothing")
    write_session(tmp_path / "bad", {"live": {"camera_timeout": 2.0}, "cameras": [camera("c0", "frames/c0")]})
    with pytest.raises(SessionError, match="unknown keys"):
        LiveSession.open(tmp_path / "bad")
    write_video(tmp_path / "vid" / "c0.mp4", 3)
    write_session(tmp_path / "vid", {"cameras": [camera("c0", "c0.mp4")]})
    with pytest.raises(SessionError, match="image folders") as err:
        LiveSession.open(tmp_path / "vid")
    assert err.value.camera == "c0"


def test_session_subset_keeps_frames_and_calibration_of_the_cameras_kept(rendered):
    sub = session_subset(rendered, ["cam2", "cam0"])
    assert sub.camera_ids == ["cam0", "cam2"] and sub.timestamps == rendered.timestamps
    np.testing.assert_array_equal(sub.frame("cam2", 4), rendered.frame("cam2", 4))
    assert sub.camera("cam0") == rendered.camera("cam0") and len(rendered.cameras) == 3
    with pytest.raises(SessionError, match="cam7"):
        session_subset(rendered, ["cam0", "cam7"])


# ------------------------------------------------------------------ the readiness rule, pure


def test_frame_names_give_timestamps_and_temporary_files_are_not_frames():
    assert frame_timestamp("000012.jpg") == 12 and frame_timestamp("7.PNG") == 7
    assert frame_timestamp(".000012.jpg.x1y2.tmp") is None and frame_timestamp("000012.jpg.tmp") is None
    assert frame_timestamp("cam0.png") is None and frame_timestamp("END") is None


def test_ready_rule_complete_timeout_order_absent_and_final():
    cfg = LiveConfig(camera_timeout_s=1.0, idle_timeout_s=10.0)
    pending = {0: {"a": 0.0, "b": 0.2}, 1: {"a": 0.5}, 2: {"a": 0.6, "b": 0.6}}
    got = ready_tasks(pending, ("a", "b"), 0.9, cfg)
    assert [(t.timestamp, t.why, t.last_arrival_s) for t in got] == [(0, "complete", 0.2)]  # 1 blocks 2
    got = ready_tasks(pending, ("a", "b"), 1.5, cfg)
    assert [(t.timestamp, t.missing, t.why) for t in got] == [
        (0, (), "complete"),
        (1, ("b",), "camera-timeout"),
        (2, (), "complete"),
    ]
    assert [t.why for t in ready_tasks({1: {"a": 0.5}}, ("a", "b"), 0.6, cfg, absent={"b"})] == [
        "cameras-absent"
    ]
    assert ready_tasks({1: {"a": 0.5}}, ("a", "b"), 0.6, cfg) == []
    assert [t.why for t in ready_tasks({1: {"a": 0.5}}, ("a", "b"), 0.6, cfg, final=True)] == ["session-end"]


def test_readiness_late_frames_and_a_camera_that_comes_back():
    r = Readiness(("a", "b"), LiveConfig(camera_timeout_s=1.0))
    r.observe([(0, "a")], 0.0)
    assert [t.missing for t in r.release(1.0)] == [("b",)] and r.absent == {"b"}
    r.observe([(0, "b"), (1, "a")], 1.1)  # b's frame 0 comes after its task: late, never a second task
    assert r.late == [(0, "b")]
    assert [(t.timestamp, t.why) for t in r.release(1.1)] == [(1, "cameras-absent")]
    r.observe([(2, "b")], 1.2)  # b is back: timestamp 2 waits for a again
    assert r.absent == set() and r.release(1.3) == []
    r.observe([(2, "a")], 1.4)
    assert [(t.timestamp, t.why) for t in r.release(1.4)] == [(2, "complete")]


arrival_plans = st.dictionaries(
    st.integers(0, 12),
    st.dictionaries(st.sampled_from(CAMS), st.floats(0.0, 5.0, allow_nan=False), min_size=1),
    min_size=1,
)


@settings(max_examples=60, deadline=None)
@given(plan=arrival_plans, polls=st.lists(st.floats(0.0, 6.0, allow_nan=False), max_size=8))
def test_every_frame_ends_in_exactly_one_task_or_as_late(plan, polls):
    """Whatever the arrival order and poll times: tasks come out in increasing timestamp order, once
    each; every frame is in the task of its timestamp or recorded late; none is lost."""
    cfg = LiveConfig(camera_timeout_s=0.7, idle_timeout_s=10.0)
    r = Readiness(CAMS, cfg)
    frames = sorted((t, ts, cam) for ts, cams in plan.items() for cam, t in cams.items())
    tasks, i = [], 0
    for now in [*sorted(polls), 6.0]:
        new = []
        while i < len(frames) and frames[i][0] <= now:
            new.append(frames[i][1:])
            i += 1
        r.observe(new, now)
        tasks += r.release(now, final=now == 6.0)
    order = [t.timestamp for t in tasks]
    assert order == sorted(set(order))
    delivered = {(t.timestamp, c) for t in tasks for c in t.cameras_present}
    assert delivered.isdisjoint(r.late)
    assert delivered | set(r.late) == {(ts, cam) for _, ts, cam in frames}
    assert all(set(t.cameras_present) | set(t.missing) == set(CAMS) for t in tasks)


# ------------------------------------------------------------------ latency figures


def test_end_to_end_latency_percentiles_and_errors():
    pairs = [(0.0, 1.0), (1.0, 3.0), (2.0, 5.0), (3.0, 7.0), (4.0, 9.0)]  # latencies 1..5
    s = end_to_end_latency(pairs)
    assert (s.tasks, s.p50_s, s.max_s, s.mean_s) == (5, 3.0, 5.0, 3.0)
    assert s.p95_s == pytest.approx(4.8)
    with pytest.raises(ValueError, match="before its last frame"):
        end_to_end_latency([(2.0, 1.0)])
    with pytest.raises(ValueError, match="no published task"):
        end_to_end_latency([])


def test_model_age_is_time_weighted_and_ignores_older_content_published_late():
    # published at 2 (content of 1), at 4 (content of 3), at 5 an older task (content of 2): no change
    pairs = [(1.0, 2.0), (3.0, 4.0), (2.0, 5.0)]
    age = model_age(pairs, start_s=0.0, end_s=6.0)
    # age: 1 -> 3 over [2, 4], 1 -> 3 over [4, 6]: mean 2, max 3, final 3
    assert (age.first_model_s, age.mean_s, age.max_s, age.final_s) == (2.0, 2.0, 3.0, 3.0)
    assert age_at(pairs, [1.0, 2.0, 3.5, 5.5])[1:] == [1.0, 2.5, 2.5]
    assert np.isnan(age_at(pairs, [1.0])[0])
    with pytest.raises(ValueError, match="end_s"):
        model_age(pairs, start_s=0.0, end_s=4.5)


# ------------------------------------------------------------------ videos and streams, spooled


@pytest.mark.timeout(60)
def test_a_growing_mjpeg_file_is_spooled_frame_by_frame(tmp_path):
    import cv2
    from edgerecon.tasks.capture.live_streams import spool_video

    path, spool, stop = tmp_path / "cam0.mjpeg", tmp_path / "spool", threading.Event()
    values = [20 * i for i in range(6)]
    fh = path.open("wb")
    _, jpg = cv2.imencode(".jpg", np.full((48, 64, 3), values[0], np.uint8))
    fh.write(jpg.tobytes())
    fh.flush()
    th, box = _thread(
        spool_video, source=path, camera="cam0", folder=spool, stop=stop, retry_s=0.01, idle_timeout_s=60.0
    )
    for k, v in enumerate(values[1:], start=1):
        # the last frame read is held back (it may be half-written) until a later one decodes
        def spooled(k=k):
            return len(list(spool.glob("*.png"))) >= k - 1 or not th.is_alive()

        _wait_until(spooled, f"{k - 1} frames spooled")
        _, jpg = cv2.imencode(".jpg", np.full((48, 64, 3), v, np.uint8))
        fh.write(jpg.tobytes())
        fh.flush()
    _wait_until(lambda: len(list(spool.glob("*.png"))) >= len(values) - 1 or not th.is_alive(), "held back")
    stop.set()
    th.join(30)
    fh.close()
    if "error" in box:
        raise box["error"]
    res = box["result"]
    assert (res.frames, res.end_reason) == (len(values), "stopped")
    got = [float(cv2.imread(str(spool / f"{i:06d}.png")).mean()) for i in range(len(values))]
    np.testing.assert_allclose(got, values, atol=3)  # JPEG of a flat colour


@pytest.mark.timeout(60)
def test_session_of_video_files_spools_into_a_followed_live_folder(tmp_path):
    from edgerecon.tasks.capture.live_streams import StreamSpool

    src = tmp_path / "videos"
    for cid in ("a", "b"):
        write_video(src / f"{cid}.mp4", 5)
    cams = [camera("a", "a.mp4"), camera("b", "b.mp4", x=0.5)]
    manifest = write_session(src, {"name": "vids", "cameras": cams})
    spool = StreamSpool(manifest, tmp_path / "spool", live=LiveConfig(idle_timeout_s=0.3))
    live = LiveSession.open(
        spool.manifest, config=LiveConfig(camera_timeout_s=30.0, idle_timeout_s=30.0, poll_interval_s=0.01)
    )
    tasks = list(live.follow())
    spool.join(30)
    assert [t.timestamp for t in tasks] == list(range(5)) and all(t.missing == () for t in tasks)
    assert live.end_reason == "end-marker" and live.end_marker["reason"] == "streams ended"
    assert {c: r.frames for c, r in spool.results.items()} == {"a": 5, "b": 5}
    offline = CaptureSession.open(src)
    view = live.session()
    assert view.timestamps == list(range(5))
    np.testing.assert_array_equal(view.frame("b", 4), offline.frame("b", 4))  # png of the decoded frame


def test_an_mp4_cut_before_its_index_cannot_be_spooled_and_says_so(tmp_path):
    from edgerecon.tasks.capture.live_streams import spool_video

    path = write_video(tmp_path / "c.mp4", 6)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # as a growing mp4 looks: no moov atom yet
    ticks = iter(range(100))
    res = spool_video(
        path, "c", tmp_path / "spool", idle_timeout_s=3, clock=lambda: next(ticks), sleep=lambda s: None
    )
    assert (res.frames, res.end_reason) == (0, "unopenable") and res.reopens >= 1


def test_replay_capture_command_writes_the_folder_and_refuses_a_bad_camera(rendered, tmp_path):
    from edgerecon.flows.cli import app
    from typer.testing import CliRunner

    args = ["replay-capture", str(rendered.root), str(tmp_path / "out"), "--fps", "500", "--timestamps", "3"]
    res = CliRunner().invoke(app, [*args, "--stop-camera", "cam2", "--stop-at", "1", "--no-end-marker"])
    assert res.exit_code == 0, res.output
    assert "stopped   cam2 from timestamp 1" in res.output and "no marker" in res.output
    assert sorted(p.name for p in (tmp_path / "out" / "frames" / "cam2").iterdir()) == ["000000.png"]
    assert not (tmp_path / "out" / END_MARKER).exists()
    bad = CliRunner().invoke(
        app,
        [
            "replay-capture",
            str(rendered.root),
            str(tmp_path / "o2"),
            "--fps",
            "5",
            "--stop-camera",
            "cam9",
            "--stop-at",
            "1",
        ],
    )
    assert bad.exit_code == 2 and "cam9" in bad.output


# ------------------------------------------------------------------ the session flow following a live folder
# Real Prefect server, real embedded Dask cluster (tests/flows/test_flows_helpers.py), rendered scenes of a
# few timestamps at 320x180. The replayer writes the live folder in a thread while the flow follows it.


@pytest.fixture(scope="module")
def flow_env(request, tmp_path_factory):
    from edgerecon.flows.prefect_server import use_server
    from test_flows_helpers import cluster_address, prefect_server

    server = prefect_server(request.config, tmp_path_factory)
    with use_server(server):
        address = cluster_address(request.config, server.api_url)
        yield server, address, tmp_path_factory.mktemp("live-flow")


@pytest.fixture(scope="module")
def walk8(flow_env):
    from test_flows_helpers import render_walk

    return render_walk(flow_env[2] / "src", timestamps=8)


# Deterministic controller inputs, so that two runs of one scene plan the same d for the same windows:
# fixed windows, V = 0 (P3 then ignores the measured server times), the controller planning on its
# expected quality (no reconstruction's score enters it), a given DD speed, no profiling.
# How a replayed session ends: the replayer announces its length (`expected_timestamps`) and writes END
# after its last frame; whichever a poll sees first ends the session, both normally (never idle-timeout).
NORMAL_END = ("end-marker", "all-expected")
SAME_PLANS = {
    "strategy": "fixed",
    "window_max": 3,
    "V": 0.0,
    "quality_signal": "none",
    "profile_quality": False,
    "profile_servers": False,
    "dd_tasks_per_s": 20.0,
}


def _flow(flow_env, session, out, **kw):
    from edgerecon.flows.session_flow import session_flow

    _, address, _ = flow_env
    state = session_flow(session=str(session), out=str(out), scheduler=address, **kw, return_state=True)
    assert state.is_completed(), state.message
    return json.loads((out / "report.json").read_text())


def _replay_thread(manifest, live_dir, **kw):
    th, box = _thread(replay_capture, session=str(manifest), out_dir=live_dir, **kw)
    _wait_until(lambda: (live_dir / "session.toml").exists() or not th.is_alive(), "live manifest written")
    return th, box


def _windows(report):
    return [(e["window_first"], e["window_last"]) for e in report["epochs"]]


def _selected(report):
    return sorted(int(t["timestamp"]) for t in report["tasks"])


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_live_run_fed_slowly_selects_what_the_offline_run_selects(flow_env, walk8):
    """The replayer feeds the rendered walk at 4 timestamps/s; the live run's windows and DD selection
    equal the offline run's on the finished folder; every task records when its
    frames arrived and when its cloud was published, and the report says the session ended by its marker."""
    root = flow_env[2]
    offline = _flow(flow_env, walk8, root / "offline", **SAME_PLANS)
    live_dir = root / "live-a"
    th, box = _replay_thread(walk8, live_dir, fps=4.0)
    live = _flow(flow_env, live_dir, root / "live-a-out", follow=True, **SAME_PLANS)
    th.join(60)
    assert "error" not in box
    assert _windows(live) == _windows(offline)
    assert _selected(live) == _selected(offline)
    assert live["live"]["end_reason"] in NORMAL_END
    assert live["totals"]["end_reason"] == live["live"]["end_reason"]
    for t in live["tasks"]:
        assert t["status"] == "ok" and t["missing"] == [] and t["why"] == "complete"
        assert t["last_arrival_s"] <= t["published_s"]  # recorded order: published after its frames came
    assert live["totals"]["latency_p50_s"] is not None and live["live"]["latest_model"]["timestamp"] == max(
        _selected(live)
    )
    assert all(t.get("last_arrival_s") is None and t["published_s"] is not None for t in offline["tasks"])


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_camera_that_stops_mid_session_is_named_in_the_records_and_the_session_completes(flow_env, walk8):
    """cam2 delivers nothing from timestamp 3 on: those tasks run with cam0 and cam1, their records name
    cam2 missing (one camera timeout, then absent), and the session completes at the END marker."""
    root = flow_env[2]
    live_dir = root / "live-b"
    th, box = _replay_thread(walk8, live_dir, fps=8.0, stop_camera="cam2", stop_at=3)
    rep = _flow(
        flow_env,
        live_dir,
        root / "live-b-out",
        follow=True,
        strategy="baseline",
        window_max=3,
        profile_quality=False,
        profile_servers=False,
        dd_tasks_per_s=20.0,
    )
    th.join(60)
    assert "error" not in box
    assert rep["complete"] and rep["live"]["end_reason"] in NORMAL_END
    by_ts = {t["timestamp"]: t for t in rep["tasks"]}
    assert sorted(by_ts) == list(range(8))  # baseline: every task reconstructed
    for ts, t in by_ts.items():
        assert t["status"] == "ok", t.get("reason")
        if ts < 3:
            assert t["missing"] == [] and t["why"] == "complete"
        else:
            assert t["missing"] == ["cam2"] and t["cameras_present"] == ["cam0", "cam1"]
            # late by its timeout, then absent; or handed out by the END marker if that came first
            assert t["why"] in ("camera-timeout", "cameras-absent", "session-end")
    assert rep["live"]["tasks_missing_cameras"] == {str(ts): ["cam2"] for ts in range(3, 8)}


def _finished_on_disk(out):
    from edgerecon.tasks.recon.reconstruct import read_record

    done = {}
    for d in sorted((out / "tasks").glob("[0-9]*/r*")) if (out / "tasks").is_dir() else []:
        rec = read_record(d) if d.is_dir() and not d.name.startswith(".") else None
        if rec is not None and rec.status == "ok":
            done[int(rec.timestamp)] = (d / "record.json").stat().st_mtime_ns
    return done


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_run_killed_during_a_live_feed_and_rerun_loses_no_task_and_recomputes_none(flow_env, walk8):
    """`edgerecon run --follow` in a subprocess is SIGKILLed once it has finished a task and while the
    replayer still feeds; a rerun with the same --out follows the folder to its END: every timestamp fed
    is covered by one of its windows, the tasks the killed run finished are reused (their records on disk
    untouched), and the frames that came meanwhile are processed."""
    import os
    import signal
    import subprocess
    import sys

    server, address, root = flow_env
    live_dir, out = root / "live-c", root / "live-c-out"
    th, box = _replay_thread(walk8, live_dir, fps=0.3, start_delay_s=5.0)
    cmd = [
        str(Path(sys.executable).with_name("edgerecon")),
        "run",
        str(live_dir),
        "--follow",
        "--out",
        str(out),
        "--scheduler",
        address,
        "--strategy",
        "fixed",
        "--window-max",
        "2",
        "--no-profile",
        "--no-viewer",
        "--direct",
    ]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "PREFECT_API_URL": server.api_url},
    )
    try:
        _wait_until(lambda: _finished_on_disk(out) or proc.poll() is not None, "a finished task", 300)
        assert proc.poll() is None, "the followed run ended before it was killed"
        before = _finished_on_disk(out)
        fed_then = len(list((live_dir / "frames" / "cam0").glob("*.png")))
        assert not (live_dir / END_MARKER).exists()  # killed mid-feed
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    rep = _flow(flow_env, live_dir, out, follow=True, **{**SAME_PLANS, "window_max": 2})
    th.join(120)
    assert "error" not in box and len(box["result"].timestamps) == 8
    assert fed_then < 8  # frames kept coming after the kill, and the rerun took them
    covered = set()
    for e in rep["epochs"]:
        covered |= set(range(e["window_first"], e["window_last"] + 1))
    assert covered == set(range(8)) and rep["live"]["end_reason"] in NORMAL_END
    by_ts = {t["timestamp"]: t for t in rep["tasks"]}
    for ts, mtime in before.items():
        assert by_ts[ts]["reused"] and by_ts[ts]["status"] == "ok"
        assert _finished_on_disk(out)[ts] == mtime  # not recomputed
        assert by_ts[ts]["last_arrival_s"] is not None and by_ts[ts]["published_s"] is not None
    assert rep["resumed_from"]["lock_taken_over"] and rep["live"]["resumed_arrivals"] >= len(before)


# ------------------------------------------------------------------ the controller's live decisions (pure)


def _live_controller(total=None):
    from edgerecon.models.controller import Controller, ControllerConfig
    from edgerecon.models.simulation.workloads import profile_from
    from edgerecon.models.testbed import load_profile

    servers = list(profile_from(load_profile())["servers"])
    cfg = ControllerConfig(method="exact", A=0.8, dd_tasks_per_s=20.0)
    return Controller(cfg, servers, total_tasks=total)


def test_plan_offline_is_unchanged_and_live_windows_are_bounded_by_the_arrivals():
    """Without arrivals the plan is the paper's (X = the first window); with them X^{t+1} <=
    B + alpha lambda (here no alpha yet: beta^MIN = 4 s at 2 tasks/s plus a backlog of 3 = 11)."""
    from edgerecon.models.windows import Arrivals

    offline = _live_controller().plan(1)
    assert offline.live is None and offline.window_size == 50
    live = _live_controller().plan(1, Arrivals(rate=2.0, backlog=3, backlog_limit=50))
    assert live.window_size == 11 and live.live["bound"] == "arrivals" and not live.live["traded"]


def _short_of_A(ctl, epochs=2):
    """Epochs observed at quality 0.5 < A: the virtual queue Q grows, P3 then buys quality."""
    from edgerecon.models.controller import Observation

    for t in range(1, epochs + 1):
        plan = ctl.plan(t)
        ctl.assign(t, plan.expected_selected)
        ctl.observe(
            t,
            Observation(
                plan.window_size,
                plan.expected_selected,
                0.5,
                {"server-1": 10.0, "server-2": 9.0},
                plan.window_size / 20.0,
            ),
        )
    return ctl


def test_falling_behind_trades_quality_for_time_within_A_and_says_so(caplog):
    """Short of A (Q > 0) P3 buys quality; with a backlog over its limit it is solved again with a larger
    V: a faster plan whose expected quality stays >= A (the session's length unknown: A is the budget),
    and a warning that says so. The same state without the backlog keeps the slower plan."""
    from edgerecon.models.windows import Arrivals

    calm = _short_of_A(_live_controller()).plan(3, Arrivals(rate=1.0, backlog=0, backlog_limit=1000))
    with caplog.at_level("WARNING", logger="edgerecon.models.controller"):
        rushed = _short_of_A(_live_controller()).plan(3, Arrivals(rate=1.0, backlog=40, backlog_limit=20))
    assert not calm.live["traded"] and calm.live["V_factor"] == 1.0
    assert rushed.live["falling_behind"] and rushed.live["traded"] and rushed.live["V_factor"] > 1
    before = rushed.live["before"]
    assert before["Z"] > rushed.Z
    assert rushed.expected_quality + 1e-6 >= 0.8  # A's budget
    assert rushed.expected_quality <= rushed.live["before"]["expected_quality"]
    assert any(
        "falls behind the cameras" in r.getMessage() and "traded" in r.getMessage() for r in caplog.records
    )


def _as_videos(session: Path, dst: Path) -> Path:
    """The rendered session with each camera's frames in an MJPG AVI beside the manifest (lossy, as a
    camera gateway's recording is), the calibration unchanged."""
    import re

    import cv2

    dst.mkdir(parents=True)
    text = (
        (session.parent / "session.toml").read_text()
        if session.is_file()
        else (session / "session.toml").read_text()
    )
    root = session.parent if session.is_file() else session
    for cam in sorted(p.name for p in (root / "frames").iterdir()):
        frames = sorted((root / "frames" / cam).iterdir())
        first = cv2.imread(str(frames[0]))
        wr = cv2.VideoWriter(
            str(dst / f"{cam}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (first.shape[1], first.shape[0])
        )
        for f in frames:
            wr.write(cv2.imread(str(f)))
        wr.release()
    text = re.sub(r'source = "frames/(\w+)"', r'source = "\1.avi"', text)
    text = re.sub(r"(?m)^timestamps = .*$", "", text)
    (dst / "session.toml").write_text(text)
    return dst / "session.toml"


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_live_run_of_video_files_spools_them_and_covers_every_timestamp(flow_env, walk8):
    """A session whose cameras are video files: `follow` decodes them into OUT/spool (one thread a camera,
    END when all ended) and follows that folder; every frame's timestamp becomes a task."""
    root = flow_env[2]
    manifest = _as_videos(walk8, root / "videos")
    out = root / "videos-out"
    report = _flow(flow_env, manifest, out, follow=True, **SAME_PLANS)
    assert report["live"]["end_reason"] == "end-marker"
    windows = {ts for first, last in _windows(report) for ts in range(first, last + 1)}
    assert windows == set(range(8)) and report["tasks"], _windows(report)  # every frame's timestamp
    assert all(t["status"] == "ok" and t["why"] == "complete" for t in report["tasks"])
    assert sorted(p.name for p in (out / "spool" / "frames").iterdir()) == ["cam0", "cam1", "cam2"]
    assert len(list((out / "spool" / "frames" / "cam0").glob("*.png"))) == 8
    # the viewer's recording shows each live model's age when it was published
    from edgerecon.tasks.recording import LATENCY, build_recording
    from test_viewer import read_rrd

    rows = read_rrd(build_recording(out))
    ages = {r["timestamp"]: r["Scalars:scalars"][0] for r in rows[f"/{LATENCY}"]}
    assert set(ages) == {int(t["timestamp"]) for t in report["tasks"]}
    for t in report["tasks"]:
        assert ages[int(t["timestamp"])] == pytest.approx(t["published_s"] - t["last_arrival_s"], abs=1e-6)
