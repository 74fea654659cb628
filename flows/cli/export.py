"""CLI: `edgerecon export OUT --format colmap|ply|las` (the clouds and the rig in formats other tools open;
`tasks.export`). Heavy imports stay inside the command body."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer()


class Format(StrEnum):
    colmap = "colmap"
    ply = "ply"
    las = "las"


@app.command()
def export(
    out: Annotated[Path, typer.Argument(help="A run's output folder (holds report.json and tasks/).")],
    fmt: Annotated[
        Format,
        typer.Option(
            "--format",
            "-f",
            help="ply: each reconstructed timestamp's cloud; las: the same as LAS (Potree, "
            "CloudCompare); colmap: a COLMAP text model of the rig per timestamp (known poses, the "
            "cloud as its points with their tracks).",
        ),
    ],
    timestamp: Annotated[
        list[int] | None,
        typer.Option(
            "--timestamp", "-t", help="A timestamp to export (repeat it; default every reconstructed one)."
        ),
    ] = None,
    dest: Annotated[Path | None, typer.Option(help="Export folder (default OUT/export).")] = None,
    session: Annotated[
        Path | None,
        typer.Option(help="The capture session (default the one report.json names); colmap only."),
    ] = None,
    images: Annotated[
        bool, typer.Option(help="colmap: write the timestamp's frames into images/ beside sparse/0.")
    ] = True,
    overwrite: Annotated[bool, typer.Option(help="Write again what is already exported.")] = False,
) -> None:
    """Export a run's reconstructed timestamps: PLY clouds (dest/ply/<ts>.ply), LAS clouds
    (dest/las/<ts>.las: Potree, CloudCompare) or COLMAP text models
    (dest/colmap/<ts>/sparse/0 with cameras.txt at full-resolution intrinsics, images.txt with the
    known world-to-camera poses, points3D.txt from the cloud; images/ with the frames) that COLMAP,
    MeshLab, CloudCompare or nerfstudio open."""
    from edgerecon.tasks.errors import OutputFolderError
    from edgerecon.tasks.export import export as run_export

    if not out.is_dir():
        raise OutputFolderError(out, "does not exist (give a run's --out)")
    done = run_export(
        out,
        fmt.value,
        timestamps=timestamp or None,
        dest=dest,
        session=session,
        images=images,
        overwrite=overwrite,
    )
    if not done:
        typer.echo(f"{out} holds no reconstructed task yet: nothing exported", err=True)
        raise typer.Exit(1)
    for e in done:
        typer.echo(
            f"ts {e.timestamp:>6}  r={e.r:.2f}  {e.points:>8} points  {e.path}"
            + (f"  ({e.left_out} seen by fewer than 2 images left out)" if e.left_out else "")
            + ("  (already there)" if e.kept else "")
        )
    where = done[0].path.parent
    typer.echo(f"{len(done)} timestamp{'s' if len(done) != 1 else ''} exported as {fmt.value} in {where}")
