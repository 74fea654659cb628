"""Multi-host benchmark (issue 25): the same session on one box, on two boxes that share the folder, and
on two boxes with their own disks (frames and task folders through the cluster, ``cluster.transfer``).

    python -m benchmarks multihost        -> benchmarks/results/multihost.json

The boxes are the multi-host test's (tests/cluster/test_multihost.py): two network namespaces on a veth
pair, mutual TLS, `edgerecon cluster scheduler|worker` and `edgerecon run`; the own-disk box's worker
runs in a mount namespace where the head's folder is an empty tmpfs. Each box is limited to one core
with ``taskset`` (head: core 0, second box: core 1; "one box" runs everything on core 0), so the two
two-box layouts have the same CPU and differ only in where the data lives. Session: rendered ``walk``,
960x540, the ``baseline`` schedule (no DD, every task at one r = 0.45, A = 0.8 on the prior F(r)) on
server-1 (head) and server-2, no profiling (the same plan in every layout).

Figures per layout: the session's total time (report.json ``total_time_s``), per task of server-2 the
bytes in and out and ``transfer_s``, and the transfer share (sum of ``transfer_s`` over the total).
Target: own disks within 1.3x of the shared folder's total. Needs root (network namespaces).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.common import write_report

TESTS = Path(__file__).resolve().parents[1] / "tests" / "cluster"
SCENE = {"cameras": 4, "timestamps": 16, "width": 960, "height": 540}
A = 0.8  # baseline's r = 0.45 on the prior F(r): the r <= 0.5
LAYOUTS = ("one_box", "two_boxes_shared", "two_boxes_own")


def _layout(mh: Any, boxes: Any, root: Path, boxroot: Path, manifest: Path, layout: str) -> dict[str, Any]:
    """One layout's session. ``root`` holds the capture and the head's folders, ``boxroot`` the second
    box's (outside ``root``: the own-disk box sees only its own)."""
    from edgerecon.flows.prefect_server import free_port

    head, box = root / layout, boxroot / layout
    port = free_port()
    ca = mh._ca()
    for folder, ip in ((head, mh.HEAD_IP), (box, mh.BOX_IP)):
        mh._tls(folder / "tls", ca, ip)
    prof = (mh.REPO / "cluster" / "default_profiles.toml").read_text()
    i = prof.index('name = "server-1"')
    one = "[[servers]]\n" + prof[i : prof.find("[[servers]]", i)]
    for folder in (head, box):
        (folder / "profile.toml").write_text(one)
        text = mh.inventory(port, folder / "profile.toml")
        if layout == "one_box":
            text = text.replace(f'address = "{mh.BOX_IP}"', f'address = "{mh.HEAD_IP}"')
        (folder / "inventory.toml").write_text(text)
    worker = [*mh.CLI, "cluster", "worker", "--inventory", "inventory.toml", "--server"]
    procs = []
    try:
        sched = mh._start(
            boxes.head, head, [*mh.CLI, "cluster", "scheduler", "--inventory", "inventory.toml"], cpus="0"
        )
        procs.append(sched)
        mh._wait_line(mh._lines(sched), "scheduler at")
        starts = [
            (mh._start(boxes.head, head, [*worker, "dd"], cpus="0"), "dd"),
            (mh._start(boxes.head, head, [*worker, "server-1"], cpus="0"), "server-1"),
        ]
        if layout == "one_box":
            starts.append((mh._start(boxes.head, head, [*worker, "server-2"], cpus="0"), "server-2"))
        else:
            hide = root if layout == "two_boxes_own" else None  # then it sees neither the capture nor --out
            starts.append((mh._start(boxes.box, box, [*worker, "server-2"], hide=hide, cpus="1"), "server-2"))
        for p, name in starts:
            procs.append(p)
            mh._wait_line(mh._lines(p), f"worker {name}")
        out = head / "out"
        t0 = time.perf_counter()
        run = subprocess.run(
            [
                "ip", "netns", "exec", boxes.head, "taskset", "-c", "0", *mh.CLI, "run", str(manifest),
                "--out", str(out), "--inventory", str(head / "inventory.toml"), "--strategy", "baseline",
                "--A", str(A), "--no-profile", "--direct", "--no-viewer",
            ],
            cwd=head, env=mh._env(head), capture_output=True, text=True, timeout=1800,
        )  # fmt: skip
        wall = time.perf_counter() - t0
    finally:
        for p in reversed(procs):
            mh._stop(p)
    if run.returncode != 0:
        return {"error": (run.stdout + run.stderr)[-2000:]}
    rep = json.loads((out / "report.json").read_text())
    total = float(rep["totals"]["total_time_s"])
    tasks = rep["tasks"]
    moved = [t for t in tasks if t.get("storage") == "own"]
    transfer = sum(float(t["transfer_s"]) for t in moved)
    return {
        "total_time_s": total,
        "command_wall_s": wall,
        "tasks": len(tasks),
        "ok": sum(t["status"] == "ok" for t in tasks),
        "r": sorted({t["r"] for t in tasks}),
        "tasks_by_server": {s: sum(t["server"] == s for t in tasks) for s in ("server-1", "server-2")},
        "moved_tasks": len(moved),
        "bytes_in_per_moved_task": sum(t["bytes_in"] for t in moved) / len(moved) if moved else 0,
        "bytes_out_per_moved_task": sum(t["bytes_out"] for t in moved) / len(moved) if moved else 0,
        "transfer_s_per_moved_task": transfer / len(moved) if moved else 0.0,
        "transfer_share": transfer / total if total > 0 else 0.0,
        "task_s_by_server": {
            s: [round(t["end"] - t["start"], 3) for t in tasks if t["server"] == s]
            for s in ("server-1", "server-2")
        },
    }


def main() -> None:
    sys.path.insert(0, str(TESTS))
    import test_multihost as mh  # the test's boxes: one recipe for both
    from edgerecon.tasks.render.session import render_session

    root = Path(tempfile.mkdtemp(prefix="edgerecon-bench-multihost-"))
    boxroot = Path(tempfile.mkdtemp(prefix="edgerecon-bench-multihost-box-"))
    load = os.getloadavg()
    manifest = render_session("walk", root / "session", **SCENE)
    os.environ.setdefault("EDGERECON_CACHE_DIR", str(root / "cache"))
    try:
        with mh.network_namespaces() as boxes:
            results = {name: _layout(mh, boxes, root, boxroot, manifest, name) for name in LAYOUTS}
    except mh.NoNamespaces as exc:  # not root, no iproute2: the other benchmarks still run
        print(f"multihost benchmark skipped: {exc}", file=sys.stderr)
        return
    shared, own = results["two_boxes_shared"], results["two_boxes_own"]
    ratio = None
    if "total_time_s" in shared and "total_time_s" in own:
        ratio = own["total_time_s"] / shared["total_time_s"]
    write_report(
        "multihost",
        {
            "scene": {"scenario": "walk", **SCENE},
            "strategy": "baseline",
            "A": A,
            "cores": "one per box (taskset): head core 0, second box core 1; one_box: all on core 0",
            "layouts": results,
            "own_over_shared": ratio,
            "target_own_over_shared": 1.3,
            "load_average_before": load,
            "load_average_after": os.getloadavg(),
        },
    )
    print(json.dumps({k: v.get("total_time_s") for k, v in results.items()}), f"own/shared={ratio}")
