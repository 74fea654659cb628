"""CLI: `edgerecon replay-capture SESSION OUT_DIR --fps F`: write a recorded session into a folder at a
chosen frame rate, as a camera gateway would while filming (docs/live.md), for live-mode tests and demos."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer()


@app.command("replay-capture")
def replay_capture_cmd(
    session: Annotated[
        Path, typer.Argument(help="A session.toml, or a folder holding one or a known layout.")
    ],
    out_dir: Annotated[Path, typer.Argument(help="Empty folder to write the live session into.")],
    fps: Annotated[float, typer.Option("--fps", help="Timestamps released per second.")],
    stop_camera: Annotated[
        str | None, typer.Option("--stop-camera", help="A camera that stops mid-session.")
    ] = None,
    stop_at: Annotated[
        int | None, typer.Option("--stop-at", help="First timestamp the stopped camera does not write.")
    ] = None,
    no_end_marker: Annotated[
        bool, typer.Option("--no-end-marker", help="Stop without writing END (a gateway that died).")
    ] = False,
    frame_format: Annotated[str, typer.Option("--format", help="png (lossless) or jpg.")] = "png",
    timestamps: Annotated[
        int | None, typer.Option("--timestamps", help="Replay only the first N timestamps.")
    ] = None,
    start_delay: Annotated[
        float, typer.Option("--start-delay", help="Seconds between session.toml and the first frame.")
    ] = 0.0,
    copy_reference: Annotated[
        bool, typer.Option("--copy-reference", help="Copy the reference clouds into OUT_DIR/reference.")
    ] = False,
) -> None:
    """Replay SESSION into OUT_DIR at FPS: session.toml first, frames/<cam>/<ts:06d>.<ext> on schedule,
    END last (with its reason)."""
    from edgerecon.tasks.capture.replay_capture import replay_capture
    from edgerecon.tasks.errors import EdgereconError

    try:
        result = replay_capture(
            session,
            out_dir,
            fps=fps,
            stop_camera=stop_camera,
            stop_at=stop_at,
            start_delay_s=start_delay,
            end_marker=not no_end_marker,
            frame_format=frame_format,
            timestamps=timestamps,
            copy_reference=copy_reference,
        )
    except (ValueError, FileExistsError, EdgereconError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    span = result.finished_s - result.started_s
    typer.echo(f"manifest  {result.manifest}")
    typer.echo(
        f"replayed  {len(result.timestamps)} timestamps x {len(result.cameras)} cameras "
        f"({result.frames_written} frames) in {span:.1f} s at {fps:g} fps; "
        f"max lag {result.max_lag_s:.3f} s"
    )
    for cam, ts in result.stopped.items():
        typer.echo(f"stopped   {cam} from timestamp {ts}")
    end = f"{result.end_marker} ({result.end_reason})" if result.end_marker else "no marker"
    typer.echo(f"end       {end}")
