"""Reprojection error, MPJPE and robust summaries of triangulated hands.

Errors are never weighted: a weighted error can be lowered by down-weighting the
views where it is large. What to compare against is a real choice, so every
variant is a separate function:

* against the input detections, over all views that have a detection (no GT needed);
* against ground-truth 2D over all views, and split by ground-truth visibility;
* MPJPE against ground-truth 3D.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from handvis._check import check_array
from handvis.errors import ShapeError

__all__ = ["reprojection_error", "project_points", "pixel_distance", "mpjpe", "summarize", "summarize_per_joint",
           "split_by_visibility"]


def project_points(points_3d: Any, projections: Any) -> np.ndarray:
    """World points (..., J, 3) -> pixels (..., V, J, 2) with pinhole projections (V, 3, 4) or
    per-frame projections (..., V, 3, 4). (A CameraRig, which also applies distortion:
    :meth:`CameraRig.project`.)"""
    X = check_array(points_3d, ("...", "J", 3), field="points_3d")
    P = check_array(projections, ("...", "V", 3, 4), field="projections")
    Xh = np.concatenate([X, np.ones(X.shape[:-1] + (1,))], axis=-1)             # (..., J, 4)
    uvw = np.einsum("...vrk,...jk->...vjr", P, Xh)
    with np.errstate(divide="ignore", invalid="ignore"):
        return uvw[..., :2] / uvw[..., 2:3]


def pixel_distance(projected: Any, points_2d: Any) -> np.ndarray:
    """Pixel distance (..., V, J) between projected points and points_2d, both (..., V, J, 2);
    NaN where either is missing (so nan-aware statistics skip it)."""
    pts = check_array(points_2d, ("...", "V", "J", 2), field="points_2d")
    proj = np.asarray(projected, dtype=np.float64)
    try:
        return np.linalg.norm(proj - pts, axis=-1)
    except ValueError:
        raise ShapeError(f"points_3d projects to {proj.shape}, which does not match points_2d {pts.shape}",
                         field="points_2d") from None


def reprojection_error(points_3d: Any, points_2d: Any, projections: Any) -> np.ndarray:
    """Pixel distance (..., V, J) between the projection of points_3d (..., J, 3) by projections
    (V, 3, 4) or (..., V, 3, 4) and points_2d (..., V, J, 2). NaN where either is missing."""
    return pixel_distance(project_points(points_3d, projections), points_2d)


def mpjpe(points_3d: Any, gt_joints_3d: Any, *, scale: float = 1.0, root: int | None = None) -> np.ndarray:
    """Per-joint Euclidean error (..., J) times ``scale`` (1000 for m -> mm); NaN where missing.

    ``root`` (e.g. 0 = wrist) subtracts that joint from both before comparing (root-aligned).
    """
    X = check_array(points_3d, ("...", "J", 3), field="points_3d")
    G = check_array(gt_joints_3d, X.shape, field="gt_joints_3d")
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
    g = check_array(gt_visibility, e.shape, field="gt_visibility")
    vis = np.where(g >= 0.5, e, np.nan)
    occ = np.where(g < 0.5, e, np.nan)  # NaN >= / < comparisons are False: unknown is in neither
    return vis, occ
