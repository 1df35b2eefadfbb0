"""A rig of calibrated cameras (V of them) that can project and triangulate.

The camera itself (convention, distortion) is :class:`handvis.camera.Camera`; it is
re-exported here because ``handvis.triangulation.Camera`` is public API.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from handvis.camera import Camera, _as_array
from handvis.errors import CalibrationError
from handvis.geometry import rodrigues, rq_decomposition

__all__ = ["Camera", "CameraRig", "rodrigues", "rq_decomposition"]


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
        from handvis._compat import tomllib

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
