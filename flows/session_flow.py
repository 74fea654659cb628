"""The ``session`` flow: one capture session, epoch after epoch, each epoch its own flow run.

Parameters are validated by Prefect (pydantic) from the signature. Outputs go to ``out``: one PLY per
reconstructed task (``tasks/<ts>/r<r>/cloud.ply``), ``report.json`` and ``convergence.png``. Running
again with the same ``out`` resumes: finished reconstructions are reused, and the report counts them.
"""

import contextlib
import secrets
import time
import tomllib
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from edgerecon.cluster import dispatch, work
from edgerecon.cluster.inventory import Inventory, load_inventory
from edgerecon.cluster.security import check_flow_parameters
from edgerecon.cluster.warmup import warm_workers
from edgerecon.flows import lock as output_lock
from edgerecon.flows import state as run_state
from edgerecon.flows.artifacts import (
    convergence_plot,
    fmt_profile,
    session_progress_start,
    session_progress_update,
    session_summary,
)
from edgerecon.flows.control import make_controller, measured_points
from edgerecon.flows.engine import ApiWatch, EpochEngine
from edgerecon.flows.epoch import publish_observed, run_epoch
from edgerecon.flows.prefect_api import quiet_transport_tracebacks
from edgerecon.flows.quality_signal import (
    AUDIT_SHARE,
    QualitySignal,
    SessionAudits,
    holdout_wanted,
    observed_target,
    resolve_signal,
    staleness,
    task_scorer,
)
from edgerecon.flows.report import (
    add_audit,
    add_live,
    build_report,
    fmt_latency,
    hindsight_oracle,
    live_summary,
    log_audit,
    write_report,
)
from edgerecon.flows.state import RunCancelled, RunState, progress
from edgerecon.models.controller import Controller
from edgerecon.models.curves import ServerModel
from edgerecon.models.defaults import DEFAULT_A, DEFAULT_V
from edgerecon.models.strategies import PIPELINED, SessionStrategy
from edgerecon.tasks.atomic import write_json_atomic
from edgerecon.tasks.errors import OutputFolderError
from prefect import flow, get_run_logger
from prefect.client.schemas.objects import State
from prefect.exceptions import TerminationSignal
from prefect.runtime import flow_run
from prefect.states import Cancelled, Failed
from pydantic import Field

Strategy = SessionStrategy  # the names live in models/strategies.py
# How a run is cancelled: its flow run set Cancelling (seen before each epoch), Ctrl-C, and SIGTERM (the
# serving process's cancel, Prefect's TerminationSignal). Each writes the report of a cancelled run.
CANCELS = (RunCancelled, KeyboardInterrupt, TerminationSignal)
FLOW_NAME = "session"


def session_name(manifest: str | Path) -> str:
    """The ``name`` of a session manifest (or folder) without opening its frames."""
    p = Path(manifest)
    p = p / "session.toml" if p.is_dir() else p
    try:
        return str(tomllib.loads(p.read_text()).get("name") or p.parent.name)
    except (OSError, tomllib.TOMLDecodeError):
        return p.parent.name or "session"


def _run_name() -> str:
    params = flow_run.parameters
    return f"{session_name(params['session'])}/{params.get('strategy', 'arbitrary')}"


@contextlib.contextmanager
def cluster_client(inv: Inventory, scheduler: str | None, prefect_api_url: str | None) -> Iterator[Any]:
    """A distributed ``Client``: to ``scheduler`` if given, to the inventory's scheduler if it names one,
    else to an embedded local cluster started from the inventory (closed afterwards)."""
    from distributed import Client
    from edgerecon.cluster.local import local_cluster

    address = scheduler or (None if inv.is_local else inv.scheduler_address)
    if address:
        with Client(address, security=inv.security(), timeout="30s") as client:
            yield client
        return
    with local_cluster(inv, prefect_api_url=prefect_api_url) as cluster, Client(cluster) as client:
        yield client


def _api_url() -> str | None:
    from prefect.settings import PREFECT_API_URL

    return PREFECT_API_URL.value() or None


@dataclass(frozen=True)
class SessionParams:
    """The session flow's parameters as one value (the flow's signature lists them flat: that is what
    Prefect validates and the UI and deployments show, with the defaults); the flow's steps take this."""

    session: str
    out: str
    A: float
    V: float
    strategy: Strategy
    window_max: int
    inventory: str | None
    scheduler: str | None
    preset: str | None
    backend: str
    task_timeout_s: float
    max_epochs: int | None
    oracle_trace: str | None
    dd_tasks_per_s: float | None
    profile_quality: bool
    profile_servers: bool
    references: str | None
    dd_replacement_wait_s: float
    dd_local_fallback: bool
    quality_signal: QualitySignal
    follow: bool
    backlog_limit: int
    audit_share: float
    audit_seed: int | None
    audits: int | None
    holdout: bool


@dataclass(frozen=True)
class SessionInputs:
    """What a run works on, found once it holds the output: the session (live: the view over the tasks
    out so far), the live feed, the tasks earlier runs finished, the references and the quality signal."""

    sess: Any
    live: Any
    feed: Any
    finished: dict[int, dict[str, Any]]
    ref_dir: Path | None
    signal: str
    tau: float | None
    timestamps: list[int]


@flow(name=FLOW_NAME, flow_run_name=_run_name, persist_result=False)
def session_flow(
    session: str,
    out: str,
    A: Annotated[float, Field(gt=0, le=1)] = DEFAULT_A,
    V: Annotated[float, Field(ge=0)] = DEFAULT_V,
    strategy: Strategy = "arbitrary",
    window_max: Annotated[int, Field(ge=1)] = 50,
    inventory: str | None = None,
    scheduler: str | None = None,
    preset: str | None = "fast",
    backend: str = "auto",
    task_timeout_s: Annotated[float, Field(gt=0)] = 600.0,
    max_epochs: Annotated[int | None, Field(ge=1)] = None,
    oracle_trace: str | None = None,
    dd_tasks_per_s: Annotated[float | None, Field(gt=0)] = None,
    profile_quality: bool = True,
    profile_servers: bool = True,
    references: str | None = None,
    dd_replacement_wait_s: Annotated[float, Field(ge=0)] = 120.0,
    dd_local_fallback: bool = False,
    quality_signal: QualitySignal = "auto",
    follow: bool = False,
    backlog_limit: Annotated[int, Field(ge=1)] = 50,
    audit_share: Annotated[float, Field(ge=0, le=1)] = AUDIT_SHARE,
    audit_seed: int | None = None,
    audits: Annotated[int | None, Field(ge=0)] = None,
    holdout: bool = False,
) -> dict[str, Any] | State:
    """Reconstruct the capture session ``session`` (manifest or folder) into ``out`` with ``strategy``
    at quality requirement A and balance V, on the inventory's cluster (or ``scheduler``); returns the
    report's totals. ``references``: a folder of golden clouds (``edgerecon gold``); by default the
    session's own references or the gold folder found beside ``out``. ``profile_servers``: measure the
    servers' O_k(r) and P_k(x) on the real workers (Sec. 4.3; cached per box, inventory and config).
    ``dd_replacement_wait_s``: how long the run waits for a replacement when the DD worker is lost, before
    it fails (``dispatch.DDWorkerLost``) or, with ``dd_local_fallback``, runs the DD in this process.
    ``quality_signal``: what the controller observes (``flows.quality_signal``): F-scores against the
    references, audits at r = 1 or the held-out-view proxy ("auto": the references when there are any,
    else audits). ``audit_share``: the audits' budget, a share of the session's time (issue 21,
    docs/audit.md), or ``audits`` a session when given; ``audit_seed`` their random start (None: drawn,
    recorded). ``holdout``: compute the
    held-out-view score (a diagnostic) even when the session has references.

    One run at a time per ``out`` (``flows.lock``: a second is refused naming the holder); a dead
    holder's run is marked CRASHED in Prefect and its half-built task folders removed. Every task an
    earlier run finished there is reused at its own r (``tasks.recon.resume.finished_tasks``). A cancel
    (the flow run set Cancelling, seen before each epoch; Ctrl-C; the serving process's SIGTERM) is an
    ordinary end: the report says ``"ended": "cancelled"``, the lock is released, the run ends Cancelled.

    ``follow`` (live capture, issue 12, docs/live.md): ``session`` is a live folder whose frames are still
    arriving (``tasks.capture.live.LiveSession``); a timestamp becomes a task when it is ready, windows close
    when
    the controller's X has arrived (X^{t+1} = min(alpha^t b, B + alpha^t lambda)), and when the tasks
    waiting would exceed ``backlog_limit`` the controller trades quality for time within A's budget. The
    session ends at the END marker or the idle timeout (``live.end_reason`` in the report); every task
    records ``last_arrival_s`` and ``published_s``, the report the end-to-end latency and the model's age."""
    p = SessionParams(**locals())  # the first statement: locals() holds exactly the parameters
    return run_session(p, get_run_logger())


def open_session(session: str | Path, follow: bool) -> tuple[Any, Any, Any, str]:
    """The session a run reads, opened as the flow opens it: (the manifest of a live session of videos or
    streams, the live session, the capture session, the name), the first three None where they do not
    apply. Raises the SessionError that says what is missing or wrong (`run` calls it before it starts a
    server)."""
    from edgerecon.flows.live import manifest_name, spool_manifest
    from edgerecon.tasks.capture.live import LiveSession
    from edgerecon.tasks.capture.session import CaptureSession

    spooled = spool_manifest(session) if follow else None  # cameras that are videos or streams
    if not follow:
        sess = CaptureSession.open(session)
        return None, None, sess, sess.name
    if spooled is None:
        live = LiveSession.open(session)
        return None, live, None, live.name
    # opened once the run holds the output (`open_inputs`); spool_manifest has read its manifest
    return spooled, None, None, manifest_name(spooled)


def run_session(p: SessionParams, log: Any) -> dict[str, Any] | State:
    """The session flow's body: open the session, hold the output, run it on the cluster, report. Returns
    the totals, or a Cancelled state when the run was cancelled in Prefect or interrupted (its report
    written, ``write_cancelled``)."""
    spooled, live, sess, name = open_session(p.session, p.follow)
    inv = load_inventory(p.inventory)
    # A caller of the Prefect API chooses these: tls:// or loopback schedulers only, `out` inside the
    # operator's EDGERECON_OUT_ROOT when set (cluster.security).
    out_dir = output_lock.check_writable(
        check_flow_parameters(scheduler=p.scheduler, out=p.out, tls=inv.tls is not None)
    )
    try:
        with output_lock.open_output(out_dir, name, log) as out_lock, contextlib.ExitStack() as stack:
            inputs = open_inputs(p, out_dir, spooled, live, sess, stack, log)
            st, report = run_on_cluster(p, inv, out_dir, inputs, out_lock, log)
            return finish_session(p, st, report, inputs.feed, out_dir, log)
    except (RunCancelled, KeyboardInterrupt) as exc:  # the lock is released; SIGTERM is Prefect's to end
        how = "interrupted (Ctrl-C)" if isinstance(exc, KeyboardInterrupt) else str(exc)
        return Cancelled(message=f"{how}; report.json in {out_dir} keeps what finished, a rerun resumes it")
    except (output_lock.OutputLocked, OutputFolderError) as exc:  # an answer, not a crash: no traceback
        log.error("%s", exc)
        return Failed(message=str(exc), data=exc)


def open_inputs(
    p: SessionParams, out_dir: Path, spooled: Any, live: Any, sess: Any, stack: contextlib.ExitStack, log: Any
) -> SessionInputs:
    """The run's inputs once it holds ``out_dir``: a spooled live session decoded into OUT/spool, the
    tasks earlier runs finished, the live feed (its first tasks), the references and the quality signal.
    The spool and the feed stop with ``stack``."""
    from edgerecon.flows.live import start_spool
    from edgerecon.tasks.quality import default_tau

    if spooled is not None:  # decoded into OUT/spool once this run holds the output
        spool, live = start_spool(spooled, out_dir)
        stack.callback(spool.stop)
    finished = resume_lookup(out_dir, p.preset, p.backend)
    if finished:
        log.info(
            "resuming in %s: %d tasks finished by earlier runs are reused at their own r",
            out_dir,
            len(finished),
        )
    feed = None
    if live is not None:
        feed, sess = start_live(live, out_dir, p.backlog_limit, resumed=bool(finished), log=log)
        stack.callback(feed.stop)
    ref_dir = resolve_references(sess, out_dir, p.references, preset=p.preset, backend=p.backend)
    has_ref = ref_dir is not None or (sess.reference is not None)
    signal = resolve_signal(p.quality_signal, has_ref)
    if signal == "proxy" and not has_ref:
        log.warning(
            "session %s has no reference clouds: the controller observes the held-out-view "
            "score (leave one camera out) and reads A as a share of the first task's score at "
            "r = 1 (run `edgerecon gold` to give it references)",
            sess.name,
        )
    elif signal == "audit":
        log.info(
            "session %s has no reference clouds: a sample of its tasks is audited at r = 1 within "
            "%.0f %% of the session's time, and A is met on those audits (docs/audit.md)",
            sess.name,
            100 * p.audit_share,
        )
    elif signal == "none":
        log.warning(
            "quality_signal='none': the run reports no observed quality and the controller "
            "plans on its expected quality"
        )
    # Live: the tasks out so far (the initial view's; `st.timestamps` grows as tasks become ready).
    timestamps = list(sess.timestamps) if feed is None else sorted(sess.readable)
    return SessionInputs(
        sess=sess,
        live=live,
        feed=feed,
        finished=finished,
        ref_dir=ref_dir,
        signal=signal,
        tau=default_tau(sess) if signal in ("reference", "audit") else None,
        timestamps=timestamps,
    )


def run_on_cluster(
    p: SessionParams, inv: Inventory, out_dir: Path, inputs: SessionInputs, out_lock: Any, log: Any
) -> tuple[RunState, dict[str, Any]]:
    """Connect to the cluster, profile, build the controller and run every epoch; returns the run's
    state and its complete report (not written yet)."""
    t_cluster = time.perf_counter()
    with cluster_client(inv, p.scheduler, _api_url()) as client:
        dispatch.wait_for_workers(client, [*inv.server_names, "dd"], timeout_s=120)
        # Imports on every worker now (and on any that joins later), not inside the first task's time.
        warm_workers(client)
        cluster_s = time.perf_counter() - t_cluster
        names = dispatch.worker_names(client)
        t_wall0 = time.time()
        st, extra = start_run(p, client, inv, out_dir, inputs, out_lock, log)
        # total_time_s counts from the first epoch's start; the profiling before it is `profiling_s`,
        # reported apart (Table 3's "+ 1 x delta")
        t0 = time.perf_counter()

        def report(complete: bool, cluster_answers: bool = True) -> dict[str, Any]:
            deaths = dispatch.worker_deaths(client, t_wall0, names) if cluster_answers else None
            eng = st.engine
            end = eng.ended_at if eng is not None and eng.ended_at is not None else time.perf_counter()
            with st.lock:  # the engine completes rows meanwhile (flows.engine)
                rep = build_report(
                    st,
                    A=p.A,
                    A_observed=extra["A_observed"],
                    V=p.V,
                    total_time_s=end - t0,
                    cluster_start_s=cluster_s,
                    complete=complete,
                    deaths=deaths,
                )
                # how long the Prefect view (flow runs, tables, this report) trailed the last window
                rep["totals"]["prefect_lag_s"] = max(0.0, time.perf_counter() - end)
                return {**rep, **extra}

        def write_partial() -> None:
            rep = report(complete=False)
            with st.lock:
                add_audit(rep, st, p.A)
                if inputs.feed is not None:
                    add_live(rep, inputs.feed, st)
                try:
                    write_report(out_dir, rep)
                except OutputFolderError as exc:  # the engine ends the session before its next epoch
                    st.output_error = exc

        st.on_epoch = write_partial
        # Through the module: a served run may rebuild this function by value, globals included.
        run_state.RUNS[st.key] = st
        log.debug("registered %s in %s %#x", st.key, run_state.__name__, id(run_state.RUNS))
        quiet_transport_tracebacks()
        watch = ApiWatch(st)  # the API's death seen within seconds, whatever call is waiting on it
        watch.start()
        try:
            run_epochs(p, st, len(inputs.timestamps), log)
            return st, report(complete=True)
        except CANCELS as exc:  # an ordinary end: what finished is kept, a rerun resumes it
            write_cancelled(out_dir, exc, report, st, inputs.feed, log)
            raise
        finally:
            watch.stop()
            run_state.RUNS.pop(st.key, None)


def write_cancelled(
    out_dir: Path,
    exc: BaseException,
    report: Callable[..., dict[str, Any]],
    st: RunState,
    feed: Any,
    log: Any,
) -> None:
    """``report.json`` of a cancelled run (``"complete": false, "ended": "cancelled"``, every task that
    finished, ``cancelled_by`` saying how), from ``report(complete, cluster_answers)``: without the worker
    deaths when the scheduler no longer answers."""
    by = cancelled_by(exc)
    try:
        rep = report(False)
    except Exception as err:  # the scheduler went with the interrupt: the run's own records suffice
        log.debug("report of the cancelled run without the worker deaths: %s: %s", type(err).__name__, err)
        rep = report(False, cluster_answers=False)
    if feed is not None:
        with contextlib.suppress(Exception):
            add_live(rep, feed, st)
    rep.update(ended="cancelled", cancelled_by=by)
    write_report(out_dir, rep)
    log.warning(
        "session %s cancelled (%s) after %d epochs: report.json keeps its %d finished tasks; a rerun on "
        "the same output resumes them",
        st.name,
        by,
        len(st.epochs),
        sum(1 for t in st.tasks if t["status"] == "ok"),
    )


def cancelled_by(exc: BaseException) -> str:
    """How a run was cancelled: ``prefect`` (its flow run set Cancelling), ``interrupt`` (Ctrl-C, SIGINT)
    or ``signal`` (SIGTERM: the serving process cancelling it, or the system stopping it)."""
    if isinstance(exc, RunCancelled):
        return "prefect"
    return "interrupt" if isinstance(exc, KeyboardInterrupt) else "signal"


def start_run(
    p: SessionParams,
    client: Any,
    inv: Inventory,
    out_dir: Path,
    inputs: SessionInputs,
    out_lock: Any,
    log: Any,
) -> tuple[RunState, dict[str, Any]]:
    """Profile the box and the scene, build the controller and the run's state; returns the state and the
    report's fields that the profiling and the resumption add."""
    sess, feed = inputs.sess, inputs.feed
    t0 = time.perf_counter()
    session_path = str(sess.manifest_path or p.session) if feed is None else initial_view(feed)
    inv, b, f, profiles = profile_run(p, client, inv, session_path, inputs, out_dir, log)
    profiling_s = time.perf_counter() - t0
    total = len(inputs.timestamps) if feed is None else live_total(inputs.live, p.strategy)
    ctl, a_obs, scale, reach = build_controller(p, inv, b, f, profiles, inputs.signal, total, log)
    st = RunState(
        key=str(flow_run.id or uuid.uuid4()),
        name=sess.name,
        session_path=session_path,
        out_dir=str(out_dir),
        strategy=p.strategy,
        client=client,
        controller=ctl,
        inventory=inv,
        session=sess,
        timestamps=inputs.timestamps,
        tau=inputs.tau,
        preset=p.preset,
        backend=p.backend,
        task_timeout_s=p.task_timeout_s,
        reference_dir=None if inputs.ref_dir is None else str(inputs.ref_dir),
        finished=inputs.finished,
        dd_replacement_wait_s=p.dd_replacement_wait_s,
        dd_local_fallback=p.dd_local_fallback,
        api_url=_api_url(),
        quality_signal=inputs.signal,
        live=feed,
        holdout=holdout_wanted(
            p.holdout, inputs.signal, inputs.ref_dir is not None or sess.reference is not None
        ),
    )
    if inputs.signal == "audit":
        seed = p.audit_seed if p.audit_seed is not None else secrets.randbelow(2**31)
        st.audits = SessionAudits(p.audit_share, seed, total or len(inputs.timestamps), p.audits)
        st.audits.measured_task_s = (profiles["quality_profile"] or {}).get("r1_time_s")
    if feed is not None:
        st.timestamps = feed.timestamps()
    extra: dict[str, Any] = {
        "dd_tasks_per_s": b,
        "A_observed": a_obs,
        "proxy_scale": scale,
        **profiles,
        "profiling_s": profiling_s,
        "quality_reachable": reach is None,
        "quality_reach_note": reach,
        "references": None if inputs.ref_dir is None else str(inputs.ref_dir),
        "resumed_from": {
            "finished_tasks": len(inputs.finished),
            "lock_taken_over": out_lock.stale,
            "crashed_runs_marked": out_lock.extra.get("marked"),
            "stale_temp_removed": out_lock.extra.get("removed", 0),
        },
    }
    return st, extra


def build_controller(
    p: SessionParams,
    inv: Inventory,
    b: float,
    f: Any,
    profiles: dict[str, Any],
    signal: str,
    total: int | None,
    log: Any,
) -> tuple[Any, float, float | None, str | None]:
    """The run's controller from the profiles (b, F(r), the initial S(d) and A(d) of Sec. 5.2), with A on
    the scale of the quality it observes (`quality_signal.observed_target`); returns it, that A, the
    scale (None on references) and why A is out of reach (None when it is not)."""
    a_obs, scale = observed_target(p.A, signal, profiles["quality_profile"])
    if scale is not None:
        log.info(
            "A = %s of the first task's held-out score at r = 1 (%.3f): %.3f on that score", p.A, scale, a_obs
        )
    elif signal == "proxy":
        log.warning("no quality profile on the held-out score: A = %s is read on its absolute scale", p.A)
    ctl = make_controller(
        inv,
        A=a_obs,
        V=p.V,
        strategy=p.strategy,
        window_max=p.window_max,
        total_tasks=total,
        dd_tasks_per_s=b,
        f=f,
        quality_points=measured_points(profiles["quality_profile"]),
    )
    sp = (profiles["quality_profile"] or {}).get("selection_profile") or {}
    # The pipelined strategies' Controller; a FixedSchedule (baseline, traditional) runs no DD to weigh.
    if sp.get("d") and isinstance(ctl, Controller):
        fit = ctl.profile(0, sp["d"], sp["share"], sp["quality_factor"])  # Sec. 5.2's initial weights
        log.info(
            "initial S(d), A(d) from the scene's first %d tasks: %s",
            sp["window"][1] - sp["window"][0] + 1,
            fit,
        )
    reach = reachability(ctl, a_obs)
    if reach is not None:
        log.warning("%s", reach)
    return ctl, a_obs, scale, reach


def profile_run(
    p: SessionParams,
    client: Any,
    inv: Inventory,
    session_path: str,
    inputs: SessionInputs,
    out_dir: Path,
    log: Any,
) -> tuple[Inventory, float, Any, dict[str, Any]]:
    """The profiling before the first epoch: the servers' O_k(r), P_k(x) (the inventory with them), the DD
    speed b and the scene's F(r) weights (None: the prior); returns those and the two profiles' records
    (``server_profile``, ``quality_profile``) for the report."""
    server_profile = None
    if p.profile_servers and p.strategy != "traditional":
        inv, server_profile = measured_servers(
            client, inv, session_path, out_dir, preset=p.preset, backend=p.backend
        )
    b = p.dd_tasks_per_s or measure_dd_speed(
        client, session_path, inputs.timestamps, replacement_wait_s=p.dd_replacement_wait_s
    )
    f, quality_profile = None, None
    if p.profile_quality and inputs.signal != "none" and p.strategy != "traditional":
        f, quality_profile = profile_quality_curve(
            client,
            inv,
            session_path,
            inputs.sess,
            out_dir,
            inputs.tau,
            inputs.ref_dir,
            signal=inputs.signal,
            preset=p.preset,
            backend=p.backend,
            timeout_s=p.task_timeout_s,
        )
        log.info(
            "F(r) profile on task %s: %s",
            quality_profile["timestamp"],
            fmt_profile(quality_profile["ratios"], quality_profile["fscores"]),
        )
    return inv, b, f, {"quality_profile": quality_profile, "server_profile": server_profile}


def run_epochs(p: SessionParams, st: RunState, n: int, log: Any) -> None:
    """Epoch after epoch until the session is covered or ``p.max_epochs``, run by ``flows.engine``'s thread;
    here, each as its own flow run once the engine began it (a view of it, ``flows.epoch.epoch_flow``),
    then the tables of the last windows. ``n``: the tasks known at the start (live: so far)."""
    name = st.name
    log.info(
        "session %s: %d tasks%s, strategy %s, A=%s V=%s, servers %s, output %s",
        name,
        n,
        " so far (live: following the folder)" if st.live else "",
        p.strategy,
        p.A,
        p.V,
        st.inventory.server_names,
        st.out_dir,
    )
    progress("session", name=name, tasks=n)
    progress_id = None if st.offline else session_progress_start(name, max(1, n))
    st.engine = engine = EpochEngine(st, p.max_epochs)
    engine.start()
    try:
        epoch = 1
        while engine.wait_started(epoch):
            run_epoch(name, epoch, st.key)
            if not st.offline:  # Prefect may have gone away mid-session (prefect_tracking_lost)
                session_progress_update(progress_id, name, st.next_index, max(1, len(st.timestamps)), epoch)
            epoch += 1
        engine.join()
    except BaseException:
        engine.stop()
        raise
    publish_observed(st.key)  # the last window's tables


def finish_session(
    p: SessionParams, st: RunState, report: dict[str, Any], feed: Any, out_dir: Path, log: Any
) -> dict[str, Any]:
    """Complete the report (live figures, the hindsight oracle), write it with its plot, publish the
    summary to Prefect; returns the totals."""
    if feed is not None:
        feed.stop()
        add_live(report, feed, st)
        lv = report["live"]
        log.info(
            "live session %s ended (%s): %d tasks out, latency p50/p95/max %s s, max backlog %d",
            st.name,
            lv["end_reason"],
            lv["tasks_out"],
            fmt_latency(lv["latency"]),
            lv["max_backlog_tasks"],
        )
    if p.oracle_trace:
        report["oracle"] = hindsight_oracle(p.oracle_trace, st.inventory, A=p.A, V=p.V)
    add_audit(report, st, p.A)
    write_report(out_dir, report)
    plot = convergence_plot(report, out_dir / "convergence.png")
    if not st.offline:
        try:  # the summary artifact is a view of report.json: losing it must not lose the session
            session_summary(report, plot)
            if feed is not None:
                live_summary(report)
        except Exception as exc:
            log.warning(
                "the session summary was not published to Prefect (%s: %s); report.json has it",
                type(exc).__name__,
                exc,
            )
    t = report["totals"]
    q = t["long_term_quality"]
    log.info(
        "session %s done in %.1f s: %d epochs, %d reconstructed (%d reused), quality %s vs A=%s",
        st.name,
        t["total_time_s"],
        t["epochs"],
        t["reconstructed"],
        t["reused"],
        "n/a" if q is None else f"{q:.3f}",
        report.get("A_observed", p.A),
    )
    if report.get("audit"):
        log_audit(report["audit"], p.A, log)
    return t


def start_live(live: Any, out_dir: Path, backlog_limit: int, *, resumed: bool, log: Any) -> tuple[Any, Any]:
    """Follow the live folder (``flows.live.LiveFeed``) and wait for its first tasks (up to 4, what the DD
    speed is measured on); returns the feed and the session view over them (references, tau, profiles).
    A rerun on an output with an arrivals log or finished tasks resumes (nothing lost: docs/live.md)."""
    from edgerecon.flows.live import ARRIVALS_LOG, LiveFeed
    from edgerecon.tasks.capture.live import open_view
    from edgerecon.tasks.errors import SessionError

    resumed = resumed or (out_dir / ARRIVALS_LOG).is_file()
    feed = LiveFeed(live, out_dir, backlog_limit=backlog_limit, resumed=resumed).start()
    n = min(4, live.config.expected_timestamps or 4)
    log.info(
        "following the live folder %s%s: waiting for its first %d tasks",
        live.root,
        " (resuming: arrivals from the earlier run's log)" if resumed else "",
        n,
    )
    ready = feed.wait_ready(n)
    if not ready:
        feed.stop()
        raise SessionError(
            f"the live session ended ({live.end_reason}) before any task was ready", file=live.manifest
        )
    return feed, open_view(initial_view(feed))


def initial_view(feed: Any) -> str:
    """The view of the tasks out when the session starts (the workers' session for the profiling)."""
    from edgerecon.tasks.capture.live import view_spec

    first = feed.tasks[: max(1, min(4, len(feed.tasks)))]
    cams = [c for c in feed.live.camera_ids if all(c in t.cameras_present for t in first)] or list(
        first[0].cameras_present
    )
    return view_spec(feed.live.root, cams, first[-1].timestamp)


def live_total(live: Any, strategy: str) -> int | None:
    """The session's length when the live folder announces it (``expected_timestamps``): the horizon
    floor of the controller needs it; None otherwise (a fixed schedule needs a number: a large one)."""
    n = live.config.expected_timestamps
    return n if n else (None if strategy in PIPELINED else 10**6)


def resume_lookup(out_dir: Path, preset: str | None, backend: str) -> dict[int, dict[str, Any]]:
    """The tasks earlier runs finished in ``out_dir`` with this run's configuration and backend."""
    from edgerecon.tasks.recon.reconstruct import preset_config
    from edgerecon.tasks.recon.resume import finished_tasks

    return finished_tasks(out_dir, preset_config(preset).key(), backend)


def resolve_references(
    sess: Any, out_dir: Path, references: str | None, *, preset: str | None, backend: str
) -> Path | None:
    """The golden-reference folder of this run (``references``, else the session's own, else the gold
    folder `edgerecon gold` wrote beside ``out``: ``tasks.quality.find_reference``), or None when the
    session's rendered exact geometry is the reference or there is none. A gold folder made with another
    reconstruction configuration or for another session is refused (``ReferenceMismatch``, naming both
    configurations and the command that rebuilds it)."""
    from edgerecon.tasks.quality import check_reference, find_reference
    from edgerecon.tasks.recon.reconstruct import preset_config

    if sess.reference is not None and sess.reference.kind == "rendered" and references is None:
        return None
    found = find_reference(sess, out_dir, explicit=references)
    if found is None:
        return None
    info = check_reference(found, preset_config(preset).key(), sess)
    return None if info.kind == "rendered" else Path(found)


def measured_servers(
    client: Any, inv: Inventory, session_path: str, out_dir: Path, *, preset: str | None, backend: str
) -> tuple[Inventory, dict[str, Any] | None]:
    """The inventory with each server's O_k(r) and P_k(x) measured on its real worker (Sec. 4.3), from
    the per-box cache when this box, inventory, configuration and task size were profiled before.

    A server whose worker joins later (or a lost server's replacement) gets no work until it is profiled
    the same way (``cluster.joiners``); its model then replaces the inventory's guess in the controller
    of the session on ``client`` (``use_server_profile``) and the record lists it under ``late``."""
    from edgerecon.cluster import joiners
    from edgerecon.cluster.server_profiles import ensure_server_profiles

    def profile(only: Sequence[str] | None) -> tuple[Inventory, dict[str, Any]]:
        return ensure_server_profiles(
            client, inv, session_path, str(out_dir), preset=preset, backend=backend, only=only
        )

    measured, record = profile(None)
    joiners.watch(client, record, profile, lambda spec: use_server_profile(client, spec.model))
    return measured, record


def use_server_profile(client: Any, model: ServerModel) -> bool:
    """Give ``model`` (a server profiled after the session started) to the controller of every running
    session on ``client``, in place of its server's model; False when no session runs on it yet."""
    runs = [st for st in list(run_state.RUNS.values()) if st.client is client]
    for st in runs:
        with st.lock:
            servers = getattr(st.controller, "servers", None)
            if isinstance(servers, dict) and model.name in servers:  # Controller: name -> model
                servers[model.name] = model
            elif isinstance(servers, list):  # FixedSchedule: the models in inventory order
                servers[:] = [model if s.name == model.name else s for s in servers]
    return bool(runs)


def reachability(ctl: Any, A: float) -> str | None:
    """None when the controller's models can reach A, else the sentence that says why not."""
    reach = getattr(ctl, "reachable", True)
    if reach:
        return None
    msgs = getattr(ctl, "warnings", None) or []
    return "; ".join(map(str, msgs)) or f"A = {A} is out of reach for the profiled F(r)"


QUALITY_PROFILE_RATIOS = (1.0, 0.7, 0.5, 0.35, 0.2)


def profile_once(
    client: Any,
    inv: Inventory,
    session: str | Path,
    out: Path,
    *,
    references: str | None = None,
    preset: str | None = None,
    backend: str = "auto",
) -> dict[str, Any]:
    """What every session on this box and scene reuses, measured once before them (the paper reports it
    apart from the runs, Table 3's "+ 1 x delta"): the servers' O_k(r), P_k(x) on their real workers
    (Sec. 4.3) and the scene's F(r) (Sec. 4.2), both cached. Outputs go to ``out`` (not a run's folder,
    so no run reuses its reconstructions). Returns {"servers": record, "quality": record, "seconds"}."""
    from edgerecon.cluster.server_profiles import ensure_server_profiles
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.quality import default_tau
    from edgerecon.tasks.recon.reconstruct import DEFAULT_PRESET

    t0 = time.perf_counter()
    preset = preset or DEFAULT_PRESET
    sess = CaptureSession.open(session)
    path = str(sess.manifest_path or session)
    inv, servers = ensure_server_profiles(client, inv, path, str(out), preset=preset, backend=backend)
    ref_dir = resolve_references(sess, out, references, preset=preset, backend=backend)
    quality = None
    if ref_dir is not None or sess.reference is not None:
        _, quality = profile_quality_curve(
            client,
            inv,
            path,
            sess,
            out,
            default_tau(sess),
            ref_dir,
            preset=preset,
            backend=backend,
            timeout_s=600.0,
        )
    backgrounds = warm_backgrounds(client, inv, path, sess, out, preset=preset, backend=backend)
    return {
        "servers": servers,
        "quality": quality,
        "backgrounds": backgrounds,
        "seconds": time.perf_counter() - t0,
    }


def warm_backgrounds(
    client: Any, inv: Inventory, session_path: str, sess: Any, out: Path, *, preset: str | None, backend: str
) -> list[float]:
    """With one background folder shared by the runs ($EDGERECON_BACKGROUND_DIR), build the static
    background of every ladder step once now (the first task reconstructed at each step, on the servers
    in turn), so that no run pays it inside its time. Returns the steps built (none when not shared)."""
    import os

    from edgerecon.tasks.recon.background import BACKGROUND_LADDER, ENV_BACKGROUND_DIR
    from edgerecon.tasks.recon.reconstruct import preset_config

    if not os.environ.get(ENV_BACKGROUND_DIR) or preset_config(preset).foreground != "split":
        return []
    ts = sess.timestamps[0]
    futs, _ = _reconstruct_at_ratios(
        client, inv, session_path, ts, out, backend, preset, 1800, ratios=BACKGROUND_LADDER
    )
    return [r for r, f in zip(BACKGROUND_LADDER, futs, strict=True) if f.status == "finished"]


def quality_profile_key(
    sess: Any,
    preset: str | None,
    backend: str,
    tau: float | None,
    ref_dir: Path | None,
    ratios: tuple[float, ...] = QUALITY_PROFILE_RATIOS,
    signal: str = "reference",
) -> tuple[str, dict[str, Any]]:
    """What an F(r) profile depends on (the scene's content, the reconstruction configuration, the
    references and tau, the ratios): its cache key and the fields it hashes."""
    import hashlib
    import json

    from edgerecon.tasks.capture.session import session_fingerprint
    from edgerecon.tasks.recon.reconstruct import preset_config

    fields = {
        "version": 2,
        "session": session_fingerprint(sess)["digest"],
        "config": preset_config(preset).key(),
        "backend": backend,
        "tau": None if tau is None else round(float(tau), 9),
        "references": "session" if ref_dir is None else str(Path(ref_dir).resolve()),
        "ratios": [float(r) for r in ratios],
        "timestamp": int(sess.timestamps[0]),
    }
    if signal != "reference":  # the held-out-view profile (older cache entries keep their key)
        fields["signal"] = signal
    return hashlib.sha1(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16], fields


def quality_cache_dir() -> Path:
    """``$EDGERECON_CACHE_DIR/quality``, else ``$XDG_CACHE_HOME/edgerecon/quality`` or
    ``~/.cache/edgerecon/quality``: the per-scene F(r) profiles."""
    from edgerecon.cluster.server_profiles import default_cache_dir

    return default_cache_dir().parent / "quality"


def profile_quality_curve(
    client: Any,
    inv: Inventory,
    session_path: str,
    sess: Any,
    out_dir: Path,
    tau: float | None,
    ref_dir: Path | None = None,
    *,
    preset: str | None,
    backend: str,
    timeout_s: float,
    cache_dir: Path | None = None,
    signal: str = "reference",
) -> tuple[tuple[float, float, float] | None, dict[str, Any]]:
    """F(r) of this scene and this pipeline, fitted once per scene as the paper fits it on one task
    (Sec. 4.2, Fig. 8; Remark 1: shaped once per use case): the session's first task reconstructed at a
    few ratios on the servers (round robin, pinned by their resource tags) and scored against its
    reference. The controller's prior F(r) describes openMVS on the authors' Walk, not this scene. The
    result is cached per scene, configuration, references and tau (``quality_profile_key``), so later
    sessions on the same capture reuse it (``cached: true``, ``profiling_s`` 0). With ``signal="proxy"``
    (no references) each ratio is scored by its held-out view instead (``flows.quality_signal``), so the
    controller's F(r) is on the scale of the quality it observes. Returns (the weights (a, b, c), or None
    when too few ratios reconstructed or the fit failed, and a record for the report)."""
    key, fields = quality_profile_key(sess, preset, backend, tau, ref_dir, signal=signal)
    cache = (cache_dir or quality_cache_dir()) / f"{key}.json"
    hit = _cached_quality_curve(cache, fields)
    if hit is not None:
        return hit
    ts = sess.timestamps[0]
    t0 = time.perf_counter()
    futs, done = _reconstruct_at_ratios(client, inv, session_path, ts, out_dir, backend, preset, timeout_s)
    # audit: each ratio against the same task at r = 1, the reference an audit makes (issue 21)
    audit_ref = _audit_reference(futs, done) if signal == "audit" else None
    ratios, scores = _scored_ratios(futs, done, ts, task_scorer(signal, sess, tau, ref_dir, audit_ref))
    record = _quality_record(sess, ts, ratios, scores, signal=signal, fields=fields, t0=t0)
    if audit_ref is not None:  # what one audit costs on this box, measured: the budget's unit
        record["r1_time_s"] = _r1_time(futs)
    f = _fit_quality_curve(ratios, scores, record)
    if f is None:
        return None, record
    cloud1 = _full_ratio_cloud(futs, done, ratios)
    if signal == "audit":  # no references of the next tasks: S(d), A(d) start at the prior, refit online
        record["selection_profile"] = {"note": "not profiled without references: the prior S(d), A(d)"}
    elif cloud1 is not None:
        try:
            record["selection_profile"] = profile_selection(
                client,
                session_path,
                sess,
                cloud1,
                tau,
                ref_dir,
                signal=signal,
                preset=preset,
                out_dir=out_dir,
            )
        except Exception as exc:  # the initial S/A profile is an aid: the priors remain without it
            record["selection_profile"] = {"note": f"failed: {type(exc).__name__}: {exc}"}
    _cache_quality_record(cache, record)
    return f, record


def _cached_quality_curve(
    cache: Path, fields: dict[str, Any]
) -> tuple[tuple[float, float, float] | None, dict[str, Any]] | None:
    """``profile_quality_curve``'s answer from ``cache`` when it holds ``fields``; None when it does not."""
    import json

    try:
        hit = json.loads(cache.read_text())
        if hit.get("key_fields") == fields:
            f = None if hit.get("f") is None else tuple(hit["f"])
            return f, {
                **hit,
                "cached": True,
                "cache_file": str(cache),
                "profiling_s": 0.0,
                "measured_in_s": hit.get("profiling_s"),
            }
    except (OSError, ValueError):
        pass
    return None


def _reconstruct_at_ratios(
    client: Any,
    inv: Inventory,
    session_path: str,
    ts: int,
    out_dir: Path,
    backend: str,
    preset: str | None,
    timeout_s: float,
    ratios: tuple[float, ...] = QUALITY_PROFILE_RATIOS,
) -> tuple[list[Any], set[Any]]:
    """Task ``ts`` submitted at each of ``ratios``, round robin over the servers (pinned by their resource
    tags); (the futures in the order of ``ratios``, those done), waiting for all of them at most
    ``timeout_s`` (distributed's TimeoutError beyond)."""
    from distributed import wait
    from edgerecon.cluster.tags import server_tag

    names = inv.server_names
    futs = [
        client.submit(
            work.reconstruct,
            session_path,
            ts,
            r,
            str(out_dir),
            backend,
            preset,
            resources={server_tag(names[i % len(names)]): 1},
            pure=False,
        )
        for i, r in enumerate(ratios)
    ]
    done, _ = wait(futs, timeout=timeout_s)
    return futs, done


def _scored_ratios(
    futs: list[Any], done: set[Any], ts: int, score_task: Callable[[int, dict[str, Any]], float | None]
) -> tuple[list[float], list[float]]:
    """The ratios that reconstructed and scored, and their scores; the other futures are cancelled."""
    ratios, scores = [], []
    for r, fut in zip(QUALITY_PROFILE_RATIOS, futs, strict=True):
        if (
            fut in done
            and fut.status == "finished"
            and (rec := fut.result())["status"] == "ok"
            and (score := score_task(ts, rec)) is not None
        ):
            ratios.append(r)
            scores.append(float(score))
        else:
            fut.cancel()
    return ratios, scores


def _fit_quality_curve(
    ratios: list[float], scores: list[float], record: dict[str, Any]
) -> tuple[float, float, float] | None:
    """F(r) fitted to the scores, also put in ``record``; None (and a note) when it cannot be fitted."""
    from edgerecon.models.curves import fit_quality_vs_ratio

    if len(ratios) < 3:
        record["note"] = f"only {len(ratios)} ratios reconstructed: the prior F(r) is kept"
        return None
    try:
        f = fit_quality_vs_ratio(ratios, scores)
    except RuntimeError as exc:
        record["note"] = f"F(r) fit failed ({exc}): the prior F(r) is kept"
        return None
    record["f"] = f
    return f


def _quality_record(
    sess: Any,
    ts: int,
    ratios: list[float],
    scores: list[float],
    *,
    signal: str,
    fields: dict[str, Any],
    t0: float,
) -> dict[str, Any]:
    """The record of a measured quality curve, before its fit (profiling time counted from ``t0``)."""
    return {
        "timestamp": ts,
        "ratios": ratios,
        "fscores": scores,
        "f": None,
        "signal": signal,
        "profiling_s": time.perf_counter() - t0,
        "cached": False,
        "key_fields": fields,
        "measured_by": sess.name,
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _r1_time(futs: list[Any]) -> float | None:
    """Seconds the profile's r = 1 reconstruction took (its record's total), None when unknown."""
    rec = futs[QUALITY_PROFILE_RATIOS.index(1.0)].result()
    total = (rec.get("stages") or {}).get("total_s")
    return float(total) if isinstance(total, int | float) else None


def _audit_reference(futs: list[Any], done: set[Any]) -> str | None:
    """The profile task's cloud at r = 1 (QUALITY_PROFILE_RATIOS[0]), None when it did not reconstruct."""
    i = QUALITY_PROFILE_RATIOS.index(1.0)
    if futs[i] not in done or futs[i].status != "finished":
        return None
    rec = futs[i].result()
    return str(rec["cloud"]) if rec["status"] == "ok" else None


def _full_ratio_cloud(futs: list[Any], done: set[Any], ratios: list[float]) -> str | None:
    """The cloud of the largest ratio that scored (None when its future is not done)."""
    return next(
        (
            futs[i].result()["cloud"]
            for i, r in enumerate(QUALITY_PROFILE_RATIOS)
            if r == max(ratios) and futs[i] in done
        ),
        None,
    )


def _cache_quality_record(cache: Path, record: dict[str, Any]) -> None:
    """Write ``record`` to ``cache`` (its ``cache_file``), or note in it why not."""
    try:
        write_json_atomic(cache, record)
        record["cache_file"] = str(cache)
    except OSError as exc:
        record["note"] = f"not cached: {exc}"


SELECTION_PROFILE_THRESHOLDS = 8


def profile_selection(
    client: Any,
    session_path: str,
    sess: Any,
    cloud: str,
    tau: float | None,
    ref_dir: Path | None,
    d_bounds: tuple[float, float] = (0.005, 0.08),
    *,
    signal: str = "reference",
    preset: str | None = None,
    out_dir: Path | None = None,
) -> dict[str, Any]:
    """The initial profiling of S(d) and A(d) (Sec. 5.2: [d_min, d_max] split into partitions before the
    first epoch), from the scene's first tasks: the DD worker selects the profiling window at each
    threshold (S = selected share); A(d) is the mean quality the window keeps when its skipped tasks are
    represented by the last selected one, relative to reconstructing every task. The staleness of a
    cloud `age` tasks old is measured once, as the first task's cloud (at the profile's largest r) scored
    against the references of the tasks after it; a skipped task of that age is assumed to keep it (the
    refits of Sec. 5.2 then correct S and A online). Under ``signal="proxy"`` the staleness is the
    first task's held-out cloud scored in the held-out views of the tasks after it."""
    import numpy as np
    from edgerecon.models.learning import profiling_plan

    ts = list(sess.timestamps)
    n = max(2, min(len(ts), max(10, len(ts) // 4), 50))
    window = ts[:n]
    ds = sorted(d for v in profiling_plan(d_bounds, ["dd"], SELECTION_PROFILE_THRESHOLDS).values() for d in v)
    stale = staleness(
        signal,
        sess,
        cloud,
        window,
        tau=tau,
        ref_dir=ref_dir,
        preset=preset,
        out_dir=Path(out_dir) if out_dir is not None else Path(cloud).parents[3],
    )
    base = stale[0] if stale[0] > 0 else 1.0
    futs = [
        dispatch.submit_dd(client, work.dd_window, session_path, window, float(d), None, None) for d in ds
    ]
    shares, factors = [], []
    for fut in futs:
        sel = set(fut.result(timeout=300)["value"]["selected"])
        last, qs = 0, []
        for i, t in enumerate(window):
            if t in sel:
                last = i
            qs.append(stale[i - last])
        shares.append(len(sel) / len(window))
        factors.append(float(np.mean(qs)) / base)
    return {
        "window": [window[0], window[-1]],
        "d": ds,
        "share": shares,
        "quality_factor": factors,
        "staleness": stale,
    }


def measure_dd_speed(
    client: Any, session_path: str, timestamps: list[int], n: int = 4, replacement_wait_s: float = 120.0
) -> float:
    """The DD worker's speed b in tasks per second (paper Sec. 4.1: X^{t+1} = alpha^t b), measured on the
    session's last ``n`` tasks so that the arbitrary window policy sizes windows for this DD."""
    window = timestamps[-n:]
    fut = dispatch.submit_dd(client, work.dd_window, session_path, window, 1.0, None, None)
    out = dispatch.dd_result(
        client, fut, timeout_s=300, replacement_wait_s=replacement_wait_s, log=get_run_logger()
    )
    return max(1e-3, len(window) / max(out["compute_s"], 1e-6))
