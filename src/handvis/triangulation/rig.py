"""A rig of calibrated cameras (V of them) that can project and triangulate, and the camera-aware API.

The array layer (:mod:`~handvis.triangulation.dlt`, :mod:`~handvis.triangulation.robust`,
:mod:`~handvis.triangulation.errors_stats`) takes pinhole pixels and (V, 3, 4) projections
only. This module sits above it, like aniposelib's CameraGroup: :class:`CameraRig` owns
``triangulate`` / ``reprojection_error`` (undistorting, or applying distortion, first), and
:func:`prepare_projections` is the one place that turns "a CameraRig, a list of Cameras or
projection arrays" into arrays; the public functions ``triangulate``, ``triangulate_ransac``,
``triangulate_irls``, ``reprojection_error`` and ``project_points`` below accept all three.

The camera itself (convention, distortion) is :class:`handvis.triangulation.camera.Camera`; it is
re-exported here because ``handvis.triangulation.Camera`` is public API.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from handvis._check import check_array, check_bool
from handvis.triangulation.camera import Camera
from handvis.errors import CalibrationError, ShapeError
from handvis.geometry import rodrigues, rq_decomposition
from handvis.triangulation import dlt, errors_stats, robust
from handvis.triangulation.calibration_formats import load_file, toml_cameras

__all__ = ["Camera", "CameraRig", "rodrigues", "rq_decomposition", "prepare_projections", "triangulate",
           "triangulate_ransac", "triangulate_irls", "reprojection_error", "project_points"]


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
        K = check_array(K, ("V", 3, 3), field="K", path=source, error=CalibrationError)
        V = K.shape[0]
        R = check_array(R, (V, 3, 3), field="R", path=source, error=CalibrationError)
        t = check_array(t, (V, 3), field="t", path=source, error=CalibrationError, reshape=True)
        if dist is not None:
            dist = check_array(dist, (V, None), field="dist", path=source, error=CalibrationError)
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
        P = check_array(P, ("V", 3, 4), field="P", path=source, error=CalibrationError)
        return cls([Camera.from_projection(P[v], name=names[v] if names else f"cam{v}", source=source)
                    for v in range(P.shape[0])])

    @classmethod
    def from_aniposelib_toml(cls, path: str | Path) -> "CameraRig":
        """Rig from an aniposelib/anipose calibration TOML (Rodrigues rotation, translation, matrix, ...).

        Cameras come in aniposelib's order (table names sorted as strings); ``[c.name for c in rig]``
        lists them. The same reader as ``handvis.triangulation.calibration.read_toml``.
        """
        return cls(toml_cameras(path))

    @classmethod
    def from_scene_json(cls, path: str | Path) -> "CameraRig":
        """Rig from the ``cameras`` list of a handvis-multiview ``scene.json``."""
        data = load_file(path, "json")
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
        X = check_array(X, ("...", "J", 3), field="points_3d")
        return np.stack([c.project(X, distort=distort) for c in self.cameras], axis=-3)

    def depths(self, X: np.ndarray) -> np.ndarray:
        """World points (..., J, 3) -> camera-frame depths (..., V, J)."""
        X = check_array(X, ("...", "J", 3), field="points_3d")
        return np.stack([c.world_to_camera(X)[..., 2] for c in self.cameras], axis=-2)

    def check_points(self, points_2d: Any) -> np.ndarray:
        """points_2d (..., V, J, 2) as float64 with V = len(self), else ShapeError."""
        pts = check_array(points_2d, ("...", "V", "J", 2), field="points_2d")
        if pts.shape[-3] != len(self):
            raise ShapeError(f"points_2d has V={pts.shape[-3]} views (shape {pts.shape}) "
                             f"but the rig has {len(self)} cameras", field="points_2d")
        return pts

    def undistort_points(self, points_2d: np.ndarray) -> np.ndarray:
        """Distorted pixels (..., V, J, 2) -> ideal-pinhole pixels (..., V, J, 2) (same K)."""
        pts = self.check_points(points_2d)
        if not self.has_distortion:
            return pts.copy()
        out = np.empty_like(pts)
        for v, c in enumerate(self.cameras):
            out[..., v, :, :] = c.undistort_points(pts[..., v, :, :])
        return out

    def triangulate(self, points_2d: np.ndarray, weights: np.ndarray | None = None, *, undistort: bool = True,
                    **kwargs: Any) -> dlt.TriangulationResult:
        """Weighted DLT of distorted pixels (..., V, J, 2); options of :func:`handvis.triangulation.dlt.triangulate`."""
        return triangulate(points_2d, self, weights, undistort=undistort, **kwargs)

    def triangulate_ransac(self, points_2d: np.ndarray, weights: np.ndarray | None = None,
                           **kwargs: Any) -> tuple[dlt.TriangulationResult, np.ndarray]:
        """RANSAC over view pairs of distorted pixels; see :func:`handvis.triangulation.robust.triangulate_ransac`."""
        return triangulate_ransac(points_2d, self, weights, **kwargs)

    def reprojection_error(self, points_3d: np.ndarray, points_2d: np.ndarray) -> np.ndarray:
        """Pixel distance (..., V, J) between projected points_3d (..., J, 3) and points_2d (..., V, J, 2)."""
        return errors_stats.pixel_distance(self.project(points_3d), points_2d)

    def to_dicts(self) -> list[dict]:
        return [c.to_dict() for c in self.cameras]


# ---------------------------------------------------------------------------- camera-aware functions
def _as_rig(cameras_or_projections: Any) -> CameraRig | None:
    """The rig for a CameraRig or a non-empty list of Cameras; None for anything else (arrays)."""
    obj = cameras_or_projections
    if isinstance(obj, (list, tuple)) and obj and all(isinstance(c, Camera) for c in obj):
        return CameraRig(obj)
    return obj if isinstance(obj, CameraRig) else None


def prepare_projections(cameras_or_projections: Any, points_2d: Any, *, undistort: bool = True
                        ) -> tuple[Any, np.ndarray]:
    """(projections, pinhole points) for a CameraRig / list of Cameras / (V,3,4) / (..., V,3,4) projections.

    A rig gives its (V, 3, 4) projections and the points undistorted with its distortion
    (``undistort=True``); arrays are returned as given (the array layer checks them).
    """
    undistort = check_bool(undistort, "undistort")
    rig = _as_rig(cameras_or_projections)
    if rig is None:
        return cameras_or_projections, dlt._as_points(points_2d)
    pts = rig.check_points(points_2d)
    if undistort and rig.has_distortion:
        pts = rig.undistort_points(pts)
    return rig.projections(), pts


def triangulate(points_2d: Any, cameras_or_projections: Any, weights: Any = None, *, undistort: bool = True,
                **kwargs: Any) -> dlt.TriangulationResult:
    """Weighted DLT of points_2d (..., V, J, 2) seen by a CameraRig (points are undistorted with its
    distortion), a list of Cameras, projections (V, 3, 4) or per-frame projections (..., V, 3, 4).
    weights (..., V, J) or (..., V). Options and result: :func:`handvis.triangulation.dlt.triangulate`."""
    P, pts = prepare_projections(cameras_or_projections, points_2d, undistort=undistort)
    return dlt.triangulate(pts, P, weights, **kwargs)


def triangulate_ransac(points_2d: Any, cameras_or_projections: Any, weights: Any = None, *, undistort: bool = True,
                       **kwargs: Any) -> tuple[dlt.TriangulationResult, np.ndarray]:
    """:func:`handvis.triangulation.robust.triangulate_ransac` for a rig, Cameras or projections."""
    P, pts = prepare_projections(cameras_or_projections, points_2d, undistort=undistort)
    return robust.triangulate_ransac(pts, P, weights, **kwargs)


def triangulate_irls(points_2d: Any, cameras_or_projections: Any, weights: Any = None, *, undistort: bool = True,
                     **kwargs: Any) -> dlt.TriangulationResult:
    """:func:`handvis.triangulation.robust.triangulate_irls` for a rig, Cameras or projections."""
    P, pts = prepare_projections(cameras_or_projections, points_2d, undistort=undistort)
    return robust.triangulate_irls(pts, P, weights, **kwargs)


def project_points(points_3d: Any, cameras_or_projections: Any) -> np.ndarray:
    """World points (..., J, 3) -> pixels (..., V, J, 2) with a CameraRig or Cameras (distortion
    applied), projections (V, 3, 4) or per-frame projections (..., V, 3, 4)."""
    rig = _as_rig(cameras_or_projections)
    return rig.project(points_3d) if rig is not None else errors_stats.project_points(points_3d,
                                                                                      cameras_or_projections)


def reprojection_error(points_3d: Any, points_2d: Any, cameras_or_projections: Any) -> np.ndarray:
    """Pixel distance (..., V, J) between the projection of points_3d (..., J, 3) and points_2d
    (..., V, J, 2), with a rig's distortion applied. NaN where either is missing."""
    return errors_stats.pixel_distance(project_points(points_3d, cameras_or_projections), points_2d)
