"""The body in 3D from MediaPipe Pose landmarks of every view, with its sides made consistent.

MediaPipe Pose names the person's left and right, but in some views (from behind, arms
crossed) it swaps them. Per frame, every combination of "this view is swapped" is tried and the
one with the lowest median reprojection error is kept (geometry, not labels). Which of the two
mirror-image solutions is the person's left is then decided by anatomy in 3D: with ``up`` from
the hips to the shoulders and ``right`` from the left to the right shoulder, the nose must be
in front, i.e. along ``up x right``.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from itertools import product

import numpy as np

from handvis.triangulation.dlt import triangulate
from handvis.triangulation.errors_stats import project_points

__all__ = ["Body3D", "triangulate_body", "SWAP"]

# MediaPipe Pose: index of the mirror landmark (nose 0 stays; eyes, ears, mouth, arms, legs swap)
SWAP = np.arange(33)
for _a, _b in [(1, 4), (2, 5), (3, 6), (7, 8), (9, 10), (11, 12), (13, 14), (15, 16), (17, 18), (19, 20),
               (21, 22), (23, 24), (25, 26), (27, 28), (29, 30), (31, 32)]:
    SWAP[_a], SWAP[_b] = _b, _a
NOSE, L_SHOULDER, R_SHOULDER, L_HIP, R_HIP = 0, 11, 12, 23, 24


@dataclass
class Body3D:
    """points_3d (F, 33, 3) body landmarks (NaN where < 2 views); valid (F, 33); swapped (F, V)
    True where that view's left/right labels were swapped to agree with the others and with
    anatomy; points_2d (F, V, 33, 2) the side-corrected 2D landmarks (undistorted px);
    weights (F, V, 33) the visibilities used; forearm (float) median elbow-wrist length
    (calibration units), the scale for distances between hands and wrists."""

    points_3d: np.ndarray
    valid: np.ndarray
    swapped: np.ndarray
    points_2d: np.ndarray
    weights: np.ndarray
    forearm: float

    def wrist(self, side: str) -> np.ndarray:
        """(F, 3) the body's wrist of that side (NaN where unknown)."""
        j = 15 if side == "left" else 16
        return np.where(self.valid[:, j, None], self.points_3d[:, j], np.nan)


def triangulate_body(points_2d: np.ndarray, weights: np.ndarray, projections: np.ndarray, *,
                     min_weight: float = 0.5) -> Body3D:
    """points_2d (F, V, 33, 2) undistorted px (NaN = no body), weights (F, V, 33) visibility."""
    F, V = points_2d.shape[:2]
    P = np.asarray(projections, float)
    w = np.where(weights >= min_weight, weights, 0.0)
    # every swap pattern with view 0 as is (a global swap is decided by anatomy below)
    patterns = np.array([(0,) + p for p in product((0, 1), repeat=V - 1)], bool)       # (S, V)
    S = len(patterns)
    pts_s = np.where(patterns[None, :, :, None, None], points_2d[:, None][:, :, :, SWAP], points_2d[:, None])
    w_s = np.where(patterns[None, :, :, None], w[:, None][:, :, :, SWAP], w[:, None])   # (F, S, V, 33)
    res = triangulate(pts_s, P, w_s, min_views=2)
    err = np.linalg.norm(project_points(res.points_3d, P) - pts_s, axis=-1)              # (F, S, V, 33)
    used = (w_s > 0) & res.valid[:, :, None, :]
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # a frame with no body in two views: NaN, handled below
        cost = np.nanmedian(np.where(used, err, np.nan).reshape(F, S, -1), axis=-1)
    # fewer swaps win ties (and frames with no information keep the labels)
    cost = np.where(np.isfinite(cost), cost, np.inf) + 1e-6 * patterns.sum(1)[None]
    best = np.argmin(cost, axis=1)
    swapped = patterns[best]                                                             # (F, V)
    X = res.points_3d[np.arange(F), best]
    valid = res.valid[np.arange(F), best]
    pts_b = pts_s[np.arange(F), best]
    w_b = w_s[np.arange(F), best]
    # anatomy: is the nose in front of the body for these labels? If not, every view is swapped.
    up = (X[:, L_SHOULDER] + X[:, R_SHOULDER]) / 2 - (X[:, L_HIP] + X[:, R_HIP]) / 2
    right = X[:, R_SHOULDER] - X[:, L_SHOULDER]
    front = np.cross(up, right)
    nose = X[:, NOSE] - (X[:, L_SHOULDER] + X[:, R_SHOULDER]) / 2
    facing = np.einsum("fk,fk->f", front, nose)
    known = np.isfinite(facing)
    # one decision for the whole sequence where most frames agree, per frame otherwise
    flip = facing < 0
    if known.any() and (flip[known].mean() > 0.8 or flip[known].mean() < 0.2):
        flip = np.full(F, flip[known].mean() > 0.5)
    X = np.where(flip[:, None, None], X[:, SWAP], X)
    valid = np.where(flip[:, None], valid[:, SWAP], valid)
    pts_b = np.where(flip[:, None, None, None], pts_b[:, :, SWAP], pts_b)
    w_b = np.where(flip[:, None, None], w_b[:, :, SWAP], w_b)
    swapped = swapped ^ flip[:, None]
    fore = np.concatenate([np.linalg.norm(X[:, 15] - X[:, 13], axis=-1), np.linalg.norm(X[:, 16] - X[:, 14], axis=-1)])
    fore = fore[np.isfinite(fore)]
    forearm = float(np.median(fore)) if fore.size else float("nan")
    return Body3D(points_3d=X, valid=valid, swapped=swapped, points_2d=pts_b, weights=w_b, forearm=forearm)
