"""Calibration importers. Every importer returns `Camera`s in one convention: OpenCV camera frame,
world-to-camera, metres. (Only the inline `edgerecon` format so far; the others land with issue 2.)"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .camera import Camera
from .errors import CalibrationError, SessionError


def cameras_from_manifest(data: dict[str, Any], root: Path, manifest: Path) -> list[Camera]:
    """The session's cameras, in manifest order: inline (K, R, t, ... in each [[cameras]] entry)."""
    entries = data.get("cameras") or []
    if "calibration" in data:
        raise CalibrationError("external calibration files are not supported yet", file=manifest)
    return [Camera.from_dict(e, source_file=str(manifest)) for e in entries]


def detect_layout(folder: Path) -> dict[str, Any]:
    """A manifest (as a dict) for a folder in a known layout that lacks session.toml."""
    raise SessionError("folder holds no session.toml and no known layout", file=folder)
