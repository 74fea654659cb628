"""A session a worker reconstructs without seeing the capture's files (issue 25: a server with its own
disk): the head's calibration, scene and timestamps, and frames that arrive as encoded bytes.

`RemoteSession` is a `CaptureSession` whose `frame()` reads from the frames it was handed (PNG bytes at a
given ratio r: lossless, so a task reconstructs from exactly the pixels the head's own session would give
it) and asks `fetch` for any other frame (the static background's timestamps, a held-out view's ratio).
`fetch(timestamp, r, gray)` returns every camera's frame of that timestamp (bytes, or an error string per
camera); what it runs over (the cluster) is the caller's: this module knows only the callable.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from edgerecon.tasks.capture.session import CaptureSession
from edgerecon.tasks.errors import SessionError

# (timestamp, r, gray) -> {camera id: encoded frame bytes | error string}
Frames = dict[tuple[int, float, bool], dict[str, bytes | str]]
Fetch = Callable[[int, float, bool], Mapping[str, bytes | str]]

PNG_LEVEL = 1  # zlib level of the frames' PNG: lossless at any level; 1 is the fastest to write


def frame_key(timestamp: int, r: float, gray: bool = False) -> tuple[int, float, bool]:
    return (int(timestamp), round(float(r), 6), bool(gray))


def encode_frame(img: np.ndarray) -> bytes:
    """One frame (BGR or gray uint8) as PNG bytes (lossless)."""
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, PNG_LEVEL])
    if not ok:
        raise ValueError(f"frame of shape {img.shape} cannot be encoded as PNG")
    return buf.tobytes()


def encode_frames(
    session: CaptureSession, timestamp: int, r: float, gray: bool = False
) -> dict[str, bytes | str]:
    """Every camera's frame of ``timestamp`` at ratio ``r`` as PNG bytes; a frame the session cannot read
    is its error string instead (the worker raises it as the `SessionError` the head would have)."""
    out: dict[str, bytes | str] = {}
    for cid in session.camera_ids:
        try:
            out[cid] = encode_frame(session.frame(cid, timestamp, r, gray=gray))
        except SessionError as exc:
            out[cid] = exc.reason
    return out


def skeleton(session: CaptureSession) -> CaptureSession:
    """``session`` without its frame sources (open files, decoders): what travels to another box."""
    return replace(session, sources={})


@dataclass
class RemoteSession(CaptureSession):
    """A session whose frames are bytes handed in (``frames``) or fetched on a miss (``fetch``).
    ``fetched_bytes``/``fetch_s`` say what the misses cost (the task's record reports them)."""

    frames: Frames = field(default_factory=dict)
    fetch: Fetch | None = None
    fetched_bytes: int = 0
    fetch_s: float = 0.0

    @classmethod
    def of(cls, session: CaptureSession, frames: Frames, fetch: Fetch) -> RemoteSession:
        base = skeleton(session)
        fields = {k: getattr(base, k) for k in CaptureSession.__dataclass_fields__}
        return cls(**fields, frames=frames, fetch=fetch)

    def frame(self, camera_id: str, timestamp: int, r: float = 1.0, *, gray: bool = False) -> np.ndarray:
        self._check_request(camera_id, timestamp, self.camera_ids)
        key = frame_key(timestamp, r, gray)
        if key not in self.frames:
            if self.fetch is None:
                raise SessionError(
                    f"frame at r={r:g} was not sent to this server", camera=camera_id, timestamp=timestamp
                )
            t0 = time.perf_counter()
            got = dict(self.fetch(int(timestamp), float(r), bool(gray)))
            self.fetch_s += time.perf_counter() - t0
            self.fetched_bytes += sum(len(v) for v in got.values() if isinstance(v, bytes))
            self.frames[key] = got
        data = self.frames[key].get(camera_id)
        if not isinstance(data, bytes):
            raise SessionError(str(data or "frame not sent"), camera=camera_id, timestamp=timestamp)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)  # as the head had it
        if img is None:
            raise SessionError("frame bytes do not decode", camera=camera_id, timestamp=timestamp)
        return img

    def stats(self) -> dict[str, Any]:
        return {"fetched_bytes": self.fetched_bytes, "fetch_s": self.fetch_s}
