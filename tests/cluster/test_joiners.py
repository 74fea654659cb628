"""A server that joins a running session gets no work before its profile is measured on it (issue 25,
cluster/joiners.py): a real embedded cluster without server-2 profiles and runs an epoch; server-2's
worker then starts (`edgerecon cluster worker`, its own process) and is profiled while the epochs go on;
a replacement of it after a SIGKILL reads its profile from the cache. Then the session flow itself
(real Prefect): server-2 replaced after epoch 1 on fewer cores is measured before it gets work, and the
report's profile record lists it. Orders are read from what was recorded, never from durations."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from edgerecon.cluster import dispatch, joiners, work
from edgerecon.cluster import server_profiles as sp
from edgerecon.cluster.inventory import load_inventory
from edgerecon.cluster.plan import placements

RATIOS = (0.35, 0.6, 1.0)  # 160x90 at r = 0.25 is too small to reconstruct
INVENTORY = Path(__file__).resolve().parents[2] / "cluster" / "default_inventory.toml"
CLI = [sys.executable, "-c", "from edgerecon.flows.cli import main; main()"]


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    from edgerecon.tasks.render.session import render_session

    root = tmp_path_factory.mktemp("joiners")
    return render_session("walk", root / "s", cameras=3, timestamps=8, width=160, height=90)


def _address(client, name: str) -> str | None:
    found = [a for a, w in client.scheduler_info(n_workers=-1)["workers"].items() if w["name"] == name]
    return found[0] if found else None


def _wait(what: str, ok, timeout_s: float = 180.0, every_s: float = 0.2):
    deadline = time.monotonic() + timeout_s
    while not (got := ok()):
        assert time.monotonic() < deadline, f"{what} after {timeout_s:.0f} s"
        time.sleep(every_s)
    return got


def _stop(worker: subprocess.Popen) -> None:
    """Stop an `edgerecon cluster worker` as Ctrl-C would (SIGINT), killing it after 30 s."""
    worker.send_signal(signal.SIGINT)
    try:
        worker.wait(timeout=30)
    except subprocess.TimeoutExpired:
        worker.kill()
        worker.wait(timeout=10)


def test_a_server_that_joins_after_epoch_1_is_profiled_before_it_gets_work(session, tmp_path):
    from distributed import Client
    from edgerecon.cluster.local import local_cluster

    inv = load_inventory()  # server-1, server-2 (slowdown 1.6), dd
    out, cache = tmp_path / "out", tmp_path / "cache"

    def profile(only):
        return sp.ensure_server_profiles(
            client, inv, str(session), str(out), preset="fast", backend="auto",
            cache_dir=cache, ratios=RATIOS, repeats=1, only=only,
        )  # fmt: skip

    events: list[tuple] = []  # what happened, in order: ("profiled", name, model) / ("epoch", x)

    def on_profiled(spec) -> bool:
        events.append(("profiled", spec.name, spec.model))
        return True

    def epoch(timestamps: list[int]) -> dict[str, list[int]]:
        """One epoch as the flow runs it: P4's servers are the live ones `live_server_names` admits."""
        live = dispatch.live_server_names(client)
        x = {n: 1 for n in live}
        events.append(("epoch", dict(x)))

        def call(ts: int) -> tuple:
            return work.reconstruct, (str(session), ts, 0.35, str(out / "run"), "auto", "fast"), {}

        res = dispatch.run_placements(client, call, placements(x, timestamps[: len(x)]), lambda *a: {})
        ran: dict[str, list[int]] = {}
        for ts, r in res.results.items():
            assert r["value"]["status"] == "ok", r["value"].get("reason")
            ran.setdefault(r["server"], []).append(ts)
        return ran

    worker = None
    with contextlib.ExitStack() as stack:
        cluster = stack.enter_context(local_cluster(inv, only=["server-1", "dd"]))
        client = stack.enter_context(Client(cluster))
        try:
            dispatch.wait_for_workers(client, ["server-1", "dd"], timeout_s=120)
            _, record = profile(None)  # the session's profiling: server-2 has no worker yet
            assert record["measured"] == ["server-1"]
            assert record["servers"]["server-2"]["error"].startswith(sp.NO_WORKER)
            joiners.watch(client, record, profile, on_profiled)
            assert epoch([0, 1]) == {"server-1": [0]}  # epoch 1

            scheduler = cluster.scheduler_address
            log = stack.enter_context((tmp_path / "worker.log").open("w"))
            worker = subprocess.Popen(
                [*CLI, "cluster", "worker", "--server", "server-2", "--scheduler", scheduler,
                 "--inventory", str(INVENTORY)],
                stdout=log, stderr=subprocess.STDOUT,
            )  # fmt: skip

            def joined() -> str | None:
                assert worker.poll() is None, (tmp_path / "worker.log").read_text()[-2000:]
                return _address(client, "server-2")

            first = _wait("server-2 did not join", joined)
            # The epoch right after it joined plans without it (its profiling has just begun) ...
            assert epoch([2, 3]) == {"server-1": [2]}
            # ... and the epochs go on until it is admitted: its first task comes after its profile.
            ran: dict[str, list[int]] = {}
            deadline, i = time.monotonic() + 300, 0
            while "server-2" not in ran and time.monotonic() < deadline:
                ran, i = epoch([4 + 2 * (i % 2), 5 + 2 * (i % 2)]), i + 1
            assert "server-2" in ran, events[-3:]
            kinds = [(e[0], e[1] if e[0] == "profiled" else sorted(e[1])) for e in events]
            got_work = next(i for i, k in enumerate(kinds) if k[0] == "epoch" and "server-2" in k[1])
            assert ("profiled", "server-2") in kinds[:got_work]
            assert all("server-2" not in k[1] for k in kinds[: kinds.index(("profiled", "server-2"))])
            # What it was planned with is what was measured on its worker (not the inventory's guess).
            model = next(e[2] for e in events if e[0] == "profiled")
            entry = record["servers"]["server-2"]
            assert entry["error"] is None and entry["cached"] is False
            assert model.h == tuple(entry["h"]) and model.g == tuple(entry["g"])
            assert model.h != inv.server("server-2").profile.h
            assert [(e["server"], e["cached"], e["error"]) for e in record["late"]] == [
                ("server-2", False, None)
            ]
            assert record["late"][0]["workers"] == [first]

            # A replacement (the Nanny restarts a killed worker): profiled again, from the cache this time.
            (pid,) = client.run(os.getpid, workers=[first]).values()
            os.kill(pid, signal.SIGKILL)
            _wait("server-2 did not come back", lambda: _address(client, "server-2") not in (None, first))
            second = _address(client, "server-2")
            _wait(
                "the replacement was not admitted",
                lambda: "server-2" in dispatch.live_server_names(client),
            )
            late = record["late"][-1]
            assert late["workers"] == [second] and late["cached"] is True and late["error"] is None
            assert sum(1 for e in events if e[0] == "profiled") == 2
            assert client.run(sp.runs_here, workers=[second]) == {second: 0}  # nothing ran: the cache
        finally:
            joiners.stop(client)
            if worker is not None:
                _stop(worker)


def test_the_controller_of_a_running_session_takes_the_joiners_profile():
    from edgerecon.flows import state
    from edgerecon.flows.control import make_controller
    from edgerecon.flows.session_flow import use_server_profile
    from edgerecon.models.curves import ServerModel

    inv = load_inventory()
    client = object()  # the session's client: only its identity is compared
    measured = ServerModel("server-2", (0.1, 0.2, 0.3), (0.0, 1.0, 0.0), 1, 3, 0.6)
    assert use_server_profile(client, measured) is False  # no session runs on it yet
    for strategy in ("arbitrary", "baseline"):  # a Controller, a FixedSchedule
        ctl = make_controller(inv, A=0.8, V=1.0, strategy=strategy, window_max=8, total_tasks=8)
        st = state.RunState(
            key=f"joiner-{strategy}", name="walk", session_path="", out_dir="", strategy=strategy,
            client=client, controller=ctl, inventory=inv, session=None, timestamps=[], tau=None,
            preset=None, backend="cpu", task_timeout_s=10.0,
        )  # fmt: skip
        state.RUNS[st.key] = st
        try:
            assert use_server_profile(client, measured) is True
            servers = ctl.servers if isinstance(ctl.servers, list) else list(ctl.servers.values())
            assert [s.h for s in servers if s.name == "server-2"] == [measured.h]
            assert [s.h for s in servers if s.name == "server-1"] == [inv.server("server-1").profile.h]
        finally:
            del state.RUNS[st.key]


def test_with_no_other_server_the_admission_waits_for_the_joiners_profile_rather_than_answer_none(
    session, tmp_path
):
    """The session's only server is a joiner (its worker came after the profiling): asked for the live
    servers, the admission does not answer none (P4 would have nothing to assign to); it waits until the
    joiner is profiled and answers it, its model handed over first."""
    from distributed import Client
    from edgerecon.cluster.local import local_cluster

    inv = load_inventory()
    taken: list[str] = []
    with contextlib.ExitStack() as stack:
        cluster = stack.enter_context(local_cluster(inv, only=["dd"]))
        client = stack.enter_context(Client(cluster))

        def profile(only):
            return sp.ensure_server_profiles(
                client, inv, str(session), str(tmp_path / "out"), preset="fast", backend="auto",
                cache_dir=tmp_path / "cache", ratios=RATIOS, repeats=1, only=only,
            )  # fmt: skip

        dispatch.wait_for_workers(client, ["dd"], timeout_s=120)
        _, record = profile(None)
        assert record["failed"] == ["server-1", "server-2"]  # no worker for either yet

        def take(spec) -> bool:
            taken.append(spec.name)
            return True

        joiners.watch(client, record, profile, take)
        assert dispatch.live_server_names(client) == []  # nobody live, nothing to wait for
        log = stack.enter_context((tmp_path / "worker.log").open("w"))
        worker = subprocess.Popen(
            [*CLI, "cluster", "worker", "--server", "server-2", "--scheduler", cluster.scheduler_address,
             "--inventory", str(INVENTORY)],
            stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        try:
            _wait("server-2 did not join", lambda: _address(client, "server-2"))
            assert dispatch.live_server_names(client) == ["server-2"]  # one call: it waited
            assert taken == ["server-2"] and record["late"][0]["error"] is None
        finally:
            joiners.stop(client)
            _stop(worker)


@pytest.mark.slow
def test_a_sessions_lost_server_replaced_on_another_machine_gets_work_only_once_profiled(
    tmp_path, monkeypatch
):
    """The session flow itself (real Prefect, server profiling on): server-2 is an `edgerecon cluster
    worker` on two cores; after epoch 1 it is SIGKILLed (Nanny and worker) and a replacement starts on one
    core (another machine to the profile cache). The report's profile record lists the replacement as
    measured late, and no task of the session ran on server-2 between the kill and its admission."""
    import json

    from distributed import Client
    from edgerecon.cluster.local import local_cluster
    from edgerecon.flows import state
    from edgerecon.flows.session_flow import session_flow
    from edgerecon.tasks.render.session import render_session
    from prefect.testing.utilities import prefect_test_harness

    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("needs 2 usable cores: the replacement runs on fewer than the first server-2")
    manifest = render_session(
        "walk", tmp_path / "walk", cameras=3, timestamps=160, width=320, height=180, fps=5.0
    )
    inv = load_inventory()
    monkeypatch.setenv(sp.ENV_CACHE_DIR, str(tmp_path / "cache"))  # the session's profile cache
    marks: dict[str, float] = {}
    workers: list[subprocess.Popen] = []

    def start(cpus: str) -> subprocess.Popen:
        log = (tmp_path / f"worker-{cpus}.log").open("w")
        cmd = ["taskset", "-c", cpus, *CLI, "cluster", "worker", "--server", "server-2"]
        cmd += ["--scheduler", scheduler, "--inventory", str(INVENTORY)]
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()  # the child holds its own copy
        workers.append(proc)
        return proc

    def after_epoch_1(event: str, info: dict) -> None:
        if event == "epoch_done" and info["epoch"] == 1 and "killed" not in marks:
            os.killpg(workers[0].pid, signal.SIGKILL)
            marks["killed"] = time.time()
            start("0")

    try:
        with local_cluster(inv, only=["server-1", "dd"]) as cluster, Client(cluster) as client:
            scheduler = cluster.scheduler_address
            start("0,1")
            dispatch.wait_for_workers(client, ["server-1", "server-2", "dd"], timeout_s=120)
            state.PROGRESS_HOOKS.append(after_epoch_1)
            with prefect_test_harness():
                st = session_flow(
                    session=str(manifest), out=str(tmp_path / "out"), scheduler=scheduler,
                    window_max=4, profile_quality=False, return_state=True,
                )  # fmt: skip
            assert st.is_completed(), st.message
    finally:
        if after_epoch_1 in state.PROGRESS_HOOKS:
            state.PROGRESS_HOOKS.remove(after_epoch_1)
        for proc in workers:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=30)
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["complete"] is True and "killed" in marks
    record = report["server_profile"]
    assert record["measured"] == ["server-1", "server-2"]  # both profiled before epoch 1
    (late,) = record["late"]
    assert late["server"] == "server-2" and late["error"] is None and late["still_live"] is True
    assert late["cached"] is False  # one core: not the machine server-2 was profiled on
    assert record["servers"]["server-2"]["machine"]["usable_cpus"] == 1
    on_2 = [t for t in report["tasks"] if t["server"] == "server-2" and t["start"] > marks["killed"]]
    assert on_2, "the session ended before the replacement got work"
    assert min(t["start"] for t in on_2) >= late["at_s"]
    assert all(t["status"] == "ok" for t in report["tasks"])
