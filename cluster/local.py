"""The embedded heterogeneous cluster: one Dask worker process per inventory entry, on this box.

Each server of the inventory becomes a ``Nanny`` (a separate worker process) named after the server, with
its thread count, memory limit and resource tag (capacity x_max); the DD worker gets the DD tag. The
environment of each worker process carries ``EDGERECON_SERVER`` and ``EDGERECON_SLOWDOWN`` (read by
``dispatch.timed_call``), thread caps for the numeric libraries (``OMP_NUM_THREADS`` = the server's
threads, so a 1-thread server really computes on one core) and ``PREFECT_API_URL`` when given, so no
worker starts its own temporary Prefect server.

Closed: the scheduler, its HTTP server (dashboard), every Nanny and every worker (comm and HTTP server)
listen on loopback, so nothing of the embedded cluster is reachable through the box's network address.
(Without an explicit host a distributed worker listens on all interfaces.) ``host`` opens it, with a
warning in the log; a plain tcp:// cluster on a network interface also needs ``allow_insecure``.
"""

from __future__ import annotations

import logging
import os
from typing import TYPE_CHECKING, Any

from . import security
from .inventory import DDSpec, Inventory, ServerSpec, check_host

if TYPE_CHECKING:
    from distributed import Scheduler, SpecCluster

logger = logging.getLogger(__name__)
# Set in the embedded cluster's worker processes: they ignore SIGINT (``warmup.WarmUp``), which a Ctrl-C
# in the terminal sends to the whole process group; the run closes them when it ends.
EMBEDDED_ENV = "EDGERECON_EMBEDDED_WORKER"


def worker_env(
    threads: int,
    server: str,
    slowdown: float = 1.0,
    prefect_api_url: str | None = None,
    storage: str = "",
) -> dict[str, str]:
    """Environment variables of one worker process (also used by `edgerecon cluster worker`)."""
    env = {
        "EDGERECON_SERVER": server,
        "EDGERECON_SLOWDOWN": f"{slowdown:g}",
        "OMP_NUM_THREADS": str(threads),
        "OPENBLAS_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        # pycolmap's glog at WARNING unless the CLI was asked for -v (it then sets 0): glog reads it when
        # the worker first imports pycolmap (tasks.recon.sparse.apply_glog_level re-applies it per task)
        "GLOG_minloglevel": os.environ.get("GLOG_minloglevel", "1"),  # noqa: SIM112 (glog spells it so)
    }
    if prefect_api_url:
        env["PREFECT_API_URL"] = prefect_api_url
    if storage:  # the inventory's [[servers]] storage (cluster.transfer reads it; unset: detected)
        env["EDGERECON_STORAGE"] = storage
    return env


def _storage(entry: ServerSpec | DDSpec) -> str:
    return entry.storage if isinstance(entry, ServerSpec) else ""


def worker_spec(
    entry: ServerSpec | DDSpec, prefect_api_url: str | None = None, host: str = security.LOOPBACK
) -> dict[str, Any]:
    """The ``SpecCluster`` worker spec of one inventory entry (a Nanny process with its resources)."""
    from distributed import Nanny

    slowdown = entry.slowdown if isinstance(entry, ServerSpec) else 1.0
    return {
        "cls": Nanny,
        "options": {
            "name": entry.name,
            "nthreads": entry.threads,
            "memory_limit": entry.memory,
            "resources": dict(entry.resources),
            # EMBEDDED_ENV: a Ctrl-C in the terminal reaches these processes too; the run ends them itself.
            "env": {
                **worker_env(entry.threads, entry.name, slowdown, prefect_api_url, _storage(entry)),
                EMBEDDED_ENV: "1",
            },
            "silence_logs": logging.WARNING,
            "host": host,  # the Nanny's and its worker's listen (and contact) address
        },
    }


def local_cluster(
    inventory: Inventory,
    *,
    prefect_api_url: str | None = None,
    dashboard: bool = False,
    only: list[str] | None = None,
    host: str = security.LOOPBACK,
) -> SpecCluster:
    """Start the embedded cluster of ``inventory`` (scheduler + one process per entry, all on ``host``,
    loopback by default; the dashboard, when asked for, on loopback always).

    ``only`` restricts the workers to these names (tests start a cluster without some server). Returns
    a started ``distributed.SpecCluster``; close it (or use it as a context manager) when done.
    """
    from distributed import Scheduler, SpecCluster

    security.check_listen_host(
        host, tls=False, allow_insecure=inventory.allow_insecure, what="embedded cluster"
    )
    check_host(inventory, only)  # every worker process runs on this box: warned of oversubscription
    entries: list[ServerSpec | DDSpec] = [*inventory.servers, inventory.dd]
    workers = {
        e.name: worker_spec(e, prefect_api_url, host) for e in entries if only is None or e.name in only
    }
    scheduler = {
        "cls": Scheduler,
        "options": {
            "host": host,
            "port": 0,
            "dashboard": dashboard,
            "dashboard_address": f"{security.LOOPBACK}:0",
        },
    }
    logger.info(
        "starting local cluster: %s",
        ", ".join(f"{n} {w['options']['resources']}" for n, w in workers.items()),
    )
    return _embedded_cluster_class(SpecCluster)(
        workers=workers, scheduler=scheduler, silence_logs=logging.WARNING, name="edgerecon"
    )


# Task states in which a worker thread still runs a task (a cancelled one included: a thread cannot be
# interrupted, so the task runs to its end after the flow let go of it).
RUNNING_STATES = ("executing", "cancelled", "long-running", "resumed")
DRAIN_TIMEOUT_S = 30.0  # at most this long for stragglers before the workers are closed anyway


def busy_workers(scheduler: Scheduler) -> dict[str, int]:
    """Per worker name, how many tasks its threads still run, from the task counts of its last
    heartbeat (``Worker.get_metrics``), read on the in-process ``scheduler``."""
    out = {}
    for ws in scheduler.workers.values():
        counts = (ws.metrics or {}).get("task_counts") or {}
        n = sum(int(counts.get(state, 0)) for state in RUNNING_STATES)
        if n:
            out[str(ws.name)] = n
    return out


def _embedded_cluster_class(base: type) -> type:
    """``SpecCluster`` whose close lets the tasks its workers still run (stragglers the flow cancelled or
    stopped waiting for: a DD window past the last epoch, a timed-out profiling run) end first, up to
    ``DRAIN_TIMEOUT_S``. Closed at once, a worker busy in a long pycolmap or open3d call misses the
    Nanny's 4 s grace and is killed mid-task, and the end of a successful run prints distributed's
    teardown warnings and tracebacks (``Worker process still alive ... killing``, comms closed under a
    heartbeat)."""

    class EmbeddedCluster(base):
        drain_timeout_s = DRAIN_TIMEOUT_S

        def _update_worker_status(self, op: str, msg: Any) -> None:
            """SpecCluster's, less its close of a lost worker: ``lost-worker-timeout`` (15 s) after a
            worker is removed, SpecCluster closes its Nanny if no worker of that name is registered at
            that instant, which is also the case while the Nanny restarts it after a second death (the
            server was then gone for good, issue 23). A Nanny restarts its own worker: here it is closed
            only when it is itself no longer running (closed, failed), as SpecCluster meant."""
            import asyncio

            import dask
            from dask.utils import parse_timedelta
            from distributed.core import Status
            from distributed.deploy.cluster import Cluster

            if op != "remove":
                return super()._update_worker_status(op, msg)
            name = self.scheduler_info["workers"][msg]["name"]

            def close_if_gone() -> None:
                w = self.workers.get(name)
                back = any(d["name"] == name for d in self.scheduler_info["workers"].values())
                if w is None or back or getattr(w, "status", None) == Status.running:
                    return
                self._futures.add(asyncio.ensure_future(w.close()))
                del self.workers[name]

            delay = parse_timedelta(dask.config.get("distributed.deploy.lost-worker-timeout"))
            asyncio.get_running_loop().call_later(delay, close_if_gone)
            # Cluster's own bookkeeping (scheduler_info), without SpecCluster's delayed close.
            Cluster._update_worker_status(self, op, msg)

        async def _close(self) -> None:
            import asyncio
            import time

            from distributed.core import Status

            if self.status == Status.running and self.scheduler is not None:
                deadline = time.monotonic() + self.drain_timeout_s
                busy = busy_workers(self.scheduler)
                if busy:
                    logger.debug("closing the cluster once its workers finish %s", busy)
                while busy and time.monotonic() < deadline:
                    await asyncio.sleep(0.2)
                    busy = busy_workers(self.scheduler)
                if busy:
                    logger.warning(
                        "closing the cluster with tasks still running after %.0f s: %s",
                        self.drain_timeout_s,
                        busy,
                    )
            await super()._close()

    return EmbeddedCluster
