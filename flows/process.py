"""Stopping the child processes the flows start (the Prefect server, the rerun viewer)."""

from __future__ import annotations

import subprocess


def terminate(proc: subprocess.Popen, timeout_s: float = 20.0, kill_timeout_s: float | None = 10.0) -> None:
    """Stop the child ``proc`` if it still runs: SIGTERM, then SIGKILL when it has not exited within
    ``timeout_s``, and wait for it at most ``kill_timeout_s`` more (None: as long as it takes)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=kill_timeout_s)
