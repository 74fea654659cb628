"""Measured server profiles (cluster/server_profiles.py): timed on the real workers of the embedded default
cluster, cached per server, re-measured when the inventory, the preset or the scene changes. No wall-clock
assertions: the box is shared."""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path

import numpy as np
import pytest
from edgerecon.cluster import server_profiles as sp
from edgerecon.cluster.inventory import load_inventory, load_profile
from edgerecon.models.curves import ServerModel
from numpy.testing import assert_allclose

RATIOS = (0.35, 0.6, 1.0)  # 160x90 at r = 0.25 is too small to reconstruct
REPEATS = 1  # one run per sample keeps the test short; the default is 3 medians


def _with(inv, name, **changes):
    return dataclasses.replace(
        inv, servers=tuple(dataclasses.replace(s, **changes) if s.name == name else s for s in inv.servers)
    )


def _fields(inv, name, **kw):
    args = {
        "preset": "fast",
        "backend": "auto",
        "resolved_backend": "cpu",
        "scene": {"cameras": 3, "frame_sizes": [[160, 90]] * 3},
        "ratios": RATIOS,
        "ref_ratio": 0.6,
        "xs": [1, 2, 4],
        "repeats": 3,
        "load": {"server-2": 1},
        **kw,
    }
    machine = {"hostname": "h", "cpu_model": "c", "cpu_count": 2, "usable_cpus": 2}
    return sp.cache_key_fields(inv.server(name), machine, **args)


def test_cache_key_changes_with_what_the_times_depend_on():
    inv = load_inventory()
    base = sp.cache_key(_fields(inv, "server-1"))
    assert base == sp.cache_key(_fields(inv, "server-1"))  # stable
    assert base != sp.cache_key(_fields(inv, "server-2"))
    changed = [
        _fields(_with(inv, "server-1", threads=1), "server-1"),
        _fields(_with(inv, "server-1", slowdown=2.0), "server-1"),
        _fields(_with(inv, "server-1", x_max=3), "server-1"),
        _fields(_with(inv, "server-1", gpu="RTX A4000"), "server-1"),
        _fields(inv, "server-1", preset="quality"),
        _fields(inv, "server-1", preset=None),
        _fields(inv, "server-1", backend="cpu"),
        _fields(inv, "server-1", scene={"cameras": 3, "frame_sizes": [[320, 180]] * 3}),
        _fields(inv, "server-1", scene={"cameras": 4, "frame_sizes": [[160, 90]] * 4}),
        _fields(inv, "server-1", ratios=(0.3, 0.5, 1.0)),
        _fields(inv, "server-1", repeats=5),
        _fields(inv, "server-1", load={"server-2": 2}),  # timed beside a server of more threads
        _fields(inv, "server-1", load={}),  # or alone
    ]
    keys = [sp.cache_key(f) for f in changed]
    assert base not in keys and len(set(keys)) == len(keys)


@pytest.mark.parametrize(
    ("x_opt", "x_max", "want"),
    [(2, 4, [1, 2, 4]), (1, 3, [1, 2, 3]), (1, 1, [1, 2, 3]), (2, 2, [1, 2, 3]), (3, 8, [1, 3, 8])],
)
def test_plan_xs_times_one_x_opt_x_max_and_at_least_three_counts(x_opt, x_max, want):
    assert sp.plan_xs(x_opt, x_max) == want


def test_the_default_plan_times_down_to_the_controllers_r_min_and_p_there():
    """The flow plans r in the testbed's bounds and runs near r_min: the profile reaches it, and P(x) is
    timed there (so C_k(x, r_min) is the measured total, not one scaled from another ratio)."""
    from edgerecon.models.testbed import TESTBED_R_BOUNDS

    rs, ref = sp._plan(sp.DEFAULT_RATIOS, None, sp.DEFAULT_REPEATS, None)
    assert rs[0] == TESTBED_R_BOUNDS[0] == 0.2 and rs[-1] == 1.0 and len(rs) >= 4
    assert ref == rs[0]


@pytest.mark.parametrize("h", [(0.30, 0.50, 0.12), (0.0, 0.9, 0.25), (1.2, 0.0, 0.05)])
def test_fit_profile_recovers_the_constant_term_of_o_and_p_at_r_min(h):
    """Synthetic timings with a known fixed per-task cost h3 (Sec. 4.3's O(r) = h1 r^2 + h2 r + h3) and
    P(x) timed at r_min: the relative least-squares fit recovers h, o_norm = O(1) and g."""
    from edgerecon.tasks.measure.profile import fit_profile

    rs = np.array([0.2, 0.35, 0.6, 1.0])
    g = (0.05, 0.8, 0.3)
    xs = np.array([1, 2, 4])
    o = np.polyval(h, rs)
    totals = np.polyval(g, xs) * np.polyval(h, 0.2) / np.polyval(h, 1.0)
    h_fit, o_norm, g_fit, _ = fit_profile(rs, o, xs, totals, 0.2, monotone=True)
    assert_allclose(h_fit, h, atol=1e-6)
    assert_allclose(o_norm, sum(h), rtol=1e-6)
    assert_allclose(g_fit, g, atol=1e-6)
    # Eq. 2 at r_min is then exactly what was timed there
    m = ServerModel("s", h_fit, g_fit, 2, 4, o_norm)
    assert_allclose(m.batch_time(xs, 0.2), totals, rtol=1e-6)


def test_default_cache_dir_follows_the_environment(monkeypatch, tmp_path: Path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv(sp.ENV_CACHE_DIR, raising=False)
    assert sp.default_cache_dir() == tmp_path / "xdg" / "edgerecon" / "profiles"
    monkeypatch.setenv(sp.ENV_CACHE_DIR, str(tmp_path / "mine"))
    assert sp.default_cache_dir() == tmp_path / "mine" / "profiles"


# --------------------------------------------------------------------------------------- live cluster
@pytest.fixture(scope="module")
def live(tmp_path_factory):
    from distributed import Client
    from edgerecon.cluster.dispatch import wait_for_workers
    from edgerecon.cluster.local import local_cluster
    from edgerecon.tasks.render.session import render_session

    root = tmp_path_factory.mktemp("server-profiles")
    session = render_session("walk", root / "s", cameras=3, timestamps=8, width=160, height=90)
    inv = load_inventory()
    with local_cluster(inv) as cluster, Client(cluster) as client:
        wait_for_workers(client, [*inv.server_names, "dd"], timeout_s=120)
        yield client, inv, str(session), root


def _runs(client) -> dict[str, int]:
    """Profiling reconstructions run so far, per worker name."""
    names = {a: str(w["name"]) for a, w in client.scheduler_info(n_workers=-1)["workers"].items()}
    return {names[a]: n for a, n in client.run(sp.runs_here).items()}


def _ensure(live, inv=None, preset="fast", out="out"):
    client, inv0, session, root = live
    return sp.ensure_server_profiles(
        client,
        inv or inv0,
        session,
        str(root / out),
        preset=preset,
        backend="auto",
        cache_dir=root / "cache",
        ratios=RATIOS,
        repeats=REPEATS,
    )


def test_profiles_are_measured_on_the_workers_then_reused_from_the_cache(live):
    client, inv, _, root = live
    before = _runs(client)
    inv2, rec = _ensure(live)
    after = _runs(client)
    assert rec["measured"] == ["server-1", "server-2"] and rec["cached"] == [] and rec["failed"] == []
    assert rec["profiling_s"] > 0
    # The reconstructions ran on the two servers' own workers, none on the DD worker.
    assert after["server-1"] > before["server-1"] and after["server-2"] > before["server-2"]
    assert after["dd"] == before["dd"]
    assert not (root / "out" / sp.SCRATCH).exists()  # the scratch outputs are gone
    for spec, old in zip(inv2.servers, inv.servers, strict=True):
        e = rec["servers"][spec.name]
        assert e["cached"] is False and e["error"] is None
        assert set(e["samples"]["one_task_s"]) == {"0.35", "0.6", "1"}
        assert set(e["samples"]["concurrent_s"]) == {str(x) for x in sp.plan_xs(old.x_opt, old.x_max)}
        times = [*e["samples"]["one_task_s"].values(), *e["samples"]["concurrent_s"].values()]
        assert all(t > 0 for t in times)
        assert all(math.isfinite(v) for v in [*e["h"], *e["g"], e["o_norm"]])
        o = np.polyval(e["h"], np.array([0.1, 0.35, 0.6, 0.8, 1.0]))
        assert np.all(np.diff(o) >= 0) and o[-1] > 0  # O increases with r
        assert spec.profile.h == tuple(e["h"]) and spec.profile.g == tuple(e["g"])
        assert spec.profile.o_norm == pytest.approx(np.polyval(e["h"], 1.0))
        assert (spec.x_opt, spec.x_max) == (old.x_opt, old.x_max) == (spec.profile.x_opt, spec.profile.x_max)
        assert spec.profile.source == e["cache_file"] and Path(e["cache_file"]).parent == root / "cache"
        assert load_profile(Path(e["cache_file"]), spec.name).h == spec.profile.h  # a valid profile file
        assert e["measured_by_session"] == "walk" and e["machine"]["cpu_count"] >= 1
        # timed with the other server busy at once, as in an epoch: every step overlapped its batch
        assert e["loaded_with"] == [n for n in inv.server_names if n != spec.name]
        shares = e["runs"]["loaded_share"]
        assert len(shares) == len(RATIOS) + 3 and all(v > 0 for v in shares)
    both = root / "profiles.toml"  # what `edgerecon profile` would write: one file the inventory reads
    both.write_text(sp.profiles_toml(rec))
    assert [load_profile(both, n).h for n in inv.server_names] == [s.profile.h for s in inv2.servers]
    # server-2 (slowdown 1.6) sleeps after each task: its times include that.
    assert all(d > 0 for d in rec["servers"]["server-2"]["runs"]["emulated_delay_s"]["1"])
    assert all(d == 0 for d in rec["servers"]["server-1"]["runs"]["emulated_delay_s"]["1"])

    inv3, rec2 = _ensure(live)
    assert _runs(client) == after  # nothing ran
    assert rec2["profiling_s"] == 0.0 and rec2["measured"] == []
    assert rec2["cached"] == ["server-1", "server-2"]
    for name in inv.server_names:
        a, b = rec["servers"][name], rec2["servers"][name]
        assert b["cached"] is True and b["cache_file"] == a["cache_file"]
        assert b["measured_at"] == a["measured_at"]
        assert b["h"] == a["h"] and b["g"] == a["g"] and b["samples"] == a["samples"]
        assert inv3.server(name).profile == inv2.server(name).profile


def test_a_changed_server_or_preset_is_measured_again(live):
    client, inv, _, _ = live
    _ensure(live)  # measured (or cached by the test above)
    before = _runs(client)
    _, rec = _ensure(live, _with(inv, "server-2", slowdown=2.0))
    mid = _runs(client)
    assert rec["measured"] == ["server-2"] and rec["cached"] == ["server-1"]
    assert mid["server-2"] > before["server-2"]
    # server-1's cached profile stays, but it ran the same steps untimed: server-2 was timed under load
    assert mid["server-1"] > before["server-1"] and rec["servers"]["server-2"]["loaded_with"] == ["server-1"]
    assert all(v > 0 for v in rec["servers"]["server-2"]["runs"]["loaded_share"])

    # server-1 with one thread: its own times change, and so does the load server-2 was timed under
    _, rec = _ensure(live, _with(inv, "server-1", threads=1))
    assert rec["measured"] == ["server-1", "server-2"] and rec["cached"] == []

    _, rec = _ensure(live, preset=None)  # the default preset: another configuration key
    assert rec["measured"] == ["server-1", "server-2"] and rec["failed"] == []
    assert rec["profiling_s"] > 0


def test_a_corrupt_cache_file_is_ignored_with_a_warning_and_measured_again(live, caplog):
    client = live[0]
    _, rec = _ensure(live)
    path = Path(rec["servers"]["server-1"]["cache_file"])
    path.write_text("[[servers]]\nname = 'server-1'\nh = [1, 2\n")  # cut short
    before = _runs(client)
    with caplog.at_level(logging.WARNING, logger=sp.__name__):
        _, rec2 = _ensure(live)
    assert "corrupt profile cache" in caplog.text and str(path) in caplog.text
    assert rec2["measured"] == ["server-1"] and rec2["cached"] == ["server-2"]
    assert _runs(client)["server-1"] > before["server-1"]
    assert sp._read_cache(path, "server-1", rec2["servers"]["server-1"]["key"]) is not None  # rewritten


def test_the_scratch_a_killed_profiling_left_is_removed_by_the_next_one(live):
    import os
    import subprocess

    _, inv, _, root = live
    parent = root / "out-sweep" / sp.SCRATCH  # not the other tests' out: this one leaves two folders
    dead = subprocess.Popen(["true"])
    dead.wait()  # its pid no longer runs
    left = {
        "killed": parent / f"{sp._HOST}-{dead.pid}-0badc0de",  # a profiling SIGKILLed on this host
        "running": parent / f"{sp._HOST}-{os.getpid()}-0000beef",  # one that still runs (this process)
        "elsewhere": parent / f"another_host-{dead.pid}-0000f00d",  # another head on a shared disk
    }
    for d in left.values():
        (d / "server-1" / "tasks").mkdir(parents=True)
        (d / "server-1" / "tasks" / "cloud.ply").write_bytes(b"half")
    _, rec = _ensure(live, _with(inv, "server-2", slowdown=2.5), out="out-sweep")  # one that measures
    assert rec["measured"] == ["server-2"]
    assert not left["killed"].exists()
    assert left["running"].is_dir() and left["elsewhere"].is_dir()
    assert sorted(parent.iterdir()) == sorted([left["running"], left["elsewhere"]])  # its own is gone too
