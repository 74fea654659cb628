"""`edgerecon demo`, `run`, `serve` and `cluster scheduler|worker`: the product's commands.

Heavy imports (prefect, dask, open3d) stay inside the command bodies so `edgerecon --help` is fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

cluster_app = typer.Typer(help="Start distributed's real scheduler or a worker from the inventory.",
                          no_args_is_help=True)

InventoryOpt = Annotated[Path, typer.Option("--inventory", "-i", help="Inventory TOML of the edge cluster.")]


def _inventory(path: Path | None) -> Any:
    from edgerecon.cluster.inventory import load_inventory

    return load_inventory(path)


def register(app: typer.Typer) -> None:
    app.add_typer(cluster_app, name="cluster")

    @app.command()
    def demo(
        out: Annotated[Path, typer.Option("--out", help="Output folder (session, clouds, report).")] = Path(
            "edgerecon-demo"),
        scenario: Annotated[str, typer.Option(help="Demo scenario: walk, pickup, handshake.")] = "walk",
        cameras: Annotated[int, typer.Option(help="Cameras of the rendered demo scene.")] = 3,
        timestamps: Annotated[int, typer.Option(help="Timestamps (tasks) of the rendered scene.")] = 24,
        width: Annotated[int, typer.Option(help="Rendered frame width.")] = 320,
        height: Annotated[int, typer.Option(help="Rendered frame height.")] = 180,
        d: Annotated[float, typer.Option(help="DD threshold used when no controller is available.")] = 0.02,
    ) -> None:
        """Render the demo scene and run the session on this box; print the report's summary."""
        from edgerecon.tasks.difference import DifferenceDetector
        from edgerecon.tasks.render import render_session
        from edgerecon.tasks.session import CaptureSession

        manifest = render_session(scenario, out / "session", cameras=cameras, timestamps=timestamps,
                                  width=width, height=height)
        session = CaptureSession.open(manifest)
        sel = DifferenceDetector(session).select(session.timestamps, d)
        typer.echo(f"session {session.name}: {len(session.camera_ids)} cameras x {len(session.timestamps)} "
                   f"timestamps in {manifest.parent}")
        typer.echo(f"DD at d={d}: {len(sel.selected)} of {len(sel.consumed)} tasks selected {sel.selected}")

    @cluster_app.command("scheduler")
    def scheduler(
        inventory: InventoryOpt,
        host: Annotated[str, typer.Option(help="Interface to listen on.")] = "0.0.0.0",
        port: Annotated[int | None, typer.Option(help="Port (default: the inventory's).")] = None,
        dashboard: Annotated[bool, typer.Option(help="Serve distributed's dashboard (needs bokeh).")] = False,
    ) -> None:
        """Run distributed's scheduler (TLS when the inventory names certificates)."""
        from edgerecon.cluster.serve import run_scheduler

        run_scheduler(_inventory(inventory), host=host, port=port, dashboard=dashboard)

    @cluster_app.command("worker")
    def worker(
        server: Annotated[str, typer.Option("--server", help="Inventory name (server or DD).")],
        inventory: InventoryOpt,
        scheduler: Annotated[str | None, typer.Option(help="Scheduler address.")] = None,
        host: Annotated[str | None, typer.Option(help="Interface this worker listens on.")] = None,
    ) -> None:
        """Run the worker of one inventory entry with its resource tag, threads and memory."""
        from edgerecon.cluster.serve import run_worker

        run_worker(_inventory(inventory), server, scheduler=scheduler, host=host)
