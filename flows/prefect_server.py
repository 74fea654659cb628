"""Start (or find) ONE real local Prefect server and point this process and the workers at it.

Without ``PREFECT_API_URL`` every process (each Dask worker included) runs its own temporary server over
the SQLite file in ``PREFECT_HOME``; they race for ports and lose task-run records. So the product uses one
``prefect server start`` subprocess on a free loopback port, waits for ``/api/health`` and hands its URL
on. A server already named by ``PREFECT_API_URL``, or one this module started earlier under the same
``PREFECT_HOME`` (recorded in ``edgerecon-server.json``), is reused.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

logger = logging.getLogger(__name__)

STATE_FILE = "edgerecon-server.json"


def prefect_home() -> Path:
    """``PREFECT_HOME`` from the environment, else Prefect's own default ``~/.prefect``."""
    return Path(os.environ.get("PREFECT_HOME") or Path.home() / ".prefect").expanduser()


def healthy(api_url: str, timeout_s: float = 2.0) -> bool:
    """True when ``GET <api_url>/health`` answers ``true``."""
    try:
        with urllib.request.urlopen(api_url.rstrip("/") + "/health", timeout=timeout_s) as r:
            return r.status == 200 and r.read().strip() == b"true"
    except (OSError, ValueError):
        return False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class PrefectServer:
    """A reachable Prefect server: its API URL, UI URL, home, and the process if this module started it."""

    api_url: str
    home: Path
    process: subprocess.Popen | None = None
    log: Path | None = None
    found: str = "started"
    extra: dict = field(default_factory=dict)

    @property
    def ui_url(self) -> str:
        return self.api_url.removesuffix("/api")

    def stop(self) -> None:
        """Stop the server if this process started it (the runs stay in ``home``'s database)."""
        if self.process is None or self.process.poll() is not None:
            return
        flush_logs()
        self.process.terminate()
        try:
            self.process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(timeout=10)
        (self.home / STATE_FILE).unlink(missing_ok=True)


def flush_logs(timeout_s: float = 10.0) -> None:
    """Send the run logs and events Prefect still buffers, before the server they go to stops (else
    their workers retry against a closed port at exit)."""
    with contextlib.suppress(Exception):
        from prefect.logging.handlers import APILogWorker

        APILogWorker.drain_all(timeout=timeout_s)
    with contextlib.suppress(Exception):
        from prefect.events.worker import EventsWorker

        EventsWorker.drain_all(timeout=timeout_s)


def _prefect_exe() -> str:
    exe = Path(sys.executable).with_name("prefect")
    return str(exe) if exe.exists() else (shutil.which("prefect") or "prefect")


def start_server(home: Path, *, port: int | None = None, timeout_s: float = 120.0) -> PrefectServer:
    """Run ``prefect server start`` on 127.0.0.1:``port`` (free port if None) with ``PREFECT_HOME=home``.

    Waits until ``/api/health`` answers; raises RuntimeError with the server's log tail otherwise.
    """
    home.mkdir(parents=True, exist_ok=True)
    port = port or free_port()
    api_url = f"http://127.0.0.1:{port}/api"
    log = home / "edgerecon-server.log"
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update(PREFECT_HOME=str(home), PREFECT_SERVER_ANALYTICS_ENABLED="false",
               PREFECT_SERVER_API_HOST="127.0.0.1", PREFECT_SERVER_API_PORT=str(port),
               PREFECT_UI_API_URL=api_url)
    with open(log, "ab") as fh:
        cmd = [_prefect_exe(), "server", "start", "--host", "127.0.0.1", "--port", str(port)]
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    deadline = time.monotonic() + timeout_s
    while not healthy(api_url):
        if proc.poll() is not None or time.monotonic() > deadline:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            tail = log.read_text(errors="replace")[-2000:]
            raise RuntimeError(f"prefect server on port {port} did not become healthy "
                               f"(rc={proc.poll()}); log {log}:\n{tail}")
        time.sleep(0.5)
    (home / STATE_FILE).write_text(json.dumps({"api_url": api_url, "pid": proc.pid}))
    logger.info("Prefect server up at %s (PREFECT_HOME=%s, pid %d)", api_url, home, proc.pid)
    return PrefectServer(api_url=api_url, home=home, process=proc, log=log)


def find_or_start(home: Path | None = None, *, timeout_s: float = 120.0) -> PrefectServer:
    """The healthy server of ``PREFECT_API_URL``, else one recorded under ``home``, else a new one."""
    home = Path(home) if home is not None else prefect_home()
    env_url = os.environ.get("PREFECT_API_URL")
    if env_url and healthy(env_url):
        return PrefectServer(api_url=env_url, home=home, found="PREFECT_API_URL")
    state = home / STATE_FILE
    if state.exists():
        with contextlib.suppress(ValueError, KeyError, OSError):
            url = json.loads(state.read_text())["api_url"]
            if healthy(url):
                return PrefectServer(api_url=url, home=home, found=str(state))
    return start_server(home, timeout_s=timeout_s)


@contextlib.contextmanager
def use_server(server: PrefectServer) -> Iterator[PrefectServer]:
    """Point this process (environment and Prefect's settings) at ``server`` for the block."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    old = os.environ.get("PREFECT_API_URL")
    os.environ["PREFECT_API_URL"] = server.api_url
    try:
        with temporary_settings(updates={PREFECT_API_URL: server.api_url}):
            yield server
    finally:
        if old is None:
            os.environ.pop("PREFECT_API_URL", None)
        else:
            os.environ["PREFECT_API_URL"] = old
