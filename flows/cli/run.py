"""`edgerecon demo`, `run`, `serve` and `cluster scheduler|worker`: the product's commands.

Heavy imports (prefect, dask, open3d) stay inside the command bodies so `edgerecon --help` is fast.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import typer
from edgerecon.models.defaults import DEFAULT_A, DEFAULT_V
from edgerecon.models.strategies import SESSION_STRATEGIES, SessionStrategyChoice

app = typer.Typer()

InventoryOptional = Annotated[
    Path | None, typer.Option("--inventory", "-i", help="Inventory TOML (default: the embedded one).")
]
StrategyOpt = Annotated[
    SessionStrategyChoice, typer.Option(help="arbitrary, fixed, baseline or traditional.")
]
AOpt = Annotated[float, typer.Option("--A", help="Long-term quality requirement A (F-score).")]
VOpt = Annotated[float, typer.Option("--V", help="Lyapunov balance factor V.")]
SchedulerOpt = Annotated[str | None, typer.Option(help="Scheduler address (else the inventory's).")]
WindowOpt = Annotated[int, typer.Option(help="Largest (and first) task window |I|^m.")]


# The embedded demo's size: a reconstruction task costs clearly more than an epoch's orchestration on
# 2 cores, and render + both strategies stay within a few minutes.
DEMO: dict[str, int] = {"cameras": 5, "timestamps": 100, "width": 960, "height": 540, "window_max": 8}


def _warm_cluster(inventory: Path | None, prefect_api_url: str, console: Any) -> Any:
    """The embedded cluster of the inventory, started once for every session of the demo (a context
    manager yielding the scheduler's address)."""
    import contextlib

    from edgerecon.cluster.inventory import load_inventory
    from edgerecon.cluster.local import local_cluster

    @contextlib.contextmanager
    def cm() -> Any:
        t0 = time.perf_counter()
        inv = load_inventory(inventory)
        with local_cluster(inv, prefect_api_url=prefect_api_url) as cluster:
            console.print(
                f"embedded cluster {cluster.scheduler_address}: {', '.join(inv.server_names)} and "
                f"the DD worker ({time.perf_counter() - t0:.1f} s)"
            )
            yield cluster.scheduler_address

    return cm()


def _profile_box(address: str, inventory: Path | None, manifest: Path, out: Path, console: Any) -> None:
    """What every session after it reuses, measured once and printed rather than hidden in one strategy's
    time (the paper reports it apart, Table 3's "+ 1 x delta"): the servers' O_k(r) and P_k(x) on this
    box's real workers (Sec. 4.3, cached per box, inventory and configuration) and the scene's F(r)
    (Sec. 4.2, Fig. 8, cached per scene and configuration)."""
    from distributed import Client
    from edgerecon.cluster.inventory import load_inventory
    from edgerecon.flows.session_flow import profile_once

    inv = load_inventory(inventory)
    with Client(address, security=inv.security(), timeout="30s") as client:
        prof = profile_once(client, inv, manifest, out / "profile")
    rec, q = prof["servers"], prof["quality"]
    parts = []
    if rec.get("measured"):
        parts.append(f"measured {', '.join(rec['measured'])} on their workers in {rec['profiling_s']:.1f} s")
    if rec.get("cached"):
        parts.append(f"reused {', '.join(rec['cached'])} from {rec.get('cache_dir')}")
    if rec.get("failed"):
        parts.append(f"[red]kept the inventory's profile of {', '.join(rec['failed'])}[/red]")
    console.print(f"server profiles O_k(r), P_k(x) (Sec. 4.3): {'; '.join(parts)}")
    if q:
        how = "reused" if q.get("cached") else f"measured in {q['profiling_s']:.1f} s"
        pts = ", ".join(f"F({r:.2f}) = {v:.3f}" for r, v in zip(q["ratios"], q["fscores"], strict=True))
        console.print(
            f"scene F(r) profile (Sec. 4.2) {how}: {pts}"
            + ("" if q.get("f") else " [red](no fit: the prior is used)[/red]")
        )


def default_out(session: Path, kind: str = "run") -> Path:
    """``edgerecon-out/<session name>/<kind>`` in the working directory: outputs apart from the capture
    (``gold`` writes its references beside it, in ``.../gold``, where the run finds them)."""
    from edgerecon.flows.session_flow import session_name

    return Path("edgerecon-out") / session_name(session) / kind


ViewerOpt = Annotated[
    bool,
    typer.Option(
        "--viewer/--no-viewer",
        help="Show the session live in the browser viewer (rerun, on loopback; "
        "`edgerecon view OUT` serves it again later).",
    ),
]


@contextlib.contextmanager
def _live_viewer(out: Path, console: Any, enabled: bool) -> Iterator[None]:
    """The live viewer of OUT for the duration of a run (``flows.viewer.start_live_viewer``, loopback, free
    ports). A viewer that does not start is a warning: the run goes on without it."""
    if not enabled:
        yield
        return
    from edgerecon.flows.viewer import start_live_viewer

    stop = None
    try:
        url, stop = start_live_viewer(out, port=0, grpc_port=0, session_starting=True)
        console.print(f"viewer: {url} (live while this command runs; later: edgerecon view {out})")
    except Exception as exc:  # the viewer is a window on the run, never a reason to lose it
        console.print(f"[yellow]viewer not started ({type(exc).__name__}: {exc}); the run goes on[/yellow]")
    try:
        yield
    finally:
        if stop is not None:
            stop()


def _quiet() -> None:
    """Keep the terminal for the progress bar: HTTP requests and cluster chatter only at WARNING.
    distributed sets its loggers from its config when first imported (this process and every worker it
    spawns), so the config says WARNING too and distributed is imported before the levels are set."""
    import logging

    if logging.getLogger().getEffectiveLevel() <= logging.DEBUG:
        return  # -v: distributed's lines are wanted too
    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")
    import distributed  # noqa: F401

    for name in ("httpx", "distributed", "prefect.server", "asyncio"):
        logging.getLogger(name).setLevel(logging.WARNING)


def _params(
    session: Path,
    out: Path,
    strategy: str,
    A: float,
    V: float,
    window_max: int,
    inventory: Path | None,
    scheduler: str | None,
) -> dict[str, Any]:
    return {
        "session": str(Path(session).resolve()),
        "out": str(Path(out).resolve()),
        "strategy": strategy,
        "A": A,
        "V": V,
        "window_max": window_max,
        "inventory": str(inventory.resolve()) if inventory else None,
        "scheduler": scheduler,
    }


def _strategy_or_none(value: str) -> str:
    """`--compare`: a session strategy, or '' for none."""
    if value and value not in SESSION_STRATEGIES:
        raise typer.BadParameter(f"{value!r} is not one of {', '.join(SESSION_STRATEGIES)} (or '' for none)")
    return value


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", help="Output folder (session, clouds, reports).")] = Path(
        "demo-out"
    ),
    scenario: Annotated[str, typer.Option(help="Demo scenario: walk, pickup, handshake.")] = "walk",
    cameras: Annotated[int, typer.Option(help="Cameras of the rendered demo scene.")] = DEMO["cameras"],
    timestamps: Annotated[int, typer.Option(help="Timestamps (tasks) of the rendered scene.")] = DEMO[
        "timestamps"
    ],
    width: Annotated[int, typer.Option(help="Rendered frame width.")] = DEMO["width"],
    height: Annotated[int, typer.Option(help="Rendered frame height.")] = DEMO["height"],
    strategy: StrategyOpt = SessionStrategyChoice["arbitrary"],
    compare: Annotated[
        str,
        typer.Option(
            help="Strategy run after it on the same warm cluster for the side-by-side table ('' for none).",
            callback=_strategy_or_none,
        ),
    ] = "baseline",
    A: AOpt = DEFAULT_A,
    V: VOpt = DEFAULT_V,
    window_max: WindowOpt = DEMO["window_max"],
    inventory: InventoryOptional = None,
    keep_server: Annotated[bool, typer.Option(help="Keep the Prefect server running.")] = False,
    viewer: ViewerOpt = True,
) -> None:
    """Render the demo scene, start the local Prefect server and the embedded heterogeneous cluster,
    run the session flow with STRATEGY and then with COMPARE on the same warm cluster, and print both
    side by side and where the runs are in the UI."""
    from edgerecon.flows.prefect_server import find_or_start, use_server
    from edgerecon.flows.runner import exit_code, print_comparison, print_summary, run_direct, viewer_line
    from edgerecon.tasks.render.session import render_session
    from rich.console import Console

    _quiet()
    console = Console()
    t0 = time.perf_counter()
    manifest = render_session(
        scenario, out / "session", cameras=cameras, timestamps=timestamps, width=width, height=height
    )
    console.print(
        f"rendered {scenario}: {cameras} cameras x {timestamps} timestamps at {width}x{height} "
        f"-> {manifest} ({time.perf_counter() - t0:.1f} s)"
    )
    t0 = time.perf_counter()
    server = find_or_start()
    console.print(
        f"Prefect server: {server.ui_url} ({server.found}; PREFECT_HOME={server.home}; "
        f"{time.perf_counter() - t0:.1f} s)"
    )
    # One static background per ladder step for every run of the demo's session (its workers inherit
    # this): built by the scene profile below, as a rig's background is built once, not per run.
    os.environ.setdefault("EDGERECON_BACKGROUND_DIR", str((out / "background").resolve()))
    rows: list[tuple[str, Path, dict[str, Any] | None]] = []
    codes: list[int] = []
    strategies = [strategy.value] + ([compare] if compare and compare != strategy else [])
    try:
        with use_server(server), _warm_cluster(inventory, server.api_url, console) as address:
            _profile_box(address, inventory, manifest, out, console)
            for k, strat in enumerate(strategies):
                run_out = out / ("run" if k == 0 else f"run-{strat}")
                # A demo compares fresh runs: its earlier run's clouds would be reused (a resumed run)
                # and the table would compare a rerun against a run.
                _clear_demo_run(run_out, console)
                console.print(f"[bold]session flow, strategy {strat}[/bold] -> {run_out}")
                params = _params(manifest, run_out, strat, A, V, window_max, inventory, address)
                # every run of the comparison with its viewer (its thread and process cost the box the
                # same for each: the first run alone with one made it 0.7-1.4 s slower of 3.7 s here)
                with _live_viewer(run_out, console, viewer):
                    outcome = run_direct(params, console)
                print_summary(
                    console,
                    server,
                    outcome.run_id,
                    run_out,
                    outcome.totals,
                    stopping=not keep_server,
                    show_viewer=False,
                )
                rows.append((strat, run_out, outcome.totals))
                codes.append(exit_code(outcome))
    finally:
        if not keep_server:
            server.stop()
    if len(rows) > 1:
        print_comparison(console, rows, A)
    console.print(viewer_line(out / "run"))
    if max(codes, default=0):  # the worst run's code (runner.EXIT_*: 1 failed, 3 failed tasks, ...)
        raise typer.Exit(max(codes))


def _clear_demo_run(run_out: Path, console: Any) -> None:
    """Remove an earlier demo run's folder (one with a ``report.json``: a run's output, nothing else)."""
    import shutil

    if (run_out / "report.json").is_file():
        shutil.rmtree(run_out)
        console.print(f"removed the earlier demo run {run_out} (a demo compares fresh runs)")


@app.command()
def run(
    session: Annotated[Path, typer.Argument(help="A session.toml or a session folder.")],
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Output folder (default edgerecon-out/<session name>/run here; never inside "
            "the capture folder unless pointed there).",
        ),
    ] = None,
    strategy: StrategyOpt = SessionStrategyChoice["arbitrary"],
    A: AOpt = DEFAULT_A,
    V: VOpt = DEFAULT_V,
    window_max: WindowOpt = 50,
    inventory: InventoryOptional = None,
    scheduler: SchedulerOpt = None,
    direct: Annotated[bool, typer.Option(help="Run here even if a deployment is served.")] = False,
    deployment: Annotated[str, typer.Option(help="Name of the served deployment.")] = "edgerecon",
    oracle_trace: Annotated[
        Path | None,
        typer.Option(help="Trace of this session (`edgerecon trace`) for the hindsight-oracle comparison."),
    ] = None,
    viewer: ViewerOpt = True,
    follow: Annotated[
        bool,
        typer.Option(
            "--follow",
            help="Live capture: SESSION is a folder whose frames are still arriving "
            "(docs/live.md); run until its END marker or idle timeout.",
        ),
    ] = False,
    backlog_limit: Annotated[
        int,
        typer.Option(
            min=1,
            help="Live: the most arrived tasks that may wait for the box before the controller "
            "trades quality for time (within A's budget).",
        ),
    ] = 50,
    profile: Annotated[
        bool,
        typer.Option(
            "--profile/--no-profile",
            help="Measure the servers' O(r), P(x) and the scene's F(r) before "
            "the first epoch (cached); --no-profile plans on the inventory's "
            "profiles and the prior F(r).",
        ),
    ] = True,
    audit_share: Annotated[
        float,
        typer.Option(
            "--audit-share",
            min=0.0,
            max=1.0,
            help="Without references: the share of the session's time spent on audits (sampled "
            "tasks reconstructed at r = 1 to estimate the delivered quality, docs/audit.md).",
        ),
    ] = 0.10,
    holdout: Annotated[
        bool,
        typer.Option(
            "--holdout",
            help="Compute the held-out-view score of every task (a diagnostic; always on "
            "without references).",
        ),
    ] = False,
) -> None:
    """Run the session flow for one capture session: through the served deployment when one is
    ready (`edgerecon serve`), directly otherwise; prints where to look in the UI. With --follow,
    reconstruct a live capture while its frames arrive."""
    from edgerecon.cluster.inventory import load_inventory
    from edgerecon.flows.lock import OutputLocked, check_writable, held_for_run
    from edgerecon.flows.runner import EXIT_FAILED, EXIT_LOCKED, exit_code, viewer_line
    from edgerecon.tasks.errors import EdgereconError
    from rich.console import Console

    _quiet()
    console = Console()
    from edgerecon.flows.session_flow import open_session

    session = session.resolve()
    # Bad input ends here, before a Prefect server, a flow or a viewer starts (`error: ...`, exit 2).
    name = open_session(session, follow)[3]
    load_inventory(inventory)  # a bad inventory (a memory no worker starts in) is refused here too
    out = check_writable((out or default_out(session)).resolve())
    try:  # taken here, before a server starts: of two runs started at once on OUT, one is refused
        out_lock = held_for_run(out, session=name)
    except OutputLocked as exc:
        console.print(f"[red]error: {exc}[/red]")
        raise typer.Exit(EXIT_LOCKED) from None
    with out_lock as held:
        params = _params(session, out, strategy.value, A, V, window_max, inventory, scheduler)
        if oracle_trace:
            params["oracle_trace"] = str(oracle_trace.resolve())
        if follow:
            params.update(follow=True, backlog_limit=backlog_limit)
        if not profile:
            params.update(profile_quality=False, profile_servers=False)
        params.update(audit_share=audit_share, holdout=holdout)
        outcome, cancelled = _run_session(params, out, held, console, viewer, direct, deployment)
    if cancelled is not None or outcome is None:  # None: interrupted (cancelled is then set)
        cancelled = cancelled or {"cancelled_by": "interrupt", "before": True}
        console.print(f"[red]error: {cancel_line(out, cancelled)}[/red]")
        raise typer.Exit(EXIT_INTERRUPTED if cancelled.get("cancelled_by") == "interrupt" else EXIT_FAILED)
    if outcome.totals is None and isinstance(outcome.error, EdgereconError):  # a full disk, a lost lock
        console.print(f"[red]error: {outcome.error}[/red]")
    console.print(viewer_line(out))
    code = exit_code(outcome)
    if code == 3:
        console.print(
            f"[yellow]the session completed with {outcome.failed} failed tasks "
            f"(exit code 3): report.json names them and why[/yellow]"
        )
    if code:
        raise typer.Exit(code)


def _run_session(
    params: dict[str, Any], out: Path, held: Any, console: Any, viewer: bool, direct: bool, deployment: str
) -> tuple[Any, dict[str, Any] | None]:
    """`run`'s session on a Prefect server (found or started, stopped again when this command started
    it), through the served deployment (``held``, OUT's lock, released for it) or in this process; prints
    the summary. Returns the outcome (None when interrupted before it) and the report of a cancelled run
    (None unless it was cancelled or interrupted)."""
    from edgerecon.flows.prefect_server import find_or_start, use_server
    from edgerecon.flows.runner import print_summary, run_deployed, run_direct, served_deployment

    outcome, cancelled, t_start = None, None, time.time()
    server = None
    try:
        server = find_or_start()
        console.print(f"Prefect server: {server.ui_url} ({server.found}; PREFECT_HOME={server.home})")
        with use_server(server), _live_viewer(out, console, viewer):
            dep = None if direct else served_deployment(deployment)
            if dep is not None:
                held.release()  # the serving process's flow takes OUT
                outcome = run_deployed(deployment, params, console)
            else:
                console.print("no served deployment: running the flow in this process")
                outcome = run_direct(params, console)
            cancelled = cancelled_report(out, t_start)
            print_summary(
                console,
                server,
                outcome.run_id,
                out,
                outcome.totals or (cancelled or {}).get("totals"),
                stopping=server.process is not None,
                show_viewer=False,
            )
    except KeyboardInterrupt:  # Ctrl-C outside the flow's epochs (they end it as a cancel)
        cancelled = cancelled_report(out, t_start) or {"cancelled_by": "interrupt", "before": True}
    finally:
        if server is not None:
            _leave_server(server, console)
    return outcome, cancelled


EXIT_INTERRUPTED = 130  # `run` interrupted (Ctrl-C, SIGINT): 128 + SIGINT, as a shell reports it


def cancelled_report(out: Path, since: float) -> dict[str, Any] | None:
    """OUT's report when it is a cancelled run's (``"ended": "cancelled"``) written after ``since`` (a
    file time: this run's, not an earlier one's), else None."""
    import json

    try:
        path = out / "report.json"
        rep = json.loads(path.read_text()) if path.stat().st_mtime >= since else None
    except (OSError, ValueError):
        return None
    return rep if isinstance(rep, dict) and rep.get("ended") == "cancelled" else None


def cancel_line(out: Path, report: dict[str, Any]) -> str:
    """The one line that ends a cancelled or interrupted `run` (after ``error: ``)."""
    how = "interrupted" if report.get("cancelled_by") == "interrupt" else "cancelled"
    if report.get("before"):
        return f"{how} before the session started; nothing was run in {out}"
    ok = sum(1 for t in report.get("tasks", []) if t.get("status") == "ok")
    return (
        f"{how}: the session stopped after {len(report.get('epochs', []))} epoch(s); {out / 'report.json'} "
        f"keeps its {ok} finished tasks and the same command resumes them"
    )


def _leave_server(server: Any, console: Any) -> None:
    """Stop the Prefect server this command started (only when no other run uses it: leases)."""
    if server.process is None:
        return
    stopped = server.stop()
    console.print(
        "stopped the Prefect server this command started (its runs stay recorded)"
        if stopped
        else "left the Prefect server running: another run uses it"
    )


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
            session_flow.serve(
                name=name,
                parameters=defaults,
                limit=limit,
                entrypoint_type=EntrypointType.MODULE_PATH,
                description="One capture session, epoch after epoch (edgerecon).",
            )
    finally:
        server.stop()
