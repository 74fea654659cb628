"""CLI: `edgerecon reconstruct`, `gold`, `trace` and `profile` (reconstruction, references, traces and
machine profiles). Heavy imports stay inside the command bodies."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

RATIOS = "1,0.8,0.6,0.5,0.4,0.3,0.2"
PROFILE_OUT = Path("profile.toml")


def _ratios(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise typer.BadParameter(f"{text!r} is not a comma-separated list of ratios") from exc
    if not values or any(not 0 < v <= 1 for v in values):
        raise typer.BadParameter(f"{text!r}: ratios must lie in (0, 1]")
    return values


def _default_out(session_path: Path) -> Path:
    return Path("out") / (session_path.stem if session_path.is_file() else session_path.name)


def register(app: typer.Typer) -> None:
    @app.command()
    def reconstruct(
        session: Annotated[Path, typer.Argument(help="A session.toml or a session folder.")],
        timestamp: Annotated[int, typer.Option("--timestamp", "-t", help="Timestamp (task) to reconstruct.")],
        ratio: Annotated[
            float, typer.Option("--ratio", "-r", help="Image resizing ratio r in (0, 1].")
        ] = 1.0,
        out: Annotated[
            Path | None, typer.Option("--out", help="Output folder (default out/<session>).")
        ] = None,
        backend: Annotated[str, typer.Option(help="Reconstruction backend: auto, cpu or cuda.")] = "auto",
        overwrite: Annotated[bool, typer.Option(help="Reconstruct again even if the output exists.")] = False,
    ) -> None:
        """Reconstruct one task at ratio r; prints its record (time per stage, points, cloud path)."""
        from edgerecon.tasks.reconstruct import reconstruct_task_safe
        from edgerecon.tasks.session import CaptureSession

        s = CaptureSession.open(session)
        rec = reconstruct_task_safe(
            s, timestamp, ratio, out or _default_out(session), backend=backend, overwrite=overwrite
        )
        fields = (
            "timestamp",
            "r",
            "status",
            "reason",
            "backend",
            "stages",
            "points",
            "sparse_points",
            "cloud",
        )
        typer.echo(json.dumps({k: getattr(rec, k, None) for k in fields}, default=str, indent=2))
        if rec.status != "ok":
            raise typer.Exit(1)

    @app.command()
    def gold(
        session: Annotated[Path, typer.Argument(help="A session.toml or a session folder.")],
        out: Annotated[
            Path | None, typer.Option("--out", help="Output folder (default out/<session>).")
        ] = None,
        scale: Annotated[float, typer.Option(help="Ratio of the golden clouds (1 = full resolution).")] = 1.0,
        timestamps: Annotated[
            str | None, typer.Option(help="Comma-separated timestamps (default all).")
        ] = None,
    ) -> None:
        """Reconstruct every timestamp at r = 1: the golden reference clouds of a real capture (OUT/gold/)."""
        from edgerecon.tasks.quality import make_gold
        from edgerecon.tasks.session import CaptureSession

        s = CaptureSession.open(session)
        ts = [int(v) for v in timestamps.split(",")] if timestamps else None
        folder = make_gold(s, out or _default_out(session), ts, scale=scale)
        n = len(list(folder.glob("*.ply")))
        typer.echo(f"{n} golden clouds in {folder}")

    @app.command()
    def trace(
        session: Annotated[Path, typer.Argument(help="A session.toml or a session folder.")],
        out: Annotated[Path, typer.Option("--out", help="Trace file to write (.json or .json.gz).")],
        ratios: Annotated[str, typer.Option(help="Comma-separated ratios, relative to --scale.")] = RATIOS,
        scale: Annotated[
            float, typer.Option(help="Native-size factor of ratio 1 (e.g. 0.5 records half resolution).")
        ] = 1.0,
        reach: Annotated[
            int, typer.Option(help="How many following timestamps get DD and staleness scores.")
        ] = 50,
        timestamps: Annotated[
            str | None, typer.Option(help="Comma-separated timestamps or a range a:b (default all).")
        ] = None,
        work: Annotated[
            Path | None, typer.Option(help="Folder of task outputs, reused when resuming.")
        ] = None,
        tau: Annotated[
            float | None, typer.Option(help="F-score threshold in metres (default from the scene).")
        ] = None,
        backend: Annotated[str, typer.Option(help="Reconstruction backend: auto, cpu or cuda.")] = "auto",
    ) -> None:
        """Record a trace: per timestamp and ratio the time, points and F-score; DD and staleness scores."""
        from edgerecon.tasks.session import CaptureSession
        from edgerecon.tasks.trace import record_trace

        s = CaptureSession.open(session)
        ts: list[int] | None = None
        if timestamps and ":" in timestamps:
            a, b = timestamps.split(":")
            ts = [t for t in s.timestamps if int(a) <= t < int(b)]
        elif timestamps:
            ts = [int(v) for v in timestamps.split(",")]
        path = record_trace(
            s,
            out,
            _ratios(ratios),
            scale=scale,
            reach=reach,
            timestamps=ts,
            work_dir=work,
            tau=tau,
            backend=backend,
            progress=typer.echo,
        )
        typer.echo(f"wrote {path}")

    @app.command()
    def profile(
        session: Annotated[
            Path | None, typer.Argument(help="Session to time (default: a small rendered one).")
        ] = None,
        out: Annotated[Path, typer.Option("--out", help="Profile TOML to write.")] = PROFILE_OUT,
        ratios: Annotated[
            str, typer.Option(help="Ratios timed one task alone (>= 3, up to 1).")
        ] = "0.25,0.5,0.75,1",
        xs: Annotated[str, typer.Option(help="Counts of concurrent tasks timed (>= 3).")] = "1,2,3",
        ref_ratio: Annotated[
            float | None, typer.Option(help="Ratio of the concurrent runs (default the largest).")
        ] = None,
        name: Annotated[
            str | None, typer.Option(help="Server name in the profile (default the host name).")
        ] = None,
    ) -> None:
        """Measure this machine: time of one task against r, O(r); of x tasks at once, P(x) (Sec. 4.3)."""
        import tempfile

        from edgerecon.tasks.profile import profile_machine
        from edgerecon.tasks.session import CaptureSession

        xs_list = [int(v) for v in xs.split(",")]
        with tempfile.TemporaryDirectory(prefix="edgerecon-profile-session-") as tmp:
            if session is None:
                from edgerecon.tasks.render import render_session

                session = render_session(
                    "walk", Path(tmp), cameras=5, timestamps=max(xs_list), width=640, height=360
                )
            s = CaptureSession.open(session)
            prof = profile_machine(s, out, _ratios(ratios), xs_list, ref_ratio=ref_ratio, name=name)
        typer.echo(
            f"O(r) h = {prof.h}, o_norm = {prof.o_norm:.3f} s; P(x) g = {prof.g}; "
            f"x_opt = {prof.x_opt}, x_max = {prof.x_max}"
        )
        typer.echo(f"wrote {out}")
