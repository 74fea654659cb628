"""Benchmarks: each module writes benchmarks/results/<name>.json. Run `./run bench [NAME ...]`."""
