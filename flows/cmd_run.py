"""`edgerecon demo`, `run`, `serve` and `cluster scheduler|worker`: the product's commands.

Heavy imports (prefect, dask, open3d) stay inside the command bodies so `edgerecon --help` is fast.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any

import typer

cluster_app = typer.Typer(help="Start distributed's real scheduler or a worker from the inventory.",
                          no_args_is_help=True)

InventoryOpt = Annotated[Path, typer.Option("--inventory", "-i", help="Inventory TOML of the edge cluster.")]
InventoryOptional = Annotated[Path | None, typer.Option("--inventory", "-i",
                                                        help="Inventory TOML (default: the embedded one).")]
StrategyOpt = Annotated[str, typer.Option(help="arbitrary, fixed, baseline or traditional.")]
AOpt = Annotated[float, typer.Option("--A", help="Long-term quality requirement A (F-score).")]
VOpt = Annotated[float, typer.Option("--V", help="Lyapunov balance factor V.")]
SchedulerOpt = Annotated[str | None, typer.Option(help="Scheduler address (else the inventory's).")]
WindowOpt = Annotated[int, typer.Option(help="Largest (and first) task window |I|^m.")]


def _quiet() -> None:
    """Keep the terminal for the progress bar: HTTP requests and cluster chatter only at WARNING."""
    import logging

    for name in ("httpx", "distributed", "prefect.server", "asyncio"):
        logging.getLogger(name).setLevel(logging.WARNING)


def _params(session: Path, out: Path, strategy: str, A: float, V: float, window_max: int,
            inventory: Path | None, scheduler: str | None) -> dict[str, Any]:
    return {"session": str(Path(session).resolve()), "out": str(Path(out).resolve()), "strategy": strategy,
            "A": A, "V": V, "window_max": window_max,
            "inventory": str(inventory.resolve()) if inventory else None, "scheduler": scheduler}


def _inventory(path: Path | None) -> Any:
    from edgerecon.cluster.inventory import load_inventory

    return load_inventory(path)


def register(app: typer.Typer) -> None:
    app.add_typer(cluster_app, name="cluster")

    @app.command()
    def demo(
        out: Annotated[Path, typer.Option("--out", help="Output folder (session, clouds, report).")] = Path(
            "demo-out"),
        scenario: Annotated[str, typer.Option(help="Demo scenario: walk, pickup, handshake.")] = "walk",
        cameras: Annotated[int, typer.Option(help="Cameras of the rendered demo scene.")] = 5,
        timestamps: Annotated[int, typer.Option(help="Timestamps (tasks) of the rendered scene.")] = 40,
        width: Annotated[int, typer.Option(help="Rendered frame width.")] = 640,
        height: Annotated[int, typer.Option(help="Rendered frame height.")] = 360,
        strategy: StrategyOpt = "arbitrary",
        A: AOpt = 0.85,
        V: VOpt = 3.0,
        window_max: WindowOpt = 8,
        inventory: InventoryOptional = None,
        keep_server: Annotated[bool, typer.Option(help="Keep the Prefect server running.")] = False,
    ) -> None:
        """Render the demo scene, start the local Prefect server and the embedded heterogeneous cluster,
        run the whole session flow, and print the report's summary and where the runs are in the UI."""
        from edgerecon.flows.prefect_server import find_or_start, use_server
        from edgerecon.flows.runner import print_summary, run_direct
        from edgerecon.tasks.render import render_session
        from rich.console import Console

        _quiet()
        console = Console()
        t0 = time.perf_counter()
        manifest = render_session(scenario, out / "session", cameras=cameras, timestamps=timestamps,
                                  width=width, height=height)
        console.print(f"rendered {scenario}: {cameras} cameras x {timestamps} timestamps at {width}x{height} "
                      f"-> {manifest} ({time.perf_counter() - t0:.1f} s)")
        t0 = time.perf_counter()
        server = find_or_start()
        console.print(f"Prefect server: {server.ui_url} ({server.found}; PREFECT_HOME={server.home}; "
                      f"{time.perf_counter() - t0:.1f} s)")
        try:
            with use_server(server):
                params = _params(manifest, out / "run", strategy, A, V, window_max, inventory, None)
                run_id, totals = run_direct(params, console)
                print_summary(console, server, run_id, out / "run", totals)
        finally:
            if not keep_server:
                server.stop()
        if totals is None:
            raise typer.Exit(1)

    @app.command()
    def run(
        session: Annotated[Path, typer.Argument(help="A session.toml or a session folder.")],
        out: Annotated[Path | None, typer.Option("--out", help="Output (default <session>/run).")] = None,
        strategy: StrategyOpt = "arbitrary",
        A: AOpt = 0.85,
        V: VOpt = 3.0,
        window_max: WindowOpt = 50,
        inventory: InventoryOptional = None,
        scheduler: SchedulerOpt = None,
        direct: Annotated[bool, typer.Option(help="Run here even if a deployment is served.")] = False,
        deployment: Annotated[str, typer.Option(help="Name of the served deployment.")] = "edgerecon",
        oracle_trace: Annotated[Path | None, typer.Option(help="Trace of this session (`edgerecon trace`) "
                                                           "for the hindsight-oracle comparison.")] = None,
    ) -> None:
        """Run the session flow for one capture session: through the served deployment when one is
        ready (`edgerecon serve`), directly otherwise; prints where to look in the UI."""
        from edgerecon.flows.prefect_server import find_or_start, use_server
        from edgerecon.flows.runner import print_summary, run_deployed, run_direct, served_deployment
        from rich.console import Console

        _quiet()
        console = Console()
        session = session.resolve()
        out = (out or (session.parent if session.is_file() else session) / "run").resolve()
        server = find_or_start()
        console.print(f"Prefect server: {server.ui_url} ({server.found}; PREFECT_HOME={server.home})")
        params = _params(session, out, strategy, A, V, window_max, inventory, scheduler)
        if oracle_trace:
            params["oracle_trace"] = str(oracle_trace.resolve())
        with use_server(server):
            dep = None if direct else served_deployment(deployment)
            if dep is not None:
                run_id, totals = run_deployed(deployment, params, console)
            else:
                console.print("no served deployment: running the flow in this process")
                run_id, totals = run_direct(params, console)
            print_summary(console, server, run_id, out, totals)
        if server.process is not None:
            console.print("stopping the Prefect server this command started (its runs stay recorded)")
            server.stop()
        if totals is None:
            raise typer.Exit(1)

    @app.command()
    def serve(
        name: Annotated[str, typer.Option(help="Deployment name (runs: session/<name>).")] = "edgerecon",
        inventory: InventoryOptional = None,
        scheduler: SchedulerOpt = None,
        limit: Annotated[int, typer.Option(help="Sessions run at the same time.")] = 1,
    ) -> None:
        """Serve the session flow as a Prefect deployment on this box (blocks); `edgerecon run` and the
        UI trigger runs of it."""
        from edgerecon.flows.prefect_server import find_or_start, use_server
        from edgerecon.flows.session_flow import session_flow
        from prefect.deployments.runner import EntrypointType

        server = find_or_start()
        typer.echo(f"Prefect server: {server.ui_url} ({server.found}; PREFECT_HOME={server.home})")
        defaults = {"inventory": str(inventory.resolve()) if inventory else None, "scheduler": scheduler}
        try:
            with use_server(server):
                # By module path: a file path would load `flows/...` as a second copy of the package
                # when served from the checkout, apart from the installed `edgerecon.flows`.
                session_flow.serve(name=name, parameters=defaults, limit=limit,
                                   entrypoint_type=EntrypointType.MODULE_PATH,
                                   description="One capture session, epoch after epoch (edgerecon).")
        finally:
            server.stop()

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
