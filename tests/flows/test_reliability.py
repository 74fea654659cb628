"""Nothing lost, nothing recomputed, faults survived: the session flow on a real Prefect server and a real
embedded cluster. A rerun reuses every finished task whatever r its controller picks; one run per output
folder (a second is refused, a dead holder's lock is taken over, its flow run marked CRASHED and its
half-built folders removed); a session with a failed task exits 3; a lost DD worker is named at once and
fails the run after the bounded wait; a worker killed over its memory limit is reported as such."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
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
        yield server, address, tmp_path_factory.mktemp("reliability")


def _params(env, out: Path, manifest: Path | None = None, **kw):
    _, address, root = env
    kw.setdefault("profile_quality", False)
    kw.setdefault("profile_servers", False)
    return {
        "session": str(manifest or render_walk(root)),
        "out": str(out),
        "scheduler": address,
        "window_max": 4,
        **kw,
    }


def _run(env, out: Path, manifest: Path | None = None, **kw):
    from edgerecon.flows.session_flow import session_flow

    state = session_flow(**_params(env, out, manifest, **kw), return_state=True)
    assert state.is_completed(), state.message
    return state, json.loads((out / "report.json").read_text())


def test_rerun_recomputes_no_finished_task_whatever_r_the_controller_picks(env):
    """The first run reconstructs at the controller's r < 1; the rerun forces r = 1 on every task
    (traditional): each task the first run finished comes back reused at its own r, none is recomputed,
    and the servers' times the controller fits leave the reused tasks out."""
    out = env[2] / "resume"
    _, first = _run(env, out)
    done = {t["timestamp"]: t["r"] for t in first["tasks"] if t["status"] == "ok"}
    assert done and min(done.values()) < 1.0
    _, again = _run(env, out, strategy="traditional")
    assert {t["r"] for t in again["tasks"] if not t["reused"]} <= {1.0}  # what it computed, at its r
    recomputed = [t["timestamp"] for t in again["tasks"] if t["timestamp"] in done and not t["reused"]]
    assert recomputed == []
    reused = {t["timestamp"]: t["r"] for t in again["tasks"] if t["reused"]}
    assert reused == done  # every finished task, at the r it was finished at
    assert again["resumed_from"]["finished_tasks"] == len(done)
    for e in again["epochs"]:
        fresh = {t["server"] for t in again["tasks"] if t["epoch"] == e["epoch"] and not t["reused"]}
        assert set(e["server_times_s"]) <= fresh, e["epoch"]  # a reused task never counts as 0 s


def test_second_run_on_the_same_output_is_refused_naming_the_holder(env):
    from edgerecon.flows import lock
    from edgerecon.flows.runner import EXIT_LOCKED, Outcome, exit_code, run_direct
    from rich.console import Console

    out = env[2] / "locked"
    with lock.acquire(out, session="walk", flow_run_id="held-by-test"):
        assert lock.holder(out)["pid"] == os.getpid()
        outcome = run_direct(_params(env, out), Console(file=open(os.devnull, "w")))  # noqa: SIM115
        assert isinstance(outcome.error, lock.OutputLocked), outcome
        assert str(os.getpid()) in str(outcome.error) and "held-by-test" in str(outcome.error)
        assert exit_code(outcome) == EXIT_LOCKED
    assert lock.holder(out) is None
    assert exit_code(Outcome("x", {"failed": 0})) == 0


KILLED_RUN = textwrap.dedent("""
    import os, signal, sys
    from pathlib import Path
    from prefect import flow
    from edgerecon.flows.lock import open_output

    @flow(name="session", persist_result=False)
    def killed(out: str) -> None:
        open_output(out, "walk")
        tmp = Path(out, "tasks", "000003", ".r0.50.tmp-abc123")
        tmp.mkdir(parents=True)
        (tmp / "cloud.ply").write_bytes(b"half")
        from prefect.runtime import flow_run
        print(flow_run.id, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)

    killed(sys.argv[1])
""")


def test_killed_run_is_marked_crashed_and_its_lock_and_temp_folders_taken_over(env):
    """A run SIGKILLed while it holds the output (its flow run RUNNING in Prefect, a half-built task
    folder on disk): the next run takes the lock over, marks the killed run CRASHED and removes the
    folder, then completes."""
    from uuid import UUID

    from prefect.client.orchestration import get_client
    from prefect.client.schemas.objects import StateType

    server, _, root = env
    out = root / "killed"
    res = subprocess.run(
        [sys.executable, "-c", KILLED_RUN, str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PREFECT_API_URL": server.api_url},
    )
    assert res.returncode == -9, res.stdout[-2000:] + res.stderr[-2000:]
    killed_id = res.stdout.strip().splitlines()[-1]
    with get_client(sync_client=True) as client:
        assert client.read_flow_run(UUID(killed_id)).state.type == StateType.RUNNING
    tmp = out / "tasks" / "000003" / ".r0.50.tmp-abc123"
    assert tmp.is_dir()
    _, report = _run(env, out, max_epochs=1)
    resumed = report["resumed_from"]
    assert resumed["lock_taken_over"]["flow_run_id"] == killed_id
    assert resumed["crashed_runs_marked"] == [killed_id] and resumed["stale_temp_removed"] == 1
    assert not tmp.exists()
    with get_client(sync_client=True) as client:
        state = client.read_flow_run(UUID(killed_id)).state
    assert state.type == StateType.CRASHED and "is gone" in state.message


def _with_black_frame(src: Path, dst: Path, timestamp: int) -> Path:
    """A copy of the rendered session ``src`` whose camera-0 frame of ``timestamp`` is black."""
    import cv2
    import numpy as np

    shutil.copytree(src.parent, dst)
    frame = sorted((dst / "frames" / "cam0").iterdir())[timestamp]
    img = cv2.imread(str(frame))
    cv2.imwrite(str(frame), np.zeros_like(img))
    return dst / "session.toml"


def test_session_with_a_failed_task_completes_with_exit_code_3(env):
    from edgerecon.flows.runner import EXIT_TASKS_FAILED, exit_code, run_direct
    from rich.console import Console

    root = env[2]
    manifest = _with_black_frame(render_walk(root), root / "walk-black", 2)
    out = root / "black"
    with open(os.devnull, "w") as sink:
        outcome = run_direct(
            _params(env, out, manifest, strategy="traditional", max_epochs=1), Console(file=sink)
        )
    assert outcome.totals is not None and outcome.totals["failed"] == 1, outcome
    assert exit_code(outcome) == EXIT_TASKS_FAILED
    report = json.loads((out / "report.json").read_text())
    failed = [t for t in report["tasks"] if t["status"] != "ok"]
    assert [t["timestamp"] for t in failed] == [2] and failed[0]["reason"] == "black frame"


@pytest.fixture
def own_cluster(env):
    """An embedded cluster of this test alone (its DD worker is taken away)."""
    from distributed import Client
    from edgerecon.cluster.dispatch import wait_for_workers
    from edgerecon.cluster.inventory import load_inventory
    from edgerecon.cluster.local import local_cluster

    inv = load_inventory()
    with local_cluster(inv, prefect_api_url=env[0].api_url) as cluster, Client(cluster) as client:
        wait_for_workers(client, [*inv.server_names, "dd"], timeout_s=120)
        yield cluster, client


def test_lost_dd_worker_is_named_at_once_and_fails_the_run_after_the_bounded_wait(env, own_cluster):
    """The DD worker retired for good after the first window: the run logs which worker it lost and how
    long it waits, and fails with ``DDWorkerLost`` after that wait, not after the 600 s task timeout."""
    from edgerecon.cluster import dispatch
    from edgerecon.flows.session_flow import session_flow
    from edgerecon.flows.state import PROGRESS_HOOKS
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import LogFilter, LogFilterFlowRunId

    cluster, client = own_cluster
    dd = list(dispatch.dd_workers(client))

    def hook(event, info):
        if event == "epoch" and info["epoch"] == 1:
            client.retire_workers(dd, close_workers=True, remove=True)
            assert dispatch.dd_workers(client) == {}

    PROGRESS_HOOKS.append(hook)
    try:
        params = _params(
            env,
            env[2] / "dd-lost",
            scheduler=cluster.scheduler_address,
            dd_replacement_wait_s=2.0,
            task_timeout_s=600.0,
        )
        state = session_flow(**params, return_state=True)
    finally:
        PROGRESS_HOOKS.remove(hook)
    assert state.is_failed()
    with pytest.raises(dispatch.DDWorkerLost, match="the DD worker dd was lost") as exc:
        state.result()
    assert exc.value.waited_s < 60  # bounded by dd_replacement_wait_s (plus a poll), not the task timeout
    with get_client(sync_client=True) as pc:
        from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterParentFlowRunId

        sid = state.state_details.flow_run_id
        runs = [
            sid,
            *(
                r.id
                for r in pc.read_flow_runs(
                    flow_run_filter=FlowRunFilter(parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=[sid]))
                )
            ),
        ]
        logs = pc.read_logs(log_filter=LogFilter(flow_run_id=LogFilterFlowRunId(any_=runs)))
    assert any("DD worker dd lost" in log.message and "waiting up to 2 s" in log.message for log in logs)


def _allocate(mb: int) -> int:
    import time

    block = bytearray(mb * 1024 * 1024)
    for i in range(0, len(block), 4096):
        block[i] = 1
    time.sleep(30)
    return len(block)


def test_worker_killed_over_its_memory_limit_is_reported_as_memory():
    """A task needing more than its worker's limit: distributed's nanny terminates the worker, the task
    ends as KilledWorker, and ``worker_deaths`` names memory and the inventory setting to raise."""
    import time

    import dask
    from distributed import Client, KilledWorker, LocalCluster
    from edgerecon.cluster import dispatch

    t0 = time.time()
    with (
        dask.config.set(
            {
                "distributed.scheduler.allowed-failures": 0,
                "distributed.worker.memory.monitor-interval": "50ms",
            }
        ),
        LocalCluster(
            n_workers=1,
            threads_per_worker=1,
            processes=True,
            memory_limit="300MiB",
            host="127.0.0.1",
            dashboard_address=None,
        ) as cluster,
        Client(cluster) as client,
    ):
        names = dispatch.worker_names(client)
        fut = client.submit(_allocate, 600, key="recon-7-server-1-0-1", pure=False)
        with pytest.raises(KilledWorker):
            fut.result(timeout=120)
        client.wait_for_workers(1, timeout=120)  # the nanny's restart, whose limit the advice quotes
        deaths = dispatch.worker_deaths(client, t0, names)
    mem = [d for d in deaths if d["cause"] == "memory"]
    assert mem, deaths
    assert "raise `memory`" in mem[0]["memory"]["advice"] and mem[0]["memory"]["limit_bytes"] > 0
    assert dispatch.memory_cause(deaths, "recon-7-") == mem[0]["memory"]["advice"]


# ------------------------------------------------------------------ clean exits (issue 23, item 5)


def _cli(*args: str):
    from edgerecon.flows.cli import app
    from typer.testing import CliRunner

    return CliRunner().invoke(app, list(args))


def _one_error_line(res) -> str:
    """The output of a refused command: exit code 2, one ``error:`` line, no traceback."""
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error: ")]
    assert res.exit_code == 2 and len(errors) == 1, res.output
    assert "Traceback" not in res.output and isinstance(res.exception, SystemExit | None), res.exception
    return errors[0]


@pytest.mark.parametrize("command", ["run", "view", "export"])
def test_a_missing_session_or_output_is_one_error_line_before_anything_starts(tmp_path, command):
    """``run``, ``view`` and ``export`` of a path that does not exist: one ``error:`` line and exit 2,
    before a Prefect server, a flow or a viewer starts, and nothing created there."""
    missing = tmp_path / "nonexistent"
    extra = ["--format", "ply"] if command == "export" else []
    res = _cli(command, str(missing), *extra)
    line = _one_error_line(res)
    assert str(missing) in line
    assert "Prefect server" not in res.output and "viewer" not in res.output.replace(line, "")
    assert not missing.exists()


def test_an_inventory_memory_no_worker_starts_in_is_one_error_line_before_anything_starts(tmp_path):
    """``run --inventory`` whose server may use 300 MiB (a worker needs more before its first task): one
    ``error:`` line naming the setting, exit 2, no Prefect server started."""
    from edgerecon.cluster import inventory as inventory_module

    default = Path(inventory_module.__file__).with_name("default_inventory.toml")
    inv = tmp_path / "inventory.toml"
    inv.write_text(
        default.read_text()
        .replace('"default_profiles.toml"', f'"{default.with_name("default_profiles.toml")}"')
        .replace('memory = "2GiB"', 'memory = "300MiB"')
    )
    res = _cli("run", str(render_walk(tmp_path, timestamps=2)), "--inventory", str(inv), "--no-viewer")
    line = _one_error_line(res)
    assert "memory = '300MiB' is below the 384 MiB a worker needs" in " ".join(res.output.split())
    assert line and "Prefect server" not in res.output


def test_an_output_folder_that_cannot_be_written_is_one_error_line_before_anything_starts(tmp_path):
    """``run --out`` where nothing can be written (under a file; a read-only folder for a user other
    than root): one ``error:`` line naming the folder, exit 2, no Prefect server started."""
    manifest = render_walk(tmp_path, timestamps=2)
    (tmp_path / "file").write_text("")
    outs = [tmp_path / "file" / "out"]
    if os.geteuid() != 0:  # root writes into a read-only folder anyway
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o555)
        outs.append(ro / "out")
    for out in outs:
        res = _cli("run", str(manifest), "--out", str(out), "--no-viewer")
        line = _one_error_line(res)
        assert f"output folder {out}" in line and "cannot be written" in line
        assert "Prefect server" not in res.output


# ------------------------------------------------------------------ a cancel is an ordinary end (item 6)


def test_run_cancelled_in_prefect_writes_its_report_releases_the_lock_and_resumes(env):
    """The flow run set Cancelling during its first epoch (what `prefect flow-run cancel` does): the run
    stops before the next epoch and ends Cancelled, report.json says ``ended: cancelled`` with the first
    epoch's tasks, the lock is free, and a rerun on the same output reuses every one of them."""
    from edgerecon.flows import lock
    from edgerecon.flows.session_flow import session_flow
    from edgerecon.flows.state import PROGRESS_HOOKS
    from prefect.client.orchestration import get_client
    from prefect.runtime import flow_run
    from prefect.states import Cancelling

    out = env[2] / "cancelled"
    cancelled: list[str] = []

    def hook(event, info):
        if event == "session":  # in the session's own flow run
            cancelled.append(flow_run.id)
        elif event == "epoch" and info["epoch"] == 1:
            with get_client(sync_client=True) as client:
                client.set_flow_run_state(cancelled[0], Cancelling(message="cancelled by the test"))

    PROGRESS_HOOKS.append(hook)
    try:
        state = session_flow(**_params(env, out, strategy="traditional"), return_state=True)
    finally:
        PROGRESS_HOOKS.remove(hook)
    assert state.is_cancelled(), state
    report = json.loads((out / "report.json").read_text())
    assert report["complete"] is False and report["ended"] == "cancelled", report.get("ended")
    assert report["cancelled_by"] == "prefect" and [e["epoch"] for e in report["epochs"]] == [1]
    done = {t["timestamp"] for t in report["tasks"] if t["status"] == "ok"}
    assert done
    assert lock.holder(out) is None
    _, again = _run(env, out, strategy="traditional")
    assert again["ended"] == "completed"
    assert {t["timestamp"] for t in again["tasks"] if t["reused"]} == done


def _wait_for_epoch(out: Path, proc: subprocess.Popen, timeout_s: float = 240) -> None:
    """Until OUT's partial report holds a finished epoch (``proc`` still running)."""
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        try:
            if json.loads((out / "report.json").read_text())["epochs"]:
                return
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.2)
    raise AssertionError(f"no epoch finished in {timeout_s} s")


def test_interrupted_run_is_one_error_line_exit_130_its_report_written_and_its_server_stopped(env, tmp_path):
    """SIGINT (Ctrl-C) to `edgerecon run` after its first epoch: exit 130, one ``error: interrupted``
    line, no traceback, report.json ``ended: cancelled`` by ``interrupt``, the lock free, no convergence
    plot announced, and the Prefect server the command started is stopped."""
    import signal

    from edgerecon.flows import lock
    from edgerecon.flows.prefect_server import STATE_FILE, healthy

    _, address, root = env
    out, home = tmp_path / "out", tmp_path / "prefect-home"
    environ = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    cmd = [str(Path(sys.executable).parent / "edgerecon"), "run", str(render_walk(root)), "--out", str(out)]
    cmd += ["--scheduler", address, "--strategy", "traditional", "--window-max", "4", "--no-profile"]
    proc = subprocess.Popen(
        [*cmd, "--no-viewer", "--direct"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**environ, "PREFECT_HOME": str(home), "COLUMNS": "200"},
        start_new_session=True,
    )
    try:
        _wait_for_epoch(out, proc)
        api_url = json.loads((home / STATE_FILE).read_text())["api_url"]
        os.kill(proc.pid, signal.SIGINT)
        output, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    errors = [ln for ln in output.splitlines() if ln.startswith("error: ")]
    assert proc.returncode == 130 and len(errors) == 1, output
    assert errors[0].startswith("error: interrupted: the session stopped after") and "Traceback" not in output
    assert "convergence.png" not in output
    report = json.loads((out / "report.json").read_text())
    assert report["ended"] == "cancelled" and report["cancelled_by"] == "interrupt"
    assert report["epochs"] and lock.holder(out) is None
    assert not healthy(api_url, timeout_s=1.0)


def test_two_runs_started_at_the_same_instant_on_one_output_one_is_refused_with_exit_4(env):
    """Two `edgerecon run` on one --out started together: one runs, the other ends at once with exit 4
    and one ``error:`` line naming the holder, never a failed Prefect flow run with a traceback."""
    server, address, root = env
    out, manifest = root / "twins", render_walk(root)
    cmd = [str(Path(sys.executable).parent / "edgerecon"), "run", str(manifest), "--out", str(out)]
    cmd += ["--scheduler", address, "--strategy", "traditional", "--window-max", "6", "--no-profile"]
    environ = {**os.environ, "PREFECT_API_URL": server.api_url, "COLUMNS": "200"}
    procs = [
        subprocess.Popen(
            [*cmd, "--no-viewer", "--direct"],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=environ,
        )
        for _ in range(2)
    ]
    outputs = [p.communicate(timeout=300)[0] for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 4], outputs
    refused = outputs[[p.returncode for p in procs].index(4)]
    errors = [ln for ln in refused.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and "is in use by another run" in errors[0], refused
    assert "Traceback" not in refused and "Prefect server" not in refused


def _tmpfs(path: Path, size: str) -> bool:
    """Mount a tmpfs of ``size`` on ``path`` (root only); False where it cannot be mounted."""
    path.mkdir()
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
    )
    return res.returncode == 0


def test_report_on_a_full_disk_is_an_output_folder_error_and_the_old_report_stays(tmp_path):
    """``write_report`` on a full filesystem (a 64 KiB tmpfs): an ``OutputFolderError`` that names the
    folder and the disk's reason, the report written before it left whole, no temporary file left."""
    from edgerecon.flows.report import write_report
    from edgerecon.tasks.errors import OutputFolderError

    out = tmp_path / "full"
    if not _tmpfs(out, "64k"):
        pytest.skip("no tmpfs can be mounted here (needs root)")
    try:
        write_report(out, {"epochs": [1]})
        with pytest.raises(OutputFolderError, match=r"report\.json cannot be written") as exc:
            write_report(out, {"epochs": ["x" * 1000] * 100})
        assert str(out) in str(exc.value) and "No space left on device" in str(exc.value)
        assert json.loads((out / "report.json").read_text()) == {"epochs": [1]}
        assert sorted(p.name for p in out.iterdir()) == ["report.json"]
    finally:
        subprocess.run(["umount", str(out)], check=True)


def test_run_whose_output_fills_up_ends_with_one_error_line_and_exit_2(env, tmp_path):
    """`edgerecon run --out` on a filesystem that fills up during the run (a 256 KiB tmpfs): one
    ``error:`` line naming the folder and the disk's reason, exit 2, no traceback, the lock released."""
    from edgerecon.flows import lock

    out = tmp_path / "small"
    if not _tmpfs(out, "256k"):
        pytest.skip("no tmpfs can be mounted here (needs root)")
    try:
        manifest = render_walk(env[2])
        res = _cli(
            "run",
            str(manifest),
            "--out",
            str(out / "run"),
            "--scheduler",
            env[1],
            "--no-profile",
            "--no-viewer",
            "--direct",
            "--strategy",
            "traditional",
            "--window-max",
            "4",
        )
        errors = [ln for ln in res.output.splitlines() if ln.startswith("error: ")]
        assert res.exit_code == 2 and len(errors) == 1, res.output
        text = " ".join(res.output.split())  # the test console wraps at 80 columns
        assert f"error: output folder {out / 'run'}: report.json cannot be written (No space left" in text
        assert "Traceback" not in res.output and lock.holder(out / "run") is None
    finally:
        subprocess.run(["umount", str(out)], check=True)


def test_a_task_whose_output_disk_is_full_is_a_failed_record_not_a_worker_traceback(tmp_path):
    """The worker-side reconstruction (``cluster.work.reconstruct``, what Dask runs) writing into a full
    filesystem (an 8 KiB tmpfs): a failed record naming the folder and the disk's reason, not an OSError
    (the worker logged each raised one as "Compute Failed" with its traceback on `edgerecon run`'s
    console: 16 in the reliability benchmark's full-disk case)."""
    from edgerecon.cluster import work

    out = tmp_path / "tiny"
    if not _tmpfs(out, "8k"):
        pytest.skip("no tmpfs can be mounted here (needs root)")
    try:
        manifest = render_walk(tmp_path / "src", timestamps=2)
        rec = work.reconstruct(str(manifest), 0, 0.5, str(out / "run"), preset="fast")
        assert rec["status"] == "failed" and rec["cloud"] is None, rec
        assert rec["reason"] == f"output folder {out / 'run'} cannot be written (No space left on device)"
    finally:
        subprocess.run(["umount", str(out)], check=True)
    rec = work.reconstruct(str(manifest), 0, 0.5, str(tmp_path / "room"), preset="fast")
    assert rec["status"] == "ok", rec  # the same task where there is room


# ------------------------------------------------------------------ memory refused before dispatch (item 4)


def test_task_memory_estimate_grows_with_the_frames_at_r(env):
    """The estimate is the worker's baseline plus the frames' bytes at r times the measured factor: a
    quarter of the frames' bytes at r = 0.5, named in its description; r outside (0, 1] is an error."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.recon.memory import BASELINE_BYTES, WORKING_SET_FACTOR, estimate_task_memory

    sess = CaptureSession.open(render_walk(env[2]))
    full, half = estimate_task_memory(sess, 1.0), estimate_task_memory(sess, 0.5)
    assert full.frames_bytes == 3 * 320 * 180 * 3 and half.frames_bytes == full.frames_bytes // 4
    assert full.bytes == int(BASELINE_BYTES + WORKING_SET_FACTOR * full.frames_bytes) > half.bytes
    assert "3 cameras of 320x180 frames at r = 1.00" in full.describe()
    with pytest.raises(ValueError, match="resizing ratio"):
        estimate_task_memory(sess, 0.0)


def test_task_that_cannot_fit_its_servers_memory_is_refused_before_dispatch_and_the_others_run(env, tmp_path):
    """An inventory whose server-1 may use 400 MiB (below a task's estimate): server-1's tasks are
    refused before dispatch with the estimate, the limit and the setting to raise; server-2's run and
    the session completes."""
    import tomllib

    from edgerecon.cluster import inventory as inventory_module

    default = Path(inventory_module.__file__).with_name("default_inventory.toml")
    text = default.read_text().replace(
        '"default_profiles.toml"', f'"{default.with_name("default_profiles.toml")}"'
    )
    text = text.replace(
        'name = "server-1"\naddress = "local"\nthreads = 2\nmemory = "2GiB"',
        'name = "server-1"\naddress = "local"\nthreads = 2\nmemory = "400MiB"',
    )
    assert tomllib.loads(text)["servers"][0]["memory"] == "400MiB"
    inv = tmp_path / "inventory.toml"
    inv.write_text(text)
    _, report = _run(env, env[2] / "memory", strategy="traditional", inventory=str(inv), max_epochs=1)
    refused = [t for t in report["tasks"] if t["status"] != "ok"]
    ran = [t for t in report["tasks"] if t["status"] == "ok"]
    assert refused and ran and {t["server"] for t in refused} == {"server-1"}
    assert {t["server"] for t in ran} == {"server-2"}
    why = refused[0]["reason"]
    assert (
        why.startswith("refused before dispatch: the task needs about 0.") and "3 cameras of 320x180" in why
    )
    assert (
        "server-1's worker may use 0.39 GiB" in why
        and "raise `memory` of [[servers]] entry 'server-1'" in why
    )


def _hog(fraction: float, seconds: float) -> int:
    """Hold memory up to ``fraction`` of this worker's limit for ``seconds`` (it then pauses)."""
    import time

    import psutil
    from distributed import get_worker

    need = int(get_worker().memory_manager.memory_limit * fraction) - psutil.Process().memory_info().rss
    block = bytearray(max(0, need))
    for i in range(0, len(block), 4096):
        block[i] = 1
    time.sleep(seconds)
    return len(block)


def _ts(ts: int) -> int:
    return ts


def test_tasks_waiting_on_a_worker_paused_for_memory_go_to_the_other_server():
    """server-1's worker paused for memory by its first task (87 % of its limit): after the grace its
    waiting tasks are re-planned onto server-2 and run there, the pause is reported with the numbers and
    the setting to raise, and the task that caused it still ends on server-1."""
    import dask
    from distributed import Client, Nanny, Scheduler, SpecCluster
    from edgerecon.cluster import dispatch, tags
    from edgerecon.cluster.plan import placements

    def worker(name: str, limit: str) -> dict:
        opts = {"name": name, "nthreads": 1, "memory_limit": limit, "host": "127.0.0.1"}
        return {"cls": Nanny, "options": {**opts, "resources": {tags.server_tag(name): 10}}}

    workers = {"server-1": worker("server-1", "400MiB"), "server-2": worker("server-2", "2GiB")}
    scheduler = {"cls": Scheduler, "options": {"host": "127.0.0.1", "dashboard_address": None}}
    with (
        dask.config.set({"distributed.worker.memory.monitor-interval": "50ms"}),
        SpecCluster(workers=workers, scheduler=scheduler) as cluster,
        Client(cluster) as client,
    ):
        client.wait_for_workers(2, timeout=60)

        def call(ts: int):
            return (_hog, (0.87, 6.0), {}) if ts == 0 else (_ts, (ts,), {})

        res = dispatch.run_placements(
            client,
            call,
            placements({"server-1": 3}, [0, 1, 2]),
            lambda live, orphans: {s: len(orphans) for s in live},
            poll_s=0.2,
            pause_grace_s=0.5,
            timeout_s=60,
        )
    assert {ts: out["worker"] for ts, out in res.results.items()} == {
        0: "server-1",
        1: "server-2",
        2: "server-2",
    }
    (paused,) = res.paused
    assert paused["worker"] == "server-1" and paused["timestamps"] == [1, 2]
    assert (
        "paused for memory" in paused["advice"]
        and "raise `memory` of [[servers]] entry 'server-1'" in paused["advice"]
    )


TERMINATED_RUN = textwrap.dedent("""
    import json, sys
    from edgerecon.flows.session_flow import session_flow

    session_flow(**json.loads(sys.argv[1]))
""")


def test_run_terminated_by_its_serving_process_writes_a_cancelled_report_and_releases_the_lock(env):
    """SIGTERM to the flow's process (how `edgerecon serve` cancels a run: Prefect's TerminationSignal)
    after its first epoch: report.json says ``ended: cancelled`` by ``signal`` with that epoch's tasks,
    and the lock is free for the rerun."""
    import signal

    from edgerecon.flows import lock

    server, _, root = env
    out = root / "terminated"
    params = _params(env, out, strategy="traditional")
    proc = subprocess.Popen(
        [sys.executable, "-c", TERMINATED_RUN, json.dumps(params)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PREFECT_API_URL": server.api_url},
    )
    try:
        _wait_for_epoch(out, proc)
        os.kill(proc.pid, signal.SIGTERM)
        output, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    report = json.loads((out / "report.json").read_text())
    assert report["ended"] == "cancelled" and report["cancelled_by"] == "signal", output[-3000:]
    assert report["epochs"] and any(t["status"] == "ok" for t in report["tasks"])
    assert lock.holder(out) is None
