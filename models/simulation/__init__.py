"""edgerecon.models.simulation: sessions in simulated time, pure (plain data in, results out).

workloads (the testbed profile with drift, a recorded trace), replay (a strategy over a workload, Fig. 6),
oracle (the hindsight bound), instances (random P3 for the GEKKO-versus-exact study), replay_types
(`ReplayResult` and the `Workload` interface, the base both replay and oracle import), audit_replay
(audits of delivered quality on a replayed trace: the coverage check of models/audit.py).
"""

from .audit_replay import AuditCoverage, AuditReplay, audit_coverage, audit_replay
from .instances import Agreement, agreement, random_p3, random_servers
from .oracle import oracle
from .replay import STRATEGIES, replay
from .replay_types import ReplayResult, Workload
from .workloads import DDState, TestbedWorkload, TraceWorkload

__all__ = [
    "STRATEGIES",
    "Agreement",
    "AuditCoverage",
    "AuditReplay",
    "DDState",
    "ReplayResult",
    "TestbedWorkload",
    "TraceWorkload",
    "Workload",
    "agreement",
    "audit_coverage",
    "audit_replay",
    "oracle",
    "random_p3",
    "random_servers",
    "replay",
]
