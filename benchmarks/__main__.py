"""`python -m benchmarks [NAME ...]` runs the named benchmarks (all when none is named)."""

from __future__ import annotations

import importlib
import sys

ALL = (
    "dd",
    "reconstruction",
    "controller",
    "orchestration",
    "session",
    "fuzz",
    "reliability",
    "live",
    "audit",
    "multihost",
    "field",
)


def main(argv: list[str]) -> int:
    names = argv or list(ALL)
    unknown = [n for n in names if n not in ALL]
    if unknown:
        print(f"unknown benchmarks {unknown}; choose from {list(ALL)}", file=sys.stderr)
        return 2
    for name in names:
        print(f"== benchmark {name}", flush=True)
        importlib.import_module(f"benchmarks.{name}").main()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
