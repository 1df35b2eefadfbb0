"""Pinhole cameras with OpenCV distortion, and a rig of them that can triangulate.

Convention (the handvis-multiview one): world-to-camera ``x_cam = R @ X + t``,
``pixel = K @ distort(x_cam / z)``, distortion = OpenCV k1 k2 p1 p2 k3 applied in
normalised coordinates exactly as ``cv2.projectPoints`` does. Units are whatever
the calibration uses (metres for handvis files, millimetres for aniposelib ones).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from handvis.errors import CalibrationError

__all__ = ["Camera", "CameraRig", "rodrigues", "rq_decomposition"]


def _as_array(value: Any, shape: tuple[int, ...], name: str, source: str | None, cam: str) -> np.ndarray:
    """Float64 copy of ``value`` with exactly ``shape`` and only finite entries, else CalibrationError."""
    where = f"camera '{cam}'"
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{where}: not numeric ({exc})", path=source, field=name) from None
    if arr.shape != shape:
        if arr.size == int(np.prod(shape)) and name in ("t", "translation", "dist", "distortions"):
            arr = arr.reshape(shape)  # (3,1) translations and (1,5) distortions are common
        else:
            raise CalibrationError(f"{where}: expected shape {shape}, got {arr.shape}", path=source, field=name)
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{where}: contains NaN or inf", path=source, field=name)
    return arr


def rodrigues(rvec: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) from a Rodrigues (axis * angle) vector (3,), as cv2.Rodrigues."""
    rvec = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(rvec))
    if theta < 1e-15:
        return np.eye(3)
    k = rvec / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * (kx @ kx)


def rq_decomposition(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a (3, 3) matrix into upper-triangular K (positive diagonal) and rotation R, M = K @ R."""
    # RQ via QR of the row/column-reversed transpose.
    flip = np.eye(3)[::-1]
    q, r = np.linalg.qr((flip @ M).T)
    K = flip @ r.T @ flip
    R = flip @ q.T
    signs = np.diag(np.sign(np.where(np.diag(K) == 0, 1.0, np.diag(K))))
    K, R = K @ signs, signs @ R
    if np.linalg.det(R) < 0:  # P is only defined up to scale: absorb -1 so that R is a rotation
        R = -R
        K = -K
    return K, R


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
        self.dist = np.zeros(5) if self.dist is None else _as_array(
            np.pad(np.ravel(np.asarray(self.dist, dtype=float)), (0, max(0, 5 - np.size(self.dist)))),
            (5,), "dist", src, nm)
        if abs(self.K[2, 2]) < 1e-12 or self.K[0, 0] == 0 or self.K[1, 1] == 0:
            raise CalibrationError(f"camera '{nm}': K must have non-zero fx, fy and K[2,2]", path=src, field="K")
        self.K = self.K / self.K[2, 2]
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
        T = np.asarray(T_cam_to_world, dtype=np.float64)
        if T.shape not in ((3, 4), (4, 4)):
            raise CalibrationError(f"camera '{name}': pose must be 3x4 or 4x4, got {T.shape}", path=src, field="pose")
        Rcw = _as_array(T[:3, :3], (3, 3), "pose", src, name)
        tcw = _as_array(T[:3, 3], (3,), "pose", src, name)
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


class CameraRig:
    """An ordered set of cameras (V of them) that can project and triangulate, like aniposelib's CameraGroup."""

    def __init__(self, cameras: Sequence[Camera]):
        cameras = list(cameras)
        if not cameras:
            raise CalibrationError("a camera rig needs at least one camera", field="cameras")
        for c in cameras:
            if not isinstance(c, Camera):
                raise CalibrationError(f"expected Camera objects, got {type(c).__name__}", field="cameras")
        self.cameras = cameras

    def __len__(self) -> int:
        return len(self.cameras)

    def __getitem__(self, i: int) -> Camera:
        return self.cameras[i]

    def __iter__(self):
        return iter(self.cameras)

    def __repr__(self) -> str:
        return f"CameraRig({[c.name for c in self.cameras]})"

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def has_distortion(self) -> bool:
        return any(c.has_distortion for c in self.cameras)

    def subset(self, indices: Iterable[int]) -> "CameraRig":
        return CameraRig([self.cameras[i] for i in indices])

    # ---------------------------------------------------------------- constructors
    @classmethod
    def from_matrices(cls, K: np.ndarray, R: np.ndarray, t: np.ndarray, dist: np.ndarray | None = None,
                      *, names: Sequence[str] | None = None, sizes: Sequence[tuple[int, int]] | None = None,
                      source: str | None = None) -> "CameraRig":
        """Rig from stacked K (V,3,3), R (V,3,3), t (V,3), optional dist (V,5) and sizes [(w, h)]."""
        K, R, t = np.asarray(K, float), np.asarray(R, float), np.asarray(t, float)
        if K.ndim != 3 or R.shape[:1] != K.shape[:1] or t.shape[:1] != K.shape[:1]:
            raise CalibrationError(f"K, R, t must stack V cameras: got K {K.shape}, R {R.shape}, t {t.shape}",
                                   path=source, field="K/R/t")
        V = K.shape[0]
        if dist is not None and np.shape(dist)[:1] != (V,):
            raise CalibrationError(f"dist must be (V, 5) with V={V}, got {np.shape(dist)}", path=source, field="dist")
        cams = []
        for v in range(V):
            w, h = (sizes[v] if sizes is not None else (None, None))
            cams.append(Camera(K[v], R[v], t[v], None if dist is None else dist[v], width=w, height=h,
                               name=names[v] if names else f"cam{v}", source=source))
        return cls(cams)

    @classmethod
    def from_projections(cls, P: np.ndarray, *, names: Sequence[str] | None = None,
                         source: str | None = None) -> "CameraRig":
        """Rig from (V, 3, 4) projection matrices (RQ decomposition of each)."""
        P = np.asarray(P, dtype=np.float64)
        if P.ndim != 3 or P.shape[1:] != (3, 4):
            raise CalibrationError(f"projections must be (V, 3, 4), got {P.shape}", path=source, field="P")
        return cls([Camera.from_projection(P[v], name=names[v] if names else f"cam{v}", source=source)
                    for v in range(P.shape[0])])

    @classmethod
    def from_aniposelib_toml(cls, path: str | Path) -> "CameraRig":
        """Rig from an aniposelib/anipose calibration TOML (Rodrigues rotation, translation, matrix, ...).

        Cameras come in aniposelib's order (table names sorted as strings); ``[c.name for c in rig]``
        lists them.
        """
        try:
            import tomllib
        except ImportError:  # Python 3.10
            import tomli as tomllib  # type: ignore[no-redef]

        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except OSError as exc:
            raise CalibrationError(f"cannot read ({exc.strerror})", path=path) from None
        except tomllib.TOMLDecodeError as exc:
            raise CalibrationError(f"not valid TOML ({exc})", path=path) from None
        cams = []
        # Camera order = aniposelib's (CameraGroup.load sorts the table names as strings: cam_0, cam_1,
        # cam_10, cam_11, cam_2, ...), so 2D arrays made for aniposelib line up view by view.
        for key in sorted(k for k in data if k.startswith("cam_")):
            entry = data[key]
            name = str(entry.get("name", key))
            for fld in ("matrix", "rotation", "translation"):
                if fld not in entry:
                    raise CalibrationError(f"camera '{name}' has no '{fld}'", path=path, field=f"{key}.{fld}")
            rvec = _as_array(entry["rotation"], (3,), f"{key}.rotation", str(path), name)
            size = entry.get("size", (None, None))
            cams.append(Camera(K=_as_array(entry["matrix"], (3, 3), f"{key}.matrix", str(path), name),
                               R=rodrigues(rvec),
                               t=_as_array(entry["translation"], (3,), f"{key}.translation", str(path), name),
                               dist=entry.get("distortions"), width=size[0], height=size[1], name=name,
                               source=str(path)))
        if not cams:
            raise CalibrationError("no [cam_*] tables found", path=path)
        return cls(cams)

    @classmethod
    def from_scene_json(cls, path: str | Path) -> "CameraRig":
        """Rig from the ``cameras`` list of a handvis-multiview ``scene.json``."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise CalibrationError(f"cannot read ({exc.strerror})", path=path) from None
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"not valid JSON ({exc})", path=path) from None
        return cls.from_dicts(data.get("cameras") if isinstance(data, dict) else None, source=str(path))

    @classmethod
    def from_dicts(cls, entries: Any, *, source: str | None = None) -> "CameraRig":
        """Rig from a list of {"name", "K", "R", "t", "dist", "width", "height"} dicts."""
        if not isinstance(entries, list) or not entries:
            raise CalibrationError("'cameras' must be a non-empty list", path=source, field="cameras")
        cams = []
        for i, e in enumerate(entries):
            if not isinstance(e, dict):
                raise CalibrationError("each camera must be an object", path=source, field=f"cameras[{i}]")
            name = str(e.get("name", f"cam{i}"))
            for fld in ("K", "R", "t"):
                if e.get(fld) is None:
                    raise CalibrationError(f"camera '{name}' has no '{fld}'", path=source, field=f"cameras[{i}].{fld}")
            cams.append(Camera(e["K"], e["R"], e["t"], e.get("dist"), width=e.get("width"), height=e.get("height"),
                               name=name, source=source))
        return cls(cams)

    # ---------------------------------------------------------------- geometry
    def projections(self) -> np.ndarray:
        """(V, 3, 4) pinhole projection matrices."""
        return np.stack([c.P for c in self.cameras])

    def centers(self) -> np.ndarray:
        """(V, 3) camera centres in world coordinates."""
        return np.stack([c.center for c in self.cameras])

    def convergence_point(self) -> np.ndarray:
        """(3,) world point closest (least squares) to all optical axes: where the rig looks."""
        C = self.centers()
        D = np.stack([c.R[2] for c in self.cameras])
        proj = np.eye(3)[None] - D[:, :, None] * D[:, None, :]
        A, b = proj.sum(0), np.einsum("vij,vj->i", proj, C)
        if len(self) < 2 or abs(np.linalg.det(A)) < 1e-12 * max(1.0, np.abs(A).max()) ** 3:
            return C.mean(0) + D.mean(0)  # parallel axes: one unit in front of the rig
        return np.linalg.solve(A, b)

    def project(self, X: np.ndarray, *, distort: bool = True) -> np.ndarray:
        """World points (..., J, 3) -> pixels (..., V, J, 2), with each camera's distortion."""
        X = np.asarray(X, dtype=np.float64)
        return np.stack([c.project(X, distort=distort) for c in self.cameras], axis=-3)

    def depths(self, X: np.ndarray) -> np.ndarray:
        """World points (..., J, 3) -> camera-frame depths (..., V, J)."""
        X = np.asarray(X, dtype=np.float64)
        return np.stack([c.world_to_camera(X)[..., 2] for c in self.cameras], axis=-2)

    def undistort_points(self, points_2d: np.ndarray) -> np.ndarray:
        """Distorted pixels (..., V, J, 2) -> ideal-pinhole pixels (..., V, J, 2) (same K)."""
        pts = np.asarray(points_2d, dtype=np.float64)
        if pts.ndim < 3 or pts.shape[-3] != len(self) or pts.shape[-1] != 2:
            from handvis.errors import ShapeError
            raise ShapeError(f"points_2d must be (..., V={len(self)}, J, 2), got {pts.shape}", field="points_2d")
        if not self.has_distortion:
            return pts.copy()
        out = np.empty_like(pts)
        for v, c in enumerate(self.cameras):
            out[..., v, :, :] = c.undistort_points(pts[..., v, :, :])
        return out

    def triangulate(self, points_2d: np.ndarray, weights: np.ndarray | None = None, **kwargs: Any):
        """Weighted DLT of distorted pixels (..., V, J, 2); see :func:`handvis.triangulation.triangulate`."""
        from handvis.triangulation.dlt import triangulate

        return triangulate(points_2d, self, weights, **kwargs)

    def reprojection_error(self, points_3d: np.ndarray, points_2d: np.ndarray) -> np.ndarray:
        """Pixel distance (..., V, J) between projected points_3d (..., J, 3) and points_2d (..., V, J, 2)."""
        from handvis.triangulation.errors_stats import reprojection_error

        return reprojection_error(points_3d, points_2d, self)

    def to_dicts(self) -> list[dict]:
        return [c.to_dict() for c in self.cameras]
