"""Per-camera person masks from a learned model on the CPU (issue 20, "everyone in the scene").

Motion masks miss whoever stands still. A person segmenter finds them in each frame on its own; the
reconstruction takes the union of both (`union_masks`). One interface, `PersonSegmenter` (a `name` and
`masks(image_bgr) -> bool HxW`), so another model can replace this one.

The model: MediaPipe's selfie segmentation (Google, Apache-2.0), the general 256x256 model, taken out of
the `mediapipe` 0.10.14 wheel at set-up (`install_model`) and run by OpenCV's own TFLite importer
(`cv2.dnn.readNetFromTFLite`). No new runtime: mediapipe or LiteRT would each bring their own (mediapipe
pins numpy, protobuf and OpenCV builds of its own and would displace ours); OpenCV is already here, and
numpy, protobuf and OpenCV stay untouched. On disk: 0.50 MB, the two model files of 0.25 MB (the
landscape variant, 256x144, is installed beside the general one but not used); the 35.7 MB wheel is
downloaded once at set-up into a temporary folder, read with zipfile and deleted, never installed.

Input as MediaPipe's own graph feeds it: the image stretched to 256x256 (no letterbox), RGB in [0, 1],
NCHW (OpenCV 5.1 rejects NHWC); the output is a (1, 1, 256, 256) probability map. The net's shapes are
fixed (other input sizes fail).

Everyone in frame: the model wants a person to fill much of its input. On the whole 1080x1920 frame the
still bystander far in the background of pose2sim_single (cam01 and cam02, 380-475 px tall, 50-63 px of
the model's 256) stays below 0.5 in all 8 frames (frames 0, 25, 50, 75; at most 0.23). So it also runs on
zoomed windows: half the frame's width and height, 2x2 (`SelfieOptions.grid`, `zoom`), frame-shaped and
stretched like the whole frame. Each pixel keeps the maximum probability of the passes that cover it and is
a person where that exceeds `threshold` (0.5, the midpoint of a probability). Tried on pose2sim_single and
dropped: squares of the frame's width, 2 or 3 along its long side (the bystander then 85-110 px of 256,
still at most 0.45); full-width 16:9 windows with the landscape model (unseen); windows of a third of the
frame, 4x4 (75 ms a frame; cam02's bystander in all four frames below, cam01's in none: 640 px windows cut
her, 475 px tall, in every one).

A zoomed window cuts through whoever is larger than it, and the model completes a cut person into the
background beside it (on cam04 a blue mat next to a hand at a window's edge came out as 5 % of the frame,
at probability > 0.9). So a window keeps only the components of its map (above `halo`, 0.3, so that the
faint bridge between the cut hand and the invented body joins them) that touch no window edge lying inside
the frame; whoever a window cuts is the whole frame's to find. Components smaller than `min_share` of the
frame (0.1 %) are dropped as specks.

Measured on pose2sim_single (frames 0, 25, 50 and 75 of the 4 cameras, 1080x1920 and 1088x1920, one core,
`cv2.setNumThreads(1)`, OpenCV 5.1.0, this 2-core box, 3 runs): 23.1 ms a frame mean, 23.5 ms max (5
passes of ~4.3 ms). The moving person is one component in all 16 frames (3.0-11.5 % of the frame; cam02's
at frame 50 loses part of the torso, 3.0 %). The still bystander, a woman far in the background, is found
by cam01 in 4 of 4 frames (1.7-1.9 %) and by cam02 in 3 of 4 (0.7-1.0 %; missed at frame 50); the whole
frame alone finds her in none. Beyond the people: components of 0.5-0.7 % on cam04 in 3 of 4 frames (the
wooden box, the cable on the mat), and patches of mat next to the person's feet in cam02 and cam04.

Known limit: it is a person model, and the renderer's box-shaped actors are not people to it. On the
`walk` and `handshake` scenes (640x360, 5 cameras, timestamp 1) it finds none of the actors and marks
0.5-3.2 % of each frame elsewhere (textured floor, boxes) at probabilities as high as on real people:
rendered scenes cannot test it (the tests use pose2sim_single and skip without it), and on them a union
with its masks only adds false foreground.

One `cv2.dnn.Net` must not run in two threads at once: with four threads sharing one, 115 of 400 forward
passes returned wrong maps and 266 raised (OpenCV 5.1.0). Dask workers run threads, so every thread loads
its own net (`threading.local`, once per thread and model file).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import sys
import threading
import time
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import cv2
import numpy as np
from edgerecon.tasks.atomic import write_bytes_atomic, write_json_atomic
from edgerecon.tasks.errors import PersonModelError

logger = logging.getLogger(__name__)

# Where the model is: this path when set, else `<sys.prefix>/share/edgerecon/models/` (the set-up of `./run`).
ENV_PERSON_MODEL = "EDGERECON_PERSON_MODEL"
MODEL_FILE = "selfie_segmentation.tflite"
LANDSCAPE_FILE = "selfie_segmentation_landscape.tflite"
MODEL_INFO = "MODEL.json"  # written last by install_model: its presence means installed
LICENCE_FILE = "LICENSE"

# Where the files come from. The sha256 pins the exact files measured above; `./run` downloads this
# requirement's cp311 manylinux2014 x86_64 wheel whatever the machine, so the same files arrive everywhere.
SOURCE_PACKAGE = "mediapipe"
SOURCE_VERSION = "0.10.14"
MODEL_REQUIREMENT = f"{SOURCE_PACKAGE}=={SOURCE_VERSION}"
LICENCE = "Apache-2.0"
_MEMBER_DIR = "mediapipe/modules/selfie_segmentation/"
_LICENCE_MEMBER = f"{SOURCE_PACKAGE}-{SOURCE_VERSION}.dist-info/LICENSE"
MODEL_SHA256 = {
    MODEL_FILE: "9ee168ec7c8f2a16c56fe8e1cfbc514974cbbb7e434051b455635f1bd1462f5c",
    LANDSCAPE_FILE: "a77d03f4659b9f6b6c1f5106947bf40e99d7655094b6527f214ea7d451106edd",
}
_INPUT = 256  # the general model's input and output side


class PersonSegmenter(Protocol):
    """What the reconstruction needs of a person model: a name for records and logs, and per frame a mask."""

    @property
    def name(self) -> str: ...

    def masks(self, image_bgr: np.ndarray) -> np.ndarray:
        """A bool (H, W) mask of the people in an (H, W, 3) uint8 BGR frame."""
        ...


@dataclass(frozen=True)
class SelfieOptions:
    """How `SelfieSegmenter` covers a frame and turns probabilities into a mask (module docstring)."""

    threshold: float = 0.5  # a pixel is a person where its highest probability exceeds this
    grid: tuple[int, int] = (2, 2)  # zoomed windows along the height and the width; (0, 0): whole frame only
    zoom: float = 2.0  # a window is the frame's height and width divided by this
    halo: float = 0.3  # a window's components are taken down to this probability for the edge test
    min_share: float = 0.001  # components smaller than this share of the frame are dropped (0: keep all)

    def __post_init__(self) -> None:
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"{self.threshold=} but expected 0 < threshold < 1")
        if not 0.0 < self.halo <= self.threshold:
            raise ValueError(f"{self.halo=} but expected 0 < halo <= threshold ({self.threshold})")
        if not 0.0 <= self.min_share < 1.0:
            raise ValueError(f"{self.min_share=} but expected 0 <= min_share < 1")
        if not self.zoom >= 1.0:
            raise ValueError(f"{self.zoom=} but expected zoom >= 1")
        rows, cols = self.grid
        if (rows, cols) != (0, 0) and min(rows, cols) < math.ceil(self.zoom - 1e-9):
            # fewer windows than the zoom leave parts of the frame that no window covers
            raise ValueError(f"{self.grid=} but at {self.zoom=} each side needs >= {math.ceil(self.zoom)}")


class Window(NamedTuple):
    """A zoomed window of a frame, in pixels."""

    y: int
    x: int
    height: int
    width: int


def zoom_windows(height: int, width: int, options: SelfieOptions) -> list[Window]:
    """The zoomed windows of an (height, width) frame: `options.grid` windows of the frame's size divided
    by `options.zoom`, spread evenly from edge to edge (they overlap when the grid exceeds the zoom)."""
    rows, cols = options.grid
    if rows == 0:
        return []
    wh = max(1, round(height / options.zoom))
    ww = max(1, round(width / options.zoom))
    ys = np.linspace(0, height - wh, rows).round().astype(int) if rows > 1 else [0]
    xs = np.linspace(0, width - ww, cols).round().astype(int) if cols > 1 else [0]
    return [Window(int(y), int(x), wh, ww) for y in ys for x in xs]


@dataclass(frozen=True)
class SelfieSegmenter:
    """MediaPipe's selfie segmentation through `cv2.dnn`, on the whole frame and zoomed windows (module
    docstring). Holds only the model's path and the options (it pickles to Dask workers); the nets are
    loaded per thread on first use."""

    model_path: Path
    options: SelfieOptions = field(default_factory=SelfieOptions)

    @property
    def name(self) -> str:
        rows, cols = self.options.grid
        return f"selfie-segmentation ({Path(self.model_path).name}, whole frame + {rows}x{cols} windows)"

    def load(self) -> SelfieSegmenter:
        """Load this thread's net now (it checks the model runs); returns self."""
        _net(Path(self.model_path))
        return self

    def masks(self, image_bgr: np.ndarray) -> np.ndarray:
        """The people in an (H, W, 3) uint8 BGR frame as a bool (H, W) mask."""
        img = _checked_frame(image_bgr)
        h, w = img.shape[:2]
        opt = self.options
        net = _net(Path(self.model_path))
        q = max(1, min(h, w) // _INPUT)  # probabilities are kept at about the model's own resolution
        ch, cw = -(-h // q), -(-w // q)
        prob = cv2.resize(_forward(net, img), (cw, ch), interpolation=cv2.INTER_LINEAR)
        for win in zoom_windows(h, w, opt):
            p = _forward(net, img[win.y : win.y + win.height, win.x : win.x + win.width])
            p = _drop_cut(p, win, h, w, opt.halo)
            y0, x0 = round(win.y / q), round(win.x / q)
            y1 = max(y0 + 1, min(ch, round((win.y + win.height) / q)))
            x1 = max(x0 + 1, min(cw, round((win.x + win.width) / q)))
            view = prob[y0:y1, x0:x1]
            np.maximum(view, cv2.resize(p, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR), out=view)
        if opt.min_share > 0:
            _drop_specks(prob, opt.threshold, opt.min_share)
        if q == 1:
            return np.asarray(prob > opt.threshold)
        up = cv2.resize(cv2.convertScaleAbs(prob, alpha=255.0), (w, h), interpolation=cv2.INTER_LINEAR)
        return np.asarray(up > round(opt.threshold * 255))


def _checked_frame(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8 or min(img.shape[:2]) < 2:
        raise ValueError(f"{img.shape=} {img.dtype=} but expected an (H, W, 3) uint8 BGR frame, H, W >= 2")
    return img


def _forward(net: cv2.dnn.Net, image: np.ndarray) -> np.ndarray:
    """The model's (256, 256) probability map of an image (stretched to 256x256, RGB in [0, 1], NCHW)."""
    net.setInput(cv2.dnn.blobFromImage(image, 1.0 / 255.0, (_INPUT, _INPUT), swapRB=True))
    return np.asarray(net.forward())[0, 0]


def _drop_cut(prob: np.ndarray, win: Window, height: int, width: int, halo: float) -> np.ndarray:
    """A window's map without its components (above `halo`) that touch an edge of the window lying inside
    the frame: a person cut by the window, whom the model completes into the background beside it."""
    n, labels = cv2.connectedComponents((prob > halo).astype(np.uint8), connectivity=8)
    lab = np.asarray(labels, np.intp)
    if n <= 1:
        return prob
    cut = np.zeros(n, bool)
    if win.y > 0:
        cut[lab[0]] = True
    if win.y + win.height < height:
        cut[lab[-1]] = True
    if win.x > 0:
        cut[lab[:, 0]] = True
    if win.x + win.width < width:
        cut[lab[:, -1]] = True
    cut[0] = False  # the background
    return np.where(cut[lab], np.float32(0), prob) if cut.any() else prob


def _drop_specks(prob: np.ndarray, threshold: float, min_share: float) -> None:
    """Zero, in place, the components above `threshold` smaller than `min_share` of the map."""
    above = (prob > threshold).astype(np.uint8)
    _, labels, stats, _ = cv2.connectedComponentsWithStats(above, connectivity=8)
    small = np.asarray(stats)[:, cv2.CC_STAT_AREA] < min_share * prob.size
    small[0] = False
    if small.any():
        prob[small[np.asarray(labels, np.intp)]] = 0.0


# --- the nets: one per thread and model file (a cv2.dnn.Net is not thread-safe, module docstring) ---

_THREAD = threading.local()


def _net(path: Path) -> cv2.dnn.Net:
    """This thread's net of the model at `path` (loaded and checked on first use)."""
    nets: dict[Path, cv2.dnn.Net] | None = getattr(_THREAD, "nets", None)
    if nets is None:
        nets = _THREAD.nets = {}
    net = nets.get(path)
    if net is None:
        net = nets[path] = _load(path)
    return net


def _load(model: Path | bytes) -> cv2.dnn.Net:
    """A net of the model file (or its bytes), checked by one forward pass on a blank input."""
    where = "<bytes>" if isinstance(model, bytes) else model
    try:
        net = (
            cv2.dnn.readNetFromTFLite(np.frombuffer(model, np.uint8))
            if isinstance(model, bytes)
            else cv2.dnn.readNetFromTFLite(str(model))
        )
        net.setInput(np.zeros((1, 3, _INPUT, _INPUT), np.float32))
        shape = tuple(np.asarray(net.forward()).shape)
    except cv2.error as exc:
        raise PersonModelError(where, f"OpenCV {cv2.__version__} cannot run the model: {exc}") from exc
    if shape != (1, 1, _INPUT, _INPUT):
        raise PersonModelError(
            where, f"the model's output is {shape} but expected (1, 1, {_INPUT}, {_INPUT})"
        )
    return net


# --- where the model is, and the pipeline's entry points ---


def default_model_dir() -> Path:
    """`<sys.prefix>/share/edgerecon/models`: where `./run`'s set-up installs the model."""
    return Path(sys.prefix) / "share" / "edgerecon" / "models"


def model_path() -> Path:
    """The model file: $EDGERECON_PERSON_MODEL when set, else `default_model_dir() / MODEL_FILE`."""
    env = os.environ.get(ENV_PERSON_MODEL)
    return Path(env).expanduser() if env else default_model_dir() / MODEL_FILE


_told: set[Path] = set()  # missing model files already logged by this process
_told_lock = threading.Lock()


_chosen: list[PersonSegmenter] = []  # set_segmenter's choice for this process (empty: the installed model)


def set_segmenter(segmenter: PersonSegmenter | None) -> None:
    """Make `segmenter` the one the reconstruction uses in this process (`default_segmenter`), in place of
    the installed model; None returns to the installed model. Another model plugs in here."""
    _chosen[:] = [] if segmenter is None else [segmenter]


def default_segmenter(options: SelfieOptions | None = None) -> PersonSegmenter | None:
    """The segmenter chosen with `set_segmenter`, else the installed model (`model_path`) as a loaded
    `SelfieSegmenter`, or None when the file is absent (logged once per process and path: the pipeline then
    runs on motion masks only). A file that is there but does not run raises `PersonModelError`."""
    if _chosen:
        return _chosen[0]
    path = model_path()
    if not path.is_file():
        with _told_lock:
            first = path not in _told
            _told.add(path)
        if first:
            logger.warning(
                "no person-segmentation model at %s: the pipeline runs on motion masks only (people who "
                "stand still are missed). `./run test` or `./run demo` installs it in their set-up; or set "
                "%s to a %s",
                path,
                ENV_PERSON_MODEL,
                MODEL_FILE,
            )
        return None
    return SelfieSegmenter(path, options or SelfieOptions()).load()


def person_masks(
    images: Mapping[str, np.ndarray], segmenter: PersonSegmenter | None = None
) -> dict[str, np.ndarray] | None:
    """Each camera's person mask (bool, the frame's H x W) of a task's BGR frames keyed by camera id, with
    `segmenter` or else `default_segmenter()`; None when neither is there (motion masks only)."""
    seg = segmenter if segmenter is not None else default_segmenter()
    if seg is None:
        return None
    out = {}
    for cid, image in images.items():
        try:
            mask = seg.masks(image)
        except ValueError as exc:
            raise ValueError(f"camera {cid}: {exc}") from exc
        if mask.shape != np.shape(image)[:2] or mask.dtype != bool:
            raise ValueError(
                f"{seg.name} gave camera {cid} a {mask.dtype} mask of {mask.shape} for a frame of "
                f"{np.shape(image)[:2]}: expected bool of the frame's shape"
            )
        out[cid] = mask
    return out


def union_masks(
    a: Mapping[str, np.ndarray] | None, b: Mapping[str, np.ndarray] | None
) -> dict[str, np.ndarray]:
    """Per camera, True where either mask is non-zero (bool, new arrays). A camera in only one of them keeps
    that one's mask; None counts as no cameras. Masks of one camera must have the same shape."""
    a, b = a or {}, b or {}
    out: dict[str, np.ndarray] = {}
    for cid in [*a, *(c for c in b if c not in a)]:
        ma, mb = a.get(cid), b.get(cid)
        if ma is not None and mb is not None:
            if np.shape(ma) != np.shape(mb):
                raise ValueError(f"camera {cid}: masks of {np.shape(ma)} and {np.shape(mb)} cannot be joined")
            out[cid] = np.logical_or(ma, mb)
        else:
            out[cid] = np.asarray(ma if ma is not None else mb).astype(bool)
    return out


def still_people(
    motion: Mapping[str, np.ndarray],
    people: Mapping[str, np.ndarray],
    moving_share: float = 0.3,
    min_size_px: Mapping[str, float] | None = None,
) -> dict[str, np.ndarray]:
    """Per camera, the person-mask components that motion does not already hold: each connected component
    of `people` of which less than `moving_share` lies in the `motion` mask (a person who keeps still, or
    one the motion mask misses), and whose bounding box is at least `min_size_px[camera]` pixels on its
    longer side (a person's least extent at the far end of the capture volume: `with_people`). A moving
    person keeps the motion mask's outline: united pixel by pixel, the segmenter's margin (the mat beside a
    foot, the box a hand rests on) would widen every silhouette the hull carves with; and its small blobs
    on mats and boxes (0.1-0.6 % of a pose2sim frame) would add phantom parts where three views agree.
    Cameras in `people` only; bool masks of the frames' shape."""
    out: dict[str, np.ndarray] = {}
    for cid, pmask in people.items():
        p = np.asarray(pmask, bool)
        m = motion.get(cid)
        if m is None or not p.any():
            out[cid] = p.copy()
            continue
        if np.shape(m) != p.shape:
            raise ValueError(f"camera {cid}: masks of {np.shape(m)} and {p.shape} cannot be joined")
        n, found, box, _ = cv2.connectedComponentsWithStats(p.astype(np.uint8), connectivity=8)
        labels = np.asarray(found, np.int64)
        total = np.bincount(labels.ravel(), minlength=n)
        inside = np.bincount(labels.ravel(), weights=np.asarray(m, bool).ravel(), minlength=n)
        keep = inside < moving_share * np.maximum(total, 1)
        if min_size_px is not None and cid in min_size_px:
            keep &= np.maximum(box[:, cv2.CC_STAT_WIDTH], box[:, cv2.CC_STAT_HEIGHT]) >= min_size_px[cid]
        keep[0] = False  # the background label
        out[cid] = keep[labels]
    return out


# --- set-up: the model out of the mediapipe wheel (called by `./run`; mediapipe is never installed) ---


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def installed(dest_dir: str | Path) -> bool:
    """Whether `dest_dir` holds the installed model: its MODEL.json and both files with the pinned sha256."""
    dest = Path(dest_dir)
    if not (dest / MODEL_INFO).is_file():
        return False
    try:
        return all(_sha256((dest / name).read_bytes()) == sha for name, sha in MODEL_SHA256.items())
    except OSError:
        return False


def install_model(wheel_path: str | Path, dest_dir: str | Path) -> Path:
    """Take the two selfie-segmentation models out of the mediapipe wheel at `wheel_path` (zipfile; nothing
    of mediapipe is installed) into `dest_dir`: each checked against its pinned sha256 and the general one
    run once by OpenCV before anything is written, then the files, the wheel's licence (LICENSE) and last
    MODEL.json (source package and version, sha256, licence). Does nothing when `dest_dir` already holds
    them (`installed`). Returns the general model's path; raises `PersonModelError` with the reason."""
    dest = Path(dest_dir)
    if installed(dest):
        return dest / MODEL_FILE
    wheel = Path(wheel_path)
    try:
        with zipfile.ZipFile(wheel) as zf:
            files = {name: zf.read(_MEMBER_DIR + name) for name in MODEL_SHA256}
            licence = zf.read(_LICENCE_MEMBER)
    except (OSError, zipfile.BadZipFile, KeyError) as exc:
        raise PersonModelError(wheel, f"cannot take the models out of the wheel: {exc}") from exc
    for name, data in files.items():
        if (got := _sha256(data)) != MODEL_SHA256[name]:
            raise PersonModelError(
                wheel, f"{name} has sha256 {got} but {MODEL_REQUIREMENT}'s is {MODEL_SHA256[name]}"
            )
    _load(files[MODEL_FILE])
    for name, data in files.items():
        write_bytes_atomic(dest / name, data, private=False)
    write_bytes_atomic(dest / LICENCE_FILE, licence, private=False)
    info: dict[str, Any] = {
        "model": "MediaPipe selfie segmentation (general 256x256; landscape 256x144 beside it)",
        "source": {
            "package": SOURCE_PACKAGE,
            "version": SOURCE_VERSION,
            "wheel": wheel.name,
            "wheel_sha256": _sha256(wheel.read_bytes()),
            "members": [_MEMBER_DIR + name for name in files],
        },
        "files": {name: {"sha256": _sha256(data), "bytes": len(data)} for name, data in files.items()},
        "licence": LICENCE,
        "licence_file": LICENCE_FILE,
        "checked_with": f"OpenCV {cv2.__version__} cv2.dnn.readNetFromTFLite",
        "installed": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    write_json_atomic(dest / MODEL_INFO, info, private=False)
    logger.info("installed %s from %s into %s", MODEL_FILE, wheel.name, dest)
    return dest / MODEL_FILE
