"""Ground-truth clouds of rendered sessions: the union of all cameras' first ray hits.

The static room is cast once; per timestamp only the pixels an actor covers change. A static point
stays in a timestamp's cloud while at least one pixel of one camera still sees its voxel, so the
per-timestamp cost is proportional to the actors' pixels, not the image size. Points are exact hit
points (per voxel the hit nearest the voxel's centre, never an average), so they lie on the surfaces
and sample them about evenly.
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


def one_per_voxel(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Per occupied voxel the index of the point nearest its centre (ties: the earlier point), in
    voxel-key order, and per point the position of its voxel in that list. voxel = 0 keeps all."""
    n = points.shape[0]
    if voxel == 0:
        return np.arange(n), np.arange(n)
    keys = voxel_keys(points, voxel)
    centre = (np.floor(points / voxel) + 0.5) * voxel
    d2 = ((points - centre) ** 2).sum(axis=1)
    order = np.lexsort((np.arange(n), d2, keys))
    sk = keys[order]
    start = np.ones(n, dtype=bool)
    start[1:] = sk[1:] != sk[:-1]
    inverse = np.empty(n, dtype=np.int64)
    inverse[order] = np.cumsum(start) - 1
    return order[start], inverse


def thin(points: np.ndarray, colours: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Keep one point per voxel (see one_per_voxel), with its colour."""
    chosen, _ = one_per_voxel(points, voxel)
    return points[chosen], colours[chosen]


class StaticGroundTruth:
    """The static room's hit points of every camera, reduced to voxels, with a count of how many
    pixels see each voxel. Feed every camera with `add_camera`, in order, then call `finish`."""

    def __init__(self, voxel: float) -> None:
        if voxel < 0:
            raise ValueError(f"{voxel=} but expected >= 0")
        self.voxel = float(voxel)
        self._pts: list[np.ndarray] = []
        self._col: list[np.ndarray] = []
        self._local: list[np.ndarray] = []  # per camera: pixel -> index into that camera's voxels
        self.points: np.ndarray = np.zeros((0, 3))
        self.colours: np.ndarray = np.zeros((0, 3), dtype=np.float32)
        self.pixel_voxel: np.ndarray = np.zeros(0, dtype=np.int64)
        self.counts: np.ndarray = np.zeros(0, dtype=np.int64)

    def add_camera(self, points: np.ndarray, colours: np.ndarray) -> None:
        """All pixels' hit points (H*W, 3) of one camera, row-major, with RGB in [0, 1]."""
        chosen, inverse = one_per_voxel(points, self.voxel)
        self._pts.append(points[chosen])
        self._col.append(colours[chosen].astype(np.float32))
        self._local.append(inverse)

    def finish(self) -> None:
        """Merge cameras: one representative per voxel over all cameras."""
        pts = np.concatenate(self._pts)
        chosen, inverse = one_per_voxel(pts, self.voxel)
        self.points = pts[chosen]
        self.colours = np.concatenate(self._col)[chosen]
        offsets = np.cumsum([0] + [p.shape[0] for p in self._pts[:-1]])
        self.pixel_voxel = np.concatenate(
            [inverse[o + loc] for o, loc in zip(offsets, self._local, strict=True)]
        )
        self.counts = np.bincount(self.pixel_voxel, minlength=chosen.size)
        self._pts, self._col, self._local = [], [], []

    def visible(self, occluded_pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points and colours of the voxels still seen when the given pixels (flat indices
        camera * H * W + row * W + col) show something else."""
        lost = np.bincount(self.pixel_voxel[occluded_pixels], minlength=self.counts.size)
        keep = self.counts - lost > 0
        return self.points[keep], self.colours[keep]


def write_ply(path: Path, points: np.ndarray, colours: np.ndarray) -> None:
    """Binary little-endian PLY: float x y z (world, metres), uchar red green blue (from [0, 1])."""
    n = points.shape[0]
    if points.shape != (n, 3) or colours.shape != (n, 3):
        raise ValueError(f"{points.shape=} {colours.shape=} but expected two (N, 3)")
    rec = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    for i, k in enumerate("xyz"):
        rec[k] = points[:, i]
    rgb = np.clip(np.rint(np.asarray(colours) * 255.0), 0, 255).astype(np.uint8)
    rec["r"], rec["g"], rec["b"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment edgerecon rendered ground truth (world, metres)\n"
        f"element vertex {n}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(rec.tobytes())
