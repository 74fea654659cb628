"""What a session shows in the Prefect UI: a table per epoch, a summary with the convergence plot."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from prefect.artifacts import create_markdown_artifact, create_table_artifact


def slug(text: str) -> str:
    """An artifact key from ``text`` (Prefect keys: lowercase letters, digits and dashes)."""
    s = re.sub(r"[^a-z0-9-]+", "-", text.lower()).strip("-")
    return s or "session"


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return round(v, 4)
    if isinstance(v, dict | list):
        return json.dumps(v, default=str)
    return v


EPOCH_COLUMNS = ("epoch", "d", "r", "x", "window", "selected", "skipped", "predicted_quality",
                 "observed_quality", "Q", "Z", "server_times_s", "alpha_s", "dd_next_s", "idle_s", "reused",
                 "failed")
TASK_COLUMNS = ("timestamp", "r", "status", "server", "worker", "start", "end", "compute_s",
                "emulated_delay_s", "points", "reused", "reason")


def epoch_artifacts(session: str, row: dict[str, Any], records: list[dict[str, Any]]) -> None:
    """The epoch's table (one row: d, r, x, counts, qualities, Q, times, idle) and its per-task records."""
    epoch = row["epoch"]
    create_table_artifact(key=f"{slug(session)}-epoch-{epoch}",
                          table=[{c: _fmt(row.get(c)) for c in EPOCH_COLUMNS}],
                          description=f"{session}/epoch-{epoch}: plan, selection, quality, server times")
    t0 = min((q["start"] for q in records if q.get("start")), default=0.0)
    rows = []
    for q in records:
        r = {c: _fmt(q.get(c)) for c in TASK_COLUMNS}
        for c in ("start", "end"):  # seconds since the first task of the epoch started
            r[c] = round(q[c] - t0, 3) if q.get(c) else None
        rows.append(r)
    create_table_artifact(key=f"{slug(session)}-epoch-{epoch}-tasks", table=rows or [{"timestamp": None}],
                          description=f"{session}/epoch-{epoch}: one row per reconstruction task")


def convergence_plot(report: dict[str, Any], path: Path) -> Path:
    """Long-term quality after each epoch against A, with d and r per epoch (PNG at ``path``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = report["epochs"]
    xs = [e["epoch"] for e in ep]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
    a1.plot(xs, [e.get("observed_long_term_quality") for e in ep], "o-", label="long-term Â (observed)")
    a1.plot(xs, [e.get("long_term_quality") for e in ep], "x:", alpha=0.6, label="controller's estimate")
    a1.plot(xs, [e.get("observed_quality") for e in ep], "s--", alpha=0.6, label="epoch quality â")
    a1.plot(xs, [e.get("predicted_quality") for e in ep], "^:", alpha=0.6, label="predicted a")
    a1.axhline(report["A"], color="k", lw=0.8, label="A")
    a1.set_ylabel("F-score")
    a1.legend(fontsize=7)
    a1.set_title(f"{report['session']} · {report['strategy']} · A={report['A']} V={report['V']}")
    a2.plot(xs, [e["d"] for e in ep], "o-", label="d")
    a2.plot(xs, [e["r"] for e in ep], "s-", label="r")
    a2.set_xlabel("epoch")
    a2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def session_summary(report: dict[str, Any], plot: Path | None) -> None:
    """The session's markdown summary (totals, the quality signal, where the viewer and the convergence
    plot are)."""
    t = report["totals"]
    lines = [
        f"# {report['session']} — {report['strategy']} (A = {report['A']}, V = {report['V']})",
        "",
        "| time s | epochs | tasks | reconstructed | reused | failed | Â | abs(Â - A) | orchestration |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| {t['total_time_s']:.2f} | {t['epochs']} | {t['tasks']} | {t['reconstructed']} | {t['reused']} | "
        f"{t['failed']} | {_q(t['long_term_quality'])} | {_q(t['abs_quality_gap'])} | "
        f"{t['orchestration_share']:.1%} |",
        "",
        f"Output folder: `{report['out']}` (report.json, one PLY per reconstructed task).",
    ]
    oracle = report.get("oracle")
    if oracle:
        lines += ["", f"Hindsight oracle on `{oracle['trace']}` (simulated on the same server models): "
                  f"{oracle['total_time_s']:.1f} s, {oracle['executed_tasks']} tasks, mean r "
                  f"{oracle['mean_r']:.2f}, Â {oracle['long_term_quality']:.3f}, "
                  f"abs(Â - A) {oracle['abs_quality_gap']:.3f}"]
    else:
        lines += ["", "Hindsight oracle: not computed (it needs a trace of every task's time and quality "
                  "at every r: pass `oracle_trace`, recorded by `edgerecon trace`)."]
    signal = report.get("quality_signal")
    if signal:
        lines += ["", f"Quality observed by the controller: {signal}"
                  + (" (held-out views, leave one camera out; A read on that score)" if signal == "proxy"
                     else "") + f"; held-out-view score of the reconstructed tasks "
                  f"{_q(t.get('holdout_proxy_mean'))}."]
    lines += ["", f"3D viewer: `edgerecon view {report['out']}` (the recording `viewer/session.rrd` beside "
              "the report; served on loopback)."]
    if plot is not None and plot.exists():  # a file beside the report: not a base64 copy in the database
        lines += ["", f"Convergence plot: `{plot}`."]
    create_markdown_artifact(key=f"{slug(report['session'])}-summary", markdown="\n".join(lines),
                             description=f"{report['session']}: session summary")


def _q(v: Any) -> str:
    return "n/a" if v is None else f"{v:.3f}"
