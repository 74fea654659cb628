"""`edgerecon replay`: run controller strategies over the testbed profile or a recorded trace.

The testbed profile defaults to the authors' constants in models/testbed.py (the values of
../shared/paper/testbed_profile.toml), so a clone without ../shared still runs; `--profile FILE` reads
another one.
"""

from __future__ import annotations

import json
import sys
import tomllib
from pathlib import Path
from typing import Annotated, Any

import typer
from edgerecon.models.defaults import DEFAULT_A, DEFAULT_V

app = typer.Typer()

# models is imported inside the functions: `edgerecon --help` loads every command module (flows/cli/).


def read_profile(path: Path | None = None) -> dict[str, Any]:
    """The parsed testbed profile: `path` (a usage error when it cannot be read), else the authors'
    testbed (`models.testbed.load_profile`, what code outside the CLI reads)."""
    if path is None:
        from edgerecon.models import testbed

        return testbed.load_profile()
    try:
        return tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise typer.BadParameter(f"profile {path} cannot be read: {exc}") from exc


def build_workload(profile: dict[str, Any], trace: Path | None, tasks: int, seed: int, b: float | None):
    """A TestbedWorkload from the profile, or a TraceWorkload on the profile's servers."""
    from edgerecon.models.simulation.workloads import TestbedWorkload, TraceWorkload, profile_from

    pf = profile_from(profile)
    speed = pf["b"] if b is None else b
    if trace is not None:
        from edgerecon.tasks.measure.trace_format import read_trace

        return TraceWorkload(read_trace(trace), pf["servers"], b=speed), pf
    return TestbedWorkload.from_profile(pf, b=speed, n_tasks=tasks, seed=seed), pf


def _with_trace_quality_curve(cfg: Any, wl: Any) -> Any:
    """F(r) fitted once on the trace's own per-ratio F-scores (as the paper fits it once per scene, Fig. 8);
    the testbed's curve describes openMVS on the authors' Walk, not this capture or our pipeline."""
    from edgerecon.models.controller import with_quality_curve

    try:
        out = with_quality_curve(cfg, *wl.quality_curve())
    except RuntimeError as exc:
        typer.echo(f"F(r) could not be fitted on the trace ({exc}); keeping the testbed's F(r)", err=True)
        return cfg
    f = out.f
    typer.echo(f"F(r) = {f[2]:.3f} - {f[0]:.3f} exp(-{f[1]:.3f} r), fitted on the trace's per-ratio F-scores")
    return out


@app.command()
def replay(
    strategy: Annotated[
        str,
        typer.Option(
            help="arbitrary, fixed, sequential, baseline, traditional, oracle, a comma list, or 'all'."
        ),
    ] = "arbitrary",
    A: Annotated[float, typer.Option("--A", help="Long-term quality requirement A.")] = DEFAULT_A,
    V: Annotated[float, typer.Option("--V", help="Lyapunov balance factor V.")] = DEFAULT_V,
    trace: Annotated[Path | None, typer.Option(help="Replay a recorded edgerecon-trace/1 file.")] = None,
    tasks: Annotated[int, typer.Option(help="Tasks of the testbed workload.")] = 2000,
    seed: Annotated[int, typer.Option(help="Seed of the testbed workload's content and noise.")] = 0,
    method: Annotated[str, typer.Option(help="P3/P4 solver: exact or gekko.")] = "exact",
    window: Annotated[int, typer.Option(help="|I|^m of Fixed.V; the first window of Arb.V.")] = 50,
    dd_speed: Annotated[
        float | None, typer.Option("--b", help="DD speed b, tasks/s (default: profile's).")
    ] = None,
    delta: Annotated[float, typer.Option(help="Profiling cost delta in seconds (Table 3).")] = 10.0,
    profile: Annotated[
        Path | None, typer.Option(help="Testbed profile TOML (default: the authors' testbed).")
    ] = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Write results with per-epoch records.")
    ] = None,
) -> None:
    """Replay controller strategies in simulated time and print a summary table."""
    from dataclasses import asdict

    from edgerecon.models.controller import config_for
    from edgerecon.models.simulation.replay import STRATEGIES
    from edgerecon.models.simulation.replay import replay as run_replay
    from rich.console import Console
    from rich.table import Table

    names = list(STRATEGIES) if strategy == "all" else [s.strip() for s in strategy.split(",")]
    bad = [s for s in names if s not in STRATEGIES]
    if bad:
        raise typer.BadParameter(f"strategies {bad} unknown; choose from {list(STRATEGIES)} or 'all'")
    wl, pf = build_workload(read_profile(profile), trace, tasks, seed, dd_speed)
    try:
        cfg = config_for(pf, A, V, method, window)
    except ValueError as exc:  # the controller's own check of its configuration, with the value
        raise typer.BadParameter(str(exc)) from exc
    if trace is not None:
        cfg = _with_trace_quality_curve(cfg, wl)
    results = [run_replay(wl, s, cfg, delta_s=delta) for s in names]
    src = f"trace {trace}" if trace else f"testbed profile, {wl.n_tasks} tasks, seed {seed}"
    table = Table(title=f"replay: {src}, A={A}, V={V}, b={wl.b:g} tasks/s, {method}")
    for col in (
        "strategy",
        "total s",
        "+profiling s",
        "executed",
        "mean r",
        "A-hat",
        "|A-hat - A|",
        "idle srv s",
        "idle DD s",
        "epochs",
    ):
        table.add_column(col, justify="right")
    for r in results:
        table.add_row(
            r.strategy,
            f"{r.total_time_s:.1f}",
            f"{r.profiling_s:.0f}",
            str(r.executed_tasks),
            f"{r.mean_r:.3f}",
            f"{r.long_term_quality:.4f}",
            f"{r.abs_quality_gap:.4f}",
            f"{r.idle_server_s:.1f}",
            f"{r.idle_dd_s:.1f}",
            str(r.epochs),
        )
    # Piped or in CI there is no terminal width: keep every column readable.
    Console(width=None if sys.stdout.isatty() else 140).print(table)
    if json_out is not None:
        json_out.write_text(json.dumps([asdict(r) for r in results], default=float) + "\n")
        typer.echo(f"wrote {json_out}")
