"""Whole-session checks run when a session opens. Each failure names file, camera and timestamp."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import SessionError

if TYPE_CHECKING:
    from .session import CaptureSession

logger = logging.getLogger(__name__)


def validate_session(session: CaptureSession, data: dict[str, Any], manifest: Path) -> list[int]:
    """Check the session and return its timestamps."""
    counts = {cid: len(src) for cid, src in session.sources.items()}
    if not counts or min(counts.values()) == 0:
        raise SessionError(f"session holds no frames ({counts})", file=manifest)
    n = min(counts.values())
    if len(set(counts.values())) > 1:
        if data.get("frame_count_policy", "error") != "trim":
            raise SessionError(
                f"cameras have unequal frame counts {counts}; set frame_count_policy = 'trim' to use the "
                f"first {n}",
                file=manifest,
            )
        logger.warning("cameras have unequal frame counts %s; trimming to %d (frame_count_policy=trim)", counts, n)
    ts = data.get("timestamps")
    if ts is None:
        return list(range(n))
    if isinstance(ts, int):
        if ts > n:
            raise SessionError(f"manifest asks for {ts} timestamps but the sources hold {n}", file=manifest)
        return list(range(ts))
    out = [int(t) for t in ts]
    bad = [t for t in out if not 0 <= t < n]
    if bad:
        raise SessionError(f"timestamps {bad} are outside the sources' 0..{n - 1}", file=manifest)
    return out
