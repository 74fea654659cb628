"""The edge cluster as data: a TOML inventory of reconstruction servers and the difference-detector worker.

Format (see ``default_inventory.toml``, the embedded default)::

    [scheduler]  address = "local" | "tcp://host:8786" | "tls://host:8786";  port = 8786
    [tls]        ca_file, cert, key            (optional; PEM files, distributed's Security)
    [dd]         name, address, threads, memory
    [[servers]]  name, address, threads, memory, gpu, x_opt, x_max, profile, slowdown

``profile`` names a TOML in the format of ``[[servers]]`` of the paper's testbed profile (h, o_norm, g,
x_opt, x_max), as ``edgerecon profile`` writes it; a relative path is relative to the inventory file.
"""

from __future__ import annotations

import logging
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from dask.utils import parse_bytes

from . import tags

logger = logging.getLogger(__name__)

DEFAULT_INVENTORY = "default_inventory.toml"
LOCAL = "local"


@dataclass(frozen=True)
class ServerProfile:
    """O_k(r) = h1 r^2 + h2 r + h3 and P_k(x) = g1 x^2 + g2 x + g3 of one server (paper Eq. 2)."""

    h: tuple[float, float, float]
    g: tuple[float, float, float]
    o_norm: float | None
    x_opt: int
    x_max: int
    source: str


@dataclass(frozen=True)
class ServerSpec:
    """One reconstruction server of the inventory."""

    name: str
    address: str
    threads: int
    memory: int
    gpu: str
    x_opt: int
    x_max: int
    profile: ServerProfile
    slowdown: float = 1.0

    @property
    def tag(self) -> str:
        return tags.server_tag(self.name)

    @property
    def resources(self) -> dict[str, float]:
        return tags.server_resources(self.name, self.x_max)


@dataclass(frozen=True)
class DDSpec:
    """The difference-detector worker."""

    name: str
    address: str
    threads: int
    memory: int

    @property
    def resources(self) -> dict[str, float]:
        return tags.dd_resources()


@dataclass(frozen=True)
class TLSSpec:
    ca_file: str
    cert: str
    key: str


@dataclass(frozen=True)
class Inventory:
    """Servers, DD worker, scheduler address and optional TLS files of one edge cluster."""

    servers: tuple[ServerSpec, ...]
    dd: DDSpec
    scheduler_address: str = LOCAL
    scheduler_port: int = 8786
    tls: TLSSpec | None = None
    path: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def is_local(self) -> bool:
        return self.scheduler_address == LOCAL

    def server(self, name: str) -> ServerSpec:
        for s in self.servers:
            if s.name == name:
                return s
        raise KeyError(f"server {name!r} is not in the inventory (servers: {self.server_names})")

    @property
    def server_names(self) -> list[str]:
        return [s.name for s in self.servers]

    def security(self) -> Any:
        """distributed's ``Security`` for the inventory's TLS files, or None without ``[tls]``."""
        if self.tls is None:
            return None
        from distributed.security import Security

        return Security(
            tls_ca_file=self.tls.ca_file,
            tls_client_cert=self.tls.cert,
            tls_client_key=self.tls.key,
            tls_scheduler_cert=self.tls.cert,
            tls_scheduler_key=self.tls.key,
            tls_worker_cert=self.tls.cert,
            tls_worker_key=self.tls.key,
            require_encryption=True,
        )


def _int(d: dict[str, Any], key: str, where: str, default: int | None = None) -> int:
    if key not in d:
        if default is None:
            raise ValueError(f"{where}: missing {key!r}")
        return default
    v = d[key]
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
        raise ValueError(f"{where}: {key}={v!r} but expected a non-negative integer")
    return v


def _memory(d: dict[str, Any], where: str) -> int:
    v = d.get("memory", "2GiB")
    try:
        return int(parse_bytes(v)) if isinstance(v, str) else int(v)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: memory={v!r} is not a size like '2GiB'") from exc


def _triple(v: Any, key: str, where: str) -> tuple[float, float, float]:
    if not isinstance(v, list | tuple) or len(v) != 3:
        raise ValueError(f"{where}: {key}={v!r} but expected three numbers")
    return (float(v[0]), float(v[1]), float(v[2]))


def load_profile(path: Path, server: str) -> ServerProfile:
    """The ``[[servers]]`` entry named ``server`` of the profile TOML at ``path`` (or its only entry)."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"profile {path} of server {server!r} cannot be read: {exc}") from exc
    entries = data.get("servers", [])
    if not entries:
        raise ValueError(f"profile {path} has no [[servers]] entry (expected h, o_norm, g, x_opt, x_max)")
    named = [e for e in entries if e.get("name") == server]
    if not named and len(entries) > 1:
        have = [e.get("name") for e in entries]
        raise ValueError(f"profile {path} has no entry named {server!r} (has {have})")
    e = named[0] if named else entries[0]
    where = f"profile {path} [{server}]"
    return ServerProfile(
        h=_triple(e.get("h"), "h", where),
        g=_triple(e.get("g"), "g", where),
        o_norm=float(e["o_norm"]) if "o_norm" in e else None,
        x_opt=_int(e, "x_opt", where, 1),
        x_max=_int(e, "x_max", where, 1),
        source=str(path),
    )


def parse_inventory(data: dict[str, Any], base: Path, path: str | None = None) -> Inventory:
    """Build an ``Inventory`` from the TOML dict ``data``; relative profile/TLS paths start at ``base``."""
    servers = []
    for i, s in enumerate(data.get("servers", [])):
        where = f"inventory [[servers]] #{i}"
        name = tags.check_name(s.get("name", ""))
        prof_path = s.get("profile")
        if not prof_path:
            raise ValueError(f"{where} ({name}): missing 'profile' (the O_k/P_k file of `edgerecon profile`)")
        prof = load_profile(base / prof_path, name)  # an absolute prof_path wins over base
        x_max = _int(s, "x_max", where, prof.x_max)
        x_opt = _int(s, "x_opt", where, prof.x_opt)
        if not 1 <= x_opt <= x_max:
            raise ValueError(f"{where} ({name}): {x_opt=} {x_max=} but expected 1 <= x_opt <= x_max")
        slowdown = float(s.get("slowdown", 1.0))
        if slowdown < 1.0:
            raise ValueError(f"{where} ({name}): {slowdown=} but expected >= 1 (it emulates a slower server)")
        servers.append(ServerSpec(
            name=name, address=str(s.get("address", LOCAL)), threads=max(1, _int(s, "threads", where, 1)),
            memory=_memory(s, where), gpu=str(s.get("gpu", "")), x_opt=x_opt, x_max=x_max, profile=prof,
            slowdown=slowdown,
        ))
    if not servers:
        raise ValueError("inventory has no [[servers]]: at least one reconstruction server is needed")
    names = [s.name for s in servers]
    if len(set(names)) != len(names):
        raise ValueError(f"inventory server names repeat: {names}")
    d = data.get("dd", {})
    dd = DDSpec(name=tags.check_name(d.get("name", "dd")), address=str(d.get("address", LOCAL)),
                threads=max(1, _int(d, "threads", "inventory [dd]", 1)), memory=_memory(d, "inventory [dd]"))
    if dd.name in names:
        raise ValueError(f"inventory [dd] name {dd.name!r} is also a server name")
    sched = data.get("scheduler", {})
    tls = None
    if "tls" in data:
        t = data["tls"]
        try:
            tls = TLSSpec(*(str(base / t[k]) if not Path(t[k]).is_absolute() else t[k]
                            for k in ("ca_file", "cert", "key")))
        except KeyError as exc:
            raise ValueError(f"inventory [tls] lacks {exc.args[0]!r} (needs ca_file, cert, key)") from exc
    address = str(sched.get("address", LOCAL))
    if tls is not None and address.startswith("tcp://"):
        raise ValueError(f"inventory names TLS certificates but scheduler {address=} is tcp:// (use tls://)")
    return Inventory(servers=tuple(servers), dd=dd, scheduler_address=address,
                     scheduler_port=_int(sched, "port", "inventory [scheduler]", 8786), tls=tls, path=path)


def load_inventory(path: str | Path | None = None) -> Inventory:
    """Read the inventory TOML at ``path``; None gives the embedded default (two servers + DD, local)."""
    if path is None:
        res = resources.files("edgerecon.cluster") / DEFAULT_INVENTORY
        with resources.as_file(res) as p:
            return parse_inventory(tomllib.loads(Path(p).read_text()), Path(p).parent, str(p))
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"inventory {p} cannot be read: {exc}") from exc
    return parse_inventory(data, p.resolve().parent, str(p))
