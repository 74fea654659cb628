"""Measurement of the machines and the pipeline: a server's O_k(r) and P_k(x) profile (`profile`), what a
machine is (`machine`), and recorded traces of a session's latency and quality for the replay
(`trace`, `trace_format`)."""
