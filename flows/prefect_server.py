"""Start (or find) ONE real local Prefect server and point this process and the workers at it.

Without ``PREFECT_API_URL`` every process (each Dask worker included) runs its own temporary server over
the SQLite file in ``PREFECT_HOME``; they race for ports and lose task-run records. So the product uses one
``prefect server start`` subprocess on a free loopback port, waits for ``/api/health`` and hands its URL
on. A server already named by ``PREFECT_API_URL``, or one this module started earlier under the same
``PREFECT_HOME`` (recorded in ``edgerecon-server.json``), is reused.

Closed by default: the server listens on 127.0.0.1 whatever ``PREFECT_SERVER_API_HOST`` says (that
setting is for the operator's own ``edgerecon-prefect`` unit); ``EDGERECON_PREFECT_HOST`` opens it, and
only together with ``PREFECT_SERVER_API_AUTH_STRING`` (logged as a warning).

Shared, never pulled from under another run: every run that uses a server this module started holds a
lease (a file ``edgerecon-server.users/<pid>-<n>`` under ``PREFECT_HOME``); ``stop()`` drops this run's
lease and stops the server only when no lease of another live process is left: the last run out stops
it, whichever run started it (a run that leaves first logs that the server stays up). Leases, the start
and the stop are serialised by a ``flock`` on ``edgerecon-server.lock``; a run killed without ``stop()``
leaves a lease of a dead pid, which is ignored and removed. A server named by ``PREFECT_API_URL`` (the
operator's, e.g. the ``edgerecon-prefect`` unit) is never stopped.
"""

from __future__ import annotations

import contextlib
import fcntl
import itertools
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

from edgerecon.cluster.security import LOOPBACK, is_loopback
from edgerecon.flows.process import terminate
from edgerecon.tasks.errors import EdgereconError

logger = logging.getLogger(__name__)

STATE_FILE = "edgerecon-server.json"
LOCK_FILE = "edgerecon-server.lock"
USERS_DIR = "edgerecon-server.users"
HOST_ENV = "EDGERECON_PREFECT_HOST"
PROMOTIONAL_ENV = "PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT"  # off in the servers this module starts
_lease_ids = itertools.count()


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


class PrefectServerError(EdgereconError, RuntimeError):
    """The Prefect server cannot be started, or not the way it was asked for."""


@dataclass
class PrefectServer:
    """A reachable Prefect server: its API URL, UI URL, home, and the process if this module started it."""

    api_url: str
    home: Path
    process: subprocess.Popen | None = None
    log: Path | None = None
    found: str = "started"
    lease: Path | None = None
    extra: dict = field(default_factory=dict)

    @property
    def ui_url(self) -> str:
        return self.api_url.removesuffix("/api")

    def ui_page(self, path: str) -> str:
        """The UI's address of ``path`` (``runs/flow-run/<id>``, ``artifacts/key/<key>``): under the V2
        UI where the server serves it (its ``/ui-settings`` names ``v2_base_url``: Prefect 3.9 serves V2
        at ``/v2``, and V1 goes in 3.10), else under the V1 UI at the root. Asked once per server."""
        base = self.extra.get("ui_base")
        if base is None:
            base = self.ui_url
            try:
                with urllib.request.urlopen(f"{self.ui_url}/ui-settings", timeout=5) as resp:
                    v2 = json.load(resp).get("v2_base_url")
            except (OSError, ValueError):  # not up (any more), or not a Prefect UI: V1's addresses
                v2 = None
            if isinstance(v2, str) and v2.strip("/"):
                parts = urlsplit(self.ui_url)
                root = f"{parts.scheme}://{parts.netloc}"
                # behind a proxy that serves the UI under a path, V2 sits under that path too
                base = root + v2.rstrip("/") if not parts.path.strip("/") else self.ui_url + "/v2"
                self.extra["ui_base"] = base
        return f"{base}/{path.lstrip('/')}"

    def stop(self) -> bool:
        """Leave the server: drop this run's lease; the last run out stops it. Returns True when this
        call stopped the server.

        Stopped only when no other live run holds a lease and this module started the server under
        ``home`` (this process: its ``Popen``; an earlier run: the pid of ``edgerecon-server.json``, if
        that pid still runs ``prefect server start``). A server named by ``PREFECT_API_URL`` is never
        stopped here."""
        if self.lease is None:
            return False  # the operator's server (PREFECT_API_URL), or already left
        with _locked(self.home):
            self.lease.unlink(missing_ok=True)
            self.lease = None
            others = live_users(self.home)
            if others:
                logger.info(
                    "Prefect server %s left running: %d other run(s) use it (pids %s); the last "
                    "one out stops it",
                    self.api_url,
                    len(others),
                    ", ".join(map(str, sorted(others))),
                )
                return False
            flush_logs()
            if self.process is not None:
                terminate(self.process)
            else:
                state = _state(self.home)
                pid = state.get("pid")
                if (
                    state.get("api_url") != self.api_url
                    or not isinstance(pid, int)
                    or not _is_prefect_server(pid)
                ):
                    return False
                _kill(pid)
            (self.home / STATE_FILE).unlink(missing_ok=True)
            logger.info("Prefect server %s stopped (no other run uses it)", self.api_url)
            return True


def _kill(pid: int, timeout_s: float = 20.0) -> None:
    """SIGTERM the server ``pid`` started by an earlier run (not our child), then SIGKILL after a while."""
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while _pid_alive(pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    if _pid_alive(pid):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


def _is_prefect_server(pid: int) -> bool:
    """True when ``pid`` is alive and runs ``prefect server start`` (guards against a recycled pid)."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return False
    return (
        _pid_alive(pid)
        and b"server" in argv
        and b"start" in argv
        and any(a.endswith(b"prefect") for a in argv)
    )


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie (exited, not yet reaped) counts as gone.
    with contextlib.suppress(OSError):
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat.rpartition(")")[2].split()[0] != "Z"
    return True


def _state(home: Path) -> dict:
    with contextlib.suppress(ValueError, OSError):
        data = json.loads((home / STATE_FILE).read_text())
        if isinstance(data, dict):
            return data
    return {}


@contextlib.contextmanager
def _locked(home: Path) -> Iterator[None]:
    """Serialise starting, leasing and stopping among the runs under ``home``."""
    home.mkdir(parents=True, exist_ok=True)
    with open(home / LOCK_FILE, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def live_users(home: Path) -> set[int]:
    """Pids of the live runs holding a lease on the server under ``home``; stale leases are removed."""
    users = home / USERS_DIR
    pids = set()
    for lease in users.glob("*") if users.is_dir() else ():
        pid_s = lease.name.partition("-")[0]
        if pid_s.isdigit() and _pid_alive(int(pid_s)):
            pids.add(int(pid_s))
        else:
            lease.unlink(missing_ok=True)
    return pids


def _take_lease(home: Path) -> Path:
    users = home / USERS_DIR
    users.mkdir(parents=True, exist_ok=True)
    lease = users / f"{os.getpid()}-{next(_lease_ids)}"
    lease.write_text(f"{os.getpid()}\n")
    return lease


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


def server_host() -> str:
    """The interface the server this module starts listens on: 127.0.0.1 unless ``EDGERECON_PREFECT_HOST``
    names another, which needs ``PREFECT_SERVER_API_AUTH_STRING`` (Basic auth of every API call)."""
    host = os.environ.get(HOST_ENV, "").strip() or LOOPBACK
    loopback = is_loopback(host)
    if not loopback and not os.environ.get("PREFECT_SERVER_API_AUTH_STRING"):
        raise PrefectServerError(
            f"{HOST_ENV}={host} would open the Prefect API (which can trigger runs) to the network "
            "without authentication: set PREFECT_SERVER_API_AUTH_STRING (and PREFECT_API_AUTH_STRING on "
            f"clients), put it behind a TLS reverse proxy, or unset {HOST_ENV} (see infra/README.md)"
        )
    if not loopback:
        logger.warning(
            "Prefect server will listen on %s (%s), not loopback: reachable from the network, "
            "Basic auth from PREFECT_SERVER_API_AUTH_STRING",
            host,
            HOST_ENV,
        )
    return host


def server_command(port: int, host: str = LOOPBACK) -> list[str]:
    """The ``prefect server start`` command line this module runs."""
    return [_prefect_exe(), "server", "start", "--host", host, "--port", str(port)]


def server_settings(home: Path, port: int, host: str = LOOPBACK) -> dict[str, str]:
    """The settings a server this module starts runs with, on top of the inherited environment: its own
    home, host, port and the UI's API URL (without it the UI of a server on another port than 4200 asks
    127.0.0.1:4200 and shows nothing), no analytics, and the UI's promotional content off (the "Join the
    Community" modal over the run page, the upgrade banners; an operator's own setting wins)."""
    api_url = f"http://{LOOPBACK if host in ('0.0.0.0', '::') else host}:{port}/api"
    return {
        "PREFECT_HOME": str(home),
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "PREFECT_SERVER_API_HOST": host,
        "PREFECT_SERVER_API_PORT": str(port),
        "PREFECT_UI_API_URL": api_url,
        PROMOTIONAL_ENV: os.environ.get(PROMOTIONAL_ENV, "false"),
    }


def server_environment(home: Path, port: int, host: str = LOOPBACK) -> dict[str, str]:
    """The server process's environment: this one's with ``server_settings`` (an inherited
    ``PREFECT_SERVER_API_HOST`` never opens it) and without ``PREFECT_API_URL``."""
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update(server_settings(home, port, host))
    return env


def restart_command(home: Path, port: int, host: str = LOOPBACK) -> str:
    """The shell command that serves the same runs' UI again after the server stopped: the settings and
    the command line ``start_server`` used (same home, host and port, so printed links work again, and
    the UI's API URL, so the UI reaches its API)."""
    import shlex

    settings = " ".join(f"{k}={shlex.quote(v)}" for k, v in server_settings(home, port, host).items())
    return f"{settings} {shlex.join(server_command(port, host))}"


def start_server(home: Path, *, port: int | None = None, timeout_s: float = 120.0) -> PrefectServer:
    """Run ``prefect server start`` on 127.0.0.1:``port`` (free port if None; another interface only
    through ``EDGERECON_PREFECT_HOST``, see ``server_host``) with ``PREFECT_HOME=home``.

    Waits until ``/api/health`` answers; raises ``PrefectServerError`` with the server's log tail otherwise.
    The caller holds no lease: ``find_or_start`` takes one.
    """
    home.mkdir(parents=True, exist_ok=True)
    host = server_host()
    port = port or free_port()
    env = server_environment(home, port, host)
    api_url = env["PREFECT_UI_API_URL"]
    log = home / "edgerecon-server.log"
    with open(log, "ab") as fh:
        proc = subprocess.Popen(
            server_command(port, host), stdout=fh, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
    deadline = time.monotonic() + timeout_s
    while not healthy(api_url):
        if proc.poll() is not None or time.monotonic() > deadline:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            tail = log.read_text(errors="replace")[-2000:]
            raise PrefectServerError(
                f"prefect server on port {port} did not become healthy (rc={proc.poll()}); log {log}:\n{tail}"
            )
        time.sleep(0.5)
    (home / STATE_FILE).write_text(json.dumps({"api_url": api_url, "pid": proc.pid, "host": host}))
    logger.info("Prefect server up at %s (PREFECT_HOME=%s, pid %d)", api_url, home, proc.pid)
    return PrefectServer(api_url=api_url, home=home, process=proc, log=log)


def find_or_start(home: Path | None = None, *, timeout_s: float = 120.0) -> PrefectServer:
    """The healthy server of ``PREFECT_API_URL``, else one recorded under ``home``, else a new one.

    A server under ``home`` (found or started) comes with this run's lease: call ``stop()`` when done.
    """
    home = Path(home) if home is not None else prefect_home()
    env_url = os.environ.get("PREFECT_API_URL")
    if env_url and healthy(env_url):
        return PrefectServer(api_url=env_url, home=home, found="PREFECT_API_URL")
    with _locked(home):
        url = _state(home).get("api_url")
        if isinstance(url, str) and healthy(url):
            server = PrefectServer(api_url=url, home=home, found=str(home / STATE_FILE))
        else:
            server = start_server(home, timeout_s=timeout_s)
        server.lease = _take_lease(home)
    return server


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
