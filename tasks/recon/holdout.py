"""A quality measure that needs no reference: leave one camera out (issue 9).

A task is reconstructed from N - 1 cameras; its (foreground) cloud is splatted into the camera left out and
compared with that camera's own frame: the intersection over union of the rendered silhouette with the
camera's foreground mask, and the photometric error of the rendered colours inside the mask. The camera
left out rotates over the rig with the timestamp (`holdout_camera`), so over a session every camera judges.

Proxy rule: `proxy = consistent`, the share of the rendered pixels whose colour matches the held-out image
within `PHOTO_TOLERANCE`, in [0, 1]. It needs no mask: a point at the wrong depth, a phantom of the hull, a
ghost of the background or a wrong colour lands on pixels of the held-out view that show something else. The
silhouette terms (`iou`, `precision`, `recall`) are recorded beside it but do not enter the rule: the held-out
mask comes from the same background model as the N - 1 silhouettes the cloud was carved from, so an error they
share (a ghost where the median background holds a person) passes the IoU, and on rendered scenes the IoU ran
against the F-score (Pearson -0.34 over 18 tasks, `benchmarks/results/reconstruction.json`). The share was
chosen among seven candidate rules on two rendered scenes and checked on four others that took no part in the
choice (Pearson 0.82 and 0.80 against the actors' F, with the plain median background then;
`benchmarks/reconstruction.py` `bench_proxy` reports every candidate on both sets). What it cannot see is a
cloud that covers too little of the view: `recall` says that. No gain is fitted between the cloud's colours
and the held-out camera's: fitted over the rendered pixels, a gain absorbs the very error the rule looks for
(a person rendered onto a plain wall matches it at half the brightness); a camera's own exposure offsets the
proxy by a constant over a session, and the controller reads A on the proxy's scale. Measured since on six
rendered scenes with the default (still) background: the share tracks F within a scene on surround rigs
(Pearson 0.75-0.81) but its level differs between hull clouds (0.17-0.35) and stereo clouds (0.55-0.83) at the
same F, so pooled over scenes it reaches only 0.43 (`proxy.candidates` in the report; no candidate reaches 0.8
there).

The pipeline writes the held-out cloud of a task as `holdout.npz` beside its `record.json`
(`write_holdout`: xyz float32, bgr uint8, camera id, voxel) and its score into the record's
`details["holdout"]` (`ViewScore.to_dict()`); `window_proxy` scores a window of tasks from them the way
`tasks.quality.window_quality` scores it against references.
"""

from __future__ import annotations

import io
import logging
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from edgerecon.tasks.atomic import write_bytes_atomic
from edgerecon.tasks.capture.camera import Camera
from edgerecon.tasks.capture.session import CaptureSession, Task
from edgerecon.tasks.recon.background import background_depth_range, foreground_masks, with_people
from edgerecon.tasks.recon.config import ReconConfig
from edgerecon.tasks.recon.record import read_record
from edgerecon.tasks.window_scores import WindowScores

logger = logging.getLogger(__name__)

# Held-out views are scored at this ratio of the native frame whatever the task's r, so that scores at
# different r compare (a coarse cloud is judged on the same pixels as a fine one). 0.5: 960x540 at 1080p is
# a quarter of the pixels to splat and compare, a pixel there is still ~4 mm at 2 m for a 1080p 60-degree
# camera, and 0.5 is a step of the static-background ladder, so its background frames (for the masks) are
# the ones tasks at r <= 0.5 use already.
EVAL_RATIO = 0.5
HOLDOUT_NPZ = "holdout.npz"  # beside a task's record.json: the cloud made without the held-out camera
# A splat covers a disc of radius SPLAT_SCALE * voxel * f / z pixels: discs of radius v / sqrt(2) around
# the points of a square grid of spacing v cover its plane without holes, so a fused cloud (one point per
# voxel) renders as a closed surface and its silhouette grows by at most a third of a voxel.
SPLAT_SCALE = 1.0 / np.sqrt(2.0)
MIN_SPLAT_PX = 1.0  # radius: a disc of 5 pixels at least, so that rounding leaves no holes between points
MAX_SPLAT_PX = 16  # a point very close to the camera would otherwise paint a large part of the frame
CHUNK_PAIRS = 4_000_000  # (point, pixel) pairs scattered at once: bounds memory for clouds of ~1M points
NEAR = 1e-3  # metres: points closer to (or behind) the camera centre are not drawn
# A rendered pixel is photo-consistent when its colour is within this share of the full
# scale of the image's, mean over channels: 25 grey levels, about the foreground threshold of the masks.
PHOTO_TOLERANCE = 0.1


@dataclass(frozen=True)
class ViewScore:
    """The score of a cloud in one held-out view.

    `iou`: |rendered & mask| / |rendered | mask|; `precision`: share of rendered pixels inside the mask;
    `recall` (coverage): share of mask pixels rendered; `photometric`: mean over the pixels both rendered
    and in the mask of mean_channel |rendered colour - image| / 255 (1.0 when there is no such pixel: no
    colour could be checked); `consistent`: share of the rendered pixels whose colour is within
    PHOTO_TOLERANCE of the image's (mask or not); `proxy` = consistent
    (module docstring). `rendered_px`/`mask_px` count pixels at the evaluation size."""

    camera: str
    iou: float
    photometric: float
    proxy: float
    precision: float = 0.0
    recall: float = 0.0
    consistent: float = 0.0
    rendered_px: int = 0
    mask_px: int = 0
    points: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ViewScore:
        names = cls.__dataclass_fields__
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass(frozen=True)
class HoldoutCloud:
    """What `holdout.npz` holds: the cloud reconstructed without `camera`, and the voxel it was fused at."""

    xyz: np.ndarray  # (N, 3) float32, world frame
    bgr: np.ndarray  # (N, 3) uint8
    camera: str
    voxel: float
    # Whether the people who keep still count as foreground in its judge (`eval_view`): where the hull carved
    # them (`reconstruct._still_hull`); stereo's held-out cloud is the moving foreground only.
    people: bool = False


# ---------------------------------------------------------------------------------------------- rotation
def holdout_camera(timestamp: int, camera_ids: Sequence[str]) -> str:
    """The camera left out at `timestamp`: the sorted ids, taken in turn (timestamp mod N)."""
    ids = sorted(str(c) for c in camera_ids)
    if not ids:
        raise ValueError(f"{camera_ids=}: no camera to leave out")
    return ids[int(timestamp) % len(ids)]


# ---------------------------------------------------------------------------------------------- files
def write_holdout(
    path: str | Path, xyz: np.ndarray, bgr: np.ndarray, camera: str, voxel: float, people: bool = False
) -> Path:
    """Write a held-out cloud (`HOLDOUT_NPZ` in a task folder) atomically, with `HoldoutCloud.people`;
    returns the path."""
    xyz = np.asarray(xyz, np.float32).reshape(-1, 3)
    bgr = np.asarray(bgr, np.uint8).reshape(-1, 3)
    if len(xyz) != len(bgr):
        raise ValueError(f"{xyz.shape=} but {bgr.shape=}: one colour per point expected")
    buf = io.BytesIO()
    np.savez(
        buf,
        xyz=xyz,
        bgr=bgr,
        camera=np.asarray(str(camera)),
        voxel=np.asarray(float(voxel)),
        people=np.asarray(bool(people)),
    )
    return write_bytes_atomic(path, buf.getvalue())


def read_holdout(path: str | Path) -> HoldoutCloud:
    """The held-out cloud in `path` (a `holdout.npz`, or the task folder holding one)."""
    p = Path(path)
    if p.is_dir():
        p = p / HOLDOUT_NPZ
    if not p.is_file():
        raise FileNotFoundError(f"no held-out cloud {p} (reconstruct with ReconConfig.holdout on)")
    with np.load(p, allow_pickle=False) as data:
        key = "camera" if "camera" in data.files else "camera_id"
        missing = {"xyz", "bgr", "voxel", key} - set(data.files)
        if missing:
            raise ValueError(f"{p} lacks {sorted(missing)}; it holds {sorted(data.files)}")
        return HoldoutCloud(
            np.asarray(data["xyz"], np.float32).reshape(-1, 3),
            np.asarray(data["bgr"], np.uint8).reshape(-1, 3),
            str(data[key]),
            float(data["voxel"]),
            bool(data["people"]) if "people" in data.files else False,
        )


# ---------------------------------------------------------------------------------------------- the view
def eval_view(
    session: CaptureSession,
    timestamp: int,
    camera_id: str,
    config: ReconConfig,
    out_dir: str | Path,
    people: bool = False,
) -> tuple[Camera, np.ndarray, np.ndarray]:
    """One camera's view at EVAL_RATIO: the scaled camera, its BGR frame at `timestamp` and its undilated
    foreground mask (bool, against the session's static background cached under `out_dir`), with the
    people who keep still (`background.with_people`) when `people` (a held-out hull carved them)."""
    cam = session.camera(camera_id, EVAL_RATIO)
    image = session.frame(camera_id, timestamp, EVAL_RATIO)
    task = Task(timestamp=int(timestamp), r=EVAL_RATIO, images={camera_id: image}, cameras={camera_id: cam})
    mask = foreground_masks(session, task, config, Path(out_dir), dilate=False)
    if people:  # a person who keeps still is foreground to the judge too (the hull's own rule)
        mask, _ = with_people(task, mask, config, background_depth_range(session, config)[1])
    return cam, image, mask[camera_id]


def _project(xyz: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates (M, 2) and depths (M,) of the points in front of the camera (lens distortion
    applied: the frames are the raw ones), and which points those are (a bool mask over xyz)."""
    xc = xyz @ camera.R.T + camera.t
    z = xc[:, 2]
    keep = z > NEAR
    xn = xc[keep, :2] / z[keep, None]
    # Outside a generous field of view a lens polynomial folds points back into the frame: drop them first.
    w, h = camera.width, camera.height
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    lim_x = 1.5 * max(cx, w - cx) / fx
    lim_y = 1.5 * max(cy, h - cy) / fy
    inside = (np.abs(xn[:, 0]) < lim_x) & (np.abs(xn[:, 1]) < lim_y)
    idx = np.flatnonzero(keep)[inside]
    keep = np.zeros(len(xyz), bool)
    keep[idx] = True
    xn = xn[inside]
    if np.any(camera.dist):
        pts = np.concatenate([xn, np.ones((len(xn), 1))], axis=1).reshape(-1, 1, 3)
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), camera.K, camera.dist)
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
    else:
        uv = xn @ camera.K[:2, :2].T + camera.K[:2, 2]
    return uv, z[keep], keep


def in_silhouettes(
    xyz: np.ndarray,
    cameras: Mapping[str, Camera],
    masks: Mapping[str, np.ndarray],
    *,
    tolerance_px: int = 2,
    max_misses: int = 0,
) -> np.ndarray:
    """Which points (N, 3) are foreground by the silhouettes: every camera that sees a point (in front of
    it, inside its image) has it inside its mask (bool, the camera's size) grown by `tolerance_px`, but for
    at most `max_misses` of them; a point no camera sees is not kept. Stereo matched inside dilated masks
    keeps a margin of room around the people: this is how a held-out cloud drops it -- with the masks of the
    cameras it was made from only, never the held-out one's."""
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    if set(masks) - set(cameras):
        raise ValueError(f"masks {sorted(masks)} name cameras that {sorted(cameras)} lack")
    seen = np.zeros(len(xyz), np.int32)
    miss = np.zeros(len(xyz), np.int32)
    k = 2 * int(tolerance_px) + 1
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    for cid, m in masks.items():
        cam = cameras[cid]
        m = np.asarray(m, bool)
        if m.shape != (cam.height, cam.width):
            raise ValueError(f"mask of {cid} is {m.shape} but the camera is {cam.width}x{cam.height}")
        grown = cv2.dilate(m.astype(np.uint8), grow) > 0 if tolerance_px > 0 else m
        uv, _, keep = _project(xyz, cam)
        pu, pv = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        ok = (pu >= 0) & (pu < cam.width) & (pv >= 0) & (pv < cam.height)
        idx = np.flatnonzero(keep)[ok]
        seen[idx] += 1
        miss[idx] += ~grown[pv[ok], pu[ok]]
    return (seen > 0) & (miss <= max_misses)


def splat(xyz: np.ndarray, bgr: np.ndarray, camera: Camera, *, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffered splat of coloured points into `camera`: each point a disc of radius
    max(MIN_SPLAT_PX, SPLAT_SCALE * voxel * f / z) pixels (at most MAX_SPLAT_PX), the nearest point
    winning each pixel. Returns the rendered silhouette (H, W) bool and the colour image (H, W, 3) uint8
    (0 where nothing was rendered)."""
    w, h = int(camera.width), int(camera.height)
    sil = np.zeros(h * w, bool)
    colour = np.zeros((h * w, 3), np.uint8)
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    bgr = np.asarray(bgr, np.uint8).reshape(-1, 3)
    if len(xyz) != len(bgr):
        raise ValueError(f"{xyz.shape=} but {bgr.shape=}: one colour per point expected")
    finite = np.all(np.isfinite(xyz), axis=1)
    xyz, bgr = xyz[finite], bgr[finite]
    if len(xyz) == 0:
        return sil.reshape(h, w), colour.reshape(h, w, 3)
    uv, z, keep = _project(xyz, camera)
    bgr = bgr[keep]
    f = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    rad = np.clip(SPLAT_SCALE * float(voxel) * f / z, MIN_SPLAT_PX, MAX_SPLAT_PX)
    rad_px = np.floor(rad + 1e-9).astype(np.int64)  # a disc keeps the offsets with dx^2 + dy^2 <= rad^2
    pu, pv = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    near = (pu >= -rad_px) & (pu < w + rad_px) & (pv >= -rad_px) & (pv < h + rad_px)
    zbuf = np.full(h * w, np.inf)
    owner = np.full(h * w, -1, np.int64)
    for k in np.unique(rad_px[near]):
        sel = np.flatnonzero(near & (rad_px == k))
        dy, dx = np.mgrid[-k : k + 1, -k : k + 1]
        disc = dx * dx + dy * dy <= k * k
        dx, dy = dx[disc], dy[disc]
        step = max(1, CHUNK_PAIRS // len(dx))
        for s in range(0, len(sel), step):
            i = sel[s : s + step]
            x = pu[i, None] + dx[None, :]
            y = pv[i, None] + dy[None, :]
            ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
            lin = (y * w + x)[ok]
            pid = np.broadcast_to(i[:, None], x.shape)[ok]
            d = z[pid]
            np.minimum.at(zbuf, lin, d)
            win = d <= zbuf[lin]  # this chunk's nearest point of each pixel (ties: any of them)
            owner[lin[win]] = pid[win]
    sil = owner >= 0
    colour[sil] = bgr[owner[sil]]
    return sil.reshape(h, w), colour.reshape(h, w, 3)


def photo_consistent_share(rendered: np.ndarray, image: np.ndarray) -> float:
    """The share of pixels (rendered BGR colours and the image's at the same pixels, (M, 3) each) whose
    mean-channel difference is within PHOTO_TOLERANCE of full scale; 0 for none."""
    if len(rendered) == 0:
        return 0.0
    diff = np.abs(np.asarray(rendered, np.int16).reshape(-1, 3) - np.asarray(image, np.int16).reshape(-1, 3))
    return float(np.mean(diff.mean(axis=1) <= PHOTO_TOLERANCE * 255.0))


def score_view(
    xyz: np.ndarray, bgr: np.ndarray, camera: Camera, image: np.ndarray, mask: np.ndarray, *, voxel: float
) -> ViewScore:
    """Score a coloured cloud (world frame) in one held-out view: splat it into `camera` (`splat`) and
    compare with the view's BGR `image` and bool foreground `mask` (both at the camera's size). An empty
    cloud, or one that renders nowhere, scores iou = proxy = 0 (never an exception)."""
    h, w = int(camera.height), int(camera.width)
    mask = np.asarray(mask, bool)
    if mask.shape != (h, w) or image.shape[:2] != (h, w):
        raise ValueError(f"{mask.shape=} and {image.shape=} but the camera is {w}x{h}")
    if not np.isfinite(voxel) or voxel <= 0:
        raise ValueError(f"{voxel=} but expected a positive splat size in metres")
    sil, colour = splat(xyz, bgr, camera, voxel=voxel)
    n_mask, n_ren = int(mask.sum()), int(sil.sum())
    both = sil & mask
    inter = int(both.sum())
    union = n_mask + n_ren - inter
    iou = inter / union if union else 0.0
    img = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if inter:
        diff = np.abs(colour[both].astype(np.int16) - img[both].astype(np.int16))
        photometric = float(diff.mean()) / 255.0
    else:
        photometric = 1.0
    consistent = photo_consistent_share(colour[sil], img[sil])
    return ViewScore(
        camera=camera.id,
        iou=float(iou),
        photometric=photometric,
        proxy=consistent,
        consistent=consistent,
        precision=inter / n_ren if n_ren else 0.0,
        recall=inter / n_mask if n_mask else 0.0,
        rendered_px=n_ren,
        mask_px=n_mask,
        points=len(np.asarray(xyz).reshape(-1, 3)),
    )


def score_holdout(
    session: CaptureSession, timestamp: int, cloud: HoldoutCloud, config: ReconConfig, out_dir: str | Path
) -> ViewScore:
    """A held-out cloud scored against its camera's view at `timestamp` (its own task's, or a later
    task's for a skipped task standing on it)."""
    cam, image, mask = eval_view(session, timestamp, cloud.camera, config, out_dir, cloud.people)
    return score_view(cloud.xyz, cloud.bgr, cam, image, mask, voxel=cloud.voxel)


# ---------------------------------------------------------------------------------------------- windows
@dataclass
class WindowProxy(WindowScores[ViewScore]):
    """Per-task held-out-view scores of one window and their mean (as `quality.WindowQuality`'s F-scores)."""

    recorded: dict[int, bool] = field(default_factory=dict)  # the score came from the task's record
    errors: dict[int, str] = field(default_factory=dict)  # tasks scored 0: their held-out view failed

    def to_dict(self) -> dict[str, Any]:
        return {
            "scores": self.scores,
            "source": self.source,
            "mean": self.mean,
            "details": {k: None if v is None else v.to_dict() for k, v in self.details.items()},
            "recorded": self.recorded,
            "errors": self.errors,
        }


def _recorded(folder: Path) -> tuple[ViewScore | None, str | None]:
    """The held-out score a task's record holds, or the error the pipeline recorded instead."""
    rec = read_record(folder)
    hold = None if rec is None else rec.details.get("holdout")
    if not isinstance(hold, Mapping):
        return None, None
    if "proxy" not in hold:
        return None, str(hold.get("error")) if hold.get("error") else None
    return ViewScore.from_dict({"camera": "", "iou": 0.0, "photometric": 0.0, **hold}), None


def window_proxy(
    session: CaptureSession,
    window: Sequence[int],
    clouds: Mapping[int, str | Path | None],
    previous: tuple[int, str | Path] | None,
    config: ReconConfig,
    out_dir: str | Path,
) -> WindowProxy:
    """The held-out-view quality of a window of tasks, with the rules of `quality.window_quality`.

    `clouds`: timestamp -> the cloud path of each reconstructed task (its folder holds `record.json` and
    `holdout.npz`), None for a failed one; a task absent was skipped. `previous`: (timestamp, cloud path)
    of the last task reconstructed before the window. A reconstructed task scores its record's
    `details["holdout"]["proxy"]` (recomputed from its `holdout.npz` when the record lacks it); a skipped
    task s standing on task t scores t's held-out cloud in t's held-out camera against s's frame and mask,
    so a stale cloud scores lower as the scene moves on; a failed task, or a skipped one with no earlier
    cloud, scores 0. A task whose record says its held-out view failed (and left no `holdout.npz`) scores
    0, and so do the skipped tasks standing on it; `errors` says why. `config`/`out_dir`: the run's (the
    masks use its cached static background). Raises FileNotFoundError when a cloud that must be scored has
    neither a recorded score, nor a recorded error, nor a `holdout.npz` (the run had `holdout` off)."""
    held: dict[int, HoldoutCloud | str] = {}

    def cloud_of(ts: int, path: str | Path) -> HoldoutCloud | str:
        """The held-out cloud of task ts, or the error that left it without one."""
        if ts not in held:
            folder = Path(path).parent
            _, err = _recorded(folder)
            if err is not None and not (folder / HOLDOUT_NPZ).is_file():
                held[ts] = err
            else:
                held[ts] = read_holdout(folder)
        return held[ts]

    def score(ts: int, src: int, path: str | Path) -> ViewScore | str:
        cloud = cloud_of(src, path)
        return cloud if isinstance(cloud, str) else score_holdout(session, ts, cloud, config, out_dir)

    last = previous
    out = WindowProxy(scores={}, source={}, mean=0.0)
    for ts in window:
        ts = int(ts)
        vs: ViewScore | str | None = None
        src: int | None = None
        if ts in clouds:
            path = clouds[ts]
            if path is not None:  # a failed reconstruction scores 0 and leaves the last good cloud in place
                last, src = (ts, path), ts
                vs, _ = _recorded(Path(path).parent)
                out.recorded[ts] = vs is not None
                if vs is None:
                    vs = score(ts, ts, path)
        elif last is not None:
            src = int(last[0])
            vs = score(ts, src, last[1])
        out.recorded.setdefault(ts, False)
        out.source[ts] = src
        if isinstance(vs, str):
            out.errors[ts], vs = vs, None
        out.details[ts] = vs
        out.scores[ts] = 0.0 if vs is None else float(vs.proxy)
    out.mean = float(np.mean(list(out.scores.values()))) if out.scores else 0.0
    return out
