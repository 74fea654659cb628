"""A session's report (``report.json``): built from the run's rows and records (``build_report``, the totals,
the convergence and the epoch-time error), completed with the audits and the live figures, written
atomically (``write_report``), and the summaries the Prefect UI and the console show of it."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from edgerecon.cluster.inventory import Inventory
from edgerecon.flows.artifacts import (
    report_key,
)
from edgerecon.flows.quality_signal import (
    record_proxy,
)
from edgerecon.flows.state import RunState
from edgerecon.tasks.atomic import write_json_atomic
from edgerecon.tasks.errors import OutputFolderError
from prefect.runtime import flow_run


def write_report(out_dir: Path, report: dict[str, Any]) -> Path:
    """Write ``out_dir/report.json`` atomically; returns its path. A full disk, a folder that turned
    read-only or went away is an ``OutputFolderError`` naming why (the run ends with one ``error:`` line,
    exit 2), the previous report left whole."""
    path = out_dir / "report.json"
    try:
        return write_json_atomic(path, report)
    except OSError as exc:
        why = (
            f"{path.name} cannot be written ({exc.strerror or exc}); free space there or choose another --out"
        )
        raise OutputFolderError(out_dir, why) from exc


def add_audit(report: dict[str, Any], st: RunState, A: float) -> None:
    """The audits' section of a report without references (``SessionAudits.summary``) and its totals:
    the estimated long-term quality, its 95 % interval, the audits and their share of the time."""
    if st.audits is None:
        return
    a = st.audits.summary(A, report["totals"].get("total_time_s"))
    report["audit"] = a
    report["totals"].update(
        estimated_long_term_quality=a["estimated_long_term_quality"],
        estimated_interval=a["interval"],
        audits=a["audits"],
        audit_share_of_time=a["audit_share_of_time"],
    )


def log_audit(a: dict[str, Any], A: float, log: Any) -> None:
    """The run summary's audit line: the estimate and its interval, the audits' cost, and a warning when
    the interval does not hold A (or there is none)."""
    share, added = a["audit_share_of_time"], a.get("audit_added_s")
    cost = f"{a['audits']} audits at r = 1, {a['audit_seconds']:.1f} s of server time" + (
        ""
        if share is None or added is None
        else f", {added:.1f} s added to the session ({100 * share:.1f} % of its time)"
    )
    if a["estimated_long_term_quality"] is None:
        log.warning("no audit: the delivered quality is unknown (%s; raise --audit-share)", cost)
        return
    if a["interval"] is None:
        log.warning(
            "estimated quality %.3f from %s, no interval (one audit says nothing of its spread): "
            "whether A = %s is met is unknown",
            a["estimated_long_term_quality"],
            cost,
            A,
        )
        return
    lo, hi = a["interval"]
    log.info(
        "estimated quality %.3f, 95 %% interval [%.3f, %.3f] (%s)",
        a["estimated_long_term_quality"],
        lo,
        hi,
        cost,
    )
    if not lo <= A <= hi:
        log.warning(
            "the 95 %% interval [%.3f, %.3f] of the delivered quality does not hold A = %s", lo, hi, A
        )


def add_live(report: dict[str, Any], feed: Any, st: RunState) -> None:
    """The live block and the latency totals (``flows.live.LiveFeed.summary``) into ``report``."""
    lv = feed.summary(st.tasks, st.epochs, time.time())
    report["live"] = lv
    lat, age = lv["latency"] or {}, lv["model_age"] or {}
    report["totals"].update(
        end_reason=lv["end_reason"],
        latency_p50_s=lat.get("p50_s"),
        latency_p95_s=lat.get("p95_s"),
        latency_max_s=lat.get("max_s"),
        model_age_mean_s=age.get("mean_s"),
        model_age_max_s=age.get("max_s"),
        max_backlog_tasks=lv["max_backlog_tasks"],
        tasks_missing_cameras=len(lv["tasks_missing_cameras"]),
    )


def fmt_latency(lat: dict[str, Any] | None) -> str:
    return "n/a" if not lat else f"{lat['p50_s']:.2f}/{lat['p95_s']:.2f}/{lat['max_s']:.2f}"


def live_summary(report: dict[str, Any]) -> None:
    """The live session's markdown artifact beside the session summary: how it ended, latency, the
    model's age, backlog, cameras missing."""
    from prefect.artifacts import create_markdown_artifact

    lv, t = report["live"], report["totals"]
    age = lv.get("model_age") or {}
    lines = [
        f"# {report['session']}: live capture",
        "",
        "| ended by | tasks | latency p50 s | p95 s | max s | model age mean s | max s | max backlog | "
        "missing-camera tasks | windows traded for time |",
        "|---|---|---|---|---|---|---|---|---|---|",
        f"| {lv['end_reason']} | {lv['tasks_out']} | {_s(t.get('latency_p50_s'))} | "
        f"{_s(t.get('latency_p95_s'))} | {_s(t.get('latency_max_s'))} | {_s(age.get('mean_s'))} | "
        f"{_s(age.get('max_s'))} | {lv['max_backlog_tasks']} (limit {lv['backlog_limit']}) | "
        f"{len(lv['tasks_missing_cameras'])} | {len(lv['epochs_traded'])} |",
    ]
    create_markdown_artifact(
        key=f"{report_key(report)}-live",
        markdown="\n".join(lines),
        description=f"{report['session']}: live capture",
    )


def _s(v: Any) -> str:
    return "n/a" if v is None else f"{float(v):.2f}"


def hindsight_oracle(trace: str, inv: Inventory, *, A: float, V: float) -> dict[str, Any]:
    """The hindsight oracle (``models.oracle``) on a recorded trace of this session (every task's time
    and F-score at every r, `edgerecon trace`), simulated on the inventory's server models."""
    from edgerecon.flows.control import server_models
    from edgerecon.models.controller import ControllerConfig
    from edgerecon.models.simulation.oracle import oracle
    from edgerecon.models.simulation.workloads import TraceWorkload
    from edgerecon.tasks.measure.trace_format import read_trace

    res = oracle(TraceWorkload(read_trace(trace), tuple(server_models(inv))), ControllerConfig(A=A, V=V))
    return {
        "trace": trace,
        "simulated": True,
        "total_time_s": float(res.total_time_s),
        "long_term_quality": float(res.long_term_quality),
        "abs_quality_gap": float(res.abs_quality_gap),
        "executed_tasks": int(res.executed_tasks),
        "mean_r": float(res.mean_r),
    }


def build_report(
    st: RunState,
    *,
    A: float,
    V: float,
    total_time_s: float,
    cluster_start_s: float,
    complete: bool = True,
    deaths: list[dict[str, Any]] | None = None,
    A_observed: float | None = None,
) -> dict[str, Any]:
    """``report.json``: parameters, per-epoch rows, per-task records and the totals. ``complete`` is
    False for the partial report written after each epoch (a killed run leaves a valid one).
    ``A_observed`` is A on the scale of the observed quality (``quality_signal.observed_target``; A when
    None): the gap and the convergence are measured against it."""
    target = A if A_observed is None else A_observed
    ep = st.epochs
    num = den = 0.0
    for e in ep:  # the observed long-term quality after each epoch (C4 of P1, window-weighted)
        if e["observed_quality"] is not None:
            num, den = num + e["observed_quality"] * e["window"], den + e["window"]
        e["observed_long_term_quality"] = num / den if den else None
    obs = [(e["observed_quality"], e["window"]) for e in ep if e["observed_quality"] is not None]
    ltq = sum(q * n for q, n in obs) / sum(n for _, n in obs) if obs else None
    ok = [t for t in st.tasks if t["status"] == "ok"]
    orch = sum(e.get("orchestration_s", 0.0) for e in ep)
    totals = {
        "total_time_s": total_time_s,
        "cluster_start_s": cluster_start_s,
        "epochs": len(ep),
        "tasks": sum(e["window"] for e in ep),
        "selected": sum(e["selected"] for e in ep),
        "reconstructed": len(ok),
        "reused": sum(1 for t in st.tasks if t.get("reused")),
        "failed": len(st.tasks) - len(ok),
        "long_term_quality": ltq,
        "abs_quality_gap": None if ltq is None else abs(ltq - target),
        "mean_r": sum(t["r"] for t in ok) / len(ok) if ok else None,
        "orchestration_s": orch,
        "orchestration_share": orch / total_time_s if total_time_s > 0 else 0.0,
        "idle_s": sum(e.get("idle_s", 0.0) for e in ep),
        "worker_deaths": len(deaths or []),
        "converged_epoch": converged_epoch(ep, target),
        "epoch_time_prediction_median_rel_error": epoch_time_error(ep),
        "solver_wins": _summary(st.controller).get("solver_wins"),
        # The held-out-view score of every reconstructed task (leave one camera out, tasks.recon.holdout),
        # whatever the run observes: the quality figure a session without references still has.
        "holdout_proxy_mean": _mean([p for t in ok if (p := record_proxy(t)) is not None]),
        "holdout_iou_mean": _mean(
            [
                h["iou"]
                for t in ok
                if isinstance(h := (t.get("details") or {}).get("holdout"), dict) and "iou" in h
            ]
        ),
    }
    return {
        "session": st.name,
        "session_path": st.session_path,
        "out": st.out_dir,
        "strategy": st.strategy,
        "A": A,
        "A_observed": target,
        "V": V,
        "servers": [s.name for s in st.inventory.servers],
        "tau": st.tau,
        "quality_signal": getattr(st, "quality_signal", "reference"),
        "flow_run_id": str(flow_run.id) if flow_run.id else None,
        "complete": complete,
        # "completed"; "cancelled" (Prefect's cancel, Ctrl-C: ``write_cancelled``); None while it runs.
        "ended": "completed" if complete else None,
        # True once the Prefect API stopped answering: later epochs ran untracked (the UI lacks them).
        "prefect_tracking_lost": bool(getattr(st, "offline", False)),
        "totals": totals,
        "controller": _summary(st.controller),
        "worker_deaths": deaths or [],
        "epochs": ep,
        "tasks": st.tasks,
    }


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def _summary(ctl: Any) -> dict[str, Any]:
    fn = getattr(ctl, "summary", None)
    return dict(fn()) if callable(fn) else {}


def converged_epoch(epochs: Sequence[Mapping[str, Any]], A: float, tol: float = 0.01) -> int | None:
    """The epoch after which the observed running average quality entered A +- tol and stayed there
    (``models.controller.converged_epoch`` over the epochs with an observed quality; None without any)."""
    from edgerecon.models.controller import converged_epoch as settled

    seen = [
        {
            "epoch": e["epoch"],
            "window_size": e["window"],
            "observed_quality": e["observed_quality"],
            "predicted_quality": e["observed_quality"],
        }
        for e in epochs
        if e.get("observed_quality") is not None
    ]
    return settled(seen, A, tol) if seen else None


def epoch_time_error(epochs: Sequence[Mapping[str, Any]]) -> float | None:
    """Median over epochs with work of |Z (the assigned epoch's predicted slowest server) - alpha| / alpha."""
    import statistics

    errs = [
        abs(float(e["Z"]) - e["alpha_s"]) / e["alpha_s"]
        for e in epochs
        if e.get("Z") is not None and e.get("alpha_s", 0) > 0 and e.get("reused", 0) < e["selected"]
    ]
    return statistics.median(errs) if errs else None
