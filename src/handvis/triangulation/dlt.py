"""Batched, weighted direct linear transform (DLT) triangulation with diagnostics.

For view v with projection P_v (rows p1, p2, p3) and pixel (u, v) the DLT stacks
the rows ``a1 = u p3 - p1`` and ``a2 = v p3 - p2`` of every view and takes the
homogeneous X minimising ``|A X|`` with ``|X| = 1`` (H&Z 12.2).

How weights enter (one convention, used everywhere in handvis):

* Both rows of view v are multiplied by ``w_v``. In normal-equation form
  ``A^T A = sum_v w_v^2 (a1 a1^T + a2 a2^T)``, i.e. the view's squared residual is
  weighted by ``w_v^2`` (EasyMocap, Pose2Sim, learnable triangulation do the same).
  If your weights are inverse variances, pass ``sqrt(w)`` instead.
* Weights are divided by their maximum over views, per joint: the solution is
  invariant to a global scale of w and nothing underflows. A weight ``<= min_weight``
  (after that division) is set to exactly 0, which is identical to dropping the view.
* Each P_v is first scaled so that its third row is the unit-norm depth row
  (``p3 . [X, 1] = z_v``, sign fixed by det). This removes the arbitrary scale of
  a projection matrix, which would otherwise silently re-weight that view. With it,
  ``a1 . [X, 1] = z_v (u - u_hat)``: the algebraic residual is the pixel error times
  the depth, so far cameras count more than near ones. ``depth_reweight=True``
  re-solves once with rows scaled by ``w_v / z_v(X0)``, which turns the residual into
  the plain (weighted) pixel error.
* Conditioning never changes the meaning of the weights: pixels are shifted by each
  view's principal point and divided by ONE scale shared by all views (this only
  scales A as a whole), and the world is centred on the mean centre of the views
  used by that joint and scaled by their spread (per point, so a dropped view and
  a zero-weight view give the same answer).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from handvis.errors import HandvisError, ShapeError

__all__ = ["TriangulationResult", "triangulate", "prepare_projections", "InvalidWeightsError"]


class InvalidWeightsError(HandvisError, ValueError):
    """Triangulation weights are negative or infinite."""


@dataclass
class TriangulationResult:
    """Output of :func:`triangulate`. ``...`` is the batch shape of the input points.

    points_3d (..., J, 3) world points, NaN where too few views; valid (..., J) True
    when the point is finite, seen by >= min_views views, in front of every used camera
    and not degenerate; num_views (..., J) number of views with non-zero weight;
    too_few_views, behind_camera, degenerate (..., J) flags; sv_ratio (..., J) the
    ratio sigma_4 / sigma_3 of the conditioned, weighted DLT matrix (0 = exact,
    -> 1 = ill-posed); max_angle_deg (..., J) largest angle between used rays.
    """

    points_3d: np.ndarray
    valid: np.ndarray
    num_views: np.ndarray
    too_few_views: np.ndarray
    behind_camera: np.ndarray
    degenerate: np.ndarray
    sv_ratio: np.ndarray
    max_angle_deg: np.ndarray

    def __len__(self) -> int:
        return len(self.points_3d)


def _as_points(points_2d: Any) -> np.ndarray:
    try:
        pts = np.asarray(points_2d, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"points_2d is not a numeric array ({exc})", field="points_2d") from None
    if pts.ndim < 3 or pts.shape[-1] != 2:
        raise ShapeError(f"points_2d must have shape (..., V, J, 2), got {pts.shape}", field="points_2d")
    return pts


def prepare_projections(cameras_or_projections: Any, points_2d: np.ndarray, *, undistort: bool = True
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Resolve a CameraRig / list of Cameras / (V,3,4) / (..., V,3,4) into (projections, pinhole pixels).

    Returns the projections as given (batch dims kept) and the points undistorted when a
    rig with distortion is given.
    """
    from handvis.triangulation.cameras import Camera, CameraRig

    obj = cameras_or_projections
    if isinstance(obj, (list, tuple)) and obj and all(isinstance(c, Camera) for c in obj):
        obj = CameraRig(obj)
    if isinstance(obj, CameraRig):
        if points_2d.shape[-3] != len(obj):
            raise ShapeError(f"points_2d has V={points_2d.shape[-3]} views (shape {points_2d.shape}) "
                             f"but the rig has {len(obj)} cameras", field="points_2d")
        pts = obj.undistort_points(points_2d) if (undistort and obj.has_distortion) else points_2d
        return obj.projections(), pts
    try:
        P = np.asarray(obj, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"projections are not a numeric array ({exc})", field="projections") from None
    if P.ndim < 3 or P.shape[-2:] != (3, 4):
        raise ShapeError(f"projections must be (V, 3, 4) or (..., V, 3, 4), got {P.shape}", field="projections")
    if P.shape[-3] != points_2d.shape[-3]:
        raise ShapeError(f"projections have V={P.shape[-3]} (shape {P.shape}) but points_2d has "
                         f"V={points_2d.shape[-3]} (shape {points_2d.shape})", field="projections")
    if not np.all(np.isfinite(P)):
        from handvis.errors import CalibrationError
        raise CalibrationError("projection matrices contain NaN or inf", field="projections")
    return P, points_2d


def _broadcast_weights(weights: Any, batch: tuple[int, ...], V: int, J: int) -> np.ndarray:
    """Weights (..., V, J) or (..., V) -> (*batch, V, J) float64 (NaN -> 0)."""
    target = batch + (V, J)
    if weights is None:
        return np.ones(target)
    try:
        w = np.asarray(weights, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"weights are not a numeric array ({exc})", field="weights") from None
    nb = len(batch)
    per_joint = None
    if w.ndim == nb + 2 and w.shape[-2:] == (V, J):
        per_joint = True
    elif w.ndim == nb + 1 and w.shape[-1] == V:
        per_joint = False
    elif w.ndim >= 2 and w.shape[-2:] == (V, J):
        per_joint = True
    elif w.ndim >= 1 and w.shape[-1] == V:
        per_joint = False
    if per_joint is None:
        raise ShapeError(f"weights must be (..., V={V}, J={J}) or (..., V={V}); got {w.shape} for points_2d "
                         f"with batch {batch}", field="weights")
    if not per_joint:
        w = w[..., None]
    try:
        w = np.broadcast_to(w, target).copy()
    except ValueError:
        raise ShapeError(f"weights of shape {np.shape(weights)} do not broadcast to points_2d's (..., V, J) = "
                         f"{target}", field="weights") from None
    w[np.isnan(w)] = 0.0
    if np.any(w < 0) or np.any(np.isinf(w)):
        raise InvalidWeightsError("weights must be finite and >= 0", field="weights")
    return w


def _normalize_projections(P: np.ndarray) -> np.ndarray:
    """Scale every P so that p3[:3] is a unit vector and depth in front of the camera is positive."""
    M = P[..., :3]
    sign = np.sign(np.linalg.det(M))
    sign = np.where(sign == 0, 1.0, sign)
    norm = np.linalg.norm(M[..., 2, :], axis=-1)
    if np.any(norm < 1e-300):
        from handvis.errors import CalibrationError
        raise CalibrationError("a projection matrix has a zero third row", field="projections")
    return P * (sign / norm)[..., None, None]


def _centers(Pn: np.ndarray) -> np.ndarray:
    """Camera centres (..., V, 3) of projections (..., V, 3, 4): C = -M^-1 p4."""
    M, p4 = Pn[..., :3], Pn[..., 3]
    with np.errstate(all="ignore"):
        try:
            return -np.linalg.solve(M, p4[..., None])[..., 0]
        except np.linalg.LinAlgError:
            return np.full(Pn.shape[:-1], np.nan)


def _solve_homogeneous(A: np.ndarray, method: str) -> tuple[np.ndarray, np.ndarray]:
    """Null vector (b, 4) of A (b, R, 4) and sigma4/sigma3."""
    if method == "svd":
        if A.shape[1] < 4:
            A = np.concatenate([A, np.zeros((A.shape[0], 4 - A.shape[1], 4))], axis=1)
        _, s, vh = np.linalg.svd(A, full_matrices=False)
        X = vh[:, -1, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = s[:, 3] / s[:, 2]
        return X, ratio
    if method == "eigh":
        M = np.einsum("bri,brj->bij", A, A)
        evals, evecs = np.linalg.eigh(M)
        X = evecs[:, :, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.sqrt(np.clip(evals[:, 0], 0, None) / evals[:, 1])
        return X, ratio
    raise ValueError(f"method must be 'svd' or 'eigh', got {method!r}")


def _solve_chunk(x: np.ndarray, w: np.ndarray, Pn: np.ndarray, C: np.ndarray, pp: np.ndarray, scale: float,
                 method: str, depth_reweight: bool) -> tuple[np.ndarray, np.ndarray]:
    """Solve b points. x (b,V,2) pixels, w (b,V) normalised weights (0 = unused), Pn (b|1,V,3,4),
    C (b|1,V,3) centres, pp (b|1,V,2) principal points. Returns X (b,3) and sv ratio (b,)."""
    b, V = w.shape
    used = w > 0
    # Conditioned rows: shift by the view's principal point, divide by one shared scale.
    xs = (x - pp) / scale                                                       # (b,V,2)
    P1 = Pn.copy()
    P1[..., :2, :] = (Pn[..., :2, :] - pp[..., :, None] * Pn[..., 2:3, :]) / scale
    rows = xs[..., None] * P1[..., 2:3, :] - P1[..., :2, :]                     # (b,V,2,4)
    # World similarity from the used views: X = d * X' + c0.
    n_used = np.maximum(used.sum(1), 1)
    c0 = np.einsum("bv,bvk->bk", used.astype(float), np.broadcast_to(C, (b, V, 3))) / n_used[:, None]
    spread = np.linalg.norm(np.broadcast_to(C, (b, V, 3)) - c0[:, None], axis=-1)
    d = (spread * used).sum(1) / n_used
    d = np.where(np.isfinite(d) & (d > 0), d, 1.0)
    rows_w = np.empty_like(rows)
    rows_w[..., :3] = rows[..., :3] * d[:, None, None, None]
    rows_w[..., 3] = np.einsum("bvrk,bk->bvr", rows[..., :3], c0) + rows[..., 3]
    rows_w[~used] = 0.0  # a missing view has placeholder pixels; make its rows exactly zero

    def solve(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        A = (rows_w * weights[:, :, None, None]).reshape(b, 2 * V, 4)
        Xh, ratio = _solve_homogeneous(A, method)
        with np.errstate(divide="ignore", invalid="ignore"):
            Xp = Xh[:, :3] / Xh[:, 3:4]
            # A point at (numerical) infinity has no Euclidean coordinates.
            Xp[np.abs(Xh[:, 3]) < 1e-12] = np.nan
        return Xp * d[:, None] + c0, ratio

    X, ratio = solve(w)
    if depth_reweight:
        z = np.einsum("bvk,bk->bv", np.broadcast_to(Pn[..., 2, :3], (b, V, 3)), X) + Pn[..., 2, 3]
        ok = np.isfinite(z) & (z > 0)
        w2 = np.where(ok, w / np.where(ok, z, 1.0), w)
        mx = w2.max(1, keepdims=True)
        w2 = np.where(mx > 0, w2 / np.where(mx > 0, mx, 1.0), 0.0)
        redo = np.all(ok | ~used, axis=1)
        X2, ratio2 = solve(w2)
        X = np.where(redo[:, None], X2, X)
        ratio = np.where(redo, ratio2, ratio)
    return X, ratio


def triangulate(points_2d: Any, cameras_or_projections: Any, weights: Any = None, *, min_views: int = 2,
                method: str = "svd", depth_reweight: bool = False, min_weight: float = 1e-6,
                max_sv_ratio: float = 0.5, min_angle_deg: float = 1.0, undistort: bool = True,
                chunk_size: int = 50_000) -> TriangulationResult:
    """Weighted DLT triangulation of many joints in many frames at once.

    points_2d (..., V, J, 2) pixels, NaN = missing (weight 0). cameras_or_projections: a
    CameraRig (points are undistorted with its distortion), a list of Cameras, projections
    (V, 3, 4), or per-frame projections (..., V, 3, 4) broadcastable to the points' batch.
    weights (..., V, J) per view and joint, or (..., V) per view; None = all ones.
    min_views: fewer usable views -> NaN and ``too_few_views``. method: "svd" (SVD of the
    (2V, 4) matrix) or "eigh" (eigenvector of the 4x4 normal matrix; faster, squares the
    condition number). depth_reweight: second pass with rows scaled by w / z_v(X0).
    Points are flagged ``degenerate`` when sv_ratio > max_sv_ratio or the widest angle
    between used rays is below min_angle_deg; ``behind_camera`` when a used camera sees
    the point at depth <= 0. See the module docstring for the weighting convention.
    """
    pts = _as_points(points_2d)
    P, pts = prepare_projections(cameras_or_projections, pts, undistort=undistort)
    *batch, V, J, _ = pts.shape
    batch = tuple(batch)
    if P.ndim > 3:
        try:
            pb = np.broadcast_shapes(P.shape[:-3], batch)
        except ValueError:
            pb = None
        if pb != batch:
            raise ShapeError(f"per-frame projections of shape {P.shape} do not match points_2d of shape "
                             f"{pts.shape} (batch {batch})", field="projections")
    if int(min_views) < 1:
        raise ValueError("min_views must be >= 1")
    w = _broadcast_weights(weights, batch, V, J)
    missing = ~np.all(np.isfinite(pts), axis=-1)
    w[missing] = 0.0
    mx = w.max(axis=-2, keepdims=True)
    w = np.where(mx > 0, w / np.where(mx > 0, mx, 1.0), 0.0)
    w[w <= min_weight] = 0.0
    x = np.where(missing[..., None], 0.0, pts)

    Pn = _normalize_projections(P)
    C = _centers(Pn)                                                            # (..., V, 3)
    pp = np.einsum("...vrk,...vk->...vr", Pn[..., :2, :3], Pn[..., 2, :3])      # principal points
    Mrows = Pn[..., :2, :3]
    scale = float(np.mean(np.linalg.norm(np.cross(Mrows[..., 0, :], Pn[..., 2, :3]), axis=-1)))
    scale = scale if np.isfinite(scale) and scale > 0 else 1.0

    N = int(np.prod(batch)) if batch else 1
    B = N * J
    # Point-major flat layout: point p = (frame n, joint j) with n = p // J.
    x_f = np.moveaxis(x.reshape(N, V, J, 2), 2, 1).reshape(B, V, 2)
    w_f = np.moveaxis(w.reshape(N, V, J), 2, 1).reshape(B, V)
    shared = P.ndim == 3
    if not shared:
        Pn_n = np.broadcast_to(Pn, batch + (V, 3, 4)).reshape(N, V, 3, 4)
        C_n = np.broadcast_to(C, batch + (V, 3)).reshape(N, V, 3)
        pp_n = np.broadcast_to(pp, batch + (V, 2)).reshape(N, V, 2)

    X_f = np.full((B, 3), np.nan)
    ratio_f = np.full(B, np.nan)
    depth_f = np.full((B, V), np.nan)
    angle_f = np.zeros(B)
    step = max(1, int(chunk_size))
    for s in range(0, B, step):
        sl = slice(s, min(B, s + step))
        if shared:
            Pc, Cc, ppc = Pn[None], C[None], pp[None]
        else:
            frames = np.arange(sl.start, sl.stop) // J
            Pc, Cc, ppc = Pn_n[frames], C_n[frames], pp_n[frames]
        Xc, rc = _solve_chunk(x_f[sl], w_f[sl], Pc, Cc, ppc, scale, method, depth_reweight)
        X_f[sl], ratio_f[sl] = Xc, rc
        b = Xc.shape[0]
        depth_f[sl] = np.einsum("bvk,bk->bv", np.broadcast_to(Pc[..., 2, :3], (b, V, 3)), Xc) + \
            np.broadcast_to(Pc[..., 2, 3], (b, V))
        if min_angle_deg > 0 and V > 1:
            rays = Xc[:, None, :] - Cc
            rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
            cos = np.einsum("bvk,buk->bvu", rays, rays)
            used = w_f[sl] > 0
            pair = used[:, :, None] & used[:, None, :]
            cmin = np.where(pair, cos, 1.0).min(axis=(1, 2))
            with np.errstate(invalid="ignore"):
                angle_f[sl] = np.degrees(np.arccos(np.clip(cmin, -1.0, 1.0)))

    used_f = w_f > 0
    num_views = used_f.sum(1)
    too_few = num_views < int(min_views)
    X_f[too_few] = np.nan
    ratio_f[too_few] = np.nan
    behind = np.any(used_f & ~(depth_f > 0), axis=1) & ~too_few
    finite = np.all(np.isfinite(X_f), axis=1)
    degenerate = ~too_few & (~finite | ~(ratio_f <= max_sv_ratio))
    if min_angle_deg > 0:
        degenerate |= ~too_few & (angle_f < min_angle_deg)
    valid = finite & ~too_few & ~behind & ~degenerate

    def back(a: np.ndarray, tail: tuple[int, ...] = ()) -> np.ndarray:
        return a.reshape(batch + (J,) + tail)

    return TriangulationResult(points_3d=back(X_f, (3,)), valid=back(valid), num_views=back(num_views),
                               too_few_views=back(too_few), behind_camera=back(behind),
                               degenerate=back(degenerate), sv_ratio=back(ratio_f),
                               max_angle_deg=back(np.where(too_few, np.nan, angle_f)))
