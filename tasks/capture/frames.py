"""Frame sources: one per camera, a video decoded with OpenCV or a folder of images, indexed by
timestamp (0-based frame number)."""

from __future__ import annotations

import logging
import os
import struct
import threading
from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
from edgerecon.tasks.errors import SessionError

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

# The most pixels a frame may have (16384 x 16384): a header that claims more is refused before decoding
# (OpenCV would try to allocate it, or abort with its own assertion at 2**30).
MAX_FRAME_PIXELS = 2**28

# (resolved path, size, mtime_ns) -> frames that decode; a rewritten file gets a new key.
_DECODABLE: dict[tuple[str, int, int], int] = {}


class FrameSource(Protocol):
    path: Path
    camera: str

    def __len__(self) -> int: ...

    def read(self, index: int) -> np.ndarray: ...

    def size(self) -> tuple[int, int]: ...


class ImageFiles(ABC):
    """What the sources whose frames are image files in a folder share: the folder and camera, and a
    frame read in colour or decoded straight to 8-bit gray (`read_gray`, what the DD reads), both through
    the source's `_imread`."""

    def __init__(self, path: Path, camera: str) -> None:
        self.path = Path(path)
        self.camera = camera

    def read(self, index: int) -> np.ndarray:
        return self._imread(index, cv2.IMREAD_COLOR)

    def read_gray(self, index: int) -> np.ndarray:
        """The frame's luma only, decoded straight to 8-bit gray (what the DD reads)."""
        return self._imread(index, cv2.IMREAD_GRAYSCALE)

    @abstractmethod
    def _imread(self, index: int, flag: int) -> np.ndarray: ...

    def read_luma(self, index: int, step: int = 1) -> Luma:
        """The frame's luma as the DD reads it (`Luma`): equal to `read_gray`, pixel for pixel, but a plain
        24-bit BMP is decoded only as far as the DD asks."""
        return luma_of(self.read_gray(index), step)


class ImageFolderSource(ImageFiles):
    """A folder of images; timestamp i is the i-th file in sorted order."""

    kind = "image folder"

    def __init__(self, path: Path, camera: str) -> None:
        super().__init__(path, camera)
        if not self.path.is_dir():
            raise SessionError("image folder does not exist", file=self.path, camera=camera)
        self.files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)

    def __len__(self) -> int:
        return len(self.files)

    def _imread(self, index: int, flag: int) -> np.ndarray:
        self._imread_check(index)
        return imread(self.files[index], flag, camera=self.camera, timestamp=index)

    def read_luma(self, index: int, step: int = 1) -> Luma:
        self._imread_check(index)
        return imread_luma(self.files[index], step, camera=self.camera, timestamp=index)

    def _imread_check(self, index: int) -> None:
        if not 0 <= index < len(self.files):
            raise SessionError(
                f"no frame {index}: the folder holds {len(self.files)} images",
                file=self.path,
                camera=self.camera,
                timestamp=index,
            )

    def size(self) -> tuple[int, int]:
        if not self.files:
            raise SessionError("image folder is empty", file=self.path, camera=self.camera)
        img = self.read(0)
        return img.shape[1], img.shape[0]


class VideoSource:
    """A video file. Decoding is sequential with a small cache; a backwards jump seeks."""

    kind = "video"

    def __init__(self, path: Path, camera: str, cache_frames: int = 4) -> None:
        self.path = Path(path)
        self.camera = camera
        if not self.path.is_file():
            raise SessionError("video file does not exist", file=self.path, camera=camera)
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise SessionError(
                "video cannot be opened: unreadable, an unsupported codec, or truncated so that its index "
                "(an mp4's moov atom) is lost",
                file=self.path,
                camera=camera,
            )
        self._declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self._width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        self._height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        cap.release()
        if self._declared <= 0 or self._width <= 0:
            raise SessionError("video holds no decodable frames", file=self.path, camera=camera)
        self._cache_frames = cache_frames
        self._decodable: int | None = None
        self._reset_readers()

    def _reset_readers(self) -> None:
        # One cv2.VideoCapture per thread: FFmpeg's frame-threaded decoder aborts the process
        # (`fctx->async_lock` assertion, SIGABRT) when two threads share one capture, as two Dask
        # threads of one worker do with a cached session. The decoded-frame cache is shared, under a lock.
        self._local = threading.local()
        self._captures: list[cv2.VideoCapture] = []
        self._lock = threading.Lock()
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()

    def __len__(self) -> int:
        return self.decodable_frames()

    @property
    def declared_frames(self) -> int:
        return self._declared

    def decodable_frames(self) -> int:
        """Frames that really decode (a truncated file declares more than it holds), by a grab loop
        (about 0.2 s per 100 frames of 1080p on a free core). Cached per process by path, size and
        mtime, so opening the same session again costs nothing."""
        if self._decodable is None:
            st = self.path.stat()
            key = (str(self.path.resolve()), st.st_size, st.st_mtime_ns)
            if key not in _DECODABLE:
                cap = cv2.VideoCapture(str(self.path))
                n = 0
                while cap.grab():
                    n += 1
                cap.release()
                _DECODABLE[key] = n
            self._decodable = _DECODABLE[key]
        return self._decodable

    def size(self) -> tuple[int, int]:
        return self._width, self._height

    def read(self, index: int) -> np.ndarray:
        with self._lock:
            hit = self._cache.get(index)
        if hit is not None:
            return hit
        if index < 0:
            raise SessionError(f"no frame {index}", file=self.path, camera=self.camera, timestamp=index)
        local = self._local
        cap: cv2.VideoCapture | None = getattr(local, "cap", None)
        if cap is None or index < local.next:
            if cap is not None:
                cap.release()
            cap = cv2.VideoCapture(str(self.path))
            local.cap, local.next = cap, 0
            with self._lock:
                self._captures.append(cap)
            if index > 0:
                cap.set(cv2.CAP_PROP_POS_FRAMES, index)
                local.next = int(cap.get(cv2.CAP_PROP_POS_FRAMES))
        while local.next < index:
            if not cap.grab():
                break
            local.next += 1
        ok, frame = cap.read()
        if not ok or frame is None:
            raise SessionError(
                f"frame {index} does not decode: the video is truncated or corrupt "
                f"(it declares {self._declared} frames)",
                file=self.path,
                camera=self.camera,
                timestamp=index,
            )
        local.next = index + 1
        with self._lock:
            self._cache[index] = frame
            while len(self._cache) > self._cache_frames:
                self._cache.popitem(last=False)
        return frame

    def close(self) -> None:
        """Release every thread's capture."""
        with self._lock:
            caps, self._captures = self._captures, []
            self._local = threading.local()
        for cap in caps:
            cap.release()

    def __getstate__(self) -> dict[str, object]:
        # Sources travel to Dask workers: drop the open captures and the lock, reopen lazily there.
        state = self.__dict__.copy()
        for k in ("_local", "_captures", "_lock", "_cache"):
            state.pop(k, None)
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._reset_readers()


class SingleImageSource:
    """One image file: a camera with a single frame (timestamp 0), as in Middlebury's static views."""

    kind = "image"

    def __init__(self, path: Path, camera: str) -> None:
        self.path = Path(path)
        self.camera = camera
        if not self.path.is_file():
            raise SessionError("image file does not exist", file=self.path, camera=camera)
        self._size: tuple[int, int] | None = None

    def __len__(self) -> int:
        return 1

    def read(self, index: int) -> np.ndarray:
        if index != 0:
            raise SessionError(
                f"no frame {index}: a single image holds only frame 0",
                file=self.path,
                camera=self.camera,
                timestamp=index,
            )
        return imread(self.path, cv2.IMREAD_COLOR, camera=self.camera, timestamp=index)

    def size(self) -> tuple[int, int]:
        if self._size is None:
            img = self.read(0)
            self._size = (img.shape[1], img.shape[0])
        return self._size


_ROTATE = {1: cv2.ROTATE_90_CLOCKWISE, 2: cv2.ROTATE_180, 3: cv2.ROTATE_90_COUNTERCLOCKWISE}


class RotatedSource:
    """Another source's frames turned by `turns` quarter turns clockwise (-1 = counter-clockwise), as
    caliscope's `rotation_count` asks; pair it with `Camera.rotated(turns)`."""

    def __init__(self, inner: FrameSource, turns: int) -> None:
        self.inner = inner
        self.turns = int(turns) % 4
        self.path = inner.path
        self.camera = inner.camera
        turn = {1: "90 deg clockwise", 2: "180 deg", 3: "90 deg counter-clockwise"}.get(self.turns, "not")
        self.kind = f"{getattr(inner, 'kind', type(inner).__name__)}, turned {turn}"

    def __len__(self) -> int:
        return len(self.inner)

    def read(self, index: int) -> np.ndarray:
        img = self.inner.read(index)
        return img if self.turns == 0 else cv2.rotate(img, _ROTATE[self.turns])

    def read_gray(self, index: int) -> np.ndarray:
        img = read_gray(self.inner, index)
        return img if self.turns == 0 else cv2.rotate(img, _ROTATE[self.turns])

    def size(self) -> tuple[int, int]:
        w, h = self.inner.size()
        return (h, w) if self.turns % 2 else (w, h)


def imread(
    path: Path, flag: int = cv2.IMREAD_COLOR, *, camera: str | None = None, timestamp: int | None = None
) -> np.ndarray:
    """Decode one image file. Its header's size is checked first (PNG, JPEG, BMP): a file whose header
    claims more than MAX_FRAME_PIXELS, or that does not decode, is a SessionError naming the file,
    camera and timestamp, never an OpenCV error."""
    where: dict[str, Any] = {"file": path, "camera": camera, "timestamp": timestamp}
    data = _image_bytes(path, where)
    if flag == cv2.IMREAD_GRAYSCALE:
        layout = _plain_bmp(data)
        if layout is not None and _bmp_shortcuts()[0]:
            return _bmp_pixels(data, layout).full()
    return _imdecode(data, flag, where)


def imread_luma(
    path: Path, step: int = 1, *, camera: str | None = None, timestamp: int | None = None
) -> Luma:
    """`imread(path, cv2.IMREAD_GRAYSCALE)` as a `Luma`: the same pixels, but a plain 24-bit BMP (what the
    renderer writes) is converted only where the DD looks (its extremes and every `step`-th pixel) until
    `Luma.full` is asked for."""
    where: dict[str, Any] = {"file": path, "camera": camera, "timestamp": timestamp}
    if step > 1 and _bmp_shortcuts()[1]:
        try:
            with open(path, "rb", buffering=0) as fh:
                stat = os.fstat(fh.fileno())
                layout = _plain_bmp_header(fh.read(54), stat.st_size)
                if layout is not None and layout[1] * layout[2] <= MAX_FRAME_PIXELS:
                    return _BmpStream(Path(path), layout, stat, where).luma(fh, step)
        except OSError as exc:
            raise SessionError(f"image cannot be read: {exc.strerror or exc}", **where) from exc
    data = _image_bytes(path, where)
    layout = _plain_bmp(data)
    if layout is None or not _bmp_shortcuts()[0]:
        return luma_of(_imdecode(data, cv2.IMREAD_GRAYSCALE, where), step)
    return luma_of(_bmp_pixels(data, layout).full(), step)


def _image_bytes(path: Path, where: dict[str, Any]) -> np.ndarray:
    """The file's bytes, once its header's size is checked (a SessionError naming the file otherwise)."""
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as exc:
        raise SessionError(f"image cannot be read: {exc.strerror or exc}", **where) from exc
    size = header_size(data[: 1 << 16].tobytes())
    if size is not None and size[0] * size[1] > MAX_FRAME_PIXELS:
        raise SessionError(
            f"image header claims {size[0]}x{size[1]} pixels; a frame may hold at most {MAX_FRAME_PIXELS} "
            "(a corrupt or hostile file): not decoded",
            **where,
        )
    return data


def _imdecode(data: np.ndarray, flag: int, where: dict[str, Any]) -> np.ndarray:
    try:
        img = cv2.imdecode(data, flag) if data.size else None
    except cv2.error as exc:
        raise SessionError(f"image does not decode: {str(exc).strip().splitlines()[-1]}", **where) from exc
    if img is None:
        raise SessionError("image is unreadable (empty, truncated or not an image)", **where)
    return img


def header_size(head: bytes) -> tuple[int, int] | None:
    """(width, height) from the first bytes of a PNG, JPEG or BMP file; None for other formats or a
    header too short to tell (the decoder then decides)."""
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24 and head[12:16] == b"IHDR":
        w, h = struct.unpack(">II", head[16:24])
        return int(w), int(h)
    if head[:2] == b"BM" and len(head) >= 26:
        w, h = struct.unpack("<ii", head[18:26])
        return int(w), abs(int(h))  # a negative height is a top-down bitmap
    if head[:2] == b"\xff\xd8":
        return _jpeg_size(head)
    return None


def _jpeg_size(head: bytes) -> tuple[int, int] | None:
    i = 2
    while i + 9 <= len(head):
        if head[i] != 0xFF:
            return None
        marker = head[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
            i += 1 if marker == 0xFF else 2
            continue
        (length,) = struct.unpack(">H", head[i + 2 : i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # a start-of-frame segment
            h, w = struct.unpack(">HH", head[i + 5 : i + 9])
            return int(w), int(h)
        i += 2 + length
    return None


class Luma:
    """One frame's 8-bit luma as the difference detector reads it (paper Sec. 4.2): `lo` and `hi`, the least
    and greatest grey level of the whole frame (they fix its normalisation); `sample`, the pixels of every
    `step`-th row and column from step // 2 (the whole frame when step is 1); `full()`, every pixel, made on
    the first call only. `width` x `height` is the frame's size."""

    __slots__ = ("_full", "height", "hi", "lo", "sample", "step", "width")

    def __init__(
        self,
        lo: int,
        hi: int,
        step: int,
        sample: np.ndarray,
        size: tuple[int, int],
        full: np.ndarray | Callable[[], np.ndarray],
    ) -> None:
        self.lo, self.hi, self.step, self.sample = lo, hi, step, sample
        self.width, self.height = size
        self._full = full

    def full(self) -> np.ndarray:
        if not isinstance(self._full, np.ndarray):
            self._full = self._full()
        return self._full

    @property
    def has_full(self) -> bool:
        return isinstance(self._full, np.ndarray)


def luma_of(gray: np.ndarray, step: int = 1) -> Luma:
    """A decoded 8-bit gray frame as a `Luma` (its sample as `difference.prepare` strides it)."""
    if not isinstance(gray, np.ndarray) or gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"{getattr(gray, 'shape', None)=} but expected an 8-bit gray frame (H, W)")
    if step < 1:
        raise ValueError(f"{step=} but expected a sampling step >= 1")
    lo, hi, _, _ = cv2.minMaxLoc(gray) if gray.size else (0, 0, None, None)
    s0 = step // 2
    sample = gray if step == 1 else np.ascontiguousarray(gray[s0::step, s0::step])
    return Luma(int(lo), int(hi), step, sample, (gray.shape[1], gray.shape[0]), gray)


def read_luma(source: FrameSource, index: int, step: int = 1) -> Luma:
    """Frame `index` of `source` as a `Luma`: equal to `luma_of(read_gray(source, index), step)`, through
    the source's own `read_luma` where it has one (an image folder's BMP frames decode lazily)."""
    fn = getattr(source, "read_luma", None)
    if fn is not None:
        return fn(index, step)
    return luma_of(read_gray(source, index), step)


# ---------------------------------------------------------------------------------- plain 24-bit BMP
# OpenCV decodes a 24-bit BMP to gray with its own scalar loop (icvCvt_BGR2Gray_8u_C3C1R: the luma
# (1868 B + 9617 G + 4899 R + 8192) >> 14), about 4x the time of decoding it in colour. Two faster OpenCV
# paths are used instead, each only once `_bmp_shortcuts` has checked it against that decoder on every one
# of the 2**24 colours (the proof, per process and OpenCV build): the Y channel of COLOR_BGR2YCrCb equals
# it exactly, and COLOR_BGR2GRAY (SIMD, 3x cheaper again) is within one grey level of it. The second
# finds in which rows a frame's extremes can lie (`_BmpStream`), so that only those rows and the DD's
# sample are converted exactly.


class _BmpPixels:
    """The BGR pixels of a plain 24-bit BMP in its file's row order, viewed in place."""

    def __init__(self, bgr: np.ndarray, bottom_up: bool) -> None:
        self.bgr, self.bottom_up = bgr, bottom_up

    def full(self) -> np.ndarray:
        y = _exact_luma(self.bgr)
        return cv2.flip(y, 0) if self.bottom_up else y


# Rows read at a time: a 1080p BMP in three stripes. Fewer, larger calls than cache-sized stripes (512 KB
# was 30 % slower in the DD on this box: Python's cost per stripe is in the same range as the conversion).
_STRIPE_BYTES = 1 << 21
_scratch = threading.local()  # per thread: the stripe buffer, reused from frame to frame (no page faults)


class _BmpStream:
    """A plain 24-bit BMP read for the DD in stripes of rows, once, in this thread's buffers: its extremes
    and sample without holding (or faulting in) the whole frame. The extremes are found stripe by stripe
    as the rows are read (`_stripe_extremes`): only the pixels whose COLOR_BGR2GRAY level could hide an
    exact level darker or brighter than found so far are converted exactly. The full frame is read again
    when asked for (`_exact_frame`), and refused (SessionError) if the file changed since."""

    def __init__(
        self, path: Path, layout: tuple[int, int, int, bool], stat: os.stat_result, where: dict[str, Any]
    ) -> None:
        self.path, self.layout, self.where = path, layout, where
        self.stamp = (stat.st_ino, stat.st_size, stat.st_mtime_ns)

    def luma(self, fh: Any, step: int) -> Luma:
        _, w, h, bottom_up = self.layout
        row, s0 = _bmp_row_bytes(w), step // 2
        if s0 >= h or s0 >= w:
            return luma_of(self.full(), step)
        k = max(1, _STRIPE_BYTES // row)
        buf = getattr(_scratch, "stripe", None)
        if buf is None or buf.size < k * row:
            buf = _scratch.stripe = np.empty(k * row, np.uint8)
        gbuf = getattr(_scratch, "gray", None)
        if gbuf is None or gbuf.size < k * w:
            gbuf = _scratch.gray = np.empty(k * w, np.uint8)
        picked = np.empty((len(range(s0, h, step)), len(range(s0, w, step)), 3), np.uint8)  # file row order
        done, lo, hi = 0, 256, -1  # lo, hi: the exact extremes of the pixels converted so far
        for r0 in range(0, h, k):
            n = min(k, h - r0)
            px = self._rows(fh, r0, n, buf)
            lo, hi = _stripe_extremes(
                px, cv2.cvtColor(px, cv2.COLOR_BGR2GRAY, dst=gbuf[: n * w].reshape(n, w)), lo, hi
            )
            # The upright frame's rows s0, s0 + step, ...: file rows h - 1 - s0 - i * step when bottom-up.
            rows = px[((h - 1 - s0 if bottom_up else s0) - r0) % step :: step]
            if rows.shape[0]:
                _pick_columns(rows, step, picked[done : done + rows.shape[0]])
                done += rows.shape[0]
        sample = _exact_luma(picked)  # converted once, not stripe by stripe
        sample = cv2.flip(sample, 0) if bottom_up else sample
        return Luma(lo, hi, step, sample, (w, h), self.full)

    def _rows(self, fh: Any, r0: int, n: int, buf: np.ndarray) -> np.ndarray:
        off, w, _, _ = self.layout
        row = _bmp_row_bytes(w)
        out = buf[: n * row]
        fh.seek(off + r0 * row)
        got = 0
        while got < out.size:
            k = fh.readinto(memoryview(out.data)[got:])
            if not k:
                raise SessionError("image file shrank while it was read", **self.where)
            got += k
        return out.reshape(n, row)[:, : w * 3].reshape(n, w, 3)

    def full(self) -> np.ndarray:
        try:
            with open(self.path, "rb", buffering=0) as fh:
                st = os.fstat(fh.fileno())
                if (st.st_ino, st.st_size, st.st_mtime_ns) != self.stamp:
                    raise SessionError("image file changed after its frame was read", **self.where)
                return self._exact_frame(fh)
        except OSError as exc:
            raise SessionError(f"image cannot be read: {exc.strerror or exc}", **self.where) from exc

    def _exact_frame(self, fh: Any) -> np.ndarray:
        """Every pixel's exact luma, upright, converted a stripe at a time in this thread's buffers."""
        _, w, h, bottom_up = self.layout
        row = _bmp_row_bytes(w)
        k = max(1, _STRIPE_BYTES // row)
        buf = getattr(_scratch, "stripe", None)
        if buf is None or buf.size < k * row:
            buf = _scratch.stripe = np.empty(k * row, np.uint8)
        ycc = getattr(_scratch, "ycc", None)
        if ycc is None or ycc.size < k * w * 3:
            ycc = _scratch.ycc = np.empty(k * w * 3, np.uint8)
        out = np.empty((h, w), np.uint8)
        for r0 in range(0, h, k):
            n = min(k, h - r0)
            y = cv2.cvtColor(
                self._rows(fh, r0, n, buf), cv2.COLOR_BGR2YCrCb, dst=ycc[: n * w * 3].reshape(n, w, 3)
            )
            if bottom_up:  # file rows r0.. are the upright frame's rows h - 1 - r0, ...
                cv2.flip(cv2.extractChannel(y, 0), 0, dst=out[h - r0 - n : h - r0])
            else:
                cv2.extractChannel(y, 0, dst=out[r0 : r0 + n])
        return out


# Above this many pixels of a stripe that may hold a new extreme, the stripe is converted whole.
_CANDIDATES_MAX = 2048


def _stripe_extremes(px: np.ndarray, gray: np.ndarray, lo: int, hi: int) -> tuple[int, int]:
    """The exact least and greatest level so far, `lo` and `hi`, updated with a stripe of BGR rows `px`
    whose COLOR_BGR2GRAY is `gray`. Every pixel's COLOR_BGR2GRAY level is within one of its exact level,
    so a pixel can be darker than `lo` only if its COLOR_BGR2GRAY level is at most `lo`: the stripe's
    COLOR_BGR2GRAY darkest pixel and those (none once `lo` is 0, or when it is below the stripe's least
    level) are converted exactly; the same for the brightest."""
    lo_a, hi_a, (xl, yl), (xh, yh) = cv2.minMaxLoc(gray)
    ends = _exact_luma(np.stack([px[yl, xl], px[yh, xh]])[None]).reshape(-1)
    lo, hi = min(lo, int(ends[0])), max(hi, int(ends[1]))
    masks = []
    if lo > 0 and lo_a <= lo:  # 255 where gray <= lo
        masks.append(cv2.threshold(gray, lo, 255, cv2.THRESH_BINARY_INV)[1])
    if hi < 255 and hi_a >= hi:  # 255 where gray >= hi
        masks.append(cv2.threshold(gray, hi - 1, 255, cv2.THRESH_BINARY)[1])
    if not masks:
        return lo, hi
    mask = masks[0] if len(masks) == 1 else cv2.bitwise_or(masks[0], masks[1])
    count = cv2.countNonZero(mask)
    if count == 0:
        return lo, hi
    if count > _CANDIDATES_MAX:
        levels = _exact_luma(px)
    else:  # every candidate is a pixel of the frame, so its exact level may stand for an extreme
        xy = np.asarray(cv2.findNonZero(mask), np.intp).reshape(-1, 2)
        levels = _exact_luma(np.ascontiguousarray(px[xy[:, 1], xy[:, 0]])[None])
    least, greatest, _, _ = cv2.minMaxLoc(levels)
    return min(lo, int(least)), max(hi, int(greatest))


def _pick_columns(rows: np.ndarray, step: int, out: np.ndarray) -> None:
    """Columns step // 2, step // 2 + step, ... of BGR `rows`, written into `out`."""
    w = rows.shape[1]
    if w % step == 0:  # INTER_NEAREST_EXACT at an integer ratio takes columns s0, s0 + step, ...
        cv2.resize(rows, (w // step, rows.shape[0]), dst=out, interpolation=cv2.INTER_NEAREST_EXACT)
    else:
        out[...] = rows[:, step // 2 :: step]


def _plain_bmp(data: np.ndarray) -> tuple[int, int, int, bool] | None:
    """(pixel offset, width, height, bottom-up) of an uncompressed 24-bit BMP whose pixels all lie in
    `data`; None for anything else (it is left to OpenCV's decoder)."""
    return _plain_bmp_header(data[:54].tobytes(), int(data.size))


def _plain_bmp_header(head: bytes, size: int) -> tuple[int, int, int, bool] | None:
    """`_plain_bmp` from the file's first 54 bytes and its size."""
    if len(head) < 54 or head[:2] != b"BM":
        return None
    off, dib = struct.unpack("<II", head[10:18])
    w, h = struct.unpack("<ii", head[18:26])
    planes, bpp, compression = struct.unpack("<HHI", head[26:34])
    if dib not in (40, 108, 124) or planes != 1 or bpp != 24 or compression != 0 or w <= 0 or h == 0:
        return None
    if off < 14 + dib or off + _bmp_row_bytes(w) * abs(h) > size:
        return None
    return off, w, abs(h), h > 0


def _bmp_row_bytes(width: int) -> int:
    return (width * 3 + 3) // 4 * 4


def _bmp_pixels(data: np.ndarray, layout: tuple[int, int, int, bool]) -> _BmpPixels:
    off, w, h, bottom_up = layout
    row = _bmp_row_bytes(w)
    bgr = data[off : off + row * h].reshape(h, row)[:, : w * 3].reshape(h, w, 3)
    return _BmpPixels(bgr, bottom_up)


def _exact_luma(bgr: np.ndarray) -> np.ndarray:
    return cv2.extractChannel(cv2.cvtColor(bgr, cv2.COLOR_BGR2YCrCb), 0)


@lru_cache(maxsize=1)
def _bmp_shortcuts() -> tuple[bool, bool]:
    """(COLOR_BGR2YCrCb's Y equals OpenCV's BMP gray decode, COLOR_BGR2GRAY is within one level of it),
    each checked on all 2**24 colours, laid out 1021 wide so that the SIMD body and the scalar tail of
    each conversion both see colours (about 0.3 s, once per process)."""
    width = 1021
    every = np.empty((1 << 16, 256, 3), np.uint8)  # row g + 256 r holds the colours (0..255, g, r)
    every[:, :, 0] = np.arange(256, dtype=np.uint8)
    rows = np.arange(1 << 16)
    every[:, :, 1] = (rows & 255).astype(np.uint8)[:, None]
    every[:, :, 2] = (rows >> 8).astype(np.uint8)[:, None]
    flat = every.reshape(-1, 3)
    bgr = np.concatenate([flat, flat[: (-flat.shape[0]) % width]]).reshape(-1, width, 3)
    ok, buf = cv2.imencode(".bmp", bgr)
    decoded = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if ok else None
    if decoded is None or not np.array_equal(_exact_luma(bgr), decoded):
        logger.info("BMP luma shortcut off: COLOR_BGR2YCrCb's Y differs from the BMP decoder's gray")
        return False, False
    near = cv2.absdiff(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), decoded)
    return True, int(near.max()) <= 1


def read_gray(source: FrameSource, index: int) -> np.ndarray:
    """Frame `index` of `source` as 8-bit gray, in the cheapest form the source allows: image files decode
    straight to luma; a video's frame is decoded once in colour (shared with the reconstruction through
    the source's cache) and converted."""
    fn = getattr(source, "read_gray", None)
    if fn is not None:
        return fn(index)
    return cv2.cvtColor(source.read(index), cv2.COLOR_BGR2GRAY)


def open_source(path: Path, camera: str, turns: int = 0) -> FrameSource:
    """A video file, an image folder or a single image file, by what the path is; frames turned by
    `turns` quarter turns clockwise when non-zero."""
    path = Path(path)
    src: FrameSource
    if path.is_dir():
        src = ImageFolderSource(path, camera)
    elif path.suffix.lower() in IMAGE_SUFFIXES:
        src = SingleImageSource(path, camera)
    else:
        src = VideoSource(path, camera)
    return RotatedSource(src, turns) if int(turns) % 4 else src


def resize(image: np.ndarray, r: float) -> np.ndarray:
    """Resize by ratio r in (0, 1] to the size `camera.scaled_size` gives (INTER_AREA)."""
    from edgerecon.tasks.capture.camera import scaled_size

    if not (0.0 < r <= 1.0):
        raise ValueError(f"resizing ratio must be in (0, 1], got {r=}")
    if r == 1.0:
        return image
    h, w = image.shape[:2]
    return cv2.resize(image, scaled_size(w, h, r), interpolation=cv2.INTER_AREA)
