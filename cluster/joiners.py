"""Servers that join a running session get no work before they are profiled (issue 25: "a server that
joins later is profiled before it gets work").

A session profiles its servers once, before its first epoch (``server_profiles.ensure_server_profiles``,
paper Sec. 4.3). A worker that serves an inventory server and was not there then (one started late, the
replacement of a lost server, possibly on another box with other cores) would be planned with the
inventory's guess of O_k(r), P_k(x). ``watch`` installs, for the session's client, an admission that
``dispatch.live_server_names`` (what the flow's P4 and its re-plans run over) consults: such a worker's
server is left out while its profile is measured on it, or read from the per-box cache when this machine
was profiled before, in a background thread; then the measured server is written into the session's
profile record (``late``), handed to ``on_profiled`` (the flow gives its controller the model) and
admitted.

Which workers count as profiled is by address: the ones live when ``watch`` starts (those the session's
profiling saw), then each one profiled here. A server whose profiling fails while its worker stays is
admitted with its inventory profile (logged and recorded, as the session's own profiling does); one whose
worker left again is profiled afresh when it comes back. When every live server is being profiled,
``live_server_names`` waits for them (at most ``ALONE_WAIT_S``) rather than answer none.
"""

from __future__ import annotations

import logging
import threading
import time
import weakref
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

from . import dispatch, tags
from .inventory import Inventory, ServerSpec
from .server_profiles import NO_WORKER

if TYPE_CHECKING:
    from distributed import Client

logger = logging.getLogger(__name__)

ALONE_WAIT_S = 600.0  # how long live_server_names waits when no live server is admitted yet
# ``profile(names)``: ``ensure_server_profiles(..., only=names)`` of the session (the inventory, record)
Profile = Callable[[Sequence[str]], tuple[Inventory, dict[str, Any]]]


def serving(workers: Mapping[str, Any]) -> dict[str, frozenset[str]]:
    """Server name -> the addresses of the live workers (``scheduler_info()["workers"]``) that offer
    its tag."""
    out: dict[str, set[str]] = {}
    for addr, w in workers.items():
        for tag, q in (w.get("resources") or {}).items():
            name = tags.server_of_tag(tag)
            if name is not None and float(q) >= tags.UNITS_PER_TASK:
                out.setdefault(name, set()).add(addr)
    return {n: frozenset(a) for n, a in out.items()}


@dataclass
class Joiners:
    """The admission of one session's client (``watch``): which workers are profiled, which are being."""

    client: weakref.ref[Client]
    profile: Profile
    record: dict[str, Any]
    on_profiled: Callable[[ServerSpec], bool]
    profiled: dict[str, frozenset[str]] = field(default_factory=dict)  # server -> addresses
    # Measured, not yet taken by ``on_profiled`` (no controller yet): handed over again at each call.
    undelivered: dict[str, tuple[ServerSpec, frozenset[str]]] = field(default_factory=dict)
    running: dict[str, threading.Thread] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, workers: Mapping[str, Any]) -> list[str]:
        """The live servers of ``workers`` that may get work now; starts profiling the others."""
        admitted = self._admit(workers)
        if admitted or not self.running:
            return admitted
        deadline = time.monotonic() + ALONE_WAIT_S
        with self.lock:
            threads = list(self.running.values())
        for t in threads:  # nothing else could take the work: wait for them
            t.join(timeout=max(0.0, deadline - time.monotonic()))
        client = self.client()
        if client is None:
            return []
        return self._admit(client.scheduler_info(n_workers=-1)["workers"])

    def admitted_workers(self, server: str) -> frozenset[str]:
        """The addresses of ``server``'s workers that are profiled (``dispatch`` pins its tasks to them)."""
        with self.lock:
            return self.profiled.get(server, frozenset())

    def _deliver(self, spec: ServerSpec) -> bool:
        """``on_profiled(spec)``, called without ``lock`` held (it takes the session's own lock)."""
        try:
            return bool(self.on_profiled(spec))
        except Exception as exc:  # handed over again at the next call
            logger.warning(
                "the profile of server %s was not taken: %s: %s", spec.name, type(exc).__name__, exc
            )
            return False

    def _admit(self, workers: Mapping[str, Any]) -> list[str]:
        with self.lock:
            pending = list(self.undelivered.items())
        taken = [name for name, (spec, _) in pending if self._deliver(spec)]
        out = []
        with self.lock:
            for name in taken:
                self.profiled[name] = self.undelivered.pop(name)[1]
            for name, addrs in sorted(serving(workers).items()):
                if name in self.undelivered:
                    continue
                if addrs <= self.profiled.get(name, frozenset()):
                    out.append(name)
                elif name not in self.running:
                    logger.info(
                        "server %s joined the session (%s): profiled before it gets work", name, addrs
                    )
                    t = threading.Thread(
                        target=self._profile, args=(name, addrs), name=f"profile-{name}", daemon=True
                    )
                    self.running[name] = t
                    t.start()
        return out

    def _profile(self, name: str, addrs: frozenset[str]) -> None:
        t0 = time.perf_counter()
        spec, entry, error = None, None, None
        try:
            inv, rec = self.profile([name])
            entry = rec["servers"][name]
            error = entry.get("error")
            spec = inv.server(name)
        except Exception as exc:  # a failed profiling must not drop the server for the whole session
            error = f"{type(exc).__name__}: {exc}"
        try:
            client = self.client()
            now = serving(client.scheduler_info(n_workers=-1)["workers"]) if client is not None else {}
        except Exception as exc:  # the session ended and closed its client meanwhile
            logger.debug("server %s: no cluster to admit it to (%s)", name, exc)
            now = {}
        still = bool(now.get(name, frozenset()) & addrs)
        late = {
            "server": name,
            "workers": sorted(addrs),
            "at": datetime.now(UTC).isoformat(timespec="seconds"),
            "at_s": time.time(),  # the clock of the task records' start and end: which came first
            "profiling_s": time.perf_counter() - t0,
            "cached": bool(entry and entry.get("cached")),
            "error": error,
            "still_live": still,
        }
        delivered = still and spec is not None and not error and self._deliver(spec)
        with self.lock:
            try:
                if not still:  # it left again: profiled afresh when it comes back
                    logger.warning("server %s left while it was profiled (%s)", name, error or "done")
                    return
                if error:
                    logger.warning("server %s not profiled (%s): its inventory profile is used", name, error)
                if entry is not None:  # the report's record: an existing key replaced, a list rebound
                    self.record.setdefault("servers", {})[name] = entry
                if spec is not None and not error and not delivered:
                    self.undelivered[name] = (spec, addrs)
                else:
                    self.profiled[name] = addrs
            finally:
                self.record["late"] = [*self.record.get("late", []), late]
                self.running.pop(name, None)


def watch(
    client: Client, record: dict[str, Any], profile: Profile, on_profiled: Callable[[ServerSpec], bool]
) -> Joiners:
    """Install the admission of ``client`` (replacing any earlier one): the servers the session's profile
    ``record`` holds with a live worker are admitted on the workers live now (those its profiling saw); any
    other worker's server only after ``profile([name])``, whose measured server goes into ``record``
    (``servers`` and the ``late`` list) and to ``on_profiled``, which says whether it took it (False: no
    controller to take it yet; handed over again at the next call, the server admitted once taken).
    Returns the admission."""
    gate = Joiners(weakref.ref(client), profile, record, on_profiled)
    now = serving(client.scheduler_info(n_workers=-1)["workers"])
    for name, e in (record.get("servers") or {}).items():
        if name in now and not str(e.get("error") or "").startswith(NO_WORKER):
            gate.profiled[name] = now[name]
    record.setdefault("late", [])
    dispatch.ADMISSION[client] = gate
    return gate


def stop(client: Client) -> None:
    """Remove ``client``'s admission: every live server may get work again."""
    dispatch.ADMISSION.pop(client, None)
