"""Coverage of the audit estimator's 95 % interval on the committed pose2sim trace (issue 21, docs/audit.md).

For A in {0.8, 0.85, 0.9} the controller (arbitrary, V = 3, F(r) fitted on the trace) is replayed once;
its windows are audited with `plan_audits` for each seed, at the user's default budget (10 % of the
session's simulated time) and at a fixed number of audits a window; and with the session design
(`difference_design`: a systematic sample of the whole session, the difference estimator of
models/audit.py) at the flow's shares (10 %, 15 %) and at 2-12 audits a session. Writes
benchmarks/results/audit_coverage.json.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
from pathlib import Path
from typing import Any

import numpy as np
from edgerecon.models.audit import audit_budget
from edgerecon.models.controller import config_for, with_quality_curve
from edgerecon.models.simulation.audit_replay import (
    audit_coverage,
    difference_replay,
    replay_predictions,
    replay_windows,
)
from edgerecon.models.simulation.replay import replay
from edgerecon.models.simulation.workloads import TraceWorkload
from edgerecon.models.testbed import authors_testbed
from edgerecon.tasks.measure.trace_format import read_trace

from .common import write_report

TRACE = Path(__file__).resolve().parent / "traces" / "pose2sim_single.json.gz"
SEEDS = int(os.environ.get("EDGERECON_AUDIT_SEEDS", "50"))  # the check; 1000 as well for the spread
PER_WINDOW = (2, 3, 4, 6)
SHARES = (0.10, 0.15)  # the flow's default --audit-share and the ceiling
SESSION_AUDITS = (2, 3, 4, 5, 6, 8, 12)  # the session design at a fixed number of audits per session


def _difference(wins: list, pred: dict, strata: dict, budget: int, seeds: int) -> dict[str, Any]:
    """The session design (models/audit.py, difference_estimate) with `budget` audits over `seeds`."""
    runs = [difference_replay(wins, pred, strata, budget, s) for s in range(seeds)]
    est = [r for r in runs if r.covers is not None]
    truth = runs[0].true_long_term_quality if runs else float("nan")
    means = [r.estimate.mean for r in runs if r.estimate.mean is not None]
    widths = [r.estimate.high - r.estimate.low for r in est]  # type: ignore[operator]
    return {
        "budget": budget,
        "audits": float(np.mean([r.audits for r in runs])) if runs else 0.0,
        "estimated": len(est),
        "coverage": sum(bool(r.covers) for r in est) / len(est) if est else None,
        "bias": float(np.mean(means)) - truth if means else None,
        "mean_width": float(np.mean(widths)) if widths else None,
    }


def _idle_server_s(records: list[dict[str, Any]], servers: list[str]) -> float:
    """Server-seconds without work inside the pipelined steps (step = max(alpha^t, beta^{t+1})): the
    idle slots an audit could use first."""
    idle = 0.0
    for k, rec in enumerate(records):
        beta_next = records[k + 1]["dd_time_s"] if k + 1 < len(records) else 0.0
        step = max(rec["alpha_s"], beta_next)
        idle += sum(step - rec["server_times"].get(s, 0.0) for s in servers)
    return idle


def run(seeds: int = SEEDS) -> dict[str, Any]:
    pf = authors_testbed()
    wl = TraceWorkload(read_trace(TRACE), tuple(pf["servers"]), b=pf["b"])
    audit_s = min(float(s.batch_time(1, 1.0)) for s in wl.servers)
    out: dict[str, Any] = {
        "trace": TRACE.name,
        "seeds": list(range(seeds)),
        "audit_task_s": audit_s,
        "runs": [],
    }
    for A in (0.8, 0.85, 0.9):
        with contextlib.redirect_stdout(io.StringIO()):
            cfg = with_quality_curve(config_for(pf, A, 3.0, "exact", 50), *wl.quality_curve())
        res = replay(wl, "arbitrary", cfg)
        wins = replay_windows(wl, res)
        row: dict[str, Any] = {
            "A": A,
            "true_long_term_quality": res.long_term_quality,
            "session_time_s": res.total_time_s,
            "windows": len(wins),
            "window_sizes": [w.size for w in wins],
            "selected_per_window": [len(w.selected) for w in wins],
            "idle_server_s": _idle_server_s(res.records, [s.name for s in wl.servers]),
            "share_0.1": dataclasses.asdict(audit_coverage(wl, res, range(seeds), share=0.1)),
            "per_window": {},
        }
        for k in PER_WINDOW:
            cov = dataclasses.asdict(audit_coverage(wl, res, range(seeds), per_window=k))
            cov["share_of_session_time"] = cov["audits"] * audit_s / res.total_time_s
            cov["coverage_over_1000_seeds"] = audit_coverage(wl, res, range(1000), per_window=k).coverage
            row["per_window"][str(k)] = cov
        pred, strata = replay_predictions(res, wins, cfg.f)
        diff: dict[str, Any] = {
            "predicted_long_term_quality": float(np.mean(list(pred.values()))),
            "by_share": {},
            "by_audits": {},
        }
        for share in SHARES:
            b = audit_budget(res.total_time_s, share, audit_s)
            diff["by_share"][f"{share:g}"] = _difference(wins, pred, strata, b, seeds) if b else {"budget": 0}
        for b in SESSION_AUDITS:
            cov = _difference(wins, pred, strata, b, seeds)
            cov["coverage_over_1000_seeds"] = _difference(wins, pred, strata, b, 1000)["coverage"]
            cov["share_of_session_time"] = b * audit_s / res.total_time_s
            diff["by_audits"][str(b)] = cov
        row["difference_design"] = diff
        for c in [row["share_0.1"], *row["per_window"].values()]:
            c.pop("seeds")
        out["runs"].append(row)
        print(
            f"A={A}: true {res.long_term_quality:.4f}, 10 % buys {row['share_0.1']['audits']:.0f} audits; "
            + ", ".join(f"{k}/window coverage {v['coverage']}" for k, v in row["per_window"].items())
            + "; session design: "
            + ", ".join(
                f"{k} audits coverage {v['coverage']} width {v['mean_width']:.3f}"
                for k, v in diff["by_audits"].items()
            )
        )
    return out


def main() -> None:
    write_report("audit_coverage", run())


if __name__ == "__main__":
    main()
