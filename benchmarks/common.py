"""What every benchmark report records about when and where it ran, and the warm box the session-flow
benchmarks run on."""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import platform
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from edgerecon.tasks.measure.machine import cpu_model

RESULTS = Path(__file__).resolve().parent / "results"
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def machine() -> dict[str, Any]:
    cpu = cpu_model()
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "when": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }


def write_report(name: str, report: dict[str, Any]) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    report = {"machine": machine(), **report}
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(report, indent=2, sort_keys=False) + "\n")
    print(f"wrote {path}")
    return path


@contextlib.contextmanager
def warm_box(root: Path) -> Iterator[tuple[Any, Any, Any]]:
    """The Prefect server of PREFECT_HOME (else ``root/prefect``; started when none runs) and the embedded
    cluster of the default inventory with every worker up and warm. Yields (inventory, cluster, client);
    leaves the server at the end (`PrefectServer.stop`: stopped only when no other run holds a lease)."""
    from distributed import Client
    from edgerecon.cluster.dispatch import wait_for_workers
    from edgerecon.cluster.inventory import load_inventory
    from edgerecon.cluster.local import local_cluster
    from edgerecon.cluster.warmup import warm_workers
    from edgerecon.flows.prefect_server import find_or_start, use_server

    server = find_or_start(Path(os.environ.get("PREFECT_HOME") or root / "prefect"))
    inv = load_inventory()
    try:
        with (
            use_server(server),
            local_cluster(inv, prefect_api_url=server.api_url) as cluster,
            Client(cluster) as client,
        ):
            wait_for_workers(client, [*inv.server_names, "dd"], timeout_s=120)
            warm_workers(client)
            yield inv, cluster, client
    finally:
        server.stop()
