"""The live session's field figures (issue 12): end-to-end latency per task and the age of the latest model.

A task's end-to-end latency is `published_s - last_arrival_s`: from the moment the box had the last frame
of its timestamp to the moment its cloud was published. The age of the model a responder sees at wall time
tau is tau minus the arrival time of the newest content published by tau: a cloud published late for an
older timestamp does not make the shown model older. All times are seconds on one clock (wall clock,
`time.time()`); pure functions of plain numbers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LatencySummary:
    """End-to-end latency over the published tasks (seconds). Percentiles interpolate linearly between
    order statistics (numpy's default), so p50 of [1, 2] is 1.5."""

    tasks: int
    p50_s: float
    p95_s: float
    max_s: float
    mean_s: float


def end_to_end_latency(pairs: Sequence[tuple[float, float]]) -> LatencySummary:
    """Summary of `published_s - last_arrival_s` over `pairs` of (last_arrival_s, published_s). A task
    published before its last frame arrived, a non-finite time or no task at all is a ValueError."""
    arr = np.asarray(pairs, dtype=np.float64).reshape(-1, 2)
    if arr.shape[0] == 0:
        raise ValueError("no published task: end-to-end latency is undefined")
    _check_pairs(arr)
    lat = arr[:, 1] - arr[:, 0]
    return LatencySummary(
        tasks=int(lat.size),
        p50_s=float(np.percentile(lat, 50)),
        p95_s=float(np.percentile(lat, 95)),
        max_s=float(lat.max()),
        mean_s=float(lat.mean()),
    )


@dataclass(frozen=True)
class ModelAge:
    """The age of the latest model over [start_s, end_s] (seconds).

    `first_model_s`: from `start_s` to the first publication (no model before it: the age is undefined
    there and not in the other figures). `mean_s`: time-weighted mean of the age from the first
    publication to `end_s` (the integral of age(tau) d tau over that span, divided by its length).
    `max_s`: its largest value (reached just before a publication or at `end_s`). `final_s`: at `end_s`."""

    first_model_s: float
    mean_s: float
    max_s: float
    final_s: float


def model_age(pairs: Sequence[tuple[float, float]], start_s: float, end_s: float) -> ModelAge:
    """Age of the latest model over a session from (last_arrival_s, published_s) per published task.
    `end_s` must not come before the last publication; a session without one is a ValueError."""
    events = _freshness_steps(pairs)
    if not events:
        raise ValueError("no published task: the age of the latest model is undefined")
    first_pub = events[0][0]
    last_pub = max(pub for _, pub in pairs)
    if not start_s <= first_pub <= last_pub <= end_s:
        raise ValueError(
            f"{start_s=}, {end_s=} but publications span {first_pub}..{last_pub}: "
            "expected start_s <= every published_s <= end_s"
        )
    area, peak = 0.0, 0.0
    bounds = [e[0] for e in events[1:]] + [end_s]
    for (tau, newest), nxt in zip(events, bounds, strict=True):
        a0, a1 = tau - newest, nxt - newest  # age grows with slope 1 between publications
        area += 0.5 * (a0 + a1) * (nxt - tau)
        peak = max(peak, a0, a1)
    span = end_s - first_pub
    final = end_s - events[-1][1]
    return ModelAge(
        first_model_s=first_pub - start_s,
        mean_s=area / span if span > 0 else final,
        max_s=peak,
        final_s=final,
    )


def age_at(pairs: Sequence[tuple[float, float]], times: Sequence[float]) -> list[float]:
    """The age of the latest model at each of `times` (NaN before the first publication): what a viewer
    shows when it samples the age."""
    events = _freshness_steps(pairs)
    out = []
    for tau in times:
        newest = math.nan
        for pub, content in events:
            if pub > tau:
                break
            newest = content
        out.append(float(tau) - newest)
    return out


def _freshness_steps(pairs: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """(publication time, arrival time of the newest content published by then), at each publication
    that makes the shown content newer, in publication order."""
    arr = np.asarray(pairs, dtype=np.float64).reshape(-1, 2)
    _check_pairs(arr)
    steps: list[tuple[float, float]] = []
    newest = -math.inf
    for arrival, pub in sorted(arr.tolist(), key=lambda p: (p[1], p[0])):
        if arrival > newest:
            newest = arrival
            if steps and steps[-1][0] == pub:
                steps[-1] = (pub, newest)
            else:
                steps.append((pub, newest))
    return steps


def _check_pairs(arr: np.ndarray) -> None:
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"non-finite times in (last_arrival_s, published_s) pairs: {arr.tolist()}")
    bad = np.nonzero(arr[:, 1] < arr[:, 0])[0]
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"task {i} published at {arr[i, 1]} before its last frame arrived at {arr[i, 0]}: "
            "expected published_s >= last_arrival_s"
        )
