"""Production start-up: distributed's real scheduler and one worker per inventory entry.

``edgerecon cluster scheduler`` and ``edgerecon cluster worker --server NAME`` call these; systemd units
in ``infra/`` call those commands. TLS (``tls://`` addresses) comes from the inventory's ``[tls]`` files
through distributed's ``Security``.

Closed by default (``security.py``): the scheduler listens on the host of the inventory's ``[scheduler]
address`` (loopback when it is ``local``), never on every interface unless ``--host 0.0.0.0`` says so; a
worker listens on loopback when its scheduler is on loopback, else on the one interface that routes to
the scheduler. A plain tcp:// listener or scheduler address on a network interface is refused unless
allowed (``--allow-insecure`` / ``[scheduler] allow_insecure``). The HTTP servers (scheduler dashboard and
routes, worker metrics) stay on loopback unless a dashboard address is given. Every non-loopback listener
is logged.
"""

from __future__ import annotations

import asyncio
import logging
import os
from typing import Any

from . import security, tags
from .inventory import LOCAL, Inventory, InventoryError, check_host
from .local import worker_env

logger = logging.getLogger(__name__)


def _protocol(inv: Inventory) -> str:
    return "tls" if inv.tls is not None else "tcp"


def scheduler_address(inv: Inventory, override: str | None = None) -> str:
    """The address workers and clients connect to: ``override``, the inventory's, or an error.

    A plain tcp:// address on a network host is refused unless the inventory allows it."""
    addr = override or inv.scheduler_address
    if addr == LOCAL:
        raise InventoryError(
            "inventory [scheduler] address is 'local' (the embedded cluster); give "
            "--scheduler tls://HOST:PORT or set [scheduler] address for a real box",
            file=inv.path,
            field="scheduler.address",
        )
    return security.check_address(addr, allow_insecure=inv.allow_insecure)


def listen_host(inv: Inventory, host: str | None = None) -> str:
    """The scheduler's listen interface: ``host``, else the inventory address's host, else loopback;
    refused when it is a network interface without TLS or ``allow_insecure``."""
    if host is None:
        addr = inv.scheduler_address
        host = security.LOOPBACK if addr == LOCAL else security.split_address(addr)[1]
    return security.check_listen_host(host, tls=inv.tls is not None, allow_insecure=inv.allow_insecure)


def scheduler_kwargs(
    inv: Inventory,
    host: str | None = None,
    port: int | None = None,
    dashboard: bool = False,
    dashboard_address: str | None = None,
) -> dict[str, Any]:
    """``Scheduler`` keyword arguments: the listen host (see ``listen_host``) and port, TLS from the
    inventory, and the HTTP server (dashboard and routes) on loopback unless ``dashboard_address``."""
    h = listen_host(inv, host)
    if dashboard_address is None:
        dashboard_address = f"{security.LOOPBACK}:{8787 if dashboard else 0}"
    else:
        security.check_listen_host(
            dashboard_address.rpartition(":")[0] or "0.0.0.0",
            tls=False,
            allow_insecure=True,
            what="dashboard (plain HTTP)",
        )
    return {
        "host": h,
        "port": port if port is not None else inv.scheduler_port,
        "dashboard": dashboard,
        "dashboard_address": dashboard_address,
        "security": inv.security(),
        "protocol": _protocol(inv),
    }


async def _run_scheduler(kw: dict[str, Any]) -> None:
    from distributed import Scheduler

    async with Scheduler(**kw) as s:
        logger.info("scheduler listening at %s", s.address)
        print(f"scheduler at {s.address}", flush=True)
        await s.finished()


def run_scheduler(kw: dict[str, Any]) -> None:
    """Run distributed's scheduler with ``kw`` (``scheduler_kwargs(inv, ...)``) until stopped (blocking)."""
    asyncio.run(_run_scheduler(kw))


def worker_options(inv: Inventory, name: str, prefect_api_url: str | None = None) -> dict[str, Any]:
    """Nanny keyword arguments for inventory entry ``name`` (a server, or the DD worker's name)."""
    if name == inv.dd.name:
        entry: Any = inv.dd
        resources, slowdown = tags.dd_resources(), 1.0
    else:
        entry = inv.server(name)
        resources, slowdown = entry.resources, entry.slowdown
    return {
        "name": name,
        "nthreads": entry.threads,
        "memory_limit": entry.memory,
        "resources": resources,
        "env": worker_env(entry.threads, name, slowdown, prefect_api_url, getattr(entry, "storage", "")),
        "security": inv.security(),
        # The worker's HTTP server (metrics, health) stays on loopback whatever its listen host.
        "dashboard_address": f"{security.LOOPBACK}:0",
    }


def worker_host(inv: Inventory, address: str, host: str | None = None) -> str:
    """A worker's listen interface: ``host``, else loopback for a loopback scheduler, else the local
    address that routes to the scheduler (one interface, never all); checked like the scheduler's."""
    if host is None:
        from distributed.utils import get_ip

        sched_host = security.split_address(address)[1]
        # get_ip opens a UDP socket towards the host to read the route: it sends no packet.
        host = security.LOOPBACK if security.is_loopback(sched_host) else get_ip(sched_host)
    return security.check_listen_host(
        host, tls=inv.tls is not None, allow_insecure=inv.allow_insecure, what="worker"
    )


async def _run_worker(address: str, opts: dict[str, Any], host: str | None) -> None:
    from distributed import Nanny

    async with Nanny(address, host=host, **opts) as n:
        print(f"worker {opts['name']} {opts['resources']} -> {address}", flush=True)
        await n.finished()


def run_worker(inv: Inventory, name: str, *, scheduler: str | None = None, host: str | None = None) -> None:
    """Run the worker of inventory entry ``name`` against the scheduler until stopped (blocking)."""
    check_host(inv, [name])  # this entry against the box it starts on (refused above its cores)
    opts = worker_options(inv, name, os.environ.get("PREFECT_API_URL"))
    address = scheduler_address(inv, scheduler)
    asyncio.run(_run_worker(address, opts, worker_host(inv, address, host)))
