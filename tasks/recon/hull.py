"""Visual hull of the foreground from per-camera silhouettes, refined by photo-consistency: the field's
standard answer on surround rigs, where neighbours are too far apart for stereo (issue 9).

1. Carving (Laurentini's visual hull, octree-style as in Szeliski's "Rapid octree construction from image
   sequences"): the capture volume is cut into coarse cubes; each level keeps a cube unless a camera that
   sees the cube's whole footprint sees no foreground in it, and unless fewer than `min_views` cameras see
   any of it; kept cubes split in eight. The footprint test is a look-up in the distance transform of the
   inverted mask (distance to the nearest foreground pixel) against the cube's projected radius:
   conservative at the coarse levels, cheap at every level. A cube whose footprint lies wholly inside the
   silhouette of every camera that sees it (distance transform of the mask) keeps all its voxels untested.
   At the finest level a voxel is kept when its centre is seen by >= `min_views` cameras and lies inside
   (within half a voxel of) the silhouette of every camera that sees it (`max_misses` > 0 tolerates that
   many silhouettes that miss it, a robust hull; off by default).
   Boundary: the occupied voxels on a face of the volume (`boundary`), per face how many, which cameras see
   them and how far the silhouettes go on past the face (`probe_beyond`): a person the volume cuts off.
2. Surface: occupied voxels with an empty 6-neighbour.
3. Visibility and colour: per camera a z-buffer of the surface voxels (cells one voxel's projection wide);
   a voxel is visible where its depth is within two voxels of its cell's nearest. Its colour is the mean
   of the visible cameras' pixels; consistency is judged after a per-camera colour gain (exposure, white
   balance) fitted on the voxels seen twice or more.
4. Photo-consistency (Kutulakos & Seitz's space carving, bounded): a surface voxel seen by two cameras or
   more whose colours disagree (RMS deviation from their mean above `photo_threshold` grey levels) does
   not lie on the true surface; such voxels are carved, at most `max_carve_share` of the surface per
   pass and `carve_iterations` passes, the surface and visibility recomputed after each.

The final voxel follows r: `voxel_pixels` pixels at the capture volume's depth (as `stereo.auto_voxel`),
so a lower r gives a coarser version of the same hull. Memory stays bounded: projections run in chunks of
`chunk` voxels, the occupied set is a sorted array of integer keys (no dense grid).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from edgerecon.tasks.capture.camera import Camera

logger = logging.getLogger(__name__)

_NEAR = 0.1  # metres: nearer a camera than this is not seen by it
_OFFSETS6 = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.int64)
_CHILDREN = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.int64)
FACES = ("-x", "+x", "-y", "+y", "-z", "+z")  # the volume's faces, named by their outward normal
PROBE_STEP = 0.05  # metres: how far apart `probe_beyond` tests the silhouettes past a face (or one voxel)
PROBE_MAX = 1.0  # metres: how far past a face `probe_beyond` looks
_PROBE_POINTS = 4096  # face voxels probed at most (evenly picked); all are counted


@dataclass(frozen=True)
class HullOptions:
    """Visual hull and photo-consistency settings. Colours in grey levels, sizes in pixels."""

    min_views: int = 3  # cameras that must see a voxel (capped at the rig's size)
    max_misses: int = 0  # cameras that see a voxel outside their silhouette and still keep it (robust hull)
    # Silhouettes are closed with a disc of this share of the image diagonal and their holes filled: a
    # background that still holds part of a person who barely moved leaves holes (0: as given). The
    # reconstruction carves with the difference masks so completed, not GrabCut's (`ReconConfig.silhouette`,
    # the held-out view's judge): GrabCut's colour models grow a silhouette into background of the person's
    # colours beside it, and a hull keeps whatever three views grow alike. On pose2sim_single (5 timestamps x
    # 4 left-out cameras) the N-1 hull's IoU in the left-out view rose from 0.58 to 0.61 against GrabCut's
    # judge masks, and rose as much against every other judge tried (closed at 2, 3 or 5 %).
    fill_share: float = 0.03
    voxel_pixels: float = 3.0  # final voxel: this many pixels at the capture volume's depth
    coarse_cells: int = 16  # cubes along the volume's longest side at the first level (about)
    photo_threshold: float = 30.0  # RMS colour deviation (grey levels) above which a surface voxel is carved
    carve_iterations: int = 4
    max_carve_share: float = 0.25  # at most this share of the surface is carved in one pass
    camera_gains: bool = True  # compare colours after a per-camera colour gain (exposure, white balance)
    chunk: int = 1 << 18  # voxels projected at once

    def __post_init__(self) -> None:
        if self.min_views < 1 or self.voxel_pixels <= 0 or self.coarse_cells < 1:
            raise ValueError(
                f"{self.min_views=}, {self.voxel_pixels=}, {self.coarse_cells=} must be positive"
            )
        if not 0.0 <= self.max_carve_share <= 1.0:
            raise ValueError(f"{self.max_carve_share=} but expected a share in [0, 1]")


@dataclass
class HullResult:
    """Surface voxel centres (N, 3) and their BGR colours, the final voxel (metres), and stats: `levels`
    (voxels kept per level), `occupied`, `surface`, `carved` (per photo-consistency pass), `boundary` (per
    face of the volume that occupied voxels touch, what `boundary()` finds), seconds per stage (`carve_s`,
    `boundary_s`, `surface_s`, `photo_s`)."""

    xyz: np.ndarray
    bgr: np.ndarray
    voxel: float
    stats: dict[str, Any] = field(default_factory=dict)
    _grid: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # origin, dims, sorted occupied keys

    def contains(self, xyz: np.ndarray, margin: int = 1) -> np.ndarray:
        """Which world points lie in an occupied voxel or within `margin` voxels of one."""
        if self._grid is None or len(xyz) == 0:
            return np.zeros(len(xyz), bool)
        origin, dims, keys = self._grid
        idx = np.floor((np.asarray(xyz, np.float64) - origin) / self.voxel).astype(np.int64)
        out = np.zeros(len(xyz), bool)
        r = range(-margin, margin + 1)
        for off in ((i, j, k) for i in r for j in r for k in r):
            out |= _member(_keys(idx + np.array(off), dims), keys)
        return out


def hull_voxel(cameras: dict[str, Camera], volume: tuple[np.ndarray, np.ndarray], pixels: float) -> float:
    """`pixels` pixels at the mean depth of the volume's centre over the (scaled) cameras, metres."""
    centre = 0.5 * (np.asarray(volume[0], np.float64) + np.asarray(volume[1], np.float64))
    z = [max(float(c.project(centre[None])[1][0]), _NEAR) for c in cameras.values()]
    f = float(np.mean([c.K[0, 0] for c in cameras.values()]))
    return pixels * float(np.mean(z)) / f


def _keys(idx: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """One int64 key per integer voxel index (N, 3); -1 for an index outside the grid."""
    ok = np.all((idx >= 0) & (idx < dims), axis=1)
    k = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
    return np.where(ok, k, -1)


def _member(q: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Which keys of q are in the sorted array `keys` (-1 never is)."""
    if len(keys) == 0:
        return np.zeros(len(q), bool)
    pos = np.clip(np.searchsorted(keys, q), 0, len(keys) - 1)
    return (keys[pos] == q) & (q >= 0)


def _project(cam: Camera, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and depths (N,) of world points: one float32 product with K [R | t] (the
    pinhole part of `Camera.project`, a third of its time on a million voxels)."""
    P = cam.P.astype(np.float32)
    uvw = np.asarray(X, np.float32) @ P[:, :3].T + P[:, 3]
    z = uvw[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / z[:, None]
    return uv, z


@dataclass
class _View:
    cam: Camera
    mask: np.ndarray
    to_fg: np.ndarray  # per pixel, distance (px) to the nearest foreground pixel (0 on foreground)
    image: np.ndarray
    to_bg: np.ndarray  # per pixel, distance (px) to the nearest background pixel (0 on background)


def fill_silhouette(mask: np.ndarray, share: float) -> np.ndarray:
    """The mask closed with a disc `share` of the image diagonal wide, each outer contour filled (holes
    gone). A person who barely moves over the session stays partly in the median background, and its
    difference mask is an outline with holes; the hull needs the solid silhouette. `share` <= 0: as given."""
    m = np.asarray(mask, bool)
    if share <= 0 or not m.any():
        return m
    k = max(3, round(share * float(np.hypot(*m.shape))) | 1)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    closed = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_CLOSE, disc)
    contours, _ = cv2.findContours(closed, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = np.zeros_like(closed)
    cv2.drawContours(out, contours, -1, 1, thickness=cv2.FILLED)
    return out > 0


def _views(
    cameras: dict[str, Camera],
    masks: dict[str, np.ndarray],
    images: dict[str, np.ndarray],
    fill_share: float = 0.0,
) -> list[_View]:
    views = []
    for cid, cam in cameras.items():
        m = np.asarray(masks[cid], bool)
        if m.shape != (cam.height, cam.width):
            raise ValueError(f"mask of {cid} is {m.shape} but its camera is {cam.height}x{cam.width}")
        m = fill_silhouette(m, fill_share)
        inv = (~m).astype(np.uint8)  # zero on foreground: the transform measures the way to it
        no_fg = np.full(m.shape, np.inf, np.float32)
        to_fg = cv2.distanceTransform(inv, cv2.DIST_L2, 3) if m.any() else no_fg
        to_bg = cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, 3)
        img = images[cid]
        img = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=2)
        views.append(_View(cam, m, to_fg, img, to_bg))
    return views


def _test(
    views: list[_View], centres: np.ndarray, radius: float, min_views: int, final: bool, max_misses: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Which cubes (centres, circumscribed `radius` in metres; at the final level the inscribed radius)
    survive the silhouettes (module docstring, step 1), and which lie wholly inside: every camera sees
    either none of the cube or all of it, inside its silhouette, and >= min_views see it (such a cube's
    voxels all survive; they need no test)."""
    n = len(centres)
    misses = np.zeros(n, np.int32)
    seen = np.zeros(n, np.int32)
    whole_seen = np.zeros(n, np.int32)
    inside = np.ones(n, bool)
    for v in views:
        c = v.cam
        uv, z = _project(c, centres)
        front = z > _NEAR
        zf = np.where(front, z, 1.0)
        rho = c.K[0, 0] * radius / zf
        u, q = uv[:, 0], uv[:, 1]
        with np.errstate(invalid="ignore"):
            ui, qi = np.rint(u), np.rint(q)
            centre_in = front & (ui >= 0) & (ui < c.width) & (qi >= 0) & (qi < c.height)
            if final:
                sees = centre_in
            else:  # the footprint disc touches the image
                sees = (
                    front
                    & (u > -rho - 0.5)
                    & (u < c.width - 0.5 + rho)
                    & (q > -rho - 0.5)
                    & (q < c.height - 0.5 + rho)
                )
            whole = (
                front
                & (u - rho >= -0.5)
                & (u + rho <= c.width - 0.5)
                & (q - rho >= -0.5)
                & (q + rho <= c.height - 0.5)
            )
        d = np.full(n, np.inf, np.float32)
        sel = np.flatnonzero(centre_in)
        d[sel] = v.to_fg[qi[sel].astype(np.int64), ui[sel].astype(np.int64)]
        touches = d <= rho + 0.5
        # A camera that sees the cube (final: its centre; coarse: its whole footprint) and no foreground in it
        misses += (centre_in if final else whole) & ~touches
        seen += sees
        if not final:
            db = np.zeros(n, np.float32)
            db[sel] = v.to_bg[qi[sel].astype(np.int64), ui[sel].astype(np.int64)]
            with np.errstate(invalid="ignore"):
                away = (z + radius > _NEAR) & ~sees & (z - radius > _NEAR) | (z + radius <= _NEAR)
            inside &= away | (whole & (z - radius > _NEAR) & (db >= rho + 1.0))
            whole_seen += whole & (db >= rho + 1.0)
    keep = (misses <= max_misses) & (seen - misses >= min_views)
    return keep, keep & inside & (whole_seen >= min_views) & (misses == 0)


def carve(
    views: list[_View], volume: tuple[np.ndarray, np.ndarray], voxel: float, opts: HullOptions, min_views: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """Octree carving over the volume. Returns the occupied finest-level indices (N, 3), the grid origin,
    its dims (finest voxels per axis) and the voxels kept per level."""
    lo, hi = np.asarray(volume[0], np.float64), np.asarray(volume[1], np.float64)
    ext = hi - lo
    if np.any(ext <= 0):
        raise ValueError(f"capture volume {lo.tolist()}..{hi.tolist()} is empty")
    levels = max(0, math.ceil(math.log2(max(float(ext.max()) / (voxel * opts.coarse_cells), 1.0))))
    size0 = voxel * 2**levels
    n0 = np.maximum(np.ceil(ext / size0).astype(np.int64), 1)
    dims = n0 * 2**levels
    idx = np.stack(np.meshgrid(*[np.arange(k) for k in n0], indexing="ij"), -1).reshape(-1, 3)
    whole = np.zeros(len(idx), bool)  # inside every silhouette: kept, and its children too, untested
    per_level = []
    for level in range(levels + 1):
        size = voxel * 2 ** (levels - level)
        final = level == levels
        radius = 0.5 * size if final else 0.5 * math.sqrt(3.0) * size
        keep = whole.copy()
        todo = np.flatnonzero(~whole)
        for s in range(0, len(todo), opts.chunk):
            part = todo[s : s + opts.chunk]
            ok, ins = _test(views, lo + (idx[part] + 0.5) * size, radius, min_views, final, opts.max_misses)
            keep[part] = ok
            whole[part] = ins
        if final:
            keep &= np.all(lo + (idx + 0.5) * size <= hi, axis=1)
        idx, whole = idx[keep], whole[keep]
        per_level.append(len(idx))
        if not final:
            idx = (idx[:, None, :] * 2 + _CHILDREN[None]).reshape(-1, 3)
            whole = np.repeat(whole, len(_CHILDREN))
    return idx, lo, dims, per_level


def _last_index(volume: tuple[np.ndarray, np.ndarray], voxel: float) -> np.ndarray:
    """Per axis, the index of the last voxel whose centre lies inside the volume (what `carve` keeps)."""
    ext = np.asarray(volume[1], np.float64) - np.asarray(volume[0], np.float64)
    return np.maximum(np.floor(ext / voxel - 0.5 + 1e-9).astype(np.int64), 0)


def boundary(
    views: list[_View],
    idx: np.ndarray,
    volume: tuple[np.ndarray, np.ndarray],
    voxel: float,
    min_views: int,
    max_misses: int = 0,
) -> dict[str, dict[str, Any]]:
    """The faces of the volume (FACES) that the occupied voxels (finest indices, N x 3) touch: per face the
    voxels on it (`voxels`, `area_m2`), the cameras that see them, most first (`cameras`: each camera that
    sees one has it inside its silhouette, so these are the views whose foreground the face cuts), and
    what `probe_beyond` finds past it (`beyond_m`, `seen_beyond`). Faces no voxel touches are left out."""
    lo = np.asarray(volume[0], np.float64)
    last = _last_index(volume, voxel)
    out: dict[str, dict[str, Any]] = {}
    for axis in range(3):
        for sign, on in ((-1, idx[:, axis] <= 0), (1, idx[:, axis] >= last[axis])):
            n = int(on.sum())
            if n == 0:
                continue
            face = f"{'-+'[sign > 0]}{'xyz'[axis]}"
            sel = np.flatnonzero(on)[:: max(1, n // _PROBE_POINTS)]
            pts = lo + (idx[sel] + 0.5) * voxel
            seen = {}
            for v in views:
                uv, z = _project(v.cam, pts)
                k = int(v.cam.sees(uv, z, _NEAR).sum())
                if k:
                    seen[v.cam.id] = k
            normal = np.zeros(3)
            normal[axis] = sign
            beyond, seen_beyond = probe_beyond(views, pts, normal, voxel, min_views, max_misses)
            out[face] = {
                "voxels": n,
                "area_m2": round(n * voxel * voxel, 4),
                "cameras": sorted(seen, key=lambda c: -seen[c]),
                "beyond_m": round(beyond, 3),
                "seen_beyond": round(seen_beyond, 3),
            }
    return out


def probe_beyond(
    views: list[_View], pts: np.ndarray, normal: np.ndarray, voxel: float, min_views: int, max_misses: int = 0
) -> tuple[float, float]:
    """How far past a face the silhouettes go on: from face voxel centres `pts`, steps of PROBE_STEP (at
    least a voxel) along the outward `normal`, each tested as the final carve level tests a voxel of that
    size (seen by >= `min_views` cameras, inside the silhouette of all but `max_misses` of them). Returns
    the farthest distance some column stays kept at every step up to it (metres, at most PROBE_MAX) and
    the share of the first step that `min_views` cameras see at all (0: the rig sees no further)."""
    step = max(PROBE_STEP, voxel)
    alive = np.ones(len(pts), bool)
    beyond, seen_first = 0.0, 0.0
    for j in range(1, int(PROBE_MAX / step + 1e-9) + 1):
        X = pts + j * step * normal
        if j == 1:
            seen = np.zeros(len(X), np.int32)
            for v in views:
                seen += v.cam.sees(*_project(v.cam, X), _NEAR)
            seen_first = float(np.mean(seen >= min_views))
        alive &= _test(views, X, 0.5 * step, min_views, True, max_misses)[0]  # the final level's own test
        if not alive.any():
            break
        beyond = j * step
    return beyond, seen_first


def _surface(keys: np.ndarray, idx: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """Which occupied voxels (sorted keys, their indices) have an empty 6-neighbour."""
    surf = np.zeros(len(idx), bool)
    for off in _OFFSETS6:
        surf |= ~_member(_keys(idx + off, dims), keys)
    return surf


def _visibility(views: list[_View], xyz: np.ndarray, voxel: float, chunk: int) -> np.ndarray:
    """(N, cameras) bool: the surface voxel is the front surface of its z-buffer cell in that camera."""
    vis = np.zeros((len(xyz), len(views)), bool)
    for j, v in enumerate(views):
        c = v.cam
        uv, z = _project(c, xyz)
        ok = c.sees(uv, z, _NEAR)
        if not ok.any():
            continue
        cell = max(1.0, float(c.K[0, 0] * voxel / np.median(z[ok])))  # one voxel's projection
        gw, gh = int(c.width / cell) + 1, int(c.height / cell) + 1
        sel = np.flatnonzero(ok)
        flat = np.floor((uv[sel, 1] + 0.5) / cell).astype(np.int64) * gw + np.floor(
            (uv[sel, 0] + 0.5) / cell
        ).astype(np.int64)
        zbuf = np.full(gw * gh, np.inf)
        for s in range(0, len(sel), chunk):
            np.minimum.at(zbuf, flat[s : s + chunk], z[sel[s : s + chunk]])
        vis[sel, j] = z[sel] <= zbuf[flat] + 2.0 * voxel
    return vis


def _colours(
    views: list[_View], xyz: np.ndarray, vis: np.ndarray, gains: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Mean BGR of the visible cameras' pixels per voxel (all cameras seeing it when none is visible), and
    the RMS deviation of those colours from their mean (grey levels; 0 with fewer than two)."""
    n, m = vis.shape
    samples = np.zeros((n, m, 3), np.float32)
    inside = np.zeros((n, m), bool)
    for j, v in enumerate(views):
        uv, z = _project(v.cam, xyz)
        with np.errstate(invalid="ignore"):
            u, q = np.rint(uv[:, 0]), np.rint(uv[:, 1])
            ok = (z > _NEAR) & (u >= 0) & (u < v.cam.width) & (q >= 0) & (q < v.cam.height)
        sel = np.flatnonzero(ok)
        samples[sel, j] = v.image[q[sel].astype(np.int64), u[sel].astype(np.int64)]
        inside[:, j] = ok
    w = (vis & inside).astype(np.float32)
    none = w.sum(1) == 0
    w[none] = inside[none]
    cnt = np.maximum(w.sum(1), 1.0)
    mean = (samples * w[..., None]).sum(1) / cnt[:, None]
    if gains:
        # Real cameras differ in exposure and white balance: compare colours after a per-camera, per-channel
        # gain that maps its samples of the voxels seen twice or more onto their means (a least-squares fit).
        multi = (w.sum(1) >= 2)[:, None] * w
        num = (multi[..., None] * samples * mean[:, None, :]).sum(0)
        den = (multi[..., None] * samples * samples).sum(0)
        g = np.where(den > 0, num / np.maximum(den, 1e-9), 1.0).astype(np.float32)  # (m, 3)
        samples = samples * np.clip(g, 0.5, 2.0)[None]
        mean = (samples * w[..., None]).sum(1) / cnt[:, None]
    dev2 = (((samples - mean[:, None, :]) ** 2).mean(2) * w).sum(1) / cnt
    rms = np.where(w.sum(1) >= 2, np.sqrt(dev2), 0.0)
    return mean, rms


@dataclass
class _Surface:
    """The occupied voxels (sorted keys and their indices) and which of them are on the surface, while
    photo-consistency carves them (step 4): `carved` counts each pass's voxels, `seconds` the time spent
    keeping the surface up to date."""

    keys: np.ndarray
    idx: np.ndarray
    dims: np.ndarray
    carved: list[int] = field(default_factory=list)
    seconds: float = 0.0

    def __post_init__(self) -> None:
        t = time.perf_counter()
        self.surf = _surface(self.keys, self.idx, self.dims)
        self.seconds += time.perf_counter() - t

    def photo_carve(
        self, views: list[_View], origin: np.ndarray, voxel: float, opts: HullOptions
    ) -> tuple[np.ndarray, np.ndarray]:
        """Carve the surface voxels whose visible colours disagree, at most `max_carve_share` of the surface
        a pass (the worst first: a bad exposure cannot eat the whole person) and `carve_iterations` passes;
        returns the final surface's centres and mean colours."""
        xyz, bgr = np.zeros((0, 3)), np.zeros((0, 3), np.float32)
        for it in range(opts.carve_iterations + 1):
            xyz = origin + (self.idx[self.surf] + 0.5) * voxel
            if len(xyz) == 0:
                break
            vis = _visibility(views, xyz, voxel, opts.chunk)
            bgr, rms = _colours(views, xyz, vis, opts.camera_gains)
            if it == opts.carve_iterations:
                break
            bad = np.flatnonzero(rms > opts.photo_threshold)
            cap = int(opts.max_carve_share * len(xyz))
            if len(bad) > cap:
                bad = bad[np.argsort(-rms[bad])[:cap]]
            if len(bad) == 0:
                break
            self.remove(np.flatnonzero(self.surf)[bad])
        return xyz, bgr

    def remove(self, which: np.ndarray) -> None:
        """Drop the occupied voxels at positions `which`; their occupied neighbours join the surface."""
        t = time.perf_counter()
        drop = np.zeros(len(self.idx), bool)
        drop[which] = True
        gone = self.idx[drop]
        self.keys, self.idx, self.surf = self.keys[~drop], self.idx[~drop], self.surf[~drop]
        for off in _OFFSETS6:  # carving exposes the occupied neighbours of what it removed
            q = _keys(gone + off, self.dims)
            hit = _member(q, self.keys)
            self.surf[np.searchsorted(self.keys, q[hit])] = True
        self.carved.append(len(which))
        self.seconds += time.perf_counter() - t


def visual_hull(
    images: dict[str, np.ndarray],
    cameras: dict[str, Camera],
    masks: dict[str, np.ndarray],
    volume: tuple[np.ndarray, np.ndarray],
    opts: HullOptions | None = None,
    *,
    voxel: float | None = None,
) -> HullResult:
    """The foreground's hull surface over `volume` (world min and max corners) from per-camera BGR images,
    calibrated (scaled) cameras and undilated bool silhouettes, all keyed by camera id. `voxel` (metres)
    overrides `opts.voxel_pixels` at the volume's depth. Returns the coloured surface voxels and stats; no
    foreground gives an empty result, not an error."""
    opts = opts or HullOptions()
    if set(masks) != set(cameras) or set(images) != set(cameras):
        raise ValueError(
            f"cameras {sorted(cameras)}, masks {sorted(masks)} and images {sorted(images)} differ"
        )
    voxel = float(voxel) if voxel is not None else hull_voxel(cameras, volume, opts.voxel_pixels)
    if not voxel > 0:
        raise ValueError(f"{voxel=} must be positive")
    min_views = max(1, min(opts.min_views, len(cameras)))
    t0 = time.perf_counter()
    views = _views(cameras, masks, images, opts.fill_share)
    idx, origin, dims, per_level = carve(views, volume, voxel, opts, min_views)
    t1 = time.perf_counter()
    touched = boundary(views, idx, volume, voxel, min_views, opts.max_misses)
    t2 = time.perf_counter()
    keys = _keys(idx, dims)
    order = np.argsort(keys)
    keys, idx = keys[order], idx[order]
    stats: dict[str, Any] = {
        "voxel": voxel,
        "levels": per_level,
        "occupied": len(idx),
        "min_views": min_views,
        "carve_s": t1 - t0,
        "boundary": touched,
        "boundary_s": t2 - t1,
    }
    t_loop = time.perf_counter()
    surface = _Surface(keys, idx, dims)
    xyz, bgr = surface.photo_carve(views, origin, voxel, opts)
    stats.update(
        surface=len(xyz),
        carved=surface.carved,
        surface_s=surface.seconds,
        photo_s=time.perf_counter() - t_loop - surface.seconds,
        occupied_after=len(surface.idx),
    )
    out = np.clip(np.rint(bgr), 0, 255).astype(np.uint8)
    logger.debug(
        "hull: levels %s, %d surface voxels of %.4f m, carved %s", per_level, len(xyz), voxel, surface.carved
    )
    return HullResult(xyz.astype(np.float64), out, voxel, stats, (origin, dims, surface.keys))
