"""The Prefect API as production opens it to other machines (infra/README.md): the product's own Prefect
server on loopback with its auth string, and nginx running infra/nginx/edgerecon-prefect.conf (TLS with
the box CA's certificate) in front of it. A real Prefect client on the proxy's https URL, with the CA file
and the auth string, runs a flow whose flow run and task run the server records (the task run arrives
through the events websocket, through the proxy); without the auth string it is refused, as are a
client that does not trust the box CA and a plain-http request. Skipped where nginx is not installed."""

from __future__ import annotations

import base64
import getpass
import json
import os
import shutil
import ssl
import subprocess
import sys
import textwrap
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from test_multihost import _ca, _tls

REPO = Path(__file__).resolve().parents[2]
SITE = REPO / "infra" / "nginx" / "edgerecon-prefect.conf"
SECRET = "edgerecon:proxy-test-secret"
NGINX = shutil.which("nginx") or next((p for p in ("/usr/sbin/nginx",) if os.access(p, os.X_OK)), None)

pytestmark = pytest.mark.skipif(
    NGINX is None, reason="needs nginx for the TLS reverse proxy (Debian: apt-get install nginx-light)"
)

FLOW = textwrap.dedent("""
    from prefect import flow, task

    @task
    def double(x: int) -> int:
        return 2 * x

    @flow(name="through-the-proxy", persist_result=False)
    def through() -> int:
        return double(21)

    state = through(return_state=True)
    print(state.state_details.flow_run_id, state.result(), flush=True)
""")


def _nginx_conf(folder: Path, port: int, prefect_port: int) -> Path:
    """infra's site file on 127.0.0.1:``port`` with this test's certificates and Prefect port, in a
    minimal nginx.conf whose every path is under ``folder``."""
    site = SITE.read_text()
    for old, new in (
        ("10.0.0.1:4443", f"127.0.0.1:{port}"),
        ("/etc/edgerecon/tls/", f"{folder / 'tls'}/"),
        ("127.0.0.1:4200", f"127.0.0.1:{prefect_port}"),
    ):
        assert old in site, old  # the documented file still has what this test replaces
        site = site.replace(old, new)
    (folder / "site.conf").write_text(site)
    temp = "\n".join(
        f"  {k}_temp_path {folder / k};" for k in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi")
    )
    conf = folder / "nginx.conf"
    conf.write_text(
        f"user {getpass.getuser()};\npid {folder / 'nginx.pid'};\nerror_log {folder / 'error.log'};\n"
        f"events {{}}\nhttp {{\n  access_log {folder / 'access.log'};\n{temp}\n"
        f"  include {folder / 'site.conf'};\n}}\n"
    )
    return conf


def _get(url: str, *, ca: Path | None, auth: str | None, data: bytes | None = None) -> int:
    ctx = ssl.create_default_context(cafile=str(ca)) if ca else ssl.create_default_context()
    headers = {"Content-Type": "application/json"}
    if auth:
        headers["Authorization"] = "Basic " + base64.b64encode(auth.encode()).decode()
    req = urllib.request.Request(url, data=data, headers=headers, method="POST" if data else "GET")
    try:
        with urllib.request.urlopen(req, timeout=30, context=ctx if url.startswith("https") else None) as r:
            return int(r.status)
    except urllib.error.HTTPError as exc:
        return int(exc.code)


def _client_env(home: Path, api_url: str, ca: Path, auth: str | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(
        PREFECT_HOME=str(home),
        PREFECT_API_URL=api_url,
        PREFECT_API_SSL_CERT_FILE=str(ca),
        PREFECT_SERVER_ANALYTICS_ENABLED="false",
    )
    if auth:
        env["PREFECT_API_AUTH_STRING"] = auth
    return env


def test_prefect_behind_the_tls_proxy_answers_only_the_box_ca_and_its_auth_string(tmp_path, monkeypatch):
    from edgerecon.flows.prefect_server import free_port, start_server

    ca_pair = _ca()
    _tls(tmp_path / "tls", ca_pair, "127.0.0.1")
    ca = tmp_path / "tls" / "ca.pem"
    monkeypatch.setenv("PREFECT_SERVER_API_AUTH_STRING", SECRET)
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    server = start_server(tmp_path / "prefect-home")  # the product's own start: loopback, auth string
    nginx = None
    try:
        port = free_port()
        conf = _nginx_conf(tmp_path, port, int(server.api_url.rsplit(":", 1)[1].split("/")[0]))
        nginx = subprocess.Popen(
            [NGINX, "-p", str(tmp_path), "-c", str(conf), "-g", "daemon off;"],
            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
        )  # fmt: skip
        api = f"https://127.0.0.1:{port}/api"
        deadline = time.monotonic() + 60
        while True:
            assert nginx.poll() is None, (tmp_path / "error.log").read_text()
            assert time.monotonic() < deadline, "the proxy did not answer"
            try:
                if _get(f"{api}/health", ca=ca, auth=None) == 200:  # /api/health needs no auth string
                    break
            except urllib.error.URLError as exc:
                if not isinstance(exc.reason, ConnectionRefusedError):  # not listening yet
                    raise
            time.sleep(0.2)
        flows = f"{api}/flows/filter"
        assert _get(flows, ca=ca, auth=None, data=b"{}") == 401
        assert _get(flows, ca=ca, auth="edgerecon:wrong", data=b"{}") == 401
        assert _get(flows, ca=ca, auth=SECRET, data=b"{}") == 200
        with pytest.raises(urllib.error.URLError, match="CERTIFICATE_VERIFY_FAILED"):
            _get(f"{api}/health", ca=None, auth=SECRET)  # a client that does not trust the box CA
        assert _get(f"http://127.0.0.1:{port}/api/health", ca=None, auth=SECRET) == 400  # plain http

        # A real Prefect client through the proxy: the flow run and its task run are recorded.
        run = [sys.executable, "-c", FLOW]
        ok = subprocess.run(
            run, env=_client_env(tmp_path / "client", api, ca, SECRET),
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert ok.returncode == 0, ok.stdout[-2000:] + ok.stderr[-2000:]
        flow_run_id, result = ok.stdout.split()[-2:]
        assert result == "42"
        body = json.dumps({"flow_runs": {"id": {"any_": [flow_run_id]}}}).encode()
        direct = server.api_url  # the server itself, on loopback
        deadline = time.monotonic() + 60
        while True:  # task runs are written from the events the client sent over the websocket
            req = urllib.request.Request(
                f"{direct}/task_runs/filter", data=body, method="POST",
                headers={"Content-Type": "application/json",
                         "Authorization": "Basic " + base64.b64encode(SECRET.encode()).decode()},
            )  # fmt: skip
            with urllib.request.urlopen(req, timeout=30) as r:
                task_runs = json.load(r)
            if task_runs and task_runs[0]["state_type"] == "COMPLETED":
                break
            assert time.monotonic() < deadline, task_runs
            time.sleep(0.5)
        assert [t["task_key"].split("-")[0] for t in task_runs] == ["double"]
        # ... through the proxy: its Upgrade headers let the client's events websocket in.
        access = (tmp_path / "access.log").read_text().splitlines()
        assert any('"GET /api/events/in' in line and '" 101 ' in line for line in access), access

        refused = subprocess.run(
            run, env=_client_env(tmp_path / "stranger", api, ca, None),
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert refused.returncode != 0 and "401" in refused.stdout + refused.stderr
    finally:
        if nginx is not None:
            nginx.terminate()
            nginx.wait(timeout=30)
        server.process.terminate()
        server.process.wait(timeout=30)
