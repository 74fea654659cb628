"""What a session shows in the Prefect UI: a progress artifact (tasks covered of the session's), a
table per epoch, a summary with the convergence plot; and the rounding of the numbers people read there
and in the console (3 decimals for F-scores and quality, 2 for r, 4 for d, 1 for seconds)."""

from __future__ import annotations

import json
import logging
import re
import unicodedata
from collections.abc import Mapping
from pathlib import Path
from typing import Any
from uuid import UUID

# Prefect is imported where an artifact is made: the CLI formats its numbers with this module too.

logger = logging.getLogger(__name__)

# Decimals per kind of number, where people read them.
DECIMALS = {"quality": 3, "r": 2, "d": 4, "seconds": 1}
_QUALITY_NAMES = {"fscore", "f", "F", "Q", "Q_after", "Z", "A", "holdout_proxy_mean", "holdout_iou_mean"}


def slug(text: str) -> str:
    """An artifact key from ``text`` (Prefect keys: lowercase letters, digits and dashes; ASCII only:
    accents are dropped, ``Übung 1`` is ``ubung-1``, and what has no ASCII form becomes a dash)."""
    ascii_text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode("ascii")
    s = re.sub(r"[^a-z0-9-]+", "-", ascii_text.lower()).strip("-")
    return s or "session"


def _current_run() -> tuple[Any, str | None]:
    """The current flow run's id and its ``strategy`` parameter (None, None outside a flow run)."""
    from prefect.context import FlowRunContext

    ctx = FlowRunContext.get()
    fr = ctx.flow_run if ctx is not None else None
    if fr is None:
        return None, None
    strategy = (fr.parameters or {}).get("strategy")
    return fr.id, None if strategy is None else str(getattr(strategy, "value", strategy))


def run_key(session: str, strategy: str | None = None, run_id: Any = None) -> str:
    """The prefix of one session run's artifact keys: session, strategy and the first 8 hex digits of the
    session's flow run id (``walk-arbitrary-1a2b3c4d``), so that a run of another strategy on the same
    session and a rerun never overwrite each other's artifacts. ``strategy`` and ``run_id`` default to
    the current flow run's (the session flow's ``strategy`` parameter)."""
    if strategy is None or run_id is None:
        here_id, here_strategy = _current_run()
        run_id = here_id if run_id is None else run_id
        strategy = here_strategy if strategy is None else strategy
    run = re.sub(r"[^0-9a-f]", "", str(run_id or "").lower())[:8]
    parts = (slug(session)[:48].strip("-"), slug(strategy) if strategy else "", run)
    return "-".join(x for x in parts if x)


def decimals_for(name: str) -> int:
    """How many decimals a number named ``name`` is shown with: seconds (``*_s``, ``start``, ``end``) 1,
    r (``r``, ``mean_r``, ``*_r``) 2, d 4, qualities, F-scores and the queue 3; anything else 4."""
    if name.endswith("_s") or name in ("start", "end", "seconds"):
        return DECIMALS["seconds"]
    if name in ("r", "mean_r", "ratio") or name.endswith("_r"):
        return DECIMALS["r"]
    if name in ("d", "threshold") or name.endswith("_d"):
        return DECIMALS["d"]
    if "quality" in name or name in _QUALITY_NAMES or "fscore" in name or "gap" in name:
        return DECIMALS["quality"]
    return 4


def rounded(name: str, v: Any) -> Any:
    """``v`` with its floats rounded for ``name`` (``decimals_for``), inside dicts and lists too (a
    dict's values keep the rounding of its own name: ``server_times_s`` holds seconds)."""
    if isinstance(v, bool) or v is None:
        return v
    if isinstance(v, float):
        return round(v, decimals_for(name))
    if isinstance(v, dict):
        return {k: rounded(name, x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [rounded(name, x) for x in v]
    return v


def fmt_quality(v: float | None) -> str:
    """A quality or F-score as people read it (3 decimals; ``n/a`` for none)."""
    return "n/a" if v is None else f"{v:.{DECIMALS['quality']}f}"


def fmt_r(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.{DECIMALS['r']}f}"


def fmt_d(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.{DECIMALS['d']}f}"


def fmt_s(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.{DECIMALS['seconds']}f}"


def fmt_profile(ratios: list[float], fscores: list[float | None]) -> str:
    """The F(r) profile as one readable line: ``r=1.00 F=0.886, r=0.70 F=0.877, ...``."""
    return ", ".join(f"r={fmt_r(r)} F={fmt_quality(f)}" for r, f in zip(ratios, fscores, strict=True))


def _fmt(name: str, v: Any) -> Any:
    v = rounded(name, v)
    if isinstance(v, dict | list):
        return json.dumps(v, default=str)
    return v


# -- progress: tasks covered of the session's ------------------------------------------------------
def progress_key(session: str, strategy: str | None = None, run_id: Any = None) -> str:
    """The progress artifact's key: one per session run (``run_key``)."""
    return f"{run_key(session, strategy, run_id)}-progress"


def _progress_text(session: str, covered: int, total: int, epoch: int | None) -> str:
    at = "" if epoch is None else f" after epoch {epoch}"
    return f"{session}: {covered} of {total} tasks covered{at} (reconstructed or skipped by the DD)"


def session_progress_start(
    session: str, total: int, strategy: str | None = None, run_id: Any = None
) -> UUID | None:
    """Create the session run's progress artifact at 0 % (``total`` tasks to cover; keyed by
    ``progress_key``, by default the current flow run's). Returns its id, or None when Prefect could not
    take it (a warning: the session must not depend on its UI)."""
    from prefect.artifacts import create_progress_artifact

    if total < 1:
        raise ValueError(f"{total=} but expected a session of at least one task")
    try:
        art_id = create_progress_artifact(
            0.0,
            key=progress_key(session, strategy, run_id),
            description=_progress_text(session, 0, total, None),
        )
        return art_id if isinstance(art_id, UUID) else None  # sync here: Prefect's sync_compatible
    except Exception as exc:  # the API is gone or refused: the report still tells
        logger.warning(
            "the progress artifact of %s was not created (%s: %s)", session, type(exc).__name__, exc
        )
        return None


def session_progress_update(
    artifact_id: UUID | None, session: str, covered: int, total: int, epoch: int | None = None
) -> float | None:
    """Set the progress artifact to ``covered`` of ``total`` tasks (after ``epoch``); returns the
    percentage written, or None when there is no artifact or Prefect could not take it. A live session's
    capture grows while it runs: pass the timestamps known now as ``total`` (more covered than that
    counts as all of them)."""
    from prefect.artifacts import update_progress_artifact

    if artifact_id is None:
        return None
    if total < 1 or covered < 0:
        raise ValueError(f"{covered=} of {total=}: expected covered >= 0 and total >= 1")
    total = max(total, covered)
    pct = round(100.0 * covered / total, 1)
    try:
        update_progress_artifact(artifact_id, pct, description=_progress_text(session, covered, total, epoch))
    except Exception as exc:
        logger.warning(
            "the progress artifact of %s was not updated (%s: %s)", session, type(exc).__name__, exc
        )
        return None
    return pct


EPOCH_COLUMNS = (
    "epoch",
    "d",
    "r",
    "x",
    "window",
    "selected",
    "skipped",
    "predicted_quality",
    "observed_quality",
    "Q",
    "Z",
    "server_times_s",
    "alpha_s",
    "dd_next_s",
    "idle_s",
    "reused",
    "failed",
)
TASK_COLUMNS = (
    "timestamp",
    "r",
    "status",
    "server",
    "worker",
    "start",
    "end",
    "compute_s",
    "emulated_delay_s",
    "points",
    "reused",
    "reason",
)


def epoch_artifacts(
    session: str,
    row: Mapping[str, Any],
    records: list[dict[str, Any]],
    strategy: str | None = None,
    run_id: Any = None,
) -> None:
    """The epoch's table (one row: d, r, x, counts, qualities, Q, times, idle) and its per-task records,
    keyed by the session run (``run_key``: pass the session flow run's id, an epoch is a subflow)."""
    from prefect.artifacts import create_table_artifact

    epoch = row["epoch"]
    key = run_key(session, strategy, run_id)
    create_table_artifact(
        key=f"{key}-epoch-{epoch}",
        table=[{c: _fmt(c, row.get(c)) for c in EPOCH_COLUMNS}],
        description=f"{session}/epoch-{epoch}: plan, selection, quality, server times",
    )
    t0 = min((q["start"] for q in records if q.get("start")), default=0.0)
    rows = []
    for q in records:
        r = {c: _fmt(c, q.get(c)) for c in TASK_COLUMNS}
        for c in ("start", "end"):  # seconds since the first task of the epoch started
            r[c] = rounded(c, q[c] - t0) if q.get(c) else None
        rows.append(r)
    create_table_artifact(
        key=f"{key}-epoch-{epoch}-tasks",
        table=rows or [{"timestamp": None}],
        description=f"{session}/epoch-{epoch}: one row per reconstruction task",
    )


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
    a1.axhline(report.get("A_observed", report["A"]), color="k", lw=0.8, label="A")
    a1.set_ylabel("F-score")
    a1.legend(fontsize=7)
    a1.set_title(f"{report['session']} · {report['strategy']} · A={report['A']} V={report['V']}")
    a2.plot(xs, [e["d"] for e in ep], "o-", label="d")
    a2.plot(xs, [e["r"] for e in ep], "s-", label="r")
    a2.set_xlabel("epoch")
    a2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)  # 480x400 px, about 40 kB: small enough to embed in the summary
    plt.close(fig)
    return path


PLOT_EMBED_MAX_BYTES = 96_000  # the summary carries the plot up to this size (the database keeps it)


def plot_markdown(plot: Path) -> list[str]:
    """The convergence plot as a markdown image the UI draws: the PNG inline as a ``data:`` URI (the
    artifact lives in Prefect's database, the file may be on another box; Prefect 3's V2 markdown
    allows ``data:image/`` sources). A PNG over PLOT_EMBED_MAX_BYTES is named, not embedded."""
    import base64

    data = plot.read_bytes()
    if len(data) > PLOT_EMBED_MAX_BYTES:
        return [f"(convergence plot of {len(data)} bytes: too large to embed; see the file below)"]
    return [f"![convergence plot](data:image/png;base64,{base64.b64encode(data).decode('ascii')})"]


def report_key(report: dict[str, Any]) -> str:
    """``run_key`` of the run that wrote ``report`` (its session, strategy and flow run id)."""
    return run_key(str(report["session"]), report.get("strategy"), report.get("flow_run_id"))


def session_summary(report: dict[str, Any], plot: Path | None) -> None:
    """The session's markdown summary (totals, the quality signal, where the viewer and the convergence
    plot are)."""
    from prefect.artifacts import create_markdown_artifact

    t = report["totals"]
    lines = [
        f"# {report['session']} — {report['strategy']} (A = {report['A']}, V = {report['V']})",
        "",
        "| time s | epochs | tasks | reconstructed | reused | failed | Â | abs(Â - A) | orchestration |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| {fmt_s(t['total_time_s'])} | {t['epochs']} | {t['tasks']} | {t['reconstructed']} | "
        f"{t['reused']} | "
        f"{t['failed']} | {_q(t['long_term_quality'])} | {_q(t['abs_quality_gap'])} | "
        f"{t['orchestration_share']:.1%} |",
        "",
        f"Output folder: `{report['out']}` (report.json, one PLY per reconstructed task).",
    ]
    oracle = report.get("oracle")
    if oracle:
        lines += [
            "",
            f"Hindsight oracle on `{oracle['trace']}` (simulated on the same server models): "
            f"{fmt_s(oracle['total_time_s'])} s, {oracle['executed_tasks']} tasks, mean r "
            f"{fmt_r(oracle['mean_r'])}, Â {fmt_quality(oracle['long_term_quality'])}, "
            f"abs(Â - A) {fmt_quality(oracle['abs_quality_gap'])}",
        ]
    else:
        lines += [
            "",
            "Hindsight oracle: not computed (it needs a trace of every task's time and quality "
            "at every r: pass `oracle_trace`, recorded by `edgerecon trace`).",
        ]
    signal = report.get("quality_signal")
    if signal:
        lines += [
            "",
            f"Quality observed by the controller: {signal}"
            + (
                f" (held-out views, leave one camera out; A = {report['A']} of the first task's score at "
                f"r = 1, {_q(report.get('proxy_scale'))}: {_q(report.get('A_observed'))} on that score)"
                if signal == "proxy"
                else ""
            )
            + f"; held-out-view score of the reconstructed tasks "
            f"{_q(t.get('holdout_proxy_mean'))}.",
        ]
    if report.get("audit"):
        lines += ["", audit_markdown(report["audit"], float(report["A"]))]
    lines += [
        "",
        f"3D viewer: `edgerecon view {report['out']}` (the recording `viewer/session.rrd` beside "
        "the report; served on loopback).",
    ]
    if plot is not None and plot.exists():
        lines += ["", *plot_markdown(plot), "", f"Convergence plot: `{plot}`."]
    create_markdown_artifact(
        key=f"{report_key(report)}-summary",
        markdown="\n".join(lines),
        description=f"{report['session']}: session summary",
    )


def audit_markdown(a: dict[str, Any], A: float) -> str:
    """The summary's line on the delivered quality of a session without references (issue 21): the
    audits' estimate and its 95 % interval, their cost, and whether the interval holds A."""
    share = a.get("audit_share_of_time")
    cost = f"{a.get('audits', 0)} audits at r = 1, {fmt_s(a.get('audit_seconds'))} s" + (
        "" if share is None else f", {100 * float(share):.1f} % of the session"
    )
    est = a.get("estimated_long_term_quality")
    if est is None:
        return f"Delivered quality (no references): **unknown**, no audit ({cost}; raise `--audit-share`)."
    interval = a.get("interval")
    if interval is None:
        return (
            f"Delivered quality (no references): estimated {_q(est)} from {cost}; **no interval** (one "
            f"audit says nothing of its spread), so whether A = {A} is met is unknown."
        )
    lo, hi = (float(v) for v in interval)
    verdict = "holds A" if lo <= A <= hi else f"**does not hold A = {A}**"
    return (
        f"Delivered quality (no references): estimated {_q(est)}, 95 % interval [{_q(lo)}, {_q(hi)}] "
        f"({cost}); the interval {verdict}."
    )


def _q(v: Any) -> str:
    return fmt_quality(v)
