"""A task's cloud in the parts the viewer draws (`tasks.recording`): downsampled to a point budget
(open3d's voxel grid), and, where the task record splits it, the people apart from the static background.

A split-mode record (`tasks.recon.reconstruct`) writes its cloud as the task's foreground, then the cached
background (``details.background.points`` of them). The foreground's people are told apart by the masks
that separate them (the moving person's hull and the still people's, carved apart: ``details.hull`` and
``details.still_hull``) and, within each, by 3D connected components (scipy). Plain functions on arrays
and record dicts; no rerun here.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

BACKGROUND_DIM = 0.45  # the background's colours times this: the people in true colours stand out
PERSON_MIN_SHARE = 0.08  # a 3D component of at least this share of the foreground is a person
PERSON_MIN_POINTS = 30


def _occupied(points: np.ndarray, voxel: float) -> int:
    """How many voxels of side ``voxel`` ``points`` occupy, on open3d's grid (origin at the minimum
    bound less half a voxel), so that ``voxel_down_sample(voxel)`` keeps exactly that many points."""
    idx = np.floor((points - (points.min(axis=0) - voxel / 2)) / voxel).astype(np.int64)
    idx -= idx.min(axis=0)
    dims = idx.max(axis=0) + 1
    if float(np.prod(dims.astype(np.float64))) < 2**62:
        return int(np.unique((idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]).size)
    return int(np.unique(idx, axis=0).shape[0])


def voxel_budget(points: np.ndarray, colors: np.ndarray | None, max_points: int) -> tuple[np.ndarray, Any]:
    """``points`` (N,3) and ``colors`` (N,3, uint8 or None) voxel-downsampled with open3d to at most
    ``max_points`` (and, where the voxel search allows, at least 85 % of them); returned as they are when
    already within the budget."""
    import open3d as o3d

    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{points.shape=} but expected (N,3)")
    if len(points) <= max_points:
        return points, colors
    pts64 = points.astype(np.float64)
    extent = float(np.max(pts64.max(axis=0) - pts64.min(axis=0))) or 1.0
    # secant search in log-log (points ~ voxel^-k; k = 2 for surfaces): a few counting passes, no more
    target = 0.95 * max_points
    v, n = extent / max_points**0.5, 0
    tried: list[tuple[float, int]] = []
    for _ in range(12):
        n = _occupied(pts64, v)
        tried.append((v, n))
        if 0.85 * max_points <= n <= max_points:
            break
        if len(tried) >= 2 and tried[-1][1] != tried[-2][1]:
            (v1, n1), (v2, n2) = tried[-2], tried[-1]
            k = -np.log(n2 / n1) / np.log(v2 / v1)
            k = float(np.clip(k, 0.5, 3.0)) if np.isfinite(k) else 2.0
        else:
            k = 2.0
        v *= float(np.clip((n / target) ** (1 / k), 0.25, 4.0))
    within = [t for t in tried if t[1] <= max_points]
    while not within:  # the search ran out above the budget: coarsen until it fits
        v *= 2
        n = _occupied(pts64, v)
        within = [(v, n)] if n <= max_points else []
    v = min(within, key=lambda t: (-t[1], t[0]))[0]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts64))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
    down = pcd.voxel_down_sample(v)
    while len(down.points) > max_points:  # a point on a voxel boundary rounded the other way
        v *= 1.01
        down = pcd.voxel_down_sample(v)
    pts = np.asarray(down.points, dtype=np.float32)
    cols = (np.asarray(down.colors) * 255).round().astype(np.uint8) if colors is not None else None
    return pts, cols


@dataclass
class CloudParts:
    """A task's cloud in the parts the viewer draws: ``people`` (per person its points and colours) and
    the ``background``; ``scene`` alone where the record does not split the cloud."""

    background: tuple[np.ndarray, np.ndarray | None] | None = None
    people: list[tuple[np.ndarray, np.ndarray | None]] = field(default_factory=list)
    scene: tuple[np.ndarray, np.ndarray | None] | None = None


def foreground_count(task: dict[str, Any], points: int) -> int | None:
    """How many of the cloud's first points are the task's foreground: a split-mode record writes its
    foreground, then the cached background (``details.background.points``; `tasks.recon.reconstruct`
    `_dense_stage`). None where the record does not say (full mode, the CUDA path, an older record)."""
    details = task.get("details") or {}
    bg = details.get("background")
    if details.get("foreground") != "split" or not isinstance(bg, dict) or "points" not in bg:
        return None
    n = points - int(bg["points"])
    return n if 0 <= n <= points else None


def mask_groups(task: dict[str, Any], n_fg: int) -> list[slice]:
    """The foreground's runs of points that separate masks made: the moving person's hull
    (``details.hull.surface`` points), then the still people's (``details.still_hull.surface``), carved
    apart (`tasks.recon.reconstruct._foreground_stage`); one run where the record says no more (stereo,
    or fused stereo points after the hulls)."""
    details = task.get("details") or {}
    hull = (details.get("hull") or {}).get("surface")
    still = (details.get("still_hull") or {}).get("surface")
    if details.get("method") == "hull" and hull is not None and int(hull) + int(still or 0) == n_fg:
        cuts = [0, int(hull), n_fg]
        return [slice(a, b) for a, b in itertools.pairwise(cuts) if b > a]
    return [slice(0, n_fg)] if n_fg else []


def components(points: np.ndarray) -> np.ndarray:
    """Per point the index of its 3D connected component, largest first: points closer than three
    times the cloud's median nearest-neighbour spacing are joined (single linkage, scipy)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = len(points)
    if n < 2:
        return np.zeros(n, np.int64)
    tree = cKDTree(points)
    spacing = float(np.median(tree.query(points, k=2)[0][:, 1]))
    pairs = tree.query_pairs(3.0 * max(spacing, 1e-9), output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    order = np.argsort(-np.bincount(labels), kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[labels]


def people_labels(points: np.ndarray, groups: list[slice]) -> np.ndarray:
    """Per foreground point its person (0, 1, ...): each mask group's 3D components of at least
    PERSON_MIN_SHARE of the foreground (and PERSON_MIN_POINTS) are people; a smaller piece (an arm the
    carving cut off, a speck) goes to the nearest person."""
    from scipy.spatial import cKDTree

    labels = np.full(len(points), -1, np.int64)
    floor = max(PERSON_MIN_POINTS, PERSON_MIN_SHARE * len(points))
    k = 0
    for g in groups:
        comp = components(points[g])
        sizes = np.bincount(comp)
        big = [c for c in range(len(sizes)) if sizes[c] >= floor] or [0]
        sub = labels[g]
        for c in big:
            sub[comp == c] = k
            k += 1
        labels[g] = sub
    if (labels < 0).any():
        kept = labels >= 0
        _, near = cKDTree(points[kept]).query(points[~kept], k=1)
        labels[~kept] = labels[kept][near]
    return labels


def split_cloud(
    pts: np.ndarray, cols: np.ndarray | None, task: dict[str, Any], max_points: int
) -> CloudParts:
    """``pts``/``cols`` of a task's cloud in the parts the viewer draws, within ``max_points`` in all:
    the people keep up to half the budget (voxel-downsampled per person in proportion to its size),
    the background the rest."""
    n_fg = foreground_count(task, len(pts))
    if n_fg is None:
        return CloudParts(scene=voxel_budget(pts, cols, max_points))
    fg, bg = pts[:n_fg], pts[n_fg:]
    fg_cols = None if cols is None else cols[:n_fg]
    parts = CloudParts()
    shown = 0
    if n_fg:
        labels = people_labels(fg, mask_groups(task, n_fg))
        budget = max(1, max_points - min(len(bg), max_points // 2))
        for k in range(int(labels.max()) + 1):
            sel = labels == k
            share = max(1, int(budget * sel.sum() / n_fg))
            person = voxel_budget(fg[sel], None if fg_cols is None else fg_cols[sel], share)
            parts.people.append(person)
            shown += len(person[0])
    if len(bg):
        bg_pts, bg_cols = voxel_budget(bg, None if cols is None else cols[n_fg:], max(1, max_points - shown))
        dim = None if bg_cols is None else (bg_cols.astype(np.float32) * BACKGROUND_DIM).astype(np.uint8)
        parts.background = (bg_pts, dim)
    return parts


def read_cloud(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(path)
    pts = np.asarray(pcd.points, dtype=np.float32)
    cols = (np.asarray(pcd.colors) * 255).round().astype(np.uint8) if pcd.has_colors() else None
    return pts, cols
