"""The manifest's building blocks, shared by the session, the calibration importers and the checks: typed
values read from its tables (each failure a `SessionError` naming the manifest and camera), its [[cameras]]
entries, and paths inside the session folder. Depends on nothing else in the package but `errors`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from edgerecon.tasks.errors import SessionError

MANIFEST = "session.toml"


def show(value: object, limit: int = 80) -> str:
    """`repr(value)`, cut to `limit` characters (a fuzzed or mistaken value may be huge)."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def is_int(value: object) -> bool:
    """An int that is not a bool (TOML has both; `True` is not a count)."""
    return isinstance(value, int) and not isinstance(value, bool)


def number(
    data: dict[str, Any],
    key: str,
    default: float,
    manifest: object,
    *,
    positive: bool = False,
    camera: str | None = None,
) -> float:
    """`data[key]` as a finite float (`default` when absent); a string, a bool, NaN or inf is an error."""
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SessionError(
            f"{key} = {show(value)} but expected a finite number", file=manifest, camera=camera
        )
    if positive and value <= 0:
        raise SessionError(f"{key} = {show(value)} but expected a number > 0", file=manifest, camera=camera)
    return float(value)


def integer(
    data: dict[str, Any],
    key: str,
    default: int,
    manifest: object,
    *,
    minimum: int | None = None,
    maximum: int | None = None,
    camera: str | None = None,
    error: type[SessionError] = SessionError,
) -> int:
    """`data[key]` as an int (`default` when absent) within [`minimum`, `maximum`] where given; an integral
    float is accepted, anything else (a string, a bool, 1.5, inf) is an error of type `error`."""
    value = data.get(key, default)
    ok = is_int(value) or (isinstance(value, float) and math.isfinite(value) and value.is_integer())
    if not ok:
        raise error(f"{key} = {show(value)} but expected an integer", file=manifest, camera=camera)
    low = minimum is not None and int(value) < minimum
    if low or (maximum is not None and int(value) > maximum):
        want = (
            f">= {minimum}"
            if maximum is None
            else f"<= {maximum}"
            if minimum is None
            else f"in [{minimum}, {maximum}]"
        )
        raise error(f"{key} = {show(value)} but expected an integer {want}", file=manifest, camera=camera)
    return int(value)


def table(data: dict[str, Any], key: str, manifest: object) -> dict[str, Any] | None:
    """`data[key]` when it is a TOML table, None when absent; anything else is an error."""
    value = data.get(key)
    if value is not None and not isinstance(value, dict):
        raise SessionError(f"[{key}] = {show(value)} but expected a table", file=manifest)
    return value


def vector(data: dict[str, Any], key: str, size: int, manifest: object) -> tuple[float, ...] | None:
    """`data[key]` as `size` finite numbers, None when absent."""
    if key not in data:
        return None
    value = data[key]
    if (
        not isinstance(value, list)
        or len(value) != size
        or any(isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) for v in value)
    ):
        raise SessionError(f"{key} = {show(value)} but expected {size} finite numbers", file=manifest)
    return tuple(float(v) for v in value)


def box(
    data: dict[str, Any], lo_key: str, hi_key: str, manifest: object
) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
    """`data[lo_key]`, `data[hi_key]` as the min and max corners of a box (3 finite numbers each, min below
    max on every axis), None when both are absent; one without the other is an error."""
    lo, hi = vector(data, lo_key, 3, manifest), vector(data, hi_key, 3, manifest)
    if lo is None and hi is None:
        return None
    if lo is None or hi is None:
        given, missing = (lo_key, hi_key) if hi is None else (hi_key, lo_key)
        raise SessionError(f"{given} is set but {missing} is not: a box needs both corners", file=manifest)
    if not all(a < b for a, b in zip(lo, hi, strict=True)):
        raise SessionError(
            f"{lo_key} = {list(lo)} is not below {hi_key} = {list(hi)} on every axis", file=manifest
        )
    return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])


# ----------------------------------------------------------------------------------------- entries, paths
def camera_entries(data: dict[str, Any], manifest: Path) -> list[dict[str, Any]]:
    """The manifest's [[cameras]] tables, each with a string id (unique) and checked for type."""
    entries = data.get("cameras")
    if entries is None or entries == []:
        raise SessionError("session names no cameras (empty session)", file=manifest)
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise SessionError(
            f"cameras = {show(entries)} but expected a list of [[cameras]] tables (id, source, ...)",
            file=manifest,
        )
    for e in entries:
        if "id" not in e:
            raise SessionError(f"a [[cameras]] entry has no id: {show(e)}", file=manifest)
        if not isinstance(e["id"], str | int) or isinstance(e["id"], bool) or str(e["id"]) == "":
            raise SessionError(f"camera id = {show(e['id'])} but expected a non-empty string", file=manifest)
    ids = [str(e["id"]) for e in entries]
    if len(set(ids)) != len(ids):
        raise SessionError(f"camera ids are not unique: {ids}", file=manifest)
    return entries


def inside(
    root: Path, rel: object, manifest: Path, *, camera: str | None = None, must_exist: bool = True
) -> Path:
    """Resolve a manifest path against the session folder; one that escapes it is an error."""
    if rel is None or rel == "":
        raise SessionError("manifest entry has no path", file=manifest, camera=camera)
    if not isinstance(rel, str):
        raise SessionError(f"path = {rel!r:.80} but expected a string", file=manifest, camera=camera)
    if "\x00" in rel:
        raise SessionError(f"path {rel!r:.80} holds a NUL character", file=manifest, camera=camera)
    p = (root / str(rel)).resolve()
    if not p.is_relative_to(root):
        raise SessionError(f"path {rel!r} leaves the session folder {root}", file=manifest, camera=camera)
    if must_exist and not p.exists():
        raise SessionError(f"path {rel!r} does not exist", file=manifest, camera=camera)
    return p
