"""What an output folder already holds: the finished tasks a rerun reuses, and the debris of a killed one.

A finished task (an ``ok`` record of the same configuration key and backend, at any ratio) is the truth:
a rerun uses it instead of reconstructing the timestamp again at the ratio its controller would pick
now. Plain functions on paths, no Prefect, no Dask.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path
from typing import Any

from edgerecon.tasks.recon.record import read_record

logger = logging.getLogger(__name__)

# Folders that a writer builds beside their final name and renames into place (``reconstruct_task``:
# ``.r<r>.tmp-*`` and ``.r<r>.old-<pid>-*``): what a killed writer leaves behind.
TEMP_PATTERNS = (".r*.tmp-*", ".r*.old-*")


def finished_tasks(out_dir: str | Path, config_key: str, backend: str) -> dict[int, dict[str, Any]]:
    """Timestamp -> record dict of every task under ``out_dir/tasks`` that finished ``ok`` with
    ``config_key`` on ``backend`` ("cpu"/"cuda"; "auto": either, as a run with "auto" takes what each
    server resolves it to). Where a timestamp finished at several
    ratios, the largest ratio wins (the best cloud; the controller observes its quality either way).
    Unreadable or failed records are left out (a failed task is tried again)."""
    root = Path(out_dir) / "tasks"
    out: dict[int, dict[str, Any]] = {}
    if not root.is_dir():
        return out
    for rec_dir in sorted(root.glob("[0-9]*/r*")):
        if not rec_dir.is_dir() or rec_dir.name.startswith("."):
            continue
        rec = read_record(rec_dir)
        if rec is None or rec.status != "ok" or (backend != "auto" and rec.backend != backend):
            continue
        if rec.details.get("config_key") != config_key or not rec.cloud or not Path(rec.cloud).is_file():
            continue
        ts = int(rec.timestamp)
        if ts not in out or float(rec.r) > float(out[ts]["r"]):
            out[ts] = rec.to_dict()
    return out


def stale_temp_dirs(out_dir: str | Path) -> list[Path]:
    """The half-built task folders under ``out_dir/tasks`` (their writer was killed, or is still
    writing: call this only while holding the output folder's lock)."""
    root = Path(out_dir) / "tasks"
    if not root.is_dir():
        return []
    found: set[Path] = set()
    for pattern in TEMP_PATTERNS:
        found.update(p for p in root.glob(f"[0-9]*/{pattern}") if p.is_dir())
    return sorted(found)


def clean_stale_temp_dirs(out_dir: str | Path) -> list[Path]:
    """Remove ``stale_temp_dirs(out_dir)``; returns what was removed. Safe only under the output lock:
    the names carry no writer pid, so a folder cannot tell whether its writer is alive. One writer the
    lock does not cover: a reconstruction of the killed run still running on an outside worker (its
    client is gone, its result forgotten); its folder removed, it fails on its own and publishes nothing."""
    removed = []
    for p in stale_temp_dirs(out_dir):
        shutil.rmtree(p, ignore_errors=True)
        if not p.exists():
            removed.append(p)
    return removed
