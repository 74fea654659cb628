"""What a session asks of the Prefect API and how it does without it: the run's logger, whether the API
still answers (once it does not, the session goes on untracked, ``RunState.offline``), and whether the
session's flow run is being cancelled."""

from __future__ import annotations

import logging
from typing import Any

from edgerecon.flows.state import RunState
from prefect import get_run_logger


def run_logger() -> Any:
    """The run's Prefect logger, or this module's logger outside a run (an epoch run without the API)."""
    from prefect.exceptions import MissingContextError

    try:
        return get_run_logger()
    except MissingContextError:
        return logging.getLogger(__name__)


def api_lost(st: RunState, exc: BaseException) -> bool:
    """Whether ``exc`` came with the Prefect API gone (then ``st.offline`` from here on)."""
    if st.offline:
        return True
    if not st.api_url or api_reachable(st):
        return False
    run_logger().warning(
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
    run_logger().warning(
        "the Prefect API at %s does not answer: the session goes on without Prefect tracking "
        "(epochs and tasks are not recorded in the UI from here on; report.json is still "
        "written after each epoch)",
        st.api_url,
    )
    stop_asking_prefect()
    return False


def stop_asking_prefect() -> None:
    """What ``PREFECT_CLIENT_MAX_RETRIES=0`` and ``PREFECT_LOGGING_TO_API_ENABLED=false`` would have said at
    the start, said to this process's Prefect now that its API is gone: each call Prefect still makes
    (the session flow run's final state, a log line) fails at once instead of being retried for about a
    minute (2^n s for n = 1..5, ``prefect/client/base.py``), and log lines stay on the console instead of
    each failed batch printing "Error logging to API". Prefect reads both settings from the current
    settings context at every request and every log record; there is no other way to change them for
    the calls its engine makes after the flow's function returned."""
    from prefect.context import SettingsContext

    ctx = SettingsContext.get()
    if ctx is not None:
        ctx.settings.client.max_retries = 0
        ctx.settings.logging.to_api.enabled = False
    quiet_transport_tracebacks()


def quiet_transport_tracebacks() -> None:
    """Prefect's engine says when it could not record a run's state, with the 40-line traceback of the
    refused connection: from the session's start on, the line is kept and that traceback dropped (a call
    already failing when the API is found gone logs before the session knows)."""
    for name in ("prefect.flow_runs", "prefect.task_runs"):
        log = logging.getLogger(name)
        if not any(isinstance(f, _NoTracebackOfTheGoneAPI) for f in log.filters):
            log.addFilter(_NoTracebackOfTheGoneAPI())


class _NoTracebackOfTheGoneAPI(logging.Filter):
    """Keep a record, without its traceback where its exception (or one it came from) is the HTTP
    transport's: a refused or broken connection to the API that the session already knows is gone."""

    def filter(self, record: logging.LogRecord) -> bool:
        import httpx

        exc = record.exc_info[1] if record.exc_info else None
        seen = 0
        while exc is not None and seen < 8:
            if isinstance(exc, httpx.TransportError):
                record.exc_info, record.exc_text = None, None
                break
            exc, seen = exc.__cause__ or exc.__context__, seen + 1
        return True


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
