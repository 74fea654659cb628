"""A calibrated pinhole camera in one convention: OpenCV camera frame (x right, y down, z forward),
world-to-camera rotation R and translation t (x_cam = R @ X + t), metres, pixels."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from edgerecon.tasks.errors import CalibrationError

_ORTHO_TOL = 1e-4
_DIST_SIZES = (0, 4, 5, 8, 12, 14)  # what cv2.projectPoints / undistortPoints accept


@dataclass(frozen=True, eq=False)
class Camera:
    id: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    source_file: str | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        R = np.asarray(self.R, dtype=np.float64)
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "dist", dist)
        where: dict[str, Any] = {"file": self.source_file, "camera": self.id}
        if K.shape != (3, 3) or R.shape != (3, 3) or t.shape != (3,):
            raise CalibrationError(
                f"bad shapes {K.shape=} {R.shape=} {t.shape=}, expected (3,3),(3,3),(3,)", **where
            )
        for name, arr in (("K", K), ("R", R), ("t", t), ("dist", dist)):
            if not np.all(np.isfinite(arr)):
                raise CalibrationError(f"{name} holds NaN or inf values: {arr.tolist()}", **where)
        if dist.size not in _DIST_SIZES:
            raise CalibrationError(
                f"dist has {dist.size} terms {dist.tolist()}, expected one of {_DIST_SIZES} (OpenCV's)",
                **where,
            )
        with np.errstate(over="ignore", invalid="ignore"):  # a huge R overflows: not orthonormal either
            err = float(np.abs(R @ R.T - np.eye(3)).max())
        if not err <= _ORTHO_TOL or np.linalg.det(R) < 0:
            raise CalibrationError(
                "rotation is not orthonormal with det +1 "
                f"(max |R R^T - I| = {err:.2e}, det = {np.linalg.det(R):.4f})",
                **where,
            )
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CalibrationError(f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}", **where)
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise CalibrationError(f"image size must be positive, got {self.width}x{self.height}", **where)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def optical_axis(self) -> np.ndarray:
        """Unit viewing direction (camera +z) in world coordinates."""
        return self.R[2].copy()

    @property
    def P(self) -> np.ndarray:
        """3x4 projection matrix K [R | t]."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    def scaled(self, r: float) -> Camera:
        """The same camera for an image resized by ratio r in (0, 1]: size rounded, intrinsics scaled
        with OpenCV's pixel-centre convention (a pixel centre maps to a pixel centre)."""
        if not (0.0 < r <= 1.0):
            raise ValueError(f"resizing ratio must be in (0, 1], got {r=}")
        w, h = scaled_size(self.width, self.height, r)
        sx, sy = w / self.width, h / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return Camera(self.id, K, self.dist, self.R, self.t, w, h, self.source_file)

    def rotated(self, turns: int) -> Camera:
        """The same camera for frames turned by `turns` quarter turns clockwise (1 = cv2.ROTATE_90_CLOCKWISE,
        -1 = counter-clockwise, 2 = 180 degrees). Pixels map by an affine A (a quarter turn sends pixel
        (u, v) to (H - 1 - v, u)) and the camera frame turns about its axis by Q, so K' = A K Q^T,
        R' = Q R, t' = Q t; the tangential terms turn with the frame (p1, p2) -> (p2, -p1)."""
        q = int(turns) % 4
        cam: Camera = self
        for _ in range(q):
            cam = cam._quarter_turn_cw()
        return cam

    def _quarter_turn_cw(self) -> Camera:
        if self.dist.size > 8 and np.any(self.dist[8:]):
            raise CalibrationError(
                f"cannot turn a camera with thin-prism/tilt distortion terms {self.dist[8:].tolist()}",
                file=self.source_file,
                camera=self.id,
            )
        Q = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        A = np.array([[0.0, -1.0, self.height - 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        with np.errstate(over="ignore", invalid="ignore"):  # a huge K becomes inf: refused below
            K = A @ self.K @ Q.T
        dist = self.dist.copy()
        if dist.size >= 4:
            dist[2], dist[3] = self.dist[3], -self.dist[2]
        return Camera(self.id, K, dist, Q @ self.R, Q @ self.t, self.height, self.width, self.source_file)

    def cropped(self, left: int, top: int, width: int, height: int) -> Camera:
        """The same camera for the window [left, left + width) x [top, top + height) of its image: the
        principal point moves by (left, top), the size becomes the window's."""
        if (
            left < 0
            or top < 0
            or left + width > self.width
            or top + height > self.height
            or width <= 0
            or height <= 0
        ):
            raise CalibrationError(
                f"crop window {left=} {top=} {width}x{height} does not fit "
                f"the {self.width}x{self.height} image",
                file=self.source_file,
                camera=self.id,
            )
        K = self.K.copy()
        K[0, 2] -= left
        K[1, 2] -= top
        return Camera(self.id, K, self.dist, self.R, self.t, width, height, self.source_file)

    def renamed(self, new_id: str) -> Camera:
        """The same camera under another id."""
        return Camera(new_id, self.K, self.dist, self.R, self.t, self.width, self.height, self.source_file)

    def sees(self, uv: np.ndarray, z: np.ndarray, near: float) -> np.ndarray:
        """Which projections (`project`'s pixel coordinates (N, 2) and depths (N,)) land inside the image
        (pixel centres at integers, so the frame spans -0.5 .. size - 0.5) at least `near` metres in front."""
        with np.errstate(invalid="ignore"):
            return (
                (z > near)
                & (uv[:, 0] >= -0.5)
                & (uv[:, 0] < self.width - 0.5)
                & (uv[:, 1] >= -0.5)
                & (uv[:, 1] < self.height - 0.5)
            )

    def project(self, X: np.ndarray, *, distort: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (N, 3): returns pixel coordinates (N, 2) and depths (N,)."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != 3:
            raise ValueError(f"{X.shape=} but expected (N, 3)")
        Xc = X @ self.R.T + self.t
        z = Xc[:, 2]
        if distort and np.any(self.dist):
            import cv2

            rvec, _ = cv2.Rodrigues(self.R)
            uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, self.t, self.K, self.dist)
            return uv.reshape(-1, 2), z
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (Xc[:, :2] / z[:, None]) @ self.K[:2, :2].T + self.K[:2, 2]
        return uv, z

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "width": int(self.width),
            "height": int(self.height),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], source_file: str | None = None) -> Camera:
        """A camera from its `to_dict` form (a [[cameras]] entry): a missing key or a value of the wrong
        type (a string K, a ragged list, a non-integer width) is a CalibrationError naming the key."""
        cid = str(d.get("id"))
        where: dict[str, Any] = {"file": source_file, "camera": cid}
        if "id" not in d:
            raise CalibrationError("camera entry lacks key 'id'", **where)
        arrays = {}
        for key, default in (("K", None), ("dist", [0.0] * 5), ("R", None), ("t", None)):
            if key not in d and default is None:
                raise CalibrationError(f"camera entry lacks key {key!r}", **where)
            value = d.get(key, default)
            try:
                if isinstance(value, str | bytes | dict):
                    raise TypeError(f"a {type(value).__name__}")
                arrays[key] = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError, OverflowError) as exc:
                raise CalibrationError(
                    f"{key} = {_show(value)} but expected numbers ({exc})", **where
                ) from exc
        size = []
        for key in ("width", "height"):
            if key not in d:
                raise CalibrationError(f"camera entry lacks key {key!r}", **where)
            v = d[key]
            integral = isinstance(v, int) or (isinstance(v, float) and np.isfinite(v) and v.is_integer())
            if isinstance(v, bool) or not integral:
                raise CalibrationError(f"{key} = {_show(v)} but expected a whole number of pixels", **where)
            size.append(int(v))
        return cls(cid, arrays["K"], arrays["dist"], arrays["R"], arrays["t"], size[0], size[1], source_file)


def _show(value: object, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def scaled_size(width: int, height: int, r: float) -> tuple[int, int]:
    """Image size after resizing by r (at least 1 pixel each way)."""
    return max(1, round(width * r)), max(1, round(height * r))
