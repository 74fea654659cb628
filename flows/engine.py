"""The session's epochs, driven by one thread that never waits for Prefect (issue 22, "orchestration off the
critical path").

The chain that keeps the servers busy (paper Fig. 6: P4 and the dispatch of window t, the scoring of window
t-1 and the controller's observation of it, P3 of t+1 and the DD of window t+1, then window t+1 the moment
window t is in) runs here as plain calls and Dask tasks (``flows.epoch.epoch_body``). Prefect is a view of
it: the session flow's own thread creates each epoch's flow run once the engine has started that epoch,
and there writes the epoch's line, its tables, the progress artifact and the partial report
(``flows.epoch.epoch_flow``). A Prefect call that takes 30 ms or a minute (a server gone, its client
retrying) delays the view, never the next window's reconstructions. Measured on the demo, those calls
were 0.4-0.5 s per epoch on the critical path before (benchmarks/orchestration.py).

What the engine still asks of Prefect is whether the session's flow run is being cancelled: a thread
beside it asks once an epoch's reconstructions are on the servers, and the engine reads the answer
before its next epoch (``CancelWatch``), so a cancel stops the session at the next epoch boundary but one
at the latest, and the question never holds a server.

The engine runs in a copy of the session flow run's context: its log lines (the DD's selection, a
re-plan, a failed task) go to the session's flow run in the UI; Prefect sends them from its own
background worker.
"""

from __future__ import annotations

import contextvars
import threading
import time

from edgerecon.flows.epoch import collect_score, epoch_body
from edgerecon.flows.prefect_api import api_reachable, cancel_requested
from edgerecon.flows.records import EpochRow
from edgerecon.flows.stages import plan_stage
from edgerecon.flows.state import RunCancelled, RunState
from prefect.runtime import flow_run


class CancelWatch:
    """Whether the session's flow run is being cancelled in Prefect, asked in a thread of its own
    (``poll``) and read without waiting (``requested``): the answer of the last question that came back."""

    def __init__(self, st: RunState) -> None:
        self._st = st
        self._asking: threading.Thread | None = None
        self.requested = False

    def poll(self) -> None:
        """Ask again, unless a question is still out."""
        if self.requested or (self._asking is not None and self._asking.is_alive()):
            return
        ctx = contextvars.copy_context()
        self._asking = threading.Thread(target=ctx.run, args=(self._ask,), daemon=True, name="cancel-watch")
        self._asking.start()

    def _ask(self) -> None:
        if cancel_requested(self._st):
            self.requested = True

    def settle(self, timeout_s: float) -> None:
        """Wait at most ``timeout_s`` for a question that is out (the engine waits only where the answer
        decides whether an epoch that is ready anyway starts)."""
        if self._asking is not None:
            self._asking.join(timeout_s)


class ApiWatch:
    """Whether the Prefect API still answers, asked every ``every_s`` in a thread of its own for as long
    as the session runs. Two misses in a row and ``api_reachable`` asks once more and, if it fails too,
    puts the session offline, which makes Prefect stop retrying (``stop_asking_prefect``). A call already
    in Prefect's retry loop then ends at its next try. Without the watch, a server killed while the
    view's thread was inside such a call went unnoticed for that call's minute of backoff, and longer
    after the engine's last epoch."""

    def __init__(self, st: RunState, every_s: float = 2.0) -> None:
        self._st, self._every_s = st, every_s
        self._stop = threading.Event()

    def start(self) -> None:
        if not self._st.api_url or self._st.offline:
            return
        ctx = contextvars.copy_context()
        threading.Thread(target=ctx.run, args=(self._run,), daemon=True, name="prefect-api-watch").start()

    def _run(self) -> None:
        from edgerecon.flows.prefect_server import healthy

        misses = 0
        while not self._stop.wait(self._every_s) and not self._st.offline:
            misses = 0 if healthy(str(self._st.api_url), timeout_s=3.0) else misses + 1
            if misses >= 2 and not api_reachable(self._st):
                return

    def stop(self) -> None:
        self._stop.set()


class EpochEngine:
    """The session's epochs in a thread (``start``); the Prefect view waits on it (``wait_started``,
    ``wait_done``, ``join``). Rows are in ``st.epochs`` as the engine appends them; ``ended_at``
    (``time.perf_counter``) is when the last window was observed, the session's end for its total time."""

    def __init__(self, st: RunState, max_epochs: int | None) -> None:
        self.st = st
        self.max_epochs = max_epochs
        self.watch = CancelWatch(st)
        self._cv = threading.Condition()
        self.started = 0  # the last epoch whose body began
        self.rows: dict[int, EpochRow] = {}
        self.finished = False
        self.error: BaseException | None = None
        self.ended_at: float | None = None
        self._stop = False
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ the engine's thread
    def start(self) -> None:
        ctx = contextvars.copy_context()  # the session flow run's: its logger, its flow_run.id
        self._thread = threading.Thread(target=ctx.run, args=(self._run,), daemon=True, name="epoch-engine")
        self._thread.start()

    def _run(self) -> None:
        st = self.st
        try:
            epoch = 1
            plan_stage(st.key, epoch)
            while True:
                if st.output_error is not None:  # the partial report could not be written (disk full)
                    raise st.output_error
                if epoch > 1:
                    self.watch.settle(0.0)
                    if self.watch.requested:
                        raise RunCancelled(
                            f"flow run {flow_run.id} was cancelled in Prefect after epoch {epoch - 1}"
                        )
                if self._stop:
                    return
                with self._cv:
                    self.started = epoch
                    self._cv.notify_all()
                t_e = time.perf_counter()
                row = epoch_body(st, epoch, on_submitted=self.watch.poll)
                with st.lock:
                    # what the engine's own bookkeeping cost between the stages on the critical path
                    row["epoch_wall_s"] = time.perf_counter() - t_e
                    row["orchestration_s"] = max(0.0, row["epoch_wall_s"] - row["critical_path_s"])
                with self._cv:
                    self.rows[epoch] = row
                    self._cv.notify_all()
                if st.selection is None or (self.max_epochs is not None and epoch >= self.max_epochs):
                    break
                epoch += 1
            collect_score(st.key)  # the last window
            self.finished = True
        except BaseException as exc:  # handed to the view, which raises it in the session's flow run
            self.error = exc
        finally:
            self.ended_at = time.perf_counter()
            with self._cv:
                self._cv.notify_all()

    # ------------------------------------------------------------------ the view's side
    def wait_started(self, epoch: int) -> bool:
        """Until the engine began ``epoch`` (True) or ended without it (False; ``join`` says how)."""
        with self._cv:
            self._cv.wait_for(lambda: self.started >= epoch or self.ended_at is not None)
            return self.started >= epoch

    def wait_done(self, epoch: int) -> EpochRow:
        """Epoch ``epoch``'s row once the engine finished it; the engine's error if it failed first."""
        with self._cv:
            self._cv.wait_for(lambda: epoch in self.rows or self.ended_at is not None)
            if epoch in self.rows:
                return self.rows[epoch]
        self.join()
        raise RuntimeError(f"the session ended before epoch {epoch} finished")

    def join(self) -> None:
        """Until the engine ended; raises its error."""
        with self._cv:
            self._cv.wait_for(lambda: self.ended_at is not None)
        if self.error is not None:
            raise self.error

    def stop(self, timeout_s: float = 2.0) -> None:
        """Start no further epoch (the view failed or was interrupted), and wait at most ``timeout_s``
        for the engine to end: an epoch on the servers ends when its tasks do, or with the client."""
        self._stop = True
        if self._thread is not None:
            self._thread.join(timeout_s)
