"""Shared set-up of the flow tests (no tests here): ONE real Prefect server and ONE embedded
heterogeneous Dask cluster per pytest session, started on first use and stopped at the session's end.

The server's PREFECT_HOME is ``$PREFECT_HOME`` (``./run test`` exports ``.prefect-test``) or a pytest
temporary folder.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

_STATE: dict[str, Any] = {}


def prefect_server(config: pytest.Config, tmp_factory: pytest.TempPathFactory) -> Any:
    """The session's Prefect server (started once; stopped when pytest ends)."""
    from edgerecon.flows.prefect_server import find_or_start

    if "server" not in _STATE:
        home = Path(os.environ.get("PREFECT_HOME") or tmp_factory.mktemp("prefect-home"))
        server = find_or_start(home, timeout_s=240)
        _STATE["server"] = server
        config.add_cleanup(server.stop)
    return _STATE["server"]


def cluster_address(config: pytest.Config, api_url: str) -> str:
    """Scheduler address of the session's embedded cluster (default inventory: two servers + DD)."""
    if "cluster" not in _STATE:
        from distributed import Client
        from edgerecon.cluster.dispatch import wait_for_workers
        from edgerecon.cluster.inventory import load_inventory
        from edgerecon.cluster.local import local_cluster
        from edgerecon.cluster.warmup import warm_workers

        inv = load_inventory()
        cluster = local_cluster(inv, prefect_api_url=api_url)
        with Client(cluster) as c:
            wait_for_workers(c, [*inv.server_names, "dd"], timeout_s=120)
            warm_workers(c)
        _STATE["cluster"] = cluster
        config.add_cleanup(cluster.close)
    return _STATE["cluster"].scheduler_address


def render_walk(root: Path, timestamps: int = 12) -> Path:
    """A tiny rendered `walk` session (3 cameras, 320x180) under ``root``; returns the manifest. Sampled at
    5 fps: at the scene's 25 fps the walker moves so little per frame that the DD skips most tasks, and
    the mechanics tests want reconstructions in every epoch."""
    from edgerecon.tasks.render.session import render_session

    return render_session(
        "walk", root / "walk", cameras=3, timestamps=timestamps, width=320, height=180, fps=5.0
    )
