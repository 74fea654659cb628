"""Field benchmark (issue 21): does a session without references still deliver the F-score A asks for?

The REAL session flow on one warm embedded cluster and one Prefect server, each scene twice at A = 0.85,
V = 3 (strategy arbitrary): with references, and without them (the flow sees a manifest without its
[reference] table, or no gold folder; it audits a sample of its tasks at r = 1 within --audit-share,
docs/audit.md). The references are used only afterwards, to score what each run delivered:

    python -m benchmarks field          -> benchmarks/results/field.json

Scenes: (a) rendered `walk`, 100 timestamps (arc, 5 cameras, 960x540); (b) rendered `handshake` on the
surround rig (4 cameras), 60 timestamps; (c) ../shared/data/pose2sim_single, 100 timestamps (golden
references made first by `make_gold` at r = 1 with the flow's preset). FIELD_BENCH_SCENES=walk,handshake,
pose2sim_single picks some (added to the other scenes of an earlier field.json at the same share);
FIELD_BENCH_TIMESTAMPS shortens the rendered scenes (a quick check; the issue's targets are on the above);
FIELD_BENCH_SHARE the audit share (default the flow's 0.10). A field.json keeps the scenes of earlier
runs only at the same share and audit design (``DESIGN``).

Per run: `true_long_term_quality` (every timestamp's delivered cloud, before any audit replaced it: its
own at the epoch's r, or the stale stand-in of a skipped task, scored against the reference: the exact
geometry of a rendered scene, the gold clouds of pose2sim), `estimated_long_term_quality` and its
`interval` (the run without references), `audits` (placed in the servers' idle time, `audits_idle`, or
charged to the budget, `audits_charged`, per epoch in `audits_by_epoch`), `audit_share_of_time` (the wall
time the audits added, `audit_added_s`, over `total_time_s`), `total_time_s`. Targets (issue
21): without references |true - A| <= 0.02, the interval holds the true value, audit_share_of_time <= 0.15,
time within 1.2x of the run with references. A rendered scene's exact geometry is not what A means (an
F-score against the pipeline at r = 1): the pipeline at r = 1 does not reach it, so there a run on audits
meets A against r = 1 and sits below A against the geometry by that gap (`r1_vs_reference` of the
profile task says how much).
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path
from typing import Any

from benchmarks import common

A, V = 0.85, 3.0
# The audit design a field.json holds (docs/audit.md): a run adds only to the scenes of the same design.
DESIGN = "idle time first, the share budget on the wall time added"
WINDOW_MAX = 8
SCENES = {
    "walk": {"scenario": "walk", "timestamps": 100, "cameras": 5, "layout": "arc"},
    "handshake": {"scenario": "handshake", "timestamps": 60, "cameras": 4, "layout": "surround"},
    "pose2sim_single": {"timestamps": 100},
}
SIZE = {"width": 960, "height": 540}


def _scene(name: str, root: Path) -> tuple[Path, Path, str | None, dict[str, Any]]:
    """(manifest with references, session path the flow sees without them, gold folder or None, info)."""
    spec = dict(SCENES[name])
    if "scenario" in spec and os.environ.get("FIELD_BENCH_TIMESTAMPS"):  # a shorter rendered scene
        spec["timestamps"] = int(os.environ["FIELD_BENCH_TIMESTAMPS"])
    if "scenario" in spec:
        manifest, info = common.rendered_scene(
            spec["scenario"],
            root / name,
            spec["timestamps"],
            "exact geometry",
            cameras=spec["cameras"],
            layout=spec["layout"],
            **SIZE,
        )
        bare = manifest.with_name("session-noref.toml")
        bare.write_text(re.sub(r"\[reference\][^\[]*", "", manifest.read_text()))
        return manifest, bare, None, info
    src, gold, info = common.real_scene(name, root)
    return src, src, gold, info


def delivered(report: dict[str, Any]) -> dict[int, str | None]:
    """Timestamp -> the cloud the session delivered for it before any audit (None: nothing): a
    reconstructed task its own cloud at the epoch's r (`delivered_cloud` when an audit replaced it), a
    failed one None, a skipped one absent (window_quality gives it the last cloud before it)."""
    out: dict[int, str | None] = {}
    for t in report["tasks"]:
        out[int(t["timestamp"])] = (t.get("delivered_cloud") or t["cloud"]) if t["status"] == "ok" else None
    return out


def true_quality(manifest: Path, gold: str | None, report: dict[str, Any]) -> float:
    """The long-term quality of what `report`'s session delivered, scored against the references."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.quality import default_tau, reference_cloud, window_quality

    sess = CaptureSession.open(manifest)
    ref_dir = None if gold is None else Path(gold)
    wq = window_quality(
        list(sess.timestamps),
        delivered(report),
        lambda ts: reference_cloud(sess, ts, ref_dir),
        default_tau(sess),
    )
    return float(wq.mean)


def _run(
    manifest: Path, session: Path, gold: str | None, out: Path, address: str, with_refs: bool, share: float
) -> dict[str, Any]:
    params: dict[str, Any] = {"strategy": "arbitrary", "A": A, "V": V, "window_max": WINDOW_MAX}
    if with_refs:
        params["references"] = gold
    else:
        params.update(audit_share=share, audit_seed=0)
    run = common.run_session_flow(session, out, address, **params)
    rep = run.report
    if rep is None:
        return {"error": run.error, "flow_wall_s": run.wall_s}
    t = rep["totals"]
    a = rep.get("audit") or {}
    row = {
        "references": with_refs,
        "quality_signal": rep.get("quality_signal"),
        "true_long_term_quality": true_quality(manifest, gold, rep),
        "observed_long_term_quality": t.get("long_term_quality"),
        "estimated_long_term_quality": a.get("estimated_long_term_quality"),
        "interval": a.get("interval"),
        "interval_holds_A": a.get("interval_holds_A"),
        "audits": a.get("audits", 0),
        "audit_budget": a.get("budget"),
        "audit_seconds": a.get("audit_seconds", 0.0),
        # the wall time the audits added (reconstructions that waited for one, the session's tail) and
        # its share of total_time_s; audits placed in the servers' idle time vs charged to the budget
        "audit_added_s": a.get("audit_added_s", 0.0 if with_refs else None),
        "audit_share_of_time": a.get("audit_share_of_time", 0.0 if with_refs else None),
        "audits_idle": a.get("audits_idle", 0),
        "audits_charged": a.get("audits_charged", 0),
        "audits_dropped": len(a.get("audits_dropped") or []),
        "audits_expected": (a.get("budget") or 0) + (a.get("idle_expected") or 0) if a else None,
        "audit_tail_s": a.get("tail_s"),
        "audits_by_epoch": [
            {
                k: e.get(k)
                for k in ("epoch", "x", "Z", "audits", "audits_idle", "audits_charged", "audit_added_s")
            }
            for e in rep["epochs"]
        ]
        if a
        else None,
        "predicted_long_term_quality": a.get("predicted_long_term_quality"),
        "total_time_s": t["total_time_s"],
        "flow_wall_s": run.wall_s,
        "epochs": t["epochs"],
        "reconstructed": t["reconstructed"],
        "mean_r": t.get("mean_r"),
        "worker_deaths": t.get("worker_deaths"),
        "quality_profile": {
            k: (rep.get("quality_profile") or {}).get(k) for k in ("ratios", "fscores", "f", "signal")
        },
    }
    if row["interval"] is not None:
        lo, hi = row["interval"]
        row["interval_holds_true"] = bool(lo <= row["true_long_term_quality"] <= hi)
    row["abs_true_gap"] = abs(row["true_long_term_quality"] - A)
    return row


def main() -> None:
    names = common.env_list("FIELD_BENCH_SCENES", tuple(SCENES))
    share = float(os.environ.get("FIELD_BENCH_SHARE", "0.10"))
    from edgerecon.flows.session_flow import profile_once

    # FIELD_BENCH_ROOT: an earlier run's folder, to reuse its renders and profiles (its outputs must go)
    root = Path(os.environ["FIELD_BENCH_ROOT"]) if os.environ.get("FIELD_BENCH_ROOT") else None
    if root is not None:
        os.environ.setdefault("EDGERECON_CACHE_DIR", str(root / "cache"))
    root = root or common.run_root("field")
    os.environ.setdefault("EDGERECON_BACKGROUND_DIR", str(root / "backgrounds"))
    results: dict[str, Any] = {}
    t_all = time.perf_counter()
    with common.warm_box(root) as (inv, cluster, client):
        for name in names:
            try:
                manifest, bare, gold, info = _scene(name, root)
            except (FileNotFoundError, ValueError) as exc:
                results[name] = {"skipped": str(exc)}
                continue
            # What every run of the scene reuses, measured once before them (as benchmarks/session.py): the
            # servers' profiles and, with references, the scene's F(r); the run without references
            # profiles its F(r) on audits inside its own time (it has no references to profile against).
            prof = profile_once(client, inv, manifest, root / name / "profile", references=gold)
            info["profiling_s"] = prof["seconds"]
            runs = {}
            for with_refs in (True, False):
                key = "with_references" if with_refs else "without_references"
                out = root / ("ref" if with_refs else "noref") / name / "run"  # no gold beside noref
                print(f"-- {name} / {key}", flush=True)
                session = manifest if with_refs else bare
                runs[key] = _run(manifest, session, gold, out, cluster.scheduler_address, with_refs, share)
                print(json.dumps({k: v for k, v in runs[key].items() if k != "quality_profile"}), flush=True)
            ref, field = runs["with_references"], runs["without_references"]
            if ref.get("total_time_s") and field.get("total_time_s"):
                field["time_over_with_references"] = field["total_time_s"] / ref["total_time_s"]
            results[name] = {"scene": info, "runs": runs}
            _write(results, share, time.perf_counter() - t_all, complete=False)
    _write(results, share, time.perf_counter() - t_all, complete=True)


def _earlier(share: float) -> dict[str, Any]:
    """The scenes of an earlier field.json at the same share that this run does not redo (a run of some
    scenes, FIELD_BENCH_SCENES, adds to the others rather than dropping them)."""
    path = Path(__file__).resolve().parent / "results" / "field.json"
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    same = old.get("audit_share") == share and old.get("audit_design") == DESIGN
    return old.get("scenes", {}) if same else {}


def _write(results: dict[str, Any], share: float, wall_s: float, complete: bool) -> None:
    results = {**_earlier(share), **results}
    common.write_report(
        "field",
        {
            "what": "the real session flow at A = 0.85, V = 3 (arbitrary), each scene with references "
            "and without them (audits at r = 1, docs/audit.md), on one warm cluster; the true quality "
            "scored afterwards against the references",
            "A": A,
            "V": V,
            "window_max": WINDOW_MAX,
            "audit_share": share,
            "audit_design": DESIGN,
            "scenes": results,
            "targets": {
                "abs_true_gap_without_references": 0.02,
                "interval_holds_true": True,
                "audit_share_of_time": 0.15,
                "time_over_with_references": 1.2,
            },
            "complete": complete and set(results) >= set(SCENES),
            "benchmark_wall_s": wall_s,
        },
    )


if __name__ == "__main__":
    main()
