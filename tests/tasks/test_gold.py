"""Golden references (tasks/quality.py: make_gold, check_reference, find_reference): one configuration for
the reference and the flow, recorded in reference.json; a task reconstructed again with that configuration
scores F ~ 1 against it; a reference of another configuration or session is refused with the command that
rebuilds it."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import pytest
from edgerecon.tasks.capture.session import CaptureSession, session_fingerprint
from edgerecon.tasks.errors import SessionError
from edgerecon.tasks.quality import (
    REFERENCE_JSON,
    ReferenceMismatch,
    check_reference,
    default_gold_dir,
    default_tau,
    find_reference,
    fscore,
    gold_path,
    make_gold,
    read_reference_info,
)
from edgerecon.tasks.recon.reconstruct import (
    DEFAULT_PRESET,
    RECON_PRESETS,
    preset_config,
    reconstruct_task,
)

TS = 2  # the task scored; the gold is built from it alone (a fresh background, as a fresh run builds)


@pytest.fixture(scope="module")
def walk(tmp_path_factory) -> CaptureSession:
    """A small rendered session: 3 cameras, 6 timestamps at 5 fps (the walker moves out of the median
    background, so split mode has a foreground to match), 320x180. Its exact geometry is not used here."""
    from edgerecon.tasks.render.session import render_session

    out = tmp_path_factory.mktemp("walk")
    return CaptureSession.open(
        render_session("walk", out / "s", cameras=3, timestamps=6, width=320, height=180, fps=5.0)
    )


@pytest.fixture(scope="module")
def gold(walk, tmp_path_factory) -> tuple[Path, list]:
    """The gold of TS with the flow's default preset, and the progress steps make_gold reported."""
    steps: list = []
    out = tmp_path_factory.mktemp("g") / "gold"
    folder = make_gold(walk, out, [TS], backend="cpu", progress=steps.append)
    return folder, steps


def _no_reference(session: CaptureSession) -> CaptureSession:
    s = copy.copy(session)
    s.reference = None
    return s


def test_gold_records_its_configuration_and_session(walk, gold):
    folder, steps = gold
    assert gold_path(folder, TS).is_file()
    data = json.loads((folder / REFERENCE_JSON).read_text())
    cfg = preset_config(DEFAULT_PRESET)
    assert data["config_key"] == cfg.key() and data["preset"] == DEFAULT_PRESET
    assert data["backend"] == "cpu" and data["ratio"] == 1.0 and data["timestamps"] == [TS]
    assert data["session"]["name"] == walk.name
    assert data["session"]["digest"] == session_fingerprint(walk)["digest"]
    assert [s["camera"] for s in data["session"]["sources"]] == walk.camera_ids
    assert all(s["bytes"] > 0 for s in data["session"]["sources"])
    assert data["edgerecon_version"] and data["created"] and data["config"]["foreground"] == cfg.foreground
    assert [(p.done, p.total, p.timestamp, p.status) for p in steps] == [(1, 1, TS, "ok")]
    info = check_reference(folder, cfg.key(), walk, backend="cpu", timestamps=[TS])
    assert info.kind == "golden" and info.timestamps == (TS,)


def test_a_task_reconstructed_twice_scores_its_gold(walk, gold, tmp_path):
    """The flow's view: the same task at r = 1 with the gold's configuration, in fresh output folders (one
    whose background was built by another task first, one on a single OpenCV thread, as a 1-thread worker)
    and again in the same folder, scores F >= 0.98 against the gold (bit-identical here)."""
    import cv2

    folder, _ = gold
    cfg = RECON_PRESETS[DEFAULT_PRESET]
    tau = default_tau(walk)
    ref = gold_path(folder, TS)

    def cloud(ts: int, out: str, **kw) -> str:
        return reconstruct_task(walk, ts, 1.0, tmp_path / out, backend="cpu", config=cfg, **kw).cloud

    clouds = {"fresh": cloud(TS, "a")}
    cloud(4, "b")  # another task builds b's background first
    clouds["other task first"] = cloud(TS, "b")
    n = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        clouds["one thread"] = cloud(TS, "c")
    finally:
        cv2.setNumThreads(n)
    again = reconstruct_task(walk, TS, 1.0, tmp_path / "a", backend="cpu", config=cfg, overwrite=True)
    assert again.details["background"]["cached"] is True
    assert again.details["foreground_share"] > 0.02  # a real foreground, not the background alone
    clouds["same folder again"] = again.cloud
    scores = {k: fscore(c, ref, tau).fscore for k, c in clouds.items()}
    assert min(scores.values()) >= 0.98, scores


def test_reference_of_another_configuration_is_refused(walk, gold):
    folder, _ = gold
    with pytest.raises(ReferenceMismatch) as err:
        check_reference(folder, RECON_PRESETS["default"].key(), walk)
    msg = str(err.value)
    assert f"preset {DEFAULT_PRESET!r}" in msg and "preset 'default'" in msg  # both configurations named
    assert f"edgerecon gold {walk.manifest_path} --preset default --out {folder}" in msg
    assert isinstance(err.value, SessionError)


def test_reference_of_another_session_or_without_record_is_refused(walk, gold, tmp_path):
    folder, _ = gold
    key = preset_config(DEFAULT_PRESET).key()
    other = copy.copy(walk)
    other.timestamps = walk.timestamps[:5]  # other timestamps: another background, another fingerprint
    with pytest.raises(ReferenceMismatch, match="made for session"):
        check_reference(folder, key, other)
    with pytest.raises(ReferenceMismatch, match="no cloud for 1 of the run's timestamps"):
        check_reference(folder, key, walk, timestamps=[TS, 3])
    old = tmp_path / "old"
    old.mkdir()
    shutil.copyfile(gold_path(folder, TS), gold_path(old, TS))  # an old reference: clouds, no record
    with pytest.raises(ReferenceMismatch, match=f"no {REFERENCE_JSON}.*edgerecon gold .* --preset "):
        check_reference(old, key, walk)
    with pytest.raises(SessionError, match="does not exist"):
        check_reference(tmp_path / "missing", key, walk)
    assert check_reference(walk.reference.path, "anything", walk).kind == "rendered"


def test_make_gold_refuses_a_folder_of_another_configuration(walk, gold, tmp_path):
    folder, _ = gold
    other = tmp_path / "gold"
    other.mkdir()
    data = json.loads((folder / REFERENCE_JSON).read_text())
    (other / REFERENCE_JSON).write_text(json.dumps({**data, "config_key": "0123456789ab", "preset": None}))
    with pytest.raises(ReferenceMismatch, match="--overwrite"):
        make_gold(walk, other, [TS], backend="cpu")
    assert read_reference_info(other).config_key == "0123456789ab"  # left as it was


def test_find_reference_order(walk, gold, tmp_path):
    folder, _ = gold
    bare = _no_reference(walk)
    assert find_reference(walk, tmp_path / "x" / "run", explicit=tmp_path / "given") == tmp_path / "given"
    assert find_reference(walk, tmp_path / "x" / "run") == walk.reference.path  # the manifest's own
    assert find_reference(bare, tmp_path / "x" / "run", cwd=tmp_path) is None
    default = default_gold_dir(bare, cwd=tmp_path)
    assert default == tmp_path / "edgerecon-out" / walk.name / "gold"
    shutil.copytree(folder, default, ignore=shutil.ignore_patterns("work"))
    assert find_reference(bare, tmp_path / "x" / "run", cwd=tmp_path) == default
    sibling = tmp_path / "x" / "gold"
    shutil.copytree(folder, sibling, ignore=shutil.ignore_patterns("work"))
    assert find_reference(bare, tmp_path / "x" / "run", cwd=tmp_path) == sibling
    assert find_reference(bare, None, cwd=tmp_path) == default


def test_gold_command_writes_the_default_folder_with_progress(walk, gold, tmp_path, monkeypatch):
    from edgerecon.flows.cli import app
    from typer.testing import CliRunner

    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(
        app, ["gold", str(walk.manifest_path), "--timestamps", str(TS), "--backend", "cpu"]
    )
    assert res.exit_code == 0, res.output
    out = tmp_path / "edgerecon-out" / walk.name / "gold"
    assert f"1 golden clouds ({DEFAULT_PRESET}, r = 1) in {out}" in res.output
    info = check_reference(out, preset_config(DEFAULT_PRESET).key(), walk)
    # Same configuration, same session: the CLI's cloud is the fixture's, point for point.
    assert fscore(gold_path(out, TS), gold_path(gold[0], TS), default_tau(walk)).fscore == 1.0
    assert info.timestamps == (TS,)
    res = CliRunner().invoke(
        app,
        ["gold", str(walk.manifest_path), "--timestamps", str(TS), "--backend", "cpu", "--preset", "default"],
    )
    assert res.exit_code == 1 and "--overwrite" in res.output


def test_pose2sim_task_reconstructed_again_scores_its_gold(pose2sim, tmp_path):
    """The real capture of the issue (F = 0.53 at r = 1 when the gold ran the `default` preset and the flow
    `fast`): with one configuration a fresh reconstruction is its gold's twin. At r = 0.25 to stay cheap;
    at r = 1 the same holds (measured F = 1.0, fresh folder, one thread and the same folder again)."""
    session = CaptureSession.open(pose2sim)
    r = 0.25
    folder = make_gold(session, tmp_path / "gold", [0], backend="cpu", ratio=r)
    info = check_reference(folder, preset_config(DEFAULT_PRESET).key(), session, ratio=r)
    assert info.session == "pose2sim_single" and info.ratio == r
    cfg = RECON_PRESETS[DEFAULT_PRESET]
    rec = reconstruct_task(session, 0, r, tmp_path / "run", backend="cpu", config=cfg)
    assert fscore(rec.cloud, gold_path(folder, 0), default_tau(session)).fscore >= 0.98
    assert find_reference(_no_reference(session), tmp_path / "run") == folder  # the run's sibling gold
