"""The cluster as data: inventory, resource tags, x -> Dask restrictions (pure), and a real embedded
cluster of separate worker processes on loopback: tasks land where x says, orphans are re-planned."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest
from edgerecon.cluster import tags
from edgerecon.cluster.inventory import load_inventory
from edgerecon.cluster.plan import assignment_of, live_servers, placements, unplaceable

# ------------------------------------------------------------------------------------------ pure parts


def test_placements_pin_each_task_to_the_server_x_names():
    pl = placements({"server-1": 2, "server-2": 1}, [10, 11, 12], capacity={"server-1": 4, "server-2": 3})
    assert [(p.timestamp, p.server) for p in pl] == [(10, "server-1"), (11, "server-1"), (12, "server-2")]
    assert pl[2].resources == {"recon-server-2": 1.0}
    assert assignment_of(pl) == {"server-1": 2, "server-2": 1}


@pytest.mark.parametrize(
    ("x", "ts", "cap", "msg"),
    [
        ({"server-1": 2}, [1, 2, 3], None, "sum"),
        ({"server-1": 5}, [1, 2, 3, 4, 5], {"server-1": 4}, "capacity"),
        ({"server-9": 1}, [1], {"server-1": 4}, "not in the cluster"),
        ({"server-1": -1, "server-2": 2}, [1], None, "non-negative"),
        ({"server-1": 2}, [1, 1], None, "repeat"),
    ],
)
def test_placements_reject_a_plan_that_does_not_fit(x, ts, cap, msg):
    with pytest.raises(ValueError, match=msg):
        placements(x, ts, capacity=cap)


def test_unplaceable_finds_tasks_no_live_worker_can_run():
    pl = placements({"server-1": 1, "server-2": 2}, [1, 2, 3])
    offered = {"recon-server-1": 4.0, "dd": 1.0}
    assert [p.timestamp for p in unplaceable(pl, offered)] == [2, 3]
    assert live_servers(offered) == ["server-1"]


def test_default_inventory_is_two_heterogeneous_servers_and_a_dd_worker():
    inv = load_inventory()
    assert inv.is_local and inv.server_names == ["server-1", "server-2"]
    s1, s2 = inv.servers
    assert (s1.threads, s2.threads) != (s2.threads, s1.threads) or s1.slowdown != s2.slowdown
    assert s1.resources == {tags.server_tag("server-1"): float(s1.x_max)}
    assert inv.dd.resources == {tags.DD_TAG: 1.0}
    assert s1.profile.h and s1.profile.o_norm and s2.profile.g


def test_a_server_profile_is_one_type_from_its_file_to_the_controller(tmp_path: Path):
    from edgerecon.cluster.inventory import InventoryError, load_profile
    from edgerecon.models.curves import ServerModel

    inv = load_inventory()
    models = inv.server_models()
    assert all(type(s.profile) is ServerModel for s in inv.servers)
    assert [m.name for m in models] == inv.server_names
    for spec, m in zip(inv.servers, models, strict=True):
        assert (m.h, m.g, m.o_norm) == (spec.profile.h, spec.profile.g, spec.profile.o_norm)
        assert (m.x_opt, m.x_max) == (spec.x_opt, spec.x_max)  # the inventory's, not the profile file's
        assert spec.profile.source.endswith("default_profiles.toml")
    assert models[0].o_norm == 10.324 and models[1].h[2] == -0.007844731472244959  # the file's values
    bad = tmp_path / "p.toml"
    bad.write_text(
        '[[servers]]\nname = "a"\nh = [1.0, 1.0, 0.1]\ng = [0.0, 1.0, 1.0]\no_norm = -2.0\n'
        "x_opt = 1\nx_max = 2\n"
    )
    with pytest.raises(InventoryError, match=r"o_norm=-2\.0") as err:
        load_profile(bad, "a")
    assert err.value.file == str(bad)


def test_inventory_errors_name_the_bad_value(tmp_path: Path):
    prof = tmp_path / "p.toml"
    prof.write_text(
        '[[servers]]\nname = "a"\nh = [1.0, 1.0, 0.1]\ng = [0.0, 1.0, 1.0]\nx_opt = 1\nx_max = 2\n'
    )
    bad = tmp_path / "inv.toml"
    entry = f'[[servers]]\nname = "a"\nprofile = "{prof}"\n'
    bad.write_text(entry + entry)
    with pytest.raises(ValueError, match="repeat"):
        load_inventory(bad)
    bad.write_text('[[servers]]\nname = "a"\nprofile = "missing.toml"\n')
    with pytest.raises(ValueError, match=r"missing\.toml"):
        load_inventory(bad)
    bad.write_text(
        f'[scheduler]\naddress = "tcp://h:8786"\n[tls]\nca_file = "c"\ncert = "c"\nkey = "k"\n'
        f'[[servers]]\nname = "a"\nprofile = "{prof}"\n'
    )
    with pytest.raises(ValueError, match="tls://"):
        load_inventory(bad)
    bad.write_text(f'[[servers]]\nname = "bad name"\nprofile = "{prof}"\n')
    with pytest.raises(ValueError, match="bad name"):
        load_inventory(bad)
    # a worker that would die in its warm-up (issue 23: 300 MiB ended the flow in a CommClosedError)
    bad.write_text(f'[[servers]]\nname = "a"\nmemory = "300MiB"\nprofile = "{prof}"\n')
    with pytest.raises(ValueError, match=r"memory = '300MiB' is below the 384 MiB a worker needs"):
        load_inventory(bad)


def test_a_closing_workers_heartbeat_traceback_is_dropped_and_a_running_ones_kept():
    """The demo's teardown prints nothing after its table: ``quiet_teardown`` drops the heartbeat failure
    a worker logs, with a traceback, while it closes; the same failure of a running worker, and any other
    line of a closing one, still log."""
    import logging
    from types import SimpleNamespace

    from distributed.core import Status
    from edgerecon.cluster.warmup import TeardownFilter, quiet_teardown

    def record(msg: str) -> logging.LogRecord:
        return logging.LogRecord("distributed.worker", logging.ERROR, __file__, 1, msg, None, None)

    log = logging.getLogger("distributed.worker")
    worker = SimpleNamespace(status=Status.running)
    quiet_teardown(worker)  # type: ignore[arg-type]
    try:
        (flt,) = [f for f in log.filters if isinstance(f, TeardownFilter)]
        beat = record("Failed to communicate with scheduler during heartbeat.")
        assert flt.filter(beat)
        worker.status = Status.paused  # paused for memory: still a worker whose failures matter
        assert flt.filter(beat)
        worker.status = Status.closing
        assert not flt.filter(beat) and flt.filter(record("Compute Failed"))
    finally:
        for f in [f for f in log.filters if isinstance(f, TeardownFilter)]:
            log.removeFilter(f)


# ------------------------------------------------------------------------------------------ real cluster


def where_am_i(ts: int, sleep_s: float = 0.0) -> dict:
    """A task that reports the worker it ran on (defined here: the test module imports on workers)."""
    time.sleep(sleep_s)
    from distributed import get_worker

    return {"ts": ts, "worker": get_worker().name}


@pytest.fixture(scope="module")
def cluster():
    from distributed import Client
    from edgerecon.cluster.dispatch import wait_for_workers
    from edgerecon.cluster.local import local_cluster

    inv = load_inventory()
    with local_cluster(inv) as c, Client(c) as client:
        wait_for_workers(client, [*inv.server_names, "dd"], timeout_s=120)
        yield c, client


def test_workers_are_separate_processes_with_the_inventory_resources(cluster):
    _, client = cluster
    info = client.scheduler_info(n_workers=-1)["workers"].values()
    by = {w["name"]: w for w in info}
    assert set(by) == {"server-1", "server-2", "dd"}
    assert by["server-1"]["resources"] == {"recon-server-1": 4.0}
    assert by["server-1"]["nthreads"] == 2 and by["server-2"]["nthreads"] == 1
    pids = client.run(os.getpid)
    assert len(set(pids.values())) == 3 and os.getpid() not in pids.values()


def _warm_state(dask_worker) -> dict:
    import sys

    from edgerecon.cluster import work
    from edgerecon.cluster.warmup import PLUGIN_NAME

    return {
        "plugin": PLUGIN_NAME in dask_worker.plugins,
        "open3d": "open3d" in sys.modules,
        "sessions": work._session.cache_info().currsize,
    }


def test_every_worker_is_warm_once_the_warm_up_plugin_is_registered(cluster, tmp_path: Path):
    from edgerecon.cluster.warmup import warm_workers
    from edgerecon.tasks.render.session import render_session

    _, client = cluster
    session = render_session("walk", tmp_path / "walk", cameras=3, timestamps=2, width=160, height=90)
    warm_workers(client, [str(session)])  # returns once every worker ran the plugin's setup
    states = client.run(_warm_state)
    assert len(states) == 3
    assert all(s["plugin"] and s["open3d"] and s["sessions"] >= 1 for s in states.values()), states


def test_a_ctrl_c_in_the_terminal_leaves_the_embedded_workers_running(cluster):
    """Ctrl-C sends SIGINT to the whole process group, the embedded workers included: once warm they
    ignore it (the interrupted run closes them), so none dies and none prints a KeyboardInterrupt."""
    import signal

    from edgerecon.cluster.warmup import warm_workers

    _, client = cluster
    warm_workers(client)
    pids = client.run(os.getpid)
    for pid in pids.values():
        os.kill(pid, signal.SIGINT)
    time.sleep(1.0)
    assert client.run(os.getpid) == pids  # the same processes, none restarted


def test_tasks_land_on_the_workers_x_names(cluster):
    from edgerecon.cluster.dispatch import run_placements

    _, client = cluster
    x = {"server-1": 3, "server-2": 2}
    pl = placements(x, [0, 1, 2, 3, 4])

    def never(live, ts):
        raise AssertionError(f"no re-plan expected, got {live} {ts}")

    res = run_placements(client, lambda ts: (where_am_i, (ts,), {}), pl, never, timeout_s=60)
    got = {ts: r["value"]["worker"] for ts, r in res.results.items()}
    assert got == {0: "server-1", 1: "server-1", 2: "server-1", 3: "server-2", 4: "server-2"}
    assert all(r["server"] == r["worker"] for r in res.results.values())
    assert res.replans == []


def test_task_pinned_to_a_missing_resource_is_replanned_not_hung(cluster):
    from edgerecon.cluster.dispatch import run_placements

    _, client = cluster
    pl = placements({"server-1": 1, "server-3": 2}, [0, 1, 2])  # no worker offers recon-server-3
    calls = []

    def replan(live, ts):
        calls.append((live, ts))
        return {"server-2": len(ts)}

    t0 = time.monotonic()
    res = run_placements(client, lambda ts: (where_am_i, (ts,), {}), pl, replan, timeout_s=60)
    assert time.monotonic() - t0 < 60
    assert calls == [(["server-1", "server-2"], [1, 2])]
    assert {ts: r["value"]["worker"] for ts, r in res.results.items()} == {
        0: "server-1",
        1: "server-2",
        2: "server-2",
    }


def test_a_fixed_schedule_replans_the_tasks_of_a_lost_server_beyond_the_live_x_max(cluster):
    """``baseline``'s re-plan through the dispatch path: the three tasks of a server no worker offers go to
    the two live servers, whose x_max (1 each) they exceed, as the controller's P4 does (issue 23)."""
    import dataclasses

    from edgerecon.cluster.dispatch import run_placements
    from edgerecon.models.fixed_schedule import FixedSchedule
    from edgerecon.models.testbed import authors_testbed

    _, client = cluster
    s1, s2 = (dataclasses.replace(s, x_opt=1, x_max=1) for s in authors_testbed()["servers"])
    sched = FixedSchedule("baseline", 0.85, 0.5, [s1, s2, dataclasses.replace(s2, name="server-3")], 100)
    sched.plan(1)
    pl = placements({"server-1": 1, "server-3": 3}, [0, 1, 2, 3])  # server-3 is lost

    def replan(live, ts):
        return sched.assign(1, len(ts), servers=live)["x"]

    res = run_placements(client, lambda ts: (where_am_i, (ts,), {}), pl, replan, timeout_s=60)
    assert sorted(res.results) == [0, 1, 2, 3]
    assert all(r["value"]["worker"] in ("server-1", "server-2") for r in res.results.values())
    assert res.replans[0]["live"] == ["server-1", "server-2"] and sum(res.replans[0]["x"].values()) == 3


def test_a_lost_dd_worker_is_waited_for_once_not_once_per_dd_call(cluster):
    """Issue 23: the scoring of one window and the DD of the next both wait for a lost DD worker; the
    second call counts from the first's loss (the same ``lost_since``), so the run waits once. A stale
    ``lost_since`` is forgotten once a DD worker is live again."""
    from distributed import Client, LocalCluster
    from edgerecon.cluster.dispatch import DDWorkerLost, dd_result, submit_dd

    with (
        LocalCluster(n_workers=1, processes=False, dashboard_address=None) as no_dd,  # in-process, no dd
        Client(no_dd) as client,
    ):
        kw = dict(timeout_s=60.0, replacement_wait_s=0.5, poll_s=0.1, known=["dd"])
        with pytest.raises(DDWorkerLost, match="the DD worker dd was lost") as first:
            dd_result(client, submit_dd(client, where_am_i, 0), **kw)
        assert first.value.lost_since is not None
        with pytest.raises(DDWorkerLost) as second:
            dd_result(client, submit_dd(client, where_am_i, 1), lost_since=first.value.lost_since, **kw)
        assert second.value.lost_since == first.value.lost_since
    _, client = cluster  # has a DD worker: an earlier loss does not count
    out = dd_result(
        client, submit_dd(client, where_am_i, 2), timeout_s=60.0, replacement_wait_s=0.0, lost_since=0.0
    )
    assert out["value"]["worker"] == "dd"


def test_a_dead_worker_is_named_by_its_server_name_not_its_address():
    """Issue 23: the scheduler forgets a removed worker's name; the warm-up plugin's start event keeps it,
    so ``worker_deaths`` names the server even where the caller saw no name for that address."""
    from distributed import Client, Scheduler, SpecCluster, Worker
    from edgerecon.cluster.dispatch import worker_deaths
    from edgerecon.cluster.warmup import warm_workers

    spec = {"server-1": {"cls": Worker, "options": {"nthreads": 1, "host": "127.0.0.1"}}}
    sched = {"cls": Scheduler, "options": {"dashboard_address": None, "host": "127.0.0.1"}}
    with SpecCluster(workers=spec, scheduler=sched) as c, Client(c) as client:
        t0 = time.time()
        warm_workers(client)
        (addr,) = client.scheduler_info(n_workers=-1)["workers"]

        async def kill(dask_scheduler):  # an unexpected removal, as a lost connection is
            await dask_scheduler.remove_worker(addr, stimulus_id="test-kill", close=True)

        client.run_on_scheduler(kill)
        deaths = worker_deaths(client, t0)
    assert [(d["worker"], d["address"]) for d in deaths] == [("server-1", addr)]


def hold_on(server: str, started: str, release: str, ts: int) -> dict:
    """``where_am_i``, but on ``server`` it first sets the distributed Event ``started`` and then blocks
    until Event ``release`` is set (at most a minute): its tasks are running there, not done."""
    from distributed import Event, get_worker

    if get_worker().name == server:
        Event(started).set()
        Event(release).wait(timeout=60)
    return where_am_i(ts)


def test_tasks_of_a_lost_worker_are_replanned_over_the_live_ones():
    import uuid

    from distributed import Client, Event
    from edgerecon.cluster.dispatch import run_placements, wait_for_workers
    from edgerecon.cluster.local import local_cluster

    inv = load_inventory()
    started, release = f"started-{uuid.uuid4().hex}", f"release-{uuid.uuid4().hex}"
    with local_cluster(inv, only=["server-1", "server-2"]) as c, Client(c) as client:
        wait_for_workers(client, ["server-1", "server-2"], timeout_s=120)
        assert list(c.worker_spec)[-1] == "server-2"  # scale(1) below closes the last worker
        pl = placements({"server-1": 1, "server-2": 2}, [0, 1, 2])
        calls = []

        def replan(live, ts):
            calls.append((live, sorted(ts)))
            return {"server-1": len(ts)}

        def lose():  # server-2 goes away once one of its tasks runs there (its tag vanishes with it)
            if Event(started, client=client).wait(timeout=120):
                c.scale(1)

        loser = threading.Thread(target=lose, daemon=True)
        loser.start()
        try:
            res = run_placements(
                client,
                lambda ts: (hold_on, ("server-2", started, release, ts), {}),
                pl,
                replan,
                timeout_s=90,
                poll_s=0.5,
            )
        finally:
            Event(release, client=client).set()
            loser.join(timeout=10)
    # Both tasks of server-2 were unfinished when it went (one running, one queued behind it).
    assert calls == [(["server-1"], [1, 2])]
    assert {ts: r["value"]["worker"] for ts, r in res.results.items()} == {
        0: "server-1",
        1: "server-1",
        2: "server-1",
    }
    assert len(res.replans) == 1 and res.replans[0]["from"] == ["server-2"]


def test_a_server_killed_twice_within_the_lost_worker_timeout_comes_back_both_times():
    """Issue 23: SpecCluster closes the Nanny of a worker lost ``lost-worker-timeout`` earlier when no
    worker of that name is registered at that moment, i.e. while the Nanny restarts it after a second
    death: the server was gone for good. Here the timeout (0.2 s) is shorter than a restart, so every
    kill meets that close mid-restart; the embedded cluster lets its Nanny bring the worker back."""
    import signal

    import dask
    from distributed import Client
    from edgerecon.cluster.dispatch import wait_for_workers
    from edgerecon.cluster.local import local_cluster

    def address_of(client) -> str | None:
        info = client.scheduler_info(n_workers=-1)["workers"]
        return next((a for a, w in info.items() if w["name"] == "server-1"), None)

    inv = load_inventory()
    with (
        dask.config.set({"distributed.deploy.lost-worker-timeout": "0.2s"}),
        local_cluster(inv, only=["server-1"]) as c,
        Client(c) as client,
    ):
        wait_for_workers(client, ["server-1"], timeout_s=120)
        for _ in range(2):
            old = address_of(client)
            os.kill(client.run(os.getpid, workers=[old])[old], signal.SIGKILL)
            deadline = time.monotonic() + 60
            while address_of(client) in (None, old) and time.monotonic() < deadline:
                time.sleep(0.1)
            time.sleep(0.5)  # past the delayed close of this death
            assert address_of(client) not in (None, old), "server-1 did not come back"
        assert list(c.workers) == ["server-1"]
