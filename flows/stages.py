"""The stages of an epoch (paper Fig. 6): P3 in advance (``plan_stage``), P4 (``assign_stage``), the DD on
the DD worker (``detect_stage``), the reconstructions pinned to the servers by x (``reconstruct_stage``) and
the controller's observation (``observe_stage``), with the records they make. Plain calls: the engine
(``flows.engine``) runs them, in threads where they overlap (``flows.epoch``)."""

from __future__ import annotations

import time
from typing import Any

from edgerecon.cluster import dispatch, work
from edgerecon.cluster import plan as cplan
from edgerecon.flows.control import NO_DD
from edgerecon.flows.prefect_api import run_logger
from edgerecon.flows.state import RunState, get_run, plain, progress


def plan_stage(run_key: str, epoch: int) -> dict[str, Any]:
    """P3 in advance for ``epoch`` (d, r, window size, expected quality, x, Z, Q)."""
    st = get_run(run_key)
    t0 = time.perf_counter()
    arrivals = st.live.arrivals(st.next_index) if st.live is not None else None
    with st.lock:
        p = st.controller.plan(epoch) if arrivals is None else st.controller.plan(epoch, arrivals)
    st.plans[epoch] = p
    out = {**plain(p), "stage_s": time.perf_counter() - t0}
    live = out.get("live") or {}
    if live.get("traded"):
        b = live.get("before") or {}
        run_logger().warning(
            "epoch %d: the box falls behind the cameras (%.1f tasks would wait, backlog limit "
            "%d): the controller trades quality for latency within A's budget (expected "
            "quality >= %.3f): r %.2f -> %.2f, d %.4f -> %.4f, planned epoch %.2f -> %.2f s "
            "(V x %g)",
            epoch,
            live["waiting"],
            live["backlog_limit"],
            live["quality_budget"],
            b.get("r", 0),
            out["r"],
            b.get("d", 0),
            out["d"],
            b.get("Z", 0),
            out["Z"],
            live["V_factor"],
        )
    elif live.get("falling_behind"):
        run_logger().warning(
            "epoch %d: the box falls behind the cameras (%.1f tasks would wait, backlog limit "
            "%d) and no plan within A's budget is faster",
            epoch,
            live["waiting"],
            live["backlog_limit"],
        )
    return out


def assign_stage(run_key: str, epoch: int, n_selected: int, window_size: int) -> dict[str, Any]:
    """P4 over the live servers for the ``n_selected`` tasks the DD actually selected."""
    st = get_run(run_key)
    t0 = time.perf_counter()
    live = dispatch.live_server_names(st.client)
    with st.lock:
        a = st.controller.assign(epoch, n_selected, servers=live, window_size=window_size)
    return {**plain(a), "live": live, "stage_s": time.perf_counter() - t0}


def _dd(st: RunState, timestamps: list[int], d: float, reference_ts: int | None) -> dict[str, Any]:
    cap = sum(s.x_max for s in st.inventory.servers if s.name in dispatch.live_server_names(st.client))
    if st.strategy in NO_DD:  # no difference detector: every task of the window runs
        now = time.time()
        sel = {
            "selected": list(timestamps),
            "scores": {},
            "consumed": list(timestamps),
            "reference_ts": timestamps[-1],
            "threshold": 0.0,
            "decode_s": 0.0,
            "diff_s": 0.0,
        }
        return {**sel, "dd": {"worker": None, "start": now, "end": now, "compute_s": 0.0}}
    path = st.session_path
    if st.live is not None:  # a view of the growing folder: the cameras the whole window delivered
        path, reference_ts = st.live.window_path(timestamps, reference_ts)
    args = (path, timestamps, float(d), reference_ts, max(1, cap))
    out = dd_call(st, work.dd_window, *args)
    sel = out.pop("value")
    return {**sel, "dd": out}


def dd_call(st: RunState, fn: Any, *args: Any) -> dict[str, Any]:
    """``fn(*args)`` on the DD worker (``timed_call``'s dict), waiting a bounded time for a replacement
    when the DD worker is lost (``dispatch.dd_result``); in the flow process instead when it stays lost and
    the operator allowed it (``st.dd_local_fallback``)."""
    return dd_wait(st, dispatch.submit_dd(st.client, fn, *args), fn, args, "running it")


def dd_wait(st: RunState, fut: Any, fn: Any, args: tuple, doing: str) -> dict[str, Any]:
    """The result of ``fut`` (``fn(*args)`` submitted to the DD worker), with ``dd_call``'s bounded wait
    for a replacement and its fallback to the flow process (``doing`` names it in the warning)."""
    try:
        out = dispatch.dd_result(
            st.client,
            fut,
            timeout_s=st.task_timeout_s,
            replacement_wait_s=st.dd_replacement_wait_s,
            log=run_logger(),
            known=[st.inventory.dd.name],
            lost_since=st.dd_lost_since,
        )
        st.dd_lost_since = None  # it ran on a DD worker
        return dict(out)
    except dispatch.DDWorkerLost as exc:
        st.dd_lost_since = exc.lost_since  # the next DD call waits only what is left of the wait
        if not st.dd_local_fallback:
            raise
        run_logger().warning("%s; %s in the flow process (dd_local_fallback)", exc, doing)
        return dispatch.timed_call(fn, *args)


def detect_stage(
    run_key: str, epoch: int, timestamps: list[int], d: float, reference_ts: int | None
) -> dict[str, Any]:
    """The DD of window ``epoch`` on the DD worker: which of ``timestamps`` differ by more than d."""
    st = get_run(run_key)
    t0 = time.perf_counter()
    sel = _dd(st, timestamps, d, reference_ts)
    run_logger().info(
        "DD window %d at d=%.4f: %d of %d tasks selected",
        epoch,
        d,
        len(sel["selected"]),
        len(sel["consumed"]),
    )
    progress("dd", epoch=epoch, selected=len(sel["selected"]), consumed=len(sel["consumed"]))
    return {**sel, "stage_s": time.perf_counter() - t0}


def reused_record(st: RunState, epoch: int, ts: int) -> dict[str, Any]:
    """The record of task ``ts`` that an earlier run finished (``st.finished``), as this epoch's: its own
    r, cloud and recorded stage times, no worker and no start/end (so ``_span`` leaves it out of the
    server times the controller fits: a reused task costs nothing now, and its recorded time was paid at
    another r, possibly on another server)."""
    rec = dict(st.finished[ts])
    rec.update(
        epoch=epoch,
        reused=True,
        resumed=True,
        server=None,
        worker=None,
        start=None,
        end=None,
        compute_s=0.0,
        emulated_delay_s=0.0,
    )
    return rec


def _failed_record(ts: int, r: float, reason: str | None) -> dict[str, Any]:
    return {"timestamp": ts, "r": r, "status": "failed", "reason": reason, "cloud": None, "reused": False}


def memory_refused(st: RunState, pl: list[Any], r: float) -> dict[int, tuple[str, str]]:
    """The placements whose task cannot fit its server's memory limit (``tasks.recon.memory``'s estimate
    at ratio ``r`` above the inventory's ``memory`` of that server): timestamp -> (server, why, with the
    numbers and the setting to raise). They are refused before dispatch; the others run."""
    from edgerecon.tasks.recon.memory import estimate_task_memory

    limits = {s.name: s.memory for s in st.inventory.servers if s.memory}
    if not pl or not limits or not getattr(st.session, "cameras", None):
        return {}
    est = estimate_task_memory(st.session, r)
    out = {
        p.timestamp: (
            p.server,
            dispatch.memory_refusal(p.server, est.bytes, limits[p.server], est.describe()),
        )
        for p in pl
        if est.bytes > limits.get(p.server, float("inf"))
    }
    if out:
        run_logger().warning("tasks %s: %s", sorted(out), next(iter(out.values()))[1])
    return out


def reconstruct_stage(
    run_key: str,
    epoch: int,
    timestamps: list[int],
    r: float,
    x: dict[str, int],
    reused: list[int] | None = None,
) -> dict[str, Any]:
    """Reconstruct ``timestamps`` at ratio r on the servers x names (one resource unit per task); the
    tasks ``reused`` were finished by an earlier run (``st.finished``, at whatever r) and are taken as
    they are.

    Orphans of a lost server are re-planned over the live ones (P4 again). Returns per-task records
    (worker, start, end, status, cloud, reused) and the re-plans.
    """
    st = get_run(run_key)
    log = run_logger()
    t0 = time.perf_counter()
    t_wall = time.time()
    reused_recs = [reused_record(st, epoch, ts) for ts in (reused or [])]
    if not timestamps:
        return {
            "records": sorted(reused_recs, key=lambda q: q["timestamp"]),
            "replans": [],
            "stage_s": time.perf_counter() - t0,
        }

    upto = max(timestamps)

    def call(ts: int) -> tuple[Any, tuple, dict]:
        path = st.session_path if st.live is None else st.live.task_path(ts, upto)  # its cameras only
        return work.reconstruct, (path, ts, r, st.out_dir, st.backend, st.preset), {"holdout": st.holdout}

    def replan(live: list[str], orphans: list[int]) -> dict[str, int]:
        with st.lock:
            a = plain(st.controller.assign(epoch, len(orphans), servers=live, window_size=len(timestamps)))
        log.warning("re-planned %d tasks over %s: x=%s", len(orphans), live, a["x"])
        return dict(a["x"])

    pl = cplan.placements(x, timestamps)
    refused = memory_refused(st, pl, r)
    pl = [p for p in pl if p.timestamp not in refused]
    res = (
        dispatch.run_placements(st.client, call, pl, replan, timeout_s=st.task_timeout_s * max(1, len(pl)))
        if pl
        else dispatch.DispatchResult()
    )
    records = list(reused_recs)
    for ts, (server, why) in sorted(refused.items()):
        run_fields = {**dict.fromkeys(dispatch.RUN_KEYS), "server": server}
        records.append({**_failed_record(ts, r, why), "epoch": epoch, **run_fields})
        progress("task", epoch=epoch, timestamp=ts, status="failed")
    deaths = None
    for ts in sorted(res.results):
        out = res.results[ts]
        reason = out.get("error")
        if out.get("value") is None and reason and "KilledWorker" in reason:
            if deaths is None:  # distributed knows why its workers died: name memory where it was that
                deaths = dispatch.worker_deaths(st.client, t_wall)
            cause = dispatch.memory_cause(deaths, f"recon-{ts}-")
            reason = f"{cause} ({reason})" if cause else reason
        rec = dict(out.get("value") or _failed_record(ts, r, reason))
        rec.update(epoch=epoch, **{k: out.get(k) for k in dispatch.RUN_KEYS})
        records.append(rec)
        progress("task", epoch=epoch, timestamp=ts, status=rec["status"])
    _volume_warnings(st, records, log)
    failed = [r_["timestamp"] for r_ in records if r_["status"] != "ok"]
    if failed:
        log.warning(
            "epoch %d: tasks %s failed: %s",
            epoch,
            failed,
            {r_["timestamp"]: r_.get("reason") for r_ in records if r_["status"] != "ok"},
        )
    return {
        "records": sorted(records, key=lambda q: q["timestamp"]),
        "replans": res.replans,
        "paused_for_memory": res.paused,
        "stage_s": time.perf_counter() - t0,
    }


def _volume_warnings(st: RunState, records: list[dict[str, Any]], log: Any) -> None:
    """The hull's capture-volume warnings (`rig.boundary_warning`, issue 20), which the workers record in a
    task's details: on the run's console and in the Prefect log, each once a run (`st.volume_warned`; each
    worker process records a face's warning with the first task that touches it)."""
    seen = st.volume_warned
    for rec in records:
        warning = (rec.get("details") or {}).get("volume_warning")
        if warning and warning not in seen:
            seen.add(warning)
            log.warning("task %s: %s", rec.get("timestamp"), warning)


def unreadable_records(sel: dict[str, Any], r: float) -> list[dict[str, Any]]:
    """Failed task records for the window's tasks whose frames the DD could not read (``Selection.
    unreadable``): the report counts them as failed, naming the camera and file, not as skipped."""
    out = []
    for ts, v in sorted((int(k), v) for k, v in (sel.get("unreadable") or {}).items()):
        out.append(
            {
                "timestamp": ts,
                "r": r,
                "status": "failed",
                "cloud": None,
                "reused": False,
                "reason": (f"unreadable frame: camera {v.get('camera')}, {v.get('file')}: {v.get('reason')}"),
                "stages": {},
                "points": 0,
                "details": {"unreadable": v},
            }
        )
    return out


def observe_stage(run_key: str, epoch: int, obs: dict[str, Any]) -> dict[str, Any]:
    """The controller observes epoch ``epoch`` (corrects Q with the observed quality, refits S and A)."""
    from edgerecon.models.controller import Observation

    st = get_run(run_key)
    t0 = time.perf_counter()
    with st.lock:
        rec = st.controller.observe(epoch, Observation(**obs))
    return {**plain(rec), "stage_s": time.perf_counter() - t0}


def next_window(st: RunState, size: int, plan: dict[str, Any] | None = None) -> list[int]:
    """The tasks of the next window from ``st.next_index``: offline the next ``size`` timestamps; live
    the next ``size`` that arrive (waiting for them: the arrival-bounded X of the arbitrary policy fills
    within about one epoch, so the arbitrary window also closes at max(alpha, beta^MIN) after its first task
    with what came; a fixed window waits for all of its tasks), or fewer at the session's end."""
    size = max(1, size)
    if st.live is None:
        return st.timestamps[st.next_index : st.next_index + size]
    deadline = None
    if st.strategy == "arbitrary" and plan is not None:
        beta_min = float(getattr(getattr(st.controller, "config", None), "beta_min_s", 4.0))
        deadline = time.monotonic() + max(float(plan.get("Z") or 0.0), beta_min)
    return st.live.take(st.timestamps, st.next_index, size, deadline)


def stamp_record(st: RunState, rec: dict[str, Any]) -> None:
    """The latency fields of a task record (issue 12): ``published_s``, when its cloud was on disk for a
    viewer (the worker's end, wall clock; a reused task keeps the earlier run's), and live, when its frames
    arrived (``last_arrival_s``, ...), the cameras it had and those ``missing`` and ``why``. Offline
    ``last_arrival_s`` is None."""
    if not rec.get("reused"):
        rec["published_s"] = rec.get("end") if rec.get("status") == "ok" else None
    else:
        rec.setdefault("published_s", None)
    if st.live is not None:
        st.live.annotate(rec)
    else:
        rec.setdefault("last_arrival_s", None)
