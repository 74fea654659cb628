"""Read and write trace files (`edgerecon-trace/1`, spec in docs/trace-format.md)."""

from __future__ import annotations

import gzip
import json
from pathlib import Path
from typing import Any

from edgerecon.tasks.atomic import atomic_path
from edgerecon.tasks.errors import EdgereconError

FORMAT = "edgerecon-trace/1"
_REQUIRED = ("format", "session", "ratios", "timestamps", "dd", "tasks", "tau", "reference")


class TraceError(EdgereconError):
    """A trace file is missing, malformed or of another format."""


def ratio_key(r: float) -> str:
    """The key a ratio has in `by_ratio` and `staleness` ("%g": 1.0 -> "1", 0.5 -> "0.5")."""
    return f"{float(r):g}"


def write_trace(path: str | Path, trace: dict[str, Any]) -> Path:
    """Validate and write a trace; `.gz` suffix compresses."""
    validate_trace(trace, Path(path))
    path = Path(path)
    text = json.dumps(trace, indent=None, separators=(",", ":"))
    with atomic_path(path) as tmp:
        if path.suffix == ".gz":
            with gzip.open(tmp, "wt", encoding="utf-8") as fh:
                fh.write(text)
        else:
            tmp.write_text(text)
    return path


def read_trace(path: str | Path) -> dict[str, Any]:
    """Read and validate a trace file; returns the plain dict of the spec."""
    path = Path(path)
    try:
        if path.suffix == ".gz":
            with gzip.open(path, "rt", encoding="utf-8") as fh:
                trace = json.load(fh)
        else:
            trace = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise TraceError(f"trace {path} cannot be read: {exc}") from exc
    validate_trace(trace, path)
    return trace


def validate_trace(trace: dict[str, Any], path: Path) -> None:
    missing = [k for k in _REQUIRED if k not in trace]
    if missing:
        raise TraceError(f"trace {path} lacks keys {missing}")
    if trace["format"] != FORMAT:
        raise TraceError(f"trace {path} has format {trace['format']!r}, expected {FORMAT!r}")
    ts = list(trace["timestamps"])
    tasks = trace["tasks"]
    if [t["timestamp"] for t in tasks] != ts:
        raise TraceError(f"trace {path}: tasks do not follow the timestamps in order")
    keys = {ratio_key(r) for r in trace["ratios"]}
    for t in tasks:
        if set(t["by_ratio"]) != keys:
            raise TraceError(
                f"trace {path}: timestamp {t['timestamp']} has ratios {sorted(t['by_ratio'])}, "
                f"expected {sorted(keys)}"
            )
    scores = trace["dd"]["scores"]
    if len(scores) != len(ts):
        raise TraceError(f"trace {path}: dd.scores has {len(scores)} rows for {len(ts)} timestamps")
