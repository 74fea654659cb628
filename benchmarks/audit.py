"""Coverage of the audit estimator's 95 % interval on the committed pose2sim trace (issue 21, docs/audit.md).

For A in {0.8, 0.85, 0.9} the controller (arbitrary, V = 3, F(r) fitted on the trace) is replayed once;
its windows are audited with `plan_audits` for each seed, at the user's default budget (10 % of the
session's simulated time) and at a fixed number of audits a window. Writes
benchmarks/results/audit_coverage.json.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
from pathlib import Path
from typing import Any

from edgerecon.models.controller import config_for, with_quality_curve
from edgerecon.models.simulation.audit_replay import audit_coverage, replay_windows
from edgerecon.models.simulation.replay import replay
from edgerecon.models.simulation.workloads import TraceWorkload
from edgerecon.models.testbed import authors_testbed
from edgerecon.tasks.measure.trace_format import read_trace

from .common import write_report

TRACE = Path(__file__).resolve().parent / "traces" / "pose2sim_single.json.gz"
SEEDS = int(os.environ.get("EDGERECON_AUDIT_SEEDS", "50"))  # the check; 1000 as well for the spread
PER_WINDOW = (2, 3, 4, 6)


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
        for c in [row["share_0.1"], *row["per_window"].values()]:
            c.pop("seeds")
        out["runs"].append(row)
        print(
            f"A={A}: true {res.long_term_quality:.4f}, 10 % buys {row['share_0.1']['audits']:.0f} audits; "
            + ", ".join(f"{k}/window coverage {v['coverage']}" for k, v in row["per_window"].items())
        )
    return out


def main() -> None:
    write_report("audit_coverage", run())


if __name__ == "__main__":
    main()
