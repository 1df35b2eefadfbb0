"""One pinhole camera with OpenCV distortion: the single ``Camera`` class of handvis.

Convention (the handvis-multiview one): world-to-camera ``x_cam = R @ X + t``,
``pixel = K @ distort(x_cam / z)``, distortion = OpenCV k1 k2 p1 p2 k3 applied in
normalised coordinates exactly as ``cv2.projectPoints`` does. Units are whatever
the calibration uses (metres for handvis files, millimetres for aniposelib ones).
The renderer (:mod:`handvis.synth`) and triangulation use the same class.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from handvis._check import check_array
from handvis.errors import CalibrationError
from handvis.geometry import rq_decomposition

__all__ = ["Camera"]


def _as_array(value: Any, shape: tuple[int, ...] | None, name: str, source: str | None, cam: str) -> np.ndarray:
    """Float64 copy of one camera parameter with exactly ``shape``, finite, else CalibrationError."""
    # (3, 1) translations and (1, 5) distortions are common: same numbers, other shape
    return check_array(value, shape, field=name, path=source, error=CalibrationError, where=f"camera '{cam}'",
                       finite=True, copy=True, reshape=name in ("t", "translation", "dist", "distortions"))


def _distort_normalized(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Apply OpenCV k1 k2 p1 p2 k3 to normalised coordinates (..., 2)."""
    k1, k2, p1, p2, k3 = dist
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def _undistort_normalized(xy_d: np.ndarray, dist: np.ndarray, iterations: int = 20) -> np.ndarray:
    """Invert :func:`_distort_normalized` by fixed-point iteration (what cv2.undistortPoints does)."""
    k1, k2, p1, p2, k3 = dist
    x, y = xy_d[..., 0].copy(), xy_d[..., 1].copy()
    x0, y0 = xy_d[..., 0], xy_d[..., 1]
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x = (x0 - dx) / radial
        y = (y0 - dy) / radial
    return np.stack([x, y], axis=-1)


@dataclass
class Camera:
    """One calibrated camera. ``R``, ``t`` map world to camera: ``x_cam = R @ X + t``.

    K (3, 3), R (3, 3) rotation, t (3,), dist (5,) OpenCV k1 k2 p1 p2 k3 (zeros = none).
    ``source`` is only used to name the file in error messages.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    dist: np.ndarray | None = None
    width: int | None = None
    height: int | None = None
    name: str = "cam"
    source: str | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        src, nm = self.source, str(self.name)
        self.K = _as_array(self.K, (3, 3), "K", src, nm)
        self.R = _as_array(self.R, (3, 3), "R", src, nm)
        self.t = _as_array(self.t, (3,), "t", src, nm)
        if self.dist is None:
            self.dist = np.zeros(5)
        else:  # 4 terms (k1 k2 p1 p2) are common: pad k3 = 0
            d = np.ravel(_as_array(self.dist, None, "dist", src, nm))
            self.dist = _as_array(np.pad(d, (0, max(0, 5 - d.size))), (5,), "dist", src, nm)
        if abs(self.K[2, 2]) < 1e-12 or self.K[0, 0] == 0 or self.K[1, 1] == 0:
            raise CalibrationError(f"camera '{nm}': K must have non-zero fx, fy and K[2,2]", path=src, field="K")
        self.K = self.K / self.K[2, 2]
        # [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: anything else (a transposed K, a singular one) would
        # fail deep inside undistortion or triangulation, far from the file that caused it
        scale = float(np.abs(self.K).max())
        if np.abs(self.K[[1, 2, 2], [0, 0, 1]]).max() > 1e-9 * scale:
            raise CalibrationError(f"camera '{nm}': K must be upper triangular [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                                   f"(is it transposed?), got {np.round(self.K, 6).tolist()}", path=src, field="K")
        if abs(self.K[0, 0] * self.K[1, 1]) < 1e-12 * scale ** 2:
            raise CalibrationError(f"camera '{nm}': K is singular (fx * fy = {self.K[0, 0] * self.K[1, 1]:.3g})",
                                   path=src, field="K")
        orth = np.abs(self.R @ self.R.T - np.eye(3)).max()
        if orth > 1e-5 or np.linalg.det(self.R) < 0:
            raise CalibrationError(f"camera '{nm}': R is not a rotation (|RR^T-I|={orth:.2g})", path=src, field="R")
        for attr in ("width", "height"):
            v = getattr(self, attr)
            if v is not None:
                if not np.isfinite(v) or v <= 0:
                    raise CalibrationError(f"camera '{nm}': must be a positive number, got {v}", path=src, field=attr)
                setattr(self, attr, int(v))

    # ---------------------------------------------------------------- constructors
    @classmethod
    def from_projection(cls, P: np.ndarray, **kwargs: Any) -> "Camera":
        """Camera from a (3, 4) projection matrix via RQ decomposition (no distortion)."""
        name = str(kwargs.get("name", "cam"))
        P = _as_array(P, (3, 4), "P", kwargs.get("source"), name)
        M = P[:, :3]
        if abs(np.linalg.det(M)) < 1e-12 * np.abs(M).max() ** 3:
            raise CalibrationError(f"camera '{name}': left 3x3 block is singular", path=kwargs.get("source"), field="P")
        K, R = rq_decomposition(M)
        scale = K[2, 2]
        K = K / scale
        t = np.linalg.solve(K, P[:, 3] / scale)
        return cls(K=K, R=R, t=t, **kwargs)

    @classmethod
    def from_camera_to_world(cls, K: np.ndarray, T_cam_to_world: np.ndarray, **kwargs: Any) -> "Camera":
        """Camera from K and a (3|4, 4) camera-to-world pose (DexYCB extrinsics, H2O cam_pose)."""
        name, src = str(kwargs.get("name", "cam")), kwargs.get("source")
        rows = 4 if np.shape(T_cam_to_world)[:1] == (4,) else 3   # 3x4 or 4x4
        T = _as_array(T_cam_to_world, (rows, 4), "pose", src, name)
        Rcw, tcw = T[:3, :3], T[:3, 3]
        return cls(K=K, R=Rcw.T, t=-Rcw.T @ tcw, **kwargs)

    # ---------------------------------------------------------------- geometry
    @property
    def P(self) -> np.ndarray:
        """Projection matrix (3, 4) = K [R | t] (pinhole part only)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates (3,)."""
        return -self.R.T @ self.t

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def world_to_camera(self, X: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (..., 3) camera-frame points."""
        return np.asarray(X, dtype=np.float64) @ self.R.T + self.t

    def project(self, X: np.ndarray, *, distort: bool = True) -> np.ndarray:
        """(..., 3) world points -> (..., 2) pixels (NaN stays NaN; points behind give mirrored pixels)."""
        xc = self.world_to_camera(X)
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = xc[..., :2] / xc[..., 2:3]
        if distort and self.has_distortion:
            xy = _distort_normalized(xy, self.dist)
        return xy @ self.K[:2, :2].T + self.K[:2, 2]

    def pixel_to_normalized(self, uv: np.ndarray, *, undistort: bool = True) -> np.ndarray:
        """(..., 2) pixels -> (..., 2) undistorted normalised coordinates (K^-1, then undistortion)."""
        uv = np.asarray(uv, dtype=np.float64)
        Kinv = np.linalg.inv(self.K)
        xy = uv @ Kinv[:2, :2].T + Kinv[:2, 2]
        if undistort and self.has_distortion:
            xy = _undistort_normalized(xy, self.dist)
        return xy

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) distorted pixels -> (..., 2) pixels of the ideal pinhole camera with the same K.

        Like ``cv2.undistortPoints(uv, K, dist, P=K)``, iterative, in numpy.
        """
        if not self.has_distortion:
            return np.asarray(uv, dtype=np.float64).copy()
        xy = self.pixel_to_normalized(uv)
        return xy @ self.K[:2, :2].T + self.K[:2, 2]

    def to_dict(self) -> dict:
        """The handvis-multiview ``cameras`` entry for this camera."""
        return {"name": self.name, "width": self.width, "height": self.height, "K": self.K.tolist(),
                "R": self.R.tolist(), "t": self.t.tolist(), "dist": self.dist.tolist()}
