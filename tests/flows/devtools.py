"""Headless Chromium driven over its DevTools protocol on 127.0.0.1, for the browser tests (the Prefect
UI's and the viewer's): one page opened at a URL, then a step repeated until it says it is done or the
time runs out (no tests here)."""

from __future__ import annotations

import asyncio
import json
import subprocess
import time
import urllib.request
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/bin/chromium")

# call(method, **params) -> the DevTools reply; a step gets it and returns (done, value)
Call = Callable[..., Awaitable[dict[str, Any]]]
Step = Callable[[Call], Awaitable[tuple[bool, Any]]]
Finish = Callable[[Call, Any], Awaitable[Any]]


def drive_page(
    url: str,
    profile: Path,
    flags: list[str],
    budget_s: float,
    poll_s: float,
    step: Step,
    *,
    initial: Any = None,
    finish: Finish | None = None,
) -> Any:
    """Start Chromium with ``flags`` and a fresh ``profile``, open ``url``, then every ``poll_s`` seconds
    run ``step`` until it returns done or ``budget_s`` (from the start) runs out; returns the last value
    (``initial`` when no step ran), or what ``finish`` makes of it on the open page."""
    websockets = pytest.importorskip("websockets")
    from edgerecon.flows.viewer import free_port

    dport = free_port("127.0.0.1")
    profile.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen(
        [
            str(CHROMIUM),
            *flags,
            f"--remote-debugging-port={dport}",
            "--remote-debugging-address=127.0.0.1",
            f"--user-data-dir={profile}",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + budget_s
        tabs: list[dict[str, Any]] = []
        while not tabs and time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{dport}/json", timeout=5) as resp:
                    tabs = [t for t in json.load(resp) if t["type"] == "page"]
            except OSError:
                time.sleep(0.5)
        assert tabs, f"chromium's DevTools did not answer on 127.0.0.1:{dport}"

        async def drive() -> Any:
            async with websockets.connect(tabs[0]["webSocketDebuggerUrl"], max_size=None) as ws:
                ids = iter(range(1, 1_000_000))

                async def call(method: str, **params: Any) -> dict[str, Any]:
                    mid = next(ids)
                    await ws.send(json.dumps({"id": mid, "method": method, "params": params}))
                    while True:
                        msg = json.loads(await ws.recv())
                        if msg.get("id") == mid:
                            return dict(msg)

                await call("Page.enable")
                await call("Page.navigate", url=url)
                value: Any = initial
                while time.monotonic() < deadline:
                    await asyncio.sleep(poll_s)
                    done, value = await step(call)
                    if done:
                        break
                return value if finish is None else await finish(call, value)

        return asyncio.run(drive())
    finally:
        proc.terminate()
        proc.wait(timeout=30)
