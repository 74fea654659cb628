"""The audits of a session without references (issue 21, docs/audit.md): a sample of its tasks
reconstructed at r = 1 in the servers' idle time (or on the share budget) and scored against what the
session delivered for them; their model-assisted estimate is the observed quality of a window
(``collect_audits``, called by ``flows.epoch.collect_score``)."""

from __future__ import annotations

import time
from typing import Any

from edgerecon.cluster import dispatch
from edgerecon.flows.prefect_api import run_logger
from edgerecon.flows.quality_signal import audit_task
from edgerecon.flows.records import EpochRow
from edgerecon.flows.state import RunState, plain


def submit_audits(st: RunState, epoch: int, window: list[int], clouds: dict[int, str | None]) -> list[Any]:
    """The audits of window ``epoch`` (issue 21, docs/audit.md): its sampled tasks (``st.audits``'s
    systematic sample, both strata), each to be reconstructed at r = 1 and to score what the session
    delivered for it (its cloud at the epoch's r, or the stale stand-in of a skipped task: the last cloud
    before it, Sec. 5.2). They are queued (``SessionAudits.pending``), not submitted: ``collect_audits``
    places them while the next window reconstructs, in its servers' idle time first. Returns the queued
    audits of this window ({timestamp, stratum, delivered, epoch})."""
    aud, plan = st.audits, plain(st.plans[epoch])
    if aud.sampler is None:  # the design is fixed once, from the first window: T ~ its pace x N / X
        _start_audits(st, epoch, window, plan)
    selected = [ts for ts in window if clouds.get(ts) is not None]
    failed = [ts for ts in window if ts in clouds and clouds[ts] is None]
    skipped = [ts for ts in window if ts not in clouds]
    f = getattr(getattr(st.controller, "config", None), "f", None)  # a FixedSchedule plans without F(r)
    picked = set(aud.window(selected, skipped, failed, float(plan["r"]), plan, f))
    if not picked or st.tau is None:
        return []
    last = st.previous_cloud[1] if st.previous_cloud else None  # the cloud before this window
    queued: list[dict[str, Any]] = []
    for ts in window:
        if clouds.get(ts) is not None:
            last = clouds[ts]
        if ts in picked:
            stratum = "selected" if ts in selected else "skipped"
            delivered = clouds[ts] if ts in selected else last
            queued.append({"epoch": epoch, "timestamp": ts, "stratum": stratum, "delivered": delivered})
    aud.pending.extend(queued)
    return queued


def collect_audits(
    st: RunState, epoch: int, futs: list[Any], row: EpochRow, records: list[dict[str, Any]]
) -> dict[str, Any]:
    """Window ``epoch``'s observation, called while the next window reconstructs (``collect_score``):
    takes in the audits that are done (of any window; an audited task keeps its r = 1 cloud as its
    output, ``cloud``, the scored one as ``delivered_cloud``), places the queued ones beside the running
    window (``_place_audits``: idle time first, then the share budget) and returns the window's
    model-assisted estimate (its predictions + the mean residuals of the audits in so far,
    ``SessionAudits.estimate``) as the observed quality; None before any audit is in (the controller
    uses its prediction, Eq. 1). It never waits for an audit, except after the last window (nothing
    reconstructs then): there it waits for all of them, and that wait is the session's audit tail."""
    del futs  # the window's queued audits are in st.audits.pending
    aud = st.audits
    t0 = time.perf_counter()
    aud.note_recon(epoch, records)
    final = st.started_epoch <= epoch  # no later window reconstructs: the audits left are the tail
    _take_audits(st, block=final)  # the tail first waits for the audits still running
    if final:
        aud.tail_s += time.perf_counter() - t0
    placed = _place_audits(st, epoch, final)
    if final:  # then runs what the budget holds of those still queued
        t1 = time.perf_counter()
        _take_audits(st, block=True)
        aud.tail_s += time.perf_counter() - t1
        _audit_rows(st)
    window = list(range(int(row["window_first"]), int(row["window_last"]) + 1))
    window = [ts for ts in window if ts in aud.predicted]
    est = aud.estimate(window)
    scores = {int(e["timestamp"]): float(e["fscore"]) for e in aud.entries if e["epoch"] == epoch}
    row.update(
        {
            "audits": len(scores),
            "audits_in": len(aud.entries),
            "audits_placed": placed,
            "audit_s": sum(e["seconds"] for e in aud.entries if e["epoch"] == epoch),
            "audit_wait_s": time.perf_counter() - t0,
            "audit_estimate": est["estimate"],
            "audit_se": est["se"],
            "audit_scores": scores,
        }
    )
    if est["estimate"] is None:
        return {"quality": None, "scores": {}, "reason": "no audit in yet: the model's prediction"}
    return {"quality": est["estimate"], "scores": scores, "signal": "audit"}


def _start_audits(st: RunState, epoch: int, window: list[int], plan: dict[str, Any]) -> None:
    """Fix the audit design (``SessionAudits.start``) at the end of the first window: T from its pace,
    one r = 1 task from the servers' model (or the F(r) profile's measured one when slower), and the
    audits the next window's idle time holds (``place_audits`` on its plan), once per later epoch."""
    from edgerecon.flows.quality_signal import place_audits

    aud = st.audits
    X = max(1, len(window))
    T = max(float(plan.get("Z") or 0.0), time.perf_counter() - aud.created) * aud.n_tasks / X
    models = _audit_models(st)
    model_t1 = min((float(m.batch_time(1, 1.0)) for m in models), default=0.0)
    t1 = model_t1
    if t1 > 0 and aud.measured_task_s:  # the profile's r = 1 task measured here beats the model
        t1 = max(t1, float(aud.measured_task_s))
    aud.cost_scale = t1 / model_t1 if model_t1 > 0 else 1.0
    nxt, epochs = st.plans.get(epoch + 1), -(-aud.n_tasks // X)
    idle = 0.0
    if nxt is not None and models:
        p = plain(nxt)
        slots = place_audits(64, models, dict(p["x"]), float(p["r"]), float(p["Z"]), aud.cost_scale)
        # a spare server holds one audit at a time: as many an epoch as one epoch's time lasts of it
        idle = sum(1.0 for s in slots if s.idle and not s.spare) + sum(
            min(1.0, T / epochs / s.finish_s) for s in slots if s.spare and s.finish_s > 0
        )
    aud.start(T, t1, idle, epochs)
    run_logger().info(
        "audits: %d of %d tasks (pi %.3f) at ~%.1f s each: ~%d in the servers' idle time (%.2f an epoch), "
        "%d on %.0f %% of a session of ~%.0f s",
        aud.budget + aud.idle_expected,
        aud.n_tasks,
        aud.pi,
        t1,
        aud.idle_expected,
        idle,
        aud.budget,
        100 * aud.share,
        T,
    )


def _audit_models(st: RunState) -> tuple[Any, ...]:
    """The live servers' models (``ServerModel``, time correction applied); () for a FixedSchedule."""
    models = st.controller.models() if hasattr(st.controller, "models") else ()
    live = set(dispatch.live_server_names(st.client))
    return tuple(m for m in models if m.name in live)


def _place_audits(st: RunState, epoch: int, final: bool) -> dict[str, int]:
    """Submit the queued audits beside the window that reconstructs now (its assignment's x and Z, Eq.
    2-3, or its plan's): those that fit a server's idle time (``place_audits``) cost nothing; the others
    are charged their predicted extra seconds while the share budget (``SessionAudits.budget_s``, less
    what is spent) holds them, and wait for the next window's idle time otherwise. After the last window
    (``final``) every audit left is charged; those the budget cannot hold are dropped (reported)."""
    from edgerecon.flows.quality_signal import place_audits

    aud = st.audits
    target = epoch if final else st.started_epoch
    counts = {"epoch": target, "idle": 0, "charged": 0, "deferred": 0, "tail": 0, "dropped": 0}
    if not aud.pending:
        return counts
    if final:
        x: dict[str, int] = {}
        r, Z = 1.0, 0.0
    else:
        p, a = plain(st.plans[target]), getattr(st.controller, "assignments", {}).get(target)
        x, Z = (dict(a.x), float(a.Z)) if a is not None else (dict(p["x"]), float(p["Z"]))
        r = float(p["r"])
        _wait_for_recon(st)  # the window's tasks reach the scheduler first: the audits queue behind
    running: dict[str, int] = {}
    for job in aud.inflight:  # still running after _take_audits
        running[job["server"]] = running.get(job["server"], 0) + 1
    models = _audit_models(st)
    # after the last window nothing reconstructs: no server is spare, every audit lengthens the session
    slots = place_audits(len(aud.pending), models, x, r, Z, aud.cost_scale, running, spare=not final)
    budget = aud.budget_s(time.perf_counter() - aud.created)
    for job, slot in zip(list(aud.pending), slots, strict=False):
        if not slot.idle:
            if aud.spent_s() + slot.extra_s > budget + 1e-9:
                break  # the later slots assumed this one: they wait too
            aud.charged_s += slot.extra_s
        kind = "tail" if final else ("idle" if slot.idle else "charged")
        counts[kind] += 1
        aud.pending.remove(job)
        fut = _submit_audit(st, job, slot)
        aud.inflight.append({**job, "kind": kind, "placed": target, "server": slot.server, "future": fut})
    counts["deferred"] = 0 if final else len(aud.pending)
    if final and aud.pending:
        counts["dropped"] = len(aud.pending)
        aud.dropped.extend({k: v for k, v in j.items() if k != "delivered"} for j in aud.pending)
        run_logger().warning(
            "%d sampled audits not run: the share budget (%.1f s) is spent", len(aud.pending), budget
        )
        aud.pending = []
    into = aud.placed.setdefault(target, {})  # beside the last window, then after it (the tail)
    for k, v in counts.items():
        if k != "epoch":
            into[k] = into.get(k, 0) + v
    return counts


def _submit_audit(st: RunState, job: dict[str, Any], slot: Any) -> Any:
    """One audit (``audit_task``) on ``slot.server``, at a Dask priority below the reconstructions (0):
    a server with no free slot runs its window's tasks first."""
    from edgerecon.cluster.tags import server_tag
    from edgerecon.flows.quality_signal import AUDIT_PRIORITY

    if st.tau is None:  # submit_audits queues none without tau
        raise ValueError("an audit scores an F-score, which needs tau; the session has none")
    return st.client.submit(
        dispatch.timed_call,
        audit_task,
        st.session_path,
        int(job["timestamp"]),
        job["delivered"],
        st.out_dir,
        st.backend,
        st.preset,
        float(st.tau),
        resources={server_tag(slot.server): 1},
        pure=False,
        priority=AUDIT_PRIORITY,
        key=f"audit-{job['timestamp']}-{time.time_ns()}",
    )


def _wait_for_recon(st: RunState, timeout_s: float = 3.0) -> None:
    """Wait (bounded) until this client has submitted the running window's reconstructions (keys
    ``recon-<ts>-``, ``dispatch.run_placements``): an audit submitted before them would take a slot
    they need, whatever its priority (the reconstruct stage submits them from its own thread)."""
    sel = st.selection or {}
    todo = {int(t) for t in sel.get("selected", []) if int(t) not in st.finished}
    deadline = time.monotonic() + timeout_s
    while todo and time.monotonic() < deadline:
        keys = [str(k) for k in list(st.client.futures)]
        seen = {k.split("-")[1] for k in keys if k.startswith("recon-")}
        if {str(t) for t in todo} <= seen:
            return
        time.sleep(0.02)


def _take_audits(st: RunState, block: bool) -> None:
    """Take in the submitted audits that are done (all of them, waiting, when ``block``): each joins the
    estimate with where and when it ran; an audited task's r = 1 cloud becomes its output; its measured
    time over the server's model updates ``cost_scale`` (the median so far: the box may be loaded)."""
    import statistics

    aud = st.audits
    by_ts = {int(q["timestamp"]): q for q in st.tasks}
    model_t1 = {m.name: float(m.batch_time(1, 1.0)) for m in _audit_models(st)} if aud.inflight else {}
    for job in list(aud.inflight):
        fut = job["future"]
        if not block and not fut.done():
            continue
        aud.inflight.remove(job)
        ts = int(job["timestamp"])
        try:
            out = fut.result(timeout=st.task_timeout_s)
            value, seconds = dict(out["value"]), float(out.get("compute_s") or 0.0)
            run = {k: out.get(k) for k in ("server", "start", "end")}
        except Exception as exc:  # a lost server: the task stays unaudited, the report says why
            value = {"timestamp": ts, "fscore": None, "reason": f"{type(exc).__name__}: {exc}"}
            seconds, run = 0.0, {"server": job.get("server"), "start": None, "end": None}
        where = {"placed": job["placed"], "kind": job["kind"], **run}
        aud.add(int(job["epoch"]), value, job["stratum"], seconds, **where)
        if seconds > 0 and run["server"] in model_t1:  # what an audit takes on this box, as measured
            aud.cost_seen.append(seconds / model_t1[run["server"]])
            aud.cost_scale = float(statistics.median(aud.cost_seen))
        rec = by_ts.get(ts)
        if value.get("fscore") is not None and value.get("cloud") and rec is not None:
            rec.update(delivered_cloud=rec["cloud"], cloud=value["cloud"], audit=value)


def _audit_rows(st: RunState) -> None:
    """Every epoch row's audit figures once all audits are in: its window's audits and their seconds,
    the audits placed beside its reconstructions (idle, charged, tail) and the seconds they added to it
    (measured, ``SessionAudits.added_by_epoch``)."""
    aud = st.audits
    added = aud.added_by_epoch()
    last = max((int(row["epoch"]) for row in st.epochs), default=None)
    for row in st.epochs:
        e = int(row["epoch"])
        mine = [x for x in aud.entries if x["epoch"] == e]
        p = aud.placed.get(e, {})
        row.update(
            {
                "audits": len(mine),
                "audit_s": sum(x["seconds"] for x in mine),
                "audits_idle": p.get("idle", 0),
                "audits_charged": p.get("charged", 0) + p.get("tail", 0),
                # the session's end waiting for its audits is the last epoch's
                "audit_added_s": added.get(e, 0.0) + (aud.tail_s if e == last else 0.0),
            }
        )
