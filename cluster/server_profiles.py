"""Measured server profiles: O_k(r) and P_k(x) of every inventory server (paper Sec. 4.3, Eq. 2), timed on
its live Dask worker before a session's first epoch, and cached per machine.

The profiles the inventory names (``default_profiles.toml``) are guesses; the controller plans with
C_k(x, r) = O_k(r) / O_k(1) * P_k(x), so its predicted epoch times are only as good as these curves.
``ensure_server_profiles`` times, on each server's own worker (tasks pinned by its resource tag, one unit
each, so that x tasks run as the flow would run them there), and *with every live server busy at once*, as
in an epoch (the flow gives all servers their batches together, on one box they share its cores; a profile
of an idle box predicted the flow's epochs 1.4-7x too short):

- O(r): one task at each ratio of ``ratios`` on every server at once (r = 1 included, so O(1) is measured;
  the smallest is the controller's r_min, where the flow runs and a task's fixed cost dominates);
- P(x): the j-th of each server's counts {1, x_opt, x_max} (filled up to three distinct counts) submitted
  to every server at once at ``ref_ratio`` (default the smallest ratio: where the flow runs, so C_k there
  is the measured total, not a scaled one), the wall time from the first start to the last end. P(x) is
  defined at r = 1: the totals are scaled by O(1) / O(ref_ratio) of the fitted O
  (``tasks.measure.profile.fit_profile``).

A server whose profile is cached runs the same steps untimed (a filler) while the others are timed, so the
load is the same whichever servers are measured; the cache key holds the busy servers (``plan.load``).

Both fits are least squares in *relative* error (the controller's error measure; sigma = the time) with
the r^2, r (x^2, x) coefficients and the constant term bounded at >= 0 (``fit_quadratic(..., monotone=
True)``): a few noisy points (tasks of tens of milliseconds on a shared box) would otherwise bend
O(r) down between the timed ratios, and the controller would see a larger r as cheaper. The constant term
h3 of O(r) is the fixed per-task cost (reading frames, masks, writing the cloud) that Sec. 4.3's quadratic
keeps at r -> 0; timed at r_min it is measured, not extrapolated.

Each time is the worker's own start-to-end of ``dispatch.timed_call`` around ``cluster.work.reconstruct`` (the
call the flow makes), so it includes the emulated slowdown of a slow server (``emulated_delay_s``), which is
that server's speed, and excludes scheduling. Note that a worker runs at most its thread count of tasks at a
time whatever its resources say, and P(x) measures exactly that. Each sample is the median of ``repeats``
runs (a shared box is noisy); every run first removes its task folder, so none is a reuse.

Warm-up: every (server, ratio) runs one untimed task first, all servers at once. It imports the libraries
in that worker and, in split mode, builds the static background of (session, r) once in the server's
scratch folder; the timed runs are the steady state of a session, where the background is built once per r
and then read by every task.

Scratch outputs go to ``out_dir/.profile-scratch/<host>-<pid>-<unique>/<server>/`` (one folder per server,
so no server removes another's outputs) and are removed afterwards; the folders of a profiling killed on
this host (its pid gone) are removed by the next one (``sweep_scratch``).

Cache: one TOML per server under ``cache_dir`` (default ``$EDGERECON_CACHE_DIR/profiles``, else
``$XDG_CACHE_HOME/edgerecon/profiles``, else ``~/.cache/edgerecon/profiles``), named
``<server>-<key>.toml`` where key hashes what the times depend on (``cache_key_fields``): the server's
spec (name, threads, memory, slowdown, x_opt, x_max, gpu), its worker's machine (host name, CPU model, CPU
counts), the reconstruction configuration (preset and ``ReconConfig.key()``), the backend (asked and
resolved on the worker), the scene's task size (cameras and frame sizes at r = 1) and the profiling plan.
Each file is also a valid profile for the inventory (``[[servers]]``, as ``edgerecon profile`` writes).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import shutil
import socket
import statistics
import time
import uuid
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from edgerecon.models.curves import ServerModel, triple
from edgerecon.models.testbed import TESTBED_R_BOUNDS
from edgerecon.tasks.atomic import write_text_atomic
from edgerecon.tasks.measure.profile import Triple, fit_profile, profile_toml

from . import tags, transfer, work
from .dispatch import timed_call
from .inventory import Inventory, ServerSpec

if TYPE_CHECKING:
    from distributed import Client, Future
    from edgerecon.tasks.capture.session import CaptureSession

logger = logging.getLogger(__name__)

PROFILE_VERSION = 3  # bump when what is measured or how changes: every cached profile is re-measured
# Down to the controller's r_min (the testbed's bounds, which the flow plans with): the flow runs at
# r = 0.2-0.26, where a task's fixed cost (O_k's constant term h3) is most of its time.
DEFAULT_RATIOS = (TESTBED_R_BOUNDS[0], 0.35, 0.6, 1.0)
DEFAULT_REPEATS = 3
DEFAULT_BUDGET_S = 12.0  # per server, warm-up not counted: a 640x360 five-camera scene gets 1-2 rounds
ENV_CACHE_DIR = "EDGERECON_CACHE_DIR"
SCRATCH = ".profile-scratch"
MACHINE_KEYS = ("hostname", "cpu_model", "cpu_count", "usable_cpus")
NO_WORKER = "no live worker"  # the start of the error of a server profiled without one
GO_WAIT_S = 60.0  # how long a step's first tasks wait for the other servers' (`_at_once`)

Progress = Callable[[str], None]

_RUNS = 0  # reconstructions this worker process ran for profiling (tests read it with client.run)


# --------------------------------------------------------------------------- worker side
def _fresh_timed(
    session_path: str, timestamp: int, r: float, out_dir: str, backend: str, preset: str | None
) -> dict[str, Any]:
    """On a worker: remove the outputs of (timestamp, r) under out_dir, then ``timed_call`` the flow's
    ``work.reconstruct`` on it (so it really runs, and the emulated slowdown is slept as in the flow)."""
    global _RUNS
    from edgerecon.tasks.recon.reconstruct import task_dir

    shutil.rmtree(task_dir(Path(out_dir), timestamp, r), ignore_errors=True)
    _RUNS += 1
    return timed_call(work.reconstruct, session_path, timestamp, r, out_dir, backend, preset)


def _at_once(step: str, name: str, fn: Callable[..., Any], *args: Any) -> Any:
    """On a worker: say that ``name``'s task of ``step`` is here, wait until the driver says every server's
    is (at most ``GO_WAIT_S``), then ``fn(*args)``. So a step's batches start together and each server is
    timed under the others' load, however late the scheduler hands a batch out on a busy box."""
    from distributed import Event

    Event(f"{step}-ready-{name}").set()
    Event(f"{step}-go").wait(timeout=GO_WAIT_S)
    return fn(*args)


def runs_here() -> int:
    """How many profiling reconstructions this process ran (``client.run(runs_here)`` per worker)."""
    return _RUNS


def _worker_facts(backend: str) -> dict[str, Any]:
    """On a worker: its machine and the backend "auto" resolves to there."""
    from edgerecon.tasks.measure.machine import machine_info
    from edgerecon.tasks.recon.reconstruct import resolve_backend

    facts: dict[str, Any] = dict(machine_info())
    try:
        facts["backend"] = resolve_backend(backend)
    except Exception as exc:  # recorded: a forced cuda without CUDA fails every task anyway
        facts["backend"] = f"unresolved: {exc}"
    facts["slowdown_env"] = os.environ.get("EDGERECON_SLOWDOWN")
    return facts


# --------------------------------------------------------------------------- cache
def default_cache_dir() -> Path:
    """``$EDGERECON_CACHE_DIR/profiles``, else ``$XDG_CACHE_HOME/edgerecon/profiles``, else
    ``~/.cache/edgerecon/profiles``."""
    if os.environ.get(ENV_CACHE_DIR):
        return Path(os.environ[ENV_CACHE_DIR]).expanduser() / "profiles"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "edgerecon" / "profiles"


def plan_xs(x_opt: int, x_max: int) -> list[int]:
    """The counts x timed for P(x): {1, x_opt, x_max}, filled with the smallest other counts (above
    x_max if need be: those tasks queue on the worker, as the flow's would) up to three, to fit g."""
    xs = {1, int(x_opt), int(x_max)}
    c = 2
    while len(xs) < 3:
        xs.add(c)
        c += 1
    return sorted(xs)


def scene_size(session: CaptureSession) -> dict[str, Any]:
    """The task size of a session at r = 1: camera count and each camera's frame size."""
    return {
        "cameras": len(session.cameras),
        "frame_sizes": sorted([int(c.width), int(c.height)] for c in session.cameras),
    }


def cache_key_fields(
    spec: ServerSpec,
    machine: dict[str, Any],
    *,
    preset: str | None,
    backend: str,
    resolved_backend: str,
    scene: dict[str, Any],
    ratios: Sequence[float],
    ref_ratio: float,
    xs: Sequence[int],
    repeats: int,
    load: dict[str, int] | None = None,
) -> dict[str, Any]:
    """Everything a server's measured times depend on, as plain data (its hash is the cache key).
    ``load``: the other servers that are busy while it is timed (name -> threads)."""
    from edgerecon.tasks.recon.reconstruct import RECON_PRESETS

    config = RECON_PRESETS[preset or "default"]
    return {
        "version": PROFILE_VERSION,
        "server": {
            "name": spec.name,
            "threads": spec.threads,
            "memory": spec.memory,
            "slowdown": spec.slowdown,
            "x_opt": spec.x_opt,
            "x_max": spec.x_max,
            "gpu": spec.gpu,
        },
        "machine": {k: machine.get(k) for k in MACHINE_KEYS},
        "recon": {"preset": preset or "default", "config_key": config.key()},
        "backend": {"asked": backend, "resolved": resolved_backend},
        "scene": scene,
        "plan": {
            "ratios": [float(r) for r in ratios],
            "ref_ratio": float(ref_ratio),
            "xs": [int(x) for x in xs],
            "repeats": int(repeats),
            "load": {str(k): int(v) for k, v in sorted((load or {}).items())},
        },
    }


def cache_key(fields: dict[str, Any]) -> str:
    return hashlib.sha1(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


def _server_model(entry: dict[str, Any]) -> ServerModel:
    """The profile of a measured (or cached) record, with what was timed."""
    s = entry["samples"]
    return ServerModel(
        name=entry["server"],
        h=triple(entry["h"]),
        o_norm=float(entry["o_norm"]),
        g=triple(entry["g"]),
        x_opt=int(entry["x_opt"]),
        x_max=int(entry["x_max"]),
        source=str(entry.get("cache_file", "")),
        ratios=tuple(entry["ratios"]),
        times_s=tuple(s["one_task_s"][_k(r)] for r in entry["ratios"]),
        xs=tuple(entry["xs"]),
        totals_s=tuple(s["concurrent_s"][str(x)] for x in entry["xs"]),
        ref_ratio=float(entry["ref_ratio"]),
    )


def _machine_text(m: dict[str, Any]) -> str:
    return f"{m.get('hostname')} ({m.get('cpu_model')}, {m.get('usable_cpus')}/{m.get('cpu_count')} cpus)"


# Fields of a server's record stored in its cache file (the rest say where this call got it).
_STORED = (
    "server",
    "key",
    "measured_at",
    "measured_by_session",
    "measured_session_path",
    "measured_in_s",
    "ratios",
    "ref_ratio",
    "xs",
    "repeats",
    "rounds",
    "samples",
    "runs",
    "h",
    "g",
    "o_norm",
    "x_opt",
    "x_max",
    "suggested_x_opt",
    "suggested_x_max",
    "loaded_with",
    "machine",
    "key_fields",
)


def _cache_text(entry: dict[str, Any]) -> str:
    head = profile_toml(
        _server_model(entry),
        entry["measured_by_session"],
        machine=_machine_text(entry["machine"]),
        by="edgerecon.cluster.server_profiles (cached)",
    )
    stored = {k: entry[k] for k in _STORED}
    return (
        head
        + "\n[cache]\n"
        + f"key = {json.dumps(entry['key'])}\n"
        + f"version = {PROFILE_VERSION}\n"
        + f"entry_json = {json.dumps(json.dumps(stored, sort_keys=True))}\n"
    )


def _read_cache(path: Path, name: str, key: str) -> dict[str, Any] | None:
    """The stored record of ``name`` in ``path`` when it holds ``key``; None when absent; a corrupt or
    foreign file is ignored with a warning (and then measured again and overwritten)."""
    import tomllib

    from .inventory import load_profile

    if not path.is_file():
        return None
    try:
        data = tomllib.loads(path.read_text())
        c = data["cache"]
        if c.get("key") != key or c.get("version") != PROFILE_VERSION:
            raise ValueError(f"key {c.get('key')!r} version {c.get('version')!r}, expected {key!r}")
        entry = json.loads(c["entry_json"])
        prof = load_profile(path, name)  # what the inventory would read must agree with the record
        if entry.get("server") != name or [list(prof.h), list(prof.g)] != [entry["h"], entry["g"]]:
            raise ValueError("its [[servers]] entry and its record disagree")
        missing = [k for k in _STORED if k not in entry]
        if missing:
            raise ValueError(f"its record lacks {missing}")
        if not all(map(_finite, [*entry["h"], *entry["g"], entry["o_norm"]])):
            raise ValueError("non-finite fit")
        return entry
    except Exception as exc:  # any unreadable cache is re-measured, never fatal
        logger.warning(
            "ignoring the corrupt profile cache %s of %s (%s: %s); measuring again",
            path,
            name,
            type(exc).__name__,
            exc,
        )
        return None


def _finite(v: Any) -> bool:
    import math

    return isinstance(v, int | float) and math.isfinite(v)


# --------------------------------------------------------------------------- measuring
def _k(r: float) -> str:
    return f"{float(r):g}"


def _overlap(runs: list[dict[str, Any]]) -> int:
    """The most of these runs that were executing at one moment (from their start/end)."""
    return max(sum(1 for o in runs if o["start"] <= s["start"] < o["end"]) for s in runs)


def _servers_workers(client: Client, inv: Inventory) -> dict[str, list[str]]:
    """Server name -> addresses of the live workers that offer its tag."""
    out: dict[str, list[str]] = {}
    workers = client.scheduler_info(n_workers=-1)["workers"]
    for spec in inv.servers:
        out[spec.name] = [a for a, w in workers.items() if (w.get("resources") or {}).get(spec.tag, 0) >= 1]
    return out


class _Failed(Exception):
    pass


def _gather(client: Client, futs: list[Future[Any]], timeout_s: float, what: str) -> list[dict[str, Any]]:
    """Wait for ``futs`` (at most ``timeout_s``); their timed_call outputs, each an ok reconstruction."""
    from distributed import wait

    try:
        wait(futs, timeout=timeout_s)
    except TimeoutError:
        for f in futs:
            f.cancel()
        raise _Failed(f"{what}: not done after {timeout_s:.0f} s") from None
    outs = []
    for f in futs:
        if f.status != "finished":
            raise _Failed(f"{what}: {type(f.exception()).__name__}: {f.exception()}")
        out = transfer.unwrap(f.result())
        rec = out["value"]
        if rec.get("status") != "ok":
            raise _Failed(
                f"{what}: task {rec.get('timestamp')} at r={rec.get('r')} failed: {rec.get('reason')}"
            )
        if rec.get("reused"):
            raise _Failed(f"{what}: task {rec.get('timestamp')} at r={rec.get('r')} was reused, not run")
        outs.append(out)
    return outs


def _submit(client: Client, name: str, args: tuple[Any, ...], n: int = 0, step: str = "") -> Future[Any]:
    # A server with its own disk gets the task's frames (cluster.transfer); its scratch folder is its own.
    own = transfer.own_call(client, name, work.reconstruct, args)
    fn: Callable[..., Any] = timed_call if own else _fresh_timed
    call_args = (own[0], *own[1]) if own else args
    if step:  # start with the step's other batches (`_at_once`)
        fn, call_args = _at_once, (step, name, fn, *call_args)
    return client.submit(
        fn,
        *call_args,
        resources={tags.server_tag(name): tags.UNITS_PER_TASK},
        pure=False,
        key=f"profile-{name}-{n}-{uuid.uuid4().hex}",
    )


def _span_of(outs: list[dict[str, Any]]) -> float:
    return max(o["end"] for o in outs) - min(o["start"] for o in outs)


def _measure(
    client: Client,
    specs: list[ServerSpec],
    fillers: dict[str, list[int]],
    args: Callable[[str, int, float], tuple[Any, ...]],
    ratios: list[float],
    ref: float,
    xs: dict[str, list[int]],
    timestamps: list[int],
    repeats: int,
    budget_s: float | None,
    timeout_s: float,
    say: Progress,
) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """Time O(r) and P(x) of every server of ``specs`` (warmed already) *under the flow's load*: each step
    gives every live server work at once, as an epoch does (Sec. 4.3's curves are then the times the
    flow sees, not an idle box's). A step is one task at r on every server (O(r), for each r of
    ``ratios``), or the j-th count of each server's ``xs`` at ``ref`` (P(x)); the servers of ``fillers``
    (name -> its counts; cached profiles) run the same steps untimed, so they load the box too. Up to
    ``repeats`` rounds, but no further round once one more would end past ``budget_s`` (None: no limit).
    Returns per measured server its samples, rounds and raw runs, and per failed server why."""
    one: dict[str, dict[str, list[float]]] = {s.name: {_k(r): [] for r in ratios} for s in specs}
    delay: dict[str, dict[str, list[float]]] = {s.name: {_k(r): [] for r in ratios} for s in specs}
    conc: dict[str, dict[str, list[float]]] = {s.name: {str(x): [] for x in xs[s.name]} for s in specs}
    overlap: dict[str, dict[str, list[int]]] = {s.name: {str(x): [] for x in xs[s.name]} for s in specs}
    loaded: dict[str, list[float]] = {s.name: [] for s in specs}  # per step, `_loaded_share`
    failed: dict[str, str] = {}
    steps = len(next(iter(xs.values()))) if xs else 0
    t0 = time.perf_counter()
    for i in range(repeats):  # repeats interleaved over ratios and counts: drift hits all alike
        spent = time.perf_counter() - t0
        if i and budget_s is not None and spent * (i + 1) / i > budget_s:
            say(f"profile: {i} of {repeats} rounds under load ({spent:.1f} s; budget {budget_s:g} s)")
            break
        for r in ratios:
            counts = {s.name: 1 for s in specs if s.name not in failed} | dict.fromkeys(fillers, 1)
            got, spans = _loaded_step(
                client, counts, fillers, args, r, timestamps, timeout_s, f"one task at r={r:g}"
            )
            for name, outs in _timed(got, spans, failed, loaded):
                one[name][_k(r)].append(outs[0]["end"] - outs[0]["start"])
                delay[name][_k(r)].append(outs[0]["emulated_delay_s"])
        for j in range(steps):
            counts = {s.name: xs[s.name][j] for s in specs if s.name not in failed}
            counts |= {n: c[j % len(c)] for n, c in fillers.items()}
            got, spans = _loaded_step(
                client, counts, fillers, args, ref, timestamps, timeout_s, f"x tasks at r={ref:g}"
            )
            for name, outs in _timed(got, spans, failed, loaded):
                x = str(xs[name][j])
                conc[name][x].append(_span_of(outs))
                overlap[name][x].append(_overlap(outs))
        if len(failed) == len(specs):
            break
    res: dict[str, dict[str, Any]] = {}
    for s in specs:
        if s.name in failed:
            continue
        samples = {
            "one_task_s": {k: statistics.median(v) for k, v in one[s.name].items()},
            "concurrent_s": {k: statistics.median(v) for k, v in conc[s.name].items()},
        }
        say(
            f"profile {s.name} (all servers busy): one task "
            + ", ".join(f"r={k} {v:.3f} s" for k, v in samples["one_task_s"].items())
            + f"; at r={ref:g} "
            + ", ".join(f"x={k} {v:.3f} s" for k, v in samples["concurrent_s"].items())
        )
        res[s.name] = {
            "samples": samples,
            "rounds": len(one[s.name][_k(ratios[0])]),
            "loaded_with": sorted(n for n in [*(p.name for p in specs), *fillers] if n != s.name),
            "runs": {
                "one_task_s": one[s.name],
                "emulated_delay_s": delay[s.name],
                "concurrent_s": conc[s.name],
                "concurrency": overlap[s.name],
                "loaded_share": loaded[s.name],
            },
        }
    return res, failed


def _timed(
    got: dict[str, list[dict[str, Any]] | str],
    spans: dict[str, tuple[float, float]],
    failed: dict[str, str],
    loaded: dict[str, list[float]],
) -> list[tuple[str, list[dict[str, Any]]]]:
    """The servers of one ``_loaded_step`` that ran (name, outputs), each step's ``_loaded_share``
    recorded in ``loaded``; a server that failed is recorded in ``failed`` (its first reason kept)."""
    ok = []
    for name, outs in got.items():
        if isinstance(outs, str):
            failed.setdefault(name, outs)
            continue
        loaded[name].append(_loaded_share(name, spans))
        ok.append((name, outs))
    return ok


def _loaded_step(
    client: Client,
    counts: dict[str, int],
    fillers: dict[str, list[int]],
    args: Callable[[str, int, float], tuple[Any, ...]],
    r: float,
    timestamps: list[int],
    timeout_s: float,
    what: str,
) -> tuple[dict[str, list[dict[str, Any]] | str], dict[str, tuple[float, float]]]:
    """Submit ``counts[name]`` tasks at ``r`` to every named server at once (each in its own scratch
    folder, so no two servers remove each other's outputs), started together: each batch's first task
    waits on a worker until every server's first task is on its worker (``_at_once``; a scheduler that
    hands one batch out late on a busy box would otherwise time a server alone). Per timed server (not in
    ``fillers``) its outputs, or why it failed, and per server that ran (fillers too) its (first start,
    last end). A filler's failure only costs the load it would have added."""
    from distributed import Event

    step = f"profile-step-{uuid.uuid4().hex}"
    futs = {
        name: [
            _submit(client, name, args(name, timestamps[i % len(timestamps)], r), i, step) for i in range(n)
        ]
        for name, n in counts.items()
        if n > 0
    }
    events = [Event(f"{step}-ready-{name}", client=client) for name in futs]
    go = Event(f"{step}-go", client=client)
    t_end = time.monotonic() + GO_WAIT_S
    try:
        for ev in events:  # every server's first task is on its worker (one that is not: `_gather` says why)
            ev.wait(timeout=max(0.0, t_end - time.monotonic()))
        go.set()
        out: dict[str, list[dict[str, Any]] | str] = {}
        spans: dict[str, tuple[float, float]] = {}
        for name, fs in futs.items():
            try:
                got = _gather(client, fs, timeout_s, f"{name} {what}")
            except _Failed as exc:
                if name not in fillers:
                    out[name] = str(exc)
                continue
            spans[name] = (min(o["start"] for o in got), max(o["end"] for o in got))
            if name not in fillers:
                out[name] = got
    finally:
        for ev in [*events, go]:  # the scheduler forgets a cleared event
            ev.clear()
    return out, spans


def _loaded_share(name: str, spans: dict[str, tuple[float, float]]) -> float:
    """The share of ``name``'s span during which another server's batch ran too (the longest overlap
    with one of them): 0 for a server timed alone."""
    s0, e0 = spans[name]
    best = max((min(e0, e) - max(s0, s) for n, (s, e) in spans.items() if n != name), default=0.0)
    return max(0.0, best) / (e0 - s0) if e0 > s0 else 0.0


def ensure_server_profiles(
    client: Client,
    inv: Inventory,
    session_path: str,
    out_dir: str,
    *,
    preset: str | None,
    backend: str,
    cache_dir: Path | None = None,
    ratios: Sequence[float] = DEFAULT_RATIOS,
    ref_ratio: float | None = None,
    repeats: int = DEFAULT_REPEATS,
    budget_s: float | None = DEFAULT_BUDGET_S,
    timeout_s: float = 300.0,
    progress: Progress | None = None,
    only: Sequence[str] | None = None,
) -> tuple[Inventory, dict[str, Any]]:
    """The inventory with every server's ``profile`` measured on its live worker (or read from the cache),
    and a JSON-able record of it for the report.

    ``only``: look up and measure these servers alone (a server that joined a running session,
    ``cluster.joiners``): the others keep their profiles and are not in the record; no filler runs, the
    session's own tasks on them are the load (the cache key still names them as the busy servers).

    ``ratios`` (>= 3 distinct, the largest 1) are the ratios of O(r); P(x) is timed at ``ref_ratio``
    (default the smallest of ``ratios``). Every step runs on all live servers at once (the module
    docstring). Each sample is the median of ``repeats`` rounds, fewer (at least one) where one more would
    take the timing past ``budget_s`` seconds per measured server (None: no limit).
    ``timeout_s`` bounds each wait. x_opt and x_max stay the inventory's (x_max is the worker's capacity);
    the measured choice is in the record. A server that cannot be profiled (no live worker, a failed or
    timed-out task, a fit that is not positive) keeps its inventory profile, with the reason in ``error``.

    The record: ``profiling_s`` (wall seconds this call spent measuring; 0.0 when every profile came from
    the cache), ``cache_dir``, ``measured``/``cached``/``failed`` (server names), and ``servers``: per name
    ``cached``, ``cache_file``, ``key``, ``key_fields``, ``error``, ``measured_at`` (UTC ISO),
    ``measured_by_session`` (name), ``measured_session_path``, ``measured_in_s``, ``machine`` (the
    worker's), ``ratios``, ``ref_ratio``, ``xs``, ``repeats``, ``rounds``, ``samples`` (``one_task_s``:
    r -> s of one task; ``concurrent_s``: x -> s of x tasks at ref_ratio, unscaled), ``runs`` (every
    round, with ``emulated_delay_s``, the observed ``concurrency`` and per step ``loaded_share``, the share
    of its span another server ran through), ``loaded_with`` (the servers busy meanwhile), ``h``, ``g``,
    ``o_norm``,
    ``x_opt``, ``x_max``, ``suggested_x_opt``, ``suggested_x_max`` (``tasks.measure.profile.choose_x``) and
    ``replaced`` (the inventory's profile that this one replaces)."""
    from edgerecon.tasks.capture.session import CaptureSession

    rs, ref = _plan(ratios, ref_ratio, repeats, preset)
    t0 = time.perf_counter()
    run = _Profiling(
        client,
        session_path,
        out_dir,
        preset,
        backend,
        rs,
        ref,
        repeats,
        budget_s,
        timeout_s,
        say=progress or (lambda msg: logger.info("%s", msg)),
        sess=CaptureSession.open(session_path),
        cache=Path(cache_dir) if cache_dir is not None else default_cache_dir(),
    )
    run.look_up(inv, only)
    if run.todo:
        run.measure_all()
    return run.result(inv, t0)


def _plan(
    ratios: Sequence[float], ref_ratio: float | None, repeats: int, preset: str | None
) -> tuple[list[float], float]:
    """The quantised ratios of O(r) and the ratio of P(x); a ValueError names an unusable argument."""
    from edgerecon.tasks.recon.reconstruct import RECON_PRESETS, quantise_ratio

    if preset is not None and preset not in RECON_PRESETS:
        raise ValueError(f"{preset=} but expected one of {sorted(RECON_PRESETS)}")
    rs = sorted({quantise_ratio(r) for r in ratios})
    if len(rs) < 3 or rs[-1] != 1.0:
        raise ValueError(f"{ratios=}: need at least 3 distinct ratios, the largest 1 (O(1) is measured)")
    ref = quantise_ratio(ref_ratio) if ref_ratio is not None else rs[0]
    if repeats < 1:
        raise ValueError(f"{repeats=} but expected >= 1")
    return rs, ref


_HOST = socket.gethostname().replace("-", "_")  # the scratch folders' <host>-<pid>-<hex>


def sweep_scratch(parent: Path) -> list[Path]:
    """Remove the scratch folders under ``parent`` (``out_dir/.profile-scratch``) that a profiling of this
    host left when its process was killed (its ``finally`` never ran): those whose pid no longer runs
    here. A live pid's folder, and another host's, are left. Returns what was removed."""
    removed = []
    for d in sorted(parent.glob(f"{_HOST}-*-*")) if parent.is_dir() else []:
        pid = d.name.split("-")[1]
        if not pid.isdigit() or _alive(int(pid)):
            continue
        shutil.rmtree(d, ignore_errors=True)
        if not d.exists():
            removed.append(d)
    if removed:
        logger.info("removed %d profiling scratch folder(s) of killed runs under %s", len(removed), parent)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _base_entry(spec: ServerSpec) -> dict[str, Any]:
    """The start of ``spec``'s record: not cached, no error, and the inventory profile it replaces."""
    return {
        "server": spec.name,
        "cached": False,
        "error": None,
        "replaced": {
            "h": list(spec.profile.h),
            "g": list(spec.profile.g),
            "o_norm": spec.profile.o_norm,
            "source": spec.profile.source,
        },
    }


def _write_cache(entry: dict[str, Any]) -> None:
    """Write a measured record to its cache file; a failure is logged and kept in ``cache_error``."""
    try:
        write_text_atomic(Path(entry["cache_file"]), _cache_text(entry))
    except OSError as exc:
        logger.warning("profile cache %s not written: %s", entry["cache_file"], exc)
        entry["cache_error"] = str(exc)


@dataclasses.dataclass
class _Profiling:
    """The state of one ``ensure_server_profiles``: its plan, and each server's record as it fills in."""

    client: Client
    session_path: str
    out_dir: str
    preset: str | None
    backend: str
    rs: list[float]
    ref: float
    repeats: int
    budget_s: float | None
    timeout_s: float
    say: Progress
    sess: CaptureSession
    cache: Path
    entries: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    todo: list[tuple[ServerSpec, dict[str, Any]]] = dataclasses.field(default_factory=list)

    def look_up(self, inv: Inventory, only: Sequence[str] | None = None) -> None:
        """Start every server's record (of ``only``'s, when given): no live worker (kept), cached, or to
        be measured (``todo``)."""
        scene = scene_size(self.sess)
        workers = _servers_workers(self.client, inv)
        mine = [s for s in inv.servers if only is None or s.name in only]
        addrs = sorted({a for s in mine for a in workers[s.name]})
        facts = self.client.run(_worker_facts, self.backend, workers=addrs) if addrs else {}
        for spec in mine:
            base = _base_entry(spec)
            if not workers[spec.name]:
                self.entries[spec.name] = {**base, "error": f"{NO_WORKER} offers {spec.tag}: profile kept"}
                continue
            load = {o.name: o.threads for o in inv.servers if o.name != spec.name and workers[o.name]}
            self._cached_or_planned(spec, base, facts[workers[spec.name][0]], scene, load)

    def _cached_or_planned(
        self,
        spec: ServerSpec,
        base: dict[str, Any],
        machine: dict[str, Any],
        scene: dict[str, Any],
        load: dict[str, int],
    ) -> None:
        """``spec``'s record from the cache file of its key, or its plan, added to ``todo``."""
        xs = plan_xs(spec.x_opt, spec.x_max)
        fields = cache_key_fields(
            spec,
            machine,
            preset=self.preset,
            backend=self.backend,
            resolved_backend=str(machine["backend"]),
            scene=scene,
            ratios=self.rs,
            ref_ratio=self.ref,
            xs=xs,
            repeats=self.repeats,
            load=load,
        )
        key = cache_key(fields)
        path = self.cache / f"{spec.name}-{key}.toml"
        hit = _read_cache(path, spec.name, key)
        if hit is not None:
            self.entries[spec.name] = {
                **base,
                **hit,
                "cached": True,
                "cache_file": str(path),
                "x_opt": spec.x_opt,
                "x_max": spec.x_max,
            }
            self.say(
                f"profile {spec.name}: cached {path} (measured {hit['measured_at']} by session "
                f"{hit['measured_by_session']!r})"
            )
            return
        self.entries[spec.name] = {
            **base,
            "key": key,
            "key_fields": fields,
            "machine": machine,
            "cache_file": str(path),
            "ratios": self.rs,
            "ref_ratio": self.ref,
            "xs": xs,
            "repeats": self.repeats,
        }
        self.todo.append((spec, self.entries[spec.name]))

    def measure_all(self) -> None:
        """Warm up, time (all live servers busy at once, as in an epoch), fit and cache every server of
        ``todo``, in a scratch folder removed after."""
        sweep_scratch(Path(self.out_dir) / SCRATCH)
        scratch = Path(self.out_dir) / SCRATCH / f"{_HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        scratch.mkdir(parents=True, exist_ok=True)

        def args(name: str, ts: int, r: float) -> tuple[Any, ...]:
            return (self.session_path, int(ts), float(r), str(scratch / name), self.backend, self.preset)

        stamps = list(self.sess.timestamps)
        pool = stamps[1:] or stamps  # the timed runs; stamps[0] warms
        # The cached servers with a live worker load the box while the others are timed.
        fillers = {
            name: plan_xs(e["x_opt"], e["x_max"])
            for name, e in self.entries.items()
            if e["cached"] and not e["error"]
        }
        try:
            self._warm_up(args, stamps[0], fillers)
            self._measure_servers(args, pool, fillers)
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
            with contextlib.suppress(OSError):  # only when empty: another profiling may be using it
                scratch.parent.rmdir()

    def _warm_up(
        self, args: Callable[[str, int, float], tuple[Any, ...]], stamp: int, fillers: dict[str, list[int]]
    ) -> None:
        """One untimed task per ratio on every server of ``todo`` (and every filler), each in its own
        scratch folder; a failure is the server's ``error`` (a filler's is ignored). The first server
        warms alone, then the others at once: with a shared background folder
        ($EDGERECON_BACKGROUND_DIR) the first builds each ratio's background and the others read it."""
        warm_rs = sorted({*self.rs, self.ref})
        names = [spec.name for spec, _ in self.todo] + list(fillers)
        entries = {spec.name: entry for spec, entry in self.todo}
        for group in (names[:1], names[1:]):
            futs = {n: [_submit(self.client, n, args(n, stamp, r)) for r in warm_rs] for n in group}
            for n in group:
                try:
                    _gather(self.client, futs[n], self.timeout_s, f"{n} warm-up")
                except _Failed as exc:
                    if n in entries:
                        entries[n]["error"] = str(exc)

    def _measure_servers(
        self,
        args: Callable[[str, int, float], tuple[Any, ...]],
        pool: list[int],
        fillers: dict[str, list[int]],
    ) -> None:
        """Time and fit every warmed server of ``todo`` into its entry and cache it (or record why it
        failed)."""
        from edgerecon.models.errors import EdgereconError

        live = [(spec, e) for spec, e in self.todo if not e["error"]]
        if not live:
            return
        t_s = time.perf_counter()
        got, failed = _measure(
            self.client,
            [spec for spec, _ in live],
            fillers,
            args,
            self.rs,
            self.ref,
            {spec.name: e["xs"] for spec, e in live},
            pool,
            self.repeats,
            None if self.budget_s is None else self.budget_s * len(live),
            self.timeout_s,
            self.say,
        )
        for spec, entry in live:
            if spec.name in failed:
                entry["error"] = f"_Failed: {failed[spec.name]}"
                continue
            s = got[spec.name]["samples"]
            try:
                fit = fit_profile(
                    self.rs,
                    [s["one_task_s"][_k(r)] for r in self.rs],
                    entry["xs"],
                    [s["concurrent_s"][str(x)] for x in entry["xs"]],
                    self.ref,
                    monotone=True,
                )
            except (EdgereconError, ValueError, RuntimeError) as exc:
                entry["error"] = f"{type(exc).__name__}: {exc}"
                continue
            self._record(spec, entry, got[spec.name], fit, t_s)

    def _record(
        self,
        spec: ServerSpec,
        entry: dict[str, Any],
        got: dict[str, Any],
        fit: tuple[Triple, float, Triple, tuple[int, int]],
        t_s: float,
    ) -> None:
        """Put the timed runs ``got`` and their ``fit`` (begun at ``t_s``) in ``entry``, and cache it."""
        h, o_norm, g, (sx_opt, sx_max) = fit
        entry.update(
            got,
            h=list(h),
            g=list(g),
            o_norm=o_norm,
            x_opt=spec.x_opt,
            x_max=spec.x_max,
            suggested_x_opt=sx_opt,
            suggested_x_max=sx_max,
            measured_at=datetime.now(UTC).isoformat(timespec="seconds"),
            measured_by_session=self.sess.name,
            measured_session_path=str(self.session_path),
            measured_in_s=time.perf_counter() - t_s,
        )
        _write_cache(entry)
        self.say(
            f"profile {spec.name}: h = {[round(v, 4) for v in h]}, o_norm = {o_norm:.3f} s, "
            f"g = {[round(v, 4) for v in g]}"
        )

    def result(self, inv: Inventory, t0: float) -> tuple[Inventory, dict[str, Any]]:
        """The inventory with the profiled servers' profiles replaced, and the record (since ``t0``)."""
        servers = []
        for spec in inv.servers:
            e = self.entries.get(spec.name)
            if e is None:  # not asked for (``only``): as it was
                servers.append(spec)
                continue
            if e["error"]:
                logger.warning(
                    "server %s not profiled (%s): keeping %s", spec.name, e["error"], spec.profile.source
                )
                e["cached"] = False
                servers.append(spec)
                continue
            servers.append(dataclasses.replace(spec, profile=_server_model(e)))
        record = {
            "profiling_s": time.perf_counter() - t0 if self.todo else 0.0,
            "cache_dir": str(self.cache),
            "measured": [s.name for s, e in self.todo if not e["error"]],
            "cached": [n for n, e in self.entries.items() if e["cached"]],
            "failed": [n for n, e in self.entries.items() if e["error"]],
            "servers": self.entries,
        }
        return dataclasses.replace(inv, servers=tuple(servers)), record


def profiles_toml(record: dict[str, Any], session_name: str = "") -> str:
    """The measured servers of a ``ensure_server_profiles`` record as one profile TOML (``[[servers]]``
    per server, the format the inventory's ``profile =`` reads)."""
    parts = []
    for e in record["servers"].values():
        if not e.get("error"):
            parts.append(
                profile_toml(
                    _server_model(e),
                    session_name or e["measured_by_session"],
                    machine=_machine_text(e["machine"]),
                    by="edgerecon.cluster.server_profiles",
                )
            )
    return "\n".join(parts)
