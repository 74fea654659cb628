"""CLI: `edgerecon dd SESSION --threshold D`: run the difference detector (paper Sec. 4.2) over a whole
session, print a summary and write the selection as JSON. Heavy imports stay inside the command body."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer()


@app.command()
def dd(
    session: Annotated[Path, typer.Argument(help="A session.toml or a session folder.")],
    threshold: Annotated[
        float,
        typer.Option("--threshold", "-d", min=0.0, max=1.0, help="Difference threshold d in [0, 1]."),
    ],
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Selection JSON to write (default dd-<session>-<d>.json)."),
    ] = None,
    fast: Annotated[
        bool,
        typer.Option(
            "--fast/--reference", help="Fast sampled metric, or the plain full-resolution reference."
        ),
    ] = True,
    scale: Annotated[
        float,
        typer.Option(min=0.01, max=1.0, help="Fast metric: sampled share of the linear resolution."),
    ] = 0.25,
    max_selected: Annotated[
        int | None, typer.Option(min=1, help="End the window once this many tasks are selected.")
    ] = None,
) -> None:
    """Select the tasks of SESSION whose frames differ from the last selected ones by more than d."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.difference import DifferenceDetector

    s = CaptureSession.open(session)
    detector = DifferenceDetector(s, fast=fast, scale=scale)
    sel = detector.select(s.timestamps, threshold, max_selected=max_selected)
    scores = list(sel.scores.values())
    mean = sum(scores) / len(scores) if scores else 0.0
    total = sel.decode_s + sel.diff_s
    mode = f"fast (scale {scale})" if fast else "reference (full resolution)"
    typer.echo(
        f"session {s.name}: {len(s.camera_ids)} cameras, {len(s.timestamps)} tasks; DD {mode}, d={threshold}"
    )
    typer.echo(f"consumed {len(sel.consumed)} tasks, selected {len(sel.selected)} (ratio {sel.ratio:.3f})")
    typer.echo(
        f"mean score {mean:.4f}; decode {sel.decode_s:.2f} s, difference {sel.diff_s:.2f} s, "
        f"{len(sel.consumed) / total if total > 0 else float('inf'):.1f} tasks/s"
    )
    typer.echo(f"selected: {sel.selected}")
    path = out or Path(f"dd-{s.name}-{threshold:g}.json")
    payload = {
        "session": str(s.manifest_path or s.root),
        "fast": fast,
        "scale": scale if fast else 1.0,
        **sel.to_dict(),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2) + "\n")
    typer.echo(f"wrote {path}")
