"""Ground-truth clouds of rendered sessions: the union of all cameras' first ray hits.

The static room is cast once; per timestamp only the pixels an actor covers change. A static point
stays in a timestamp's cloud while at least one pixel of one camera still sees its voxel, so the
per-timestamp cost is proportional to the actors' pixels, not the image size. Points are exact hit
points (one representative per voxel, never an average), so they lie on the surfaces.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

_AXIS = 1 << 20  # cells per axis in a voxel key (enough for a 10 m room at 0.01 mm)


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 key per point naming its cube of side `voxel` (metres)."""
    q = np.floor(np.asarray(points, dtype=np.float64) / voxel).astype(np.int64) + _AXIS // 2
    if q.size and (q.min() < 0 or q.max() >= _AXIS):
        raise ValueError(f"points span {np.ptp(points, axis=0)} m: too wide for voxel keys at {voxel=}")
    return (q[:, 0] * _AXIS + q[:, 1]) * _AXIS + q[:, 2]


def first_per_voxel(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the first point in each occupied voxel (in input order) and, per point, the index
    of its voxel in that list. voxel = 0 keeps every point."""
    n = points.shape[0]
    if voxel == 0:
        return np.arange(n), np.arange(n)
    keys = voxel_keys(points, voxel)
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # voxels in order of first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return first[order], rank[inverse.reshape(-1)]


def voxel_first(
    points: np.ndarray, normals: np.ndarray, colours: np.ndarray, voxel: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep the first point of each voxel, with its normal and colour."""
    first, _ = first_per_voxel(points, voxel)
    return points[first], normals[first], colours[first]


class StaticGroundTruth:
    """The static room's hit points of every camera, reduced to voxels, with a per-pixel count of
    how many pixels see each voxel. Feed cameras in order with `add_camera`, then `finish`."""

    def __init__(self, voxel: float) -> None:
        if voxel < 0:
            raise ValueError(f"{voxel=} but expected >= 0")
        self.voxel = float(voxel)
        self._pts: list[np.ndarray] = []
        self._nrm: list[np.ndarray] = []
        self._col: list[np.ndarray] = []
        self._local: list[np.ndarray] = []  # per camera: pixel -> index into that camera's voxels
        self.points = self.normals = self.colours = self.pixel_voxel = self.counts = np.zeros(0)

    def add_camera(self, points: np.ndarray, normals: np.ndarray, colours: np.ndarray) -> None:
        """All pixels' hit points (H*W, 3) of one camera, row-major, with normals and RGB in [0, 1]."""
        first, inverse = first_per_voxel(points, self.voxel)
        self._pts.append(points[first].astype(np.float32))
        self._nrm.append(normals[first].astype(np.float32))
        self._col.append(colours[first].astype(np.float32))
        self._local.append(inverse.astype(np.int64))

    def finish(self) -> None:
        """Merge cameras: one representative per voxel over all cameras (first camera wins)."""
        pts = np.concatenate(self._pts)
        first, inverse = first_per_voxel(pts, self.voxel)
        self.points = pts[first]
        self.normals = np.concatenate(self._nrm)[first]
        self.colours = np.concatenate(self._col)[first]
        offsets = np.cumsum([0] + [p.shape[0] for p in self._pts[:-1]])
        self.pixel_voxel = np.concatenate(
            [inverse[o + loc] for o, loc in zip(offsets, self._local, strict=True)]
        )
        self.counts = np.bincount(self.pixel_voxel, minlength=first.size)
        self._pts, self._nrm, self._col, self._local = [], [], [], []

    def visible(self, occluded_pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points, normals, colours of the voxels still seen when the given pixels (flat indices
        camera * H * W + row * W + col) show something else."""
        lost = np.bincount(self.pixel_voxel[occluded_pixels], minlength=self.counts.size)
        keep = self.counts - lost > 0
        return self.points[keep], self.normals[keep], self.colours[keep]


def write_ply(path: Path, points: np.ndarray, normals: np.ndarray, colours: np.ndarray) -> None:
    """Binary little-endian PLY: float x y z, float nx ny nz, uchar red green blue (colours in [0, 1])."""
    n = points.shape[0]
    if points.shape != (n, 3) or normals.shape != (n, 3) or colours.shape != (n, 3):
        raise ValueError(f"{points.shape=} {normals.shape=} {colours.shape=} but expected three (N, 3)")
    rec = np.empty(
        n,
        dtype=[
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("nx", "<f4"),
            ("ny", "<f4"),
            ("nz", "<f4"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
        ],
    )
    for i, k in enumerate("xyz"):
        rec[k] = points[:, i]
        rec["n" + k] = normals[:, i]
    rgb = np.clip(np.rint(np.asarray(colours) * 255.0), 0, 255).astype(np.uint8)
    rec["red"], rec["green"], rec["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment edgerecon rendered ground truth (world, metres)\n"
        f"element vertex {n}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(rec.tobytes())
