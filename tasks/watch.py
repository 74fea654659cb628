"""Waiting for a folder to change: ``watchfiles`` (inotify on Linux, through its ``RustNotify``, the
watcher behind ``watchfiles.watch``) with a plain timed wait as its fallback, for the loops that used
to poll a folder by hand (the live folder, a running session's OUT).

``FolderWatch(root, stop).wait(timeout_s)`` returns as soon as something under ``root`` changed (after a
short debounce), when ``timeout_s`` passed, or when ``stop`` is set; the caller then looks at the folder
as before, so a missed or coalesced event costs at most one ``timeout_s``. Where the folder does not exist
yet (watched from when it does) or the watch cannot be set up (inotify limits, a file system without
events), it waits the timeout.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

DEBOUNCE_MS = 100  # coalesce a burst of writes (a task's folder renamed into place) into one wake-up
STEP_MS = 20


class FolderWatch:
    """Change events under ``root``; ``ignore(path)`` drops those of a path (the watcher's own output);
    ``stop`` ends any wait at once. ``watching`` says whether file events are in use."""

    def __init__(
        self, root: str | Path, stop: threading.Event, *, ignore: Callable[[str], bool] | None = None
    ) -> None:
        self.root = Path(root)
        self.stop = stop
        self.ignore = ignore
        self._notify: Any = None
        self._failed = False  # the watch could not be set up: the timed wait from then on

    @property
    def watching(self) -> bool:
        return self._notify is not None

    def _start(self) -> bool:
        """Set the watch up (once ``root`` exists); True when it was set up just now."""
        if self._notify is not None or self._failed or not self.root.is_dir():
            return False
        from watchfiles._rust_notify import RustNotify

        try:
            self._notify = RustNotify([str(self.root)], False, False, 300, True, True)
        except (OSError, RuntimeError) as exc:
            logger.info("watching %s for changes failed (%s); polling it instead", self.root, exc)
            self._failed = True
            return False
        return True

    def wait(self, timeout_s: float) -> bool:
        """Block until something under ``root`` changed, ``timeout_s`` passed or ``stop`` is set.
        Returns whether ``stop`` is set (as ``threading.Event.wait``)."""
        if timeout_s <= 0:
            raise ValueError(f"{timeout_s=} but expected a positive interval")
        if self.stop.is_set():
            return True
        if self._start():  # the folder appeared since the last look: look again before blocking
            return False
        if self._notify is None:
            return self.stop.wait(timeout_s)
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                got = self._notify.watch(DEBOUNCE_MS, STEP_MS, max(1, int(left * 1000)), self.stop)
            except (OSError, RuntimeError) as exc:  # the folder went away, or the watcher broke
                logger.info("watching %s for changes stopped (%s); polling it instead", self.root, exc)
                self.close()
                return self.stop.wait(max(0.0, deadline - time.monotonic()))
            if not isinstance(got, set):  # "timeout", "stop" or "signal"
                break
            if self.ignore is None or any(not self.ignore(path) for _, path in got):
                break
        return self.stop.is_set()

    def close(self) -> None:
        if self._notify is not None:
            self._notify.close()
            self._notify = None
