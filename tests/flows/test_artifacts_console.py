"""The operator's console and the Prefect UI (issue 11): the session's progress artifact, numbers rounded
where people read them, pycolmap's glog quiet in the workers the embedded cluster spawns.

The artifacts are written to a real Prefect server (``prefect_test_harness``) and read back through its
API; the glog level is read inside a real worker process of ``cluster.local.local_cluster``."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def harness():
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=240):
        yield


def _artifact(key: str):
    from prefect.artifacts import Artifact

    art = Artifact.get(key)
    assert art is not None, f"no artifact {key}"
    return art


def _rows(key: str) -> list[dict]:
    import json

    data = _artifact(key).data  # a table artifact's rows, stored as JSON
    return list(data if isinstance(data, list) else json.loads(data))


def test_progress_artifact_follows_the_tasks_covered(harness):
    from edgerecon.flows.artifacts import progress_key, session_progress_start, session_progress_update
    from prefect import flow

    seen: list[tuple[float | None, str]] = []

    @flow(name="progress-check")
    def session(total: int, windows: list[int]) -> str:
        art_id = session_progress_start("Walk demo", total)
        covered = 0
        for epoch, w in enumerate(windows, start=1):
            covered += w
            pct = session_progress_update(art_id, "Walk demo", covered, total, epoch)
            art = _artifact(progress_key("Walk demo"))
            seen.append((pct, art.description or ""))
            assert art.data == pct
        return str(art_id)

    state = session(10, [3, 4, 3], return_state=True)
    assert state.is_completed(), state.message
    run_hex = str(state.state_details.flow_run_id).replace("-", "")[:8]
    assert (
        progress_key("Walk demo", run_id=state.state_details.flow_run_id) == f"walk-demo-{run_hex}-progress"
    )
    assert [p for p, _ in seen] == [30.0, 70.0, 100.0]
    assert seen[1][1].startswith("Walk demo: 7 of 10 tasks covered after epoch 2")
    art = _artifact(f"walk-demo-{run_hex}-progress")
    assert art.type == "progress" and art.data == 100.0
    assert str(art.flow_run_id) == str(state.state_details.flow_run_id)  # shown on the session's run page


def test_artifact_keys_are_per_session_strategy_and_flow_run(harness):
    """Runs of two strategies on one session and a rerun each keep their own progress, tables and summary
    (nothing overwrites another run's); a session name outside ASCII still gives a valid Prefect key."""
    import re

    from edgerecon.flows.artifacts import progress_key, report_key, run_key, session_progress_start
    from prefect import flow

    @flow(name="keys-check")
    def session(strategy: str) -> str:
        assert session_progress_start("Übung 1", 3) is not None  # keyed by this run, read from its context
        return progress_key("Übung 1")

    keys = [session(s) for s in ("arbitrary", "baseline", "arbitrary")]  # the last: a rerun
    assert len(set(keys)) == 3, keys
    assert keys[0].startswith("ubung-1-arbitrary-") and keys[1].startswith("ubung-1-baseline-")
    for key in keys:
        assert re.fullmatch(r"[a-z0-9-]+", key) and _artifact(key).data == 0.0
    run_id = "9f8e7d6c-5b4a-4321-8000-000000000000"
    assert run_key("Übung 1", "fixed", run_id) == "ubung-1-fixed-9f8e7d6c"
    report = {"session": "Übung 1", "strategy": "fixed", "flow_run_id": run_id}
    assert report_key(report) == "ubung-1-fixed-9f8e7d6c"  # the summary's and the live summary's prefix
    assert re.fullmatch(r"[a-z0-9-]+", run_key("東京", "arbitrary", run_id))  # no ASCII form: still valid


def test_summary_artifact_shows_the_convergence_plot(harness, tmp_path):
    """The session summary carries the convergence plot as an image the UI draws (the PNG inline as a
    data URI), byte for byte the file beside the report; without a plot, no image."""
    import base64
    import re

    from edgerecon.flows.artifacts import convergence_plot, report_key, session_summary
    from prefect import flow

    epochs = [
        {"epoch": i, "d": 0.01, "r": 0.6, "observed_quality": q, "predicted_quality": q}
        for i, q in enumerate((0.7, 0.75, 0.8), start=1)
    ]
    totals = dict(
        total_time_s=12.0, epochs=3, tasks=9, reconstructed=5, reused=4, failed=0,
        long_term_quality=0.75, abs_quality_gap=0.05, orchestration_share=0.1,
    )  # fmt: skip
    report = {"session": "walk", "strategy": "arbitrary", "A": 0.8, "V": 3.0, "out": str(tmp_path)}
    report.update(epochs=epochs, totals=totals, flow_run_id="0badc0de-0000-4000-8000-000000000000")
    plot = convergence_plot(report, tmp_path / "convergence.png")

    @flow(name="summary-check")
    def summarise(with_plot: bool) -> None:
        strategy = "arbitrary" if with_plot else "baseline"
        session_summary({**report, "strategy": strategy}, plot if with_plot else None)

    summarise(True)
    summarise(False)
    md = _artifact(f"{report_key(report)}-summary").data
    found = re.findall(r"!\[convergence plot\]\(data:image/png;base64,([A-Za-z0-9+/=]+)\)", md)
    assert len(found) == 1 and base64.b64decode(found[0]) == plot.read_bytes()
    plain = _artifact(f"{report_key({**report, 'strategy': 'baseline'})}-summary").data
    assert "data:image" not in plain


def test_progress_update_without_an_artifact_is_a_no_op_and_bad_counts_are_refused(harness):
    from edgerecon.flows.artifacts import session_progress_start, session_progress_update
    from prefect import flow

    @flow(name="progress-refusals")
    def check() -> None:
        assert session_progress_update(None, "walk", 3, 10) is None  # offline session: nothing to update
        with pytest.raises(ValueError, match="total=0"):
            session_progress_start("walk", 0)
        art_id = session_progress_start("walk", 4)
        with pytest.raises(ValueError, match="covered=-1 of total=4"):
            session_progress_update(art_id, "walk", -1, 4)
        # a live capture grew past the total known at the start: all covered so far
        assert session_progress_update(art_id, "walk", 5, 4) == 100.0

    assert check(return_state=True).is_completed()


def test_epoch_tables_round_as_people_read_them(harness):
    from edgerecon.flows.artifacts import epoch_artifacts
    from prefect import flow

    row = {
        "epoch": 1,
        "d": 0.019612345678,
        "r": 0.53333333,
        "x": {"server-1": 1},
        "window": 5,
        "selected": 1,
        "skipped": 4,
        "predicted_quality": 0.8500000001,
        "observed_quality": 0.8302365769322859,
        "Q": 0.123456789,
        "Z": 1.23456789,
        "server_times_s": {"server-1": 1.23456},
        "alpha_s": 2.0456,
        "dd_next_s": 0.04999,
        "idle_s": 0.3333,
        "reused": 0,
        "failed": 0,
    }
    tasks = [
        {
            "timestamp": 3,
            "r": 0.53333333,
            "status": "ok",
            "server": "server-1",
            "start": 100.0,
            "end": 101.23456,
            "compute_s": 1.23456,
            "emulated_delay_s": 0.0,
            "points": 22049,
        }
    ]

    @flow(name="tables-check")
    def publish() -> None:
        epoch_artifacts(
            "Round trip", row, tasks, strategy="fixed", run_id="0123abcd-0000-0000-0000-000000000000"
        )

    assert publish(return_state=True).is_completed()
    (table,) = _rows("round-trip-fixed-0123abcd-epoch-1")
    assert table["d"] == 0.0196 and table["r"] == 0.53 and table["observed_quality"] == 0.83
    assert table["predicted_quality"] == 0.85 and table["Q"] == 0.123 and table["alpha_s"] == 2.0
    assert table["server_times_s"] == '{"server-1": 1.2}' and table["dd_next_s"] == 0.0
    (task,) = _rows("round-trip-fixed-0123abcd-epoch-1-tasks")
    assert task["r"] == 0.53 and task["compute_s"] == 1.2 and task["end"] == 1.2 and task["start"] == 0.0


def test_summary_says_what_the_audits_know_of_the_delivered_quality():
    """Issue 21: a session without references says its estimate, its interval and whether that holds A,
    or that it knows nothing (no audit) or no spread (one audit)."""
    from edgerecon.flows.artifacts import audit_markdown

    base = {"audits": 5, "audit_seconds": 12.0, "audit_share_of_time": 0.1}
    held = audit_markdown({**base, "estimated_long_term_quality": 0.86, "interval": [0.83, 0.89]}, 0.85)
    assert "0.860" in held and "[0.830, 0.890]" in held and "holds A" in held and "does not" not in held
    assert "5 audits" in held and "10.0 %" in held
    low = audit_markdown({**base, "estimated_long_term_quality": 0.80, "interval": [0.78, 0.82]}, 0.85)
    assert "does not hold A = 0.85" in low
    one = audit_markdown({**base, "audits": 1, "estimated_long_term_quality": 0.9, "interval": None}, 0.85)
    assert "no interval" in one and "unknown" in one
    none = audit_markdown({**base, "audits": 0, "estimated_long_term_quality": None, "interval": None}, 0.85)
    assert "unknown" in none and "--audit-share" in none


def test_number_formats():
    from edgerecon.flows.artifacts import decimals_for, fmt_d, fmt_profile, fmt_quality, fmt_r, fmt_s, rounded

    assert fmt_quality(0.8302365769322859) == "0.830" and fmt_quality(None) == "n/a"
    assert (fmt_r(0.5333), fmt_d(0.019612), fmt_s(29.6449)) == ("0.53", "0.0196", "29.6")
    assert (
        fmt_profile([1.0, 0.7, 0.35], [0.88612, 0.8770001, None])
        == "r=1.00 F=0.886, r=0.70 F=0.877, r=0.35 F=n/a"
    )
    names = ("total_time_s", "mean_r", "d", "long_term_quality", "abs_quality_gap")
    assert [decimals_for(n) for n in names] == [1, 2, 4, 3, 3]
    assert rounded("fscores", [0.123456, None]) == [0.123, None]
    assert rounded("server_times_s", {"a": 1.26, "b": 3}) == {"a": 1.3, "b": 3}


def test_pycolmap_glog_quiet_in_the_cluster_workers(monkeypatch):
    """A worker process of the embedded cluster starts with pycolmap's glog at WARNING (COLMAP's INFO
    narration off) unless the CLI's -v asked for INFO (GLOG_minloglevel=0 in its environment)."""
    from distributed import Client
    from edgerecon.cluster.dispatch import wait_for_workers
    from edgerecon.cluster.inventory import load_inventory
    from edgerecon.cluster.local import local_cluster, worker_env

    def level() -> tuple[int, str | None]:
        import os

        import pycolmap

        return int(pycolmap.logging.minloglevel), os.environ.get("GLOG_minloglevel")  # noqa: SIM112 (glog's own name)

    monkeypatch.delenv("GLOG_minloglevel", raising=False)
    assert worker_env(1, "server-1")["GLOG_minloglevel"] == "1"
    monkeypatch.setenv("GLOG_minloglevel", "0")  # what `edgerecon -v` sets
    assert worker_env(1, "server-1")["GLOG_minloglevel"] == "0"
    monkeypatch.delenv("GLOG_minloglevel")
    with local_cluster(load_inventory(), only=["dd"]) as cluster, Client(cluster) as client:
        wait_for_workers(client, ["dd"], timeout_s=120)
        assert client.submit(level, pure=False).result(timeout=120) == (1, "1")


def test_apply_glog_level_sets_a_loaded_pycolmap(monkeypatch):
    import pycolmap
    from edgerecon.tasks.recon.sparse import apply_glog_level

    before = pycolmap.logging.minloglevel
    try:
        monkeypatch.setenv("GLOG_minloglevel", "2")
        apply_glog_level()
        assert pycolmap.logging.minloglevel == 2
        monkeypatch.setenv("GLOG_minloglevel", "junk")  # not a level: left as it is
        apply_glog_level()
        assert pycolmap.logging.minloglevel == 2
    finally:
        pycolmap.logging.minloglevel = before


def test_prefect_server_started_by_edgerecon_hides_the_promotional_modal(tmp_path, monkeypatch):
    """The UI reads ``server.ui.show_promotional_content`` from ``/api/admin/settings`` and shows the
    "Join the Community" modal and the upgrade banners only when it is true. The "bring the UI back"
    command, run as printed once the server stopped, serves a UI whose API URL (``/ui-settings``, what
    the page reads first) is the server's own."""
    import contextlib
    import json
    import os
    import signal
    import subprocess
    import time
    import urllib.request

    from edgerecon.flows.prefect_server import PROMOTIONAL_ENV, find_or_start, healthy, server_environment
    from edgerecon.flows.runner import reopen_command

    monkeypatch.delenv(PROMOTIONAL_ENV, raising=False)
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    server = find_or_start(tmp_path / "home", timeout_s=240)  # started here, with this test's lease
    assert server.process is not None
    try:
        with urllib.request.urlopen(f"{server.api_url}/admin/settings", timeout=30) as resp:
            settings = json.load(resp)
        page = server.ui_page("runs/flow-run/1234")  # the V2 UI, which this server serves at /v2
        assert page == f"{server.ui_url}/v2/runs/flow-run/1234", page
        nav = urllib.request.Request(page, headers={"Accept": "text/html"})  # as a browser asks for a page
        with urllib.request.urlopen(nav, timeout=30) as resp:
            assert resp.status == 200 and b"<html" in resp.read().lower()
    finally:
        assert server.stop()  # the last (only) user stops it
    assert settings["server"]["ui"]["show_promotional_content"] is False

    log = tmp_path / "again.log"
    with open(log, "wb") as out:
        again = subprocess.Popen(  # the printed shell command is what is under test
            reopen_command(server), shell=True, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
        )
    try:
        deadline = time.monotonic() + 240
        while not healthy(server.api_url):
            assert again.poll() is None and time.monotonic() < deadline, log.read_text()[-2000:]
            time.sleep(0.5)
        with urllib.request.urlopen(f"{server.ui_url}/ui-settings", timeout=30) as resp:
            ui = json.load(resp)
    finally:  # the shell and the server it started: their own process group
        with contextlib.suppress(ProcessLookupError):
            os.killpg(again.pid, signal.SIGTERM)
        again.wait(timeout=60)
    assert ui["api_url"] == server.api_url  # not the default 127.0.0.1:4200 of a blank UI
    monkeypatch.setenv(PROMOTIONAL_ENV, "true")  # an operator who wants it keeps it
    assert server_environment(tmp_path, 4200)[PROMOTIONAL_ENV] == "true"


def test_end_of_run_says_the_ui_links_go_dead_and_how_to_bring_them_back(tmp_path):
    import subprocess

    from edgerecon.flows.prefect_server import PrefectServer
    from edgerecon.flows.runner import print_summary
    from rich.console import Console

    proc = subprocess.Popen(["true"])  # stands for the server process this command started
    proc.wait()
    server = PrefectServer(api_url="http://127.0.0.1:44491/api", home=tmp_path / "home", process=proc)
    console = Console(record=True, width=400)
    print_summary(console, server, "run-1", tmp_path / "out", None, stopping=True)
    text = console.export_text()
    assert "http://127.0.0.1:44491/runs/flow-run/run-1" in text
    assert "these Prefect UI links go dead when this command ends" in text
    assert "PREFECT_UI_API_URL=http://127.0.0.1:44491/api" in text and "--port 44491" in text
    assert text.rstrip().splitlines()[-1].endswith(f"edgerecon view {tmp_path / 'out'}")  # ends on the viewer


def test_bring_back_command_has_the_settings_the_server_was_started_with(tmp_path, monkeypatch):
    """The printed command, split as a shell would, sets every setting ``start_server`` gave the server
    (home, host, port, the UI's API URL: without it the UI asks 127.0.0.1:4200 and stays blank) and runs
    the same command line."""
    import shlex

    from edgerecon.flows.prefect_server import PrefectServer, server_command, server_environment
    from edgerecon.flows.runner import reopen_command

    monkeypatch.delenv("PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT", raising=False)
    home = tmp_path / "a home"  # a space: the command quotes it
    words = shlex.split(reopen_command(PrefectServer(api_url="http://127.0.0.1:44491/api", home=home)))
    settings = dict(w.split("=", 1) for w in words if "=" in w and not w.startswith("-"))
    argv = [w for w in words if not ("=" in w and not w.startswith("-"))]
    started = server_environment(home, 44491)  # what start_server ran the server with
    assert argv == server_command(44491)
    assert settings == {k: started[k] for k in settings}
    assert settings["PREFECT_HOME"] == str(home) and settings["PREFECT_SERVER_API_PORT"] == "44491"
    assert settings["PREFECT_UI_API_URL"] == "http://127.0.0.1:44491/api"
    assert settings["PREFECT_SERVER_API_HOST"] == "127.0.0.1"
    assert settings["PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT"] == "false"


def _straggler(path: str, seconds: float) -> str:
    import time
    from pathlib import Path

    Path(path + ".started").touch()
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:  # busy, as a reconstruction is
        sum(range(10_000))
    Path(path).write_text("done")
    return path


def test_cluster_close_lets_a_cancelled_straggler_finish_instead_of_killing_its_worker(tmp_path, caplog):
    """The end of a run: the flow cancelled a task that still runs in a worker thread. Closing the
    embedded cluster waits for it (the task writes its file) and no worker is killed mid-task."""
    import time

    from distributed import Client
    from edgerecon.cluster.dispatch import wait_for_workers
    from edgerecon.cluster.inventory import load_inventory
    from edgerecon.cluster.local import local_cluster

    marker = tmp_path / "straggler.txt"
    started = tmp_path / "straggler.txt.started"
    with (
        caplog.at_level("INFO", logger="distributed"),
        caplog.at_level("DEBUG", logger="edgerecon.cluster.local"),
        local_cluster(load_inventory(), only=["dd"]) as cluster,
        Client(cluster) as client,
    ):
        wait_for_workers(client, ["dd"], timeout_s=120)
        fut = client.submit(_straggler, str(marker), 10.0, pure=False)  # > the Nanny's 4 s grace
        deadline = time.monotonic() + 60
        while not started.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert started.exists()
        fut.cancel()  # the flow lets go; the worker thread runs on
        time.sleep(1.5)  # a heartbeat reports it
    assert marker.read_text() == "done"
    assert "still alive" not in caplog.text and "killing" not in caplog.text, caplog.text
    assert "closing the cluster once its workers finish" in caplog.text


def test_comparison_table_fits_80_columns_and_says_whether_each_run_met_a(tmp_path):
    """The demo's last table on a console that is not a terminal (rich's 80 columns): no name cut, a
    "met A" column from each run's long-term quality, and the baseline's epochs below A counted."""
    import io
    import json

    from edgerecon.flows.runner import print_comparison
    from rich.console import Console

    rows = []
    for strat, q, per_epoch in (
        ("arbitrary", 0.846, [0.9, 0.82, 0.85]),
        ("traditional", 0.95, [0.95, 0.95, 0.95]),
        ("baseline", 0.70, [0.7, 0.71, 0.69]),
    ):
        out = tmp_path / strat
        out.mkdir()
        epochs = [{"observed_quality": v} for v in per_epoch]
        (out / "report.json").write_text(json.dumps({"A_observed": 0.85, "epochs": epochs}))
        totals = {"total_time_s": 1234.5, "long_term_quality": q, "mean_r": 0.53}
        rows.append((strat, out, {**totals, "reconstructed": 90, "tasks": 100, "selected": 90}))
    buf = io.StringIO()
    print_comparison(Console(file=buf), rows, 0.85)  # a file: not a terminal, 80 columns
    text = buf.getvalue()
    assert "…" not in text and max(len(line) for line in text.splitlines()) <= 80, text
    lines = {line.split()[0]: line.split() for line in text.splitlines() if line.split()}
    assert lines["arbitrary"][3:5] == ["yes", "1/3"]  # 0.846 is within 0.01 of A
    assert lines["traditional"][3:5] == ["yes", "0/3"]
    assert lines["baseline"][3:5] == ["no", "3/3"]  # below A in every epoch
