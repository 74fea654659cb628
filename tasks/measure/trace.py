"""Record a trace of a capture (`edgerecon-trace/1`, docs/trace-format.md): for every timestamp and ratio
the time per stage, the point count and the F-score against the timestamp's reference; the DD scores;
and for every reconstructed cloud its staleness, the F-score against the references of the timestamps
that follow (what a skipped task scores in a window, paper Sections 4.2 and 5.4).

Resumable: reconstructions are reused from `work_dir/tasks/...` (reconstruct_task is idempotent) and
every finished timestamp's entry is kept in `work_dir/trace_entries/<ts:06d>.json`.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from edgerecon.tasks.measure.machine import cpu_model
from edgerecon.tasks.measure.trace_format import ratio_key, write_trace
from edgerecon.tasks.quality import default_tau, fscore_prepared, prepare, reference_cloud, tau_rule

if TYPE_CHECKING:
    from edgerecon.tasks.capture.session import CaptureSession

logger = logging.getLogger(__name__)

DEFAULT_REACH = 50  # the paper's window size (Section 6.2): no window reaches further back


def record_trace(
    session: CaptureSession,
    out: str | Path,
    ratios: Sequence[float],
    *,
    scale: float = 1.0,
    reach: int = DEFAULT_REACH,
    timestamps: Sequence[int] | None = None,
    work_dir: str | Path | None = None,
    tau: float | None = None,
    backend: str = "auto",
    config: Any = None,
    progress: Callable[[str], None] | None = None,
) -> Path:
    """Record the trace of `session` and write it to `out` (`.json` or `.json.gz`); returns `out`.

    `ratios` are relative to `scale`: ratio r is reconstructed at r * scale of the native size, and the
    golden reference of a capture without exact geometry is the cloud at ratio 1 (r = scale) of the same
    timestamp. `reach`: how many following timestamps get DD scores and staleness scores. `timestamps`:
    a subset in order (default all). `work_dir`: where task outputs and partial entries live (default
    beside `out`). `tau`: F-score threshold (default `default_tau(session)`). `backend`, `config`: passed
    to `reconstruct_task` (config a `ReconConfig`, default its "default" preset)."""
    from edgerecon.tasks.recon.reconstruct import reconstruct_task_safe

    out = Path(out)
    ratios = sorted({float(r) for r in ratios}, reverse=True)
    if not ratios or ratios[0] > 1.0 or ratios[-1] <= 0:
        raise ValueError(f"{ratios=} but expected ratios in (0, 1]")
    if not 0 < scale <= 1:
        raise ValueError(f"{scale=} but expected 0 < scale <= 1")
    if reach < 1:
        raise ValueError(f"{reach=} but expected >= 1")
    ts_list = list(session.timestamps if timestamps is None else timestamps)
    work = Path(work_dir) if work_dir is not None else out.parent / f"{session.name}-s{scale:g}.work"
    entries_dir = work / "trace_entries"
    entries_dir.mkdir(parents=True, exist_ok=True)
    tau = float(tau) if tau is not None else default_tau(session)
    rendered = session.reference is not None and session.reference.kind == "rendered"
    say = progress or (lambda msg: logger.info("%s", msg))

    refs: dict[int, Any] = {}  # timestamp -> prepared reference cloud (or None when it failed)
    gold_cloud: dict[int, Path | None] = {}
    backends: set[str] = set()

    def reference_of(ts: int) -> Any:
        if ts not in refs:
            if rendered:
                path: Path | None = reference_cloud(session, ts)
            elif ts in entries and "1" in entries[ts]["clouds"]:  # a recorded entry: its own ratio-1 cloud
                cloud = entries[ts]["clouds"]["1"]
                path = None if cloud is None else Path(cloud)
            else:
                if ts not in gold_cloud:
                    rec = reconstruct_task_safe(session, ts, scale, work, backend=backend, config=config)
                    gold_cloud[ts] = Path(str(rec.cloud)) if rec.status == "ok" else None
                path = gold_cloud[ts]
            refs[ts] = None if path is None else prepare(path, tau)
        return refs[ts]

    ckey = config.key() if config is not None else "default"
    entries: dict[int, dict[str, Any]] = {}
    for n, ts in enumerate(ts_list):
        cached = entries_dir / f"{ts:06d}.json"
        if cached.is_file():
            entry = json.loads(cached.read_text())
            same = entry.get("tau") == tau and entry.get("config") == ckey and entry.get("scale") == scale
            if same and set(entry["by_ratio"]) == {ratio_key(r) for r in ratios}:
                entries[ts] = entry
                backends.update(entry.get("backends", []))
                continue
        entry = {
            "timestamp": ts,
            "tau": tau,
            "config": ckey,
            "scale": scale,
            "by_ratio": {},
            "clouds": {},
            "backends": [],
        }
        ref = reference_of(ts)
        for r in ratios:
            rec = reconstruct_task_safe(session, ts, r * scale, work, backend=backend, config=config)
            if rec.backend:
                backends.add(str(rec.backend))
            entry["by_ratio"][ratio_key(r)], cloud = _ratio_entry(rec, ref, tau)
            entry["clouds"][ratio_key(r)] = cloud
        entry["backends"] = sorted(backends)
        cached.write_text(json.dumps(entry))
        entries[ts] = entry
        fs = {k: round(v["fscore"], 3) for k, v in entry["by_ratio"].items()}
        say(f"timestamp {ts} ({n + 1}/{len(ts_list)}): F {fs}")

    staleness = _staleness(ts_list, entries, reference_of, tau, reach, entries_dir, say)
    dd_scores = _dd_scores(session, ts_list, reach, entries_dir, say)
    first = session.cameras[0]
    trace = {
        "format": "edgerecon-trace/1",
        "session": session.name,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
        "machine": _machine(sorted(backends)),
        "cameras": len(session.cameras),
        "image_size": [int(first.width), int(first.height)],
        "scale": float(scale),
        "fps": float(session.fps),
        "reference": "rendered" if rendered else "golden",
        "tau": tau,
        "tau_rule": tau_rule(session),
        "ratios": ratios,
        "timestamps": ts_list,
        "dd": {"reach": int(reach), "scores": dd_scores},
        "tasks": [
            {"timestamp": ts, "by_ratio": entries[ts]["by_ratio"], "staleness": {"1": staleness[ts]}}
            for ts in ts_list
        ],
    }
    return write_trace(out, trace)


def _ratio_entry(rec: Any, ref: Any, tau: float) -> tuple[dict[str, Any], str | None]:
    """One `by_ratio` entry of the spec from a TaskRecord, scored against a prepared reference."""
    stages = {str(k): float(v) for k, v in (rec.stages or {}).items()}
    time_s = stages.get("total_s", sum(stages.values()))  # total_s, when recorded, spans every stage
    if rec.status != "ok":
        e = {
            "time_s": time_s,
            "stages": stages,
            "points": 0,
            "fscore": 0.0,
            "status": "failed",
            "reason": str(rec.reason),
        }
        return e, None
    fs = 0.0
    reason = None
    if ref is None:
        reason = "reference failed"
    else:
        fs = fscore_prepared(prepare(rec.cloud, tau), ref, tau).fscore
    e = {
        "time_s": time_s,
        "stages": stages,
        "points": int(rec.points),
        "fscore": fs,
        "status": "ok",
        "reason": reason,
    }
    return e, str(rec.cloud)


def _staleness(
    ts_list: list[int],
    entries: dict[int, dict[str, Any]],
    reference_of: Callable[[int], Any],
    tau: float,
    reach: int,
    entries_dir: Path,
    say: Callable[[str], None],
) -> dict[int, list[float]]:
    """staleness[ts][k]: F-score of ts's ratio-1 cloud against the reference of timestamp k+1 after it."""
    out: dict[int, list[float]] = {}
    for i, ts in enumerate(ts_list):
        later = ts_list[i + 1 : i + 1 + reach]
        cached = entries_dir / f"{ts:06d}.staleness.json"
        if cached.is_file():
            data = json.loads(cached.read_text())
            if data["later"] == later and data["tau"] == tau:
                out[ts] = data["scores"]
                continue
        cloud = entries[ts]["clouds"].get("1")
        if cloud is None:  # the r = 1 reconstruction failed: a window resting on it scores 0
            scores = [0.0] * len(later)
        else:
            mine = prepare(cloud, tau)
            scores = []
            for j in later:
                ref = reference_of(j)
                scores.append(0.0 if ref is None else fscore_prepared(mine, ref, tau).fscore)
        cached.write_text(json.dumps({"later": later, "tau": tau, "scores": scores}))
        out[ts] = scores
        if scores:
            say(f"staleness of {ts}: F {scores[0]:.3f} at +1, {scores[-1]:.3f} at +{len(scores)}")
    return out


def _dd_scores(
    session: CaptureSession, ts_list: list[int], reach: int, entries_dir: Path, say: Callable[[str], None]
) -> list[list[float]]:
    """scores[i][k]: DD score of timestamp ts_list[i + 1 + k] against frame ts_list[i]."""
    from edgerecon.tasks.difference import DifferenceDetector

    dd = DifferenceDetector(session)
    rows: list[list[float]] = []
    for i, ts in enumerate(ts_list):
        later = ts_list[i + 1 : i + 1 + reach]
        cached = entries_dir / f"{ts:06d}.dd.json"
        if cached.is_file():
            data = json.loads(cached.read_text())
            if data["later"] == later:
                rows.append(data["scores"])
                continue
        row = [float(dd.score(ts, j)) for j in later]
        cached.write_text(json.dumps({"later": later, "scores": row}))
        rows.append(row)
    say(f"DD scores for {len(rows)} timestamps (reach {reach})")
    return rows


def _machine(backends: list[str]) -> dict[str, Any]:
    cpu = cpu_model()
    backend = backends[0] if len(backends) == 1 else ",".join(backends) or None
    gpu = None if backend in (None, "cpu") else backend
    return {"cpu": cpu, "cores": os.cpu_count(), "gpu": gpu, "backend": backend}
