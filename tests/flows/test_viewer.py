"""The viewer (issue 11): the rerun recording of a session's output folder, read back with rerun's own
RRD reader, its follow mode, and the served web viewer (loopback only, analytics off).

OUT is built from real reconstructions of a tiny rendered session and a report.json in the shape
``flows.report.build_report`` writes (two epochs: a skipped window, a failed task)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import urllib.request
from collections import defaultdict
from pathlib import Path
from typing import Any

import psutil
import pytest
from devtools import CHROMIUM
from edgerecon.tasks.recording import RecordingOptions, build_recording, follow, recording_path

BUDGET = 3000  # below the tiny scene's ~11k points per cloud, so that downsampling is exercised
RECON_TS = (0, 3)  # reconstructed; 1, 2, 4 skipped; 5 failed


def _epoch(epoch: int, first: int, last: int, selected: int, x: dict[str, int], q: float) -> dict[str, Any]:
    return {
        "epoch": epoch,
        "d": 0.005 * epoch,
        "r": 0.8,
        "x": x,
        "planned_x": x,
        "window": last - first + 1,
        "selected": selected,
        "skipped": last - first + 1 - selected,
        "window_first": first,
        "window_last": last,
        "predicted_quality": q - 0.01,
        "observed_quality": q,
        "Q": 0.1 * epoch,
        "Q_after": 0.1 * epoch + 0.05,
        "long_term_quality": q,
        "server_times_s": {"server-1": 0.5 * epoch},
        "predicted_server_times_s": {"server-1": 0.4 * epoch},
        "alpha_s": 0.5 * epoch,
        "reused": 0,
        "failed": 0,
        "replans": [],
        "task_scores": {},
    }


def _task(rec: dict[str, Any], epoch: int) -> dict[str, Any]:
    return {**rec, "epoch": epoch, "server": "server-1", "worker": "server-1", "fscore": 0.8}


def _report(
    out: Path, session: Path, records: dict[int, dict[str, Any]], *, epochs: int, complete: bool
) -> None:
    rows = [
        _epoch(1, 0, 2, 1, {"server-1": 1, "server-2": 0}, 0.78),
        _epoch(2, 3, 5, 2, {"server-1": 1, "server-2": 1}, 0.74),
    ][:epochs]
    tasks = [_task(records[0], 1)]
    if epochs > 1:
        failed = {
            "timestamp": 5,
            "r": 0.8,
            "status": "failed",
            "reason": "no stereo pair",
            "cloud": None,
            "points": 0,
            "reused": False,
        }
        tasks += [_task(records[3], 2), _task(failed, 2)]
    report = {
        "session": "pickup",
        "session_path": str(session),
        "out": str(out),
        "strategy": "arbitrary",
        "A": 0.85,
        "V": 3.0,
        "servers": ["server-1", "server-2"],
        "tau": 0.1,
        "flow_run_id": None,
        "complete": complete,
        "totals": {"epochs": len(rows)},
        "controller": {},
        "worker_deaths": [],
        "epochs": rows,
        "tasks": tasks,
    }
    (out / "report.json").write_text(json.dumps(report))


@pytest.fixture(scope="module")
def made(reconstructed_output) -> dict[str, Any]:
    """A rendered 3-camera session, its tasks 0 and 3 reconstructed at r=0.8 into OUT, and a profiling
    record of task 0 at r=0.5 (the F(r) profile's, not a session task)."""
    made = reconstructed_output("viewer", 6, RECON_TS)
    return {
        "session": made["manifest"],
        "out": made["out"],
        "records": made["records"],
        "cameras": made["session"].camera_ids,
    }


def _copy_out(made: dict[str, Any], dst: Path, *, epochs: int = 2, complete: bool = True) -> Path:
    out = dst / "run"
    shutil.copytree(made["out"], out)
    _report(out, made["session"], made["records"], epochs=epochs, complete=complete)
    return out


def read_rrd(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Per entity path, its rows as {column: value} (``timestamp`` None for static rows), through
    rerun's own RRD reader."""
    from rerun.chunk import RrdReader

    rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch().to_pydict()
        names = [n for n in batch if ":" in n or n == "timestamp"]
        for i in range(chunk.num_rows):
            row = {n: batch[n][i] for n in names}
            row.setdefault("timestamp", None)
            rows[chunk.entity_path].append(row)
    return rows


def _clouds(rows: dict[str, list[dict[str, Any]]]) -> dict[int, int]:
    """Per timestamp the points shown of its cloud, over all its parts (background, people, scene)."""
    out: dict[int, int] = defaultdict(int)
    for path, entity in rows.items():
        if path.startswith("/world/cloud/"):
            for r in entity:
                if r.get("Points3D:positions") is not None:
                    out[r["timestamp"]] += len(r["Points3D:positions"])
    return dict(out)


def _texts(rows: dict[str, list[dict[str, Any]]], level: str | None = None) -> dict[int, list[str]]:
    out: dict[int, list[str]] = defaultdict(list)
    for r in rows["/log/tasks"]:
        if level is None or r["TextLog:level"] == [level]:
            out[r["timestamp"]] += r["TextLog:text"]
    return out


def _marked(rows: dict[str, list[dict[str, Any]]]) -> list[int]:
    """The timestamps whose task log says another cloud stands for them (skipped or failed)."""
    marks = ("skipped:", "failed:")
    return sorted(ts for ts, t in _texts(rows).items() if any(x.startswith(marks) for x in t))


def test_recording_holds_clouds_stale_markers_cameras_and_series(made, tmp_path):
    out = _copy_out(made, tmp_path)
    path = build_recording(out, RecordingOptions(max_points=BUDGET))
    assert path == recording_path(out) and path.is_file()
    rows = read_rrd(path)

    clouds = _clouds(rows)  # one per reconstructed task, none for the profiling record at r=0.5
    assert sorted(clouds) == list(RECON_TS), clouds
    assert all(0 < n <= BUDGET for n in clouds.values()), clouds
    assert all(made["records"][ts]["points"] > BUDGET for ts in RECON_TS)  # so they were downsampled

    # a skipped task is an INFO line naming the cloud reused for it; the failed one a WARN line
    info, warn = _texts(rows, "INFO"), _texts(rows, "WARN")
    stands_for = {1: 0, 2: 0, 4: 3, 5: 3}
    for ts in (1, 2, 4):
        assert any(t.startswith("skipped:") and f"reused cloud of ts {stands_for[ts]}" in t for t in info[ts])
    assert sorted(warn) == [5] and "failed" in warn[5][0] and "cloud of ts 3" in warn[5][0], dict(warn)
    labels = {  # and the cloud that stands for it is labelled on screen
        r["timestamp"]: r["Points3D:labels"]
        for path, entity in rows.items()
        if path.startswith("/world/cloud/")
        for r in entity
        if r.get("Points3D:positions") is None and r.get("Points3D:labels")
    }
    assert labels == {ts: [f"stale: from ts {src}"] for ts, src in stands_for.items()}

    for cam in made["cameras"]:  # one pinhole (and pose) per camera, a frame per timestamp
        pins = [r for r in rows[f"/world/cameras/{cam}/image"] if r.get("Pinhole:image_from_camera")]
        assert len(pins) == 1 and pins[0]["Pinhole:resolution"][0][0] <= 320
        assert any(r.get("Transform3D:translation") for r in rows[f"/world/cameras/{cam}"])
        frames = {r["timestamp"] for r in rows[f"/world/cameras/{cam}/image"] if r.get("EncodedImage:blob")}
        assert frames == set(range(6))
    assert len([p for p in rows if p.startswith("/world/cameras/") and p.count("/") == 3]) == 3

    report = json.loads((out / "report.json").read_text())

    def series(name: str) -> dict[int, float]:
        return {r["timestamp"]: r["Scalars:scalars"][0] for r in rows[name]}

    assert series("/controller/d") == {e["window_first"]: e["d"] for e in report["epochs"]}
    assert series("/controller/Q") == {0: pytest.approx(0.1), 3: pytest.approx(0.2)}
    assert series("/controller/x/server-2") == {0: 0.0, 3: 1.0}
    assert series("/quality/observed") == {0: 0.78, 3: 0.74}
    assert series("/quality/predicted") == {0: pytest.approx(0.77), 3: pytest.approx(0.73)}
    assert series("/quality/A") == {0: 0.85, 3: 0.85}
    assert series("/servers/server-1/time_s") == {0: 0.5, 3: 1.0}
    assert series("/controller/r") == {0: 0.8, 3: 0.8}
    # the running long-term quality, window-weighted (both windows hold 3 tasks)
    assert series("/quality/long_term") == pytest.approx({0: 0.78, 3: (0.78 + 0.74) / 2})


def test_voxel_budget_keeps_clouds_within_and_close_to_the_budget():
    import numpy as np
    from edgerecon.tasks.cloud_parts import voxel_budget

    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(0, 4, (60_000, 2)), rng.normal(0, 0.005, 60_000)].astype(np.float32)
    colors = rng.integers(0, 256, (60_000, 3), dtype=np.uint8)
    for budget in (500, 5_000, 20_000):
        pts, cols = voxel_budget(plane, colors, budget)
        assert 0.85 * budget <= len(pts) <= budget, (budget, len(pts))
        assert cols is not None and cols.shape == (len(pts), 3) and cols.dtype == np.uint8
        assert np.all(pts.min(axis=0) >= plane.min(axis=0) - 1e-4)
    same, same_cols = voxel_budget(plane, colors, 60_000)  # within the budget: untouched
    assert same is plane and same_cols is colors
    with pytest.raises(ValueError, match=r"points.shape=\(3,\)"):
        voxel_budget(np.zeros(3, np.float32), None, 10)


def test_output_folder_copied_without_its_capture_still_shows_clouds_and_series(made, tmp_path, caplog):
    out = _copy_out(made, tmp_path)
    report = json.loads((out / "report.json").read_text())
    report["session_path"] = str(tmp_path / "elsewhere" / "session.toml")
    for t in report["tasks"]:  # the absolute paths of the box it ran on
        t["cloud"] = t["cloud"] and "/nonexistent" + t["cloud"]
    (out / "report.json").write_text(json.dumps(report))
    with caplog.at_level("WARNING", logger="edgerecon.tasks.recording"):
        rows = read_rrd(build_recording(out, RecordingOptions(max_points=BUDGET)))
    assert "no cameras in the recording" in caplog.text and "elsewhere" in caplog.text
    assert sorted(_clouds(rows)) == list(RECON_TS)  # found under OUT/tasks by timestamp and r
    assert not [p for p in rows if p.startswith("/world/cameras")]
    assert "/quality/observed" in rows


def test_finished_recording_is_kept_unless_asked(made, tmp_path):
    out = _copy_out(made, tmp_path)
    opts = RecordingOptions(max_points=BUDGET)
    first = build_recording(out, opts).stat().st_mtime_ns
    assert build_recording(out, opts).stat().st_mtime_ns == first
    assert build_recording(out, opts, overwrite=True).stat().st_mtime_ns >= first
    with pytest.raises(ValueError, match="max_points=0"):
        RecordingOptions(max_points=0)


def test_follow_logs_what_a_running_session_adds(made, tmp_path):
    """First pass: epoch 1 only (ts 0 fresh, 1-2 stale). Then task 3's record appears before its epoch
    is reported, then the complete report: follow picks up both and stops."""
    out = tmp_path / "run"
    shutil.copytree(made["out"], out)
    moved = tmp_path / "later"
    shutil.move(str(out / "tasks" / "000003"), moved)  # task 3 not yet reconstructed
    _report(out, made["session"], made["records"], epochs=1, complete=False)
    seen: list[dict[int, Any]] = []

    def on_poll(summary) -> None:
        seen.append(dict(summary.clouds))
        if len(seen) == 1:
            shutil.move(str(moved), out / "tasks" / "000003")
        elif len(seen) == 2:
            _report(out, made["session"], made["records"], epochs=2, complete=True)

    summary = follow(out, RecordingOptions(max_points=BUDGET), poll_s=0.01, on_poll=on_poll)
    assert [sorted(s) for s in seen] == [[0], [0, 3], [0, 3]]
    assert summary.complete and sorted(summary.stale) == [1, 2, 4, 5]
    rows = read_rrd(recording_path(out))
    assert sorted(_clouds(rows)) == [0, 3]
    assert _marked(rows) == [1, 2, 4, 5]
    assert not list(recording_path(out).parent.glob("*.journal"))


def _listening(proc: psutil.Process) -> list[tuple[str, int]]:
    conns = proc.net_connections("inet")
    return [(c.laddr.ip, c.laddr.port) for c in conns if c.status == psutil.CONN_LISTEN]


def _rerun_children() -> list[psutil.Process]:
    return [p for p in psutil.Process().children(recursive=True) if p.name() == "rerun"]


def _check_viewer(proc: psutil.Process, url: str) -> None:
    """Its sockets listen on loopback only, the page loads over loopback, analytics are off."""
    socks = _listening(proc)
    assert socks and {ip for ip, _ in socks} == {"127.0.0.1"}, socks
    assert url.startswith("http://127.0.0.1:")
    port = int(url.split("/")[2].split(":")[1])
    assert port in {p for _, p in socks}
    with urllib.request.urlopen(url, timeout=30) as resp:  # a 127.0.0.1 URL: loopback only
        assert resp.status == 200 and b"<html" in resp.read().lower()
    env = proc.environ()
    assert "FORCE_RERUN_ANALYTICS" not in env
    conf = json.loads((Path(env["XDG_CONFIG_HOME"]) / "rerun" / "analytics.json").read_text())
    assert conf["analytics_enabled"] is False


def test_live_viewer_listens_on_loopback_with_analytics_off(made, tmp_path, monkeypatch):
    """A running session (epoch 1 reported): the viewer comes up, its follower streams to it and stops
    once the report says complete."""
    from edgerecon.flows.viewer import start_live_viewer

    monkeypatch.setenv("FORCE_RERUN_ANALYTICS", "1")  # the viewer process must not inherit it
    out = _copy_out(made, tmp_path, epochs=1, complete=False)
    url, stop = start_live_viewer(
        out, port=0, grpc_port=0, poll_s=0.05, options=RecordingOptions(max_points=BUDGET)
    )
    try:
        procs = _rerun_children()
        assert len(procs) == 1
        _check_viewer(procs[0], url)
        follower = next(t for t in threading.enumerate() if t.name.startswith("viewer-follow"))
        _report(out, made["session"], made["records"], epochs=2, complete=True)
        follower.join(timeout=120)  # bounded wait for the follower to see the complete report
        assert not follower.is_alive()
    finally:
        stop()
    assert not procs[0].is_running() or procs[0].status() == psutil.STATUS_ZOMBIE
    assert sorted(_clouds(read_rrd(recording_path(out)))) == list(RECON_TS)


def test_follow_ignores_an_earlier_runs_report_until_rewritten(made, tmp_path):
    import time

    out = _copy_out(made, tmp_path, epochs=2, complete=True)  # a finished earlier run in OUT
    seen: list[bool] = []

    def on_poll(summary) -> None:
        seen.append(summary.complete)
        if len(seen) == 1:
            _report(out, made["session"], made["records"], epochs=2, complete=True)

    summary = follow(
        out, RecordingOptions(max_points=BUDGET), poll_s=0.01, newer_than_ns=time.time_ns(), on_poll=on_poll
    )
    assert seen == [False, True] and sorted(summary.clouds) == list(RECON_TS)


def test_view_command_serves_the_recording_and_stops_its_viewer(made, tmp_path):
    from edgerecon.flows.viewer import free_port

    out = _copy_out(made, tmp_path)
    port, grpc = free_port("127.0.0.1"), free_port("127.0.0.1")
    cmd = [
        str(Path(sys.executable).parent / "edgerecon"),
        "view",
        str(out),
        "--no-follow",
        "--port",
        str(port),
        "--grpc-port",
        str(grpc),
        "--max-points",
        str(BUDGET),
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    view = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        lines = []
        for line in view.stdout:  # type: ignore[union-attr]
            lines.append(line)
            if line.startswith("viewer"):
                break
        assert lines and lines[-1].startswith("viewer"), "".join(lines)
        url = lines[-1].split()[1]
        procs = [p for p in psutil.Process(view.pid).children(recursive=True) if p.name() == "rerun"]
        assert len(procs) == 1
        _check_viewer(procs[0], url)
        assert recording_path(out).is_file()
    finally:
        view.send_signal(signal.SIGTERM)
        view.wait(timeout=60)
    assert not procs[0].is_running() or procs[0].status() == psutil.STATUS_ZOMBIE


def test_non_loopback_bind_is_named_in_a_warning(caplog):
    from edgerecon.flows.viewer import check_bind, is_loopback, viewer_url

    assert all(is_loopback(h) for h in ("127.0.0.1", "::1", "[::1]", "localhost"))
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.20")
    with caplog.at_level("WARNING", logger="edgerecon.flows.viewer"):
        check_bind("127.0.0.1")
        assert not caplog.records
        check_bind("0.0.0.0")
    assert [r.levelname for r in caplog.records] == ["WARNING"] and "0.0.0.0" in caplog.text
    assert viewer_url("127.0.0.1", 9090, 9876) == (
        "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"
    )


# a software GL route that draws rerun's wasm viewer without a GPU (../shared/STYLE.md); no other traffic
CHROMIUM_FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--no-first-run",
    "--no-pings",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-domain-reliability",
    "--window-size=1280,800",
]


def _drawn_share(png: bytes) -> float:
    """The share of coloured pixels in the middle of the 3D view (clear of the side panels, whose
    chrome is grey but for small accents): the cloud, once the recording is drawn."""
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    h, w = img.shape[:2]
    hsv = cv2.cvtColor(img[int(h * 0.15) : int(h * 0.6), int(w * 0.25) : int(w * 0.6)], cv2.COLOR_BGR2HSV)
    return float(((hsv[..., 1] > 60) & (hsv[..., 2] > 50)).mean())


def _screenshot_until_drawn(url: str, profile: Path, budget_s: float) -> tuple[bytes, float]:
    """Open ``url`` in headless Chromium over its DevTools protocol (on 127.0.0.1) and take
    screenshots until the 3D view shows the cloud or ``budget_s`` runs out; the last one and its
    share of drawn pixels."""
    import base64

    from devtools import drive_page

    async def shoot(call: Any) -> tuple[bool, tuple[bytes, float]]:
        shot = await call("Page.captureScreenshot", format="png")
        png = base64.b64decode(shot["result"]["data"])
        share = _drawn_share(png)
        return share > 0.02, (png, share)

    return drive_page(url, profile, CHROMIUM_FLAGS, budget_s, 5.0, shoot, initial=(b"", 0.0))


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is absent (apt install chromium)")
def test_viewer_page_draws_the_recording_in_headless_chromium(made, tmp_path):
    """`edgerecon view`'s server on a finished session: the recording it serves holds every timestamp,
    cloud and camera (read back with rerun's own RRD reader), and headless Chromium (software GL)
    draws it: the page is not the dark empty canvas and the 3D view shows the cloud."""
    import cv2
    import numpy as np
    from edgerecon.flows.viewer import start_live_viewer

    out = _copy_out(made, tmp_path)
    url, stop = start_live_viewer(out, port=0, grpc_port=0)  # the default budget: the whole tiny cloud
    try:
        rows = read_rrd(recording_path(out))  # what the viewer serves
        png, share = _screenshot_until_drawn(url + "&renderer=webgl", tmp_path / "chromium", budget_s=180)
    finally:
        stop()
    timeline = {r["timestamp"] for path in rows for r in rows[path] if r["timestamp"] is not None}
    assert timeline == set(range(6))  # every timestamp of the session is on the slider
    assert sorted(_clouds(rows)) == list(RECON_TS)  # one cloud per reconstructed task
    assert {p.split("/")[3] for p in rows if p.startswith("/world/cameras/") and p.count("/") == 3} == set(
        made["cameras"]
    )
    (tmp_path / "viewer.png").write_bytes(png)
    gray = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2GRAY)
    assert gray.std() > 10, f"a dark, empty page ({gray.std()=:.1f}); screenshot {tmp_path / 'viewer.png'}"
    assert share > 0.02, f"the 3D view shows no cloud ({share=:.4f}); screenshot {tmp_path / 'viewer.png'}"


@pytest.fixture(scope="module")
def handshake(tmp_path_factory) -> dict[str, Any]:
    """Two rendered actors apart at ts 0 (a surround rig of 4 cameras; one frame a second, so that the
    static background's median is the room) and that task reconstructed in split mode (a hull)."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.recon.reconstruct import preset_config, reconstruct_task
    from edgerecon.tasks.render.session import render_session

    root = tmp_path_factory.mktemp("handshake")
    manifest = render_session(
        "handshake",
        root / "scene",
        cameras=4,
        timestamps=12,
        width=320,
        height=180,
        fps=1.0,
        layout="surround",
    )
    rec = reconstruct_task(
        CaptureSession.open(manifest), 0, 0.8, root / "run", backend="cpu", config=preset_config("fast")
    ).to_dict()
    rec["cloud"] = str(rec["cloud"])
    return {"manifest": manifest, "out": root / "run", "record": rec}


def _packed(rgb):
    """rerun's colour column: 0xRRGGBBAA per point."""
    import numpy as np

    c = np.asarray(rgb, np.uint64)
    return (c[:, 0] << 24) | (c[:, 1] << 16) | (c[:, 2] << 8) | 255


def test_people_stand_out_over_a_dimmed_background(handshake, tmp_path):
    """Each person its own entity, in the cloud file's true colours and drawn larger than the background,
    whose colours are dimmed; the two real actors are two people, each on its own actor's surface."""
    import numpy as np
    import open3d as o3d
    from edgerecon.tasks.cloud_parts import BACKGROUND_DIM, read_cloud
    from edgerecon.tasks.recording import BACKGROUND, PEOPLE
    from scipy.spatial import cKDTree

    out = tmp_path / "run"
    shutil.copytree(handshake["out"], out)
    rec = handshake["record"]
    assert rec["details"]["foreground"] == "split" and rec["details"]["method"] == "hull"
    _report(out, handshake["manifest"], {0: rec, 3: rec}, epochs=1, complete=True)
    rows = read_rrd(build_recording(out))
    pts, cols = read_cloud(Path(rec["cloud"]))
    n_bg = rec["details"]["background"]["points"]
    people = sorted(p for p in rows if p.startswith(f"/{PEOPLE}/") and p.count("/") == 4)
    assert len(people) >= 2, people
    truth = set(_packed(cols[: len(pts) - n_bg]).tolist())  # the foreground's own colours
    gt = np.asarray(
        o3d.io.read_point_cloud(str(handshake["manifest"].parent / "gt_actors" / "000000.ply")).points
    )
    xs = gt[:, 0] > np.median(gt[:, 0])  # the two actors stand apart along x at ts 0
    on_actor = []
    for path in people:
        row = next(r for r in rows[path] if r.get("Points3D:positions") is not None)
        assert set(row["Points3D:colors"]) <= truth  # true colours, not a tint
        assert row["Points3D:radii"][0] < -2.0  # larger than the background's (UI points: negative)
        xyz = np.asarray(row["Points3D:positions"])
        near = [float((cKDTree(gt[side]).query(xyz)[0] < 0.03).mean()) for side in (xs, ~xs)]
        on_actor.append(near)
        box = rows[f"{path}/box"][0]
        assert box["Boxes3D:labels"] and box["Boxes3D:colors"]
    # the two largest people lie each on one actor (over half their points within 3 cm), not the same one
    best = [int(np.argmax(n)) for n in on_actor[:2]]
    assert sorted(best) == [0, 1] and all(max(n) > 0.5 for n in on_actor[:2]), on_actor
    colours = {rows[f"{p}/box"][0]["Boxes3D:colors"][0] for p in people}
    assert len(colours) == len(people)  # a colour per person

    bg = next(r for r in rows[f"/{BACKGROUND}"] if r.get("Points3D:positions") is not None)
    assert -2.0 < bg["Points3D:radii"][0] < 0
    shown = (np.asarray(bg["Points3D:colors"], np.uint64)[:, None] >> np.array([24, 16, 8], np.uint64)) & 255
    assert shown.mean() <= BACKGROUND_DIM * cols[len(pts) - n_bg :].mean() + 2  # dimmed


def test_split_cloud_falls_back_to_one_scene_and_keeps_the_budget():
    """A record that does not split its cloud (full mode) is one scene; a split one keeps its
    background's count apart and the people within the point budget."""
    import numpy as np
    from edgerecon.tasks.cloud_parts import split_cloud

    rng = np.random.default_rng(1)
    blob = lambda c, n: rng.normal(c, 0.05, (n, 3)).astype(np.float32)  # noqa: E731
    fg = np.concatenate([blob((0, 0, 0), 800), blob((2, 0, 0), 600)])
    bg = rng.uniform(-3, 3, (3000, 3)).astype(np.float32)
    pts = np.concatenate([fg, bg])
    cols = rng.integers(0, 256, (len(pts), 3), dtype=np.uint8)
    full = {"details": {"foreground": "full"}}
    assert split_cloud(pts, cols, full, 10_000).scene is not None
    rec = {"details": {"foreground": "split", "method": "stereo", "background": {"points": len(bg)}}}
    parts = split_cloud(pts, cols, rec, 10_000)
    assert parts.scene is None and [len(p[0]) for p in parts.people] == [800, 600]
    assert len(parts.background[0]) == len(bg)
    small = split_cloud(pts, cols, rec, 1000)
    assert sum(len(p[0]) for p in small.people) + len(small.background[0]) <= 1000
    assert len(small.people) == 2


def test_follow_looks_once_more_after_stop(made, tmp_path):
    """The run's last report, written just before the viewer is stopped, is in the recording."""
    out = _copy_out(made, tmp_path, epochs=1, complete=False)
    stop = threading.Event()
    polls: list[set[int]] = []

    def on_poll(summary) -> None:
        polls.append(set(summary.epochs))
        if len(polls) == 1:  # the run writes its last report and the caller stops at once
            _report(out, made["session"], made["records"], epochs=2, complete=False)
            stop.set()

    summary = follow(out, RecordingOptions(max_points=BUDGET), poll_s=60, stop=stop, on_poll=on_poll)
    assert summary.epochs == {1, 2} and not summary.over
    rows = read_rrd(recording_path(out))
    assert {r["timestamp"] for r in rows["/quality/observed"]} == {0, 3}


def test_follow_wakes_on_a_change_not_the_interval(made, tmp_path):
    """With a poll interval far beyond the test's bound, follow still sees the complete report (its
    folder watched with watchfiles)."""
    out = _copy_out(made, tmp_path, epochs=1, complete=False)
    done: list[Any] = []
    thread = threading.Thread(
        target=lambda: done.append(follow(out, RecordingOptions(max_points=BUDGET), poll_s=600)), daemon=True
    )
    thread.start()
    threading.Event().wait(1.0)
    _report(out, made["session"], made["records"], epochs=2, complete=True)
    thread.join(timeout=120)
    assert not thread.is_alive() and done and done[0].complete


def test_snapshot_keeps_the_time_of_the_report_it_read(made, tmp_path, monkeypatch):
    """A report rewritten while the recording reads it: the recording names the time of the one it
    read, so the next build sees the newer report as new and rebuilds."""
    from edgerecon.tasks import recording

    out = _copy_out(made, tmp_path, epochs=1, complete=True)
    real = recording._read_json
    rewritten: list[bool] = []

    def read_then_rewrite(path: Path) -> dict[str, Any] | None:  # a session writing as it is read
        data = real(path)
        if path.name == "report.json" and not rewritten:
            rewritten.append(True)
            mtime = path.stat().st_mtime_ns
            _report(out, made["session"], made["records"], epochs=2, complete=True)
            os.utime(path, ns=(mtime + 10**9, mtime + 10**9))  # a coarse clock still tells them apart
        return data

    monkeypatch.setattr(recording, "_read_json", read_then_rewrite)
    first = read_rrd(build_recording(out, RecordingOptions(max_points=BUDGET)))
    assert {r["timestamp"] for r in first["/quality/observed"]} == {0}
    second = read_rrd(build_recording(out, RecordingOptions(max_points=BUDGET)))
    assert {r["timestamp"] for r in second["/quality/observed"]} == {0, 3}


def test_attention_lines_are_warnings_once(made, tmp_path):
    """A worker death and A out of reach are WARN lines, each logged once however often it is polled."""
    from edgerecon.tasks.recording import RecordingBuilder

    out = _copy_out(made, tmp_path, epochs=2, complete=False)
    report = json.loads((out / "report.json").read_text())
    report["quality_reachable"] = False
    report["quality_reach_note"] = "A = 0.95 is above the profiled F(1) = 0.81"
    report["worker_deaths"] = [{"time": 1.0, "worker": "server-2", "cause": "memory", "memory": {}}]
    (out / "report.json").write_text(json.dumps(report))
    builder = RecordingBuilder(out, RecordingOptions(max_points=BUDGET))
    builder.poll()
    builder.poll()
    rows = read_rrd(builder.close())
    warn = [t for ts in _texts(rows, "WARN").values() for t in ts]
    assert sorted(w.split(":")[0] for w in warn) == [
        "A out of reach",
        "failed",
        "worker server-2 died (cause memory)",
    ]
    assert "0.81" in next(w for w in warn if w.startswith("A out"))


def _box_pixels(png: bytes, rgb: tuple[int, int, int], tol: int = 30) -> int:
    """How many pixels of the screenshot have (about) the colour ``rgb``: a person's box outline."""
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(np.int32)
    return int((np.abs(img - np.array(rgb)).max(axis=-1) < tol).sum())


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is absent (apt install chromium)")
def test_viewer_page_draws_the_people_in_their_boxes_in_headless_chromium(handshake, tmp_path):
    """The handshake's two actors in the served viewer: the 3D view is drawn, with the first two
    people's box colours on screen. The screenshot goes to $EDGERECON_SCREENSHOTS when set (docs/)."""
    from edgerecon.flows.viewer import start_live_viewer
    from edgerecon.tasks.recording import PERSON_COLOURS

    out = tmp_path / "run"
    shutil.copytree(handshake["out"], out)
    _report(
        out, handshake["manifest"], {0: handshake["record"], 3: handshake["record"]}, epochs=1, complete=True
    )
    url, stop = start_live_viewer(out, port=0, grpc_port=0)
    try:
        png, share = _screenshot_until_drawn(url + "&renderer=webgl", tmp_path / "chromium", budget_s=180)
    finally:
        stop()
    shot = tmp_path / "viewer-people.png"
    shot.write_bytes(png)
    if os.environ.get("EDGERECON_SCREENSHOTS"):
        dest = Path(os.environ["EDGERECON_SCREENSHOTS"])
        dest.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, dest / shot.name)
    assert share > 0.02, f"the 3D view shows no cloud ({share=:.4f}); screenshot {shot}"
    drawn = [_box_pixels(png, c) for c in PERSON_COLOURS[:2]]
    assert all(n > 20 for n in drawn), f"person boxes' pixels {drawn}; screenshot {shot}"


def test_folder_watch_wakes_on_a_change_and_falls_back_to_the_timeout(tmp_path):
    """A folder that does not exist yet is waited on by the timeout alone, then watched once it exists:
    a file written under it ends a wait far shorter than its timeout; stop ends a wait at once."""
    from edgerecon.tasks.watch import FolderWatch

    stop = threading.Event()
    root = tmp_path / "live"
    watch = FolderWatch(root, stop, ignore=lambda p: "/viewer/" in p)
    assert watch.wait(0.05) is False and not watch.watching  # nothing to watch yet
    (root / "viewer").mkdir(parents=True)
    assert watch.wait(0.05) is False and watch.watching  # set up: the caller looks once more
    woke: list[bool] = []
    writer = threading.Timer(0.5, lambda: (root / "cam0").mkdir())
    writer.start()
    waiter = threading.Thread(target=lambda: woke.append(watch.wait(600)), daemon=True)
    waiter.start()
    waiter.join(timeout=120)  # bounded: the wait's own timeout is 600 s
    assert woke == [False]
    threading.Timer(0.3, stop.set).start()
    assert watch.wait(600) is True
    watch.close()
