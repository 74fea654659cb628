"""A calibrated pinhole camera in one convention: OpenCV camera frame (x right, y down, z forward),
world-to-camera rotation R and translation t (x_cam = R @ X + t), metres, pixels."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import CalibrationError

_ORTHO_TOL = 1e-4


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
        err = float(np.abs(R @ R.T - np.eye(3)).max())
        if err > _ORTHO_TOL or np.linalg.det(R) < 0:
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
        try:
            return cls(
                id=str(d["id"]),
                K=np.asarray(d["K"], dtype=np.float64),
                dist=np.asarray(d.get("dist", [0.0] * 5), dtype=np.float64),
                R=np.asarray(d["R"], dtype=np.float64),
                t=np.asarray(d["t"], dtype=np.float64),
                width=int(d["width"]),
                height=int(d["height"]),
                source_file=source_file,
            )
        except KeyError as exc:
            raise CalibrationError(
                f"camera entry lacks key {exc}", file=source_file, camera=str(d.get("id"))
            ) from exc


def scaled_size(width: int, height: int, r: float) -> tuple[int, int]:
    """Image size after resizing by r (at least 1 pixel each way)."""
    return max(1, round(width * r)), max(1, round(height * r))
