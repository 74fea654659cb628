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
from dataclasses import dataclass, field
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
    to `reconstruct_task` (config a `ReconConfig`, default its "default" preset; `edgerecon trace` passes the
    flow's preset by default)."""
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
    rec = _Recorder(
        session,
        work,
        ratios,
        scale,
        float(tau) if tau is not None else default_tau(session),
        backend,
        config,
        progress or (lambda msg: logger.info("%s", msg)),
    )
    for n, ts in enumerate(ts_list):
        rec.entry(ts, n, len(ts_list))
    staleness = _staleness(ts_list, rec.entries, rec.reference_of, rec.tau, reach, rec.entries_dir, rec.say)
    dd_scores = _dd_scores(session, ts_list, reach, rec.entries_dir, rec.say)
    return write_trace(out, rec.document(ts_list, reach, dd_scores, staleness))


@dataclass
class _Recorder:
    """A trace being recorded: the reconstructions per (timestamp, ratio), cached as one JSON entry per
    timestamp under `work/trace_entries` (reused when tau, configuration, scale and ratios match), and the
    reference each is scored against (the rendered geometry, or the ratio-1 cloud of the same timestamp)."""

    session: CaptureSession
    work: Path
    ratios: list[float]
    scale: float
    tau: float
    backend: str
    config: Any
    say: Callable[[str], None]
    entries: dict[int, dict[str, Any]] = field(default_factory=dict)
    refs: dict[int, Any] = field(default_factory=dict)  # timestamp -> prepared reference (None: failed)
    gold_cloud: dict[int, Path | None] = field(default_factory=dict)
    backends: set[str] = field(default_factory=set)

    def __post_init__(self) -> None:
        self.entries_dir.mkdir(parents=True, exist_ok=True)

    @property
    def entries_dir(self) -> Path:
        return self.work / "trace_entries"

    @property
    def rendered(self) -> bool:
        ref = self.session.reference
        return ref is not None and ref.kind == "rendered"

    @property
    def config_key(self) -> str:
        return self.config.key() if self.config is not None else "default"

    def reconstruct(self, ts: int, r: float) -> Any:
        from edgerecon.tasks.recon.reconstruct import reconstruct_task_safe

        return reconstruct_task_safe(self.session, ts, r, self.work, backend=self.backend, config=self.config)

    def reference_of(self, ts: int) -> Any:
        """The prepared reference cloud of timestamp ts (None when it could not be made)."""
        if ts not in self.refs:
            entry = self.entries.get(ts)
            if self.rendered:
                path: Path | None = reference_cloud(self.session, ts)
            elif entry is not None and "1" in entry["clouds"]:  # a recorded entry: its own ratio-1 cloud
                cloud = entry["clouds"]["1"]
                path = None if cloud is None else Path(cloud)
            else:
                if ts not in self.gold_cloud:
                    rec = self.reconstruct(ts, self.scale)
                    self.gold_cloud[ts] = Path(str(rec.cloud)) if rec.status == "ok" else None
                path = self.gold_cloud[ts]
            self.refs[ts] = None if path is None else prepare(path, self.tau)
        return self.refs[ts]

    def entry(self, ts: int, n: int, total: int) -> dict[str, Any]:
        """Timestamp ts's entry: the cached one when it matches, else every ratio reconstructed and scored."""
        cached = self.entries_dir / f"{ts:06d}.json"
        if cached.is_file():
            entry = json.loads(cached.read_text())
            same = (
                entry.get("tau") == self.tau
                and entry.get("config") == self.config_key
                and entry.get("scale") == self.scale
            )
            if same and set(entry["by_ratio"]) == {ratio_key(r) for r in self.ratios}:
                self.entries[ts] = entry
                self.backends.update(entry.get("backends", []))
                return entry
        entry = {"timestamp": ts, "tau": self.tau, "config": self.config_key, "scale": self.scale}
        entry.update(by_ratio={}, clouds={}, backends=[])
        ref = self.reference_of(ts)
        for r in self.ratios:
            rec = self.reconstruct(ts, r * self.scale)
            if rec.backend:
                self.backends.add(str(rec.backend))
            entry["by_ratio"][ratio_key(r)], cloud = _ratio_entry(rec, ref, self.tau)
            entry["clouds"][ratio_key(r)] = cloud
        entry["backends"] = sorted(self.backends)
        cached.write_text(json.dumps(entry))
        self.entries[ts] = entry
        fs = {k: round(v["fscore"], 3) for k, v in entry["by_ratio"].items()}
        self.say(f"timestamp {ts} ({n + 1}/{total}): F {fs}")
        return entry

    def document(self, ts_list: list[int], reach: int, dd_scores: Any, staleness: dict[int, Any]) -> dict:
        """The trace (docs/trace-format.md) of the recorded entries."""
        first = self.session.cameras[0]
        return {
            "format": "edgerecon-trace/1",
            "session": self.session.name,
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
            "machine": _machine(sorted(self.backends)),
            "cameras": len(self.session.cameras),
            "image_size": [int(first.width), int(first.height)],
            "scale": float(self.scale),
            "fps": float(self.session.fps),
            "reference": "rendered" if self.rendered else "golden",
            "tau": self.tau,
            "tau_rule": tau_rule(self.session),
            "ratios": self.ratios,
            "timestamps": ts_list,
            "dd": {"reach": int(reach), "scores": dd_scores},
            "tasks": [
                {"timestamp": ts, "by_ratio": self.entries[ts]["by_ratio"], "staleness": {"1": staleness[ts]}}
                for ts in ts_list
            ],
        }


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
