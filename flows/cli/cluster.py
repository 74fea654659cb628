"""`edgerecon cluster scheduler|worker`: distributed's real scheduler, or the worker of one inventory
entry, started from the inventory (cluster.serve)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    help="Start distributed's real scheduler or a worker from the inventory.", no_args_is_help=True
)

InventoryOpt = Annotated[Path, typer.Option("--inventory", "-i", help="Inventory TOML of the edge cluster.")]
AllowInsecureOpt = Annotated[
    bool, typer.Option(help="Accept plain tcp:// on a network interface (no authentication: prefer [tls]).")
]


@app.command("scheduler")
def scheduler(
    inventory: InventoryOpt,
    host: Annotated[
        str | None,
        typer.Option(
            help="Interface to listen on (default: the host of the "
            "inventory's [scheduler] address; 127.0.0.1 for "
            "'local'). 0.0.0.0 opens every interface."
        ),
    ] = None,
    port: Annotated[int | None, typer.Option(help="Port (default: the inventory's).")] = None,
    dashboard: Annotated[bool, typer.Option(help="Serve distributed's dashboard (needs bokeh).")] = False,
    dashboard_address: Annotated[
        str | None, typer.Option(help="Dashboard HOST:PORT (plain HTTP; default 127.0.0.1:8787).")
    ] = None,
    allow_insecure: AllowInsecureOpt = False,
) -> None:
    """Run distributed's scheduler (TLS when the inventory names certificates); closed by default."""
    from edgerecon.cluster.inventory import load_inventory
    from edgerecon.cluster.serve import run_scheduler, scheduler_kwargs

    inv = load_inventory(inventory, allow_insecure=allow_insecure)
    run_scheduler(scheduler_kwargs(inv, host, port, dashboard, dashboard_address))


@app.command("worker")
def worker(
    server: Annotated[str, typer.Option("--server", help="Inventory name (server or DD).")],
    inventory: InventoryOpt,
    scheduler: Annotated[str | None, typer.Option(help="Scheduler address.")] = None,
    host: Annotated[
        str | None,
        typer.Option(
            help="Interface this worker listens on (default: 127.0.0.1 "
            "for a loopback scheduler, else the one that routes "
            "to the scheduler)."
        ),
    ] = None,
    allow_insecure: AllowInsecureOpt = False,
) -> None:
    """Run the worker of one inventory entry with its resource tag, threads and memory."""
    from edgerecon.cluster.inventory import load_inventory
    from edgerecon.cluster.serve import run_worker

    run_worker(
        load_inventory(inventory, allow_insecure=allow_insecure), server, scheduler=scheduler, host=host
    )
