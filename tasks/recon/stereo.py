"""CPU multi-view stereo from well-kept parts: neighbouring camera pairs are rectified with OpenCV, matched
with StereoSGBM over a disparity range bounded by the scene's depth range, checked left-right and across
views, reprojected to the world frame and fused into one cloud.

pycolmap's `patch_match_stereo` needs CUDA; this is the path every CPU machine takes. It plays the role of
openMVS `DensifyPointCloud` in the paper (Section 5.1).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from edgerecon.tasks.capture.camera import Camera

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class StereoOptions:
    """Pair selection, SGBM and consistency filtering. Angles in degrees, tolerances relative to depth."""

    neighbours: int = 1  # each camera is paired with its nearest this-many cameras (by centre distance)
    max_pair_angle: float = 70.0  # optical axes further apart than this are not paired
    block_size: int = 5
    uniqueness: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    max_disparities: int = 1024  # cap on numDisparities (a multiple of 16) whatever the depth range says
    lr_tolerance: float = 1.0  # pixels: left-right disparity agreement
    depth_tolerance: float = 0.01  # |z - z_other| / z for a second view to support a point
    min_views: int = 2  # views in which a point is consistent, its own included (the LR check gives 2)
    # A second SGBM on the mirrored pair gives the right view its own depth map for the left-right check.
    # False: SGBM's internal check (disp12MaxDiff) instead, at half the cost; on the rendered walk scene it
    # kept precision 0.93 instead of 0.99 (F 0.87 vs 0.90 at r = 1). min_views > 2 forces it on.
    two_way: bool = True
    stride: int = 1  # keep every stride-th pixel of each disparity map (1 = all)
    min_texture: float = 1.5  # grey-level std over the matching window below which a pixel is not trusted
    canvas: float = 1.3  # rectified image size relative to the input (rectification turns the views)
    # Free space (> 0): a point is dropped when at least this many other pairs' depth maps see a surface
    # beyond it along their ray (by more than `free_space_tolerance` * z): they see through it, so it is a
    # mismatch floating in the room. Unlike `min_views` it asks no second pair to confirm a point, so what
    # only one pair sees is kept. 0: off.
    free_space: int = 0
    free_space_tolerance: float = 0.05


@dataclass
class DepthView:
    """One rectified view's depth map: world -> rectified camera (R, t), intrinsics K, depth Z (NaN: none)."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    Z: np.ndarray


@dataclass
class PairCloud:
    """Points reconstructed from one rectified pair, world frame, with BGR colours and per-point support."""

    pair: tuple[str, str]
    xyz: np.ndarray
    bgr: np.ndarray
    views: list[DepthView] = field(default_factory=list)
    disparity_range: tuple[int, int] = (0, 0)


def select_pairs(cameras: dict[str, Camera], opts: StereoOptions) -> list[tuple[str, str]]:
    """Unique neighbour pairs: each camera with its `opts.neighbours` nearest cameras whose optical axes are
    within `opts.max_pair_angle`. Pairs that rectify vertically are kept (the matcher transposes them)."""
    ids = list(cameras)
    pairs: set[tuple[str, str]] = set()
    for a in ids:
        ca = cameras[a]
        cands = []
        for b in ids:
            if b == a:
                continue
            cb = cameras[b]
            cosang = float(np.clip(ca.optical_axis @ cb.optical_axis, -1.0, 1.0))
            if np.degrees(np.arccos(cosang)) > opts.max_pair_angle:
                continue
            cands.append((float(np.linalg.norm(ca.center - cb.center)), b))
        for _, b in sorted(cands)[: opts.neighbours]:
            pairs.add((a, b) if ids.index(a) < ids.index(b) else (b, a))
    return sorted(pairs, key=lambda p: (ids.index(p[0]), ids.index(p[1])))


@dataclass
class Rectified:
    """A rectified pair: baseline along +x of a shared rotation, `left` is the first camera, principal points
    chosen so the scene centre lands mid-image in both views (disparity there is 0)."""

    left: np.ndarray
    right: np.ndarray
    valid_left: np.ndarray
    valid_right: np.ndarray
    f: float
    cx_left: float
    cx_right: float
    cy: float
    baseline: float
    R: np.ndarray  # world -> rectified frame (shared by both views)
    t_left: np.ndarray
    t_right: np.ndarray
    names: tuple[str, str]
    mask_left: np.ndarray | None = None  # foreground masks in the rectified views (None: everything)
    mask_right: np.ndarray | None = None

    @property
    def offset(self) -> float:
        """Disparity of a point at infinity: d = f B / Z + offset."""
        return self.cx_left - self.cx_right


def scene_centre(ca: Camera, cb: Camera, depth_range: tuple[float, float]) -> np.ndarray:
    """Where the two optical axes pass closest, if that lies inside the depth range in front of both
    cameras; else the point at the range's geometric-mean depth along the mean axis."""
    da, db = ca.optical_axis, cb.optical_axis
    w0 = ca.center - cb.center
    b = float(da @ db)
    denom = 1.0 - b * b
    zmid = float(np.sqrt(depth_range[0] * depth_range[1]))
    if denom > 1e-6:
        sa = (b * float(db @ w0) - float(da @ w0)) / denom
        sb = (float(db @ w0) - b * float(da @ w0)) / denom
        if depth_range[0] <= sa <= depth_range[1] and depth_range[0] <= sb <= depth_range[1]:
            return 0.5 * (ca.center + sa * da + cb.center + sb * db)
    axis = (da + db) / max(np.linalg.norm(da + db), 1e-12)
    return 0.5 * (ca.center + cb.center) + zmid * axis


def rectify_pair(
    a: str,
    b: str,
    cams: dict[str, Camera],
    imgs: dict[str, np.ndarray],
    depth_range: tuple[float, float],
    canvas: float = 1.0,
    masks: dict[str, np.ndarray] | None = None,
) -> Rectified:
    """Rectify cameras a and b (Fusiello-style: x along the baseline a -> b, z the mean optical axis), so
    that a is the left view whatever the rig's layout; a pair stacked vertically comes out turned 90 degrees
    (the canvas is turned with it). Undistortion and rectification in one OpenCV remap."""
    ca, cb = cams[a], cams[b]
    base = cb.center - ca.center
    B = float(np.linalg.norm(base))
    if B <= 0:
        raise ValueError(f"cameras {a} and {b} share a centre: no baseline")
    e1 = base / B
    zm = ca.optical_axis + cb.optical_axis
    e2 = np.cross(zm, e1)
    if np.linalg.norm(e2) < 1e-9:
        raise ValueError(f"cameras {a} and {b} look along their baseline: cannot rectify")
    e2 /= np.linalg.norm(e2)
    e3 = np.cross(e1, e2)
    Rr = np.stack([e1, e2, e3])
    # Baseline mostly along the camera's rows: keep the canvas; along its columns: turn it.
    along_y = abs(float(ca.R[1] @ e1)) > abs(float(ca.R[0] @ e1))
    W, H = (int(ca.height), int(ca.width)) if along_y else (int(ca.width), int(ca.height))
    W, H = round(W * canvas), round(H * canvas)
    f = 0.5 * (ca.K[0, 0] + cb.K[0, 0])
    X0 = scene_centre(ca, cb, depth_range)
    xa, xb = Rr @ (X0 - ca.center), Rr @ (X0 - cb.center)
    cxa = W / 2 - f * xa[0] / xa[2]
    cxb = W / 2 - f * xb[0] / xb[2]
    cy = H / 2 - f * xa[1] / xa[2]
    rect, valid, rmasks = [], [], []
    for cam, cx in ((ca, cxa), (cb, cxb)):
        Knew = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        mx, my = cv2.initUndistortRectifyMap(
            cam.K, cam.dist.reshape(1, -1), Rr @ cam.R.T, Knew, (W, H), cv2.CV_32FC1
        )
        img = imgs[cam.id]
        rect.append(cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
        ones = np.full(img.shape[:2], 255, np.uint8)
        valid.append(cv2.remap(ones, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0)
        if masks is not None:
            m = masks[cam.id].astype(np.uint8) * 255
            rmasks.append(cv2.remap(m, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0)
    ml, mr = (rmasks[0], rmasks[1]) if masks is not None else (None, None)
    return Rectified(
        rect[0],
        rect[1],
        valid[0],
        valid[1],
        float(f),
        float(cxa),
        float(cxb),
        float(cy),
        B,
        Rr,
        -Rr @ ca.center,
        -Rr @ cb.center,
        (a, b),
        ml,
        mr,
    )


def disparity_bounds(
    f: float, baseline: float, depth_range: tuple[float, float], cap: int, offset: float = 0.0
) -> tuple[int, int]:
    """(minDisparity, numDisparities) covering depths in `depth_range`: d = f B / Z + offset. numDisparities
    is a multiple of 16 and at most `cap`; when capped, the nearest depths are given up."""
    zmin, zmax = depth_range
    if not (0 < zmin < zmax):
        raise ValueError(f"{depth_range=} must satisfy 0 < near < far")
    dmin = int(np.floor(f * baseline / zmax + offset))
    dmax = int(np.ceil(f * baseline / zmin + offset))
    num = int(np.ceil(max(dmax - dmin, 16) / 16.0) * 16)
    if num > cap:
        # Keep the values nearest the scene centre (disparity 0 by construction of the rectification).
        num = int(cap // 16 * 16)
        lo = int(np.clip(-num // 2, dmin, dmax - num))
        logger.info("disparity range %d..%d capped to %d..%d", dmin, dmax, lo, lo + num)
        dmin = lo
    return dmin, num


def _sgbm(min_disp: int, num_disp: int, opts: StereoOptions, channels: int, lr_check: int) -> cv2.StereoSGBM:
    bs = opts.block_size
    return cv2.StereoSGBM.create(
        minDisparity=min_disp,
        numDisparities=num_disp,
        blockSize=bs,
        P1=8 * channels * bs * bs,
        P2=32 * channels * bs * bs,
        disp12MaxDiff=lr_check,
        uniquenessRatio=opts.uniqueness,
        speckleWindowSize=opts.speckle_window,
        speckleRange=opts.speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )


def _disparity(sgbm: cv2.StereoSGBM, left: np.ndarray, right: np.ndarray, dmin: int, num: int) -> np.ndarray:
    """SGBM disparities (float, pixels) of every left pixel. OpenCV leaves the columns u < maxD and
    u >= width + minD unmatched, so both images are padded by the disparity range and the result cropped."""
    pad_l, pad_r = max(dmin + num, 0), max(-dmin, 0)
    w = left.shape[1]
    big_l = cv2.copyMakeBorder(np.ascontiguousarray(left), 0, 0, pad_l, pad_r, cv2.BORDER_CONSTANT, value=0)
    big_r = cv2.copyMakeBorder(np.ascontiguousarray(right), 0, 0, pad_l, pad_r, cv2.BORDER_CONSTANT, value=0)
    d = sgbm.compute(big_l, big_r)[:, pad_l : pad_l + w]
    return d.astype(np.float32) / 16.0


Window = tuple[tuple[int, int], tuple[int, int], tuple[int, int], tuple[int, int]]


def _match_windows(rect: Rectified, dmin: int, num: int, opts: StereoOptions) -> list[Window]:
    """What SGBM has to match: (rows, context rows, columns, (minDisparity, numDisparities)) per window.
    Without masks, the whole pair at the full range. With foreground masks, bands of rows, each with the
    columns that hold both views' foreground and the disparities those columns allow: a match pairs a
    foreground pixel of the left band (columns a_l..b_l) with one of the right band (a_r..b_r), so
    d = u_l - u_r lies in [a_l - b_r, b_l - a_r] (the silhouettes' epipolar visual hull, per band)."""
    h, w = rect.left.shape[:2]
    if rect.mask_left is None or rect.mask_right is None:
        return [((0, h), (0, h), (0, w), (dmin, num))]
    m = opts.block_size + 2
    rows = np.flatnonzero((rect.mask_left | rect.mask_right).any(axis=1))
    if rows.size == 0:
        return []
    band = max(32, (rows[-1] + 1 - rows[0]) // 12)
    out: list[Window] = []
    for b0 in range(int(rows[0]), int(rows[-1]) + 1, band):
        b1 = min(b0 + band, h)
        cl = np.flatnonzero(rect.mask_left[b0:b1].any(axis=0))
        cr = np.flatnonzero(rect.mask_right[b0:b1].any(axis=0))
        if cl.size == 0 or cr.size == 0:
            continue  # foreground in one view only: nothing to match in this band
        lo = max(dmin, int(cl[0] - cr[-1]) - 2)
        hi = min(dmin + num, int(cl[-1] - cr[0]) + 3)
        if hi <= lo:
            continue
        n = int(np.ceil((hi - lo) / 16.0) * 16)
        cols = (max(int(min(cl[0], cr[0])) - m, 0), min(int(max(cl[-1], cr[-1])) + 1 + m, w))
        ctx = (max(b0 - 2 * m, 0), min(b1 + 2 * m, h))
        out.append(((b0, b1), ctx, cols, (lo, n)))
    return out


def _texture(gray: np.ndarray, size: int) -> np.ndarray:
    """Local grey-level standard deviation over a size x size window: flat (textureless, black) regions
    match anything, so their disparities are not trusted."""
    g = gray.astype(np.float32)
    m = cv2.boxFilter(g, -1, (size, size))
    m2 = cv2.boxFilter(g * g, -1, (size, size))
    return np.sqrt(np.maximum(m2 - m * m, 0.0))


def pair_depth_range(
    rect: Rectified, depth_range: tuple[float, float], bbox: tuple[np.ndarray, np.ndarray] | None
) -> tuple[float, float]:
    """The depth range in the pair's rectified frame: the scene's, narrowed to the depths of the scene's
    bounding box corners when one is known (a box around the action bounds disparities far tighter)."""
    lo, hi = depth_range
    if bbox is not None:
        corners = np.array(
            [
                [x, y, z]
                for x in (bbox[0][0], bbox[1][0])
                for y in (bbox[0][1], bbox[1][1])
                for z in (bbox[0][2], bbox[1][2])
            ],
            dtype=np.float64,
        )
        z = np.concatenate([(corners @ rect.R.T + t)[:, 2] for t in (rect.t_left, rect.t_right)])
        lo, hi = max(lo, float(z.min())), min(hi, float(z.max()))
        if not lo < hi:  # the box lies outside the depth range: trust the range
            lo, hi = depth_range
    return float(lo), float(hi)


def match_pair(rect: Rectified, depth_range: tuple[float, float], opts: StereoOptions) -> PairCloud:
    """SGBM on a rectified pair (both ways when `opts.two_way`), left-right check, reprojection of the
    surviving left pixels to the world frame (Z = f B / (d - offset)). `depth_range` is in the rectified
    frame (`pair_depth_range`). Returns the pair's points and its depth maps (left, and right if two-way)."""
    off = rect.offset
    dmin, num = disparity_bounds(rect.f, rect.baseline, depth_range, opts.max_disparities, off)
    gl = cv2.cvtColor(rect.left, cv2.COLOR_BGR2GRAY) if rect.left.ndim == 3 else rect.left
    gr = cv2.cvtColor(rect.right, cv2.COLOR_BGR2GRAY) if rect.right.ndim == 3 else rect.right
    logger.debug("pair %s: disparities %d..%d on %s", rect.names, dmin, dmin + num, rect.left.shape)
    two_way = opts.two_way or opts.min_views > 2
    # Declared: numpy's stubs read a shape of unknown length as the 0-d tuple[()].
    dl: np.ndarray = np.full(gl.shape, dmin - 1.0, np.float32)
    dr: np.ndarray = np.full(gr.shape, dmin - 1.0, np.float32)
    for (r0, r1), (k0, k1), (c0, c1), (lo, n) in _match_windows(rect, dmin, num, opts):
        # Rows r0:r1 are matched with context rows k0:k1; columns c0:c1 hold every match of those rows.
        sgbm = _sgbm(lo, n, opts, 1, -1 if two_way else max(1, round(opts.lr_tolerance)))
        wl, wr = gl[k0:k1, c0:c1], gr[k0:k1, c0:c1]
        band_l = _disparity(sgbm, wl, wr, lo, n)[r0 - k0 : r1 - k0]
        dl[r0:r1, c0:c1] = np.where(band_l > lo - 0.5, band_l, dmin - 1.0)
        if two_way:  # the right view's disparities: the mirrored pair, mirrored right image as the left
            band_r = np.fliplr(_disparity(sgbm, np.fliplr(wr), np.fliplr(wl), lo, n))[r0 - k0 : r1 - k0]
            dr[r0:r1, c0:c1] = np.where(band_r > lo - 0.5, band_r, dmin - 1.0)
    lowest = max(dmin - 0.5, off + 1e-3)  # below: SGBM's "no match" value, or a point behind the cameras
    w = dl.shape[1]
    ok_l = (dl > lowest) & rect.valid_left & (_texture(gl, opts.block_size) >= opts.min_texture)
    ok_r = (
        (dr > lowest) & rect.valid_right & (_texture(gr, opts.block_size) >= opts.min_texture)
        if two_way
        else np.zeros(dr.shape, bool)
    )
    if rect.mask_left is not None and rect.mask_right is not None:
        ok_l &= rect.mask_left
        ok_r &= rect.mask_right
    vv, uu = np.nonzero(ok_l)
    if two_way:  # left-right check: the right view's depth map supports the left pixel
        ur = np.rint(uu - dl[vv, uu]).astype(np.int64)
        inside = (ur >= 0) & (ur < w)
        agree = np.zeros_like(inside)
        vi, ui, uri = vv[inside], uu[inside], ur[inside]
        agree[inside] = ok_r[vi, uri] & (np.abs(dr[vi, uri] - dl[vi, ui]) <= opts.lr_tolerance)
        vv, uu = vv[agree], uu[agree]
    if opts.stride > 1:
        keep = (vv % opts.stride == 0) & (uu % opts.stride == 0)
        vv, uu = vv[keep], uu[keep]
    fB = rect.f * rect.baseline
    Z = fB / (dl[vv, uu] - off)
    Xr = np.stack([(uu - rect.cx_left) * Z / rect.f, (vv - rect.cy) * Z / rect.f, Z], axis=1)
    xyz = (Xr - rect.t_left) @ rect.R  # R^T (x - t)
    bgr = rect.left[vv, uu] if rect.left.ndim == 3 else np.repeat(rect.left[vv, uu][:, None], 3, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        Zl = np.where(ok_l, fB / (dl - off), np.nan).astype(np.float32)
        Zr = np.where(ok_r, fB / (dr - off), np.nan).astype(np.float32)
    views = [DepthView(_K(rect.f, rect.cx_left, rect.cy), rect.R, rect.t_left, Zl)]
    if two_way:
        views.append(DepthView(_K(rect.f, rect.cx_right, rect.cy), rect.R, rect.t_right, Zr))
    return PairCloud(rect.names, xyz, bgr.astype(np.uint8), views, (dmin, dmin + num))


def _K(f: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def support_count(xyz: np.ndarray, views: list[DepthView], tol: float) -> np.ndarray:
    """For each world point, in how many of `views` it projects inside with a depth within tol * z of the
    view's depth map."""
    return _depth_votes(xyz, views, tol, beyond=False)


def see_through_count(xyz: np.ndarray, views: list[DepthView], tol: float) -> np.ndarray:
    """For each world point, in how many of `views` it projects inside where the view's depth map holds a
    surface farther than (1 + tol) * z: a view that sees through the point."""
    return _depth_votes(xyz, views, tol, beyond=True)


def _depth_votes(xyz: np.ndarray, views: list[DepthView], tol: float, *, beyond: bool) -> np.ndarray:
    count = np.zeros(len(xyz), dtype=np.int32)
    for v in views:
        h, w = v.Z.shape
        Xc = xyz @ v.R.T + v.t
        z = Xc[:, 2]
        front = z > 1e-9
        u = np.full(len(xyz), -1, np.int64)
        q = np.full(len(xyz), -1, np.int64)
        u[front] = np.rint(v.K[0, 0] * Xc[front, 0] / z[front] + v.K[0, 2]).astype(np.int64)
        q[front] = np.rint(v.K[1, 1] * Xc[front, 1] / z[front] + v.K[1, 2]).astype(np.int64)
        inside = front & (u >= 0) & (u < w) & (q >= 0) & (q < h)
        zi = v.Z[q[inside], u[inside]]
        # NaN (no depth there) compares False either way
        good = zi > (1.0 + tol) * z[inside] if beyond else np.abs(zi - z[inside]) <= tol * z[inside]
        count[np.flatnonzero(inside)[good]] += 1
    return count


@dataclass
class DenseResult:
    xyz: np.ndarray
    bgr: np.ndarray
    pairs: list[tuple[str, str]]
    raw_points: int
    stages: dict[str, float]
    disparity_ranges: dict[str, tuple[int, int]]
    # Which rows of xyz/bgr each pair gave: pair -> (start, stop). A cloud without one camera (the held-out
    # view) is the pairs that do not hold it, with no second matching.
    point_ranges: dict[tuple[str, str], tuple[int, int]] = field(default_factory=dict)

    def without(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """The points (and colours) of the pairs that do not hold `camera`."""
        rows = [np.arange(a, b) for p, (a, b) in self.point_ranges.items() if camera not in p]
        idx = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        return self.xyz[idx], self.bgr[idx]


def dense_cpu(
    images: dict[str, np.ndarray],
    cameras: dict[str, Camera],
    depth_range: tuple[float, float],
    opts: StereoOptions,
    masks: dict[str, np.ndarray] | None = None,
    bbox: tuple[np.ndarray, np.ndarray] | None = None,
) -> DenseResult:
    """Rectify and match every neighbour pair, then keep the points consistent in >= `opts.min_views` views
    (their own pair's two depth maps count; other pairs' depth maps add support). `masks` (optional, per
    camera, bool, image-sized) restricts matching to the masked pixels and the box around them
    (foreground-only reconstruction: SGBM then costs only that box). `bbox` (world min and max corners,
    optional) narrows each pair's disparity range. Returns unfused world points and stage times."""
    pairs = select_pairs(cameras, opts)
    if not pairs:
        raise ValueError(f"no camera pair within {opts.max_pair_angle} degrees among {list(cameras)}")
    t0 = time.perf_counter()
    clouds: list[PairCloud] = []
    t_rect = 0.0
    for a, b in pairs:
        ts = time.perf_counter()
        rect = rectify_pair(a, b, cameras, images, depth_range, opts.canvas, masks)
        t_rect += time.perf_counter() - ts
        clouds.append(match_pair(rect, pair_depth_range(rect, depth_range, bbox), opts))
    t1 = time.perf_counter()
    xyz_all, bgr_all = [], []
    raw = 0
    for k, pc in enumerate(clouds):
        raw += len(pc.xyz)
        keep = np.ones(len(pc.xyz), bool)
        others = [v for j, c in enumerate(clouds) if j != k for v in c.views]
        if opts.min_views > 2 and len(pc.xyz):
            keep &= 2 + support_count(pc.xyz, others, opts.depth_tolerance) >= opts.min_views
        if opts.free_space > 0 and len(pc.xyz):
            keep &= see_through_count(pc.xyz, others, opts.free_space_tolerance) < opts.free_space
        xyz_all.append(pc.xyz[keep])
        bgr_all.append(pc.bgr[keep])
    t2 = time.perf_counter()
    xyz = np.concatenate(xyz_all) if xyz_all else np.zeros((0, 3))
    bgr = np.concatenate(bgr_all) if bgr_all else np.zeros((0, 3), np.uint8)
    stages = {"rectify_s": t_rect, "stereo_s": t1 - t0 - t_rect, "filter_s": t2 - t1}
    ranges = {f"{c.pair[0]}-{c.pair[1]}": c.disparity_range for c in clouds}
    stops = np.cumsum([len(x) for x in xyz_all]).tolist()
    starts = [0, *stops[:-1]]
    point_ranges = {c.pair: (int(a), int(b)) for c, a, b in zip(clouds, starts, stops, strict=True)}
    return DenseResult(xyz, bgr, pairs, raw, stages, ranges, point_ranges)


def fuse(xyz: np.ndarray, bgr: np.ndarray, voxel: float, *, outlier_std: float | None = 2.0):
    """One open3d cloud: voxel downsample (voxel in metres), then optional statistical outlier removal.
    Returns an `open3d.geometry.PointCloud` (possibly empty)."""
    import open3d as o3d

    if voxel <= 0:
        raise ValueError(f"{voxel=} must be positive")
    pcd = o3d.geometry.PointCloud()
    if len(xyz) == 0:
        return pcd
    pcd.points = o3d.utility.Vector3dVector(np.asarray(xyz, np.float64))
    pcd.colors = o3d.utility.Vector3dVector(np.asarray(bgr[:, ::-1], np.float64) / 255.0)
    pcd = pcd.voxel_down_sample(voxel)
    if outlier_std is not None and len(pcd.points) > 50:
        pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=16, std_ratio=float(outlier_std))
    return pcd


def auto_voxel(cameras: dict[str, Camera], depth_range: tuple[float, float], pixels: float = 1.5) -> float:
    """A voxel the size of `pixels` pixels at the geometric mean of the depth range, for the mean focal
    length of the (scaled) cameras: coarser at small r, as the images are."""
    f = float(np.mean([c.K[0, 0] for c in cameras.values()]))
    z = float(np.sqrt(depth_range[0] * depth_range[1]))
    return pixels * z / f
