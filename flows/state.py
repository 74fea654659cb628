"""What one running session keeps between its epoch flow runs (in the flow's process, never on workers).

Prefect tasks and subflows receive only the run's key (a string) and plain values: Prefect walks task
parameters (dataclasses included) to resolve futures, and a Dask client or a controller is no parameter.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, is_dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from edgerecon.flows.control import Controlling
    from edgerecon.flows.records import EpochRow

RUNS: dict[str, RunState] = {}


class RunCancelled(Exception):
    """The session's flow run was cancelled in Prefect (set Cancelling: the UI, `prefect flow-run cancel`);
    the flow stops before its next epoch, its report says ``"ended": "cancelled"``."""


# Callbacks (event, info) the CLI registers to draw progress bars; called from the flow's threads.
PROGRESS_HOOKS: list[Callable[[str, dict[str, Any]], None]] = []


@dataclass
class RunState:
    key: str
    name: str
    session_path: str
    out_dir: str
    strategy: str
    client: Any
    controller: Controlling
    inventory: Any
    session: Any
    timestamps: list[int]
    tau: float | None
    preset: str | None
    backend: str
    task_timeout_s: float
    next_index: int = 0
    selection: dict[str, Any] | None = None
    plans: dict[int, Any] = field(default_factory=dict)
    previous_cloud: tuple[int, str] | None = None
    epochs: list[EpochRow] = field(default_factory=list)  # report.json's epochs[]
    tasks: list[dict[str, Any]] = field(default_factory=list)
    reference_dir: str | None = None  # golden references (None: the session's own, or none)
    # (epoch, score future or None, observation without quality, the epoch's row, its task records):
    # the window scored on a worker while the next one reconstructs, observed by the next epoch.
    pending: tuple[int, Any, dict[str, Any], EpochRow, list[dict[str, Any]]] | None = None
    on_epoch: Callable[[], None] | None = None  # called after each observed epoch (the partial report)
    unpublished: list[tuple[EpochRow, list[dict[str, Any]]]] = field(default_factory=list)
    # The controller's calls, and the rows and records the engine completes while the view reads them for
    # the partial report (``flows.engine``); re-entrant: an observation inside a completed row's update.
    lock: threading.RLock = field(default_factory=threading.RLock)
    # Timestamp -> record of the tasks an earlier run on this output finished (``tasks.recon.resume``): reused
    # as they are, whatever r this run's controller picks for their window.
    finished: dict[int, dict[str, Any]] = field(default_factory=dict)
    dd_replacement_wait_s: float = 120.0  # how long a lost DD worker may stay lost before the run fails
    dd_local_fallback: bool = False  # run the DD in the flow process when the DD worker stays lost
    # When (time.monotonic) the DD worker was found lost and has not come back: every DD wait counts from
    # there, so the run waits dd_replacement_wait_s once, not once per DD call (scoring, then the DD).
    dd_lost_since: float | None = None
    api_url: str | None = None  # the Prefect API checked before each epoch
    volume_warned: set[str] = field(default_factory=set)  # capture-volume warnings already on the console
    offline: bool = False  # the Prefect API stopped answering: stages run as plain calls from here on
    engine: Any = None  # the thread running the epochs (``flows.engine.EpochEngine``)
    started_epoch: int = 0  # the last epoch whose body began (``flows.epoch.epoch_body``)
    # (epoch, P4's assignment) solved once the DD of that epoch's window selected its tasks, while the
    # previous window reconstructed (``flows.epoch.detect_then_assign``)
    next_assign: tuple[int, dict[str, Any]] | None = None
    quality_signal: str = "reference"  # what the controller observes (``flows.quality_signal``)
    # A session without references: its audits (``flows.quality_signal.SessionAudits``), else None.
    audits: Any = None
    holdout: bool | None = None  # compute the held-out-view score in every task (None: as the preset says)
    # Live capture (``flows.live.LiveFeed``): where the tasks come from and when a window closes; None
    # offline. ``timestamps`` then grows as tasks become ready.
    live: Any = None
    # Why the partial report could not be written (a full disk, ``OutputFolderError``): the run ends there.
    output_error: BaseException | None = None

    def more(self) -> bool:
        """Whether tasks remain for another window: offline, uncovered timestamps; live, also any the
        cameras may still deliver."""
        if self.live is None:
            return self.remaining > 0
        return self.remaining > 0 or len(self.live.timestamps()) > self.next_index or not self.live.finished

    @property
    def remaining(self) -> int:
        return len(self.timestamps) - self.next_index


def progress(event: str, **info: Any) -> None:
    for hook in list(PROGRESS_HOOKS):
        hook(event, info)


def get_run(key: str) -> RunState:
    """The running session registered under ``key``; KeyError naming the registered keys otherwise."""
    try:
        return RUNS[key]
    except KeyError:
        raise KeyError(
            f"no running session {key!r} in {__name__} (pid {os.getpid()}, registry "
            f"{id(RUNS):#x} holds {sorted(RUNS)})"
        ) from None


def plain(obj: Any) -> dict[str, Any]:
    """A dataclass (the controller's plan, assignment, record) or a mapping as a plain dict."""
    return asdict(obj) if is_dataclass(obj) and not isinstance(obj, type) else dict(obj)
