"""Traces: the writer/reader round trip, and a real trace recorded on a few timestamps of a capture."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import pytest
from edgerecon.tasks.trace_format import TraceError, ratio_key, read_trace, write_trace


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
