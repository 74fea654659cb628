"""The Prefect UI of a local server, driven by Debian's headless Chromium after a session ran: the
session's flow run and its artifacts are there. The screenshot lands in the test's tmp_path."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
from test_flows_helpers import cluster_address, prefect_server, render_walk

CHROMIUM = Path("/usr/bin/chromium")
pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is absent (apt install chromium)"),
]
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def chromium(url: str, profile: Path, *extra: str, budget_ms: int = 30000) -> str:
    """Load ``url`` in a fresh profile, let the single-page app render, return stdout (the DOM)."""
    profile.mkdir(parents=True, exist_ok=True)
    cmd = [
        str(CHROMIUM),
        *FLAGS,
        f"--user-data-dir={profile}",
        f"--virtual-time-budget={budget_ms}",
        *extra,
        url,
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=180, check=False)
    if not out.stdout:
        print(f"chromium rc={out.returncode}: {out.stderr[-3000:]}")
    return out.stdout


def text_of(dom: str) -> str:
    return re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", dom))


def rendered_text(url: str, profile: Path, *needles: str, tries: int = 3) -> str:
    """The page's text once every needle shows (the SPA fetches from the API: retry a slow render)."""
    text = ""
    for i in range(tries):
        text = text_of(chromium(url, profile / str(i), "--dump-dom", budget_ms=20000 * (i + 1)))
        if all(n in text for n in needles):
            break
    return text


def test_prefect_ui_shows_the_session_run_and_its_artifacts(request, tmp_path_factory, tmp_path):
    from edgerecon.flows.prefect_server import use_server
    from edgerecon.flows.session_flow import session_flow

    server = prefect_server(request.config, tmp_path_factory)
    with use_server(server):
        address = cluster_address(request.config, server.api_url)
        manifest = render_walk(tmp_path / "session", timestamps=8)
        state = session_flow(
            session=str(manifest),
            out=str(tmp_path / "out"),
            scheduler=address,
            window_max=4,
            max_epochs=1,
            return_state=True,
        )
    assert state.is_completed(), state.message
    run_id = state.state_details.flow_run_id

    page = f"{server.ui_url}/runs/flow-run/{run_id}"
    run_text = rendered_text(page, tmp_path / "profile-run", "walk/arbitrary")
    assert "walk/arbitrary" in run_text, run_text[:2000]
    assert "Can't connect to Server API" not in run_text

    # The artifacts' keys are per flow run, so the shared test server holds many: each key's own page (the
    # list page shows only its first ones).
    run = f"walk-arbitrary-{str(run_id).replace('-', '')[:8]}"
    for key, shows in ((f"{run}-summary", "session summary"), (f"{run}-epoch-1", "walk/epoch-1")):
        art_text = rendered_text(
            f"{server.ui_url}/artifacts/key/{key}", tmp_path / f"profile-{key}", key, shows
        )
        assert key in art_text and shows in art_text, art_text[:2000]

    shot = tmp_path / "flow-run.png"
    chromium(page, tmp_path / "profile-shot", f"--screenshot={shot}", "--window-size=1280,900")
    assert shot.is_file() and shot.stat().st_size > 10_000
