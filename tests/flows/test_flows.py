"""The session flow on a real Prefect server and a real embedded cluster (separate worker processes):
epochs are flow runs, tasks land where x says, the DD of window t+1 overlaps the reconstructions of
window t, a rendered session ends with its report and clouds, and a second run reuses finished tasks."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest
from test_flows_helpers import cluster_address, prefect_server, render_walk

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def env(request, tmp_path_factory):
    from edgerecon.flows.prefect_server import use_server

    server = prefect_server(request.config, tmp_path_factory)
    with use_server(server):
        address = cluster_address(request.config, server.api_url)
        yield server, address, tmp_path_factory.mktemp("flows")


def _run(env, out: Path, **kw):
    from edgerecon.flows.session_flow import session_flow

    _, address, root = env
    manifest = render_walk(root)
    # The mechanics tests run without the F(r) profile: on these tiny scenes its reconstructions of task 0
    # would be reused by epoch 1 in a millisecond, too short for timing checks. It has its own test.
    kw.setdefault("profile_quality", False)
    kw.setdefault("profile_servers", False)
    kw.setdefault("window_max", 4)
    state = session_flow(session=str(manifest), out=str(out), scheduler=address, return_state=True, **kw)
    assert state.is_completed(), state.message
    return state, json.loads((out / "report.json").read_text())


@pytest.fixture(scope="module")
def first(env):
    out = env[2] / "out"
    return _run(env, out)


def test_rendered_session_completes_with_report_and_clouds(first):
    _, report = first
    t = report["totals"]
    assert t["tasks"] == 12 and t["epochs"] >= 2
    assert t["reconstructed"] == t["selected"] > 0 and t["failed"] == 0
    for task in report["tasks"]:
        assert Path(task["cloud"]).is_file() and Path(task["cloud"]).suffix == ".ply"
    assert t["long_term_quality"] is not None and 0 < t["long_term_quality"] <= 1
    assert (Path(report["out"]) / "convergence.png").stat().st_size > 1000
    covered = [ts for e in report["epochs"] for ts in range(e["window_first"], e["window_last"] + 1)]
    assert covered == list(range(12))  # the windows tile the session


def test_tasks_land_on_the_workers_x_names(first):
    _, report = first
    for e in report["epochs"]:
        mine = [t for t in report["tasks"] if t["epoch"] == e["epoch"]]
        by_worker: dict[str, int] = {}
        for t in mine:
            by_worker[t["worker"]] = by_worker.get(t["worker"], 0) + 1
        assert by_worker == {k: v for k, v in e["x"].items() if v > 0}, e["epoch"]
        assert all(t["worker"] == t["server"] for t in mine)


def test_dd_of_next_window_overlaps_reconstruction(first):
    """Fig. 6 from the recorded order (not wall-clock overlap): the DD of window t+1 is submitted to the DD
    worker before the flow collects window t's reconstructions, and each window's tasks start after the
    DD that selected them ended (the records' own start/end). Whether the DD also starts before window
    t's last task ends depends on durations on these tiny scenes (the DD worker first scores window t-1):
    not asserted here; the non-pipelined order is (test_strategy_traditional_...)."""
    _, report = first
    eps = report["epochs"]
    for e in eps[:-1]:
        assert e["dd_next"]["worker"] == "dd"
        assert e["dd_next_submitted"] < e["recon_collected"], e["epoch"]
    for prev, e in itertools.pairwise(eps):
        mine = [t for t in report["tasks"] if t["epoch"] == e["epoch"] and t.get("start")]
        assert all(t["start"] >= prev["dd_next"]["end"] for t in mine), e["epoch"]


def test_each_epoch_is_a_flow_run_with_its_artifact(env, first):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (
        ArtifactFilter,
        ArtifactFilterFlowRunId,
        FlowRunFilter,
        FlowRunFilterParentFlowRunId,
    )

    state, report = first
    session_id = state.state_details.flow_run_id
    with get_client(sync_client=True) as client:
        runs = client.read_flow_runs(
            flow_run_filter=FlowRunFilter(parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=[session_id]))
        )
        assert sorted(r.name for r in runs) == sorted(f"walk/epoch-{e['epoch']}" for e in report["epochs"])
        assert all(r.state.is_completed() for r in runs)
        # Window t is scored on the DD worker while window t+1 reconstructs, so epoch t's tables are
        # written once it is observed: by the run of epoch t+1 (the last one's by the session run).
        epoch_ids = [r.id for r in runs] + [session_id]
        arts = client.read_artifacts(
            artifact_filter=ArtifactFilter(flow_run_id=ArtifactFilterFlowRunId(any_=epoch_ids))
        )
    keys = {a.key for a in arts}
    run = f"walk-arbitrary-{str(session_id).replace('-', '')[:8]}"  # per session, strategy and flow run
    for e in report["epochs"]:
        assert {f"{run}-epoch-{e['epoch']}", f"{run}-epoch-{e['epoch']}-tasks"} <= keys
    table = next(a for a in arts if a.key == f"{run}-epoch-1")
    assert "observed_quality" in str(table.data) and "server_times_s" in str(table.data)
    assert f"{run}-summary" in keys
    summary = str(next(a for a in arts if a.key == f"{run}-summary").data)
    # the plot is drawn in the UI (inline PNG, issue 24) and named as a file beside the report, and the
    # summary says how to open the 3D viewer
    assert "data:image/png;base64," in summary and "convergence.png" in summary
    assert f"edgerecon view {report['out']}" in summary
    # the session's progress artifact ends at every task covered
    progress = [a for a in arts if a.key == f"{run}-progress"]
    assert len(progress) == 1 and progress[0].type == "progress", [(a.key, a.type) for a in arts]
    assert float(progress[0].data) == 100.0, progress[0].data


def test_second_run_reuses_finished_tasks(env, first):
    """A rerun on the same output reuses every task it asks for that the first run finished. Its
    controller may decide differently from epoch 2 on: arbitrary windows follow the measured server times
    (alpha b), and reused tasks take no time."""
    _, report1 = first
    out = Path(report1["out"])
    _, report2 = _run(env, out)
    done1 = {(t["timestamp"], t["r"]) for t in report1["tasks"] if t["status"] == "ok"}
    again = [t for t in report2["tasks"] if (t["timestamp"], t["r"]) in done1]
    assert again and all(t["reused"] for t in again)
    assert report2["totals"]["reused"] == len(again)
    assert report2["epochs"][0]["r"] == report1["epochs"][0]["r"]  # epoch 1 is planned identically


def test_strategy_traditional_reconstructs_every_task_at_full_ratio(env):
    _, report = _run(env, env[2] / "trad", strategy="traditional", max_epochs=1)
    assert all(e["selected"] == e["window"] for e in report["epochs"])
    assert {t["r"] for t in report["tasks"]} == {1.0}
    # Not pipelined (models.strategies.NOT_PIPELINED), from the records' own start/end: the (empty) DD of
    # window 2 started only after every reconstruction of window 1 had ended.
    e1 = report["epochs"][0]
    ends = [t["end"] for t in report["tasks"] if t["epoch"] == 1 and t.get("end")]
    assert e1["dd_next"] is not None and ends
    assert e1["dd_next"]["start"] >= max(ends)


def test_quality_curve_is_profiled_on_the_scene_before_the_first_epoch(env):
    """F(r) is fitted once per scene (paper Fig. 8) from the first task at several ratios, and the
    controller plans epoch 1 with it: its predicted quality is A(d) F(r) of the fitted curve."""
    import numpy as np
    from edgerecon.models.curves import quality_vs_ratio

    _, report = _run(env, env[2] / "profiled", profile_quality=True, max_epochs=2)
    prof = report["quality_profile"]
    assert prof["timestamp"] == 0 and len(prof["ratios"]) >= 3 and prof["f"] is not None
    fitted = np.asarray(quality_vs_ratio(np.asarray(prof["ratios"]), tuple(prof["f"])))
    np.testing.assert_allclose(fitted, prof["fscores"], atol=0.06)  # the fit follows the measurements
    assert prof["fscores"][0] > prof["fscores"][-1]  # r = 1 scores above r = 0.2 on this scene
    # total_time_s counts from the first epoch's start: the profiling before it is reported apart, so what
    # the total holds beyond the epochs' own wall time (the first plan, the last window's scores) is less
    # than the profiling (a total that counted it would exceed the epochs by at least profiling_s)
    t = report["totals"]
    beyond = t["total_time_s"] - sum(e["epoch_wall_s"] for e in report["epochs"])
    assert prof["profiling_s"] > 0 and report["profiling_s"] >= prof["profiling_s"]
    assert 0 <= beyond < report["profiling_s"], (beyond, report["profiling_s"])
    e1 = report["epochs"][0]
    # A(d) is at most ~1.03 under the prior weights, so a prediction made with the fitted F stays below this
    assert e1["predicted_quality"] <= 1.05 * float(quality_vs_ratio(e1["r"], tuple(prof["f"])))


def test_run_command_prints_the_summary_and_where_to_look_in_the_ui(env):
    from edgerecon.flows.cli import app
    from typer.testing import CliRunner

    server, address, root = env
    manifest = render_walk(root)
    out = root / "cli-run"
    res = CliRunner().invoke(
        app,
        ["run", str(manifest), "--out", str(out), "--scheduler", address, "--window-max", "4", "--direct"],
    )
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "report" in text and "reconstructed" in text and server.ui_page("runs/flow-run/") in text  # V2
    assert (out / "report.json").is_file()


def test_run_console_has_one_line_per_epoch_and_no_prefect_state_lines(env):
    """`edgerecon run` as a user starts it (its own embedded cluster, whose workers inherit the console's
    settings): the engine's "Finished in state" lines stay in the UI, each epoch has its one line, and
    `-v` is what brings Prefect's lines back (not tested here: it only leaves the defaults alone)."""
    import os
    import re
    import subprocess
    import sys

    server, _, root = env
    manifest = render_walk(root, timestamps=6)
    exe = Path(sys.executable).with_name("edgerecon")
    args = [str(exe), "run", str(manifest), "--out", str(root / "quiet"), "--window-max", "3"]
    envv = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_LOGGING")}
    res = subprocess.run(
        [*args, "--direct", "--no-profile", "--no-viewer"],
        env={**envv, "PREFECT_API_URL": server.api_url},
        capture_output=True,
        text=True,
        timeout=300,
    )
    text = res.stdout + res.stderr
    assert res.returncode == 0, text[-3000:]
    assert not re.search(r"Finished in state", text) and "Traceback" not in text, text[-3000:]
    epochs = json.loads((root / "quiet" / "report.json").read_text())["totals"]["epochs"]
    assert len(re.findall(r"^epoch \d+: d=", text, flags=re.M)) == epochs >= 2, text[-3000:]


def test_served_deployment_runs_a_session_triggered_by_run(env):
    import os
    import subprocess
    import sys
    import time

    from edgerecon.flows.runner import served_deployment

    server, address, root = env
    manifest = render_walk(root)
    exe = Path(sys.executable).with_name("edgerecon")
    envv = {**os.environ, "PREFECT_API_URL": server.api_url}
    serve = subprocess.Popen(
        [str(exe), "serve", "--name", "test-serve", "--scheduler", address],
        env=envv,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.monotonic() + 120
        while served_deployment("test-serve") is None:
            assert serve.poll() is None and time.monotonic() < deadline, "serve did not come up"
            time.sleep(1)
        out = root / "deployed"
        res = subprocess.run(
            [
                str(exe),
                "run",
                str(manifest),
                "--out",
                str(out),
                "--deployment",
                "test-serve",
                "--window-max",
                "4",
            ],
            env=envv,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
        assert "deployment session/test-serve" in res.stdout
        report = json.loads((out / "report.json").read_text())
        assert report["totals"]["tasks"] == 12
    finally:
        serve.terminate()
        serve.wait(timeout=30)


def test_short_session_meets_A_on_a_rendered_scene(env):
    """A 40-task session (the paper's promise on short sessions): the real flow, with the per-scene F(r)
    profile and the controller's horizon-aware floor, ends within 0.01 of A, and the report says from
    which epoch on the running average stayed there."""
    from edgerecon.tasks.render.session import render_session

    _, address, root = env
    from edgerecon.flows.session_flow import session_flow

    manifest = render_session("walk", root / "walk40", cameras=3, timestamps=40, width=320, height=180)
    out = root / "short"
    # A within this small scene's F(r) (0.70 at r = 0.5, 0.79 at r = 1 with 3 cameras at 320x180)
    state = session_flow(
        session=str(manifest),
        out=str(out),
        scheduler=address,
        A=0.72,
        V=3.0,
        window_max=8,
        profile_servers=False,
        return_state=True,
    )
    assert state.is_completed(), state.message
    report = json.loads((out / "report.json").read_text())
    t = report["totals"]
    assert report["complete"] is True and report["quality_reachable"] is True
    assert t["tasks"] == 40 and t["failed"] == 0 and t["worker_deaths"] == 0
    assert t["selected"] < 40  # the DD skipped tasks of this slow scene
    assert t["abs_quality_gap"] <= 0.01, (
        t["long_term_quality"],
        [e["observed_quality"] for e in report["epochs"]],
    )
    assert t["converged_epoch"] is not None and t["converged_epoch"] <= t["epochs"]
    assert report["epochs"][-1]["observed_long_term_quality"] == pytest.approx(t["long_term_quality"])


def test_session_without_references_runs_on_the_held_out_view_proxy(env):
    """A session with no references asked to observe the held-out view (``quality_signal="proxy"``): the
    controller observes the leave-one-camera-out score instead of running blind, its F(r) profile is
    measured on the same score, and every reconstructed task reports its held-out view."""
    import re

    _, address, root = env
    from edgerecon.flows.session_flow import session_flow

    manifest = render_walk(root)
    text = manifest.read_text()
    bare = manifest.with_name("session-noref.toml")
    bare.write_text(re.sub(r"\[reference\][^\[]*", "", text))
    out = root / "proxy"
    state = session_flow(
        session=str(bare),
        out=str(out),
        scheduler=address,
        window_max=4,
        max_epochs=3,
        profile_servers=False,
        quality_signal="proxy",  # "auto" audits a session without references (test_audit_flow.py)
        return_state=True,
    )
    assert state.is_completed(), state.message
    report = json.loads((out / "report.json").read_text())
    assert report["quality_signal"] == "proxy" and report["tau"] is None
    assert report["quality_profile"]["signal"] == "proxy" and len(report["quality_profile"]["ratios"]) >= 3
    observed = [e["observed_quality"] for e in report["epochs"]]
    assert all(q is not None and 0.0 < q <= 1.0 for q in observed), observed
    assert all(e["Q_after"] is not None for e in report["epochs"])  # the controller observed each epoch
    ok = [t for t in report["tasks"] if t["status"] == "ok"]
    assert ok and all(0.0 < t["details"]["holdout"]["proxy"] <= 1.0 for t in ok)
    assert report["totals"]["holdout_proxy_mean"] is not None
    assert report["totals"]["long_term_quality"] is not None
    # A is read as a share of the first task's held-out score at r = 1, the profile's own measurement.
    prof = report["quality_profile"]
    at_r1 = prof["fscores"][prof["ratios"].index(max(prof["ratios"]))]
    assert report["proxy_scale"] == pytest.approx(at_r1)
    assert report["A_observed"] == pytest.approx(report["A"] * at_r1)
    t = report["totals"]
    assert t["abs_quality_gap"] == pytest.approx(abs(t["long_term_quality"] - report["A_observed"]))


def test_an_unreadable_frame_is_one_failed_task_and_the_session_completes(env):
    """One frame that does not decode mid-session (its header intact, its data cut short): the DD records
    that task as failed, naming the camera and file, and every other task is still processed."""
    import shutil

    _, address, root = env
    from edgerecon.flows.session_flow import session_flow

    src = render_walk(root).parent
    broken = root / "walk-broken"
    if not broken.exists():
        shutil.copytree(src, broken)
    frame = next((broken / "frames" / "cam1").glob("000005.*"))
    data = frame.read_bytes()
    frame.write_bytes(data[: max(64, len(data) // 8)])
    out = root / "broken-out"
    state = session_flow(
        session=str(broken / "session.toml"),
        out=str(out),
        scheduler=address,
        window_max=4,
        profile_quality=False,
        profile_servers=False,
        return_state=True,
    )
    assert state.is_completed(), state.message
    report = json.loads((out / "report.json").read_text())
    failed = [t for t in report["tasks"] if t["status"] != "ok"]
    assert [t["timestamp"] for t in failed] == [5], failed
    assert "cam1" in failed[0]["reason"] and frame.name in failed[0]["reason"]
    assert report["totals"]["failed"] == 1 and report["totals"]["tasks"] == 12


def test_server_times_leave_out_tasks_found_on_disk():
    """C_k of an epoch (`epoch._span`): first start to last end of each server's batch, without a task
    the worker found already reconstructed (~0 s of no work, which would drag the O_k correction down)
    nor a resumed one (no start)."""
    from edgerecon.flows.epoch import _span

    recs = [
        {"server": "server-1", "start": 10.0, "end": 12.5},
        {"server": "server-1", "start": 12.5, "end": 14.0},
        {"server": "server-1", "start": 20.0, "end": 20.01, "reused": True},
        {"server": "server-2", "start": 10.0, "end": 10.001, "reused": True},
        {"server": None, "start": None, "end": None, "reused": True, "resumed": True},
    ]
    assert _span(recs) == {"server-1": 4.0}


def test_prefect_bookkeeping_is_off_the_critical_path(env, monkeypatch):
    """The epochs are driven by the engine's thread (flows.engine); Prefect's flow runs, tables and partial
    reports are written beside it. An artifact writer slowed on purpose (1.5 s a table) therefore delays
    only the view: while the tables of epoch e are being written (by the flow run of epoch e+1), the
    servers already run epoch e+2. With the writer on the epochs' path, e+2 could start only after them."""
    import time

    from edgerecon.flows import epoch as epoch_mod

    real = epoch_mod.epoch_artifacts
    written: dict[int, float] = {}

    def slow(name, row, records, **kw):
        time.sleep(1.5)
        out = real(name, row, records, **kw)
        written[int(row["epoch"])] = time.time()
        return out

    monkeypatch.setattr(epoch_mod, "epoch_artifacts", slow)
    _, report = _run(env, env[2] / "slow-tables", window_max=3)
    assert report["totals"]["prefect_lag_s"] >= 0
    starts: dict[int, float] = {}
    for t in report["tasks"]:
        if t.get("start") is not None and not t.get("reused"):
            starts[t["epoch"]] = min(starts.get(t["epoch"], t["start"]), t["start"])
    ahead = [e for e in written if e + 2 in starts]
    assert ahead, (sorted(written), sorted(starts))
    for e in ahead:
        assert starts[e + 2] < written[e], (e, starts[e + 2], written[e])
    assert set(written) == {e["epoch"] for e in report["epochs"]}  # every epoch's tables, all the same


def test_every_epoch_row_key_is_declared(first):
    """report.json's epochs[] rows carry only the keys flows.records.EpochRow declares (its field names are
    the report's), and the row every epoch gets at its end has all of its plan and timing keys."""
    from edgerecon.flows.records import EpochRow

    _, report = first
    declared = set(EpochRow.__annotations__)
    for e in report["epochs"]:
        assert set(e) <= declared, set(e) - declared
        assert {"epoch", "d", "r", "x", "window", "selected", "critical_path_s", "epoch_wall_s"} <= set(e)
