"""What every benchmark report records about when and where it ran, the warm box the session-flow
benchmarks run on, their scenes, and one run of the session flow there."""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import platform
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edgerecon.tasks.measure.machine import cpu_model

RESULTS = Path(__file__).resolve().parent / "results"
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def env_list(name: str, default: tuple[str, ...]) -> list[str]:
    """The comma-separated names in environment variable `name` (a benchmark's choice of scenes or
    strategies); `default` when it is unset or names none."""
    v = os.environ.get(name, "")
    return [x.strip() for x in v.split(",") if x.strip()] or list(default)


def machine() -> dict[str, Any]:
    cpu = cpu_model()
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "when": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }


def write_report(name: str, report: dict[str, Any]) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    report = {"machine": machine(), **report}
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(report, indent=2, sort_keys=False) + "\n")
    print(f"wrote {path}")
    return path


def run_root(name: str) -> Path:
    """A fresh folder for the runs of session benchmark `name`; the session flows' cache (the server and
    F(r) profiles) goes in it too, unless EDGERECON_CACHE_DIR says where."""
    root = Path(tempfile.mkdtemp(prefix=f"edgerecon-bench-{name}-"))
    os.environ.setdefault("EDGERECON_CACHE_DIR", str(root / "cache"))
    return root


def rendered_scene(
    scenario: str, out: Path, timestamps: int, references: str, **params: Any
) -> tuple[Path, dict[str, Any]]:
    """`render_session(scenario, out, timestamps=..., **params)`: its manifest, and what the scene is for
    the report (the render's parameters and seconds, `references` saying what the references are)."""
    from edgerecon.tasks.render.session import render_session

    t0 = time.perf_counter()
    manifest = render_session(scenario, out, timestamps=timestamps, **params)
    info = {
        "kind": "rendered",
        "scenario": scenario,
        "timestamps": timestamps,
        **params,
        "render_s": time.perf_counter() - t0,
        "references": references,
    }
    return manifest, info


def shared_capture(name: str) -> Path:
    """The real capture `name` in ../shared/data; FileNotFoundError when this box has none (the benchmarks
    skip the scene)."""
    src = SHARED_DATA / name
    if not src.is_dir():
        raise FileNotFoundError(f"{src} is absent")
    return src


def real_scene(name: str, root: Path, timestamps: int | None = None) -> tuple[Path, str, dict[str, Any]]:
    """The real capture `name` (`shared_capture`) with golden references made at r = 1 with the flow's
    preset into ``root/name/gold`` (or ``$EDGERECON_BENCH_GOLD/name/gold``, kept between runs): (capture
    folder, gold folder, what the scene is). A ``timestamps`` below the capture's is refused (the flow
    runs the whole session)."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.quality import make_gold
    from edgerecon.tasks.recon.reconstruct import DEFAULT_PRESET

    src = shared_capture(name)
    sess = CaptureSession.open(src)
    if timestamps is not None and timestamps < len(sess.timestamps):
        raise ValueError(
            f"{name}: SESSION_BENCH_TIMESTAMPS={timestamps} < {len(sess.timestamps)} is not supported "
            "for a real capture (the flow runs the whole session)"
        )
    t0 = time.perf_counter()
    # EDGERECON_BENCH_GOLD: a folder whose <name>/gold an earlier benchmark made (make_gold keeps its clouds
    # of the same configuration and session, makes the others): ~17 min of pose2sim not made twice
    keep = os.environ.get("EDGERECON_BENCH_GOLD")
    gold_root = Path(keep) if keep else root
    gold = make_gold(sess, gold_root / name / "gold", preset=DEFAULT_PRESET)  # the flow's configuration
    info = {
        "kind": "real",
        "path": str(src),
        "timestamps": len(sess.timestamps),
        "gold_s": time.perf_counter() - t0,
        "references": f"make_gold at r = 1 with the flow's preset {DEFAULT_PRESET!r}",
    }
    return src, str(gold), info


@contextlib.contextmanager
def warm_box(root: Path) -> Iterator[tuple[Any, Any, Any]]:
    """The Prefect server of PREFECT_HOME (else ``root/prefect``; started when none runs) and the embedded
    cluster of the default inventory with every worker up and warm. Yields (inventory, cluster, client);
    leaves the server at the end (`PrefectServer.stop`: stopped only when no other run holds a lease)."""
    from distributed import Client
    from edgerecon.cluster.dispatch import wait_for_workers
    from edgerecon.cluster.inventory import load_inventory
    from edgerecon.cluster.local import local_cluster
    from edgerecon.cluster.warmup import warm_workers
    from edgerecon.flows.prefect_server import find_or_start, use_server

    server = find_or_start(Path(os.environ.get("PREFECT_HOME") or root / "prefect"))
    inv = load_inventory()
    try:
        with (
            use_server(server),
            local_cluster(inv, prefect_api_url=server.api_url) as cluster,
            Client(cluster) as client,
        ):
            wait_for_workers(client, [*inv.server_names, "dd"], timeout_s=120)
            warm_workers(client)
            yield inv, cluster, client
    finally:
        server.stop()


# The report totals that every session benchmark's row copies (each names its own further ones).
ROW_TOTALS = (
    "total_time_s",
    "long_term_quality",
    "abs_quality_gap",
    "epochs",
    "tasks",
    "reconstructed",
    "mean_r",
)


@dataclass(frozen=True)
class FlowRun:
    """One session-flow run of a benchmark: its wall time and its `report.json`, or why it did not
    complete (`report` None)."""

    wall_s: float
    report: dict[str, Any] | None
    error: str | None = None

    def row(self, *totals: str) -> dict[str, Any]:
        """The run's row: its wall time (`flow_wall_s`), A on the observed quality's scale and that scale
        (`A_observed`, `proxy_scale`: a session without references reads A on its held-out score), and
        ROW_TOTALS and `totals` from the report's totals (KeyError when one is missing)."""
        if self.report is None:
            raise ValueError(f"the run did not complete ({self.error}): no report to take a row from")
        t = self.report["totals"]
        scale = {k: self.report.get(k) for k in ("A_observed", "proxy_scale")}
        return {"flow_wall_s": self.wall_s, **scale, **{k: t[k] for k in (*ROW_TOTALS, *totals)}}


def run_session_flow(session: Path, out: Path, scheduler: str, **params: Any) -> FlowRun:
    """The real session flow on `session` into `out`, on the warm cluster at `scheduler`, with the flow
    parameters `params` (strategy, A, V, window_max, ...); timed from the call to its return."""
    from edgerecon.flows.session_flow import session_flow

    t0 = time.perf_counter()
    state = session_flow(session=str(session), out=str(out), scheduler=scheduler, return_state=True, **params)
    wall = time.perf_counter() - t0
    if not state.is_completed():
        return FlowRun(wall, None, str(state.message))
    return FlowRun(wall, json.loads((out / "report.json").read_text()))
