"""Two boxes that share no disk, for real (issue 25): two network namespaces on a veth pair, each box
with its own folders; on the head box `edgerecon cluster scheduler` (TLS), the DD worker and server-1,
and `edgerecon run` (its Prefect server with the auth string); on the second box `edgerecon cluster
worker --server server-2` in a mount namespace where the head's folder is an empty tmpfs, so it cannot
read the capture or write --out by path. The session runs across both boxes: every task reconstructed,
report.json complete, each cloud identical to a one-box reconstruction at the task's r, the second box's
tasks moved as data, no listener outside the namespaces' addresses, a client without the box
certificate refused. Then the same session through Prefect as an operator triggers it (`edgerecon serve`
on the head box, `prefect deployment run session/edgerecon --watch`) completes across both boxes too.
Skipped (with the reason) where network namespaces cannot be created."""

from __future__ import annotations

import contextlib
import datetime
import ipaddress
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
PY = sys.executable
CLI = [PY, "-c", "from edgerecon.flows.cli import main; main()"]
HEAD_IP, BOX_IP = "10.231.25.1", "10.231.25.2"
SECRET = "multihost-test-secret"


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@dataclass
class Boxes:
    head: str  # network namespace names
    box: str


class NoNamespaces(Exception):
    """Network namespaces (or the veth pair) cannot be made here; the message says why."""


@contextlib.contextmanager
def network_namespaces() -> Iterator[Boxes]:
    """Two network namespaces joined by a veth pair (HEAD_IP, BOX_IP), removed after."""
    if shutil.which("ip") is None or shutil.which("unshare") is None:
        raise NoNamespaces("needs iproute2's `ip` and util-linux's `unshare` (./run test installs iproute2)")
    tag = f"g{os.getpid()}"
    head, box = f"{tag}h", f"{tag}b"
    made = _ip("netns", "add", head)
    if made.returncode != 0:
        raise NoNamespaces(
            f"network namespaces cannot be created here (`ip netns add`: {made.stderr.strip()})"
        )
    try:
        steps = [
            ("netns", "add", box),
            ("link", "add", f"{tag}vh", "type", "veth", "peer", "name", f"{tag}vb"),
            ("link", "set", f"{tag}vh", "netns", head),
            ("link", "set", f"{tag}vb", "netns", box),
            ("-n", head, "addr", "add", f"{HEAD_IP}/24", "dev", f"{tag}vh"),
            ("-n", box, "addr", "add", f"{BOX_IP}/24", "dev", f"{tag}vb"),
            ("-n", head, "link", "set", f"{tag}vh", "up"),
            ("-n", box, "link", "set", f"{tag}vb", "up"),
            ("-n", head, "link", "set", "lo", "up"),
            ("-n", box, "link", "set", "lo", "up"),
        ]
        for step in steps:
            done = _ip(*step)
            if done.returncode != 0:
                raise NoNamespaces(
                    f"the veth pair cannot be set up here (`ip {' '.join(step)}`: {done.stderr.strip()})"
                )
        yield Boxes(head, box)
    finally:
        _ip("netns", "del", box)
        _ip("netns", "del", head)


@pytest.fixture(scope="module")
def boxes():
    try:
        with network_namespaces() as b:
            yield b
    except NoNamespaces as exc:
        pytest.skip(str(exc))


# ------------------------------------------------------------------------------------------ TLS files
def _tls(folder: Path, ca: tuple, ip: str) -> None:
    """ca.pem, node.pem (SAN: ``ip`` and 127.0.0.1), node.key (0600) of one box under ``folder``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    ca_key, ca_cert = ca
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    san = [x509.IPAddress(ipaddress.ip_address(a)) for a in (ip, "127.0.0.1")]
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ip)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(days=1))
        .not_valid_after(now + datetime.timedelta(days=2))
        .add_extension(x509.SubjectAlternativeName(san), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    folder.mkdir(parents=True, exist_ok=True)
    pem = serialization.Encoding.PEM
    (folder / "ca.pem").write_bytes(ca_cert.public_bytes(pem))
    (folder / "node.pem").write_bytes(cert.public_bytes(pem))
    keyfile = folder / "node.key"
    keyfile.write_bytes(
        key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    keyfile.chmod(0o600)


def _ca() -> tuple:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "edgerecon-ca")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(days=1))
        .not_valid_after(now + datetime.timedelta(days=2))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def inventory(port: int, profile: Path) -> str:
    """The one inventory every box holds (its [tls] paths relative to the file: each box's own)."""
    servers = "".join(
        f'\n[[servers]]\nname = "{name}"\naddress = "{ip}"\nthreads = 1\nmemory = "2GiB"\n'
        f'x_opt = 1\nx_max = 2\nprofile = "{profile}"\n'
        for name, ip in (("server-1", HEAD_IP), ("server-2", BOX_IP))
    )
    return (
        f'[scheduler]\naddress = "tls://{HEAD_IP}:{port}"\nport = {port}\n'
        '[tls]\nca_file = "tls/ca.pem"\ncert = "tls/node.pem"\nkey = "tls/node.key"\n'
        f'[dd]\nname = "dd"\naddress = "{HEAD_IP}"\nthreads = 1\nmemory = "1GiB"\n{servers}'
    )


# ------------------------------------------------------------------------------------------ processes
def _env(folder: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_API_URL", "EDGERECON_"))}
    (folder / "tmp").mkdir(parents=True, exist_ok=True)
    env.update(
        TMPDIR=str(folder / "tmp"),
        DASK_TEMPORARY_DIRECTORY=str(folder / "tmp"),
        PREFECT_HOME=str(folder / "prefect"),
        GLOG_minloglevel="2",
        PREFECT_SERVER_API_AUTH_STRING=SECRET,
        PREFECT_API_AUTH_STRING=SECRET,
    )
    return env


def _start(
    ns: str, folder: Path, args: list[str], hide: Path | None = None, cpus: str | None = None
) -> subprocess.Popen:
    """``args`` in network namespace ``ns``, cwd ``folder``; ``hide``: a folder made an empty tmpfs in
    the process's own mount namespace (that box has no such folder: its disk is its own); ``cpus``:
    the cores it may run on (``taskset -c``)."""
    pre = ["ip", "netns", "exec", ns, *(["taskset", "-c", cpus] if cpus else [])]
    if hide is not None:
        pre += ["unshare", "-m", "sh", "-c", 'mount -t tmpfs tmpfs "$0" && exec "$@"', str(hide)]
    return subprocess.Popen(
        [*pre, *args],
        cwd=folder,
        env=_env(folder),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _lines(proc: subprocess.Popen) -> queue.Queue:
    q: queue.Queue = queue.Queue()

    def read() -> None:
        assert proc.stdout is not None
        for line in iter(proc.stdout.readline, ""):
            q.put(line)
        q.put(None)

    threading.Thread(target=read, daemon=True).start()
    return q


def _wait_line(q: queue.Queue, prefix: str, timeout_s: float = 90) -> str:
    seen = []
    while True:
        try:
            line = q.get(timeout=timeout_s)
        except queue.Empty:
            line = None
        if line is None:
            raise AssertionError(f"no line {prefix!r}; got:\n{''.join(seen)[-3000:]}")
        if line.startswith(prefix):
            return line.strip()
        seen.append(line)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _listeners(ns: str) -> list[str]:
    """The local address of every listening TCP socket in namespace ``ns`` (any process)."""
    out = subprocess.run(
        ["ip", "netns", "exec", ns, "ss", "-ltnH"], capture_output=True, text=True, timeout=30
    )
    return [line.split()[3].rsplit(":", 1)[0].strip("[]") for line in out.stdout.splitlines() if line.strip()]


NO_CERT_PROBE = """
import socket, ssl, sys
ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT); ctx.check_hostname = False; ctx.verify_mode = ssl.CERT_NONE
with socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=10) as raw:
    try:
        with ctx.wrap_socket(raw) as s:
            s.sendall(b"\\0" * 8); print("refused" if s.recv(1) == b"" else "answered")
    except (ssl.SSLError, ConnectionResetError, BrokenPipeError):
        print("refused")
"""


def _deployment_run(ns: str, head: Path, manifest: Path, procs: list) -> subprocess.CompletedProcess:
    """``edgerecon serve`` on the head box (its own Prefect server, with the auth string), then the
    session run as an operator triggers it: ``prefect deployment run session/edgerecon --watch`` into
    ``head/out2``; returns that command's outcome once the flow run ended."""
    serve = _start(ns, head, [*CLI, "serve", "--inventory", "inventory.toml"])
    procs.append(serve)
    ui = _wait_line(_lines(serve), "Prefect server:", 180).split()[2]  # "Prefect server: URL (...)"
    env = {**_env(head), "PREFECT_API_URL": ui.rstrip("/") + "/api"}  # loopback of the head box
    prefect = ["ip", "netns", "exec", ns, str(Path(PY).parent / "prefect")]
    deadline = time.monotonic() + 180
    while True:  # the deployment is registered once `serve` is up
        look = [*prefect, "deployment", "inspect", "session/edgerecon"]
        if subprocess.run(look, cwd=head, env=env, capture_output=True, timeout=120).returncode == 0:
            break
        assert serve.poll() is None and time.monotonic() < deadline, "edgerecon serve did not deploy"
        time.sleep(1)
    params = {
        "session": str(manifest), "out": str(head / "out2"), "strategy": "baseline", "A": 0.6,
        "profile_servers": False, "profile_quality": False,
    }  # fmt: skip
    return subprocess.run(
        [*prefect, "deployment", "run", "session/edgerecon", "--params", json.dumps(params), "--watch",
         "--watch-timeout", "300"],
        cwd=head, env=env, capture_output=True, text=True, timeout=360,
    )  # fmt: skip


# ------------------------------------------------------------------------------------------ the test
def test_a_session_runs_on_two_boxes_with_their_own_disks(boxes, tmp_path):
    import open3d as o3d
    from edgerecon.flows.prefect_server import free_port
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.recon.reconstruct import RECON_PRESETS, preset_name, reconstruct_task
    from edgerecon.tasks.render.session import render_session

    head, box = tmp_path / "head", tmp_path / "box"
    manifest = render_session(
        "walk", head / "data" / "session", cameras=4, timestamps=4, width=480, height=270
    )
    ca = _ca()
    port = free_port()
    one = head / "profile.toml"  # both servers planned alike: the plan splits the tasks between them
    one.parent.mkdir(parents=True, exist_ok=True)
    prof = (REPO / "cluster" / "default_profiles.toml").read_text()
    i = prof.index('name = "server-1"')
    one.write_text("[[servers]]\n" + prof[i : prof.find("[[servers]]", i)])
    for folder, ip in ((head, HEAD_IP), (box, BOX_IP)):
        _tls(folder / "tls", ca, ip)
    (head / "inventory.toml").write_text(inventory(port, one))
    # The second box's copy of the inventory names the profile at its own path (its own disk).
    (box / "profile.toml").write_text(one.read_text())
    (box / "inventory.toml").write_text(inventory(port, box / "profile.toml"))

    procs: list[subprocess.Popen] = []
    try:
        sched = _start(boxes.head, head, [*CLI, "cluster", "scheduler", "--inventory", "inventory.toml"])
        procs.append(sched)
        assert _wait_line(_lines(sched), "scheduler at") == f"scheduler at tls://{HEAD_IP}:{port}"
        workers = [
            _start(
                boxes.head,
                head,
                [*CLI, "cluster", "worker", "--server", "dd", "--inventory", "inventory.toml"],
            ),
            _start(
                boxes.head,
                head,
                [*CLI, "cluster", "worker", "--server", "server-1", "--inventory", "inventory.toml"],
            ),
            _start(
                boxes.box,
                box,
                [*CLI, "cluster", "worker", "--server", "server-2", "--inventory", "inventory.toml"],
                hide=head,
            ),
        ]
        procs += workers
        for w, name in zip(workers, ("dd", "server-1", "server-2"), strict=True):
            _wait_line(_lines(w), f"worker {name}")
        run = subprocess.Popen(
            [
                "ip", "netns", "exec", boxes.head, *CLI, "run", str(manifest), "--out", str(head / "out"),
                "--inventory", str(head / "inventory.toml"), "--strategy", "baseline", "--A", "0.6",
                "--no-profile", "--direct", "--no-viewer",
            ],
            cwd=head, env=_env(head), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        procs.append(run)
        seen: dict[str, set[str]] = {boxes.head: set(), boxes.box: set()}
        deadline = time.monotonic() + 300
        while True:  # the listeners of both boxes while the session runs (its Prefect server included)
            assert time.monotonic() < deadline, "the session did not end within 300 s"
            try:
                output = run.communicate(timeout=2)[0]
                break
            except subprocess.TimeoutExpired:
                for ns in seen:
                    seen[ns].update(_listeners(ns))
        assert run.wait(timeout=240) == 0, output[-4000:]
        for ns in seen:
            seen[ns].update(_listeners(ns))
        # Every listener of either box on its own address or loopback, none on all interfaces.
        for ns, ip in ((boxes.head, HEAD_IP), (boxes.box, BOX_IP)):
            assert seen[ns] and seen[ns] <= {ip, "127.0.0.1"}, (ns, seen[ns])
        assert BOX_IP in seen[boxes.box]  # server-2 really listens on the second box
        probe = subprocess.run(
            ["ip", "netns", "exec", boxes.box, PY, "-c", NO_CERT_PROBE, HEAD_IP, str(port)],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert probe.stdout.strip() == "refused", probe.stdout + probe.stderr
        deployed = _deployment_run(boxes.head, head, manifest, procs)
    finally:
        for p in reversed(procs):
            _stop(p)
    # The same session triggered through Prefect (`edgerecon serve`, `prefect deployment run`).
    assert deployed.returncode == 0, deployed.stdout[-3000:] + deployed.stderr[-3000:]
    again = json.loads((head / "out2" / "report.json").read_text())
    assert again["complete"] is True and again["ended"] == "completed"
    assert sorted(t["timestamp"] for t in again["tasks"]) == [0, 1, 2, 3]
    assert all(t["status"] == "ok" for t in again["tasks"]), [t.get("reason") for t in again["tasks"]]
    assert any(t["server"] == "server-2" and t["storage"] == "own" for t in again["tasks"])

    report = json.loads((head / "out" / "report.json").read_text())
    assert report["complete"] is True and report["ended"] == "completed"
    tasks = report["tasks"]
    assert sorted(t["timestamp"] for t in tasks) == [0, 1, 2, 3]
    assert all(t["status"] == "ok" for t in tasks), [(t["timestamp"], t.get("reason")) for t in tasks]
    own = [t for t in tasks if t["server"] == "server-2"]
    assert own and all(t["storage"] == "own" and t["bytes_in"] > 0 and t["bytes_out"] > 0 for t in own)
    assert all("storage" not in t for t in tasks if t["server"] == "server-1")  # same box: read in place
    assert not list((box / "tmp").glob("**/edgerecon-own-*/tasks/*/*"))  # nothing left on box 2
    session = CaptureSession.open(manifest)
    for t in tasks:  # the cloud of the head's copy is the cloud one box makes at the task's r
        assert Path(t["cloud"]).is_relative_to(head / "out")
        config = RECON_PRESETS[preset_name(t["details"]["config_key"])]  # the run's preset
        mine = reconstruct_task(
            session, t["timestamp"], t["r"], tmp_path / "onebox", backend="cpu", config=config
        )
        a = np.asarray(o3d.io.read_point_cloud(t["cloud"]).points)
        b = np.asarray(o3d.io.read_point_cloud(mine.cloud).points)
        assert len(a) > 100 and np.array_equal(a, b), t["timestamp"]
