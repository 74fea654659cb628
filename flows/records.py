"""The epoch's row of ``report.json`` (``epochs[]``), typed: its keys are the report's, each with what it
holds. The engine builds it (``flows.epoch.epoch_row``) and completes it when the window is observed
(``flows.epoch.collect_score``; the audits' keys in ``flows.audits``), the engine adds its own timing
(``flows.engine``) and the report its running quality (``flows.report.build_report``). ``total=False``:
a row is built in those steps, and a partial report shows it part-way.
"""

from __future__ import annotations

from typing import Any, TypedDict


class EpochRow(TypedDict, total=False):
    # --- the plan and the window (Sec. 5.1: P3 in advance, then P4 on the DD's selection)
    epoch: int
    d: float  # the DD threshold of the epoch's window
    r: float  # the image resizing ratio its tasks ran at
    x: dict[str, int]  # P4's tasks per server (what ran)
    planned_x: dict[str, int] | None  # P3's tasks per server (planned before the DD selected)
    window: int  # tasks in the window
    selected: int  # tasks the DD selected
    skipped: int
    window_first: int  # timestamps of the window
    window_last: int
    predicted_quality: float | None  # A(d) F(r), the plan's expected quality
    Q: float | None  # the virtual queue before the epoch (Eq. 7)
    Z: float | None  # P4's predicted slowest server time (s)
    Z_planned: float | None  # P3's
    live: dict[str, Any] | None  # a live session's arrivals and backlog at planning time
    plan_solve: dict[str, Any] | None  # the solvers' record (models.controller.SolveInfo)
    assign_solve: dict[str, Any] | None
    # --- what ran
    server_times_s: dict[str, float]  # per server, its batch's first start to last end (C_k)
    alpha_s: float  # the slowest server's (alpha^t)
    dd_next_s: float  # the DD of the next window (beta^{t+1})
    idle_s: float  # |alpha - beta|: the time one side waited for the other (Fig. 6)
    dd_next: dict[str, Any] | None  # where and when the next window's DD ran
    dd_next_window: list[int]
    dd_decode_s: float | None  # the epoch's DD: decoding and differencing seconds
    dd_diff_s: float | None
    reused: int  # tasks an earlier run finished, taken as they are
    failed: int
    replans: list[Any]  # orphans of a lost server re-planned over the others
    paused_for_memory: list[Any]  # workers paused for memory whose tasks went elsewhere
    # --- the critical path (issue 22): the engine's epoch, what it waited for, what it cost
    critical_path_s: float  # the stage bodies on the path
    assign_ahead: bool  # P4 solved while the previous window reconstructed
    collect_previous_s: float  # waiting for window t-1's scores
    dd_next_submitted: float | None  # wall clock
    recon_collected: float  # wall clock
    start: float  # wall clock
    end: float
    epoch_wall_s: float  # the engine's epoch, start to end
    orchestration_s: float  # epoch_wall_s - critical_path_s: the engine's own bookkeeping
    # --- the observation (Sec. 5.4: window t scored while t+1 reconstructs, then observed)
    observed_quality: float | None  # the window's quality (references, audits or held-out views)
    quality_note: str | None  # why there is none, or what it is
    task_scores: dict[int, float]
    observed_quality_factor: float | None
    Q_after: float | None  # the virtual queue after the observation
    long_term_quality: float | None  # the controller's running average
    observed_long_term_quality: float | None  # the report's, window-weighted (C4 of P1)
    predicted_server_times_s: dict[str, float] | None  # the server models' prediction of what ran
    observe_s: float
    score_s: float  # the scoring's own seconds on the DD worker
    score_wait_s: float  # how long the engine waited for it
    # --- audits of a session without references (flows.audits, docs/audit.md)
    audits: int
    audits_in: int
    audits_placed: dict[str, int]
    audit_s: float
    audit_wait_s: float
    audit_estimate: float | None
    audit_se: float | None
    audit_scores: dict[int, float]
    audits_idle: int
    audits_charged: int
    audit_added_s: float
