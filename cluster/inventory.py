"""The edge cluster as data: a TOML inventory of reconstruction servers and the difference-detector worker.

Format (see ``default_inventory.toml``, the embedded default)::

    [scheduler]  address = "local" | "tcp://host:8786" | "tls://host:8786";  port = 8786;
                 allow_insecure = false   (true: accept plain tcp:// on a network address)
    [tls]        ca_file, cert, key            (optional; PEM files, distributed's Security)
    [dd]         name, address, threads, memory
    [[servers]]  name, address, threads, memory, gpu, x_opt, x_max, profile, slowdown,
                 storage = "shared" | "own"   (unset: detected per session, ``cluster.transfer``),
                 force = false   (true: accept more threads than the host has cores)

``profile`` names a TOML in the format of ``[[servers]]`` of the paper's testbed profile (h, o_norm, g,
x_opt, x_max), as ``edgerecon profile`` writes it; a relative path is relative to the inventory file.

Closed by default (``cluster/security.py``): a plain ``tcp://`` scheduler on a network address is refused
unless ``allow_insecure = true``; ``tls://`` needs ``[tls]`` and ``[tls]`` needs ``tls://``. Every problem
is an ``InventoryError`` naming the file and the field (exit code 2 from the CLI).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from dask.utils import parse_bytes
from edgerecon.models.curves import ServerModel
from edgerecon.models.errors import EdgereconError
from edgerecon.tasks.recon.memory import BASELINE_BYTES

from . import security, tags

if TYPE_CHECKING:
    from distributed.security import Security

logger = logging.getLogger(__name__)

DEFAULT_INVENTORY = "default_inventory.toml"
LOCAL = "local"


class InventoryError(EdgereconError, ValueError):
    """An inventory (or a profile it names) that cannot be used; names the file and the field.

    A ``ValueError`` too, so callers that caught the loader's earlier ``ValueError`` still do.
    """

    def __init__(self, message: str, *, file: str | Path | None, field: str | None = None) -> None:
        self.file = None if file is None else str(file)
        self.field = field
        self.reason = message
        where = ", ".join(
            x for x in (f"file={self.file}" if self.file else "", f"field={field}" if field else "") if x
        )
        super().__init__(f"{message} [{where}]" if where else message)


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
    profile: ServerModel  # as its profile file (or the profiler) gives it; ``model`` is what plans
    slowdown: float = 1.0
    # "shared": sees the capture and --out at the head's paths; "own": its own disk (frames and results
    # travel through the cluster, ``cluster.transfer``); "" = detected per session.
    storage: str = ""
    force: bool = False  # accept more threads than the host's cores (``check_host``)

    @property
    def model(self) -> ServerModel:
        """The server as the controller plans with it: its profile's h, g, o_norm under the inventory's
        name, x_opt and x_max (the inventory's x_max is the worker's capacity)."""
        return dataclasses.replace(self.profile, name=self.name, x_opt=self.x_opt, x_max=self.x_max)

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
    force: bool = False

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
    allow_insecure: bool = False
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

    def server_models(self) -> tuple[ServerModel, ...]:
        """One ``ServerModel`` per server, in inventory order (``ServerSpec.model``)."""
        return tuple(s.model for s in self.servers)

    def security(self) -> Security | None:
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


class _Fields:
    """Typed reads of one TOML table; every failure is an ``InventoryError`` naming file and field."""

    def __init__(self, table: Any, file: str | Path | None, where: str) -> None:
        self.file, self.where = file, where
        if not isinstance(table, dict):
            self.fail(f"is {type(table).__name__} {table!r:.60} but expected a table", None)
        self.d: dict[str, Any] = table

    def fail(self, message: str, key: str | None) -> NoReturn:
        field = f"{self.where}.{key}" if key else self.where
        raise InventoryError(f"inventory {field} {message}", file=self.file, field=field)

    def integer(self, key: str, default: int, lo: int = 0, hi: int | None = None) -> int:
        v = self.d.get(key, default)
        if not isinstance(v, int) or isinstance(v, bool) or v < lo or (hi is not None and v > hi):
            span = f"in {lo}..{hi}" if hi is not None else f">= {lo}"
            self.fail(f"= {v!r} but expected an integer {span}", key)
        return v

    def number(self, key: str, default: float, lo: float) -> float:
        v = self.d.get(key, default)
        if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) or v < lo:
            self.fail(f"= {v!r} but expected a finite number >= {lo}", key)
        return float(v)

    def text(self, key: str, default: str) -> str:
        v = self.d.get(key, default)
        if not isinstance(v, str):
            self.fail(f"= {v!r} but expected a string", key)
        return v

    def flag(self, key: str, default: bool) -> bool:
        v = self.d.get(key, default)
        if not isinstance(v, bool):
            self.fail(f"= {v!r} but expected true or false", key)
        return v

    def name(self, key: str, default: str) -> str:
        v = self.d.get(key, default)
        try:
            return tags.check_name(v)
        except ValueError as exc:
            self.fail(f"= {v!r}: {exc}", key)

    def memory(self, key: str = "memory", default: str = "2GiB") -> int:
        v = self.d.get(key, default)
        try:
            n = int(parse_bytes(v)) if isinstance(v, str) else v
        except (ValueError, TypeError, OverflowError):
            n = None
        if not isinstance(n, int) or isinstance(n, bool) or n <= 0:
            self.fail(f"= {v!r} but expected a positive size like '2GiB' (or bytes)", key)
        if n < BASELINE_BYTES:  # the worker would die in its warm-up, before any task (issue 23, item 4)
            self.fail(
                f"= {v!r} is below the {BASELINE_BYTES // 2**20} MiB a worker needs before its first task "
                f"(Python, OpenCV, open3d and pycolmap imported: 280-300 MiB measured); give it at least "
                f"that, and more for its tasks (tasks.recon.memory)",
                key,
            )
        return n

    def triple(self, key: str) -> tuple[float, float, float]:
        v = self.d.get(key)
        if (
            not isinstance(v, list)
            or len(v) != 3
            or not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v)
        ):
            self.fail(f"= {v!r} but expected three finite numbers", key)
        return (float(v[0]), float(v[1]), float(v[2]))


def _read_toml(path: Path, what: str, field: str | None = None) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text())
    except (OSError, ValueError) as exc:  # ValueError: TOMLDecodeError, UnicodeDecodeError, a NUL in the path
        raise InventoryError(f"{what} {path} cannot be read as TOML: {exc}", file=path, field=field) from exc


def load_profile(path: Path, server: str) -> ServerModel:
    """The ``[[servers]]`` entry named ``server`` of the profile TOML at ``path`` (or its only entry), as
    a ``ServerModel`` named ``server`` with ``source`` the path. A profile the model refuses (O(1) or
    o_norm not positive, x_opt > x_max) is an ``InventoryError`` naming the file."""
    data = _read_toml(Path(path), f"profile of server {server!r}")
    entries = data.get("servers", [])
    if not isinstance(entries, list) or not entries:
        raise InventoryError(
            f"profile {path} has no [[servers]] entry (expected h, o_norm, g, x_opt, x_max)",
            file=path,
            field="servers",
        )
    named = [e for e in entries if isinstance(e, dict) and e.get("name") == server]
    if not named and len(entries) > 1:
        have = [e.get("name") if isinstance(e, dict) else e for e in entries]
        raise InventoryError(
            f"profile {path} has no entry named {server!r} (has {have})", file=path, field="servers.name"
        )
    f = _Fields(named[0] if named else entries[0], path, f"servers[{server}]")
    o_norm = f.d.get("o_norm")
    if o_norm is not None:
        o_norm = f.number("o_norm", 0.0, -math.inf)
    h, g, x_opt, x_max = f.triple("h"), f.triple("g"), f.integer("x_opt", 1, 1), f.integer("x_max", 1, 1)
    try:
        return ServerModel(name=server, h=h, g=g, x_opt=x_opt, x_max=x_max, o_norm=o_norm, source=str(path))
    except ValueError as exc:
        raise InventoryError(f"profile {path}: {exc}", file=path, field=f"servers[{server}]") from exc


def _server(s: Any, i: int, base: Path, file: str | None) -> ServerSpec:
    f = _Fields(s, file, f"servers[{i}]")
    name = f.name("name", "")
    prof_path = f.text("profile", "")
    if not prof_path:
        f.fail(f"({name}) lacks 'profile' (the O_k/P_k file of `edgerecon profile`)", "profile")
    prof = load_profile(base / prof_path, name)  # an absolute prof_path wins over base
    x_max = f.integer("x_max", prof.x_max, 1)
    x_opt = f.integer("x_opt", prof.x_opt, 1)
    if x_opt > x_max:
        f.fail(f"({name}): {x_opt=} {x_max=} but expected 1 <= x_opt <= x_max", "x_opt")
    return ServerSpec(
        name=name,
        address=f.text("address", LOCAL),
        threads=max(1, f.integer("threads", 1)),
        memory=f.memory(),
        gpu=f.text("gpu", ""),
        x_opt=x_opt,
        x_max=x_max,
        profile=prof,
        slowdown=f.number("slowdown", 1.0, 1.0),  # >= 1: it emulates a slower server
        storage=_storage(f),
        force=f.flag("force", False),
    )


STORAGES = ("shared", "own")


def _storage(f: _Fields) -> str:
    v = f.text("storage", "")
    if v not in ("", *STORAGES):
        f.fail(f"= {v!r} but expected one of {STORAGES} (or unset: detected per session)", "storage")
    return v


def _tls(t: Any, base: Path, file: str | None) -> TLSSpec:
    f = _Fields(t, file, "tls")
    paths = []
    for key in ("ca_file", "cert", "key"):
        if key not in f.d:
            f.fail("lacks it (needs ca_file, cert, key: PEM files)", key)
        p = f.text(key, "")
        paths.append(p if Path(p).is_absolute() else str(base / p))
    return TLSSpec(*paths)


def _scheduler(sched: _Fields, tls: TLSSpec | None, allow_insecure: bool) -> str:
    address = sched.text("address", LOCAL)
    if address == LOCAL:
        return address
    try:
        scheme, _, _ = security.split_address(address, "scheduler address")
    except security.InsecureAddressError as exc:
        sched.fail(f"= {address!r}: {exc}", "address")
    if tls is not None and scheme != "tls":
        sched.fail(
            f"= {address!r} is {scheme}:// but the inventory names TLS certificates (use tls://)", "address"
        )
    if tls is None and scheme == "tls":
        sched.fail(
            f"= {address!r} is tls:// but the inventory has no [tls] table (ca_file, cert, key)", "address"
        )
    try:
        return security.check_address(address, allow_insecure=allow_insecure, what="scheduler address")
    except security.InsecureAddressError as exc:
        sched.fail(f"= {address!r} refused: {exc.args[0]}", "address")


def parse_inventory(
    data: dict[str, Any], base: Path, path: str | None = None, *, allow_insecure: bool = False
) -> Inventory:
    """Build an ``Inventory`` from the TOML dict ``data``; relative profile/TLS paths start at ``base``.

    ``allow_insecure`` (or ``[scheduler] allow_insecure = true``) accepts a plain tcp:// scheduler on a
    network address. Raises ``InventoryError`` naming ``path`` and the field.
    """
    top = _Fields(data, path, "(top level)")
    raw_servers = top.d.get("servers", [])
    if not isinstance(raw_servers, list):
        top.fail(f"servers is {type(raw_servers).__name__} but expected [[servers]] tables", None)
    servers = [_server(s, i, base, path) for i, s in enumerate(raw_servers)]
    if not servers:
        raise InventoryError(
            "inventory has no [[servers]]: at least one reconstruction server is needed",
            file=path,
            field="servers",
        )
    names = [s.name for s in servers]
    if len(set(names)) != len(names):
        raise InventoryError(f"inventory server names repeat: {names}", file=path, field="servers.name")
    d = _Fields(top.d.get("dd", {}), path, "dd")
    dd = DDSpec(
        name=d.name("name", "dd"),
        address=d.text("address", LOCAL),
        threads=max(1, d.integer("threads", 1)),
        memory=d.memory(),
        force=d.flag("force", False),
    )
    if dd.name in names:
        d.fail(f"name {dd.name!r} is also a server name", "name")
    if d.d.get("storage", "shared") != "shared":
        # The DD and the window scoring read the capture and the published clouds by path (issue 25).
        d.fail(
            f"= {d.d.get('storage')!r}: the DD worker reads the capture and scores the clouds under --out "
            f"by path, so it runs on the box that holds them (storage = 'shared')",
            "storage",
        )
    tls = _tls(top.d["tls"], base, path) if "tls" in top.d else None
    sched = _Fields(top.d.get("scheduler", {}), path, "scheduler")
    allow = sched.flag("allow_insecure", False)
    address = _scheduler(sched, tls, allow or allow_insecure)
    return Inventory(
        servers=tuple(servers),
        dd=dd,
        scheduler_address=address,
        scheduler_port=sched.integer("port", 8786, 0, 65535),
        tls=tls,
        path=path,
        allow_insecure=allow or allow_insecure,
    )


def load_inventory(path: str | Path | None = None, *, allow_insecure: bool = False) -> Inventory:
    """Read the inventory TOML at ``path``; None gives the embedded default (two servers + DD, local).

    Raises ``InventoryError`` (the file and field named) for a file that cannot be read or used.
    """
    if path is None:
        res = resources.files("edgerecon.cluster") / DEFAULT_INVENTORY
        with resources.as_file(res) as p:
            return parse_inventory(_read_toml(Path(p), "inventory"), Path(p).parent, str(p))
    p = Path(path)
    data = _read_toml(p, "inventory")
    return parse_inventory(data, p.resolve().parent, str(p), allow_insecure=allow_insecure)


def host_resources() -> tuple[int, int]:
    """This host's cores (those this process may run on: ``taskset`` and cgroup cpusets count) and memory
    in bytes."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return cores, int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


OVERSUBSCRIBE_THREADS = 2  # worker threads per core beyond which `check_host` warns


def check_host(
    inv: Inventory, names: list[str] | None = None, *, cores: int | None = None, memory: int | None = None
) -> list[str]:
    """Check the inventory entries ``names`` (None: every server and the DD worker, the embedded cluster)
    that run on this host against its cores and memory (``host_resources`` unless given). An entry with
    more threads than the host has cores is refused (``InventoryError``) unless it sets ``force = true``;
    oversubscription (more server processes or threads than cores, more memory than the host has) is
    returned as warnings, each also logged: more server processes than cores, more than
    OVERSUBSCRIBE_THREADS threads a core, more memory than the host has."""
    have_cores, have_mem = host_resources()
    cores, memory = cores or have_cores, memory or have_mem
    every: list[ServerSpec | DDSpec] = [*inv.servers, inv.dd]
    entries = [e for e in every if names is None or e.name in names]
    for e in entries:
        if e.threads > cores and not e.force:
            where = "dd" if isinstance(e, DDSpec) else f"servers[{inv.server_names.index(e.name)}]"
            raise InventoryError(
                f"inventory {where} ({e.name}) asks for threads = {e.threads} but this host has {cores} "
                f"cores: lower threads, or set force = true to oversubscribe on purpose",
                file=inv.path,
                field=f"{where}.threads",
            )
    out = []
    servers = [e for e in entries if isinstance(e, ServerSpec)]
    threads = sum(e.threads for e in entries)
    # More server processes than cores always slow each other down (a third embedded server on a 2-core
    # box); threads up to twice the cores do not: a task's threads wait on the DD, on I/O and on each
    # other's OpenCV calls, which release the GIL (the demo's default, 4 threads on 2 cores, is the box it
    # was sized for).
    forced = any(e.threads > cores for e in entries)  # past the refusal above by force = true
    if len(servers) > cores or threads > OVERSUBSCRIBE_THREADS * cores or forced:
        out.append(
            f"{len(servers)} reconstruction server(s) and {threads} worker threads "
            f"({', '.join(f'{e.name}: {e.threads}' for e in entries)}) on a {cores}-core host oversubscribe "
            f"it: tasks slow each other down (issue 25 measured 100 timestamps in 10.1 / 8.0 / 11.9 s with "
            f"1 / 2 / 3 embedded servers on 2 cores); give the servers fewer threads or use more boxes"
        )
    need = sum(e.memory for e in entries)
    if need > memory:
        gib = 1024**3
        out.append(
            f"the memory limits of {', '.join(e.name for e in entries)} add up to {need / gib:.1f} GiB but "
            f"this host has {memory / gib:.1f} GiB: a worker may be killed by the kernel before its limit"
        )
    for w in out:
        logger.warning("%s", w)
    return out
