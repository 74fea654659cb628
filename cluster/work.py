"""Worker-side callables: thin, picklable wrappers over ``tasks/`` that Dask runs on the edge servers
and on the DD worker. No Prefect here (it would import on every worker for nothing).

They live in cluster/ (not flows/) because both the flow and the cluster's own profiler
(``server_profiles``) submit them: the profiler must time the very call the flow makes, and cluster sits
below flows.

Sessions and difference detectors are cached per worker process, so a DD worker keeps the frames of
the last reconstructed task across windows instead of decoding them again.
"""

from __future__ import annotations

import errno
import logging
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.difference import DifferenceDetector

logger = logging.getLogger(__name__)


@lru_cache(maxsize=8)
def _session(path: str) -> CaptureSession:
    from edgerecon.tasks.capture import live as _live  # noqa: F401  (registers the opener of live view specs)
    from edgerecon.tasks.capture.session import CaptureSession

    return CaptureSession.open(path)


def open_session(path: str) -> CaptureSession:
    """The session at ``path``, opened once per worker process (the cache every callable here reads)."""
    return _session(path)


@lru_cache(maxsize=4)
def _detector(path: str) -> DifferenceDetector:
    from edgerecon.tasks.difference import DifferenceDetector

    return DifferenceDetector(_session(path), fast=True)


def dd_window(
    session_path: str, timestamps: list[int], d: float, reference_ts: int | None, max_selected: int | None
) -> dict[str, Any]:
    """Select the tasks of one window at threshold ``d`` (paper Sec. 4.1); returns ``Selection.to_dict()``."""
    sel = _detector(session_path).select(timestamps, d, reference_ts=reference_ts, max_selected=max_selected)
    return sel.to_dict()


def reconstruct(
    session_path: str,
    timestamp: int,
    r: float,
    out_dir: str,
    backend: str = "auto",
    preset: str | None = None,
    holdout: bool | None = None,
) -> dict[str, Any]:
    """Reconstruct task ``timestamp`` at ratio ``r`` under ``out_dir`` (idempotent); a TaskRecord dict.
    An output folder that cannot take its files (full disk, read-only filesystem, quota) is a failed
    record naming it, not an exception: a raised one is logged by the worker as "Compute Failed" with
    its traceback, on the console of `edgerecon run` (issue 23, item 5).
    ``holdout``: compute the held-out-view score or not (None: as the preset says)."""
    from edgerecon.tasks.recon import reconstruct as rec
    from edgerecon.tasks.recon.record import TaskRecord

    config = rec.RECON_PRESETS[preset] if preset else None
    try:
        record = rec.reconstruct_task_safe(
            _session(session_path),
            int(timestamp),
            float(r),
            Path(out_dir),
            backend=backend,
            config=config,
            holdout=holdout,
        )
    except OSError as exc:
        if exc.errno not in OUTPUT_ERRNOS:
            raise
        reason = f"output folder {out_dir} cannot be written ({exc.strerror or exc})"
        record = TaskRecord(
            int(timestamp), float(r), "failed", reason, backend, {}, 0, 0, None, False, details={}
        )
    return record.to_dict()


# The errors of a folder that cannot take the task's files, whatever the task: reported, not raised.
OUTPUT_ERRNOS = frozenset({errno.ENOSPC, errno.EROFS, errno.EDQUOT})


def noop(i: int = 0) -> int:
    """The empty task of the overhead benchmark."""
    return i


def warm() -> str:
    """Import the heavy libraries once per worker process, so the first task's time is its own."""
    import open3d  # noqa: F401
    import pycolmap  # noqa: F401
    from edgerecon.tasks.recon import reconstruct  # noqa: F401

    return "warm"


def score_window(
    session_path: str,
    window: list[int],
    clouds: dict[int, str | None],
    tau: float,
    previous: tuple[int, str] | None,
    reference_dir: str | None = None,
) -> dict[str, Any]:
    """Observed quality of one window (paper Sec. 5.4): every task's F-score against its reference, a
    skipped task scored with the last reconstructed cloud before it. Runs on a worker, so the scoring of
    window t overlaps the reconstructions of window t+1 instead of sitting on the critical path."""
    from edgerecon.tasks.errors import SessionError
    from edgerecon.tasks.quality import reference_cloud, window_quality

    sess = _session(session_path)
    try:
        wq = window_quality(
            window,
            {int(k): v for k, v in clouds.items()},
            lambda ts: reference_cloud(sess, ts, reference_dir),
            tau,
            previous=previous,
        )
    except SessionError as exc:
        return {"quality": None, "scores": {}, "reason": str(exc)}
    return {"quality": wq.mean, "scores": {int(k): v for k, v in wq.scores.items()}}


def score_window_proxy(
    session_path: str,
    window: list[int],
    clouds: dict[int, str | None],
    previous: tuple[int, str] | None,
    out_dir: str,
    preset: str | None = None,
) -> dict[str, Any]:
    """Observed quality of one window without references (issue 9): every task's held-out-view score
    (``tasks.recon.holdout.window_proxy``: a reconstructed task's leave-one-camera-out score, a skipped task
    scored with the last reconstructed task's held-out cloud against its own frame). The same shape as
    ``score_window``'s result, so the controller observes it the same way (Sec. 5.4)."""
    from edgerecon.tasks.errors import EdgereconError
    from edgerecon.tasks.recon.holdout import window_proxy
    from edgerecon.tasks.recon.reconstruct import preset_config

    sess = _session(session_path)
    try:
        wp = window_proxy(
            sess, window, {int(k): v for k, v in clouds.items()}, previous, preset_config(preset), out_dir
        )
    except (EdgereconError, OSError, ValueError) as exc:
        return {"quality": None, "scores": {}, "reason": f"held-out-view score failed: {exc}"}
    return {"quality": wp.mean, "scores": {int(k): v for k, v in wp.scores.items()}, "signal": "proxy"}
