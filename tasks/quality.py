"""Reconstruction quality: the F-score of a cloud against a reference, the references themselves and the
quality of a window of tasks in which some were skipped (paper Sections 4.2 and 5.4).

F-score as Tanks and Temples defines it (Knapitsch et al. 2017, the paper's [20]): with tau a distance,
precision P = share of reconstructed points within tau of the reference, recall R = share of reference
points within tau of the reconstruction, F = 2PR / (P + R), and F = 0 when P = R = 0.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import logging
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Union

import numpy as np
from edgerecon.tasks.atomic import atomic_path, write_bytes_atomic, write_text_atomic
from edgerecon.tasks.errors import ReconstructionFailed, SessionError
from edgerecon.tasks.window_scores import WindowScores

if TYPE_CHECKING:
    import open3d as o3d
    from edgerecon.tasks.capture.session import CaptureSession
    from edgerecon.tasks.recon.config import ReconConfig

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
        pts = np.asarray(o3d.io.read_point_cloud(path).points, dtype=np.float64)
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


PREPARED_DIR = ".prepared"  # beside reference clouds: each one thinned at tau / 2, as `prepare` leaves it


def prepared_path(reference: str | Path, tau: float) -> Path:
    """Where the scoring form of one reference cloud at `tau` is kept (`prepare_reference`)."""
    ref = Path(reference)
    return ref.parent / PREPARED_DIR / f"{ref.stem}.tau{float(tau):.6f}.npy"


def prepare_reference(reference: CloudLike, tau: float) -> o3d.geometry.PointCloud:
    """`prepare(reference, tau)`, kept on disk beside a reference file the first time (a reference is
    scored by every run of its session: the rendered exact geometry or a gold cloud, thinned to tau / 2,
    loads in a millisecond instead of ~50 ms of reading and voxel thinning per scored task). The cache is
    the same points `prepare` returns; it is used only while newer than its reference, and a folder that
    cannot be written to just goes without it. `warm_references` fills it when a session is made."""
    if not isinstance(reference, (str, Path)):
        return prepare(reference, tau)
    ref = Path(reference)
    cache = prepared_path(ref, tau)
    try:
        if cache.stat().st_mtime_ns >= ref.stat().st_mtime_ns:
            return to_o3d(np.load(cache))
    except (OSError, ValueError):
        pass
    pc = prepare(ref, tau)
    try:
        buf = io.BytesIO()
        np.save(buf, np.asarray(pc.points, dtype=np.float64))
        write_bytes_atomic(cache, buf.getvalue())
    except OSError as exc:  # a read-only reference folder: score without the cache
        logger.debug("no prepared-reference cache for %s: %s", ref, exc)
    return pc


def _warm_gold(path: Path, session: CaptureSession) -> None:
    # no scale known for a default tau: the run's own tau prepares it on first use
    with contextlib.suppress(ValueError):
        warm_references([path], default_tau(session))


def warm_references(paths: Sequence[str | Path], tau: float) -> int:
    """Prepare (and cache) every reference of a session once, where it is made (render, gold), so no run
    pays it on its scoring path. Returns how many were prepared."""
    n = 0
    for p in paths:
        if Path(p).is_file():
            prepare_reference(p, tau)
            n += 1
    return n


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
REFERENCE_JSON = "reference.json"  # beside the golden clouds: how they were made (ReferenceInfo)
REFERENCE_FORMAT = 1
OUT_ROOT = Path("edgerecon-out")  # default outputs: OUT_ROOT/<session name>/{gold,run}, in the working dir
GOLD_WORK = "work"  # the gold's own task outputs and background cache: <gold dir>/work


class ReferenceMismatch(SessionError):
    """A reference cannot score this run: it was made with another configuration, for another session,
    lacks its record (`reference.json`), or lacks timestamps the run needs. The message names both sides
    and the command that rebuilds the reference (`rebuild`)."""

    def __init__(self, message: str, *, file: object | None = None, rebuild: str | None = None) -> None:
        self.rebuild = rebuild
        super().__init__(f"{message}; rebuild it with `{rebuild}`" if rebuild else message, file=file)


@dataclass(frozen=True)
class ReferenceInfo:
    """What `reference.json` records of a folder of reference clouds (`kind` "golden"), or a session's
    rendered exact geometry (`kind` "rendered": no configuration, it scores any reconstruction).

    `config_key` is `ReconConfig.key()` of the configuration every cloud was reconstructed with, `preset`
    its preset name (None: custom), `config` all its settings; `backend` the resolved backend ("cpu" or
    "cuda"); `ratio` the ratio of the clouds (1.0); `session` the session's name and `session_digest`
    `session.session_fingerprint(session)["digest"]` (its frames' sources with sizes, calibration and
    timestamps); `timestamps` those that have a cloud, `failed` timestamp -> reason for those that did
    not reconstruct; `version` the edgerecon version and `created` the UTC time (ISO 8601)."""

    path: Path
    kind: str = "golden"
    config_key: str | None = None
    preset: str | None = None
    backend: str | None = None
    ratio: float = 1.0
    session: str | None = None
    session_digest: str | None = None
    timestamps: tuple[int, ...] = ()
    failed: dict[int, str] = field(default_factory=dict)
    version: str | None = None
    created: str | None = None
    config: dict[str, Any] | None = None
    fingerprint: dict[str, Any] | None = None

    def cloud(self, timestamp: int) -> Path:
        return gold_path(self.path, timestamp)

    def describe(self) -> str:
        """The configuration in words: `preset 'fast' (config 1a2b3c4d5e6f, backend cpu, r = 1)`."""
        if self.kind == "rendered":
            return "the rendered exact geometry"
        name = f"preset {self.preset!r}" if self.preset else "a custom configuration"
        return f"{name} (config {self.config_key}, backend {self.backend}, r = {self.ratio:g})"

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": REFERENCE_FORMAT,
            "kind": self.kind,
            "config_key": self.config_key,
            "preset": self.preset,
            "backend": self.backend,
            "ratio": self.ratio,
            "session": {
                "name": self.session,
                "digest": self.session_digest,
                **(
                    {}
                    if self.fingerprint is None
                    else {k: v for k, v in self.fingerprint.items() if k not in ("name", "digest")}
                ),
            },
            "timestamps": list(self.timestamps),
            "failed": {str(k): v for k, v in self.failed.items()},
            "edgerecon_version": self.version,
            "created": self.created,
            "config": self.config,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], path: Path) -> ReferenceInfo:
        sess = data.get("session") or {}
        fp = {k: v for k, v in sess.items() if k not in ("name", "digest")} or None
        return cls(
            path=Path(path),
            kind=str(data.get("kind", "golden")),
            config_key=data.get("config_key"),
            preset=data.get("preset"),
            backend=data.get("backend"),
            ratio=float(data.get("ratio", 1.0)),
            session=sess.get("name"),
            session_digest=sess.get("digest"),
            timestamps=tuple(int(t) for t in data.get("timestamps", ())),
            failed={int(k): str(v) for k, v in (data.get("failed") or {}).items()},
            version=data.get("edgerecon_version"),
            created=data.get("created"),
            config=data.get("config"),
            fingerprint=fp,
        )


@dataclass(frozen=True)
class GoldProgress:
    """One step of `make_gold`, passed to its `progress` callback after each timestamp: `done` of `total`
    finished, `status` "ok", "kept" (a cloud of the same configuration was there) or "failed"."""

    done: int
    total: int
    timestamp: int
    status: str
    seconds: float
    reason: str | None = None


def gold_path(gold_dir: str | Path, timestamp: int) -> Path:
    return Path(gold_dir) / f"{timestamp:06d}.ply"


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("edgerecon")
    except PackageNotFoundError:
        return "unknown"


def _session_arg(session: CaptureSession) -> str:
    return str(session.manifest_path or session.root)


def rebuild_command(session: CaptureSession | str, preset: str | None, gold_dir: str | Path) -> str:
    """The command line that (re)builds a reference of `preset` for `session` into `gold_dir`."""
    arg = session if isinstance(session, str) else _session_arg(session)
    p = f" --preset {preset}" if preset else " --preset <name of a preset; this configuration is custom>"
    return f"edgerecon gold {arg}{p} --out {gold_dir}"


def default_gold_dir(session: CaptureSession | str, cwd: str | Path | None = None) -> Path:
    """Where `edgerecon gold SESSION` writes by default: `edgerecon-out/<session name>/gold` under the
    working directory (`cwd`), never inside the capture folder (which may be read-only)."""
    name = session if isinstance(session, str) else session.name
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name)) or "session"
    return Path.cwd() / OUT_ROOT / safe / "gold" if cwd is None else Path(cwd) / OUT_ROOT / safe / "gold"


def read_reference_info(gold_dir: str | Path) -> ReferenceInfo | None:
    """The `reference.json` of a folder of reference clouds, or None when it has none (an old or
    hand-made reference). An unreadable file is an error (SessionError)."""
    p = Path(gold_dir) / REFERENCE_JSON
    if not p.is_file():
        return None
    try:
        return ReferenceInfo.from_dict(json.loads(p.read_text()), Path(gold_dir))
    except (OSError, ValueError, TypeError, AttributeError) as exc:
        raise SessionError(f"reference record cannot be read: {exc}", file=p) from exc


def _write_reference_info(info: ReferenceInfo) -> None:
    """Write `reference.json` atomically (a temporary file renamed over the old one)."""
    write_text_atomic(info.path / REFERENCE_JSON, json.dumps(info.to_dict(), indent=1, default=str) + "\n")


def make_gold(
    session: CaptureSession,
    gold_dir: str | Path,
    timestamps: Sequence[int] | None = None,
    *,
    preset: str | None = None,
    config: ReconConfig | None = None,
    backend: str = "auto",
    ratio: float = 1.0,
    work_dir: str | Path | None = None,
    overwrite: bool = False,
    progress: Callable[[GoldProgress], None] | None = None,
) -> Path:
    """Reconstruct each timestamp at r = `ratio` (1 = full resolution, as the paper's golden clouds) with
    ONE configuration and write its cloud to `gold_dir/<ts:06d>.ply`, with `gold_dir/reference.json`
    (`ReferenceInfo`: configuration key and settings, preset, backend, ratio, the session's name and
    fingerprint, timestamps, edgerecon version, time), rewritten atomically after every timestamp.

    The configuration is `config`, else the preset `preset`, else `reconstruct.DEFAULT_PRESET` (the
    session flow's own default, so that its reconstructions at r = 1 score F = 1 against these clouds).
    The reconstructions run under `work_dir` (default `gold_dir/work`; its background cache is reused by a
    later call). A cloud already there from the same configuration and session is kept unless `overwrite`;
    a folder holding clouds of another configuration or session, or clouds without a `reference.json`,
    is refused (ReferenceMismatch) unless `overwrite`, which replaces them.

    `progress` is called after each timestamp with a `GoldProgress`. A timestamp that fails is logged,
    recorded in `failed` and left without a cloud (`reference_cloud` then raises). Returns `gold_dir`."""
    from edgerecon.tasks.recon.config import DEFAULT_PRESET, preset_config
    from edgerecon.tasks.recon.reconstruct import resolve_backend
    from edgerecon.tasks.recon.record import quantise_ratio

    if config is None:
        config = preset_config(preset or DEFAULT_PRESET)
    gold = Path(gold_dir)
    work = Path(work_dir) if work_dir is not None else gold / GOLD_WORK
    gold.mkdir(parents=True, exist_ok=True)
    resolved = resolve_backend(backend)
    info = _gold_info(session, gold, config, resolved, quantise_ratio(ratio))
    old = _clear_mismatched(session, gold, info, overwrite)
    done: set[int] = set(old.timestamps) if old is not None else set()
    failed: dict[int, str] = dict(old.failed) if old is not None else {}
    todo = list(session.timestamps if timestamps is None else timestamps)
    for i, ts in enumerate(todo):
        t0 = time.perf_counter()
        if gold_path(gold, ts).is_file() and ts in done and not overwrite:
            status, reason = "kept", None
        else:
            status, reason = _gold_one(session, ts, info, config, resolved, work, overwrite)
        if reason is None:
            done.add(ts)
            failed.pop(ts, None)
        else:
            done.discard(ts)
            failed[ts] = reason
        info = dataclasses.replace(info, timestamps=tuple(sorted(done)), failed=dict(sorted(failed.items())))
        _write_reference_info(info)
        if progress is not None:
            progress(GoldProgress(i + 1, len(todo), int(ts), status, time.perf_counter() - t0, reason))
    if not todo:
        _write_reference_info(dataclasses.replace(info, timestamps=tuple(sorted(done))))
    return gold


def _gold_info(
    session: CaptureSession, gold: Path, config: ReconConfig, backend: str, ratio: float
) -> ReferenceInfo:
    """What a gold folder made now with `config` records (its `reference.json`), before any cloud."""
    from edgerecon.tasks.capture.session import session_fingerprint
    from edgerecon.tasks.recon.config import preset_name

    fp = session_fingerprint(session)
    return ReferenceInfo(
        path=gold,
        config_key=config.key(),
        preset=preset_name(config),
        backend=backend,
        ratio=ratio,
        session=session.name,
        session_digest=fp["digest"],
        version=_version(),
        created=datetime.now(UTC).isoformat(timespec="seconds"),
        config=dataclasses.asdict(config),
        fingerprint=fp,
    )


def _clear_mismatched(
    session: CaptureSession, gold: Path, info: ReferenceInfo, overwrite: bool
) -> ReferenceInfo | None:
    """The folder's earlier `reference.json` when it was made the same way (its clouds are kept); clouds of
    another configuration, backend, ratio or session (or without a `reference.json`) are refused
    (ReferenceMismatch), or removed with `overwrite` (then None)."""
    old = read_reference_info(gold)
    clouds = sorted(gold.glob("[0-9]*.ply"))
    same = old is not None and (old.config_key, old.backend, old.ratio, old.session_digest) == (
        info.config_key,
        info.backend,
        info.ratio,
        info.session_digest,
    )
    if not (clouds or old is not None) or same:
        return old
    if not overwrite:
        had = "clouds without a reference.json" if old is None else old.describe()
        raise ReferenceMismatch(
            f"gold folder {gold} holds {had} for session {old.session if old else '?'}, not "
            f"{info.describe()} for session {session.name!r}; pass overwrite=True (--overwrite) to "
            "replace them, or another folder",
            file=gold,
            rebuild=rebuild_command(session, info.preset, gold) + " --overwrite",
        )
    for c in clouds:
        c.unlink()
    (gold / REFERENCE_JSON).unlink(missing_ok=True)
    return None


def _gold_one(
    session: CaptureSession,
    ts: int,
    info: ReferenceInfo,
    config: ReconConfig,
    backend: str,
    work: Path,
    overwrite: bool,
) -> tuple[str, str | None]:
    """Reconstruct timestamp ts at the folder's ratio and copy its cloud in: ("ok", None), or ("failed",
    the reason) with no cloud left for it."""
    from edgerecon.tasks.recon.reconstruct import reconstruct_task_safe

    dst = gold_path(info.path, ts)
    rec = reconstruct_task_safe(
        session, ts, info.ratio, work, backend=backend, config=config, overwrite=overwrite
    )
    if rec.status != "ok":
        logger.warning("gold: timestamp %d failed: %s", ts, rec.reason)
        dst.unlink(missing_ok=True)
        return "failed", str(rec.reason)
    with atomic_path(dst) as tmp:
        shutil.copyfile(str(rec.cloud), tmp)
    _warm_gold(dst, session)
    return "ok", None


def check_reference(
    gold_dir: str | Path,
    config_key: str,
    session: CaptureSession,
    *,
    backend: str | None = None,
    timestamps: Sequence[int] | None = None,
    ratio: float = 1.0,
) -> ReferenceInfo:
    """Check, before the first epoch, that the references in `gold_dir` can score this run: returns their
    `ReferenceInfo` or raises.

    `config_key` is `ReconConfig.key()` of the configuration the run reconstructs with (for a preset name,
    `reconstruct.preset_config(preset).key()`), `session` the run's session. The session's own rendered
    exact geometry (`session.reference.kind == "rendered"` at `gold_dir`) scores any configuration: its
    ReferenceInfo has kind "rendered". A golden folder must hold `reference.json` (written by `make_gold`)
    recording the same configuration key, the same session (name and fingerprint) and `ratio`; with
    `backend` ("cpu"/"cuda", not "auto") the same backend; with `timestamps` a cloud for each.

    Raises SessionError when `gold_dir` does not exist, ReferenceMismatch (a SessionError) when the
    reference has no `reference.json` (old or hand-made), was made with another configuration or for
    another session, or lacks timestamps; its message names both configurations and the command that
    rebuilds the reference (`edgerecon gold SESSION --preset P --out DIR`)."""
    from edgerecon.tasks.capture.session import session_fingerprint
    from edgerecon.tasks.recon.config import preset_name

    gold = Path(gold_dir)
    want = preset_name(config_key)
    want_words = (f"preset {want!r}" if want else "a custom configuration") + f" (config {config_key})"
    rebuild = rebuild_command(session, want, gold)
    ref = session.reference
    if ref is not None and ref.kind == "rendered" and _same_dir(ref.path, gold):
        if not gold.is_dir():
            raise SessionError(f"rendered reference folder {gold} does not exist", file=session.manifest_path)
        return ReferenceInfo(
            path=gold,
            kind="rendered",
            session=session.name,
            timestamps=tuple(t for t in session.timestamps if gold_path(gold, t).is_file()),
        )
    if not gold.is_dir():
        raise SessionError(f"reference folder {gold} does not exist: build it with `{rebuild}`", file=gold)
    info = read_reference_info(gold)
    if info is None:
        raise ReferenceMismatch(
            f"reference {gold} has no {REFERENCE_JSON}: it was made by an older edgerecon or by hand, so the "
            f"configuration of its clouds is unknown and they may not match this run's {want_words}",
            file=gold,
            rebuild=rebuild,
        )
    if info.kind == "rendered":
        return info
    if info.config_key != config_key:
        raise ReferenceMismatch(
            f"reference {gold} was reconstructed with {info.describe()} but this run reconstructs with "
            f"{want_words}: a task would not score F = 1 against its own reference at r = 1",
            file=gold,
            rebuild=rebuild,
        )
    if backend not in (None, "auto") and info.backend not in (None, backend):
        raise ReferenceMismatch(
            f"reference {gold} was reconstructed on backend {info.backend} but this run uses {backend}",
            file=gold,
            rebuild=rebuild.replace(" --out", f" --backend {backend} --out"),
        )
    if abs(info.ratio - float(ratio)) > 1e-9:
        raise ReferenceMismatch(
            f"reference {gold} holds clouds at r = {info.ratio:g}, not r = {ratio:g}",
            file=gold,
            rebuild=rebuild,
        )
    digest = session_fingerprint(session)["digest"]
    if info.session != session.name or info.session_digest != digest:
        raise ReferenceMismatch(
            f"reference {gold} was made for session {info.session!r} (fingerprint {info.session_digest}) but "
            f"this run reconstructs session {session.name!r} (fingerprint {digest}: other frames, sizes, "
            "calibration or timestamps)",
            file=gold,
            rebuild=rebuild,
        )
    if timestamps is not None:
        have = set(info.timestamps)
        missing = [int(t) for t in timestamps if int(t) not in have or not gold_path(gold, t).is_file()]
        if missing:
            shown = ",".join(map(str, missing[:20])) + (",..." if len(missing) > 20 else "")
            raise ReferenceMismatch(
                f"reference {gold} has no cloud for {len(missing)} of the run's timestamps ({shown})",
                file=gold,
                rebuild=f"{rebuild} --timestamps {','.join(map(str, missing))}",
            )
    return info


def _same_dir(a: str | Path, b: str | Path) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except OSError:
        return False


def _has_clouds(folder: Path) -> bool:
    return folder.is_dir() and ((folder / REFERENCE_JSON).is_file() or any(folder.glob("[0-9]*.ply")))


def find_reference(
    session: CaptureSession,
    out_dir: str | Path | None = None,
    *,
    explicit: str | Path | None = None,
    cwd: str | Path | None = None,
) -> Path | None:
    """The folder of this session's reference clouds, found without a hand-written manifest entry.

    Looked for in this order; the first that applies wins:

    1. `explicit` (a path the user gave): returned as it is, even when missing (`check_reference` then
       says so) -- a reference the user named is never silently replaced by another;
    2. the session's own `reference` (its manifest's `[reference]`: rendered exact geometry or golden
       clouds), when that folder exists;
    3. `<out_dir>/../gold`: the sibling of the run's output folder (`edgerecon run` writes to
       `edgerecon-out/<session name>/run`, `edgerecon gold` to `edgerecon-out/<session name>/gold`);
    4. `edgerecon-out/<session name>/gold` under `cwd` (default: the working directory),
       `default_gold_dir(session)`: where `edgerecon gold SESSION` writes without `--out`.

    Candidates 2-4 count when the folder holds a `reference.json` or at least one `<ts:06d>.ply`.
    Returns None when none is found (the run then has no quality to observe). Finding is not checking:
    pass the result to `check_reference` before trusting it."""
    if explicit is not None:
        return Path(explicit)
    ref = session.reference
    if ref is not None:
        if _has_clouds(Path(ref.path)):
            return Path(ref.path)
        logger.warning(
            "session %s names reference %s, which holds no clouds; looking elsewhere", session.name, ref.path
        )
    candidates = []
    if out_dir is not None:
        candidates.append(Path(out_dir).resolve().parent / "gold")
    candidates.append(default_gold_dir(session, cwd))
    return next((c for c in candidates if _has_clouds(c)), None)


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
class WindowQuality(WindowScores[FScore]):
    """Per-task F-scores of one window and their mean (the observed quality a-hat^t of the epoch)."""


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
        ref = prepare_reference(ref_of(ts), tau) if voxel else prepare(ref_of(ts), tau, voxel)
        fs = fscore_prepared(prep(src, cloud), ref, tau)
        scores[ts], source[ts], details[ts] = fs.fscore, src, fs
    mean = float(np.mean(list(scores.values()))) if scores else 0.0
    return WindowQuality(scores=scores, source=source, mean=mean, details=details)


def require_ok(record: Any) -> Path:
    """The cloud path of a successful TaskRecord; raises ReconstructionFailed for a failed one."""
    if getattr(record, "status", None) != "ok":
        raise ReconstructionFailed(record.timestamp, str(record.reason))
    return Path(record.cloud)
