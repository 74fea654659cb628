"""Reconstruction quality: the F-score of a cloud against a reference, the references themselves and the
quality of a window of tasks in which some were skipped (paper Sections 4.2 and 5.4).

F-score as Tanks and Temples defines it (Knapitsch et al. 2017, the paper's [20]): with tau a distance,
precision P = share of reconstructed points within tau of the reference, recall R = share of reference
points within tau of the reconstruction, F = 2PR / (P + R), and F = 0 when P = R = 0.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Union

import numpy as np

from .errors import ReconstructionFailed, SessionError

if TYPE_CHECKING:
    import open3d as o3d

    from .session import CaptureSession

logger = logging.getLogger(__name__)

# Default tau: this share of the diagonal of the scene's bounding box (Tanks and Temples picks tau per
# scene from its size; 1 % of the extent is the same order as its thresholds for room-sized scenes).
TAU_BBOX_SHARE = 0.01
# Without a bounding box: this share of the far end of the depth range.
TAU_DEPTH_SHARE = 0.005

CloudLike = Union[str, Path, np.ndarray, "o3d.geometry.PointCloud"]


@dataclass(frozen=True)
class FScore:
    precision: float
    recall: float
    fscore: float
    tau: float
    n_recon: int
    n_ref: int

    def to_dict(self) -> dict[str, float | int]:
        return {k: getattr(self, k) for k in ("precision", "recall", "fscore", "tau", "n_recon", "n_ref")}


# ---------------------------------------------------------------------------------------------- clouds
def load_points(cloud: CloudLike) -> np.ndarray:
    """The points of a cloud given as a PLY path, an open3d cloud or an (N,3) array, as float64 (N,3).

    A missing file is an error; a file or array with no points gives an empty (0,3) array."""
    import open3d as o3d

    if isinstance(cloud, (str, Path)):
        path = Path(cloud)
        if not path.is_file():
            raise FileNotFoundError(f"point cloud {path} does not exist")
        pts = np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float64)
    elif isinstance(cloud, o3d.geometry.PointCloud):
        pts = np.asarray(cloud.points, dtype=np.float64)
    else:
        pts = np.asarray(cloud, dtype=np.float64)
        if pts.size == 0:
            pts = pts.reshape(0, 3)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{pts.shape=} but expected (N,3)")
    return pts[np.all(np.isfinite(pts), axis=1)]


def to_o3d(points: np.ndarray, voxel: float | None = None) -> o3d.geometry.PointCloud:
    """An open3d cloud of (N,3) points, voxel-downsampled when `voxel` is given."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    if voxel is not None and len(points):
        pc = pc.voxel_down_sample(float(voxel))
    return pc


def prepare(cloud: CloudLike, tau: float, voxel: bool = True) -> o3d.geometry.PointCloud:
    """Load a cloud and downsample it at tau / 2 (when `voxel`): the form `fscore` compares.

    Preparing a cloud once and passing the result to `fscore` many times (staleness curves) saves work."""
    return to_o3d(load_points(cloud), tau / 2 if voxel else None)


# ---------------------------------------------------------------------------------------------- F-score
def fscore(recon: CloudLike, reference: CloudLike, tau: float, *, voxel: bool = True) -> FScore:
    """F-score of `recon` against `reference` at distance `tau` (metres).

    Both clouds are PLY paths, open3d clouds or (N,3) arrays; with `voxel` both are downsampled at tau / 2
    first so that dense regions do not dominate. Distances are open3d's nearest-neighbour
    `compute_point_cloud_distance`. An empty cloud gives F = 0 (precision/recall 0 on that side).
    Returns an `FScore` with the point counts after downsampling."""
    tau = float(tau)
    if not np.isfinite(tau) or tau <= 0:
        raise ValueError(f"{tau=} but expected a positive distance")
    a = prepare(recon, tau, voxel)
    b = prepare(reference, tau, voxel)
    return fscore_prepared(a, b, tau)


def fscore_prepared(a: o3d.geometry.PointCloud, b: o3d.geometry.PointCloud, tau: float) -> FScore:
    """F-score of two clouds already prepared by `prepare` (no further downsampling)."""
    na, nb = len(a.points), len(b.points)
    if na == 0 or nb == 0:
        return FScore(0.0, 0.0, 0.0, tau, na, nb)
    d_ab = np.asarray(a.compute_point_cloud_distance(b))  # recon -> reference: precision
    d_ba = np.asarray(b.compute_point_cloud_distance(a))  # reference -> recon: recall
    p = float(np.mean(d_ab < tau))
    r = float(np.mean(d_ba < tau))
    f = 0.0 if p + r == 0 else 2 * p * r / (p + r)
    return FScore(p, r, f, tau, na, nb)


# ---------------------------------------------------------------------------------------------- tau
def default_tau(scene: Any) -> float:
    """The default F-score threshold tau (metres) from a scene's scale.

    `scene` is a `CaptureSession`, a `SceneInfo`, a pair (bbox_min, bbox_max) or an (N,3) array of points.
    tau = TAU_BBOX_SHARE (1 %) of the bounding-box diagonal; for a scene known only by its depth range,
    TAU_DEPTH_SHARE (0.5 %) of the far depth. Raises ValueError when neither is known."""
    info = getattr(scene, "scene", scene)
    bmin = getattr(info, "bbox_min", None)
    bmax = getattr(info, "bbox_max", None)
    if bmin is None and isinstance(info, (tuple, list)) and len(info) == 2:
        bmin, bmax = info
    elif bmin is None and isinstance(info, np.ndarray) and info.ndim == 2 and info.shape[1] == 3:
        bmin, bmax = info.min(axis=0), info.max(axis=0)
    if bmin is not None and bmax is not None:
        diag = float(np.linalg.norm(np.asarray(bmax, float) - np.asarray(bmin, float)))
        if diag > 0:
            return TAU_BBOX_SHARE * diag
    depth = getattr(info, "depth_range", None)
    if depth is not None and float(depth[1]) > 0:
        return TAU_DEPTH_SHARE * float(depth[1])
    raise ValueError(f"cannot derive tau: {type(scene).__name__} has no bounding box and no depth range")


def tau_rule(scene: Any) -> str:
    """The rule `default_tau` used for this scene, in words (written beside tau in reports)."""
    info = getattr(scene, "scene", scene)
    if getattr(info, "bbox_min", None) is not None or isinstance(info, (tuple, list, np.ndarray)):
        return f"{TAU_BBOX_SHARE:g} x bounding-box diagonal"
    return f"{TAU_DEPTH_SHARE:g} x far depth"


# ---------------------------------------------------------------------------------------------- references
def gold_path(gold_dir: str | Path, timestamp: int) -> Path:
    return Path(gold_dir) / f"{timestamp:06d}.ply"


def make_gold(
    session: CaptureSession,
    out_dir: str | Path,
    timestamps: Sequence[int] | None = None,
    *,
    scale: float = 1.0,
    overwrite: bool = False,
) -> Path:
    """Reconstruct each timestamp at r = `scale` (1 = full resolution, as the paper's golden clouds) and
    copy its cloud to `out_dir/gold/<ts:06d>.ply`. Existing gold clouds are kept unless `overwrite`.

    A timestamp that fails is logged and left without a gold cloud (`reference_cloud` then raises).
    Returns the gold folder."""
    from .reconstruct import reconstruct_task_safe

    out_dir = Path(out_dir)
    gold = out_dir / "gold"
    gold.mkdir(parents=True, exist_ok=True)
    for ts in session.timestamps if timestamps is None else timestamps:
        dst = gold_path(gold, ts)
        if dst.is_file() and not overwrite:
            continue
        rec = reconstruct_task_safe(session, ts, scale, out_dir, overwrite=overwrite)
        if rec.status != "ok":
            logger.warning("gold: timestamp %d failed: %s", ts, rec.reason)
            continue
        shutil.copyfile(str(rec.cloud), dst)
    return gold


def reference_cloud(session: CaptureSession, timestamp: int, gold_dir: str | Path | None = None) -> Path:
    """The reference cloud of one timestamp: the rendered exact geometry when the session has it
    (`reference.kind == "rendered"`), else the golden r = 1 cloud from `gold_dir` (or the session's
    `reference` folder of kind "golden"). Raises SessionError when there is none."""
    ref = session.reference
    if ref is not None and ref.kind == "rendered":
        path = ref.cloud(timestamp)
    elif gold_dir is not None:
        path = gold_path(gold_dir, timestamp)
    elif ref is not None:
        path = ref.cloud(timestamp)
    else:
        raise SessionError(
            "session has no reference clouds: run `edgerecon gold` and pass its folder",
            file=session.manifest_path,
            timestamp=timestamp,
        )
    if not path.is_file():
        raise SessionError(
            f"reference cloud {path} does not exist", file=session.manifest_path, timestamp=timestamp
        )
    return path


# ---------------------------------------------------------------------------------------------- windows
@dataclass
class WindowQuality:
    """Per-task scores of one window and their mean (the observed quality a-hat^t of the epoch)."""

    scores: dict[int, float]
    source: dict[int, int | None]  # timestamp whose cloud scored each task (None: no cloud, score 0)
    mean: float
    details: dict[int, FScore | None] = field(default_factory=dict)


def window_quality(
    timestamps: Sequence[int],
    clouds: Mapping[int, CloudLike | None],
    reference: Mapping[int, CloudLike] | Callable[[int], CloudLike],
    tau: float,
    *,
    previous: tuple[int, CloudLike] | None = None,
    voxel: bool = True,
) -> WindowQuality:
    """Quality of a window of tasks (paper Sections 4.2 and 5.4).

    `timestamps`: the window's tasks in order. `clouds`: timestamp -> cloud for every task that was
    reconstructed; a value of None marks a reconstruction that failed. A task absent from `clouds` was
    skipped. `reference`: timestamp -> reference cloud (mapping or function). `previous`: (timestamp,
    cloud) of the last task reconstructed before this window, if any.

    A reconstructed task is scored with its own cloud; a skipped task with the cloud of the last
    reconstructed task before it, against the skipped task's own reference. A failed reconstruction
    scores 0 and does not replace the last good cloud (skipped tasks after it stay scored with the
    older, stale cloud); a skipped task with no earlier cloud scores 0. Returns a `WindowQuality`."""
    ref_of = reference if callable(reference) else reference.__getitem__
    cache: dict[int, Any] = {}

    def prep(key: int, cloud: CloudLike) -> Any:
        if key not in cache:
            cache[key] = prepare(cloud, tau, voxel)
        return cache[key]

    last: tuple[int, CloudLike] | None = previous
    scores: dict[int, float] = {}
    source: dict[int, int | None] = {}
    details: dict[int, FScore | None] = {}
    for ts in timestamps:
        if ts in clouds:
            cloud = clouds[ts]
            if cloud is None:  # failed reconstruction
                scores[ts], source[ts], details[ts] = 0.0, None, None
                continue
            last = (ts, cloud)
        if last is None:
            scores[ts], source[ts], details[ts] = 0.0, None, None
            continue
        src, cloud = last
        ref = prepare(ref_of(ts), tau, voxel)
        fs = fscore_prepared(prep(src, cloud), ref, tau)
        scores[ts], source[ts], details[ts] = fs.fscore, src, fs
    mean = float(np.mean(list(scores.values()))) if scores else 0.0
    return WindowQuality(scores=scores, source=source, mean=mean, details=details)


def require_ok(record: Any) -> Path:
    """The cloud path of a successful TaskRecord; raises ReconstructionFailed for a failed one."""
    if getattr(record, "status", None) != "ok":
        raise ReconstructionFailed(record.timestamp, str(record.reason))
    return Path(record.cloud)
