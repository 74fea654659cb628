"""Fuzz benchmark: the property-based tests of tests/tasks/test_bad_input.py (manifest as a dict and as TOML
text, Qualisys, caliscope, Middlebury, COLMAP importers) with >= 1000 examples each. Every example
either opens / reads or raises the project's SessionError (CalibrationError); anything else is a failure.

`EDGERECON_HYPOTHESIS_EXAMPLES` sets the examples per target (default here 1000). Writes
benchmarks/results/fuzz.json: per target the examples run, how many opened and how many were refused,
the failures (must be 0) and the seconds taken."""

from __future__ import annotations

import importlib
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Any

from benchmarks.common import write_report

TESTS = Path(__file__).resolve().parents[1] / "tests"
DEFAULT_EXAMPLES = 1000


def run(examples: int) -> dict[str, Any]:
    os.environ["EDGERECON_HYPOTHESIS_EXAMPLES"] = str(examples)
    paths = [str(TESTS), str(TESTS / "tasks")]  # sessionkit and the tasks room's test module
    sys.path[:0] = paths
    try:
        mod = importlib.import_module("test_bad_input")
    finally:
        for p in paths:
            sys.path.remove(p)
    targets: dict[str, Any] = {}
    for name in sorted(n for n in dir(mod) if n.startswith("test_property_")):
        before = dict(mod.RUNS)
        t0 = time.perf_counter()
        failure = None
        try:
            getattr(mod, name)()  # hypothesis runs `examples` examples; it raises on the first failure
        except Exception as exc:  # a failing property: record it, go on with the others
            failure = "".join(traceback.format_exception_only(exc)).strip()[-4000:]
        seconds = time.perf_counter() - t0
        grown = {k: v - before.get(k, 0) for k, v in mod.RUNS.items() if v != before.get(k, 0)}
        target = next((k.split(":")[0] for k in grown), name)
        targets[name] = {
            "target": target,
            "examples": grown.get(f"{target}:examples", 0),
            "opened": grown.get(f"{target}:ok", 0),
            "refused_with_project_error": grown.get(f"{target}:error", 0),
            "failures": 0 if failure is None else 1,
            "failure": failure,
            "seconds": round(seconds, 1),
        }
        print(
            f"{name}: {targets[name]['examples']} examples, {targets[name]['failures']} failures, "
            f"{seconds:.1f} s",
            flush=True,
        )
    return {
        "examples_per_target": examples,
        "examples_run": sum(t["examples"] for t in targets.values()),
        "failures": sum(t["failures"] for t in targets.values()),
        "targets": targets,
    }


def main() -> None:
    examples = int(os.environ.get("EDGERECON_HYPOTHESIS_EXAMPLES", DEFAULT_EXAMPLES))
    write_report("fuzz", run(examples))


if __name__ == "__main__":
    main()
