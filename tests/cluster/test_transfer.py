"""Data through the cluster, not through paths (issue 25): a server with its own storage gets the task's
frames as bytes and returns its task folder; the head publishes it where a shared-disk run writes it.
Real embedded cluster (separate worker processes), real reconstruction."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from edgerecon.cluster import transfer, work
from edgerecon.cluster.inventory import InventoryError, load_inventory
from edgerecon.tasks.capture.remote import RemoteSession, encode_frames, frame_key
from edgerecon.tasks.capture.session import CaptureSession, session_fingerprint
from edgerecon.tasks.recon.record import task_dir

PROFILES = Path(__file__).resolve().parents[2] / "cluster" / "default_profiles.toml"


def inventory_text(storage2: str = "own", dd_storage: str | None = None) -> str:
    dd = f'storage = "{dd_storage}"\n' if dd_storage else ""
    return f"""
[scheduler]
address = "local"
[dd]
name = "dd"
threads = 1
memory = "1GiB"
{dd}
[[servers]]
name = "server-1"
threads = 1
memory = "2GiB"
x_opt = 1
x_max = 2
profile = "{PROFILES}"
storage = "shared"

[[servers]]
name = "server-2"
threads = 1
memory = "2GiB"
x_opt = 1
x_max = 2
profile = "{PROFILES}"
storage = "{storage2}"
"""


@pytest.fixture(scope="module")
def walk(tmp_path_factory) -> Path:
    from edgerecon.tasks.render.session import render_session

    out = tmp_path_factory.mktemp("walk")
    return render_session("walk", out / "session", cameras=4, timestamps=3, width=480, height=270)


def test_inventory_storage_is_shared_own_or_detected_and_the_dd_must_see_the_capture(tmp_path: Path):
    p = tmp_path / "inv.toml"
    p.write_text(inventory_text("own"))
    inv = load_inventory(p)
    assert [s.storage for s in inv.servers] == ["shared", "own"]
    assert load_inventory().servers[0].storage == ""  # the embedded default: detected (same box)
    p.write_text(inventory_text("nfs"))
    with pytest.raises(InventoryError, match="storage") as e:
        load_inventory(p)
    assert e.value.field == "servers[1].storage"
    p.write_text(inventory_text("own", dd_storage="own"))
    with pytest.raises(InventoryError, match="DD worker") as e:
        load_inventory(p)
    assert e.value.field == "dd.storage"


def test_a_remote_session_gives_the_heads_pixels_and_fetches_what_it_was_not_sent(walk):
    head = CaptureSession.open(walk)
    asked = []

    def fetch(ts: int, r: float, gray: bool) -> dict:
        asked.append((ts, r, gray))
        return encode_frames(head, ts, r, gray)

    view = RemoteSession.of(head, {frame_key(1, 0.5): encode_frames(head, 1, 0.5)}, fetch)
    assert view.sources == {} and view.camera_ids == head.camera_ids
    for cid in head.camera_ids:
        assert np.array_equal(view.frame(cid, 1, 0.5), head.frame(cid, 1, 0.5))
    assert asked == []
    assert np.array_equal(view.frame(head.camera_ids[0], 2, 0.25), head.frame(head.camera_ids[0], 2, 0.25))
    assert asked == [(2, 0.25, False)] and view.fetched_bytes > 0
    view.frame(head.camera_ids[1], 2, 0.25)  # the whole timestamp came at once
    assert len(asked) == 1


def test_storage_is_detected_by_the_sessions_fingerprint(walk, monkeypatch):
    digest = session_fingerprint(work.open_session(str(walk)))["digest"]
    monkeypatch.delenv(transfer.STORAGE_ENV, raising=False)
    assert transfer.storage_check(str(walk), digest) == "shared"
    assert transfer.storage_check(str(walk), "another-digest") == "own"
    assert transfer.storage_check(str(walk.parent / "elsewhere"), digest) == "own"
    monkeypatch.setenv(transfer.STORAGE_ENV, "own")
    assert transfer.storage_check(str(walk), digest) == "own"


def test_an_own_storage_server_reconstructs_from_bytes_and_the_head_publishes_the_same_cloud(walk, tmp_path):
    import open3d as o3d
    from distributed import Client
    from edgerecon.cluster import dispatch
    from edgerecon.cluster.local import local_cluster
    from edgerecon.cluster.plan import placements

    p = tmp_path / "inv.toml"
    p.write_text(inventory_text("own"))
    inv = load_inventory(p)
    out_shared, out_own = tmp_path / "shared", tmp_path / "own"
    with local_cluster(inv) as c, Client(c) as client:
        dispatch.wait_for_workers(client, [*inv.server_names, "dd"], timeout_s=120)
        modes = transfer.storage_modes(client, str(walk))
        assert modes["servers"] == {"server-1": "shared", "server-2": "own", "dd": "shared"}

        def run(server: str, out: Path) -> dict:
            def call(ts: int) -> tuple:
                return work.reconstruct, (str(walk), ts, 0.5, str(out), "cpu", None), {}

            res = dispatch.run_placements(client, call, placements({server: 2}, [0, 2]), lambda *a: {})
            return {ts: v for ts, v in res.results.items()}

        shared, own = run("server-1", out_shared), run("server-2", out_own)
        # The profiler times the flow's call the same way: an own-storage server gets the frames too.
        from edgerecon.cluster.server_profiles import _gather, _submit

        args = (str(walk), 1, 0.5, str(tmp_path / "scratch"), "cpu", None)
        (prof,) = _gather(client, [_submit(client, "server-2", args)], 300, "profile")
        assert prof["value"]["storage"] == "own" and prof["server"] == "server-2"
        assert Path(prof["value"]["cloud"]).is_file()
    for ts in (0, 2):
        a, b = shared[ts]["value"], own[ts]["value"]
        assert a["status"] == b["status"] == "ok", (a.get("reason"), b.get("reason"))
        assert shared[ts]["server"] == "server-1" and own[ts]["server"] == "server-2"
        assert "storage" not in a  # the shared path is as before: no copy, no transfer fields
        assert b["storage"] == "own" and b["bytes_in"] > 0 and b["bytes_out"] > 0 and b["transfer_s"] > 0
        # Published at the very path a shared run uses, with the record on disk naming the head's path.
        folder = task_dir(out_own, ts, 0.5)
        assert b["cloud"] == str(folder / "cloud.ply") and Path(b["cloud"]).is_file()
        on_disk = json.loads((folder / "record.json").read_text())
        assert on_disk["cloud"] == b["cloud"]
        assert sorted(q.name for q in folder.iterdir()) == sorted(
            q.name for q in task_dir(out_shared, ts, 0.5).iterdir()
        )
        pa = np.asarray(o3d.io.read_point_cloud(a["cloud"]).points)
        pb = np.asarray(o3d.io.read_point_cloud(b["cloud"]).points)
        assert len(pa) > 100 and np.array_equal(pa, pb)
    # Each task was sent its own frames only; the static background's frames were fetched once it missed.
    head = CaptureSession.open(walk)
    sent = {ts: sum(len(v) for v in encode_frames(head, ts, 0.5).values()) for ts in (0, 2)}
    assert all(own[ts]["value"]["bytes_in"] >= sent[ts] for ts in (0, 2))
    assert any(own[ts]["value"]["bytes_in"] > sent[ts] for ts in (0, 2))


def test_the_inventory_is_checked_against_its_host(tmp_path: Path, caplog):
    from edgerecon.cluster.inventory import check_host

    inv = load_inventory()  # server-1: 2 threads, server-2: 1, dd: 1
    assert check_host(inv, cores=8, memory=64 * 2**30) == []
    assert check_host(inv, cores=2, memory=64 * 2**30) == []  # the box the default is sized for
    warned = check_host(inv, cores=1, memory=64 * 2**30)
    assert len(warned) == 1 and "1-core host oversubscribe" in warned[0] and "server-2: 1" in warned[0]
    assert "oversubscribe" in caplog.text
    assert any("add up to 6.0 GiB" in w for w in check_host(inv, cores=8, memory=4 * 2**30))
    assert check_host(inv, ["server-2"], cores=1, memory=64 * 2**30) == []  # one entry, one box
    p = tmp_path / "inv.toml"
    p.write_text(
        inventory_text("own").replace(
            'threads = 1\nmemory = "2GiB"\nx_opt', 'threads = 3\nmemory = "2GiB"\nx_opt', 1
        )
    )
    three = load_inventory(p)
    with pytest.raises(InventoryError, match="threads = 3 but this host has 2 cores") as e:
        check_host(three, ["server-1"], cores=2)
    assert e.value.field == "servers[0].threads"
    p.write_text(p.read_text().replace('storage = "shared"', 'storage = "shared"\nforce = true'))
    assert check_host(load_inventory(p), ["server-1"], cores=2)  # forced: a warning, not a refusal
    # A third embedded server on a 2-core box is warned about even with one thread each.
    one = tmp_path / "one.toml"
    one.write_text(PROFILES.read_text().split("[[servers]]")[-1].join(["[[servers]]", ""]))
    third = f'\n[[servers]]\nname = "server-3"\nthreads = 1\nx_opt = 1\nx_max = 2\nprofile = "{one}"\n'
    p.write_text(inventory_text("own") + third)
    assert "3 reconstruction server(s)" in check_host(load_inventory(p), cores=2)[0]


def test_a_worker_with_more_threads_than_its_host_has_cores_is_refused_in_one_line(tmp_path: Path):
    import os
    import subprocess
    import sys

    too_many = len(os.sched_getaffinity(0)) + 1
    p = tmp_path / "inv.toml"
    p.write_text(inventory_text("own").replace("threads = 1", f"threads = {too_many}", 2))
    cli = [sys.executable, "-c", "from edgerecon.flows.cli import main; main()"]
    done = subprocess.run(
        [*cli, "cluster", "worker", "--server", "server-1", "--inventory", str(p)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = (done.stdout + done.stderr).strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), lines
    assert f"threads = {too_many} but this host has" in lines[0] and "force = true" in lines[0]


def test_a_session_the_head_cannot_open_leaves_the_call_as_it_was(tmp_path: Path):
    args = (str(tmp_path / "missing"), 0, 0.5, str(tmp_path / "out"), "cpu", None)
    # Neither asks the cluster: the head's own open fails first; a call other than a reconstruction is
    # never moved.
    assert transfer.own_call(None, "server-1", work.reconstruct, args) is None  # type: ignore[arg-type]
    assert transfer.own_call(None, "server-1", work.noop, (1,)) is None  # type: ignore[arg-type]


def _worker_of(client, name: str) -> str | None:
    found = [a for a, w in client.scheduler_info(n_workers=-1)["workers"].items() if w["name"] == name]
    return found[0] if found else None


def test_a_killed_own_storage_worker_leaves_no_local_folder_once_it_restarts(walk, tmp_path):
    import os
    import signal
    import time

    from distributed import Client
    from edgerecon.cluster import dispatch, tags
    from edgerecon.cluster.local import local_cluster

    p = tmp_path / "inv.toml"
    p.write_text(inventory_text("own"))
    inv = load_inventory(p)
    args = (str(walk), 0, 0.5, str(tmp_path / "out"), "cpu", None)
    with local_cluster(inv, only=["server-2", "dd"]) as c, Client(c) as client:
        dispatch.wait_for_workers(client, ["server-2", "dd"], timeout_s=120)
        first = _worker_of(client, "server-2")

        def own_task(ts: int):
            fn, own_args = transfer.own_call(client, "server-2", work.reconstruct, (*args[:1], ts, *args[2:]))
            return client.submit(fn, *own_args, resources=tags.task_restriction("server-2"), pure=False)

        done = own_task(0).result(timeout=300)
        root = Path(done["local_root"])
        assert done["record"]["status"] == "ok" and root.is_dir()  # kept across the worker's tasks
        (root / "half-written.png").write_bytes(b"\0" * 1024)  # what a killed task leaves behind
        assert _worker_of(client, "server-2") == first

        # Killed mid-task: SIGKILL runs no atexit, no finaliser, no plugin teardown.
        second = own_task(2)
        deadline = time.monotonic() + 120
        while not any(
            client.run(lambda dask_worker: dask_worker.state.executing_count, workers=[first]).values()
        ):
            assert time.monotonic() < deadline, "the second task never started"
            time.sleep(0.05)
        (pid,) = client.run(os.getpid, workers=[first]).values()
        os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + 120
        while _worker_of(client, "server-2") in (None, first):  # its Nanny starts a new worker process
            assert time.monotonic() < deadline, "server-2 did not come back"
            time.sleep(0.2)
        assert not root.exists(), sorted(q.name for q in root.iterdir())
        # The task the killed worker held ran again on its successor, into a folder of its own.
        again = second.result(timeout=300)
        assert again["record"]["status"] == "ok" and Path(again["local_root"]) != root
        assert Path(again["local_root"]).is_dir()
