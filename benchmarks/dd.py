"""Benchmark of the difference detector: the plain full-resolution reference against the fast
implementation, in one run on the same decoded frames, on (a) a rendered 5-camera 1920x1080 `walk`
session and (b) the real 4-camera `pose2sim_single`.

Decoding is timed apart: every frame is decoded once into memory first (`decode_tasks_per_s`), then
each implementation differences the same in-memory frames (`*_tasks_per_s` count differencing only).

`with_decoding` (issue 22) is the DD as the flow runs it, reading the session's files: the detector of
revision BEFORE_REV (main before issue 22's DD work, loaded from git) on frames decoded as they were then
(OpenCV's own gray decode), against the current detector on the session itself, with its read pool
(`after`, what the flow runs) and without it (`after_serial`), interleaved per d in ROUNDS rounds of one
run (so all see the same load on this shared box; the 1-minute load average is recorded before and
after); the tasks/s are consumed tasks (each decoded once) over the wall time of `select`, and the
decisions and scores are compared. The files are read once before timing, so the page cache holds them:
a session evicted from it is bound by the disk instead (5 x 6.2 MB a task).
Decisions are compared three ways for each d: free-running sequential selections over the whole
sequence (position by position: one flip moves every later reference, so this is the strictest),
the fast decision at every step of the reference's own selection path, and per pair (i, j).

`python -m benchmarks dd` writes benchmarks/results/dd.json.
"""

from __future__ import annotations

import logging
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from benchmarks.common import SHARED_DATA, write_report

THRESHOLDS = (0.01, 0.02, 0.04, 0.06)
RENDER = {"scenario": "walk", "cameras": 5, "timestamps": 30, "width": 1920, "height": 1080}
PAIR_STRIDE = 3  # pairs (i, j): i every PAIR_STRIDE tasks, j in i+1..i+PAIR_REACH
PAIR_REACH = 15
BEFORE_REV = "1d61828"  # main before issue 22's DD work: what "before" means in `with_decoding`
ROUNDS = {"rendered_walk_1080p": 3, "pose2sim_single": 1}  # video decodes alike before and after: 1 round

logger = logging.getLogger(__name__)


class MemoryFrames:
    """Every gray frame of a session decoded once: both implementations difference the same arrays."""

    def __init__(self, session: Any) -> None:
        self.camera_ids = list(session.camera_ids)
        self.timestamps = list(session.timestamps)
        t0 = time.perf_counter()
        self.frames = {
            c: {t: session.frame(c, t, gray=True) for t in self.timestamps} for c in self.camera_ids
        }
        self.decode_s = time.perf_counter() - t0

    def frame(self, camera_id: str, timestamp: int, r: float = 1.0, *, gray: bool = False) -> np.ndarray:
        return self.frames[camera_id][timestamp]


def _decisions(selected: list[int], timestamps: list[int]) -> np.ndarray:
    chosen = set(selected)
    return np.array([t in chosen for t in timestamps])


def measure(name: str, session: Any) -> dict[str, Any]:
    """All figures of one dataset."""
    from edgerecon.tasks.difference import DifferenceDetector

    mem = MemoryFrames(session)
    ts = mem.timestamps
    h, w = next(iter(mem.frames.values()))[ts[0]].shape
    out: dict[str, Any] = {
        "cameras": len(mem.camera_ids),
        "tasks": len(ts),
        "frames": len(ts) * len(mem.camera_ids),
        "resolution": f"{w}x{h}",
        "decode_s": mem.decode_s,
        "decode_tasks_per_s": len(ts) / mem.decode_s,
        "per_threshold": {},
    }
    ref_time = fast_time = exact_time = 0.0
    ref_tasks = fast_tasks = exact_tasks = 0
    worst_free = worst_forced = 1.0
    for d in THRESHOLDS:
        # Fresh detectors per d: each prepares every task once, as a real window would.
        ref_dd = DifferenceDetector(mem, fast=False)
        fast_dd = DifferenceDetector(mem)
        exact_dd = DifferenceDetector(mem, scale=1.0)
        ref_sel = ref_dd.select(ts, d)
        fast_sel = fast_dd.select(ts, d)
        exact_sel = exact_dd.select(ts, d)
        ref_time += ref_sel.diff_s
        fast_time += fast_sel.diff_s
        exact_time += exact_sel.diff_s
        ref_tasks += len(ref_sel.consumed) - 1  # the first task is selected without differencing
        fast_tasks += len(fast_sel.consumed) - 1
        exact_tasks += len(exact_sel.consumed) - 1
        free = float(np.mean(_decisions(ref_sel.selected, ts) == _decisions(fast_sel.selected, ts)))
        # The fast decision at each step of the reference's path (same reference frames as the reference).
        forced, reference = [], ts[0]
        for t in ts[1:]:
            ref_take = ref_sel.scores[t] > d
            forced.append(fast_dd.exceeds(reference, t, d)[0] == ref_take)
            if ref_take:
                reference = t
        worst_free = min(worst_free, free)
        worst_forced = min(worst_forced, float(np.mean(forced)))
        out["per_threshold"][str(d)] = {
            "reference_selected": len(ref_sel.selected),
            "fast_selected": len(fast_sel.selected),
            "sequential_agreement": free,
            "stepwise_agreement": float(np.mean(forced)),
            "identical_selection": fast_sel.selected == ref_sel.selected,
            "exact_identical_selection": exact_sel.selected == ref_sel.selected,
            "fast_refined_share": fast_sel.refined / max(1, len(fast_sel.consumed) - 1),
        }
        logger.info(
            "%s d=%s: reference %d selected, fast %d", name, d, len(ref_sel.selected), len(fast_sel.selected)
        )
    out.update(pair_agreement(mem))
    out["reference_tasks_per_s"] = ref_tasks / ref_time
    out["fast_tasks_per_s"] = fast_tasks / fast_time
    out["exact_fast_tasks_per_s"] = exact_tasks / exact_time
    out["speedup"] = out["fast_tasks_per_s"] / out["reference_tasks_per_s"]
    out["exact_speedup"] = out["exact_fast_tasks_per_s"] / out["reference_tasks_per_s"]
    out["fast_tasks_per_s_with_decoding"] = 1.0 / (
        1.0 / out["fast_tasks_per_s"] + 1.0 / out["decode_tasks_per_s"]
    )
    out["sequential_agreement"] = worst_free
    out["stepwise_agreement"] = worst_forced
    out["decision_agreement"] = min(worst_free, worst_forced, out["pair_agreement"])
    return out


def pair_agreement(mem: MemoryFrames) -> dict[str, Any]:
    """Per-pair decisions (score(i, j) > d) of the fast implementation against the reference, with and
    without the near-threshold refinement, and the sampled score's relative error."""
    from edgerecon.tasks.difference import DifferenceDetector

    ts = mem.timestamps
    pairs = [
        (ts[i], ts[j])
        for i in range(0, len(ts), PAIR_STRIDE)
        for j in range(i + 1, min(len(ts), i + 1 + PAIR_REACH))
    ]
    ref_dd, fast_dd = DifferenceDetector(mem, fast=False), DifferenceDetector(mem)
    ref = np.array([ref_dd.score(i, j) for i, j in pairs])
    sampled = np.array([fast_dd.score(i, j) for i, j in pairs])
    refined = {d: np.array([fast_dd.exceeds(i, j, d)[0] for i, j in pairs]) for d in THRESHOLDS}
    by_d = {
        str(d): {
            "pair_agreement": float(np.mean(refined[d] == (ref > d))),
            "pair_agreement_unrefined": float(np.mean((sampled > d) == (ref > d))),
        }
        for d in THRESHOLDS
    }
    rel = np.abs(sampled - ref) / np.maximum(ref, 1e-9)
    return {
        "pairs": len(pairs),
        "pair_agreement": min(v["pair_agreement"] for v in by_d.values()),
        "pair_agreement_unrefined": min(v["pair_agreement_unrefined"] for v in by_d.values()),
        "pair_by_threshold": by_d,
        "sampled_score_rel_error": {"median": float(np.median(rel)), "max": float(np.max(rel))},
        "pair_score_range": [float(ref.min()), float(ref.max())],
    }


class BeforeDecode:
    """A session's gray frames decoded as at BEFORE_REV: an image file through `cv2.imdecode` with
    IMREAD_GRAYSCALE after the header check, anything else through the session (video is unchanged)."""

    def __init__(self, session: Any) -> None:
        self.session = session
        self.camera_ids = list(session.camera_ids)

    def frame(self, camera_id: str, timestamp: int, r: float = 1.0, *, gray: bool = False) -> np.ndarray:
        from edgerecon.tasks.capture.frames import ImageFolderSource, header_size

        src = self.session.sources[camera_id]
        if not isinstance(src, ImageFolderSource):
            return self.session.frame(camera_id, timestamp, gray=True)  # type: ignore[no-any-return]
        data = np.fromfile(str(src.files[timestamp]), dtype=np.uint8)
        header_size(data[: 1 << 16].tobytes())
        return cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)


def before_detector(rev: str = BEFORE_REV) -> Any:
    """The DifferenceDetector class of revision `rev` (from git), or a string saying why there is none."""
    root = Path(__file__).resolve().parents[1]
    try:
        cmd = ["git", "show", f"{rev}:tasks/difference.py"]
        src = subprocess.run(cmd, cwd=root, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        return f"unavailable: git show {rev}:tasks/difference.py failed ({exc})"
    mod = types.ModuleType("edgerecon_dd_before")
    sys.modules[mod.__name__] = mod  # dataclasses look their module up
    exec(compile(src, f"{rev}:tasks/difference.py", "exec"), mod.__dict__)
    return mod.DifferenceDetector


SIDES = ("before", "after", "after_serial")


def _detector(side: str, session: Any, before: Any) -> Any:
    """The detector of one side: BEFORE_REV's on OpenCV's gray decode, or today's on the session."""
    from edgerecon.tasks.difference import DifferenceDetector

    return before(BeforeDecode(session)) if side == "before" else DifferenceDetector(session)


def _select(side: str, dd: Any, ts: list[int], d: float) -> Any:
    """`dd.select(ts, d)`; `after_serial` with a task's frames read one by one on this thread (the
    detector's read pool off), to show what the pool adds."""
    import edgerecon.tasks.difference as difference

    pool = difference._read_pool
    if side == "after_serial":
        difference._read_pool = lambda: None  # type: ignore[assignment]
    try:
        return dd.select(ts, d)
    finally:
        difference._read_pool = pool  # type: ignore[assignment]


def with_decoding(session: Any, before: Any, rounds: int = 3) -> dict[str, Any]:
    """Tasks/s of the whole DD (reading the files) before and after (with and without the read pool),
    interleaved, whether every decision and score is the same, and where the after side's wall time
    went (decoding, differencing, the rest)."""
    from edgerecon.tasks.capture.frames import _bmp_shortcuts
    from edgerecon.tasks.difference import DifferenceDetector

    ts = list(session.timestamps)
    # Not timed: the page cache warmed, and the once-a-process check of the BMP shortcuts (timed apart).
    before(BeforeDecode(session)).select(ts, THRESHOLDS[0])
    t0 = time.perf_counter()
    _bmp_shortcuts()
    check_s = time.perf_counter() - t0
    DifferenceDetector(session).select(ts, THRESHOLDS[0])
    walls: dict[str, list[float]] = {side: [] for side in SIDES}
    cpus: dict[str, list[float]] = {side: [] for side in SIDES}
    tasks = 0
    same_selection = same_scores = True
    refined = dict.fromkeys(SIDES, 0)
    split = {"decode_s": 0.0, "diff_s": 0.0, "wall_s": 0.0}  # the after side's, over all rounds
    load = {"before_run": os.getloadavg()[0]}
    for _ in range(rounds):
        wall = dict.fromkeys(SIDES, 0.0)
        cpu = dict.fromkeys(SIDES, 0.0)
        tasks = 0
        for d in THRESHOLDS:
            sels = {}
            for side in SIDES:
                dd = _detector(side, session, before)
                c0, t0 = _cpu_s(), time.perf_counter()
                sels[side] = _select(side, dd, ts, d)
                wall[side] += time.perf_counter() - t0
                cpu[side] += _cpu_s() - c0
                refined[side] += sels[side].refined
            split["decode_s"] += sels["after"].decode_s
            split["diff_s"] += sels["after"].diff_s
            tasks += len(sels["after"].consumed)
            for side in ("after", "after_serial"):
                same_selection &= sels["before"].selected == sels[side].selected
                same_scores &= sels["before"].scores == sels[side].scores
        split["wall_s"] += wall["after"]
        for side in wall:
            walls[side].append(wall[side])
            cpus[side].append(cpu[side])
    load["after_run"] = os.getloadavg()[0]
    rate = {side: [tasks / w for w in ws] for side, ws in walls.items()}
    return {
        "before_rev": BEFORE_REV,
        "rounds": rounds,
        "tasks_per_round": tasks,
        "before_tasks_per_s": statistics.median(rate["before"]),
        "after_tasks_per_s": statistics.median(rate["after"]),
        "after_serial_tasks_per_s": statistics.median(rate["after_serial"]),
        "after_serial_cpu_ms_per_task": 1e3 * statistics.median(cpus["after_serial"]) / tasks,
        # Where the after side's wall time went: reading and decoding frames (the sample, extremes and
        # re-checks' full frames), differencing them, and the rest (selection logic, thread hand-offs).
        "after_wall_split": {
            "decode": split["decode_s"] / split["wall_s"],
            "diff": split["diff_s"] / split["wall_s"],
            "other": 1.0 - (split["decode_s"] + split["diff_s"]) / split["wall_s"],
        },
        "read_threads": _read_threads(),
        "load_average_1min": load,
        "ratio": statistics.median(a / b for a, b in zip(rate["after"], rate["before"], strict=True)),
        # CPU seconds (user + system, all threads) per task: what the box's load does not inflate as much
        "before_cpu_ms_per_task": 1e3 * statistics.median(cpus["before"]) / tasks,
        "after_cpu_ms_per_task": 1e3 * statistics.median(cpus["after"]) / tasks,
        "cpu_ratio": statistics.median(
            b / a for a, b in zip(cpus["after"], cpus["before"], strict=True) if a > 0
        ),
        "per_round_tasks_per_s": rate,
        "refined": refined,
        "bmp_shortcut_check_s": check_s,  # once per process, before the first BMP frame
        "identical_selection": same_selection,
        "identical_scores": same_scores,
    }


def _read_threads() -> int:
    """How many threads the detector reads a task's image frames on (1: the caller's thread alone)."""
    from edgerecon.tasks.difference import _read_pool

    pool = _read_pool()
    return 1 if pool is None else int(pool._max_workers)


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


WITH_DECODING_TARGET = 100.0  # tasks/s with decoding on 5 x 1080p image frames (issue 22)


def decoding_summary(primary: dict[str, Any], measured: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The with-decoding figures of the primary dataset and whether the decisions held on every one."""
    runs = {k: v["with_decoding"] for k, v in measured.items() if "skipped" not in v["with_decoding"]}
    p = primary["with_decoding"]
    if "skipped" in p:
        return {"with_decoding": p}
    return {
        "with_decoding_before_tasks_per_s": p["before_tasks_per_s"],
        "with_decoding_tasks_per_s": p["after_tasks_per_s"],
        "with_decoding_ratio": p["ratio"],
        "with_decoding_cpu_ms_per_task": {
            "before": p["before_cpu_ms_per_task"],
            "after": p["after_cpu_ms_per_task"],
        },
        "with_decoding_cpu_ratio": p["cpu_ratio"],
        "with_decoding_serial_tasks_per_s": p["after_serial_tasks_per_s"],
        "with_decoding_read_threads": p["read_threads"],
        "with_decoding_wall_split": p["after_wall_split"],
        "with_decoding_load_average_1min": p["load_average_1min"],
        "with_decoding_target": WITH_DECODING_TARGET,
        "with_decoding_target_met": p["after_tasks_per_s"] >= WITH_DECODING_TARGET,
        "same_decisions_as_before": all(
            r["identical_selection"] and r["identical_scores"] for r in runs.values()
        ),
    }


def video_luma(path: Path, frames: int = 60) -> dict[str, Any]:
    """Video luma two ways on one camera: decoded in colour and converted (what the DD reads, before and
    after) against the Y plane (CAP_PROP_CONVERT_RGB off: FFmpeg hands OpenCV its yuv420p luma), which
    is not the same gray, so the DD does not use it (its decisions would not be provably the same)."""

    def grab(convert: bool) -> tuple[list[np.ndarray], float]:
        cap = cv2.VideoCapture(str(path))
        if not convert and not cap.set(cv2.CAP_PROP_CONVERT_RGB, 0):
            return [], 0.0
        t0, out = time.perf_counter(), []
        for _ in range(frames):
            ok, img = cap.read()
            if not ok:
                break
            out.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if convert else img)
        wall = time.perf_counter() - t0
        cap.release()
        return out, wall

    gray, gray_s = grab(True)
    luma, luma_s = grab(False)
    same_shape = bool(luma) and all(y.shape == g.shape for y, g in zip(luma, gray, strict=False))
    diff = max(int(cv2.absdiff(y, g).max()) for y, g in zip(luma, gray, strict=False)) if same_shape else None
    return {
        "file": str(path),
        "frames": len(gray),
        "colour_then_gray_fps": len(gray) / gray_s if gray_s else None,
        "y_plane_fps": len(luma) / luma_s if luma_s else None,
        "y_plane_shape_matches": same_shape,
        "y_plane_max_abs_diff_to_gray": diff,
    }


def datasets() -> dict[str, Any]:
    """The sessions to measure, by name; a dataset that cannot be had is recorded with the reason."""
    from edgerecon.tasks.capture.session import CaptureSession

    found: dict[str, Any] = {}
    try:
        from edgerecon.tasks.render.session import render_session

        folder = Path(tempfile.gettempdir()) / "edgerecon-dd-bench" / "walk-5x30-1920x1080"
        r = RENDER
        manifest = render_session(
            r["scenario"],
            folder,
            cameras=r["cameras"],
            timestamps=r["timestamps"],
            width=r["width"],
            height=r["height"],
        )
        found["rendered_walk_1080p"] = CaptureSession.open(manifest)
    except Exception as exc:  # the renderer is another room's; record why it is missing
        logger.warning("rendered walk session unavailable: %s", exc)
        found["rendered_walk_1080p"] = f"unavailable: {exc!r}"
    pose2sim = SHARED_DATA / "pose2sim_single"
    found["pose2sim_single"] = CaptureSession.open(pose2sim) if pose2sim.is_dir() else f"absent: {pose2sim}"
    return found


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    per: dict[str, Any] = {}
    before = before_detector()
    for name, session in datasets().items():
        if isinstance(session, str):
            per[name] = {"skipped": session}
            continue
        print(f"dd benchmark: {name}", flush=True)
        decoding = (
            with_decoding(session, before, ROUNDS.get(name, 1))
            if not isinstance(before, str)
            else {"skipped": before}
        )
        print(f"  with decoding: {decoding}", flush=True)
        per[name] = measure(name, session)
        per[name]["with_decoding"] = decoding
    measured = {k: v for k, v in per.items() if "skipped" not in v}
    if not measured:
        raise SystemExit("no dataset could be measured")
    primary = measured.get("rendered_walk_1080p") or next(iter(measured.values()))
    report = {
        "reference_tasks_per_s": primary["reference_tasks_per_s"],
        "fast_tasks_per_s": primary["fast_tasks_per_s"],
        "speedup": min(v["speedup"] for v in measured.values()),
        "decision_agreement": min(v["decision_agreement"] for v in measured.values()),
        "decode_tasks_per_s": primary["decode_tasks_per_s"],
        **decoding_summary(primary, measured),
        "frames": sum(v["frames"] for v in measured.values()),
        "thresholds": list(THRESHOLDS),
        "summary_rule": (
            "tasks_per_s and decode_tasks_per_s: the rendered 5-camera 1920x1080 session (pose2sim when it "
            "is missing); speedup and decision_agreement: the worst over datasets (and thresholds, and the "
            "sequential, stepwise and per-pair comparisons); differencing only, decoding timed apart"
        ),
        "fast_method": "8-bit table-driven metric on every 4th row and column, scores within 10% of d "
        "recomputed at full resolution; exact_* = the same metric on every pixel",
        "datasets": per,
    }
    video = SHARED_DATA / "pose2sim_single" / "videos" / "cam01.mp4"
    report["video_y_plane"] = video_luma(video) if video.is_file() else f"absent: {video}"
    write_report("dd", report)
    for k in (
        "with_decoding_before_tasks_per_s",
        "with_decoding_tasks_per_s",
        "with_decoding_ratio",
        "reference_tasks_per_s",
        "fast_tasks_per_s",
        "speedup",
        "decision_agreement",
        "decode_tasks_per_s",
    ):
        if k in report:
            print(f"{k}: {report[k]:.4g}")


if __name__ == "__main__":
    main()
