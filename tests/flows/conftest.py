"""Fixtures of the flows room's tests: a run's output made of real reconstructions, for the commands that
read one (export, view)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest


@pytest.fixture(scope="module")
def reconstructed_output(tmp_path_factory) -> Callable[..., dict[str, Any]]:
    """make(name, timestamps, recon_ts): a rendered 3-camera pickup session of `timestamps` timestamps at
    320x180, its tasks `recon_ts` reconstructed at r = 0.8 with the flow's preset into OUT = <root>/run, and a
    profiling record of task 0 at r = 0.5 (the F(r) profile's, not a session task). Returns the manifest, the
    open session, OUT and the records (their `cloud` as a string) by timestamp."""
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.recon.reconstruct import preset_config, reconstruct_task
    from edgerecon.tasks.render.session import render_session

    def make(name: str, timestamps: int, recon_ts: tuple[int, ...]) -> dict[str, Any]:
        root = tmp_path_factory.mktemp(name)
        manifest = render_session(
            "pickup", root / "scene", cameras=3, timestamps=timestamps, width=320, height=180
        )
        sess = CaptureSession.open(manifest)
        out: Path = root / "run"
        cfg = preset_config("fast")
        records = {
            ts: reconstruct_task(sess, ts, 0.8, out, backend="cpu", config=cfg).to_dict() for ts in recon_ts
        }
        reconstruct_task(sess, 0, 0.5, out, backend="cpu", config=cfg)
        for rec in records.values():
            rec["cloud"] = str(rec["cloud"])
        return {"manifest": manifest, "session": sess, "out": out, "records": records}

    return make
