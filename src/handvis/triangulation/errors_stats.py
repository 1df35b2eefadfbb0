"""Reprojection error, MPJPE and robust summaries of triangulated hands.

Errors are never weighted: a weighted error can be lowered by down-weighting the
views where it is large. What to compare against is a real choice (see the
triangulation reference, section 6), so every variant is a separate function:

* against the input detections, over all views that have a detection (no GT needed);
* against ground-truth 2D over all views, and split by ground-truth visibility;
* MPJPE against ground-truth 3D.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from handvis.errors import ShapeError

__all__ = ["reprojection_error", "project_points", "mpjpe", "summarize", "summarize_per_joint",
           "split_by_visibility"]


def project_points(points_3d: Any, cameras_or_projections: Any) -> np.ndarray:
    """World points (..., J, 3) -> pixels (..., V, J, 2) with a CameraRig (distortion applied),
    projections (V, 3, 4), or per-frame projections (..., V, 3, 4)."""
    from handvis.triangulation.cameras import Camera, CameraRig

    X = np.asarray(points_3d, dtype=np.float64)
    if X.ndim < 2 or X.shape[-1] != 3:
        raise ShapeError(f"points_3d must be (..., J, 3), got {X.shape}", field="points_3d")
    cams = cameras_or_projections
    if isinstance(cams, (list, tuple)) and cams and all(isinstance(c, Camera) for c in cams):
        cams = CameraRig(cams)
    if isinstance(cams, CameraRig):
        return cams.project(X)
    P = np.asarray(cams, dtype=np.float64)
    if P.ndim < 3 or P.shape[-2:] != (3, 4):
        raise ShapeError(f"projections must be (V, 3, 4) or (..., V, 3, 4), got {P.shape}", field="projections")
    Xh = np.concatenate([X, np.ones(X.shape[:-1] + (1,))], axis=-1)             # (..., J, 4)
    uvw = np.einsum("...vrk,...jk->...vjr", P, Xh)
    with np.errstate(divide="ignore", invalid="ignore"):
        return uvw[..., :2] / uvw[..., 2:3]


def reprojection_error(points_3d: Any, points_2d: Any, cameras_or_projections: Any) -> np.ndarray:
    """Pixel distance (..., V, J) between the projection of points_3d (..., J, 3) and points_2d
    (..., V, J, 2). NaN where either is missing (so nan-aware statistics skip it)."""
    pts = np.asarray(points_2d, dtype=np.float64)
    proj = project_points(points_3d, cameras_or_projections)
    try:
        return np.linalg.norm(proj - pts, axis=-1)
    except ValueError:
        raise ShapeError(f"points_3d {np.shape(points_3d)} projects to {proj.shape}, which does not match "
                         f"points_2d {pts.shape}", field="points_2d") from None


def mpjpe(points_3d: Any, gt_joints_3d: Any, *, scale: float = 1.0, root: int | None = None) -> np.ndarray:
    """Per-joint Euclidean error (..., J) times ``scale`` (1000 for m -> mm); NaN where missing.

    ``root`` (e.g. 0 = wrist) subtracts that joint from both before comparing (root-aligned).
    """
    X = np.asarray(points_3d, dtype=np.float64)
    G = np.asarray(gt_joints_3d, dtype=np.float64)
    if X.shape != G.shape:
        raise ShapeError(f"points_3d {X.shape} and gt_joints_3d {G.shape} differ", field="gt_joints_3d")
    if root is not None:
        X = X - X[..., root:root + 1, :]
        G = G - G[..., root:root + 1, :]
    return np.linalg.norm(X - G, axis=-1) * scale


def summarize(values: Any) -> dict[str, float]:
    """median, mean, IQR (q75 - q25), q25, q75 and count of the finite entries of ``values``."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        nan = float("nan")
        return {"median": nan, "mean": nan, "iqr": nan, "q25": nan, "q75": nan, "n": 0}
    q25, med, q75 = np.percentile(v, [25, 50, 75])
    return {"median": float(med), "mean": float(v.mean()), "iqr": float(q75 - q25), "q25": float(q25),
            "q75": float(q75), "n": int(v.size)}


def summarize_per_joint(errors: Any, joint_axis: int = -1) -> list[dict[str, float]]:
    """:func:`summarize` for each joint (one dict per index along ``joint_axis``)."""
    e = np.moveaxis(np.asarray(errors, dtype=np.float64), joint_axis, -1)
    return [summarize(e[..., j]) for j in range(e.shape[-1])]


def split_by_visibility(errors: Any, gt_visibility: Any) -> tuple[np.ndarray, np.ndarray]:
    """(visible, occluded) copies of ``errors`` (..., V, J) with the other class set to NaN.

    gt_visibility (..., V, J): 1 visible, 0 occluded/outside, NaN unknown (in neither)."""
    e = np.asarray(errors, dtype=np.float64)
    g = np.asarray(gt_visibility, dtype=np.float64)
    if e.shape != g.shape:
        raise ShapeError(f"errors {e.shape} and gt_visibility {g.shape} differ", field="gt_visibility")
    vis = np.where(g >= 0.5, e, np.nan)
    occ = np.where(g < 0.5, e, np.nan)  # NaN >= / < comparisons are False: unknown is in neither
    return vis, occ
