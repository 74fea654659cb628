"""One worker warm-up: a distributed ``WorkerPlugin`` that makes a worker ready before it takes a task.

Its ``setup`` imports the reconstruction's heavy libraries once (``work.warm``: open3d, pycolmap, the
tasks modules) and opens the given sessions in the worker's session cache, so a first task's time is its
own; it also logs the worker's address and name (``dispatch.WORKER_EVENT``), which name a worker's death
later. Registered on the client (``warm_workers``), it runs on every worker up now, before
``register_plugin`` returns (the barrier: no sleep, no task that hopes to land on each worker), and on
every worker that joins later (a replacement of a lost server).
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from distributed import WorkerPlugin

from . import work
from .dispatch import WORKER_EVENT
from .local import EMBEDDED_ENV

if TYPE_CHECKING:
    from distributed import Client, Worker

logger = logging.getLogger(__name__)

PLUGIN_NAME = "edgerecon-warm-up"


class WarmUp(WorkerPlugin):
    """Warm a worker on ``setup``: imports, then the sessions of ``session_paths`` opened."""

    name = PLUGIN_NAME

    def __init__(self, session_paths: Sequence[str] = ()) -> None:
        self.session_paths = tuple(str(p) for p in session_paths)

    def setup(self, worker: Worker) -> None:
        # Its name for the event log, where a death report finds it after the scheduler forgot it.
        worker.log_event(WORKER_EVENT, {"address": worker.address, "name": str(worker.name)})
        quiet_teardown(worker)
        if os.environ.get(EMBEDDED_ENV) and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C ends the run, which closes this worker
        work.warm()
        for path in self.session_paths:
            work.open_session(path)
        logger.debug("worker %s warm (%d sessions open)", worker.address, len(self.session_paths))


# What a worker logs, with a traceback, when the scheduler drops its heartbeat while the cluster closes
# (the demo's and the tests' last lines after their final table otherwise).
TEARDOWN_NOISE = ("Failed to communicate with scheduler during heartbeat",)


class TeardownFilter(logging.Filter):
    """Drops ``TEARDOWN_NOISE`` from ``distributed.worker`` while ``closing()`` (the worker is closing or
    closed); the same line from a running or paused worker still logs."""

    def __init__(self, closing: Callable[[], bool]) -> None:
        super().__init__()
        self.closing = closing

    def filter(self, record: logging.LogRecord) -> bool:
        return not (str(record.msg).startswith(TEARDOWN_NOISE) and self.closing())


def quiet_teardown(worker: Worker) -> None:
    """Install ``TeardownFilter`` for ``worker`` on ``distributed.worker`` (once per worker process)."""
    from distributed.core import Status

    log = logging.getLogger("distributed.worker")
    if not any(isinstance(f, TeardownFilter) for f in log.filters):
        ending = (Status.closing, Status.closing_gracefully, Status.closed)
        log.addFilter(TeardownFilter(lambda: worker.status in ending))


def warm_workers(client: Client, session_paths: Sequence[str] = ()) -> None:
    """Register ``WarmUp`` on ``client``'s cluster; returns once every current worker has run its setup.
    Registering again (other sessions) replaces the plugin and warms every worker again."""
    client.register_plugin(WarmUp(session_paths), name=PLUGIN_NAME)
