"""rerun's web viewer for a session's recording on this box (`edgerecon view OUT`, and the live viewer
of `run`/`demo`).

The viewer is rerun's own CLI binary (``rerun --serve-web``), started with an explicit ``--bind``
(rerun's default is 0.0.0.0; ours is loopback) and with its usage analytics off: rerun reads that
switch from ``$XDG_CONFIG_HOME/rerun/analytics.json`` (``"analytics_enabled": false``, the file
``rerun analytics disable`` writes), so the viewer process gets ``XDG_CONFIG_HOME`` pointing at a
private folder holding that file, and no ``FORCE_RERUN_ANALYTICS``. The logging side (rerun's Python
SDK in this process) sends no analytics. ``start_live_viewer`` is the same viewer for ``run``/``demo``.
"""

from __future__ import annotations

import atexit
import json
import logging
import os
import shutil
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

from edgerecon.cluster.security import LOOPBACK, is_loopback
from edgerecon.flows.process import terminate

log = logging.getLogger(__name__)

WEB_PORT = 9090  # rerun's own defaults
GRPC_PORT = 9876
SERVER_MEMORY_LIMIT = "1GiB"  # what the viewer server buffers for browsers that connect late


class ViewerError(RuntimeError):
    """The viewer process did not start: its exit status and the tail of its log."""

    def __init__(self, message: str, *, returncode: int | None = None, log_file: Path | None = None) -> None:
        self.returncode = returncode
        self.log_file = log_file
        tail = ""
        if log_file is not None and log_file.exists():
            tail = "\n" + "\n".join(log_file.read_text(errors="replace").splitlines()[-10:])
        super().__init__(f"{message} (returncode={returncode}, log={log_file}){tail}")


def check_bind(bind: str) -> None:
    """Warn when the viewer is to listen beyond this box (rerun has no authentication)."""
    if not is_loopback(bind):
        log.warning(
            "the viewer listens on %s: anyone on that network can open the session's recording "
            "(loopback, 127.0.0.1, keeps it on this box)",
            bind,
        )


def rerun_binary() -> Path:
    """The rerun CLI that the rerun-sdk wheel carries (the native binary, not the Python wrapper, so
    that stopping it stops the server)."""
    import rerun_cli

    path = Path(rerun_cli.__file__).parent / "rerun"
    if not path.is_file():
        raise ViewerError(f"rerun-sdk carries no viewer binary at {path}")
    return path


def analytics_off_env(config_home: Path, base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a viewer process with rerun's usage analytics off: ``config_home`` gets
    ``rerun/analytics.json`` with ``analytics_enabled: false`` and becomes its ``XDG_CONFIG_HOME``."""
    conf = config_home / "rerun" / "analytics.json"
    conf.parent.mkdir(parents=True, exist_ok=True)
    data = config_home / "data"
    # every field: rerun replaces a config it cannot parse with a fresh one, analytics on
    conf.write_text(
        json.dumps(
            {
                "analytics_enabled": False,
                "analytics_id": "edgerecon-offline",
                "metadata": {},
                "config_file_path": str(conf),
                "data_dir_path": str(data / "rerun" / "analytics"),
            }
        )
    )
    env = dict(os.environ if base is None else base)
    env.pop("FORCE_RERUN_ANALYTICS", None)
    env.update(XDG_CONFIG_HOME=str(config_home), XDG_DATA_HOME=str(data), TELEMETRY_ENABLED="false")
    return env


def free_port(bind: str) -> int:
    with socket.socket(socket.AF_INET6 if ":" in bind else socket.AF_INET) as s:
        s.bind((bind, 0))
        return int(s.getsockname()[1])


def viewer_url(host: str, web_port: int, grpc_port: int) -> str:
    """The page that opens the viewer on the recording the gRPC server holds."""
    name = f"[{host}]" if ":" in host else host
    return f"http://{name}:{web_port}/?url={quote(f'rerun+http://{name}:{grpc_port}/proxy', safe='')}"


def wait_listening(host: str, port: int, timeout_s: float, alive: Callable[[], bool]) -> bool:
    """Whether a TCP connection to ``host:port`` opens within ``timeout_s`` while ``alive()``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and alive():
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.1)
    return False


def start_live_viewer(
    out_dir: str | Path,
    *,
    bind: str = LOOPBACK,
    port: int = WEB_PORT,
    grpc_port: int = GRPC_PORT,
    follow: bool = True,
    session_starting: bool = False,
    options: Any = None,
    poll_s: float = 2.0,
    startup_timeout_s: float = 60.0,
) -> tuple[str, Callable[[], None]]:
    """Serve the web viewer for OUT on ``bind`` (``port`` for the page, ``grpc_port`` for the data; 0
    picks a free one). With ``follow``, a thread logs OUT as it grows (``tasks.recording.follow``,
    which also keeps ``OUT/viewer/session.rrd`` current) and streams it to the viewer until the report
    says complete; OUT need not exist yet. Without ``follow``, or when OUT's report is already complete,
    the viewer serves ``session.rrd`` (built unless up to date). ``session_starting``: a session is
    about to (re)start in OUT, so an existing report.json is an earlier run's and is ignored until
    rewritten (what ``run``/``demo`` pass). ``options``: a ``tasks.recording.RecordingOptions``.
    Returns (the page's URL, ``stop()``); ``stop`` ends the thread and the viewer process and may be
    called more than once. Raises ViewerError when the viewer does not start."""
    from edgerecon.tasks.recording import RecordingOptions, build_recording, recording_path

    started_ns = time.time_ns()
    out = Path(out_dir)
    if not follow and not out.is_dir():
        raise FileNotFoundError(f"no output folder {out}")
    if follow and not session_starting and _complete(out):
        follow = False  # nothing will change: serve the file (kept if already built from this report)
    check_bind(bind)
    port = port or free_port(bind)
    grpc_port = grpc_port or free_port(bind)
    options = options or RecordingOptions()
    viewer_dir = recording_path(out).parent
    viewer_dir.mkdir(parents=True, exist_ok=True)
    binary = rerun_binary()
    recording = None if follow else build_recording(out, options)
    args = _viewer_args(binary, recording, bind, port, grpc_port)
    viewer = _Viewer.launch(args, viewer_dir / "rerun-viewer.log")
    atexit.register(viewer.stop)  # a caller that exits without stop() leaves no viewer behind
    local = LOOPBACK if bind in ("0.0.0.0", "::", "") or is_loopback(bind) else bind
    viewer.ensure_listening(local, port, startup_timeout_s)
    if follow:
        grpc_url = f"rerun+http://{local}:{grpc_port}/proxy"
        viewer.follow(out, options, grpc_url, poll_s, started_ns if session_starting else None)
    host = socket.gethostname() if bind in ("0.0.0.0", "::", "") else bind
    return viewer_url(host, port, grpc_port), viewer.stop


def _viewer_args(binary: Path, recording: Path | None, bind: str, port: int, grpc_port: int) -> list[str]:
    """rerun's command line for the web viewer on ``bind``: serving the ``recording`` file, or fed over
    gRPC when None."""
    return [
        str(binary),
        *([] if recording is None else [str(recording)]),
        "--serve-web",
        "--bind",
        bind,
        "--web-viewer-port",
        str(port),
        "--port",
        str(grpc_port),
        "--server-memory-limit",
        SERVER_MEMORY_LIMIT,
        "--hide-welcome-screen",
    ]


@dataclass
class _Viewer:
    """A started viewer process, its private config folder and log, and (with follow) the thread that
    streams OUT to it."""

    proc: subprocess.Popen
    config_home: Path
    log_file: Path
    stop_event: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None

    @classmethod
    def launch(cls, args: list[str], log_file: Path) -> _Viewer:
        """The viewer process of ``args``, its usage analytics off (``analytics_off_env`` on a private
        config folder), its output in ``log_file``."""
        config_home = Path(tempfile.mkdtemp(prefix="edgerecon-rerun-"))
        with open(log_file, "wb") as fh:
            proc = subprocess.Popen(
                args,
                env=analytics_off_env(config_home),
                stdin=subprocess.DEVNULL,
                stdout=fh,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        return cls(proc, config_home, log_file)

    def stop(self) -> None:
        """End the following thread and the viewer process; may be called more than once."""
        self.stop_event.set()
        if self.thread is not None:
            self.thread.join(timeout=60)
        terminate(self.proc, timeout_s=10, kill_timeout_s=None)
        shutil.rmtree(self.config_home, ignore_errors=True)

    def ensure_listening(self, host: str, port: int, timeout_s: float) -> None:
        """Return once the viewer listens on ``host:port``; else stop it and raise ViewerError."""
        if not wait_listening(host, port, timeout_s, lambda: self.proc.poll() is None):
            self.stop()
            raise ViewerError(
                f"the rerun viewer did not listen on {host}:{port}",
                returncode=self.proc.returncode,
                log_file=self.log_file,
            )

    def follow(
        self, out: Path, options: Any, grpc_url: str, poll_s: float, newer_than_ns: int | None
    ) -> None:
        """Start the thread that logs OUT as it grows (``tasks.recording.follow``) and streams it to the
        viewer at ``grpc_url`` until the report says complete or ``stop()``."""
        from edgerecon.tasks.recording import follow as follow_out

        def run() -> None:
            try:
                follow_out(
                    out,
                    options,
                    grpc_url=grpc_url,
                    poll_s=poll_s,
                    stop=self.stop_event,
                    newer_than_ns=newer_than_ns,
                )
            except Exception:  # the viewer keeps what it has; the session must not notice
                log.exception("following %s for the viewer failed", out)

        self.thread = threading.Thread(target=run, name=f"viewer-follow:{out.name}", daemon=True)
        self.thread.start()


def _complete(out: Path) -> bool:
    try:
        rep = json.loads((out / "report.json").read_text())
        return bool(rep.get("complete") or rep.get("ended") == "cancelled")  # a cancelled run is over too
    except (OSError, ValueError):
        return False
