"""CLI: `edgerecon inspect SESSION`: open a capture session (a session.toml or a folder in a known
layout), validate it and print its cameras, timestamps, frame sources, reference and scene. A bad
session prints the error's message and exits with status 2 (no traceback)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer()


@app.command()
def inspect(
    session: Annotated[
        Path, typer.Argument(help="A session.toml, or a folder holding one or a known layout.")
    ],
    quick: Annotated[
        bool, typer.Option("--quick", help="Do not decode every image frame (opening checks only).")
    ] = False,
) -> None:
    """Validate SESSION; print cameras (id, size, centre), timestamps, sources, reference, scene.
    Every image frame is decoded (unless --quick): an unreadable one is listed, exit status 2."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.capture.validate import check_frames
    from edgerecon.tasks.errors import EdgereconError

    try:
        s = CaptureSession.open(session)
    except EdgereconError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    for line in describe(s):
        typer.echo(line)
    problems = [] if quick else check_frames(s, limit=50)
    for problem in problems:
        typer.echo(f"error: {problem}", err=True)
    if problems:
        typer.echo(
            f"error: {len(problems)}{'+' if len(problems) >= 50 else ''} unreadable or "
            "mis-sized frames (the DD of a run skips their tasks: Selection.unreadable)",
            err=True,
        )
        raise typer.Exit(2)


def describe(s: object) -> list[str]:
    """The lines `inspect` prints for an open `CaptureSession`."""
    from edgerecon.tasks.capture.session import CaptureSession

    if not isinstance(s, CaptureSession):
        raise TypeError(f"{type(s)=} but expected CaptureSession")
    ts = s.timestamps
    span = f"{ts[0]}..{ts[-1]}" if ts == list(range(ts[0], ts[-1] + 1)) else ", ".join(map(str, ts[:8]))
    lines = [
        f"session {s.name}: {len(s.cameras)} cameras x {len(ts)} timestamps ({span}) at {s.fps:g} fps",
        f"  from {s.manifest_path or s.root}"
        + ("" if s.manifest_path else " (known layout, no session.toml)"),
        "cameras:",
    ]
    for c in s.cameras:
        src = s.sources[c.id]
        kind = getattr(src, "kind", type(src).__name__)
        x, y, z = c.center
        lines.append(
            f"  {c.id:<14} {c.width}x{c.height}  centre ({x:+.3f}, {y:+.3f}, {z:+.3f}) m  "
            f"f={c.K[0, 0]:.1f}px  {kind}: {_rel(src.path, s.root)}"
        )
    if s.reference is None:
        lines.append("reference: none")
    else:
        lines.append(f"reference: {s.reference.kind} clouds in {_rel(s.reference.path, s.root)}")
    sc = s.scene
    if sc.depth_range is None and sc.bbox_min is None:
        lines.append("scene: no extent known")
    else:
        depth = "?" if sc.depth_range is None else f"{sc.depth_range[0]:g}-{sc.depth_range[1]:g} m"
        box = "?" if sc.bbox_min is None else f"{list(sc.bbox_min)} .. {list(sc.bbox_max or [])}"
        lines.append(f"scene: depth {depth}, bbox {box}")
    return lines


def _rel(path: Path, root: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(root))
    except ValueError:
        return str(path)
