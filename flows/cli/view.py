"""`edgerecon view OUT`: serve rerun's web viewer for a session's recording on this box (`flows.viewer`)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from edgerecon.flows.viewer import GRPC_PORT, LOOPBACK, WEB_PORT, start_live_viewer
from edgerecon.tasks.errors import OutputFolderError

app = typer.Typer()


@app.command()
def view(
    out: Annotated[Path, typer.Argument(help="A run's output folder (holds report.json).")],
    port: Annotated[int, typer.Option(help="Port of the viewer page (0: a free one).")] = WEB_PORT,
    grpc_port: Annotated[int, typer.Option(help="Port the page loads the recording from.")] = GRPC_PORT,
    bind: Annotated[
        str,
        typer.Option(
            help="Address to listen on: loopback by default; 0.0.0.0 (or the truck's address) lets other "
            "machines on that network open it."
        ),
    ] = LOOPBACK,
    follow: Annotated[
        bool, typer.Option(help="Keep logging what a running session adds until its report says complete.")
    ] = True,
    max_points: Annotated[int, typer.Option(help="Most points per cloud shown.")] = 200_000,
    frame_width: Annotated[int, typer.Option(help="Width of the camera images shown (px).")] = 320,
) -> None:
    """Serve rerun's web viewer for OUT (a finished or running session) on this box and print its
    URL; the recording is also written to OUT/viewer/session.rrd. Ctrl-C stops it."""
    import signal

    from edgerecon.tasks.recording import RecordingOptions

    try:
        options = RecordingOptions(max_points=max_points, frame_width=frame_width)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    if not out.is_dir():  # `run` creates OUT before it starts: a missing one is a wrong path
        raise OutputFolderError(out, "does not exist (give a run's --out)")
    if not (out / "report.json").exists():
        typer.echo(f"note: {out} has no report.json yet; waiting for the session's first epoch", err=True)
    url, stop = start_live_viewer(
        out, bind=bind, port=port, grpc_port=grpc_port, follow=follow, options=options
    )

    def on_term(*_: object) -> None:  # a service manager's stop: the same clean end as Ctrl-C
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    typer.echo(f"viewer    {url}")
    typer.echo(f"recording {out / 'viewer' / 'session.rrd'} (open it elsewhere with `rerun session.rrd`)")
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        stop()
