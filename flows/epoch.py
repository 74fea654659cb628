"""One optimisation epoch, paper Fig. 6 and Sec. 5.4: its work (``epoch_body``, run by ``flows.engine``'s
thread) and its Prefect flow run (``epoch_flow``, ``walk/epoch-7``, a view of that work).

In epoch t the engine: assigns the selected tasks of window t (P4, ``controller.assign``) and pins them to
the servers as Dask resource restrictions; WHILE they reconstruct, collects the scores of window t-1
(computed on the DD worker) and lets the controller observe it, plans d and r of epoch t+1 in advance (P3,
``controller.plan``) and runs the DD of window t+1 on the DD worker; then submits the scoring of window t
against the references, to be observed by epoch t+1 (Sec. 5.4). The stages are plain calls in threads of
the flow's process; the DD and the scoring are Dask tasks on the DD worker, the reconstructions plain Dask
tasks on the servers (``cluster.dispatch``: a Prefect task run per reconstruction costs ~130-300 ms of
orchestration on these machines). No Prefect call is on this path (``flows.engine``).

The epoch's flow run is created by the session flow's thread once the engine began the epoch; it writes
the epoch's line to its log, publishes the tables of the epochs observed meanwhile and the partial report,
and returns the epoch's row. The controller's decisions are tabulated in the epoch's artifact.
"""

from __future__ import annotations

import contextvars
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, is_dataclass
from typing import Any

from edgerecon.cluster import dispatch, work
from edgerecon.cluster import plan as cplan
from edgerecon.flows.artifacts import epoch_artifacts
from edgerecon.flows.control import NO_DD, NOT_PIPELINED
from edgerecon.flows.quality_signal import audit_task
from edgerecon.flows.state import RunState, get_run, progress
from prefect import flow, get_run_logger


def _plain(obj: Any) -> dict[str, Any]:
    return asdict(obj) if is_dataclass(obj) and not isinstance(obj, type) else dict(obj)


def _log() -> Any:
    """The run's Prefect logger, or this module's logger outside a run (an epoch run without the API)."""
    from prefect.exceptions import MissingContextError

    try:
        return get_run_logger()
    except MissingContextError:
        return logging.getLogger(__name__)


class _Background:
    """A stage run in a thread of this process: ``result`` and ``wait`` of a future."""

    def __init__(self, fn: Any, *args: Any) -> None:
        self._value: Any = None
        self._error: BaseException | None = None
        ctx = contextvars.copy_context()
        self._thread = threading.Thread(target=ctx.run, args=(self._run, fn, *args), daemon=True)
        self._thread.start()

    def _run(self, fn: Any, *args: Any) -> None:
        try:
            self._value = fn(*args)
        except BaseException as exc:  # handed to the caller of result()
            self._error = exc

    def wait(self) -> None:
        self._thread.join()

    def result(self) -> Any:
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._value


def _submit(stage: Any, *args: Any) -> _Background:
    """``stage(*args)`` in a thread of this process (``result``/``wait`` of a future)."""
    return _Background(stage, *args)


def api_lost(st: RunState, exc: BaseException) -> bool:
    """Whether ``exc`` came with the Prefect API gone (then ``st.offline`` from here on)."""
    if st.offline:
        return True
    if not st.api_url or api_reachable(st):
        return False
    _log().warning(
        "a Prefect call failed with the API gone (%s: %s): going on without it", type(exc).__name__, exc
    )
    return True


def api_reachable(st: RunState) -> bool:
    """Whether the Prefect API still answers (always True for the temporary in-process server). Once
    it does not, the session goes on without Prefect tracking (``st.offline``) and says so once."""
    if st.offline or not st.api_url:
        return not st.offline
    from edgerecon.flows.prefect_server import healthy

    if healthy(st.api_url, timeout_s=3.0):
        return True
    st.offline = True
    _log().warning(
        "the Prefect API at %s does not answer: the session goes on without Prefect tracking "
        "(epochs and tasks are not recorded in the UI from here on; report.json is still "
        "written after each epoch)",
        st.api_url,
    )
    return False


def cancel_requested(st: RunState) -> bool:
    """Whether the session's flow run is being cancelled (Cancelling or Cancelled in Prefect: the UI,
    `prefect flow-run cancel`). A run in this process has no runner to kill it, so the flow asks before
    each epoch; without the API (``st.offline``) nothing can cancel it there."""
    from prefect.client.orchestration import get_client
    from prefect.runtime import flow_run

    if st.offline or not flow_run.id:
        return False
    try:
        with get_client(sync_client=True) as client:
            state = client.read_flow_run(flow_run.id).state
    except Exception as exc:
        api_lost(st, exc)
        return False
    return state is not None and (state.is_cancelling() or state.is_cancelled())


def run_epoch(session_name: str, epoch: int, run_key: str) -> dict[str, Any]:
    """Epoch ``epoch``'s flow run (``epoch_flow``), or its body as a plain call once the Prefect API is gone
    (the view is safe to run again: it waits for the engine's row and publishes what is still unpublished)."""
    st = get_run(run_key)
    if not api_reachable(st):
        return epoch_flow.fn(session_name, epoch, run_key)
    try:
        return epoch_flow(session_name, epoch, run_key)
    except Exception as exc:
        if not api_lost(st, exc):
            raise
        return epoch_flow.fn(session_name, epoch, run_key)


def plan_stage(run_key: str, epoch: int) -> dict[str, Any]:
    """P3 in advance for ``epoch`` (d, r, window size, expected quality, x, Z, Q)."""
    st = get_run(run_key)
    t0 = time.perf_counter()
    arrivals = st.live.arrivals(st.next_index) if st.live is not None else None
    with st.lock:
        p = st.controller.plan(epoch) if arrivals is None else st.controller.plan(epoch, arrivals)
    st.plans[epoch] = p
    out = {**_plain(p), "stage_s": time.perf_counter() - t0}
    live = out.get("live") or {}
    if live.get("traded"):
        b = live.get("before") or {}
        _log().warning(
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
        _log().warning(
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
    return {**_plain(a), "live": live, "stage_s": time.perf_counter() - t0}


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
    return _dd_wait(st, dispatch.submit_dd(st.client, fn, *args), fn, args, "running it")


def _dd_wait(st: RunState, fut: Any, fn: Any, args: tuple, doing: str) -> dict[str, Any]:
    """The result of ``fut`` (``fn(*args)`` submitted to the DD worker), with ``dd_call``'s bounded wait
    for a replacement and its fallback to the flow process (``doing`` names it in the warning)."""
    try:
        out = dispatch.dd_result(
            st.client,
            fut,
            timeout_s=st.task_timeout_s,
            replacement_wait_s=st.dd_replacement_wait_s,
            log=_log(),
            known=[st.inventory.dd.name],
            lost_since=st.dd_lost_since,
        )
        st.dd_lost_since = None  # it ran on a DD worker
        return dict(out)
    except dispatch.DDWorkerLost as exc:
        st.dd_lost_since = exc.lost_since  # the next DD call waits only what is left of the wait
        if not st.dd_local_fallback:
            raise
        _log().warning("%s; %s in the flow process (dd_local_fallback)", exc, doing)
        return dispatch.timed_call(fn, *args)


def detect_stage(
    run_key: str, epoch: int, timestamps: list[int], d: float, reference_ts: int | None
) -> dict[str, Any]:
    """The DD of window ``epoch`` on the DD worker: which of ``timestamps`` differ by more than d."""
    st = get_run(run_key)
    t0 = time.perf_counter()
    sel = _dd(st, timestamps, d, reference_ts)
    _log().info(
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
        _log().warning("tasks %s: %s", sorted(out), next(iter(out.values()))[1])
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
    log = _log()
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
            a = _plain(st.controller.assign(epoch, len(orphans), servers=live, window_size=len(timestamps)))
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


def submit_score(st: RunState, epoch: int, window: list[int], clouds: dict[int, str | None]) -> Any:
    """Score window ``epoch`` on the DD worker (a Dask future of ``timed_call``, with the call for a
    fallback), or None when the run observes no quality. The signal is the run's (``flows.quality_signal``):
    F-scores against references, or held-out views. The flow collects it while the servers reconstruct
    the next window (``collect_score``)."""
    plain = {int(k): v for k, v in clouds.items()}
    path = st.session_path if st.live is None else st.live.window_path(window)[0]
    # The two scorers differ in signature: the call is built as a callable and its arguments.
    fn: Callable[..., dict[str, Any]]
    args: tuple[object, ...]
    if st.audits is not None:  # no references: the window's sampled tasks are audited at r = 1 instead
        return "audit", submit_audits(st, epoch, window, plain)
    if st.quality_signal == "proxy":
        fn, args = work.score_window_proxy, (path, window, plain, st.previous_cloud, st.out_dir, st.preset)
    elif st.tau is not None:
        fn, args = (
            work.score_window,
            (path, window, plain, float(st.tau), st.previous_cloud, st.reference_dir),
        )
    else:
        return None
    return dispatch.submit_dd(st.client, fn, *args), args, fn


def collect_score(run_key: str) -> None:
    """Wait for the pending window's scores, let the controller observe it (corrects Q, refits S, A and
    the server models) and complete its row and artifacts. Called by the next epoch once its
    reconstructions are submitted (Sec. 5.4: window t-1 is evaluated while the servers process t), or by
    the session flow after the last epoch."""
    st = get_run(run_key)
    if st.pending is None:
        return
    epoch, fut, obs, row, records = st.pending
    st.pending = None
    t0 = time.perf_counter()
    timing: dict[str, Any] = {}
    if fut is None:
        score: dict[str, Any] = {"quality": None, "scores": {}, "reason": "no references"}
    elif fut[0] == "audit":
        with st.lock:  # it completes records the partial report reads (``flows.engine``'s view)
            score = collect_audits(st, epoch, fut[1], row, records)
    else:
        try:
            out = _score_result(st, *fut)
            score = dict(out["value"])
            timing["score_s"] = out["compute_s"]
        except Exception as exc:  # a lost DD worker or a scoring crash: the epoch runs blind, says why
            score = {"quality": None, "scores": {}, "reason": f"scoring failed: {type(exc).__name__}: {exc}"}
    timing["score_wait_s"] = time.perf_counter() - t0
    scores = {int(k): float(v) for k, v in score["scores"].items()}
    recon = [scores[int(q["timestamp"])] for q in records if int(q["timestamp"]) in scores]
    factor = None
    if score["quality"] is not None and recon and sum(recon) > 0:
        factor = float(score["quality"]) / (sum(recon) / len(recon))
    observed = observe_stage(run_key, epoch, {**obs, "quality": score["quality"], "quality_factor": factor})
    with st.lock:  # the row and records are in the partial report the view writes
        row.update(timing)
        _complete(row, records, score, scores, factor, observed)
    st.unpublished.append((row, records))
    _log().info(
        "epoch %d observed: quality %s (predicted %.3f)",
        epoch,
        "n/a" if score["quality"] is None else f"{score['quality']:.3f}",
        row.get("predicted_quality") or float("nan"),
    )


def _complete(
    row: dict[str, Any],
    records: list[dict[str, Any]],
    score: dict[str, Any],
    scores: dict[int, float],
    factor: float | None,
    observed: dict[str, Any],
) -> None:
    for q in records:
        q["fscore"] = scores.get(int(q["timestamp"]))
    row.update(
        observed_quality=score["quality"],
        quality_note=score.get("reason"),
        task_scores=scores,
        observed_quality_factor=factor,
        Q_after=observed.get("Q_after"),
        long_term_quality=observed.get("long_term_quality"),
        predicted_server_times_s=observed.get("predicted_times"),
        observe_s=observed["stage_s"],
    )


def submit_audits(st: RunState, epoch: int, window: list[int], clouds: dict[int, str | None]) -> list[Any]:
    """The audits of window ``epoch`` (issue 21, docs/audit.md): its sampled tasks (``st.audits``'s
    systematic sample, both strata), each to be reconstructed at r = 1 and to score what the session
    delivered for it (its cloud at the epoch's r, or the stale stand-in of a skipped task: the last cloud
    before it, Sec. 5.2). They are queued (``SessionAudits.pending``), not submitted: ``collect_audits``
    places them while the next window reconstructs, in its servers' idle time first. Returns the queued
    audits of this window ({timestamp, stratum, delivered, epoch})."""
    aud, plan = st.audits, _plain(st.plans[epoch])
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
    st: RunState, epoch: int, futs: list[Any], row: dict[str, Any], records: list[dict[str, Any]]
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
        audits=len(scores),
        audits_in=len(aud.entries),
        audits_placed=placed,
        audit_s=sum(e["seconds"] for e in aud.entries if e["epoch"] == epoch),
        audit_wait_s=time.perf_counter() - t0,
        audit_estimate=est["estimate"],
        audit_se=est["se"],
        audit_scores=scores,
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
        p = _plain(nxt)
        slots = place_audits(64, models, dict(p["x"]), float(p["r"]), float(p["Z"]), aud.cost_scale)
        # a spare server holds one audit at a time: as many an epoch as one epoch's time lasts of it
        idle = sum(1.0 for s in slots if s.idle and not s.spare) + sum(
            min(1.0, T / epochs / s.finish_s) for s in slots if s.spare and s.finish_s > 0
        )
    aud.start(T, t1, idle, epochs)
    _log().info(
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
        p, a = _plain(st.plans[target]), getattr(st.controller, "assignments", {}).get(target)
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
        _log().warning(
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
            audits=len(mine),
            audit_s=sum(x["seconds"] for x in mine),
            audits_idle=p.get("idle", 0),
            audits_charged=p.get("charged", 0) + p.get("tail", 0),
            # the session's end waiting for its audits is the last epoch's
            audit_added_s=added.get(e, 0.0) + (aud.tail_s if e == last else 0.0),
        )


def _unreadable_records(sel: dict[str, Any], r: float) -> list[dict[str, Any]]:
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


def _score_result(st: RunState, fut: Any, args: tuple, fn: Any = work.score_window) -> dict[str, Any]:
    return _dd_wait(st, fut, fn, args, "scoring")


def publish_observed(run_key: str) -> None:
    """The tables of the epochs observed since the last call, and the partial report: written while the
    servers reconstruct (after the next DD is submitted), off the path from observation to P3 and DD."""
    st = get_run(run_key)
    while st.unpublished:
        row, records = st.unpublished.pop(0)
        if st.offline:
            continue  # no API to publish to; the report holds the same rows
        try:  # the UI's tables are a view of the report: losing one must not lose the session
            epoch_artifacts(st.name, row, records, strategy=st.strategy, run_id=st.key)
        except Exception as exc:
            _log().warning(
                "epoch %d: its tables were not published to Prefect (%s: %s); report.json has them",
                row.get("epoch"),
                type(exc).__name__,
                exc,
            )
    if st.on_epoch is not None:
        st.on_epoch()


def observe_stage(run_key: str, epoch: int, obs: dict[str, Any]) -> dict[str, Any]:
    """The controller observes epoch ``epoch`` (corrects Q with the observed quality, refits S and A)."""
    from edgerecon.models.controller import Observation

    st = get_run(run_key)
    t0 = time.perf_counter()
    with st.lock:
        rec = st.controller.observe(epoch, Observation(**obs))
    return {**_plain(rec), "stage_s": time.perf_counter() - t0}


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


def _span(records: list[dict[str, Any]]) -> dict[str, float]:
    """Seconds each server spent on its batch (first start to last end), paper's C_k. A task the worker
    found already on disk (`reused`: the profiling's own task at that r, a rerun) did no work now: its
    ~0 s is left out, or the controller would fit O_k to it (seen on pose2sim_single's first epoch)."""
    by: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        if r.get("start") is not None and not r.get("reused"):
            by.setdefault(str(r["server"]), []).append(r)
    return {k: max(q["end"] for q in v) - min(q["start"] for q in v) for k, v in by.items()}


@flow(
    name="epoch",
    flow_run_name="{session_name}/epoch-{epoch}",
    validate_parameters=False,
    persist_result=False,
)
def epoch_flow(session_name: str, epoch: int, run_key: str) -> dict[str, Any]:
    """The flow run of epoch ``epoch`` of the session registered under ``run_key``, a view of the engine's
    work (``flows.engine``): waits for the epoch's row (raising the engine's error, so the run that fails
    is the epoch's), writes its line, publishes the tables of the epochs observed meanwhile and the partial
    report; returns the row."""
    st = get_run(run_key)
    row = st.engine.wait_done(epoch)
    _log().info(
        "epoch %d: d=%.4f r=%.2f x=%s selected %d/%d",
        epoch,
        row["d"],
        row["r"],
        row["x"],
        row["selected"],
        row["window"],
    )
    publish_observed(run_key)
    return row


def epoch_body(st: RunState, epoch: int, on_submitted: Callable[[], None] | None = None) -> dict[str, Any]:
    """The work of epoch ``epoch`` (the module docstring); returns the epoch's row. ``on_submitted`` is
    called once window t's reconstructions are on the servers (``flows.engine``: the cancel question)."""
    run_key = st.key
    st.started_epoch = epoch
    times: dict[str, Any] = {"start": time.time()}
    plan = _plain(st.plans[epoch])
    sel, times["boot_s"] = first_selection(st, run_key, epoch, plan)
    st.next_index = st.timestamps.index(sel["consumed"][-1]) + 1
    selected, window = list(sel["selected"]), list(sel["consumed"])
    progress("epoch", epoch=epoch, selected=len(selected), window=len(window))
    # A task an earlier run finished is the truth, at whatever r it ran: P4 places only the others.
    reused = [ts for ts in selected if ts in st.finished]
    todo = [ts for ts in selected if ts not in st.finished]
    pre, st.next_assign = st.next_assign, None
    ahead = pre is not None and pre[0] == epoch
    assign = pre[1] if pre is not None and ahead else assign_stage(run_key, epoch, len(todo), len(window))
    times["assign_s"] = 0.0 if ahead else assign["stage_s"]  # solved while window t-1 reconstructed
    rec_f = _submit(reconstruct_stage, run_key, epoch, todo, float(plan["r"]), dict(assign["x"]), reused)
    if on_submitted is not None:
        on_submitted()
    t_c = time.perf_counter()
    collect_score(run_key)  # window t-1, scored on a worker while window t reconstructs; before P3 of t+1
    times["collect_s"] = time.perf_counter() - t_c
    next_plan, dd_next = submit_next_dd(st, run_key, epoch, sel, rec_f)
    times["dd_next_submitted"] = time.time() if dd_next is not None else None
    recon = rec_f.result()
    times["recon_collected"] = time.time()
    st.selection = dd_next.result() if dd_next is not None else None
    records, score_fut = window_records(st, epoch, window, sel, recon, float(plan["r"]))
    times["next_plan_s"] = (next_plan or {}).get("stage_s", 0.0)
    row, obs = epoch_row(st, epoch, plan, assign, sel, recon, records, times)
    with st.lock:  # the view reads these for the partial report
        st.epochs.append(row)
        st.tasks.extend(records)
        st.pending = (epoch, score_fut, obs, row, records)
    line = (
        f"epoch {epoch}: d={plan['d']:.4f} r={plan['r']:.2f} x={row['x']} "
        f"selected {len(selected)}/{len(window)}"
    )
    progress("epoch_done", epoch=epoch, line=line)  # the console's one line per epoch (flows.runner)
    return row


def first_selection(
    st: RunState, run_key: str, epoch: int, plan: dict[str, Any]
) -> tuple[dict[str, Any], float]:
    """This epoch's selection (``st.selection``), with the DD of the first window, which no earlier epoch
    ran in advance; returns it and the DD's seconds (0 when an earlier epoch ran it)."""
    if st.selection is not None:
        return st.selection, 0.0
    window = next_window(st, int(plan["window_size"]), plan)
    st.selection = sel = detect_stage(run_key, epoch, window, float(plan["d"]), None)
    return sel, float(sel["stage_s"])


def submit_next_dd(
    st: RunState, run_key: str, epoch: int, sel: dict[str, Any], rec_f: Any
) -> tuple[dict[str, Any] | None, Any]:
    """P3 of epoch t+1 in advance and the DD of window t+1 (after ``sel``, window t's selection) submitted
    while window t reconstructs (Fig. 6; a strategy in ``NOT_PIPELINED`` waits for ``rec_f`` first);
    returns (the plan, the DD's future), each None when no task remains."""
    if not st.more():
        return None, None
    next_plan = plan_stage(run_key, epoch + 1)  # in advance: before epoch t is observed (Sec. 5.1)
    nxt = next_window(st, int(next_plan["window_size"]), next_plan)
    if st.strategy in NOT_PIPELINED:
        rec_f.wait()
    ref = int(sel["reference_ts"])
    if not nxt:  # live: empty when the session ended with every task covered
        return next_plan, None
    return next_plan, _submit(detect_then_assign, run_key, epoch + 1, nxt, float(next_plan["d"]), ref)


def detect_then_assign(
    run_key: str, epoch: int, timestamps: list[int], d: float, reference_ts: int | None
) -> dict[str, Any]:
    """The DD of window ``epoch``, then P4 for the tasks it selected (``st.next_assign``), both while the
    servers still reconstruct window ``epoch`` - 1: the next window's dispatch waits for neither. The
    controller sees the same calls in the same order as when P4 ran at the epoch's start (no observation
    comes between), so the decisions are the same."""
    sel = detect_stage(run_key, epoch, timestamps, d, reference_ts)
    st = get_run(run_key)
    todo = [ts for ts in sel["selected"] if ts not in st.finished]
    st.next_assign = (epoch, assign_stage(run_key, epoch, len(todo), len(sel["consumed"])))
    return sel


def window_records(
    st: RunState, epoch: int, window: list[int], sel: dict[str, Any], recon: dict[str, Any], r: float
) -> tuple[list[dict[str, Any]], Any]:
    """The task records of window ``epoch`` (its reconstructions and its unreadable tasks, stamped), with
    its scoring submitted to the DD worker (``submit_score``'s future, observed by the next epoch)."""
    records = recon["records"] + _unreadable_records(sel, r)
    for q in records:
        stamp_record(st, q)
    clouds = {int(q["timestamp"]): (q["cloud"] if q["status"] == "ok" else None) for q in records}
    score_fut = submit_score(st, epoch, window, clouds)
    oks = [q for q in records if q["status"] == "ok"]
    if oks:
        last = max(oks, key=lambda q: q["timestamp"])
        st.previous_cloud = (int(last["timestamp"]), str(last["cloud"]))
    return records, score_fut


def epoch_row(
    st: RunState,
    epoch: int,
    plan: dict[str, Any],
    assign: dict[str, Any],
    sel: dict[str, Any],
    recon: dict[str, Any],
    records: list[dict[str, Any]],
    times: dict[str, Any],
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The epoch's row of the report and the controller's observation of it (quality still unknown)."""
    window, selected = list(sel["consumed"]), list(sel["selected"])
    server_times = _span(records)
    alpha = max(server_times.values(), default=0.0)
    nxt = st.selection
    beta = (nxt["dd"]["end"] - nxt["dd"]["start"]) if nxt else 0.0
    obs = {
        "window_size": len(window),
        "n_selected": len(selected),
        "quality": None,
        "server_times": server_times,
        "dd_time_s": float(sel["dd"].get("compute_s") or 0.0),
    }
    critical = (
        times["boot_s"]
        + times["assign_s"]
        + max(recon["stage_s"], times["collect_s"] + times["next_plan_s"] + (nxt or {}).get("stage_s", 0.0))
    )
    row = {
        "epoch": epoch,
        "d": plan["d"],
        "r": plan["r"],
        "x": dict(assign["x"]),
        "planned_x": plan.get("x"),
        "window": len(window),
        "selected": len(selected),
        "skipped": len(window) - len(selected),
        "window_first": window[0],
        "window_last": window[-1],
        "predicted_quality": plan.get("expected_quality"),
        "observed_quality": None,
        "Q": plan.get("Q"),
        "Q_after": None,
        "Z": assign.get("Z"),
        "Z_planned": plan.get("Z"),
        "long_term_quality": None,
        "server_times_s": server_times,
        "alpha_s": alpha,
        "dd_next_s": beta,
        "idle_s": abs(alpha - beta) if nxt else 0.0,
        "dd_next": dict(nxt["dd"]) if nxt else None,
        "dd_next_window": list(nxt["consumed"]) if nxt else [],
        "dd_decode_s": sel.get("decode_s"),
        "dd_diff_s": sel.get("diff_s"),
        "reused": sum(1 for q in records if q.get("reused")),
        "failed": sum(1 for q in records if q["status"] != "ok"),
        "replans": recon["replans"],
        # Workers paused for memory whose pending tasks went to the other servers (cluster.dispatch).
        "paused_for_memory": recon.get("paused_for_memory", []),
        "critical_path_s": critical,
        "assign_ahead": times["assign_s"] == 0.0,
        "collect_previous_s": times["collect_s"],
        "dd_next_submitted": times["dd_next_submitted"],
        "recon_collected": times["recon_collected"],
        "plan_solve": plan.get("solve"),
        "assign_solve": assign.get("solve"),
        "live": plan.get("live"),
        "start": times["start"],
        "end": time.time(),
    }
    return row, obs
