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


def main() -> None:
    """Console entry point: a project error (bad session, failed reconstruction, bad trace) prints its
    message and exits 2 instead of a traceback (`_Commands`; this catch covers errors raised while the
    commands are built)."""
    try:
        app()
    except EdgereconError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise SystemExit(2) from None
