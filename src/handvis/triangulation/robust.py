"""Robust triangulation: RANSAC over view pairs and iteratively reweighted DLT.

Both use the visibility (or any per-view/joint weight) as a prior rather than a
hard gate: in RANSAC it decides which view pairs are tried first and how much each
inlier counts; in IRLS it multiplies the robust weight of each view. Arrays only:
pinhole pixels and (V, 3, 4) projections (the CameraRig versions, which undistort
first, are :meth:`CameraRig.triangulate_ransac` and ``handvis.triangulation.triangulate_ransac``).
"""
from __future__ import annotations

from itertools import combinations
from typing import Any

import numpy as np

from handvis._check import check_choice, check_int, check_number
from handvis.triangulation.dlt import (METHODS, TriangulationResult, _as_points, _broadcast_weights, check_options,
                                       check_projections, triangulate)
from handvis.triangulation.errors_stats import project_points

__all__ = ["triangulate_ransac", "triangulate_irls"]


def _prior(points: np.ndarray, weights: Any) -> np.ndarray:
    *batch, V, J, _ = points.shape
    w = _broadcast_weights(weights, tuple(batch), V, J)
    w[~np.all(np.isfinite(points), axis=-1)] = 0.0
    mx = w.max(axis=-2, keepdims=True)
    return np.where(mx > 0, w / np.where(mx > 0, mx, 1.0), 0.0)


def triangulate_ransac(points_2d: Any, projections: Any, weights: Any = None, *,
                       threshold_px: float = 10.0, min_views: int = 2, max_pairs: int = 66, seed: int = 0,
                       method: str = "fast", **kwargs: Any) -> tuple[TriangulationResult, np.ndarray]:
    """RANSAC over view pairs with the weights as a prior; returns (result, inliers (..., V, J) bool).

    Every candidate is the two-view DLT of a view pair (all pairs when C(V,2) <= max_pairs,
    otherwise ``max_pairs`` pairs per joint drawn with probability ~ w_a * w_b). A candidate's
    score is the sum of the prior weights of the views whose reprojection error is below
    ``threshold_px`` (ties: lower mean inlier error). The best candidate's inliers are then
    re-triangulated with the prior weights. Fewer than ``min_views`` inliers -> NaN + flag.
    """
    threshold_px = check_number(threshold_px, "threshold_px", above=0.0)
    max_pairs = check_int(max_pairs, "max_pairs", minimum=1)
    if seed is not None:
        seed = check_int(seed, "seed", minimum=0)
    min_views = check_int(min_views, "min_views", minimum=1)
    method = check_choice(method, METHODS, "method")
    check_options(**kwargs)  # the DLT's own options, named before any work (an unknown one: TypeError)
    pinhole = _as_points(points_2d)
    P = check_projections(projections, pinhole)
    *batch, V, J, _ = pinhole.shape
    prior = _prior(pinhole, weights)
    pairs = np.array(list(combinations(range(V), 2)))
    if len(pairs) == 0:
        res = triangulate(pinhole, P, prior, min_views=min_views, method=method, **kwargs)
        return res, np.zeros(prior.shape, bool)
    if len(pairs) > max_pairs:
        # Gumbel top-k: sample max_pairs distinct pairs per joint with probability ~ w_a * w_b.
        rng = np.random.default_rng(seed)
        pw = prior[..., pairs[:, 0], :] * prior[..., pairs[:, 1], :]              # (..., Q, J)
        with np.errstate(divide="ignore"):
            keys = np.log(pw) + rng.gumbel(size=pw.shape)
        chosen = np.argsort(-keys, axis=-2)[..., :max_pairs, :]                 # (..., K, J)
    else:
        chosen = None

    best_score = np.full(tuple(batch) + (J,), -np.inf)
    best_err = np.full(tuple(batch) + (J,), np.inf)
    best_inl = np.zeros(tuple(batch) + (V, J), bool)
    P_pts = P  # projections used to score; pinhole pixels are compared
    n_cand = len(pairs) if chosen is None else max_pairs
    for k in range(n_cand):  # loop over candidate pairs (<= max_pairs), vectorised over frames and joints
        if chosen is None:
            mask = np.zeros(V, bool)
            mask[pairs[k]] = True
            w_pair = np.broadcast_to(mask[:, None], prior.shape) * (prior > 0)
        else:
            q = chosen[..., k, :]                                                  # (..., J)
            a, b = pairs[q, 0], pairs[q, 1]
            vidx = np.arange(V).reshape((1,) * len(batch) + (V, 1))
            w_pair = ((vidx == a[..., None, :]) | (vidx == b[..., None, :])) & (prior > 0)
        cand = triangulate(pinhole, P_pts, w_pair.astype(float), min_views=2, method=method,
                           min_angle_deg=0.0, max_sv_ratio=np.inf)
        err = np.linalg.norm(project_points(cand.points_3d, P_pts) - pinhole, axis=-1)  # (..., V, J)
        inl = (err < threshold_px) & (prior > 0)
        score = np.where(inl, prior, 0.0).sum(-2)
        mean_err = np.where(inl, err, 0.0).sum(-2) / np.maximum(inl.sum(-2), 1)
        better = np.isfinite(cand.points_3d[..., 0]) & (
            (score > best_score + 1e-12) | ((np.abs(score - best_score) <= 1e-12) & (mean_err < best_err)))
        best_score = np.where(better, score, best_score)
        best_err = np.where(better, mean_err, best_err)
        best_inl = np.where(better[..., None, :], inl, best_inl)
    final = triangulate(pinhole, P_pts, prior * best_inl, min_views=min_views, method=method, **kwargs)
    return final, best_inl


def triangulate_irls(points_2d: Any, projections: Any, weights: Any = None, *, loss: str = "huber",
                     scale_px: float = 5.0, iterations: int = 5, min_views: int = 2, method: str = "fast",
                     **kwargs: Any) -> TriangulationResult:
    """Iteratively reweighted DLT: weights = prior * sqrt(rho'(r)/r) on the pixel residual r.

    The square root is there because DLT rows are multiplied by the weight, so the normal
    equations see its square (see :mod:`handvis.triangulation.dlt`); ``depth_reweight`` is on
    so that the residual being reweighted is the pixel error. loss: "huber" (weight
    min(1, c/r)) or "cauchy" (1 / (1 + (r/c)^2)), c = ``scale_px``.
    """
    loss = check_choice(loss, ("huber", "cauchy"), "loss")
    scale_px = check_number(scale_px, "scale_px", above=0.0)
    iterations = check_int(iterations, "iterations", minimum=0)
    min_views = check_int(min_views, "min_views", minimum=1)
    method = check_choice(method, METHODS, "method")
    check_options(**kwargs)
    pinhole = _as_points(points_2d)
    P = check_projections(projections, pinhole)
    prior = _prior(pinhole, weights)
    kwargs.setdefault("depth_reweight", True)
    res = triangulate(pinhole, P, prior, min_views=min_views, method=method, **kwargs)
    for _ in range(int(iterations)):
        r = np.linalg.norm(project_points(res.points_3d, P) - pinhole, axis=-1)
        r = np.where(np.isfinite(r), r, 0.0)
        if loss == "huber":
            rw = np.minimum(1.0, scale_px / np.maximum(r, 1e-12))
        else:
            rw = 1.0 / (1.0 + (r / scale_px) ** 2)
        new = triangulate(pinhole, P, prior * np.sqrt(rw), min_views=min_views, method=method, **kwargs)
        # Keep the previous estimate where the new one failed (too few views cannot appear here).
        keep = ~np.isfinite(new.points_3d[..., 0]) & np.isfinite(res.points_3d[..., 0])
        if np.any(keep):
            new.points_3d[keep] = res.points_3d[keep]
        res = new
    return res
