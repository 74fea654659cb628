"""Closed by default, proven on this machine alone: every listener the product starts is read back from
its own socket and must be on 127.0.0.1; a TLS scheduler refuses clients without the box's certificates
(connections go to loopback only); plain tcp:// on a network address is refused by validation alone (no
traffic is ever sent anywhere but loopback); the session flow's caller-chosen parameters are checked;
the Prefect server the product starts listens on loopback and is never stopped under another run."""

from __future__ import annotations

import datetime
import math
import os
import signal
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import psutil
import pytest
from edgerecon.cluster import security
from edgerecon.cluster.inventory import Inventory, InventoryError, load_inventory, parse_inventory
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

CLI = [sys.executable, "-c", "from edgerecon.flows.cli import main; main()"]


def listening(pids: list[int]) -> list[tuple[int, str, int]]:
    """(pid, ip, port) of every TCP socket in LISTEN state of ``pids``, read from the sockets."""
    out = []
    for pid in pids:
        for c in psutil.Process(pid).net_connections(kind="inet"):
            if c.status == psutil.CONN_LISTEN:
                out.append((pid, c.laddr.ip, c.laddr.port))
    return out


def tree(pid: int) -> list[int]:
    return [pid, *(p.pid for p in psutil.Process(pid).children(recursive=True))]


def assert_loopback(socks: list[tuple[int, str, int]]) -> None:
    assert socks, "no listening socket found"
    assert all(ip == "127.0.0.1" for _, ip, _ in socks), socks


# ------------------------------------------------------------------------------------------ addresses


@pytest.mark.parametrize(
    "host, loop",
    [
        ("127.0.0.1", True),
        ("127.3.4.5", True),
        ("localhost", True),
        ("::1", True),
        ("[::1]", True),
        ("0.0.0.0", False),
        ("10.0.0.1", False),
        ("head.local", False),
        ("::", False),
    ],
)
def test_loopback_is_read_from_the_literal_without_resolving(host, loop):
    assert security.is_loopback(host) is loop


def test_plain_tcp_on_a_network_address_is_refused_unless_allowed():
    assert security.check_address("tcp://127.0.0.1:8786") == "tcp://127.0.0.1:8786"
    assert security.check_address("tls://10.0.0.1:8786") == "tls://10.0.0.1:8786"
    for addr in ("tcp://10.0.0.1:8786", "10.0.0.1:8786", "tcp://[fe80::1]:8786", "tcp://head:8786"):
        with pytest.raises(security.InsecureAddressError, match="allow_insecure") as exc:
            security.check_address(addr)
        assert exc.value.address == addr
    assert security.check_address("tcp://10.0.0.1:8786", allow_insecure=True) == "tcp://10.0.0.1:8786"
    with pytest.raises(security.InsecureAddressError, match="scheme 'ucx'"):
        security.check_address("ucx://10.0.0.1:8786")
    with pytest.raises(security.InsecureAddressError, match=r"listen on 127\.0\.0\.1"):
        security.check_listen_host("0.0.0.0", tls=False)
    assert security.check_listen_host("0.0.0.0", tls=True) == "0.0.0.0"


def test_flow_parameters_a_stranger_chooses_are_checked(tmp_path, monkeypatch):
    monkeypatch.delenv(security.ALLOW_INSECURE_ENV, raising=False)
    monkeypatch.delenv(security.OUT_ROOT_ENV, raising=False)
    out = tmp_path / "root" / "run"
    # No root configured: any folder; loopback and (with the inventory's TLS) tls:// schedulers.
    assert security.check_flow_parameters(scheduler=None, out=out, tls=False) == out.resolve()
    security.check_flow_parameters(scheduler="tcp://127.0.0.1:8786", out=out, tls=False)
    security.check_flow_parameters(scheduler="tls://10.0.0.9:8786", out=out, tls=True)
    with pytest.raises(security.InsecureAddressError, match="flow parameter scheduler"):
        security.check_flow_parameters(scheduler="tcp://203.0.113.7:8786", out=out, tls=False)
    with pytest.raises(security.InsecureAddressError, match="no \\[tls\\]"):
        security.check_flow_parameters(scheduler="tls://203.0.113.7:8786", out=out, tls=False)
    monkeypatch.setenv(security.ALLOW_INSECURE_ENV, "1")
    security.check_flow_parameters(scheduler="tcp://10.0.0.9:8786", out=out, tls=False)
    # With an output root: inside it only, after resolving .. and symbolic links.
    root = tmp_path / "root"
    root.mkdir()
    monkeypatch.setenv(security.OUT_ROOT_ENV, str(root))
    assert security.check_flow_parameters(scheduler=None, out=root / "a" / "b", tls=False) == root / "a" / "b"
    (root / "escape").symlink_to(tmp_path)
    for bad in (tmp_path / "elsewhere", root / ".." / "elsewhere", root / "escape" / "x", Path("/etc")):
        with pytest.raises(security.InsecureAddressError, match=security.OUT_ROOT_ENV):
            security.check_flow_parameters(scheduler=None, out=bad, tls=False)


# ------------------------------------------------------------------------------------------ inventory


def write_inventory(path: Path, scheduler: str, tls: Path | None = None, extra: str = "") -> Path:
    prof = Path(__file__).resolve().parents[2] / "cluster" / "default_profiles.toml"
    tls_table = (
        f'[tls]\nca_file = "{tls / "ca.pem"}"\ncert = "{tls / "node.pem"}"\nkey = "{tls / "node.key"}"\n'
        if tls
        else ""
    )
    path.write_text(
        f'[scheduler]\naddress = "{scheduler}"\n{extra}\n{tls_table}'
        f'[dd]\nname = "dd"\nthreads = 1\nmemory = "1GiB"\n'
        f'[[servers]]\nname = "server-1"\nprofile = "{prof}"\n'
    )
    return path


def test_a_plain_tcp_inventory_on_a_network_address_is_refused_unless_it_allows_it(tmp_path):
    inv = write_inventory(tmp_path / "inv.toml", "tcp://10.0.0.1:8786")
    with pytest.raises(InventoryError, match="allow_insecure") as exc:
        load_inventory(inv)
    assert exc.value.file == str(inv) and exc.value.field == "scheduler.address"
    assert load_inventory(inv, allow_insecure=True).allow_insecure
    write_inventory(inv, "tcp://10.0.0.1:8786", extra="allow_insecure = true")
    assert load_inventory(inv).scheduler_address == "tcp://10.0.0.1:8786"
    assert load_inventory(write_inventory(inv, "tcp://127.0.0.1:8786")).scheduler_address.startswith(
        "tcp://127"
    )
    with pytest.raises(InventoryError, match="no \\[tls\\] table"):
        load_inventory(write_inventory(inv, "tls://10.0.0.1:8786"))


def test_scheduler_listens_where_the_inventory_says_and_its_dashboard_on_loopback(tmp_path):
    """The arguments `cluster scheduler` binds with (no socket opened here): no --host gives the
    inventory address's host or loopback, never 0.0.0.0; the dashboard stays on 127.0.0.1."""
    from edgerecon.cluster.serve import scheduler_kwargs, worker_host, worker_options

    local = load_inventory(write_inventory(tmp_path / "local.toml", "local"))
    kw = scheduler_kwargs(local, dashboard=True)
    assert kw["host"] == "127.0.0.1" and kw["dashboard_address"] == "127.0.0.1:8787"
    assert scheduler_kwargs(local)["dashboard_address"] == "127.0.0.1:0"  # routes only, still loopback
    tls = _tls_files(tmp_path / "tls", "edge-ca")
    remote = load_inventory(write_inventory(tmp_path / "tls.toml", "tls://10.0.0.1:8786", tls=tls))
    assert scheduler_kwargs(remote)["host"] == "10.0.0.1" and scheduler_kwargs(remote)["protocol"] == "tls"
    assert scheduler_kwargs(remote, host="0.0.0.0")["host"] == "0.0.0.0"  # the operator opens it, logged
    assert worker_host(local, "tcp://127.0.0.1:8786") == "127.0.0.1"
    assert worker_options(remote, "dd")["dashboard_address"] == "127.0.0.1:0"


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


def test_cli_answers_a_bad_inventory_or_an_open_listener_with_rc_2_and_no_traffic(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[servers]]\nname = 3\nprofile = "p.toml"\n')
    r = run_cli("cluster", "scheduler", "--inventory", str(bad))
    assert r.returncode == 2, r.stderr
    assert str(bad) in r.stderr and "servers[0].name" in r.stderr and "Traceback" not in r.stderr
    # Refused by validation before any socket: a tcp:// scheduler on the network, and a plain listener on
    # every interface.
    tcp = write_inventory(tmp_path / "tcp.toml", "tcp://10.0.0.1:8786")
    r = run_cli("cluster", "worker", "--server", "dd", "--inventory", str(tcp))
    assert r.returncode == 2 and "allow_insecure" in r.stderr and "Traceback" not in r.stderr, r.stderr
    local = write_inventory(tmp_path / "local.toml", "local")
    r = run_cli("cluster", "scheduler", "--inventory", str(local), "--host", "0.0.0.0")
    assert r.returncode == 2 and "--allow-insecure" in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = run_cli(
        "cluster",
        "worker",
        "--server",
        "dd",
        "--inventory",
        str(local),
        "--scheduler",
        "tcp://198.51.100.1:8786",
    )
    assert r.returncode == 2 and "198.51.100.1" in r.stderr, r.stderr


def _fields_hold(inv: Inventory) -> None:
    """What a loaded inventory guarantees to the code that uses it."""
    names = [s.name for s in inv.servers]
    assert names and len(set(names)) == len(names) and inv.dd.name not in names
    for s in inv.servers:
        assert 1 <= s.x_opt <= s.x_max and s.threads >= 1 and s.memory > 0
        assert math.isfinite(s.slowdown) and s.slowdown >= 1 and len(s.profile.h) == 3
        assert s.resources == {f"recon-{s.name}": float(s.x_max)}
    assert inv.dd.threads >= 1 and inv.dd.memory > 0 and 0 <= inv.scheduler_port <= 65535
    if not inv.is_local:
        scheme, host, _ = security.split_address(inv.scheduler_address)
        assert (scheme == "tls") == (inv.tls is not None)
        assert scheme == "tls" or security.is_loopback(host) or inv.allow_insecure


toml_scalar = st.one_of(
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(),
    st.text(max_size=12),
    st.sampled_from(
        [
            "local",
            "tcp://10.0.0.1:8786",
            "tls://127.0.0.1:1",
            "2GiB",
            "-1GiB",
            "1e400GiB",
            "server-1",
            "dd",
            "bad name",
            "default_profiles.toml",
            "missing.toml",
            "/",
            "a\x00b",
        ]
    ),
    st.datetimes(timezones=st.just(datetime.UTC)),
)
toml_value = st.recursive(
    toml_scalar,
    lambda v: st.lists(v, max_size=3) | st.dictionaries(st.text(max_size=8), v, max_size=3),
    max_leaves=8,
)
KEYS = {
    "scheduler": ["address", "port", "allow_insecure", "dashboard"],
    "tls": ["ca_file", "cert", "key"],
    "dd": ["name", "address", "threads", "memory"],
    "servers": ["name", "address", "threads", "memory", "gpu", "x_opt", "x_max", "profile", "slowdown"],
}
CLUSTER_DIR = Path(__file__).resolve().parents[2] / "cluster"
# More examples for a longer fuzz (the tests keep it small): EDGERECON_HYPOTHESIS_EXAMPLES=1000.
FUZZ = int(os.environ.get("EDGERECON_HYPOTHESIS_EXAMPLES") or 0)
DEFAULT = tomllib.loads((CLUSTER_DIR / "default_inventory.toml").read_text())


def _parses_or_says_why(data: object, base: Path = CLUSTER_DIR) -> None:
    try:
        inv = parse_inventory(data, base, "inv.toml")  # type: ignore[arg-type]
    except InventoryError as exc:
        assert exc.file == "inv.toml" or exc.file is None or "profile" in str(exc), exc
        return
    _fields_hold(inv)


@settings(max_examples=FUZZ or 150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_inventory_mutated_anywhere_loads_or_raises_inventory_error(data):
    inv = {k: (list(map(dict, v)) if isinstance(v, list) else dict(v)) for k, v in DEFAULT.items()}
    for _ in range(data.draw(st.integers(1, 3))):
        section = data.draw(st.sampled_from([*KEYS, "(top)"]))
        if section == "(top)":
            inv[data.draw(st.sampled_from([*KEYS, "x"]))] = data.draw(toml_value)
            continue
        table = inv.setdefault(section, [{}] if section == "servers" else {})
        if isinstance(table, list):
            table = table[data.draw(st.integers(0, len(table) - 1))] if table else {}
        if not isinstance(table, dict):
            continue
        key = data.draw(st.sampled_from(KEYS[section]))
        if data.draw(st.booleans()):
            table.pop(key, None)
        else:
            table[key] = data.draw(toml_value)
    _parses_or_says_why(inv)


@settings(max_examples=FUZZ or 100, deadline=None)
@given(st.dictionaries(st.sampled_from([*KEYS, "other"]), toml_value, max_size=4))
def test_any_toml_document_loads_or_raises_inventory_error(doc):
    _parses_or_says_why(doc)


@settings(max_examples=FUZZ or 60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
def test_any_file_loads_or_raises_inventory_error(tmp_path, raw):
    p = tmp_path / "inv.toml"
    p.write_bytes(raw)
    try:
        inv = load_inventory(p)
    except InventoryError as exc:
        assert exc.file == str(p)
        return
    _fields_hold(inv)


# ------------------------------------------------------------------------------------------ embedded cluster


def test_embedded_cluster_listens_on_loopback_only():
    """Scheduler, its HTTP server, every Nanny and every worker (comm and HTTP): all on 127.0.0.1. Before
    the fix each worker process listened on 0.0.0.0 and ::."""
    from distributed import Client
    from edgerecon.cluster.local import local_cluster

    inv = load_inventory()
    with local_cluster(inv, only=["server-2", "dd"]) as cluster, Client(cluster) as client:
        client.wait_for_workers(2, timeout=120)
        sched = cluster.scheduler
        assert sched.listeners[0].listen_address.startswith("tcp://127.0.0.1:")
        info = client.scheduler_info()["workers"]
        assert all(a.startswith("tcp://127.0.0.1:") for a in info)
        assert all(w["nanny"].startswith("tcp://127.0.0.1:") for w in info.values())
        worker_pids = list(client.run(os.getpid).values())
        socks = listening([os.getpid(), *worker_pids])
        assert_loopback(socks)
        ports = {port for _, _, port in socks}
        assert sched.port in ports and {int(a.rsplit(":", 1)[1]) for a in info} <= ports


# ------------------------------------------------------------------------------------------ TLS (loopback)


def _ca(tmp: Path, name: str) -> tuple[object, object]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(days=1))
        .not_valid_after(now + datetime.timedelta(days=2))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _tls_files(tmp: Path, ca_name: str) -> Path:
    """ca.pem, node.pem, node.key (EC P-256, SAN 127.0.0.1 and localhost) under ``tmp``; returns ``tmp``."""
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    ca_key, ca_cert = _ca(tmp, ca_name)
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "node")]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())  # type: ignore[attr-defined]
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(days=1))
        .not_valid_after(now + datetime.timedelta(days=2))
        .add_extension(
            x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
            ),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )  # type: ignore[arg-type]
    tmp.mkdir(parents=True, exist_ok=True)
    pem = serialization.Encoding.PEM
    (tmp / "ca.pem").write_bytes(ca_cert.public_bytes(pem))  # type: ignore[attr-defined]
    (tmp / "node.pem").write_bytes(cert.public_bytes(pem))
    (tmp / "node.key").write_bytes(
        key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    return tmp


def _raw_tls_without_certificate_is_refused(port: int) -> bool:
    """A bare TLS client on loopback that verifies nothing and sends no certificate: the server must end
    the connection (an alert or a reset), not wait for distributed's handshake."""
    import socket
    import ssl

    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
    with socket.create_connection(("127.0.0.1", port), timeout=10) as raw:
        try:
            with ctx.wrap_socket(raw) as tls_sock:
                tls_sock.sendall(b"\0" * 8)
                return tls_sock.recv(1) == b""
        except (ssl.SSLError, ConnectionResetError, BrokenPipeError):
            return True
        except TimeoutError:
            return False


def _wait_line(proc: subprocess.Popen, prefix: str, timeout_s: float = 120) -> str:
    """The first line of ``proc``'s output that starts with ``prefix`` (a reader thread: no busy wait)."""
    import queue
    import threading

    lines: queue.Queue[str] = queue.Queue()

    def read() -> None:
        assert proc.stdout is not None
        for line in iter(proc.stdout.readline, ""):
            lines.put(line)
            if line.startswith(prefix):
                return
        lines.put("")

    seen: list[str] = []
    threading.Thread(target=read, daemon=True).start()
    while True:
        try:
            line = lines.get(timeout=timeout_s)
        except queue.Empty:
            break
        if line.startswith(prefix) and line:
            return line.strip()
        if not line:
            break
        seen.append(line)
    raise AssertionError(
        f"no line {prefix!r} from {proc.args} (rc={proc.poll()}); got:\n{''.join(seen)[-2000:]}"
    )


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def test_tls_cluster_commands_listen_on_loopback_and_refuse_clients_without_the_box_certificates(tmp_path):
    """`edgerecon cluster scheduler` and `worker` on a loopback TLS inventory with no --host: every socket
    of both on 127.0.0.1. Over loopback, a client without certificates, one over tcp://, and one with a
    certificate of another CA are refused; one with the box's certificates runs code (the control)."""
    import asyncio

    from distributed import Client
    from distributed.security import Security
    from edgerecon.flows.prefect_server import free_port

    tls = _tls_files(tmp_path / "tls", "edge-ca")
    other = _tls_files(tmp_path / "other", "stranger-ca")
    port = free_port()
    address = f"tls://127.0.0.1:{port}"
    inv_path = write_inventory(tmp_path / "inv.toml", address, tls=tls, extra=f"port = {port}")
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    sched = subprocess.Popen(
        [*CLI, "cluster", "scheduler", "--inventory", str(inv_path)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    worker = None
    try:
        assert _wait_line(sched, "scheduler at") == f"scheduler at {address}"
        worker = subprocess.Popen(
            [*CLI, "cluster", "worker", "--server", "dd", "--inventory", str(inv_path)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        _wait_line(worker, "worker dd")
        inv = load_inventory(inv_path)
        with Client(address, security=inv.security(), timeout="60s") as client:
            client.wait_for_workers(1, timeout=120)
            info = client.scheduler_info()["workers"]
            assert all(a.startswith("tls://127.0.0.1:") for a in info)
            pids = set(client.run(os.getpid).values())
            assert pids <= set(tree(worker.pid))
        assert_loopback(listening(tree(sched.pid)))
        assert_loopback(listening(tree(worker.pid)))

        def refused(addr: str, sec: Security) -> None:
            async def attempt() -> None:
                async with Client(addr, security=sec, timeout="5s", asynchronous=True) as c:
                    await c.run(os.getpid)

            with pytest.raises(OSError):  # CommClosedError, FatalCommClosedError, TimeoutError
                asyncio.run(attempt())

        # distributed cannot even build a TLS client without a certificate; a bare TLS client shows the
        # server's side: no client certificate, no connection (mutual TLS).
        assert _raw_tls_without_certificate_is_refused(port)
        refused(f"tcp://127.0.0.1:{port}", Security())  # plain tcp:// to the TLS port
        refused(
            address,
            Security(
                tls_ca_file=str(other / "ca.pem"),
                tls_client_cert=str(other / "node.pem"),
                tls_client_key=str(other / "node.key"),
                require_encryption=True,
            ),
        )
    finally:
        for p in (worker, sched):
            if p is not None:
                _stop(p)


# ------------------------------------------------------------------------------------------ Prefect server


def test_product_prefect_server_command_and_settings_are_loopback_even_under_an_open_env(monkeypatch):
    from edgerecon.flows import prefect_server as ps

    monkeypatch.setenv("PREFECT_SERVER_API_HOST", "0.0.0.0")  # the operator unit's setting leaks in
    monkeypatch.delenv(ps.HOST_ENV, raising=False)
    assert ps.server_host() == "127.0.0.1"
    assert ps.server_command(4321)[-4:] == ["--host", "127.0.0.1", "--port", "4321"]
    env = ps.server_environment(Path("/tmp/h"), 4321)
    assert env["PREFECT_SERVER_API_HOST"] == "127.0.0.1" and env["PREFECT_UI_API_URL"].startswith(
        "http://127.0.0.1:4321"
    )
    monkeypatch.setenv(ps.HOST_ENV, "0.0.0.0")
    monkeypatch.delenv("PREFECT_SERVER_API_AUTH_STRING", raising=False)
    with pytest.raises(ps.PrefectServerError, match="PREFECT_SERVER_API_AUTH_STRING"):
        ps.server_host()
    monkeypatch.setenv("PREFECT_SERVER_API_AUTH_STRING", "admin:secret")
    assert ps.server_host() == "0.0.0.0"


OTHER_RUN = textwrap.dedent("""
    import sys
    from pathlib import Path
    from edgerecon.flows.prefect_server import find_or_start
    s = find_or_start(Path(sys.argv[1]))
    print("found", s.found, s.api_url, flush=True)
    for line in sys.stdin:
        if line.strip() == "stop":
            print("stopped" if s.stop() else "left", flush=True)
""")


@pytest.mark.slow
def test_product_prefect_server_listens_on_loopback_and_the_last_run_out_stops_it(tmp_path, monkeypatch):
    """One real `prefect server start`, started the product's way: its socket is on 127.0.0.1 (with an
    inherited PREFECT_SERVER_API_HOST=0.0.0.0). A second run finds it; the run that started it leaves
    first and must not stop it; a crashed run's lease does not hold it; the last run out stops it."""
    from edgerecon.flows import prefect_server as ps

    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.delenv(ps.HOST_ENV, raising=False)
    monkeypatch.setenv("PREFECT_SERVER_API_HOST", "0.0.0.0")
    home = tmp_path / "prefect"
    server = ps.find_or_start(home, timeout_s=240)
    others: list[subprocess.Popen] = []
    try:
        assert server.found == "started" and server.process is not None
        socks = listening(tree(server.process.pid))
        assert_loopback(socks)
        assert int(server.api_url.rsplit(":", 1)[1].split("/")[0]) in {p for _, _, p in socks}

        def other_run() -> subprocess.Popen:
            p = subprocess.Popen(
                [sys.executable, "-c", OTHER_RUN, str(home)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                env={**os.environ},
            )
            others.append(p)
            assert _wait_line(p, "found").split()[2] == server.api_url
            return p

        crashed = other_run()
        crashed.kill()  # a run killed without stop(): its lease must not keep the server up forever
        crashed.wait(timeout=10)
        second = other_run()
        assert ps.live_users(home) == {os.getpid(), second.pid}  # the crashed run's lease is gone
        assert server.stop() is False and ps.healthy(server.api_url)  # the starter leaves first
        assert second.stdin is not None
        second.stdin.write("stop\n")
        second.stdin.flush()
        assert _wait_line(second, "") == "stopped"
        server.process.wait(timeout=30)
        assert not ps.healthy(server.api_url) and not (home / ps.STATE_FILE).exists()
    finally:
        for p in others:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
        if server.process is not None and server.process.poll() is None:
            server.process.kill()
            server.process.wait(timeout=10)
