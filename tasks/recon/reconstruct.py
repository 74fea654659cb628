"""Known-pose reconstruction of one task (the frames of one timestamp) at resizing ratio r.

Stages (paper Section 5.1, openMVG `ComputeStructureFromKnownPoses` + openMVS `DensifyPointCloud`):
read + validate -> sparse (pycolmap SIFT, matching, triangulation with fixed poses; skipped where the rig says
it does not pay, `rig.sparse_pays`) -> dense (CPU: rectified SGBM pairs with multi-view checks,
`tasks.recon.stereo`; CUDA: pycolmap patch match, `tasks.recon.cuda_mvs`) -> fuse. In split mode the
foreground is reconstructed by the method the rig calls for (`rig.choose_method`): stereo on arcs, a visual
hull with photo-consistency carving on surround rigs (`tasks.recon.hull`), or both fused; then, with
`holdout`, once more without one camera, scored in that camera's view (`tasks.recon.holdout`: a quality
measure with no reference).

Output, idempotent, under `out_dir/tasks/<timestamp:06d>/r<r:.2f>/`: `cloud.ply` (world frame), `sparse/`
(COLMAP binary model, when the sparse stage ran), `holdout.npz` (the foreground without the held-out camera),
`record.json` (`TaskRecord.to_dict()`). A directory is built beside its final name and
renamed into place, so an interrupted task never leaves a half-written record.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypedDict, Unpack

import numpy as np
from edgerecon.tasks.atomic import publish_dir, write_json_atomic
from edgerecon.tasks.capture.session import CaptureSession, Task
from edgerecon.tasks.errors import EdgereconError, ReconstructionFailed, SessionError
from edgerecon.tasks.recon import holdout as ho
from edgerecon.tasks.recon import sparse as sparse_mod
from edgerecon.tasks.recon.background import (
    background_cloud,
    background_depth_range,
    background_ratio,
    difference_masks,
    grow_masks,
    still_people_masks,
)

# The configuration and the records live in their own modules (the pipeline's steps read them without
# importing this one); their names stay importable from here, where callers have always found them.
from edgerecon.tasks.recon.config import (  # noqa: F401  (re-exported: DEFAULT_PRESET, METHODS, ...)
    DEFAULT_PRESET,
    FOREGROUND_MODES,
    METHODS,
    PIPELINE_VERSION,
    RECON_PRESETS,
    SILHOUETTES,
    ReconConfig,
    preset_config,
    preset_name,
)
from edgerecon.tasks.recon.cuda_mvs import dense_cuda
from edgerecon.tasks.recon.holdout import in_silhouettes
from edgerecon.tasks.recon.hull import visual_hull
from edgerecon.tasks.recon.person_masks import union_masks
from edgerecon.tasks.recon.record import (
    RATIO_STEP,  # noqa: F401  (re-export)
    RECORD,
    TaskRecord,
    quantise_ratio,
    read_record,
    task_dir,
)
from edgerecon.tasks.recon.rig import boundary_warning, choose_method, rig_geometry, sparse_pays
from edgerecon.tasks.recon.sparse import depth_range_from_points
from edgerecon.tasks.recon.stereo import auto_voxel, dense_cpu, fuse

logger = logging.getLogger(__name__)

BACKENDS = ("auto", "cpu", "cuda")


def resolve_backend(backend: str) -> str:
    """ "auto" -> "cuda" when pycolmap has CUDA, else "cpu". Forcing "cuda" without CUDA is an error."""
    if backend not in BACKENDS:
        raise ValueError(f"{backend=} but expected one of {BACKENDS}")
    import pycolmap

    if backend == "auto":
        return "cuda" if pycolmap.has_cuda else "cpu"
    if backend == "cuda" and not pycolmap.has_cuda:
        raise EdgereconError(
            "backend 'cuda' was forced but this pycolmap has no CUDA (pycolmap.has_cuda is False); "
            "install a CUDA build of pycolmap or use backend='cpu'"
        )
    return backend


# ------------------------------------------------------------------------------------------- validation
def load_task(session: CaptureSession, timestamp: int, r: float, config: ReconConfig) -> Task:
    """Read and check every frame of the task before anything reaches pycolmap. Raises ReconstructionFailed
    for a frame that cannot be read, a frame whose size does not match its camera, black or textureless
    frames, and fewer than two cameras."""
    import cv2

    if not (0.0 < r <= 1.0):
        raise ValueError(f"resizing ratio must be in (0, 1], got {r=}")
    if len(session.cameras) < 2:
        raise ReconstructionFailed(timestamp, "fewer than two cameras", cameras=session.camera_ids)
    try:
        task = session.task(timestamp, r)
    except SessionError as exc:
        raise ReconstructionFailed(
            timestamp, "camera frame missing", camera=exc.camera, error=exc.reason
        ) from exc
    for cid, img in task.images.items():
        cam = task.cameras[cid]
        if img is None or img.ndim not in (2, 3) or (img.shape[1], img.shape[0]) != (cam.width, cam.height):
            shape = None if img is None else img.shape
            raise ReconstructionFailed(
                timestamp, "frame size mismatch", camera=cid, shape=shape, expected=(cam.height, cam.width)
            )
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
        mean, std = float(gray.mean()), float(gray.std())
        if mean < config.black_level and std < config.black_level:
            raise ReconstructionFailed(timestamp, "black frame", camera=cid, mean=round(mean, 2))
        if std < config.min_image_std:
            raise ReconstructionFailed(timestamp, "textureless frame", camera=cid, std=round(std, 2))
    return task


# ------------------------------------------------------------------------------------------- records
def _publish(tmp: Path, final: Path) -> None:
    """Move a finished temporary task folder into place (replacing an older result); when another worker
    published the same task meanwhile, theirs is kept if it holds a record."""
    publish_dir(tmp, final, complete=lambda d: (d / RECORD).is_file())


def _write_json(path: Path, data: dict[str, Any]) -> None:
    # Inside the task's temporary folder, which is published whole: no fsync needed per file.
    write_json_atomic(
        path, data, indent=1, default=_json_default, newline=False, durable=False, private=False
    )


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


# ------------------------------------------------------------------------------------------- main entry
def reconstruct_task(
    session: CaptureSession,
    timestamp: int,
    r: float,
    out_dir: Path,
    *,
    backend: str = "auto",
    config: ReconConfig | None = None,
    overwrite: bool = False,
    holdout: bool | None = None,
) -> TaskRecord:
    """Reconstruct the task at `timestamp` with images resized by `r` and known poses; write its cloud,
    sparse model and record under `task_dir(out_dir, timestamp, r)`. A result recorded earlier with the same
    configuration and backend is returned with `reused=True` (a recorded failure is raised again) unless
    `overwrite`. `r` is quantised to RATIO_STEP (the record says which ratio ran). Raises
    ReconstructionFailed (after recording it) when the task cannot be reconstructed. `holdout` overrides
    `config.holdout` for this call (the held-out-view score is a diagnostic, issue 21: computed only when
    asked); it is not part of the configuration's key, so a result with or without it is reused alike."""
    config = config or RECON_PRESETS["default"]
    resolved = resolve_backend(backend)
    r = quantise_ratio(r)
    final = task_dir(out_dir, timestamp, r)
    if not overwrite:
        prev = read_record(final)
        if prev is not None and prev.details.get("config_key") == config.key() and prev.backend == resolved:
            prev.reused = True
            if prev.status != "ok":
                raise ReconstructionFailed(timestamp, prev.reason or "failed", recorded=str(final / RECORD))
            return prev
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    os.chmod(tmp, 0o755)  # mkdtemp makes it private; the published result is not
    stages: dict[str, float] = {}  # filled as stages finish: a failure records how far it got
    try:
        record = _run(session, timestamp, r, resolved, config, tmp, final, Path(out_dir), stages, holdout)
    except ReconstructionFailed as exc:
        record = TaskRecord(
            timestamp,
            float(r),
            "failed",
            exc.reason,
            resolved,
            stages,
            0,
            0,
            None,
            False,
            details={
                "config_key": config.key(),
                **{
                    k: _json_default(v) if isinstance(v, np.ndarray | np.generic) else v
                    for k, v in exc.details.items()
                },
            },
        )
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        _write_json(tmp / RECORD, record.to_dict())
        _publish(tmp, final)
        raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _publish(tmp, final)
    return record


class TaskOptions(TypedDict, total=False):
    """`reconstruct_task`'s keyword options, as its wrappers pass them on."""

    backend: str
    config: ReconConfig | None
    overwrite: bool
    holdout: bool | None


def reconstruct_task_safe(
    session: CaptureSession, timestamp: int, r: float, out_dir: Path, **options: Unpack[TaskOptions]
) -> TaskRecord:
    """`reconstruct_task` that never raises for a data problem: a task that cannot be reconstructed comes
    back as a record with status "failed" and the reason (so a Dask worker never dies of one)."""
    try:
        return reconstruct_task(session, timestamp, r, out_dir, **options)
    except ReconstructionFailed as exc:
        rec = read_record(task_dir(out_dir, timestamp, r))
        if rec is not None and rec.status == "failed":
            rec.reused = "recorded" in exc.details
            return rec
        return TaskRecord(
            timestamp,
            float(r),
            "failed",
            exc.reason,
            options.get("backend", "auto"),
            {},
            0,
            0,
            None,
            False,
            details={k: str(v) for k, v in exc.details.items()},
        )


@dataclass
class _Run:
    """One reconstruction in progress: what it runs on, and what its record collects as the stages finish
    (`stages` in seconds, `details`); a failure raised by a stage records how far it got."""

    session: CaptureSession
    timestamp: int
    r: float
    backend: str
    config: ReconConfig
    tmp: Path
    out_dir: Path
    stages: dict[str, float]
    details: dict[str, Any] = field(default_factory=dict)

    def timed(self, name: str, t0: float) -> None:
        self.stages[name] = time.perf_counter() - t0


def _run(
    session: CaptureSession,
    timestamp: int,
    r: float,
    backend: str,
    config: ReconConfig,
    tmp: Path,
    final: Path,
    out_dir: Path,
    stages: dict[str, float],
    holdout: bool | None = None,
) -> TaskRecord:
    """The stages of one task into `tmp` (read, rig, sparse, dense/foreground, fuse, held-out view, write);
    returns its record, written into `tmp` too."""
    run = _Run(session, timestamp, r, backend, config, tmp, out_dir, stages)
    run.details.update(config_key=config.key(), foreground=config.foreground)
    t_start = time.perf_counter()
    task = load_task(session, timestamp, r, config)
    run.timed("read_s", t_start)
    cam0 = next(iter(task.cameras.values()))
    run.details["image_size"] = [int(cam0.width), int(cam0.height)]
    rig, method, run_sparse = _rig_stage(run)
    xyz_sparse = _sparse_stage(run, task, run_sparse)
    depth_range, source = _depth_range(session, task, xyz_sparse, config, rig)
    run.details.update(depth_range=list(depth_range), depth_range_source=source)
    pcd, fg = _dense_stage(run, task, rig, method, depth_range)
    n = len(pcd.points)
    if n < config.min_points:
        raise ReconstructionFailed(
            timestamp,
            "too few dense points",
            points=n,
            needed=config.min_points,
            raw_points=run.details.get("raw_points", 0),
        )
    want_holdout = config.holdout if holdout is None else holdout
    if fg is not None and config.foreground == "split" and want_holdout:
        t = time.perf_counter()
        run.details["holdout"] = _holdout(session, task, rig, method, fg, config, out_dir, tmp)
        run.timed("holdout_s", t)
    elif want_holdout:
        run.details["holdout"] = {"error": "the held-out view needs split mode's foreground masks (CPU path)"}
    _write_cloud(run, pcd)
    run.timed("total_s", t_start)
    record = TaskRecord(
        timestamp,
        float(r),
        "ok",
        None,
        backend,
        stages,
        n,
        len(xyz_sparse),
        str(final / "cloud.ply"),
        False,
        details=run.details,
    )
    _write_json(tmp / RECORD, record.to_dict())
    return record


def _rig_stage(run: _Run) -> tuple[Any, str, bool]:
    """The rig's geometry, the foreground method it calls for and whether the sparse stage pays."""
    t = time.perf_counter()
    try:
        rig = rig_geometry(run.session.cameras, run.session.scene, min_views=run.config.hull.min_views)
    except ValueError as exc:
        raise ReconstructionFailed(run.timestamp, "cameras share no view", error=str(exc)) from exc
    method, method_reason = _method(rig, run.config, run.backend)
    run_sparse, sparse_reason = sparse_pays(rig, run.session.scene, run.config)
    if run.backend == "cuda" and not run_sparse:
        run_sparse, sparse_reason = True, f"the CUDA backend densifies the sparse model ({sparse_reason})"
    run.timed("rig_s", t)
    run.details.update(
        method=method,
        method_reason=method_reason,
        rig=rig.to_dict(),
        sparse_decision={"run": run_sparse, "reason": sparse_reason},
    )
    return rig, method, run_sparse


def _sparse_stage(run: _Run, task: Task, run_sparse: bool) -> np.ndarray:
    """SIFT, matching and triangulation with the known poses (when it pays); the model moves to
    `tmp/sparse`. Returns the sparse points (none when the stage is off)."""
    xyz_sparse = np.zeros((0, 3))
    run.stages["sparse_s"] = 0.0  # stays 0 when the sparse stage is off
    config = run.config
    if run_sparse:
        t = time.perf_counter()
        try:
            sp = sparse_mod.triangulate_known_poses(
                task.images,
                task.cameras,
                run.tmp / "work",
                max_features=config.sift_max_features,
                max_image_size=config.sift_max_image_size,
                min_tri_angle=config.min_tri_angle,
                num_threads=config.num_threads,
            )
        except (RuntimeError, ValueError) as exc:  # pycolmap reports its own failures as exceptions
            raise ReconstructionFailed(run.timestamp, "sparse stage failed", error=str(exc)) from exc
        run.timed("sparse_s", t)
        xyz_sparse = sp.xyz
        shutil.move(str(sp.model_dir), str(run.tmp / "sparse"))
        run.details.update(
            verified_pairs=sp.verified_pairs,
            inlier_matches=sp.inlier_matches,
            sparse_reproj_error=sp.reproj_error,
        )
    if len(xyz_sparse) < config.min_sparse_points:
        raise ReconstructionFailed(
            run.timestamp,
            "too few sparse points",
            sparse_points=len(xyz_sparse),
            needed=config.min_sparse_points,
        )
    return xyz_sparse


def _dense_stage(
    run: _Run, task: Task, rig: Any, method: str, depth_range: tuple[float, float]
) -> tuple[Any, _Foreground | None]:
    """The dense cloud, fused (CUDA: patch match over the whole frames; CPU: the foreground by `method`,
    plus the cached static background in split mode). Returns the open3d cloud and, on the CPU path, the
    foreground the held-out view redoes without a camera."""
    config = run.config
    voxel = config.voxel or auto_voxel(task.cameras, depth_range, config.voxel_pixels)
    prefused = fg = None
    if run.backend == "cuda":
        t = time.perf_counter()
        xyz, bgr, cuda_stages = dense_cuda(run.tmp / "work", run.tmp / "sparse", depth_range, config)
        run.stages.update(cuda_stages)
        run.timed("dense_s", t)
        t = time.perf_counter()
        pcd = fuse(xyz, bgr, voxel, outlier_std=config.outlier_std)
    else:
        fg, prefused = _foreground_stage(
            run.session, task, rig, method, depth_range, voxel, config, run.out_dir, run.stages, run.details
        )
        t = time.perf_counter()
        if method == "hull":  # the hull's surface is one point per hull voxel already
            pcd = _o3d_cloud(fg.xyz, fg.bgr)
        else:
            pcd = fuse(fg.xyz, fg.bgr, fg.voxel, outlier_std=config.outlier_std)
        voxel = fg.voxel
    if prefused is not None and len(prefused[0]):  # the cached static background, fused already
        pcd += _o3d_cloud(*prefused)
    run.timed("fuse_s", t)
    run.details["voxel"] = voxel
    return pcd, fg


def _write_cloud(run: _Run, pcd: Any) -> None:
    """`tmp/cloud.ply`, and the workspace dropped unless the config keeps it."""
    import open3d as o3d

    t = time.perf_counter()
    path = run.tmp / "cloud.ply"
    if not o3d.io.write_point_cloud(path, pcd, write_ascii=False):
        raise OSError(f"open3d could not write {path}")
    if not run.config.keep_workspace:
        shutil.rmtree(run.tmp / "work", ignore_errors=True)
    run.timed("write_s", t)


def _o3d_cloud(xyz: np.ndarray, bgr: np.ndarray):  # -> open3d.geometry.PointCloud
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, np.float64).reshape(-1, 3)))
    pcd.colors = o3d.utility.Vector3dVector(np.asarray(bgr)[:, ::-1].astype(np.float64) / 255.0)
    return pcd


def _method(rig, config: ReconConfig, backend: str) -> tuple[str, str]:
    """The foreground method that runs, and why: the config's, or the rig's choice for "auto"; stereo where
    the hull cannot run (no silhouettes in "full" mode, the CUDA backend)."""

    if config.method == "auto":
        method, reason = choose_method(rig, config.stereo)
    else:
        method, reason = config.method, "set by config"
    if method != "stereo" and config.foreground != "split":
        return "stereo", (
            f"{method} needs split mode's silhouettes (foreground={config.foreground!r}); {reason}"
        )
    if method != "stereo" and backend == "cuda":
        return "stereo", f"the CUDA backend densifies with patch match; {reason}"
    return method, reason


def _depth_range(
    session: CaptureSession, task: Task, xyz_sparse: np.ndarray, config: ReconConfig, rig=None
) -> tuple[tuple[float, float], str]:
    """The depth range that bounds disparities: the config's, the scene's, the sparse points', the rig's
    capture volume's, a default."""

    if config.depth_range is not None:
        return (float(config.depth_range[0]), float(config.depth_range[1])), "config"
    if session.scene.depth_range is not None:
        lo, hi = session.scene.depth_range
        return (float(lo), float(hi)), "scene"
    if len(xyz_sparse):
        try:
            return depth_range_from_points(xyz_sparse, list(task.cameras.values())), "sparse"
        except ValueError as exc:
            logger.info("task %d: %s; using the rig's or the default depth range", task.timestamp, exc)
    if rig is not None:
        return rig.depth_range(list(task.cameras.values())), "rig"
    return (float(config.default_depth_range[0]), float(config.default_depth_range[1])), "default"


@dataclass
class _Foreground:
    """A task's foreground before fusion, and what the held-out view needs to redo it without a camera."""

    xyz: np.ndarray
    bgr: np.ndarray
    voxel: float
    dense: Any = None  # stereo.DenseResult
    silhouettes: dict[str, np.ndarray] | None = None
    still: dict[str, np.ndarray] | None = None  # the people who keep still, carved apart (`_still_hull`)


def _foreground_stage(
    session: CaptureSession,
    task: Task,
    rig,
    method: str,
    depth_range: tuple[float, float],
    voxel: float,
    config: ReconConfig,
    out_dir: Path,
    stages: dict[str, float],
    details: dict[str, Any],
) -> tuple[_Foreground, tuple[np.ndarray, np.ndarray] | None]:
    """The task's foreground by `method` (everything, in "full" mode) and, in split mode, the cached static
    background (fused already)."""
    t = time.perf_counter()
    masks = silhouettes = still = None
    prefused = None
    if config.foreground == "split":
        # The background's depth range comes from the session and the config only (never from this task's
        # sparse points): the cached background must not depend on which task happened to build it.
        bg_range = background_depth_range(session, config)
        bg_xyz, bg_bgr, bg_info = background_cloud(
            session, background_ratio(task.r), bg_range, config, out_dir
        )
        prefused = (bg_xyz, bg_bgr)
        # No method is both "stereo" and "hull": `shown` is always set, to the masks where stereo runs.
        plain = difference_masks(session, task, config, out_dir)
        if method != "stereo":  # the hull carves with them and the people in frame, closed and filled
            silhouettes = plain
            still, details["silhouettes"] = still_people_masks(task, plain, config, bg_range[1])
            shown = silhouettes if still is None else union_masks(plain, still)
        if method != "hull":  # stereo matches within a margin around them
            masks = shown = grow_masks(plain, config, task.r)
            if method == "stereo" and config.silhouette_filter:  # the plain masks bound what stereo keeps
                silhouettes = plain
        details["background"] = bg_info
        details["foreground_share"] = float(np.mean([m.mean() for m in shown.values()]))
        stages["background_s"] = time.perf_counter() - t
    fg = _Foreground(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), voxel, None, silhouettes, still)
    t = time.perf_counter()
    hull = None
    if method in ("hull", "fused"):
        hull = _hull(task.images, task.cameras, silhouettes, rig, config)
        details["hull"] = _hull_stats(hull)
        people = _still_hull(task.images, task.cameras, still, rig, config)
        stages["hull_s"] = time.perf_counter() - t
        if people is not None:
            details["still_hull"] = _hull_stats(people)
        # Once per session and face in this process (the record's hull.boundary names the faces every time)
        warning = boundary_warning(hull.stats, rig)
        if warning is not None:
            logger.warning("%s: %s", session.name, warning)
            details["volume_warning"] = warning
        fg.xyz, fg.bgr, fg.voxel = hull.xyz, hull.bgr, hull.voxel
        if people is not None:
            fg.xyz, fg.bgr = np.concatenate([fg.xyz, people.xyz]), np.concatenate([fg.bgr, people.bgr])
    if method in ("stereo", "fused"):
        dense = _stereo(session, task, depth_range, config, masks)
        stages.update(dense.stages)
        details.update(
            pairs=[list(p) for p in dense.pairs],
            raw_points=dense.raw_points,
            disparity_ranges={k: list(v) for k, v in dense.disparity_ranges.items()},
        )
        fg.dense = dense
        if hull is None:
            fg.xyz, fg.bgr = dense.xyz, dense.bgr
            if silhouettes is not None:
                fg.xyz, fg.bgr = _silhouette_consistent(fg.xyz, fg.bgr, task, silhouettes, config, details)
        else:  # fused: the stereo points inside the hull refine its surface where the near pairs agree
            inside = hull.contains(dense.xyz)
            details["fused_stereo_points"] = int(inside.sum())
            fg.xyz = np.concatenate([fg.xyz, dense.xyz[inside]])  # the hulls' points, the still people's too
            fg.bgr = np.concatenate([fg.bgr, dense.bgr[inside]])
    stages["dense_s"] = time.perf_counter() - t + stages.get("background_s", 0.0)
    return fg, prefused


def _silhouette_consistent(
    xyz: np.ndarray,
    bgr: np.ndarray,
    task: Task,
    silhouettes: dict[str, np.ndarray],
    config: ReconConfig,
    details: dict[str, Any],
) -> tuple[np.ndarray, np.ndarray]:
    """The stereo points inside the silhouettes of every camera that sees them (`holdout.in_silhouettes`,
    the visual hull's own test applied to points: Laurentini's hull bounds the object)."""

    inside = in_silhouettes(xyz, task.cameras, silhouettes, tolerance_px=config.silhouette_tolerance_px)
    details["silhouette_filter"] = {
        "kept": int(inside.sum()),
        "of": len(xyz),
        "tolerance_px": config.silhouette_tolerance_px,
    }
    return xyz[inside], bgr[inside]


def _still_hull(images, cameras, still, rig, config: ReconConfig):  # -> hull.HullResult | None
    """The people who keep still (the person components motion does not hold, `still_people_masks`),
    carved on their own: united with the motion masks, a blob the segmenter puts on a mat in one view
    would widen the moving person's hull wherever it lines up with the other views' silhouettes (held-out
    IoU on pose2sim 0.66 -> 0.60). None when fewer cameras than the hull's min_views hold such a person."""
    if still is None or sum(bool(m.any()) for m in still.values()) < min(config.hull.min_views, len(still)):
        return None
    out = _hull(images, cameras, still, rig, config)
    return out if len(out.xyz) else None


def _hull(images, cameras, silhouettes, rig, config: ReconConfig):  # -> hull.HullResult

    return visual_hull(images, cameras, silhouettes, rig.volume, config.hull)


def _hull_stats(hull) -> dict[str, Any]:
    st = dict(hull.stats)
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in st.items()}


def _stereo(
    session: CaptureSession,
    task: Task,
    depth_range: tuple[float, float],
    config: ReconConfig,
    masks: dict[str, np.ndarray] | None,
):  # -> stereo.DenseResult
    import cv2

    bbox = config.bbox(session.scene)
    try:
        return dense_cpu(task.images, task.cameras, depth_range, config.stereo, masks, bbox)
    except ValueError as exc:
        raise ReconstructionFailed(task.timestamp, "no usable camera pair", error=str(exc)) from exc
    except cv2.error as exc:
        raise ReconstructionFailed(task.timestamp, "dense stage failed", error=str(exc)) from exc


def _holdout_choice(task: Task, method: str, fg: _Foreground) -> str:
    """The camera left out: `holdout.holdout_camera`'s turn, or (stereo alone) the next camera in turn
    whose absence still leaves a matched pair: leaving out the middle camera of a short arc leaves none,
    and an empty held-out cloud would score the rig, not the reconstruction."""

    ids = sorted(task.cameras)
    first = ho.holdout_camera(task.timestamp, ids)
    if method != "stereo" or fg.dense is None:
        return first
    order = ids[ids.index(first) :] + ids[: ids.index(first)]
    return next((c for c in order if len(fg.dense.without(c)[0])), first)


def _holdout(
    session: CaptureSession,
    task: Task,
    rig,
    method: str,
    fg: _Foreground,
    config: ReconConfig,
    out_dir: Path,
    tmp: Path,
) -> dict[str, Any]:
    """Leave one camera out (`holdout.holdout_camera`): the foreground again without it (hull: carved again
    from the other silhouettes; stereo: the pairs that do not hold it; fused: both), saved as holdout.npz
    and scored in that camera's view at holdout.EVAL_RATIO. A failure is recorded, never raised."""

    cam = _holdout_choice(task, method, fg)
    try:
        keep = [c for c in task.cameras if c != cam]
        hull = None
        xyz, bgr, voxel = np.zeros((0, 3)), np.zeros((0, 3), np.uint8), fg.voxel
        if method in ("hull", "fused"):
            if fg.silhouettes is None:
                raise ValueError("no silhouettes for the hull")
            hull = _hull(
                {c: task.images[c] for c in keep},
                {c: task.cameras[c] for c in keep},
                {c: fg.silhouettes[c] for c in keep},
                rig,
                config,
            )
            xyz, bgr, voxel = hull.xyz, hull.bgr, hull.voxel
            if fg.still is not None:
                kept = {c: fg.still[c] for c in keep}
                people = _still_hull(
                    {c: task.images[c] for c in keep}, {c: task.cameras[c] for c in keep}, kept, rig, config
                )
                if people is not None:
                    xyz, bgr = np.concatenate([xyz, people.xyz]), np.concatenate([bgr, people.bgr])
        if method in ("stereo", "fused") and fg.dense is not None:
            sx, sb = fg.dense.without(cam)
            if hull is not None:
                inside = hull.contains(sx)
                sx, sb = sx[inside], sb[inside]
                xyz, bgr = np.concatenate([xyz, sx]), np.concatenate([bgr, sb])
            else:  # stereo matched inside dilated masks: drop the margin of room by the N-1 silhouettes
                # The plain difference masks: GrabCut's completed silhouettes cost more than the task
                # itself at low r, and a margin filter needs no filled holes.
                sil = fg.silhouettes or difference_masks(session, task, config, out_dir)
                inside = ho.in_silhouettes(sx, {c: task.cameras[c] for c in keep}, {c: sil[c] for c in keep})
                xyz, bgr = sx[inside], sb[inside]
            if len(xyz):
                pcd = fuse(xyz, bgr, voxel, outlier_std=config.outlier_std)
                xyz = np.asarray(pcd.points)
                bgr = np.clip(np.asarray(pcd.colors)[:, ::-1] * 255.0 + 0.5, 0, 255).astype(np.uint8)
        people = fg.still is not None  # the hull carved the still people: its judge counts them
        ho.write_holdout(tmp / ho.HOLDOUT_NPZ, xyz, bgr, cam, voxel, people)
        camera, image, mask = ho.eval_view(session, task.timestamp, cam, config, out_dir, people)
        score = ho.score_view(xyz, bgr, camera, image, mask, voxel=voxel)
    except (ValueError, OSError, EdgereconError) as exc:
        logger.warning("task %d: held-out view %s not scored: %s", task.timestamp, cam, exc)
        return {"camera": cam, "error": f"{type(exc).__name__}: {exc}"}
    out: dict[str, Any] = {"camera": cam, **score.to_dict(), "points": len(xyz), "voxel": voxel}
    if hull is not None:
        out["hull"] = _hull_stats(hull)
    return out
