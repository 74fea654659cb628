"""Data through the cluster, not through paths (issue 25): reconstruction on a server that does not see
the capture's files.

A server's storage is ``shared`` (it reads the session and writes under ``--out`` at the head's paths, as
on one box: nothing is copied) or ``own`` (another box with its own disk). The inventory may say which
(``[[servers]] storage``; the worker process gets it as ``EDGERECON_STORAGE``); otherwise it is detected
per session: the worker opens the session at the head's path and compares its fingerprint
(``tasks.capture.session.session_fingerprint``) with the head's. A ``shared`` server that does not see
the same session is warned about and treated as ``own``.

For an ``own`` server the head sends the task's frames at the task's ratio r (PNG bytes, lossless, as
task arguments: distributed's own transfer over the cluster's TLS); any other frame the reconstruction
asks for (the static background's timestamps, a held-out view's ratio) the worker fetches through the
cluster from a worker that sees the session (``read_frames``). The worker reconstructs into a
folder inside its Dask ``local_directory`` (``_local_root``: gone with the worker, even a killed one,
once its successor starts) and returns the task folder (cloud, record, side files) as one gzip'd tar;
the head publishes it at the very path a shared-disk run writes (``tasks.atomic.publish_dir``), so
scoring, the viewer, resume and exports read the head's copy unchanged. The record says what it cost:
``storage``, ``transfer_s`` (head encode + worker fetches + worker pack + head publish: the time spent
on the data's way, not counting distributed's own wire time inside the task's start and end),
``bytes_in`` (frames sent and fetched) and ``bytes_out`` (the returned folder).
"""

from __future__ import annotations

import atexit
import io
import json
import logging
import os
import shutil
import tarfile
import tempfile
import threading
import time
from collections import OrderedDict
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

from . import tags, work

if TYPE_CHECKING:
    from collections.abc import Callable

    from distributed import Client

logger = logging.getLogger(__name__)

STORAGE_ENV = "EDGERECON_STORAGE"
STORAGES = ("shared", "own")
OWN_MARK = "own_storage"  # the key of a worker's own-storage result (``reconstruct_own``)
GZIP_LEVEL = 3


class TransferError(RuntimeError):
    """A task cannot be moved to a server with its own storage (no worker sees the session)."""


# --------------------------------------------------------------------------- worker side
def storage_check(session_path: str, digest: str) -> str:
    """On a worker: ``own`` or ``shared`` for the session the head fingerprints as ``digest``."""
    declared = os.environ.get(STORAGE_ENV, "")
    if declared == "own":
        return "own"
    try:
        from edgerecon.tasks.capture.session import session_fingerprint

        seen = session_fingerprint(work.open_session(session_path))["digest"]
    except Exception:  # not there, unreadable: this box does not see the head's capture
        seen = None
    if seen == digest:
        return "shared"
    if declared == "shared":
        logger.warning(
            "storage = 'shared' but this worker %s session %s: its tasks travel as data",
            "sees another" if seen else "does not see the",
            session_path,
        )
    return "own"


def read_frames(session_path: str, timestamp: int, r: float, gray: bool) -> dict[str, bytes | str]:
    """On a worker that sees the session: every camera's frame of ``timestamp`` at ``r`` (PNG bytes)."""
    from edgerecon.tasks.capture.remote import encode_frames

    return encode_frames(work.open_session(session_path), timestamp, r, gray)


class Fetcher:
    """The ``RemoteSession.fetch`` of an own-storage task: ``read_frames`` on one of ``holders`` (workers
    that see the session), through the cluster. What one task
    fetched serves the worker process's later and concurrent tasks of the same session (``_FETCHED``;
    a second task asking for frames in flight waits for them instead of asking again)."""

    def __init__(self, session_path: str, holders: list[str], digest: str = "") -> None:
        self.session_path, self.holders, self.digest = session_path, list(holders), digest
        self.moved_bytes, self.moved_s = 0, 0.0  # what this task's misses moved (cache hits move nothing)

    def __call__(self, timestamp: int, r: float, gray: bool) -> dict[str, bytes | str]:
        from distributed import get_client

        key = (self.digest or self.session_path, int(timestamp), round(float(r), 6), bool(gray))
        got = _FETCHED.get(key)
        if got is not None:
            return got
        with _FETCH_LOCK:
            lock = _IN_FLIGHT.setdefault(key, threading.Lock())
        # The task keeps its thread while it waits (no secede): the fetch runs on a holder, never on this
        # own-storage worker, so nothing here waits for this thread; and no second task of this worker
        # starts meanwhile to build the same static background from the same frames again.
        c = get_client()
        with lock:
            got = _FETCHED.get(key)
            if got is None:
                t0 = time.perf_counter()
                fut = c.submit(
                    read_frames,
                    self.session_path,
                    timestamp,
                    r,
                    gray,
                    workers=self.holders,
                    allow_other_workers=False,
                    pure=False,
                )
                got = dict(fut.result())
                self.moved_s += time.perf_counter() - t0
                self.moved_bytes += sum(len(v) for v in got.values() if isinstance(v, bytes))
                with _FETCH_LOCK:
                    _FETCHED[key] = got
                    while len(_FETCHED) > FETCH_CACHE:
                        _FETCHED.popitem(last=False)
                    _IN_FLIGHT.pop(key, None)
        return got


FETCH_CACHE = 256  # timestamps (all cameras each) a worker process keeps of what it fetched
_FETCHED: OrderedDict[tuple[str, int, float, bool], dict[str, bytes | str]] = OrderedDict()
_IN_FLIGHT: dict[tuple[str, int, float, bool], threading.Lock] = {}
_FETCH_LOCK = threading.Lock()


LOCAL_PREFIX = "edgerecon-own-"


def _worker_directory() -> str | None:
    """The local directory of the Dask worker running this task (None outside a worker)."""
    from distributed import get_worker

    try:
        return str(get_worker().local_directory)
    except ValueError:
        return None


@lru_cache(maxsize=8)
def _local_root(out_dir: str, digest: str, base: str | None) -> Path:
    """This worker process's own folder for the tasks of (head's ``out_dir``, session ``digest``): the
    static background it builds is cached here across tasks.

    It lies in the worker's ``local_directory`` (``base``), which distributed locks while the worker
    lives, removes when it closes, and purges when the next worker of that workspace starts and finds
    the lock stale: so a worker killed mid-task (out of memory, SIGKILL, a lost box) leaves nothing
    behind once its Nanny restarts it or the box's worker starts again. Outside a worker (``base``
    None) a temporary folder removed at exit."""
    if base is None:
        root = Path(tempfile.mkdtemp(prefix=LOCAL_PREFIX))
        atexit.register(shutil.rmtree, root, True)
        return root
    return Path(tempfile.mkdtemp(prefix=LOCAL_PREFIX, dir=base))


def _pack(folder: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=GZIP_LEVEL) as tar:
        tar.add(folder, arcname=".")
    return buf.getvalue()


def reconstruct_own(
    view: Any,
    timestamp: int,
    r: float,
    out_dir: str,
    backend: str = "auto",
    preset: str | None = None,
    sent: dict[str, Any] | None = None,
    holdout: bool | None = None,
) -> dict[str, Any]:
    """On an own-storage worker: ``work.reconstruct`` of the ``RemoteSession`` ``view`` into a local
    folder (``holdout`` as there); returns the record, the task folder (gzip'd tar) and what the data's way
    cost here."""
    from edgerecon.tasks.recon import reconstruct as rec

    sent = dict(sent or {})
    local = _local_root(str(out_dir), str(sent.get("digest", "")), _worker_directory())
    config = rec.RECON_PRESETS[preset] if preset else None
    record = rec.reconstruct_task_safe(
        view, int(timestamp), float(r), local, backend=backend, config=config, holdout=holdout
    )
    folder = rec.task_dir(local, int(timestamp), rec.quantise_ratio(float(r)))
    t0 = time.perf_counter()
    bundle = _pack(folder) if folder.is_dir() else b""
    shutil.rmtree(folder, ignore_errors=True)
    return {
        OWN_MARK: True,
        "record": record.to_dict(),
        "bundle": bundle,
        "local_root": str(local),
        "out_dir": str(out_dir),
        "timestamp": int(timestamp),
        "r": float(r),
        "pack_s": time.perf_counter() - t0,
        "worker_fetch_s": float(getattr(view.fetch, "moved_s", view.fetch_s)),
        "worker_fetched_bytes": int(getattr(view.fetch, "moved_bytes", view.fetched_bytes)),
        "sent": sent,
    }


# --------------------------------------------------------------------------- head side
_MODES: dict[tuple[Any, ...], dict[str, Any]] = {}


@lru_cache(maxsize=64)
def _digest(session_path: str) -> str:
    """The head's fingerprint of the session (once per path: it stats every frame file)."""
    from edgerecon.tasks.capture.session import session_fingerprint

    return str(session_fingerprint(work.open_session(session_path))["digest"])


def storage_modes(client: Client, session_path: str) -> dict[str, Any]:
    """``{"servers": {worker name: "own" | "shared"}, "holders": [addresses that see the session],
    "digest"}`` for ``session_path`` over the live workers (each asked once per session and worker)."""
    digest = _digest(str(session_path))
    info = client.scheduler_info(n_workers=-1)
    workers = info["workers"]
    key = (str(info.get("address")), str(session_path), digest, tuple(sorted(workers)))
    if key not in _MODES:
        got = client.run(storage_check, str(session_path), digest, on_error="return")
        modes = {a: (m if m in STORAGES else "own") for a, m in got.items()}
        names = {a: str(w.get("name", a)) for a, w in workers.items()}
        if len(_MODES) > 64:  # a long-lived served process: old sessions' answers go
            _MODES.clear()
        _MODES[key] = {
            "servers": {names.get(a, a): m for a, m in modes.items()},
            "holders": _holders(workers, [a for a, m in modes.items() if m == "shared"]),
            "digest": digest,
        }
        own = sorted(n for n, m in _MODES[key]["servers"].items() if m == "own")
        if own:
            logger.info("session %s: %s have their own storage: tasks travel as data", session_path, own)
    return _MODES[key]


def _holders(workers: dict[str, Any], seeing: list[str]) -> list[str]:
    """The workers that serve an own-storage task's missing frames: of those that see the session, the
    DD worker's (it idles between windows; a reconstruction server's threads are busy with its tasks),
    else all of them."""
    dd = [a for a in seeing if float((workers[a].get("resources") or {}).get(tags.DD_TAG, 0)) >= 1]
    return sorted(dd or seeing)


def own_call(
    client: Client, server: str, fn: Callable[..., Any], args: tuple[Any, ...]
) -> tuple[Callable[..., Any], tuple[Any, ...]] | None:
    """The call that runs ``fn(*args)`` (``work.reconstruct``'s arguments) on ``server`` when it has its
    own storage: ``reconstruct_own`` with the task's frames; None when ``server`` reads the files itself
    (shared: the call is left exactly as it is)."""
    if fn is not work.reconstruct:
        return None
    session_path, timestamp, r, out_dir, *rest = args
    try:
        modes = storage_modes(client, str(session_path))
    except Exception as exc:  # the head cannot open it either: the call goes as before, its error with it
        logger.debug("storage of %s not checked: %s", session_path, exc)
        return None
    if modes["servers"].get(server, "shared") != "own":
        return None
    if not modes["holders"]:
        raise TransferError(
            f"server {server} has its own storage but no worker sees session {session_path} to serve "
            f"its frames: run the DD worker (or one server) on the box that holds the capture"
        )
    from edgerecon.tasks.capture.remote import RemoteSession, encode_frames, frame_key
    from edgerecon.tasks.recon.record import quantise_ratio

    t0 = time.perf_counter()
    session = work.open_session(str(session_path))
    rq = quantise_ratio(float(r))
    frames = {frame_key(int(timestamp), rq): encode_frames(session, int(timestamp), rq)}
    view = RemoteSession.of(session, frames, Fetcher(str(session_path), modes["holders"], modes["digest"]))
    sent = {
        "digest": modes["digest"],
        "encode_s": time.perf_counter() - t0,
        "bytes": sum(len(v) for v in frames[frame_key(int(timestamp), rq)].values() if isinstance(v, bytes)),
    }
    return reconstruct_own, (view, timestamp, r, out_dir, *rest, sent)


def _rewrite(obj: Any, old: str, new: str) -> Any:
    if isinstance(obj, str):
        return new + obj[len(old) :] if obj.startswith(old) else obj
    if isinstance(obj, dict):
        return {k: _rewrite(v, old, new) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_rewrite(v, old, new) for v in obj]
    return obj


def publish_own(value: Any) -> Any:
    """On the head: a worker's ``reconstruct_own`` result published under the head's ``out_dir`` at the
    path a shared-disk run writes (atomically); returns the task's record (the head's paths, the
    transfer's cost). Any other value is returned as it is."""
    if not (isinstance(value, dict) and value.get(OWN_MARK)):
        return value
    from edgerecon.tasks.atomic import publish_dir
    from edgerecon.tasks.recon.record import RECORD, quantise_ratio, task_dir

    t0 = time.perf_counter()
    out_dir, local = str(Path(value["out_dir"])), str(value["local_root"])
    record = _rewrite(value["record"], local, out_dir)
    bundle = value["bundle"]
    if bundle:
        final = task_dir(Path(out_dir), int(value["timestamp"]), quantise_ratio(float(value["r"])))
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
        try:
            os.chmod(tmp, 0o755)
            with tarfile.open(fileobj=io.BytesIO(bundle), mode="r:gz") as tar:
                tar.extractall(tmp, filter="data")
            rec_file = tmp / RECORD
            if rec_file.is_file():
                data = _rewrite(json.loads(rec_file.read_text()), local, out_dir)
                rec_file.write_text(json.dumps(data, indent=1))
            publish_dir(tmp, final, complete=lambda d: (d / RECORD).is_file())
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    sent = value.get("sent") or {}
    publish_s = time.perf_counter() - t0
    record.update(
        storage="own",
        transfer_s=float(sent.get("encode_s", 0.0))
        + float(value.get("worker_fetch_s", 0.0))
        + float(value.get("pack_s", 0.0))
        + publish_s,
        bytes_in=int(sent.get("bytes", 0)) + int(value.get("worker_fetched_bytes", 0)),
        bytes_out=len(bundle),
    )
    return record


def unwrap(out: dict[str, Any]) -> dict[str, Any]:
    """``timed_call``'s output with an own-storage value published (``publish_own``)."""
    if isinstance(out, dict) and isinstance(out.get("value"), dict) and out["value"].get(OWN_MARK):
        return {**out, "value": publish_own(out["value"])}
    return out
