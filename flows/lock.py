"""One run per output folder: ``OUT/.edgerecon.lock``, held with ``flock`` for the run's lifetime.

The kernel drops an ``flock`` when its process dies (SIGKILL included), so a lock whose file exists but
that no process holds is stale by construction, with no pid guessing. The file's content names the holder
(pid, host, start time, session, Prefect flow-run id): the refusal quotes it, and the next run uses the
flow-run id of a dead holder to mark that run CRASHED in Prefect (``mark_crashed``).
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import logging
import os
import socket
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edgerecon.tasks.errors import EdgereconError, OutputFolderError

logger = logging.getLogger(__name__)

LOCK_FILE = ".edgerecon.lock"
# Locks this process took for a run it is about to start here (``held_for_run``), by resolved folder:
# that run's flow adopts the lock (``open_output``) instead of being refused by its own process.
_HANDED: dict[str, OutputLock] = {}


class OutputLocked(EdgereconError):
    """Another live run holds the output folder."""

    def __init__(self, out_dir: Path, holder: dict[str, Any]) -> None:
        self.out_dir, self.holder = out_dir, holder
        who = (
            ", ".join(
                f"{k} {holder.get(k)}"
                for k in ("pid", "host", "started", "session", "flow_run_id")
                if holder.get(k) is not None
            )
            or "a process that wrote no details"
        )
        super().__init__(
            f"output folder {out_dir} is in use by another run ({who}); wait for it to end, "
            f"stop it, or choose another --out"
        )


def check_writable(out_dir: str | Path) -> Path:
    """Create ``out_dir`` (and its parents) if needed and write and remove a probe file in it: a read-only
    mount, a full disk or a folder of another user is an ``OutputFolderError`` naming why, before anything
    starts. Returns the folder."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".edgerecon-probe-", dir=out)
        try:
            os.write(fd, b"0")
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        why = f"cannot be written ({exc.strerror or exc}); choose another --out"
        raise OutputFolderError(out, why) from exc
    return out


@dataclass
class OutputLock:
    """A held lock (``acquire``); ``stale`` is what a dead holder left in the file, or None."""

    path: Path
    fd: int
    info: dict[str, Any]
    stale: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    borrowed: bool = False  # a flow's view of the lock ``held_for_run`` took: its owner releases it

    def update(self, **info: Any) -> None:
        """Add fields (the flow-run id once known) to the lock file."""
        self.info.update(info)
        _write(self.fd, self.info)

    def release(self) -> None:
        if self.fd < 0 or self.borrowed:
            return
        for key in [k for k, held in _HANDED.items() if held is self]:
            del _HANDED[key]
        try:
            os.ftruncate(self.fd, 0)
            fcntl.flock(self.fd, fcntl.LOCK_UN)
        finally:
            os.close(self.fd)
            self.fd = -1

    def __enter__(self) -> OutputLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _write(fd: int, info: dict[str, Any]) -> None:
    data = json.dumps(info, default=str).encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, data, 0)
    os.fsync(fd)


def _read(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
        return dict(json.loads(text)) if text.strip() else {}
    except (OSError, ValueError, TypeError):
        return {}


def holder(out_dir: str | Path) -> dict[str, Any] | None:
    """The live holder of ``out_dir``'s lock (its recorded details), or None when no process holds it."""
    path = Path(out_dir) / LOCK_FILE
    if not path.is_file():
        return None
    fd = os.open(path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return _read(path) or {"pid": None}
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def acquire(out_dir: str | Path, **info: Any) -> OutputLock:
    """Take ``out_dir``'s lock at once or raise ``OutputLocked`` naming the live holder. A lock file left
    by a dead holder is taken over (logged; its details in ``OutputLock.stale``)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise OutputLocked(out, _read(path)) from None
    except OSError as exc:
        os.close(fd)
        raise EdgereconError(f"cannot lock {path} ({exc}): put --out on a local filesystem") from exc
    previous = _read(path) or None
    mine = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **info,
    }
    _write(fd, mine)
    if previous:
        logger.info(
            "output folder %s: took over the lock of a run that is gone (pid %s on %s, started "
            "%s, flow run %s)",
            out,
            previous.get("pid"),
            previous.get("host"),
            previous.get("started"),
            previous.get("flow_run_id"),
        )
    return OutputLock(path, fd, mine, previous)


def held_for_run(out_dir: str | Path, **info: Any) -> OutputLock:
    """Take ``out_dir``'s lock now (``OutputLocked`` at once while a live run holds it) for a session run
    this process starts: its flow adopts it (``open_output``), so of two runs started at the same instant
    on one folder the second is refused here, before its Prefect server or flow starts. A run handed to
    another process (a served deployment) needs ``release()`` first; use it as a context manager."""
    lock = acquire(out_dir, **info)
    _HANDED[str(Path(out_dir).resolve())] = lock
    return lock


def _adopt(out_dir: str | Path, **info: Any) -> OutputLock | None:
    """The flow's view of the lock ``held_for_run`` holds for ``out_dir`` in this process, or None."""
    held = _HANDED.get(str(Path(out_dir).resolve()))
    if held is None or held.fd < 0:
        return None
    held.update(**info)
    return dataclasses.replace(held, borrowed=True)  # the same info and extra, released by its owner


def mark_crashed(flow_run_id: str, message: str) -> list[str]:
    """Set the flow run ``flow_run_id`` and its RUNNING/PENDING child flow runs (the epochs) CRASHED in
    Prefect, when they are still in a non-final state; returns the ids marked. Best effort: the caller
    logs a failure and goes on."""
    from uuid import UUID

    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterParentFlowRunId
    from prefect.states import Crashed

    marked = []
    with get_client(sync_client=True) as client:
        run = client.read_flow_run(UUID(str(flow_run_id)))
        runs = [
            run,
            *client.read_flow_runs(
                flow_run_filter=FlowRunFilter(parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=[run.id]))
            ),
        ]
        for fr in runs:
            if fr.state is None or fr.state.is_final():
                continue
            client.set_flow_run_state(fr.id, Crashed(message=message), force=True)
            marked.append(str(fr.id))
    return marked


def open_output(out_dir: str | Path, session: str, log: Any = None) -> OutputLock:
    """Take the output folder for this run (``acquire``, with the session and this flow run's id): a live
    holder refuses it (``OutputLocked``); a dead holder's flow run is marked CRASHED in Prefect
    (``mark_crashed``, best effort) and the half-built task folders of any killed run are removed (safe:
    the lock says no other run writes here). What was done lands in ``OutputLock.extra``."""
    from edgerecon.tasks.recon.resume import clean_stale_temp_dirs
    from prefect.runtime import flow_run

    log = log or logger
    run_id = str(flow_run.id) if flow_run.id else None
    lock = _adopt(out_dir, session=session, flow_run_id=run_id) or acquire(
        out_dir, session=session, flow_run_id=run_id
    )
    stale = lock.stale or {}
    if stale:
        log.warning(
            "output folder %s: the run that held it (pid %s on %s, started %s) is gone; taking it over",
            out_dir,
            stale.get("pid"),
            stale.get("host"),
            stale.get("started"),
        )
    old_run = stale.get("flow_run_id")
    if old_run and old_run != run_id:
        try:
            lock.extra["marked"] = mark_crashed(
                old_run,
                f"its process (pid {stale.get('pid')} on "
                f"{stale.get('host')}) is gone: found by flow run "
                f"{run_id} on the same output {out_dir}",
            )
            if lock.extra["marked"]:
                log.warning(
                    "marked the killed flow run %s CRASHED in Prefect (%d runs with its epochs)",
                    old_run,
                    len(lock.extra["marked"]),
                )
        except Exception as exc:  # the UI's bookkeeping: never a reason not to run
            log.warning(
                "could not mark the killed flow run %s CRASHED in Prefect: %s: %s",
                old_run,
                type(exc).__name__,
                exc,
            )
    removed = clean_stale_temp_dirs(out_dir)
    lock.extra["removed"] = len(removed)
    if removed:
        log.warning(
            "removed %d half-built task folders a killed run left in %s (e.g. %s)",
            len(removed),
            out_dir,
            removed[0].name,
        )
    return lock
