"""The Prefect UI of a local server, driven by Debian's headless Chromium after a session ran: the
session's flow run and its artifacts are there (V2 pages, where the server serves them), the summary's
convergence plot is an image the page loaded, and the "bring the UI back" command serves a UI that
reaches its API. Screenshots land in the test's tmp_path (and in $EDGERECON_SCREENSHOTS when set: how
``docs/`` got its pictures)."""

from __future__ import annotations

import base64
import contextlib
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
from devtools import CHROMIUM, drive_page
from test_flows_helpers import cluster_address, prefect_server, render_walk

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


def free_port() -> int:
    from edgerecon.flows.viewer import free_port as free

    return free("127.0.0.1")


def in_page(
    url: str, profile: Path, script: str, budget_s: float, size: str = "1280,900"
) -> tuple[Any, bytes]:
    """Open ``url`` in headless Chromium over its DevTools protocol (on 127.0.0.1), evaluate ``script``
    (an expression, awaited) every 2 s until it gives a truthy value or ``budget_s`` runs out; returns
    the last value and a screenshot taken then."""

    async def evaluate(call: Any) -> tuple[bool, Any]:
        res = await call("Runtime.evaluate", expression=script, awaitPromise=True, returnByValue=True)
        value = res.get("result", {}).get("result", {}).get("value")
        return bool(value), value

    async def screenshot(call: Any, value: Any) -> tuple[Any, bytes]:
        shot = await call("Page.captureScreenshot", format="png")
        return value, base64.b64decode(shot["result"]["data"])

    flags = [*FLAGS, f"--window-size={size}"]
    return drive_page(url, profile, flags, budget_s, 2.0, evaluate, finish=screenshot)


def keep_screenshot(png: bytes, tmp_path: Path, name: str) -> Path:
    path = tmp_path / name
    path.write_bytes(png)
    if os.environ.get("EDGERECON_SCREENSHOTS"):
        dest = Path(os.environ["EDGERECON_SCREENSHOTS"])
        dest.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, dest / name)
    return path


# The plot image of the summary: loaded (decoded, with its size), not a broken image or a bare path.
PLOT_LOADED = """
(() => {
  const imgs = [...document.images].filter(i => i.src.startsWith('data:image/png'));
  const ok = imgs.filter(i => i.complete && i.naturalWidth > 100 && i.naturalHeight > 100);
  if (ok.length) ok[0].scrollIntoView();
  return ok.length ? {w: ok[0].naturalWidth, h: ok[0].naturalHeight, alt: ok[0].alt} : null;
})()
"""
# What the UI asks first (/ui-settings names its API), then the API it names, from the page itself; once
# the app has drawn its page and had 10 s to find its API unreachable (it then says "Can't connect").
UI_REACHES_API = """
performance.now() < 10000 || !document.body.innerText.includes('Dashboard') ? null :
fetch('/ui-settings').then(r => r.json()).then(s =>
  fetch(s.api_url + '/health').then(r => r.ok ? {api: s.api_url, text: document.body.innerText} : null)
).catch(() => null)
"""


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
            max_epochs=2,
            return_state=True,
        )
    assert state.is_completed(), state.message
    run_id = state.state_details.flow_run_id

    page = server.ui_page(f"runs/flow-run/{run_id}")
    assert page == f"{server.ui_url}/v2/runs/flow-run/{run_id}"  # Prefect 3.9 serves V2 at /v2
    run_text = rendered_text(page, tmp_path / "profile-run", "walk/arbitrary")
    assert "walk/arbitrary" in run_text, run_text[:2000]
    assert "Can't connect to Server API" not in run_text

    # The artifacts' keys are per flow run, so the shared test server holds many: each key's own page (the
    # list page shows only its first ones).
    run = f"walk-arbitrary-{str(run_id).replace('-', '')[:8]}"
    art_text = rendered_text(
        server.ui_page(f"artifacts/key/{run}-epoch-1"), tmp_path / "profile-e1", "walk/epoch-1"
    )
    assert "walk/epoch-1" in art_text, art_text[:2000]

    with use_server(server):  # the summary's own page (its key's page lists its versions)
        from prefect.artifacts import Artifact

        summary = Artifact.get(f"{run}-summary")
    assert summary is not None and "data:image/png;base64," in str(summary.data)
    plot, png = in_page(
        server.ui_page(f"artifacts/artifact/{summary.id}"),
        tmp_path / "profile-summary",
        PLOT_LOADED,
        150,
        "1280,1100",
    )
    shot = keep_screenshot(png, tmp_path, "prefect-summary-plot.png")
    assert plot and plot["alt"] == "convergence plot", f"no loaded plot image; screenshot {shot}"
    assert (plot["w"], plot["h"]) == (480, 400)  # the PNG convergence_plot writes, decoded by the page

    shot = tmp_path / "flow-run.png"
    chromium(page, tmp_path / "profile-shot", f"--screenshot={shot}", "--window-size=1280,900")
    assert shot.is_file() and shot.stat().st_size > 10_000


def test_bring_back_command_serves_a_ui_that_reaches_its_api(tmp_path):
    """The printed "bring the UI back" command, run by a shell as printed: the page it serves asks
    /ui-settings for its API, and that API answers the page (not the blank "Can't connect" UI)."""
    from edgerecon.flows.prefect_server import PrefectServer, healthy
    from edgerecon.flows.runner import reopen_command

    port = free_port()
    server = PrefectServer(api_url=f"http://127.0.0.1:{port}/api", home=tmp_path / "home")
    log = tmp_path / "again.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    with open(log, "wb") as out:
        again = subprocess.Popen(
            reopen_command(server),
            shell=True,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=env,
        )
    try:
        deadline = time.monotonic() + 240
        while not healthy(server.api_url):
            assert again.poll() is None and time.monotonic() < deadline, log.read_text()[-2000:]
            time.sleep(0.5)
        seen, png = in_page(server.ui_page("dashboard"), tmp_path / "profile", UI_REACHES_API, 120)
    finally:  # the shell and the server it started: their own process group
        with contextlib.suppress(ProcessLookupError):
            os.killpg(again.pid, signal.SIGTERM)
        again.wait(timeout=60)
    shot = keep_screenshot(png, tmp_path, "prefect-bring-back.png")
    assert seen and seen["api"] == server.api_url, f"{seen}; screenshot {shot}"
    assert "Can't connect to Server API" not in seen["text"], shot
