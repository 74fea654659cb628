"""The `edgerecon` command, in typer's own layout: one module per command group, each with its own
`typer.Typer()` and its commands at module level, merged here in the order `edgerecon --help` lists them.
Every module is imported by name: a missing one is an ImportError, never a command that silently
disappears. Heavy imports stay inside the command bodies so that `edgerecon --help` is fast.

Library code raises the project's errors (`EdgereconError` and its subclasses, `ValueError`); the
commands turn bad values into `typer.BadParameter` (usage error, exit 2) and `_Commands` turns a project
error raised anywhere below a command into `error: <message>` and exit 2.
"""

from __future__ import annotations

import logging
import os

import typer
from edgerecon.tasks.errors import EdgereconError
from typer.core import TyperGroup

from . import cluster, control, dd, export, live, recon, render, run, session, view


class _Commands(TyperGroup):
    """The command group: a project error raised anywhere below a command (bad session, bad value,
    failed reconstruction) prints `error: <message>` and exits 2, never a traceback. Here rather than
    in `main` so that every way of invoking the app (the console script, typer's CliRunner) agrees."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except EdgereconError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None


# Prefect reads its logging.yml's keys from PREFECT_LOGGING_<PATH> (prefect.logging.configuration).
PREFECT_CONSOLE_LEVEL_ENV = "PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL"


def _quiet_prefect(record: logging.LogRecord) -> bool:
    """Without -v: Prefect's INFO lines (flow and task runs begun and finished, the flow's own narration)
    off the console; its warnings and errors stay."""
    return record.levelno >= logging.WARNING or not (
        record.name == "prefect" or record.name.startswith("prefect.")
    )


app = typer.Typer(
    name="edgerecon",
    cls=_Commands,
    help="Latency- and quality-aware multi-view 3D reconstruction on heterogeneous edge servers.",
    no_args_is_help=True,
    add_completion=False,
)

# The order `edgerecon --help` lists them in; `cluster` (a group of its own) last.
for _group in (session, render, dd, recon, control, run, view, export, live):
    app.add_typer(_group.app)
app.add_typer(cluster.app, name="cluster")


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log at DEBUG level.")) -> None:
    root = logging.getLogger()
    before = list(root.handlers)
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    # pycolmap's glog (COLMAP's ~90 INFO lines a task) at WARNING unless -v, here and in the worker
    # processes this command starts (they inherit it; read when pycolmap is first imported). An operator's
    # own GLOG_minloglevel wins.
    os.environ.setdefault("GLOG_minloglevel", "0" if verbose else "1")
    if not verbose:
        # distributed narrates every worker start and stop at INFO; the user wants the run's own story.
        for name in ("distributed", "tornado", "httpx", "asyncio"):
            logging.getLogger(name).setLevel(logging.WARNING)
        # Prefect's INFO lines ("Beginning flow run", "Finished in state Completed()", the flow's own
        # narration) stay in the UI (its API handler keeps INFO) and off the console, which gets one line
        # per epoch from the command (flows.runner). Prefect leaves a root handler configured here alone
        # (prefect.logging.configuration): a filter on it. Its own console handler, in the worker processes
        # this command starts, reads its level from the environment when prefect is first imported.
        for handler in root.handlers:
            if handler not in before:  # only the handler made here, never an embedding program's
                handler.addFilter(_quiet_prefect)
        os.environ.setdefault(PREFECT_CONSOLE_LEVEL_ENV, "WARNING")


def main() -> None:
    """Console entry point: a project error (bad session, failed reconstruction, bad trace) prints its
    message and exits 2 instead of a traceback (`_Commands`; this catch covers errors raised while the
    commands are built)."""
    try:
        app()
    except EdgereconError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise SystemExit(2) from None
