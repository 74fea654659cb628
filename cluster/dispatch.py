"""Submitting pinned work to the cluster and waiting for it, never without a timeout.

A task pinned to a resource that no live worker offers waits forever (dask/dask#9587), and the tasks of
a worker that disappears stay in ``no-worker`` (dask/distributed#7346). ``run_placements`` therefore
waits in short polls, checks which tags the live workers still offer, and hands orphaned tasks to a
``replan`` callback (the flows call the controller's P4 over the live servers) instead of hanging.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import tarfile
import time
import weakref
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from . import tags, transfer
from .plan import Placement, live_servers, placements, unplaceable

if TYPE_CHECKING:
    from distributed import Client, Future

logger = logging.getLogger(__name__)


# Where and when a call ran, of what `timed_call` returns: what a task's record keeps of it.
RUN_KEYS = ("server", "worker", "start", "end", "compute_s", "emulated_delay_s")


def timed_call(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> dict[str, Any]:
    """Run ``fn(*args, **kwargs)`` on a worker; return its value with where and when it ran.

    Returns ``{"value", "worker", "server", "host", "pid", "start", "end", "compute_s",
    "emulated_delay_s"}`` (epoch seconds). A worker whose environment sets ``EDGERECON_SLOWDOWN`` = s > 1
    (the embedded cluster's emulation of a slower server) sleeps (s - 1) x the compute time afterwards.
    ``start`` is the wall clock (a time other processes can compare); the durations and ``end`` - ``start``
    are measured on ``time.perf_counter()``, so a wall-clock step during the call changes neither.
    """
    start, t0 = time.time(), time.perf_counter()
    value = fn(*args, **kwargs)
    compute = time.perf_counter() - t0
    slowdown = float(os.environ.get("EDGERECON_SLOWDOWN", "1") or 1)
    delay = max(0.0, (slowdown - 1.0) * compute)
    if delay > 0:
        time.sleep(delay)
    try:
        from distributed import get_worker

        worker = str(get_worker().name)
    except ValueError:  # not on a worker (direct call): say so rather than guess
        worker = "local"
    return {
        "value": value,
        "worker": worker,
        "server": os.environ.get("EDGERECON_SERVER", worker),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "start": start,
        "end": start + (time.perf_counter() - t0),
        "compute_s": compute,
        "emulated_delay_s": delay,
    }


def offered_resources(client: Client) -> dict[str, float]:
    """Total quantity of each resource tag over the live workers (tag -> units)."""
    return _offered(client.scheduler_info(n_workers=-1)["workers"])


def _offered(workers: Mapping[str, Any]) -> dict[str, float]:
    out: dict[str, float] = {}
    for w in workers.values():
        for tag, q in (w.get("resources") or {}).items():
            out[tag] = out.get(tag, 0.0) + float(q)
    return out


# Per client, what decides which live servers may be given work now (``cluster.joiners``: a server that
# joined a running session only once it is profiled). Weak keys: it goes with the session's client.
Admission = Callable[[dict[str, Any]], list[str]]
ADMISSION: weakref.WeakKeyDictionary[Client, Admission] = weakref.WeakKeyDictionary()


def admitted_workers(client: Client, server: str) -> frozenset[str] | None:
    """The worker addresses ``client``'s admission lets run ``server``'s tasks (``cluster.joiners``: those
    profiled), or None without an admission (any worker offering the tag may)."""
    admit = ADMISSION.get(client)
    of = getattr(admit, "admitted_workers", None)
    return of(server) if of is not None else None


def live_server_names(client: Client) -> list[str]:
    """The reconstruction servers some live worker of ``client``'s cluster serves, less those its
    admission (``ADMISSION``, when one is installed) holds back; what the flow's P4 and re-plans use."""
    workers = client.scheduler_info(n_workers=-1)["workers"]
    admit = ADMISSION.get(client)
    return admit(workers) if admit is not None else live_servers(_offered(workers))


def wait_for_workers(client: Client, names: Sequence[str], timeout_s: float = 60.0) -> None:
    """Block until the servers ``names`` (``dd`` = the DD worker) are offered, else TimeoutError."""
    deadline = time.monotonic() + timeout_s
    want = {tags.DD_TAG if n == tags.DD_TAG else tags.server_tag(n) for n in names}
    while True:
        have = offered_resources(client)
        missing = [t for t in want if have.get(t, 0) < 1]
        if not missing:
            return
        if time.monotonic() > deadline:
            raise TimeoutError(
                f"after {timeout_s:.0f} s no live worker offers {missing} (have {sorted(have)})"
            )
        time.sleep(0.2)


@dataclass
class DispatchResult:
    """What ``run_placements`` did: results by timestamp, final placements and every re-plan."""

    results: dict[int, dict[str, Any]] = field(default_factory=dict)
    placements: list[Placement] = field(default_factory=list)
    replans: list[dict[str, Any]] = field(default_factory=list)
    # Workers found paused for memory (``paused_workers``), once each, with when their tasks were moved.
    paused: list[dict[str, Any]] = field(default_factory=list)


Replan = Callable[[list[str], list[int]], Mapping[str, int]]
# What ``run_placements`` runs for a timestamp: (fn, args, kwargs).
TaskCall = Callable[[int], tuple[Callable[..., Any], tuple[Any, ...], dict[str, Any]]]


def run_placements(
    client: Client,
    call: TaskCall,
    pl: Sequence[Placement],
    replan: Replan,
    *,
    timeout_s: float = 3600.0,
    poll_s: float = 1.0,
    max_replans: int = 3,
    pause_grace_s: float | None = None,
) -> DispatchResult:
    """Submit every placement with its restriction, wait for all, re-plan orphans over the live servers.

    ``call(ts)`` gives ``(fn, args, kwargs)`` of task ``ts``; it runs through ``timed_call``.
    ``replan(live_servers, timestamps)`` returns a new x (server -> count) for orphaned tasks. Raises
    TimeoutError after ``timeout_s`` in total, RuntimeError when no server is left or re-plans run out.
    The tasks waiting on a worker paused for memory longer than ``pause_grace_s`` (``PAUSE_GRACE_S``) are
    re-planned over the others (``DispatchResult.paused`` names it).
    """
    run = _Dispatch(client, call, replan, max_replans, time.monotonic() + timeout_s, timeout_s)
    run.pause_grace_s = PAUSE_GRACE_S if pause_grace_s is None else pause_grace_s
    pending = list(pl)
    while pending or run.futures:
        if pending:
            run.submit(run.placeable(pending))
            pending = []
        polled_out = run.wait(poll_s)
        run.collect()
        if polled_out and run.futures:
            pending = run.take_back_lost() + run.take_back_paused()
    return run.out


@dataclass
class _Dispatch:
    """The state of one ``run_placements``: its futures (future -> placement) and what it did so far."""

    client: Client
    call: TaskCall
    replan: Replan
    max_replans: int
    deadline: float
    timeout_s: float
    futures: dict[Future[Any], Placement] = field(default_factory=dict)
    # future -> the admitted worker addresses it is pinned to (``admitted_workers``), where an admission is
    # installed: a worker that joins later serves the same tag but may not run it before it is admitted
    pinned: dict[Future[Any], frozenset[str]] = field(default_factory=dict)
    out: DispatchResult = field(default_factory=DispatchResult)
    paused_since: dict[str, float] = field(default_factory=dict)  # worker name -> time.monotonic()
    pause_grace_s: float = 10.0

    def placeable(self, pending: list[Placement]) -> list[Placement]:
        """``pending`` with the tasks that no live worker can run re-planned over the live servers."""
        orphans = unplaceable(pending, offered_resources(self.client))
        orphans += [
            p for p in pending if p not in orphans and admitted_workers(self.client, p.server) == frozenset()
        ]
        if not orphans:
            return pending
        return [p for p in pending if p not in orphans] + self._replan(orphans)

    def submit(self, pending: list[Placement]) -> None:
        for p in pending:
            fn, args, kwargs = self.call(p.timestamp)
            fn, args = transfer.own_call(self.client, p.server, fn, args) or (fn, args)  # own storage
            key = f"recon-{p.timestamp}-{p.server}-{len(self.out.replans)}-{time.time_ns()}"
            pin = admitted_workers(self.client, p.server)
            fut = self.client.submit(
                timed_call,
                fn,
                *args,
                resources=p.resources,
                workers=sorted(pin) if pin else None,
                allow_other_workers=False,
                pure=False,
                key=key,
                **kwargs,
            )
            self.futures[fut] = p
            if pin:
                self.pinned[fut] = pin
            self.out.placements.append(p)

    def wait(self, poll_s: float) -> bool:
        """Wait one poll for every future; True when some are still running after it. TimeoutError
        (every future cancelled) once the deadline has passed."""
        from distributed import wait

        left = self.deadline - time.monotonic()
        if left <= 0:
            names = sorted(p.timestamp for p in self.futures.values())
            for f in self.futures:
                f.cancel()
            raise TimeoutError(f"tasks {names} not done after {self.timeout_s:.0f} s")
        try:  # all done within the poll: one wait, no resource check (the common case)
            wait(list(self.futures), timeout=min(poll_s, left), return_when="ALL_COMPLETED")
            return False
        except TimeoutError:  # distributed raises instead of returning the partial split
            return True

    def collect(self) -> None:
        """Move the finished futures' values (or errors) into the results."""
        done = [f for f in self.futures if f.done()]
        ok = [f for f in done if f.status == "finished"]
        for f in done:
            self.pinned.pop(f, None)
        for f, value in zip(ok, self.client.gather(ok) if ok else [], strict=True):
            p = self.futures.pop(f)
            try:  # a server with its own storage returned its task folder: published under --out here
                self.out.results[p.timestamp] = transfer.unwrap(value)
            except (OSError, tarfile.TarError, ValueError) as err:
                self.out.results[p.timestamp] = {**value, "value": None, "error": f"publishing: {err}"}
        for f in [f for f in done if f in self.futures]:
            p, exc = self.futures.pop(f), f.exception()
            self.out.results[p.timestamp] = {
                "value": None,
                "error": f"{type(exc).__name__}: {exc}",
                "server": p.server,
                "worker": None,
            }

    def take_back_lost(self) -> list[Placement]:
        """The re-planned placements of the tasks whose server's tag vanished (worker lost), or whose
        admitted workers all left (a replacement that joined is not admitted yet): they would sit in
        no-worker forever, so they are cancelled and taken back."""
        workers = self.client.scheduler_info(n_workers=-1)["workers"]
        offered = _offered(workers)
        lost = [
            (f, p)
            for f, p in self.futures.items()
            if offered.get(p.tag, 0) < tags.UNITS_PER_TASK
            or (f in self.pinned and not self.pinned[f] & set(workers))
        ]
        for f, _p in lost:
            f.cancel()
            self.futures.pop(f)
            self.pinned.pop(f, None)
        return self._replan([p for _, p in lost]) if lost else []

    def take_back_paused(self) -> list[Placement]:
        """The re-planned placements of the tasks pinned to a server whose worker has stayed paused for
        memory ``pause_grace_s`` (distributed pauses it above 80 % of its limit: it takes no new task and
        the session would stall): reported once (``DispatchResult.paused``, a warning with the numbers and
        the setting to raise), cancelled and re-planned over the servers that are not paused."""
        now = time.monotonic()
        paused = paused_workers(self.client)
        for name in list(self.paused_since):
            if name not in paused:
                del self.paused_since[name]
        moved: list[tuple[Future[Any], Placement]] = []
        for name, info in paused.items():
            since = self.paused_since.setdefault(name, now)
            if now - since < self.pause_grace_s:
                continue
            running = executing_keys(self.client, info["address"])  # they may still end well: kept
            mine = [(f, p) for f, p in self.futures.items() if p.server == name and f.key not in running]
            if not mine:
                continue
            logger.warning(
                "%s: its tasks %s go to the other servers", info["advice"], [p.timestamp for _, p in mine]
            )
            self.out.paused.append({**info, "timestamps": [p.timestamp for _, p in mine]})
            moved += mine
        for f, _p in moved:
            f.cancel()
            self.futures.pop(f)
        if not moved:
            return []
        return _replan(
            self.client, [p for _, p in moved], self.replan, self.out, self.max_replans, set(paused)
        )

    def _replan(self, orphans: list[Placement]) -> list[Placement]:
        return _replan(self.client, orphans, self.replan, self.out, self.max_replans)


PAUSE_GRACE_S = 10.0  # a worker paused this long for memory has its pending tasks moved to the others


def paused_workers(client: Client) -> dict[str, dict[str, Any]]:
    """The workers paused for memory now (distributed's pause above ``distributed.worker.memory.pause``,
    80 % of the limit), by name: their memory, limit and the advice (``memory_advice``'s setting)."""
    out = {}
    for addr, w in client.scheduler_info(n_workers=-1)["workers"].items():
        if w.get("status") != "paused":
            continue
        name = str(w.get("name"))
        rss = float((w.get("metrics") or {}).get("memory") or 0.0)
        limit = w.get("memory_limit") or None
        gib = 1024**3
        have = f"{rss / gib:.2f} GiB of its {limit / gib:.2f} GiB limit" if limit else f"{rss / gib:.2f} GiB"
        out[name] = {
            "worker": name,
            "address": addr,
            "cause": "memory",
            "memory_bytes": rss,
            "limit_bytes": limit,
            "advice": f"worker {name} paused for memory ({have}): raise `memory` of [[servers]] entry "
            f"{name!r} in the inventory, or give its tasks a smaller ratio r",
        }
    return out


def _executing(dask_worker: Any) -> list[str]:
    return [str(ts.key) for ts in dask_worker.state.executing]


def executing_keys(client: Client, address: str) -> set[str]:
    """The keys the worker at ``address`` is executing now (empty when it does not answer)."""
    try:
        return set(client.run(_executing, workers=[address]).get(address) or [])
    except Exception:  # gone meanwhile: nothing of its runs
        return set()


def _replan(
    client: Client,
    orphans: list[Placement],
    replan: Replan,
    out: DispatchResult,
    max_replans: int,
    exclude: set[str] | None = None,
) -> list[Placement]:
    if len(out.replans) >= max_replans:
        raise RuntimeError(
            f"tasks {[p.timestamp for p in orphans]} still have no server after {max_replans} re-plans"
        )
    live = [s for s in live_server_names(client) if s not in (exclude or set())]
    if not live:
        raise RuntimeError(f"no live reconstruction server for tasks {[p.timestamp for p in orphans]}")
    ts = [p.timestamp for p in orphans]
    x = {k: int(v) for k, v in replan(live, ts).items() if int(v) > 0}
    new = placements(x, ts)
    if unplaceable(new, offered_resources(client)):
        raise RuntimeError(f"re-plan {x} for tasks {ts} still names a server no live worker offers ({live})")
    logger.warning("re-planned tasks %s from %s to %s", ts, sorted({p.server for p in orphans}), x)
    out.replans.append({"timestamps": ts, "from": sorted({p.server for p in orphans}), "x": x, "live": live})
    return new


def submit_dd(client: Client, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Future[Any]:
    """Submit one difference-detector window to the DD worker; returns the future of ``timed_call``."""
    return client.submit(timed_call, fn, *args, resources=tags.dd_restriction(), pure=False, **kwargs)


# The event each worker logs as it starts (``cluster.warmup.WarmUp.setup``): {"address", "name"}. The
# scheduler forgets a dead worker's name with it; the event log keeps it, restarts included.
WORKER_EVENT = "edgerecon-worker"


def worker_names(client: Client) -> dict[str, str]:
    """Address -> name of the live workers and of every worker that logged ``WORKER_EVENT`` (dead and
    restarted ones included: a restarted worker has a new address and the same name)."""
    logged = {
        str(m["address"]): str(m["name"])
        for _, m in client.get_events(WORKER_EVENT)
        if isinstance(m, dict) and m.get("address") and m.get("name")
    }
    live = {a: str(w.get("name", a)) for a, w in client.scheduler_info(n_workers=-1)["workers"].items()}
    return {**logged, **live}


MEMORY_EVENT = "worker-restart-memory"  # the nanny's event when it terminates a worker over its memory limit


def worker_deaths(
    client: Client, since: float, names: Mapping[str, str] | None = None
) -> list[dict[str, Any]]:
    """Workers the scheduler removed unexpectedly after epoch-seconds ``since`` (a crash, a signal, the
    nanny's memory-limit restart, a lost connection): one dict each with when, which worker by name
    (``worker_names``, and ``names``: address -> name seen earlier; the address where neither knows it),
    distributed's own cause (its ``stimulus_id``), the tasks it held and,
    where the nanny terminated it over its memory limit (its ``worker-restart-memory`` event), ``memory``
    with the process's RSS, the limit and what to change. A worker closed on purpose (``expected``) is
    not a death."""
    names = {**worker_names(client), **(names or {})}
    live = client.scheduler_info(n_workers=-1)["workers"]
    # By name: a restarted worker has a new address and the same name and limit.
    limits = {str(w.get("name", a)): w.get("memory_limit") for a, w in live.items()}
    memory = [(ts, m) for ts, m in client.get_events(MEMORY_EVENT) if ts >= since and isinstance(m, dict)]
    out = []
    for ts, msg in client.get_events("all"):
        if ts < since or not isinstance(msg, dict) or msg.get("action") != "remove-worker":
            continue
        if msg.get("expected"):
            continue
        addr = str(msg.get("worker"))
        name = names.get(addr, addr)
        death: dict[str, Any] = {
            "time": ts,
            "worker": name,
            "address": addr,
            "cause": str(msg.get("stimulus_id", "")),
            "processing_tasks": [str(k) for k in msg.get("processing-tasks", [])],
        }
        mem = [m for t, m in memory if str(m.get("worker")) == addr and t <= ts + 1.0]
        if mem:
            rss = float(mem[-1].get("rss") or 0)
            limit = limits.get(name)
            death["cause"] = "memory"
            death["memory"] = {
                "rss_bytes": rss,
                "limit_bytes": limit,
                "advice": memory_advice(name, rss, limit),
            }
        out.append(death)
    return out


def memory_advice(worker: str, rss: float, limit: float | None) -> str:
    """The sentence that says a worker ran out of its memory limit and how to size it."""
    gib = 1024**3
    have = "its limit" if not limit else f"its limit of {limit / gib:.2f} GiB"
    need = max(rss, limit or 0) * 1.5 / gib
    return (
        f"worker {worker} exceeded {have} (RSS {rss / gib:.2f} GiB) and was restarted by its nanny: "
        f"raise `memory` of [[servers]] or [dd] entry {worker!r} in the inventory (e.g. memory = "
        f'"{max(1, round(need + 0.49))}GiB"), or give the task a smaller ratio r'
    )


def memory_refusal(server: str, need: float, limit: float, what: str) -> str:
    """Why a task is refused before dispatch: it needs about ``need`` bytes (``what`` says of what) but
    ``server``'s worker may use ``limit``; and the inventory setting to raise."""
    gib = 1024**3
    return (
        f"refused before dispatch: the task needs about {what} but {server}'s worker may use "
        f"{limit / gib:.2f} GiB: raise `memory` of [[servers]] entry {server!r} in the inventory (e.g. "
        f'memory = "{max(1, math.ceil(need * 1.25 / gib))}GiB"), or run it at a smaller ratio r'
    )


def memory_cause(deaths: Sequence[Mapping[str, Any]], key_prefix: str) -> str | None:
    """The memory advice of a death whose worker held a task whose key starts with ``key_prefix``, or None."""
    for d in deaths:
        mem = d.get("memory")
        if mem and any(str(k).startswith(key_prefix) for k in d.get("processing_tasks", [])):
            return str(mem["advice"])
    return None


class DDWorkerLost(RuntimeError):
    """No live worker has offered the DD tag for longer than the flow waits for a replacement."""

    def __init__(self, workers: Sequence[str], waited_s: float, lost_since: float | None = None) -> None:
        self.workers, self.waited_s, self.lost_since = list(workers), waited_s, lost_since
        super().__init__(
            f"the DD worker {', '.join(self.workers) or '(unknown)'} was lost and no worker "
            f"offering the {tags.DD_TAG!r} resource joined within {waited_s:.0f} s: start one "
            f"(`edgerecon cluster worker --server <dd name>`), raise the wait "
            f"(dd_replacement_wait_s), or allow the DD in the flow process (dd_local_fallback)"
        )


def dd_workers(client: Client) -> dict[str, str]:
    """Address -> name of the live workers offering the DD tag."""
    return {
        a: str(w.get("name", a))
        for a, w in client.scheduler_info(n_workers=-1)["workers"].items()
        if float((w.get("resources") or {}).get(tags.DD_TAG, 0)) >= 1
    }


def dd_result(
    client: Client,
    fut: Future[Any],
    *,
    timeout_s: float,
    replacement_wait_s: float,
    poll_s: float = 0.5,
    log: logging.Logger | logging.LoggerAdapter[Any] | None = None,
    known: Sequence[str] = (),
    lost_since: float | None = None,
) -> Any:
    """The result of a DD-worker future, waiting at most ``timeout_s``. When no live worker offers the DD
    tag, say so at once (a warning naming the lost worker) and wait at most ``replacement_wait_s`` for
    one to join (a nanny's restart or a new worker: the scheduler then runs the task there); raise
    ``DDWorkerLost`` after that (its ``lost_since`` says since when), TimeoutError after ``timeout_s``.
    The task's own error is raised as is. ``known``: the DD worker names to quote when it was gone before
    this call (the inventory's). ``lost_since``: when (``time.monotonic()``) an earlier call found the DD
    worker lost: while none has joined, the wait counts from there (one wait per loss, not per call)."""
    log = log or logger
    deadline = time.monotonic() + timeout_s
    live0 = dd_workers(client)
    seen = live0 or {n: n for n in known}
    if live0:
        lost_since = None  # one joined since the earlier call found it lost
    elif lost_since is not None:
        log.warning(
            "DD worker %s still lost: %.0f s of the %.0f s wait for a replacement left",
            ", ".join(sorted(set(seen.values()))) or "(unknown)",
            max(0.0, replacement_wait_s - (time.monotonic() - lost_since)),
            replacement_wait_s,
        )
    while True:
        try:
            return fut.result(timeout=poll_s)
        except TimeoutError:
            pass
        now = time.monotonic()
        live = dd_workers(client)
        if live:
            if lost_since is not None:
                log.warning(
                    "DD worker %s joined after %.1f s: the DD goes on there",
                    ", ".join(live.values()),
                    now - lost_since,
                )
            seen, lost_since = live, None
        elif lost_since is None:
            lost_since = now
            log.warning(
                "DD worker %s lost (no live worker offers the %r resource): waiting up to %.0f s "
                "for a replacement",
                ", ".join(sorted(set(seen.values()))) or "(unknown)",
                tags.DD_TAG,
                replacement_wait_s,
            )
        elif now - lost_since > replacement_wait_s:
            fut.cancel()
            raise DDWorkerLost(sorted(set(seen.values())), now - lost_since, lost_since)
        if now > deadline:
            fut.cancel()
            raise TimeoutError(f"DD task {fut.key} not done after {timeout_s:.0f} s")
