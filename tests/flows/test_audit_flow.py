"""Sessions without references (issue 21, docs/audit.md): the real flow on a real Prefect server and a real
embedded cluster audits a sample of its tasks at r = 1, feeds the audits to the controller, keeps the r = 1
clouds as outputs and reports the estimated long-term quality with its interval; the held-out-view score
is computed only when asked or without references. The true quality is scored afterwards against the
references the flow did not see."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from test_flows_helpers import cluster_address, prefect_server, render_walk

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def env(request, tmp_path_factory):
    from edgerecon.flows.prefect_server import use_server

    server = prefect_server(request.config, tmp_path_factory)
    with use_server(server):
        address = cluster_address(request.config, server.api_url)
        yield server, address, tmp_path_factory.mktemp("audit-flows")


def _bare(manifest: Path) -> Path:
    """The same session without its [reference] table: the flow sees no references."""
    bare = manifest.with_name("session-noref.toml")
    bare.write_text(re.sub(r"\[reference\][^\[]*", "", manifest.read_text()))
    return bare


def _run(env, session: Path, out: Path, **kw) -> dict:
    from edgerecon.flows.session_flow import session_flow

    kw.setdefault("profile_servers", False)
    state = session_flow(session=str(session), out=str(out), scheduler=env[1], return_state=True, **kw)
    assert state.is_completed(), state.message
    return json.loads((out / "report.json").read_text())


def _delivered(report: dict) -> dict[int, str | None]:
    """What the session delivered for every timestamp before any audit: a reconstructed task its cloud at
    the epoch's r (``delivered_cloud`` when an audit replaced it), a skipped task the last cloud before it."""
    recs = {t["timestamp"]: t for t in report["tasks"]}
    out, last = {}, None
    for e in report["epochs"]:
        for ts in range(e["window_first"], e["window_last"] + 1):
            t = recs.get(ts)
            if t is not None:
                cloud = t.get("delivered_cloud") or t["cloud"] if t["status"] == "ok" else None
                out[ts] = cloud
                last = cloud or last
            else:
                out[ts] = last
    return out


@pytest.fixture(scope="module")
def audited(env):
    root = env[2]
    manifest = render_walk(root, timestamps=16)
    report = _run(env, _bare(manifest), root / "noref", window_max=4, audits=6, audit_seed=3)
    return manifest, report


def test_a_session_without_references_audits_and_reports_its_estimate(audited):
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.quality import default_tau, fscore, reference_cloud

    manifest, report = audited
    assert report["quality_signal"] == "audit" and report["tau"] is not None
    a = report["audit"]
    assert a["budget"] == 6 and 5 <= a["audits"] <= 8, a  # floor or ceil of N_h pi in each stratum
    assert a["estimated_long_term_quality"] is not None and a["interval"] is not None
    lo, hi = a["interval"]
    assert 0.0 <= lo <= a["estimated_long_term_quality"] <= hi
    t = report["totals"]
    assert t["estimated_long_term_quality"] == a["estimated_long_term_quality"] and t["audits"] == a["audits"]
    # the share of time is the wall time the audits added (reconstructions that waited, the tail)
    assert t["audit_share_of_time"] == pytest.approx(a["audit_added_s"] / t["total_time_s"])
    assert a["audit_added_s"] == pytest.approx(sum(a["added_by_epoch"].values()) + a["tail_s"])
    # every epoch says what it knows: its estimate, se and audits; once an audit is in, the estimate
    # (predictions + the audits' mean residuals) feeds the controller, before that its prediction does
    from edgerecon.flows.records import EpochRow

    for e in report["epochs"]:
        assert {"audits", "audit_estimate", "audit_se", "audits_idle", "audits_charged"} <= set(e), e
        assert set(e) <= set(EpochRow.__annotations__), set(e) - set(EpochRow.__annotations__)
        if e["audit_estimate"] is not None:
            assert e["observed_quality"] == pytest.approx(e["audit_estimate"])
        else:
            assert e["observed_quality"] is None
    # each audit scored what was delivered against the r = 1 cloud it made
    sess = CaptureSession.open(manifest)  # the references the flow never saw
    tau = report["tau"]
    delivered = _delivered(report)
    for entry in a["entries"]:
        d = delivered[entry["timestamp"]]
        want = 0.0 if d is None else fscore(d, entry["audit_cloud"], tau).fscore
        assert entry["fscore"] == pytest.approx(want, abs=1e-9), entry
    # The true long-term quality, scored afterwards: against every task at r = 1 (what A means, Sec. 6.1:
    # an F-score against the same pipeline at r = 1), and against the scene's exact geometry, which the
    # pipeline at r = 1 does not reach on this 3-camera 320x180 scene (so A on audits is not A on it).
    from edgerecon.tasks.recon.reconstruct import preset_config, reconstruct_task

    r1 = manifest.parent.parent / "r1-truth"
    truth_r1, truth_ref = [], []
    for ts, d in sorted(delivered.items()):
        ref1 = reconstruct_task(sess, ts, 1.0, r1, config=preset_config("fast")).cloud
        truth_r1.append(0.0 if d is None else fscore(d, ref1, tau).fscore)
        truth_ref.append(
            0.0 if d is None else fscore(d, reference_cloud(sess, ts, None), default_tau(sess)).fscore
        )
    truth = sum(truth_r1) / len(truth_r1)
    est = a["estimated_long_term_quality"]
    assert abs(est - truth) <= max(0.05, hi - lo), (truth, sum(truth_ref) / len(truth_ref), a)


def test_the_audit_budget_is_the_design_and_audited_clouds_are_the_outputs(audited):
    _, report = audited
    a = report["audit"]
    n = report["totals"]["tasks"]
    assert a["idle_expected"] == 0  # a fixed number of audits a session: the design is that number
    assert a["pi"] == pytest.approx(min(1.0, a["budget"] / n))
    # a systematic sample per stratum: floor or ceil of N_h pi audits each, so at most the budget + 2
    assert a["audits"] + len(a["audits_failed"]) <= a["budget"] + 2 and not a["audits_dropped"]
    recs = {t["timestamp"]: t for t in report["tasks"]}
    for entry in a["entries"]:
        assert Path(entry["audit_cloud"]).is_file() and Path(entry["audit_cloud"]).parent.name == "r1.00"
        rec = recs.get(entry["timestamp"])
        if entry["stratum"] == "selected":  # its r = 1 cloud is now its output, the scored one kept
            assert rec["cloud"] == entry["audit_cloud"] and rec["delivered_cloud"] != rec["cloud"]


def test_no_audit_budget_means_no_estimate_and_no_audit(env):
    root = env[2]
    manifest = render_walk(root, timestamps=8)
    report = _run(
        env, _bare(manifest), root / "noaudit", window_max=4, audit_share=0.0, profile_quality=False
    )
    a = report["audit"]
    assert a["audits"] == 0 and a["budget"] == 0 and a["estimated_long_term_quality"] is None
    assert all(e["observed_quality"] is None for e in report["epochs"])  # the model's prediction
    assert report["totals"]["estimated_long_term_quality"] is None and report["totals"]["audits"] == 0


def test_no_held_out_score_with_references_unless_asked(env):
    root = env[2]
    manifest = render_walk(root, timestamps=8)
    plain = _run(env, manifest, root / "ref", window_max=4, max_epochs=1, profile_quality=False)
    assert plain["quality_signal"] == "reference" and "audit" not in plain
    ok = [t for t in plain["tasks"] if t["status"] == "ok"]
    assert ok and all("holdout" not in (t.get("details") or {}) for t in ok)
    asked = _run(
        env, manifest, root / "ref-holdout", window_max=4, max_epochs=1, profile_quality=False, holdout=True
    )
    ok = [t for t in asked["tasks"] if t["status"] == "ok"]
    assert ok and all("holdout" in (t.get("details") or {}) for t in ok)


def test_audits_run_beside_a_later_window_idle_time_first(audited):
    """An audit of window t is placed once window t is in, beside a later window's reconstructions (idle
    time first, then the budget), or after the last window (the tail); every one is counted once, in
    the epoch it ran beside."""
    _, report = audited
    a, epochs = report["audit"], report["epochs"]
    ends = {}
    for t in report["tasks"]:
        if t.get("end") is not None:
            ends[t["epoch"]] = max(ends.get(t["epoch"], 0.0), t["end"])
    last = max(e["epoch"] for e in epochs)
    for entry in a["entries"]:
        assert entry["kind"] in ("idle", "charged", "tail"), entry
        assert entry["placed"] >= entry["epoch"] and (entry["kind"] != "tail" or entry["placed"] == last)
        if entry["epoch"] in ends:  # submitted once its own window's reconstructions were in
            assert entry["start"] >= ends[entry["epoch"]] - 1e-3, entry
    ran = a["entries"] + a["audits_failed"]
    assert sum(e["audits_idle"] + e["audits_charged"] for e in epochs) == len(ran)
    assert a["audits_idle"] + a["audits_charged"] == len(ran)
    for e in epochs:
        assert e["audit_added_s"] >= 0.0
