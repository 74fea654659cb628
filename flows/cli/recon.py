"""CLI: `edgerecon reconstruct`, `gold`, `trace` and `profile` (reconstruction, references, traces and
machine profiles). Heavy imports stay inside the command bodies."""

from __future__ import annotations

import contextlib
import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from edgerecon.tasks.recon.config import ReconConfig

app = typer.Typer()

RATIOS = "1,0.8,0.6,0.5,0.4,0.3,0.2"
DEFAULT_PRESET = "fast"  # = tasks.recon.reconstruct.DEFAULT_PRESET (not imported: this module stays light)
PROFILE_OUT = Path("profile.toml")


def _ratios(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise typer.BadParameter(f"{text!r} is not a comma-separated list of ratios") from exc
    if not values or any(not 0 < v <= 1 for v in values):
        raise typer.BadParameter(f"{text!r}: ratios must lie in (0, 1]")
    return values


def _ratio(value: float) -> float:
    """`--ratio`: a resizing ratio in (0, 1] (a callback, so `-r 0` is a usage error, exit 2)."""
    if not (0.0 < value <= 1.0):  # NaN fails this too
        raise typer.BadParameter(f"r = {value!r} but a resizing ratio lies in (0, 1]")
    return value


def _timestamps(text: str | None, session_ts: list[int], session: object = None) -> list[int] | None:
    """`--timestamps`: None (all), "a:b" (those of the session in [a, b)) or a comma-separated list.
    A timestamp the session does not hold is an error (before anything is written)."""
    if not text:
        return None
    try:
        if ":" in text:
            a, b = text.split(":")
            out = [t for t in session_ts if int(a) <= t < int(b)]
            if not out:
                raise typer.BadParameter(
                    f"the range {text!r} holds none of the session's timestamps {_span(session_ts)}"
                )
            return out
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise typer.BadParameter(f"{text!r} is not a list of timestamps or a range a:b") from exc
    for t in out:
        _check_timestamp(t, session_ts, session)
    return out


def _span(ts: list[int]) -> str:
    return f"{ts[0]}..{ts[-1]}" if ts == list(range(ts[0], ts[-1] + 1)) else str(ts[:8])


def _check_timestamp(t: int, session_ts: list[int], session: object) -> None:
    from edgerecon.tasks.errors import SessionError

    if t not in session_ts:
        raise SessionError(
            f"timestamp {t} is not in the session (it holds {len(session_ts)}: {_span(session_ts)})",
            file=getattr(session, "manifest_path", None) or getattr(session, "root", None),
            timestamp=t,
        )


def _preset_config(preset: str) -> ReconConfig:
    """The configuration of ``preset``; an unknown one is a usage error on --preset."""
    from edgerecon.tasks.recon.config import preset_config

    try:
        return preset_config(preset)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--preset") from exc


def _default_out(session_path: Path) -> Path:
    return Path("out") / (session_path.stem if session_path.is_file() else session_path.name)


def _bars():  # -> rich.progress.Progress
    """The progress bars of the long commands (gold, trace, profile), on stderr: drawn live on a
    terminal, once at the end otherwise (rich's own choice), so a redirected stdout stays clean."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[last]}"),
        TimeRemainingColumn(),
        console=Console(stderr=True),
    )


@contextlib.contextmanager
def _log_steps(bar, logger_name: str, prefix: str, description: str, total: int) -> Iterator[None]:
    """A bar advanced by each INFO record of ``logger_name`` that starts with ``prefix`` (the steps a
    task function logs without taking a progress callback); the record shows beside the bar."""
    job = bar.add_task(description, total=total, last="")

    class _Step(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            msg = record.getMessage()
            if msg.startswith(prefix):
                bar.update(job, advance=1, last=msg.removeprefix(prefix))

    handler = _Step(logging.INFO)
    log = logging.getLogger(logger_name)
    log.addHandler(handler)
    try:
        yield
    finally:
        log.removeHandler(handler)


@app.command()
def reconstruct(
    session: Annotated[Path, typer.Argument(help="A session.toml or a session folder.")],
    timestamp: Annotated[int, typer.Option("--timestamp", "-t", help="Timestamp (task) to reconstruct.")],
    ratio: Annotated[
        float, typer.Option("--ratio", "-r", help="Image resizing ratio r in (0, 1].", callback=_ratio)
    ] = 1.0,
    out: Annotated[Path | None, typer.Option("--out", help="Output folder (default out/<session>).")] = None,
    backend: Annotated[str, typer.Option(help="Reconstruction backend: auto, cpu or cuda.")] = "auto",
    preset: Annotated[
        str, typer.Option(help="Reconstruction preset (the session flow's by default).")
    ] = DEFAULT_PRESET,
    overwrite: Annotated[bool, typer.Option(help="Reconstruct again even if the output exists.")] = False,
) -> None:
    """Reconstruct one task at ratio r; prints its record (time per stage, points, cloud path)."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.recon.reconstruct import reconstruct_task_safe

    s = CaptureSession.open(session)
    _check_timestamp(timestamp, s.timestamps, s)
    config = _preset_config(preset)
    rec = reconstruct_task_safe(
        s,
        timestamp,
        ratio,
        out or _default_out(session),
        backend=backend,
        config=config,
        overwrite=overwrite,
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
    from edgerecon.flows.artifacts import rounded  # seconds 1 decimal, r 2 (people read this)

    shown = {k: rounded("stages_s" if k == "stages" else k, getattr(rec, k, None)) for k in fields}
    typer.echo(json.dumps(shown, default=str, indent=2))
    if rec.status != "ok":
        raise typer.Exit(1)


@app.command()
def gold(
    session: Annotated[Path, typer.Argument(help="A session.toml or a session folder.")],
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Gold folder (default edgerecon-out/<session name>/gold here)."),
    ] = None,
    preset: Annotated[
        str, typer.Option(help="Reconstruction preset; use the one the session flow runs.")
    ] = DEFAULT_PRESET,
    ratio: Annotated[
        float,
        typer.Option(
            "--ratio", "--scale", help="Ratio of the clouds (1 = full resolution).", callback=_ratio
        ),
    ] = 1.0,
    backend: Annotated[str, typer.Option(help="Reconstruction backend: auto, cpu or cuda.")] = "auto",
    timestamps: Annotated[
        str | None, typer.Option(help="Comma-separated timestamps or a range a:b (default all).")
    ] = None,
    overwrite: Annotated[
        bool, typer.Option(help="Rebuild every cloud, replacing a reference of another configuration.")
    ] = False,
) -> None:
    """The golden reference clouds of a real capture: every timestamp reconstructed at r = 1 with one
    configuration (default: the session flow's preset), recorded in OUT/reference.json."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.errors import SessionError
    from edgerecon.tasks.quality import default_gold_dir, make_gold

    s = CaptureSession.open(session)
    if out is None:
        out = default_gold_dir(s)
        if out.resolve().is_relative_to(s.root.resolve()):
            raise typer.BadParameter(
                f"the default {out} lies inside the capture folder {s.root} (which may be read-only): "
                "run from another folder or pass --out",
                param_hint="--out",
            )
    ts = _timestamps(timestamps, s.timestamps, s)
    total = len(s.timestamps if ts is None else ts)
    failed: list[int] = []
    with _bars() as bar:
        job = bar.add_task(f"gold {s.name}", total=total, last="")

        def step(p) -> None:
            if p.status == "failed":
                failed.append(p.timestamp)
            bar.update(job, completed=p.done, last=f"t={p.timestamp} {p.status} {p.seconds:.1f}s")

        try:
            folder = make_gold(
                s, out, ts, preset=preset, backend=backend, ratio=ratio, overwrite=overwrite, progress=step
            )
        except (SessionError, ValueError) as exc:
            bar.stop()
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from exc
    n = len(list(folder.glob("[0-9]*.ply")))
    typer.echo(f"{n} golden clouds ({preset}, r = {ratio:g}) in {folder}")
    if failed:
        typer.echo(f"{len(failed)} timestamps failed: {failed} (see {folder}/reference.json)", err=True)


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
    work: Annotated[Path | None, typer.Option(help="Folder of task outputs, reused when resuming.")] = None,
    tau: Annotated[
        float | None, typer.Option(help="F-score threshold in metres (default from the scene).")
    ] = None,
    backend: Annotated[str, typer.Option(help="Reconstruction backend: auto, cpu or cuda.")] = "auto",
    preset: Annotated[
        str, typer.Option(help="Reconstruction preset (the session flow's by default).")
    ] = DEFAULT_PRESET,
) -> None:
    """Record a trace: per timestamp and ratio the time, points and F-score; DD and staleness scores."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.measure.trace import record_trace

    s = CaptureSession.open(session)
    config = _preset_config(preset)
    ts = _timestamps(timestamps, s.timestamps, s)
    n = len(s.timestamps if ts is None else ts)
    with _bars() as bar:
        recon = bar.add_task(f"trace {s.name}: reconstructions", total=n, last="")
        stale = bar.add_task("staleness", total=n, last="")

        def say(msg: str) -> None:  # record_trace's progress lines, above the bars
            bar.console.print(msg)
            if msg.startswith("timestamp "):
                bar.advance(recon)
            elif msg.startswith("staleness of "):
                bar.update(recon, completed=n)  # the reconstructions are done by now
                bar.advance(stale)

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
            config=config,
            progress=say,
        )
        bar.update(recon, completed=n)
        bar.update(stale, completed=n)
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

    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.measure.profile import profile_machine

    xs_list = [int(v) for v in xs.split(",")]
    with tempfile.TemporaryDirectory(prefix="edgerecon-profile-session-") as tmp:
        if session is None:
            from edgerecon.tasks.render.session import render_session

            session = render_session(
                "walk", Path(tmp), cameras=5, timestamps=max(xs_list), width=640, height=360
            )
        s = CaptureSession.open(session)
        ratio_list = _ratios(ratios)
        with (
            _bars() as bar,
            _log_steps(
                bar,
                "edgerecon.tasks.measure.profile",
                "profile: ",
                f"profile {s.name}: timed runs",
                len(ratio_list) + len(xs_list),
            ),
        ):
            prof = profile_machine(s, out, ratio_list, xs_list, ref_ratio=ref_ratio, name=name)
    typer.echo(
        f"O(r) h = {prof.h}, o_norm = {prof.o_norm:.3f} s; P(x) g = {prof.g}; "
        f"x_opt = {prof.x_opt}, x_max = {prof.x_max}"
    )
    typer.echo(f"wrote {out}")
