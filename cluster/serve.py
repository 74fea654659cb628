"""Production start-up: distributed's real scheduler and one worker per inventory entry.

``edgerecon cluster scheduler`` and ``edgerecon cluster worker --server NAME`` call these; systemd units
in ``infra/`` call those commands. TLS (``tls://`` addresses) comes from the inventory's ``[tls]`` files
through distributed's ``Security``.
"""

from __future__ import annotations

import asyncio
import logging
import os
from typing import Any

from . import tags
from .inventory import LOCAL, Inventory
from .local import worker_env

logger = logging.getLogger(__name__)


def _protocol(inv: Inventory) -> str:
    return "tls" if inv.tls is not None else "tcp"


def scheduler_address(inv: Inventory, override: str | None = None) -> str:
    """The address workers and clients connect to: ``override``, the inventory's, or an error."""
    addr = override or inv.scheduler_address
    if addr == LOCAL:
        raise ValueError("inventory [scheduler] address is 'local' (the embedded cluster); give "
                         "--scheduler tcp://HOST:PORT or set [scheduler] address for a real box")
    return addr


async def _run_scheduler(inv: Inventory, host: str, port: int, dashboard: bool) -> None:
    from distributed import Scheduler

    kw: dict[str, Any] = {"security": inv.security(), "protocol": _protocol(inv)}
    if not dashboard:
        kw["dashboard_address"] = None
    async with Scheduler(host=host, port=port, dashboard=dashboard, **kw) as s:
        logger.info("scheduler listening at %s", s.address)
        print(f"scheduler at {s.address}", flush=True)
        await s.finished()


def run_scheduler(inv: Inventory, *, host: str = "0.0.0.0", port: int | None = None,
                  dashboard: bool = False) -> None:
    """Run distributed's scheduler for ``inv`` until stopped (blocking)."""
    asyncio.run(_run_scheduler(inv, host, port if port is not None else inv.scheduler_port, dashboard))


def worker_options(inv: Inventory, name: str, prefect_api_url: str | None = None) -> dict[str, Any]:
    """Nanny keyword arguments for inventory entry ``name`` (a server, or the DD worker's name)."""
    if name == inv.dd.name:
        entry: Any = inv.dd
        resources, slowdown = tags.dd_resources(), 1.0
    else:
        entry = inv.server(name)
        resources, slowdown = entry.resources, entry.slowdown
    return {"name": name, "nthreads": entry.threads, "memory_limit": entry.memory, "resources": resources,
            "env": worker_env(entry.threads, name, slowdown, prefect_api_url), "security": inv.security()}


async def _run_worker(address: str, opts: dict[str, Any], host: str | None) -> None:
    from distributed import Nanny

    async with Nanny(address, host=host, **opts) as n:
        print(f"worker {opts['name']} {opts['resources']} -> {address}", flush=True)
        await n.finished()


def run_worker(inv: Inventory, name: str, *, scheduler: str | None = None, host: str | None = None) -> None:
    """Run the worker of inventory entry ``name`` against the scheduler until stopped (blocking)."""
    opts = worker_options(inv, name, os.environ.get("PREFECT_API_URL"))
    asyncio.run(_run_worker(scheduler_address(inv, scheduler), opts, host))
