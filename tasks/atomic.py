"""Atomic file writes: a reader sees the old file or the new one, never a half-written one.

Everything is written under a hidden temporary name beside the target (`.NAME.<unique>.tmp...`: never a
frame name, which `tasks.capture.live` skips while it scans) and renamed over it. Two choices per caller:
- `durable` (default): fsync before the rename, so the new file also survives a power cut. A live frame
  only needs to appear whole, and an fsync per frame costs more than a frame period on a slow disk.
- `private` (default): the file is mode 0600, as `tempfile.mkstemp` makes it; otherwise the umask's mode
  (0644 usually), which a box running as another user than the gateway needs to read live frames.
Directories built beside their final name (a task's folder, an export) are moved into place whole by
`publish_dir`.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)


def _temp_name(path: Path, suffix: str) -> Path:
    unique = f"{os.getpid()}-{threading.get_ident()}-{uuid.uuid4().hex[:8]}"
    return path.with_name(f".{path.name}.{unique}{suffix}")


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside `path` for a writer that wants a file name (`np.savez`, `gzip.open`,
    `shutil.copyfile`, `os.link`): it does not exist yet and ends in `path`'s suffix (`np.savez` and
    `cv2.imwrite` choose their format by it). Renamed over `path` when the block ends, removed when it
    raises. The writer's own mode and buffering apply (no fsync)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(path, f".tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | Path, data: bytes, *, durable: bool = True, private: bool = True) -> Path:
    """Write `data` to a temporary file beside `path` and rename it over `path` (see the module's note
    on `durable` and `private`). Returns `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(path, ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if private else 0o666)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            if durable:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_text_atomic(path: str | Path, text: str, *, durable: bool = True, private: bool = True) -> Path:
    """`text` (UTF-8), written atomically."""
    return write_bytes_atomic(path, text.encode(), durable=durable, private=private)


def write_json_atomic(
    path: str | Path,
    data: Any,
    *,
    indent: int | None = 2,
    default: Callable[[Any], Any] = str,
    newline: bool = True,
    durable: bool = True,
    private: bool = True,
) -> Path:
    """`data` as JSON (indented by `indent`, `default(o)` for anything JSON does not know: `str` unless
    told), written atomically."""
    text = json.dumps(data, indent=indent, default=default) + ("\n" if newline else "")
    return write_text_atomic(path, text, durable=durable, private=private)


def write_image_atomic(
    path: str | Path,
    image: Any,
    params: list[int] | None = None,
    *,
    durable: bool = True,
    private: bool = True,
) -> Path:
    """`image` encoded by OpenCV in the format of `path`'s suffix (`params` as for `cv2.imencode`), written
    atomically. Raises ValueError when OpenCV cannot encode it."""
    import cv2

    path = Path(path)
    error: cv2.error | None = None
    try:
        ok, buf = cv2.imencode(path.suffix, image, params or [])
    except cv2.error as exc:
        ok, error = False, exc
    if not ok:
        raise ValueError(
            f"image of shape {getattr(image, 'shape', None)} cannot be encoded as {path.suffix!r}"
        ) from error
    return write_bytes_atomic(path, buf.tobytes(), durable=durable, private=private)


def publish_dir(
    tmp: str | Path, final: str | Path, *, complete: Callable[[Path], bool] | None = None
) -> Path:
    """Move a finished temporary directory `tmp` into place as `final`, replacing an older one: the old one
    is renamed aside first and removed after, so a reader sees the old directory or the new one, never a
    mix. When another process publishes `final` between the two renames, its result is kept and `tmp`
    dropped if `complete(final)` says it is whole (by default any directory there is); otherwise the
    error is raised. Returns `final`."""
    tmp, final = Path(tmp), Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    old = None
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}-{time.monotonic_ns()}")
        try:
            os.replace(final, old)
        except FileNotFoundError:  # another process moved it first
            old = None
    try:
        os.replace(tmp, final)
    except OSError:
        if not (final.is_dir() and (complete is None or complete(final))):
            raise
        logger.info("%s was published concurrently; keeping the other result", final)
        shutil.rmtree(tmp, ignore_errors=True)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return final
