"""Traces: the writer/reader round trip, and a real trace recorded on a few timestamps of a capture."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import pytest
from edgerecon.tasks.measure.trace_format import TraceError, ratio_key, read_trace, write_trace


def small_trace() -> dict:
    ratios = [1.0, 0.5]
    tasks = []
    for ts in range(3):
        by_ratio = {
            ratio_key(r): {
                "time_s": 2.0 * r,
                "stages": {"sparse_s": r, "dense_s": r},
                "points": int(1000 * r),
                "fscore": r,
                "status": "ok",
                "reason": None,
            }
            for r in ratios
        }
        tasks.append(
            {
                "timestamp": ts,
                "by_ratio": by_ratio,
                "staleness": {"1": [0.9, 0.8][: 2 - ts]},  # reach 2, cut at the last timestamp
            }
        )
    return {
        "format": "edgerecon-trace/1",
        "session": "synthetic",
        "created": "2026-12-13T16:00:00Z",
        "machine": {"cpu": "x", "cores": 2, "gpu": None, "backend": "cpu"},
        "cameras": 4,
        "image_size": [640, 360],
        "scale": 0.5,
        "fps": 60.0,
        "reference": "golden",
        "tau": 0.02,
        "ratios": ratios,
        "timestamps": [0, 1, 2],
        "dd": {"reach": 2, "scores": [[0.1, 0.2], [0.1], []]},
        "tasks": tasks,
    }


@pytest.mark.parametrize("name", ["t.json", "t.json.gz"])
def test_write_read_round_trip(tmp_path: Path, name: str):
    trace = small_trace()
    path = write_trace(tmp_path / name, trace)
    assert read_trace(path) == trace
    if name.endswith(".gz"):
        with gzip.open(path, "rt") as fh:
            assert json.load(fh)["session"] == "synthetic"


def test_reader_rejects_a_trace_with_missing_ratio(tmp_path: Path):
    trace = small_trace()
    del trace["tasks"][1]["by_ratio"]["0.5"]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(trace))
    with pytest.raises(TraceError, match="timestamp 1"):
        read_trace(path)


def test_ratio_key_matches_spec():
    assert [ratio_key(r) for r in (1.0, 0.5, 0.25)] == ["1", "0.5", "0.25"]


def test_trace_of_a_rendered_session_scores_against_exact_geometry_and_resumes(tmp_path: Path):
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.measure.trace import record_trace
    from edgerecon.tasks.render.session import render_session

    session = CaptureSession.open(
        render_session("walk", tmp_path / "walk", cameras=5, timestamps=3, width=320, height=180)
    )
    out = tmp_path / "walk.json.gz"
    record_trace(session, out, [1.0, 0.5], reach=2, work_dir=tmp_path / "work")
    trace = read_trace(out)
    assert trace["reference"] == "rendered" and trace["timestamps"] == [0, 1, 2]
    assert [len(row) for row in trace["dd"]["scores"]] == [2, 1, 0]
    assert [len(t["staleness"]["1"]) for t in trace["tasks"]] == [2, 1, 0]
    for t in trace["tasks"]:
        full, half = t["by_ratio"]["1"], t["by_ratio"]["0.5"]
        assert full["status"] == "ok" and full["points"] > half["points"] > 0
        assert full["fscore"] > half["fscore"] > 0  # against the renderer's geometry, not itself
        assert full["time_s"] > 0 and "total_s" in full["stages"]
    # Resuming reuses every task output and partial entry: same figures, no new reconstruction.
    mtime = out.stat().st_mtime_ns
    record_trace(session, out, [1.0, 0.5], reach=2, work_dir=tmp_path / "work")
    again = read_trace(out)
    assert out.stat().st_mtime_ns != mtime
    assert [t["by_ratio"] for t in again["tasks"]] == [t["by_ratio"] for t in trace["tasks"]]


def test_trace_of_a_real_capture_uses_golden_clouds(tmp_path: Path, pose2sim: Path):
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.measure.trace import record_trace

    session = CaptureSession.open(pose2sim)
    out = tmp_path / "p2s.json"
    record_trace(session, out, [1.0, 0.5], scale=0.2, reach=3, timestamps=[0, 1], work_dir=tmp_path / "work")
    trace = read_trace(out)
    assert trace["reference"] == "golden" and trace["scale"] == 0.2
    first = trace["tasks"][0]
    assert first["by_ratio"]["1"]["fscore"] == 1.0  # its own reference
    assert 0 < first["by_ratio"]["0.5"]["fscore"] < 1.0
    (stale,) = first["staleness"]["1"]  # reach 3, but only timestamp 1 follows
    assert 0 < stale < 1.0
    assert len(trace["dd"]["scores"][0]) == 1 and trace["dd"]["scores"][0][0] >= 0
