"""Running a session from the terminal: directly in this process or through a served deployment, with a
rich progress bar, and the summary printed at the end. Used by `edgerecon demo` and `edgerecon run`."""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

from edgerecon.cluster.security import LOOPBACK, is_loopback
from edgerecon.flows.prefect_server import PrefectServer
from edgerecon.flows.state import PROGRESS_HOOKS
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

DEPLOYMENT = "edgerecon"  # `edgerecon serve` serves the session flow under this name
logger = logging.getLogger(__name__)

# Exit codes of `run` and `demo` (README, "Exit codes").
EXIT_OK = 0  # the session completed and no task failed
EXIT_FAILED = 1  # the session did not complete (the flow run failed or crashed)
EXIT_BAD_INPUT = 2  # the project's own error: a bad session, calibration, inventory or parameter
EXIT_TASKS_FAILED = 3  # the session completed, but some tasks failed (report.json names them)
EXIT_LOCKED = 4  # another live run holds the output folder


class Outcome(NamedTuple):
    """How one session run ended: its flow run id, the report's totals (None: it did not complete) and
    the error that stopped it, if one did."""

    run_id: str
    totals: dict[str, Any] | None
    error: BaseException | None = None

    @property
    def failed(self) -> int:
        """How many tasks failed (0 when the session did not complete)."""
        return int(self.totals.get("failed") or 0) if self.totals is not None else 0


def exit_code(outcome: Outcome) -> int:
    """The command's exit code for ``outcome`` (``EXIT_*``)."""
    from edgerecon.flows.lock import OutputLocked
    from edgerecon.tasks.errors import EdgereconError

    if isinstance(outcome.error, OutputLocked):
        return EXIT_LOCKED
    if outcome.totals is None:
        return EXIT_BAD_INPUT if isinstance(outcome.error, EdgereconError) else EXIT_FAILED
    return EXIT_TASKS_FAILED if outcome.failed > 0 else EXIT_OK


def _finished_report(out: Path, since: float) -> dict[str, Any] | None:
    """The totals of ``out/report.json`` when it is complete and was written after ``since``."""
    try:
        p = Path(out) / "report.json"
        rep = json.loads(p.read_text())
        return rep["totals"] if rep.get("complete") and p.stat().st_mtime >= since else None
    except (OSError, ValueError, KeyError):
        return None


def _progress() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())


def run_direct(params: dict[str, Any], console: Console) -> Outcome:
    """Run the session flow in this process with progress bars; returns its ``Outcome``. A flow whose
    session completed (its report written) but whose end Prefect could not record (the API was lost)
    counts as completed, with a warning."""
    from edgerecon.flows.session_flow import session_flow

    bars = _progress()
    # Before the first epoch the flow measures what the controller needs (servers' O(r), P(x), the
    # scene's F(r)): tens of seconds on a real capture, shown as a pulsing bar until the session starts.
    ids: dict[str, Any] = {
        "pre": bars.add_task("profiling before the first epoch (servers, F(r))", total=None)
    }

    def hook(event: str, info: dict[str, Any]) -> None:
        if event == "session":
            if "pre" in ids:
                bars.remove_task(ids.pop("pre"))
            ids["tasks"] = bars.add_task(f"{info['name']}: tasks covered", total=info["tasks"])
        elif event == "epoch":
            if "recon" in ids:
                bars.remove_task(ids["recon"])
            ids["recon"] = bars.add_task(f"epoch {info['epoch']}: reconstructions", total=info["selected"])
            bars.advance(ids["tasks"], info["window"])
        elif event == "task" and "recon" in ids:
            bars.advance(ids["recon"])
        elif event == "epoch_done":  # above the bars: Prefect's own INFO lines stay off the console
            bars.console.print(info["line"], markup=False, highlight=False)

    PROGRESS_HOOKS.append(hook)
    t0 = time.time()
    try:
        with bars:
            state = session_flow(**params, return_state=True)
    except Exception as exc:  # the engine could not record the run's end (e.g. the Prefect API is gone)
        totals = _finished_report(Path(params["out"]), t0)
        if totals is None:
            console.print(f"[red]session flow run raised {type(exc).__name__}: {exc}[/red]")
            return Outcome("unknown", None, exc)
        console.print(
            f"[yellow]the session completed and wrote its report, but Prefect could not record "
            f"the run's end ({type(exc).__name__}: {exc})[/yellow]"
        )
        return Outcome("unknown", totals, None)
    finally:
        PROGRESS_HOOKS.remove(hook)
    run_id = str(state.state_details.flow_run_id)
    if state.is_completed():
        result = state.result(raise_on_failure=False)
        return Outcome(run_id, result if isinstance(result, dict) else None)
    colour = "yellow" if state.is_cancelled() else "red"  # a cancel is an ordinary end (report.json)
    console.print(f"[{colour}]session flow run ended {state.type.value}: {state.message}[/{colour}]")
    try:
        err = state.result(raise_on_failure=False)
    except Exception as exc:  # the failed state's data is not in memory
        err = exc
    return Outcome(run_id, None, err if isinstance(err, BaseException) else None)


async def _deployment_ready(name: str) -> Any:
    from prefect.client.orchestration import get_client
    from prefect.exceptions import ObjectNotFound

    async with get_client() as client:
        try:
            dep = await client.read_deployment_by_name(f"session/{name}")
        except ObjectNotFound:
            return None
        status = getattr(dep, "status", None)
        return dep if status is None or str(getattr(status, "value", status)).upper() == "READY" else None


def served_deployment(name: str = DEPLOYMENT) -> Any:
    """The served ``session/<name>`` deployment if one is ready (a `serve` process polls it), else None."""
    import asyncio

    return asyncio.run(_deployment_ready(name))


def run_deployed(name: str, params: dict[str, Any], console: Console, poll_s: float = 1.0) -> Outcome:
    """Trigger one run of the served deployment and follow it until it ends; returns its ``Outcome``."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterName
    from prefect.deployments import run_deployment

    fr: Any = run_deployment(f"session/{name}", parameters=params, timeout=0)  # sync here: a FlowRun
    console.print(f"triggered flow run {fr.name} of deployment session/{name}")
    with _progress() as bars, get_client(sync_client=True) as client:
        bar = bars.add_task("epochs finished", total=None)
        while True:
            run = client.read_flow_run(fr.id)
            prefix = f"{run.name.split('/')[0]}/epoch-"
            flt = FlowRunFilter(name=FlowRunFilterName(like_=prefix))
            epochs = client.read_flow_runs(flow_run_filter=flt)
            done = [
                e
                for e in epochs
                if e.start_time
                and run.start_time
                and e.start_time >= run.start_time
                and e.state
                and e.state.is_final()
            ]
            bars.update(bar, completed=len(done))
            if run.state and run.state.is_final():
                break
            time.sleep(poll_s)
    report = Path(params["out"]) / "report.json"
    ok = run.state.is_completed() and report.exists()
    totals = json.loads(report.read_text())["totals"] if ok else None
    if not run.state.is_completed():
        console.print(f"[red]flow run {run.name} ended {run.state.type.value}: {run.state.message}[/red]")
    return Outcome(str(fr.id), totals)


def print_summary(
    console: Console,
    server: PrefectServer,
    run_id: str,
    out: Path,
    totals: dict[str, Any] | None,
    stopping: bool = False,
    show_viewer: bool = True,
) -> None:
    """The report's summary and where the runs are in the UI (``stopping``: the command stops the
    Prefect server it started, so say how to bring the links back), ending with the line that opens
    the viewer (``show_viewer=False``: the caller prints ``viewer_line(out)`` itself, last)."""
    if totals:
        q, gap = totals.get("long_term_quality"), totals.get("abs_quality_gap")
        conv = totals.get("converged_epoch")
        console.print(
            f"[bold]report[/bold] {out / 'report.json'}: {totals['epochs']} epochs, {totals['tasks']} tasks, "
            f"{totals['selected']} selected, {totals['reconstructed']} reconstructed "
            f"({totals['reused']} reused, {totals['failed']} failed) in {totals['total_time_s']:.1f} s; "
            f"long-term quality {('n/a' if q is None else f'{q:.3f}')}, |Â - A| "
            f"{('n/a' if gap is None else f'{gap:.3f}')}"
            + ("" if conv is None else f" (within 0.01 of A from epoch {conv} on)")
            + f", orchestration {totals['orchestration_share']:.1%} of the session's time"
            + (f", [red]{totals['worker_deaths']} worker deaths[/red]" if totals.get("worker_deaths") else "")
        )
    plot = out / "convergence.png"  # written at a session's end only: not for a cancelled or failed run
    console.print(
        f"clouds: {out / 'tasks'}/<timestamp>/r<r>/cloud.ply" + (f"   plot: {plot}" if plot.exists() else "")
    )
    console.print(
        f"Prefect UI: {server.ui_page(f'runs/flow-run/{run_id}')} (epoch runs are its subflows; "
        f"artifacts under {server.ui_page('artifacts')})"
    )
    later = reopen_command(server)
    if stopping and server.process is not None:
        console.print(
            f"[yellow]these Prefect UI links go dead when this command ends[/yellow] (it stops the "
            f"Prefect server it started; the runs stay recorded); bring them back with: {later}"
        )
    else:
        console.print(f"runs are stored in PREFECT_HOME={server.home}; to browse them later: {later}")
    if show_viewer:
        console.print(viewer_line(out))


def viewer_line(out: Path) -> str:
    """The line that opens the session in the 3D viewer (served on loopback; ``docs/viewer.md``)."""
    return f"3D viewer: {Path(sys.executable).parent / 'edgerecon'} view {out}"


def reopen_command(server: PrefectServer) -> str:
    """The command that serves the UI of ``server``'s runs again after it stopped
    (``prefect_server.restart_command``: same home, host and port, so the printed links work again, and
    the settings that let the UI reach its API)."""
    from urllib.parse import urlsplit

    from edgerecon.flows.prefect_server import restart_command

    url = urlsplit(server.api_url)
    host = url.hostname if url.hostname and is_loopback(url.hostname) else LOOPBACK  # closed by default
    return restart_command(server.home, url.port or 4200, host)


MET_A_TOL = 0.01  # "met A": Â within this of A or above (the tolerance of the report's converged_epoch)


def _against_a(out: Path, A: float) -> tuple[float, int, int]:
    """A on the run's observed scale (report.json's ``A_observed``; ``A`` without one) and how many of its
    epochs with an observed quality sat below it, of how many."""
    try:
        rep = json.loads((Path(out) / "report.json").read_text())
    except (OSError, ValueError):
        return A, 0, 0
    target = float(rep.get("A_observed") or A)
    qs = [e["observed_quality"] for e in rep.get("epochs", []) if e.get("observed_quality") is not None]
    return target, sum(1 for q in qs if q < target), len(qs)


def print_comparison(console: Console, rows: list[tuple[str, Path, dict[str, Any] | None]], A: float) -> None:
    """The strategies of one demo side by side (same scene, same warm cluster, same run): per run whether
    it met A and in how many epochs it sat below A. Short headings keep it within 80 columns (rich's width
    when stdout is not a terminal); a narrower console folds cells rather than cutting them."""
    from rich import box
    from rich.table import Table

    table = Table(
        title=f"same scene, same warm cluster, A = {A:g}",
        caption=f"met A: Â ≥ A - {MET_A_TOL:g}; below A: epochs whose observed quality sat below A",
        box=box.SIMPLE_HEAD,
        show_edge=False,
        pad_edge=False,
        collapse_padding=True,
    )
    width = max(len(s) for s, _, _ in rows)  # a strategy's name is never folded
    heads = ("strategy", "time s", "Â", "met A", "below A", "recon", "skipped", "mean r", "time ratio")
    for col in heads:
        # fold, not ellipsis: a console narrower than the table wraps a name rather than cutting it
        left = col == "strategy"
        table.add_column(
            col, justify="left" if left else "right", overflow="fold", min_width=width if left else None
        )
    base = rows[-1][2]
    for strat, out, t in rows:
        if t is None:
            table.add_row(strat, "failed", *[""] * (len(heads) - 2))
            continue
        q, mr = t.get("long_term_quality"), t.get("mean_r")
        target, below, n = _against_a(out, A)
        ratio = t["total_time_s"] / base["total_time_s"] if base and base.get("total_time_s") else None
        table.add_row(
            strat,
            f"{t['total_time_s']:.1f}",
            "n/a" if q is None else f"{q:.3f}",
            "n/a" if q is None else ("yes" if q >= target - MET_A_TOL else "no"),
            f"{below}/{n}" if n else "n/a",
            str(t["reconstructed"]),
            str(t["tasks"] - t["selected"]),
            "n/a" if mr is None else f"{mr:.2f}",
            "n/a" if ratio is None else f"{ratio:.2f}",
        )
    console.print(table)
