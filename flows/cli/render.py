"""`edgerecon render SCENARIO OUT_DIR`: write a rendered demo capture session."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer()


@app.command()
def render(
    scenario: Annotated[str, typer.Argument(help="Scenario: pickup (little motion), walk or handshake.")],
    out_dir: Annotated[Path, typer.Argument(help="Folder to write the session into.")],
    cameras: Annotated[int, typer.Option(help="Number of cameras on the arc.")] = 5,
    timestamps: Annotated[int, typer.Option(help="Number of timestamps (frames per camera).")] = 40,
    width: Annotated[int, typer.Option(help="Image width in pixels.")] = 640,
    height: Annotated[int, typer.Option(help="Image height in pixels.")] = 360,
    fps: Annotated[float, typer.Option(help="Frame rate; frame ts shows time ts / fps s.")] = 25.0,
    seed: Annotated[int, typer.Option(help="Seed of the texture and of the motion's variations.")] = 0,
    spacing: Annotated[
        float, typer.Option(help="Degrees between neighbouring axes (arc; a surround rig ignores it).")
    ] = 20.0,
    layout: Annotated[
        str,
        typer.Option(
            help="Rig: 'arc' (cameras in front, SPACING apart) or "
            "'surround' (evenly around the action centre)."
        ),
    ] = "arc",
    gt_voxel: Annotated[
        float | None,
        typer.Option(
            help="GT keeps one exact hit per voxel of this side (m); 0: all; default: one pixel's size."
        ),
    ] = None,
    overwrite: Annotated[bool, typer.Option(help="Render even if OUT_DIR holds this render.")] = False,
) -> None:
    """Render a deterministic demo capture session (ray-cast room and moving actors) with its
    per-timestamp ground-truth point clouds."""
    import time

    from edgerecon.tasks.render.session import SCENARIOS, render_session

    if scenario not in SCENARIOS:
        raise typer.BadParameter(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    start = time.perf_counter()
    try:
        manifest = render_session(
            scenario,
            out_dir,
            cameras=cameras,
            timestamps=timestamps,
            width=width,
            height=height,
            fps=fps,
            seed=seed,
            spacing_deg=spacing,
            layout=layout,
            overwrite=overwrite,
            gt_voxel=gt_voxel,
        )
    except (ValueError, FileExistsError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    elapsed = time.perf_counter() - start
    root = manifest.parent
    gt_bytes = sum(p.stat().st_size for p in (root / "gt").glob("*.ply"))
    # the suffix of the frames written (render_session's frame format), not an assumed one
    ext = next((root / "frames" / "cam0").glob("000000.*")).suffix
    last = f"{timestamps - 1:06d}"
    typer.echo(f"manifest  {manifest}")
    typer.echo(f"frames    {root / 'frames'}/cam0..cam{cameras - 1}/000000{ext} .. {last}{ext}")
    typer.echo(f"gt        {root / 'gt'}/000000.ply .. {last}.ply ({gt_bytes / 1e6:.1f} MB)")
    typer.echo(
        f"{scenario}: {cameras} cameras x {timestamps} timestamps at {width}x{height}, {fps:g} fps, "
        f"seed {seed} ({elapsed:.1f} s)"
    )
