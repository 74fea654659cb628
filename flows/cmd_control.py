"""`edgerecon replay`: run controller strategies over the testbed profile or a recorded trace.

The testbed profile defaults to a copy of ../shared/paper/testbed_profile.toml embedded below, so a clone
without ../shared still runs; `--profile FILE` reads another one.
"""

from __future__ import annotations

import json
import sys
import tomllib
from pathlib import Path
from typing import Annotated, Any

import typer

# Copy of the authors' fitted testbed constants (paper Table 2 machines); see testbed_profile.toml.
TESTBED_PROFILE_TOML = """
[bounds]
d_min = 0.005
d_max = 0.08
r_min = 0.2
r_max = 0.95

[difference_detector]
tasks_per_second = 5.0

[selected_ratio]
a = 433.2065980970387
b = 408.7275458459142
c = 0.05795142659749864

[quality_vs_threshold]
a = 0.27063058434591275
b = 11.464543751691759
c = 0.7587960488106064

[quality_vs_resolution]
a = 1.3690845352745729
b = 4.812264580079275
c = 0.956047986254025

[[servers]]
name = "server-1"
h = [6.186904829165969, 4.124880732440143, 0.1140477326972007]
o_norm = 10.324
g = [0.1016771987765127, 2.609735151185393, 7.36594987756804]
x_opt = 4
x_max = 10

[[servers]]
name = "server-2"
h = [5.1460114860852615, 2.9943873782169566, -0.007844731472244959]
o_norm = 8.0173
g = [0.06157433135916346, 3.549801161121459, 4.314966329861685]
x_opt = 4
x_max = 8
"""


def load_profile(path: Path | None = None) -> dict[str, Any]:
    """The parsed testbed profile: `path`, else the embedded copy."""
    if path is None:
        return tomllib.loads(TESTBED_PROFILE_TOML)
    try:
        return tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise typer.BadParameter(f"profile {path} cannot be read: {exc}") from exc


def build_workload(profile: dict[str, Any], trace: Path | None, tasks: int, seed: int, b: float | None):
    """A TestbedWorkload from the profile, or a TraceWorkload on the profile's servers."""
    from edgerecon.models.workloads import TestbedWorkload, TraceWorkload, profile_from

    pf = profile_from(profile)
    speed = pf["b"] if b is None else b
    if trace is not None:
        from edgerecon.tasks.trace_format import read_trace

        return TraceWorkload(read_trace(trace), pf["servers"], b=speed), pf
    return TestbedWorkload(pf["w"], pf["j"], pf["f"], pf["servers"], b=speed, n_tasks=tasks, seed=seed), pf


def config_for(pf: dict[str, Any], A: float, V: float, method: str, window: int):
    from edgerecon.models.controller import ControllerConfig

    return ControllerConfig(
        A=A,
        V=V,
        method=method,
        window_max=window,
        d_bounds=pf["d_bounds"],
        r_bounds=pf["r_bounds"],
        w0=pf["w"],
        j0=pf["j"],
        f=pf["f"],
        dd_tasks_per_s=pf["b"],
    )


def _with_trace_quality_curve(cfg: Any, wl: Any) -> Any:
    """F(r) fitted once on the trace's own per-ratio F-scores (as the paper fits it once per scene, Fig. 8);
    the testbed's curve describes openMVS on the authors' Walk, not this capture or our pipeline."""
    import dataclasses

    from edgerecon.models.curves import fit_quality_vs_ratio

    ratios, scores = wl.quality_curve()
    try:
        f = fit_quality_vs_ratio(ratios, scores)
    except RuntimeError as exc:
        typer.echo(f"F(r) could not be fitted on the trace ({exc}); keeping the testbed's F(r)", err=True)
        return cfg
    typer.echo(f"F(r) = {f[2]:.3f} - {f[0]:.3f} exp(-{f[1]:.3f} r), fitted on the trace's per-ratio F-scores")
    return dataclasses.replace(cfg, f=f)


def register(app: typer.Typer) -> None:
    @app.command()
    def replay(
        strategy: Annotated[
            str,
            typer.Option(
                help="arbitrary, fixed, sequential, baseline, traditional, oracle, a comma list, or 'all'."
            ),
        ] = "arbitrary",
        A: Annotated[float, typer.Option("--A", help="Long-term quality requirement A.")] = 0.85,
        V: Annotated[float, typer.Option("--V", help="Lyapunov balance factor V.")] = 3.0,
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
            Path | None, typer.Option(help="Testbed profile TOML (default: embedded copy).")
        ] = None,
        json_out: Annotated[
            Path | None, typer.Option("--json", help="Write results with per-epoch records.")
        ] = None,
    ) -> None:
        """Replay controller strategies in simulated time and print a summary table."""
        from dataclasses import asdict

        from edgerecon.models.replay import STRATEGIES
        from edgerecon.models.replay import replay as run_replay
        from rich.console import Console
        from rich.table import Table

        names = list(STRATEGIES) if strategy == "all" else [s.strip() for s in strategy.split(",")]
        bad = [s for s in names if s not in STRATEGIES]
        if bad:
            raise typer.BadParameter(f"strategies {bad} unknown; choose from {list(STRATEGIES)} or 'all'")
        wl, pf = build_workload(load_profile(profile), trace, tasks, seed, dd_speed)
        cfg = config_for(pf, A, V, method, window)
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
