"""Profile the machine this runs on (paper Section 4.3): the single-task time against the resizing ratio,
O(r) = h1 r^2 + h2 r + h3, and the total time of x concurrent tasks, P(x) = g1 x^2 + g2 x + g3, written as
a `[[servers]]` table in the format of `shared/paper/testbed_profile.toml` (read by the cluster inventory
and the controller; C_k(x, r) = O_k(r) / o_norm * P_k(x), Eq. 2).
"""

from __future__ import annotations

import functools
import logging
import os
import platform
import socket
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from edgerecon.models.curves import ServerModel
from edgerecon.tasks.capture import live as _live  # noqa: F401 (registers the opener of live views: a live run's session_path)
from edgerecon.tasks.errors import EdgereconError
from edgerecon.tasks.measure.machine import cpu_model

if TYPE_CHECKING:
    from edgerecon.tasks.capture.session import CaptureSession

logger = logging.getLogger(__name__)


def profile_toml(
    prof: ServerModel, session_name: str = "", machine: str | None = None, by: str = "`edgerecon profile`"
) -> str:
    """The `[[servers]]` table of `prof` plus a `[measurements]` table of what was timed (its ratios,
    times_s, xs, totals_s, ref_ratio). `machine` describes where it was timed (default this one), `by`
    what timed it. `cluster.inventory.load_profile` reads it back."""
    where = machine or f"{platform.node()} ({cpu_model()}, {os.cpu_count()} cores)"
    ref = float(prof.ref_ratio if prof.ref_ratio is not None else 1.0)

    def arr(v: Sequence[float]) -> str:
        return "[" + ", ".join(repr(float(x)) for x in v) + "]"

    return "\n".join(
        [
            f"# Machine profile measured by {by} on {where}, session {session_name!r}.",
            "# O(r) = h1 r^2 + h2 r + h3 (s, one task alone); P(x) = g1 x^2 + g2 x + g3 (s, x concurrent",
            f"# tasks at r = {ref:g}, scaled to r = 1 by O(1) / O(r)); o_norm = O(1).",
            "[[servers]]",
            f'name = "{prof.name}"',
            f"h = {arr(prof.h)}",
            f"o_norm = {prof.norm!r}",
            f"g = {arr(prof.g)}",
            f"x_opt = {prof.x_opt}",
            f"x_max = {prof.x_max}",
            "",
            f'[measurements."{prof.name}"]',
            f"ratios = {arr(prof.ratios)}",
            f"times_s = {arr(prof.times_s)}",
            f"xs = [{', '.join(str(int(x)) for x in prof.xs)}]",
            f"totals_s = {arr(prof.totals_s)}",
            f"ref_ratio = {ref!r}",
            "",
        ]
    )


def fit_quadratic(
    x: Sequence[float], y: Sequence[float], *, monotone: bool = False, relative: bool = False
) -> tuple[float, float, float]:
    """Least-squares (a, b, c) of y = a x^2 + b x + c with scipy's lsq_linear; `relative` minimises the
    relative residuals (sigma = |y|: a small task's time counts as much as a large one's, as in the
    controller's relative epoch-time error). `monotone` bounds a, b, c >= 0,
    so that the curve never decreases for x >= 0 (more pixels or more tasks never take less time) and never
    goes below zero: noise in a few timed points can then neither bend it down nor extrapolate a task below
    the timed ratios to no time at all (a fitted c < 0 made O(0.2) ~ 0 and P3 indifferent to how many tasks
    it selects)."""
    from scipy.optimize import lsq_linear

    x_arr, y_arr = np.asarray(x, float), np.asarray(y, float)
    if x_arr.shape != y_arr.shape or x_arr.size < 3:
        raise ValueError(f"{x_arr.shape=} {y_arr.shape=}: need the same shape and at least 3 points")
    # Linear in (a, b, c): bounded linear least squares (scipy's BVLS) solves it exactly, at a bound too.
    design = np.stack([x_arr**2, x_arr, np.ones_like(x_arr)], axis=1)
    scale = np.maximum(np.abs(y_arr), 1e-9) if relative else np.ones_like(y_arr)
    bounds = (0.0, np.inf) if monotone else (-np.inf, np.inf)
    res = lsq_linear(design / scale[:, None], y_arr / scale, bounds=bounds, method="bvls")
    return float(res.x[0]), float(res.x[1]), float(res.x[2])


def choose_x(xs: Sequence[int], totals: Sequence[float]) -> tuple[int, int]:
    """(x_opt, x_max) from measured totals: x_opt has the least time per task, P(x) / x; x_max is the
    largest measured x whose time per task is still no worse than one task alone (P(x) / x <= P(1))."""
    per = [t / x for x, t in zip(xs, totals, strict=True)]
    x_opt = int(xs[int(np.argmin(per))])
    base = per[list(xs).index(1)] if 1 in xs else per[0] * xs[0]
    ok = [int(x) for x, p in zip(xs, per, strict=True) if p <= base * 1.0001]
    return x_opt, max([*ok, x_opt])


Triple = tuple[float, float, float]


def fit_profile(
    ratios: Sequence[float],
    times_s: Sequence[float],
    xs: Sequence[int],
    totals_s: Sequence[float],
    ref_ratio: float,
    *,
    monotone: bool = False,
) -> tuple[Triple, float, Triple, tuple[int, int]]:
    """(h, o_norm, g, (x_opt, x_max)) from what was timed: `times_s[i]` one task alone at `ratios[i]`,
    `totals_s[j]` the wall time of `xs[j]` tasks at once at `ref_ratio`. O(r) is fitted to the first;
    P(x), defined at r = 1, to the totals scaled by O(1) / O(ref_ratio) of the fitted O; o_norm = O(1);
    both in relative error (`fit_quadratic(..., relative=True)`), O(r) with its constant term h3 (the fixed
    per-task cost of Sec. 4.3's quadratic, measured when the ratios reach down to the controller's r_min);
    (x_opt, x_max) by `choose_x`. Raises EdgereconError when the fitted O is not positive at 1 or at
    ref_ratio (times too noisy, or ratios that do not reach 1). `monotone`: see `fit_quadratic`."""
    h = fit_quadratic(ratios, times_s, monotone=monotone, relative=True)
    o_norm = h[0] + h[1] + h[2]
    ref = float(ref_ratio)
    o_ref = h[0] * ref**2 + h[1] * ref + h[2]
    if o_norm <= 0 or o_ref <= 0:
        raise EdgereconError(
            f"fitted O(r) is not positive: O(1) = {o_norm:.3g}, O({ref:g}) = {o_ref:.3g}, {h=}; "
            f"time ratios {list(ratios)} reaching up to 1 so that O(1) is measured, not extrapolated"
        )
    g = fit_quadratic(xs, [t * o_norm / o_ref for t in totals_s], monotone=monotone, relative=True)
    return h, o_norm, g, choose_x(xs, totals_s)


_SESSIONS: dict[str, Any] = {}  # per process: a worker opens its session once, outside the timing


def _session(session_path: str) -> Any:
    from edgerecon.tasks.capture.session import CaptureSession

    if session_path not in _SESSIONS:
        _SESSIONS[session_path] = CaptureSession.open(session_path)
    return _SESSIONS[session_path]


def _one_task(session_path: str, timestamp: int, r: float, out_dir: str, config: Any = None) -> float:
    """Reconstruct one task in this process; returns its wall time (s). Raises on failure."""
    from edgerecon.tasks.recon.reconstruct import reconstruct_task

    session = _session(session_path)
    t0 = time.perf_counter()
    reconstruct_task(session, timestamp, r, Path(out_dir), config=config, overwrite=True)
    return time.perf_counter() - t0


_BARRIER: Any = None  # per pool process: the pool's start barrier (`_warm_process`)


def _warm_process(session_path: str, barrier: Any) -> None:
    """Initializer of a pool process: import the reconstruction's libraries and open the session once."""
    global _BARRIER
    import edgerecon.tasks.recon.reconstruct  # noqa: F401  (imports pycolmap, open3d, cv2 once per process)

    _session(session_path)
    _BARRIER = barrier


def _all_started() -> None:
    """Return once every process of the pool runs this: then all of them exist and have warmed up."""
    _BARRIER.wait(timeout=600)


def _time_together(
    session_path: str, run: Callable[[int, float], float], stamps: Sequence[int], r: float
) -> float:
    """Wall time (s) of one task per timestamp of `stamps`, at once, in a fresh pool of that many
    processes, each warm (`_warm_process`) before the clock starts. The pool only spawns a process per
    task while none is idle, so a barrier that every warm-up task waits on is what makes the processes
    distinct and the timing steady state; no sleep."""
    x = len(stamps)
    ctx = get_context("spawn")  # a clean interpreter per worker: no forked pycolmap/open3d state
    with ProcessPoolExecutor(
        max_workers=x, mp_context=ctx, initializer=_warm_process, initargs=(session_path, ctx.Barrier(x))
    ) as pool:
        for w in [pool.submit(_all_started) for _ in range(x)]:
            w.result()
        t0 = time.perf_counter()
        for f in [pool.submit(run, ts, r) for ts in stamps]:
            f.result()
        total = time.perf_counter() - t0
    logger.info("profile: %d concurrent tasks at r=%g took %.2f s", x, r, total)
    return total


def _time_alone(run: Callable[[int, float], float], timestamp: int, r: float) -> float:
    run(timestamp, r)  # warm-up, untimed: what a reconstruction caches per session and r is not counted
    t = run(timestamp, r)
    logger.info("profile: one task at r=%g took %.2f s", r, t)
    return t


def profile_machine(
    session: CaptureSession,
    out: str | Path,
    ratios: Sequence[float] = (0.25, 0.5, 0.75, 1.0),
    xs: Sequence[int] = (1, 2, 3),
    *,
    ref_ratio: float | None = None,
    timestamp: int | None = None,
    name: str | None = None,
    config: Any = None,
) -> ServerModel:
    """Measure this machine on `session` and write the TOML profile to `out`; returns the profile.

    Times one task alone at each of `ratios` (>= 3 values) and x tasks at once for each x in `xs`
    (>= 3 values, a process pool of x workers) at `ref_ratio` (default the largest of `ratios`), then fits
    O(r) and P(x). The x concurrent tasks are x distinct timestamps from `timestamp` (default the
    first), so the session needs max(xs) of them. `name` is the server name in the profile (default the
    host name); `config` a `ReconConfig` for every run. A task that fails raises ReconstructionFailed:
    a profile needs real runs."""
    rs, counts = sorted(float(r) for r in ratios), sorted(int(x) for x in xs)
    if len(rs) < 3 or len(counts) < 3 or counts[0] < 1:
        raise ValueError(f"{ratios=} {xs=}: need at least 3 ratios and 3 counts x >= 1 to fit quadratics")
    ref = float(ref_ratio) if ref_ratio is not None else rs[-1]
    ts = session.timestamps[0] if timestamp is None else timestamp
    stamps = [t for t in session.timestamps if t >= ts][: counts[-1]]  # one work folder per task
    if len(stamps) < counts[-1]:
        raise ValueError(f"{xs=} needs {counts[-1]} timestamps from {ts}; the session has {len(stamps)}")
    src = str(session.manifest_path or session.root)
    with tempfile.TemporaryDirectory(prefix="edgerecon-profile-") as tmp:
        run = functools.partial(_one_task, src, out_dir=f"{tmp}/work", config=config)
        times = [_time_alone(run, ts, r) for r in rs]
        for t_i in stamps:
            run(t_i, ref)  # warm-up, untimed: each task's (timestamp, r) outputs exist once
        totals = [_time_together(src, run, stamps[:x], ref) for x in counts]
    h, o_norm, g, (x_opt, x_max) = fit_profile(rs, times, counts, totals, ref)
    prof = ServerModel(
        name=name or socket.gethostname(),
        h=h,
        g=g,
        x_opt=x_opt,
        x_max=x_max,
        o_norm=o_norm,
        source=str(out),
        ratios=tuple(rs),
        times_s=tuple(times),
        xs=tuple(counts),
        totals_s=tuple(totals),
        ref_ratio=ref,
    )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(profile_toml(prof, session.name))
    return prof
