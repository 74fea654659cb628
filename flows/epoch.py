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
import threading
import time
from collections.abc import Callable
from typing import Any

from edgerecon.cluster import dispatch, work
from edgerecon.flows.artifacts import epoch_artifacts
from edgerecon.flows.audits import collect_audits, submit_audits
from edgerecon.flows.control import NOT_PIPELINED
from edgerecon.flows.prefect_api import api_lost, api_reachable, run_logger
from edgerecon.flows.records import EpochRow
from edgerecon.flows.stages import (
    assign_stage,
    dd_wait,
    detect_stage,
    next_window,
    observe_stage,
    plan_stage,
    reconstruct_stage,
    stamp_record,
    unreadable_records,
)
from edgerecon.flows.state import RunState, get_run, plain, progress
from prefect import flow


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


def run_epoch(session_name: str, epoch: int, run_key: str) -> EpochRow:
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


def submit_score(st: RunState, epoch: int, window: list[int], clouds: dict[int, str | None]) -> Any:
    """Score window ``epoch`` on the DD worker (a Dask future of ``timed_call``, with the call for a
    fallback), or None when the run observes no quality. The signal is the run's (``flows.quality_signal``):
    F-scores against references, or held-out views. The flow collects it while the servers reconstruct
    the next window (``collect_score``)."""
    by_ts = {int(k): v for k, v in clouds.items()}
    path = st.session_path if st.live is None else st.live.window_path(window)[0]
    # The two scorers differ in signature: the call is built as a callable and its arguments.
    fn: Callable[..., dict[str, Any]]
    args: tuple[object, ...]
    if st.audits is not None:  # no references: the window's sampled tasks are audited at r = 1 instead
        return "audit", submit_audits(st, epoch, window, by_ts)
    if st.quality_signal == "proxy":
        fn, args = work.score_window_proxy, (path, window, by_ts, st.previous_cloud, st.out_dir, st.preset)
    elif st.tau is not None:
        fn, args = (
            work.score_window,
            (path, window, by_ts, float(st.tau), st.previous_cloud, st.reference_dir),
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
    timing: EpochRow = {}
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
    run_logger().info(
        "epoch %d observed: quality %s (predicted %.3f)",
        epoch,
        "n/a" if score["quality"] is None else f"{score['quality']:.3f}",
        row.get("predicted_quality") or float("nan"),
    )


def _complete(
    row: EpochRow,
    records: list[dict[str, Any]],
    score: dict[str, Any],
    scores: dict[int, float],
    factor: float | None,
    observed: dict[str, Any],
) -> None:
    for q in records:
        q["fscore"] = scores.get(int(q["timestamp"]))
    row.update(
        {
            "observed_quality": score["quality"],
            "quality_note": score.get("reason"),
            "task_scores": scores,
            "observed_quality_factor": factor,
            "Q_after": observed.get("Q_after"),
            "long_term_quality": observed.get("long_term_quality"),
            "predicted_server_times_s": observed.get("predicted_times"),
            "observe_s": observed["stage_s"],
        }
    )


def _score_result(st: RunState, fut: Any, args: tuple, fn: Any = work.score_window) -> dict[str, Any]:
    return dd_wait(st, fut, fn, args, "scoring")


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
            run_logger().warning(
                "epoch %d: its tables were not published to Prefect (%s: %s); report.json has them",
                row.get("epoch"),
                type(exc).__name__,
                exc,
            )
    if st.on_epoch is not None:
        st.on_epoch()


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
def epoch_flow(session_name: str, epoch: int, run_key: str) -> EpochRow:
    """The flow run of epoch ``epoch`` of the session registered under ``run_key``, a view of the engine's
    work (``flows.engine``): waits for the epoch's row (raising the engine's error, so the run that fails
    is the epoch's), writes its line, publishes the tables of the epochs observed meanwhile and the partial
    report; returns the row."""
    st = get_run(run_key)
    row = st.engine.wait_done(epoch)
    run_logger().info(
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


def epoch_body(st: RunState, epoch: int, on_submitted: Callable[[], None] | None = None) -> EpochRow:
    """The work of epoch ``epoch`` (the module docstring); returns the epoch's row. ``on_submitted`` is
    called once window t's reconstructions are on the servers (``flows.engine``: the cancel question)."""
    run_key = st.key
    st.started_epoch = epoch
    times: dict[str, Any] = {"start": time.time()}
    plan = plain(st.plans[epoch])
    sel, times["boot_s"] = first_selection(st, run_key, epoch, plan)
    st.next_index = st.timestamps.index(sel["consumed"][-1]) + 1
    selected, window = list(sel["selected"]), list(sel["consumed"])
    progress("epoch", epoch=epoch, selected=len(selected), window=len(window))
    # A task an earlier run finished is the truth, at whatever r it ran: P4 places only the others.
    reused = [ts for ts in selected if ts in st.finished]
    todo = [ts for ts in selected if ts not in st.finished]
    pre, st.next_assign = st.next_assign, None
    # P4 solved ahead holds while its servers are still live (and admitted, cluster.joiners): one lost
    # since, or a replacement not yet profiled, and P4 runs again here, on the path
    ahead = pre is not None and pre[0] == epoch and _still_live(st, pre[1])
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


def _still_live(st: RunState, assign: dict[str, Any]) -> bool:
    live = set(dispatch.live_server_names(st.client))
    return all(n in live for n, k in dict(assign["x"]).items() if k > 0)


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
    records = recon["records"] + unreadable_records(sel, r)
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
) -> tuple[EpochRow, dict[str, Any]]:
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
    # the chain beside the reconstructions: window t-1's observation, P3 of t+1, its DD and its P4 ahead
    ahead = st.next_assign[1]["stage_s"] if st.next_assign and st.next_assign[0] == epoch + 1 else 0.0
    chain = times["collect_s"] + times["next_plan_s"] + (nxt or {}).get("stage_s", 0.0) + ahead
    critical = times["boot_s"] + times["assign_s"] + max(recon["stage_s"], chain)
    row: EpochRow = {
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
