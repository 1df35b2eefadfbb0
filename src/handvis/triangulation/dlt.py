"""Batched, weighted direct linear transform (DLT) triangulation with diagnostics.

This module owns the API, the weights, the conditioning, the svd / eigh solvers and the flags; the
closed-form "fast" solver's formulas are in :mod:`handvis.triangulation.dlt_fast`.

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
from typing import Any

import numpy as np

from handvis._check import check_array, check_bool, check_choice, check_int, check_number
from handvis.errors import CalibrationError, HandvisError, ShapeError
from handvis.triangulation.dlt_fast import triangulate_fast

__all__ = ["TriangulationResult", "triangulate", "check_projections", "check_options", "InvalidWeightsError"]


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


# DLT solvers: "fast" closed-form normal equations + inverse iteration, "svd", "eigh" (see triangulate).
METHODS = ("fast", "svd", "eigh")

def _as_points(points_2d: Any) -> np.ndarray:
    """points_2d (..., V, J, 2) as float64 (ShapeError otherwise)."""
    return check_array(points_2d, ("...", "V", "J", 2), field="points_2d")


def check_projections(projections: Any, points_2d: np.ndarray) -> np.ndarray:
    """Projections (V, 3, 4) or per-frame (..., V, 3, 4) as float64, with the V of points_2d (..., V, J, 2)."""
    if hasattr(projections, "projections"):  # a CameraRig: this layer takes arrays only
        raise ShapeError("expected (V, 3, 4) projection arrays; for a CameraRig or Cameras use "
                         "handvis.triangulation.triangulate or CameraRig.triangulate", field="projections")
    P = check_array(projections, ("...", "V", 3, 4), field="projections")
    if P.shape[-3] != points_2d.shape[-3]:
        raise ShapeError(f"projections have V={P.shape[-3]} (shape {P.shape}) but points_2d has "
                         f"V={points_2d.shape[-3]} (shape {points_2d.shape})", field="projections")
    if not np.all(np.isfinite(P)):
        raise CalibrationError("projection matrices contain NaN or inf", field="projections")
    return P


def _broadcast_weights(weights: Any, batch: tuple[int, ...], V: int, J: int) -> np.ndarray:
    """Weights (..., V, J) or (..., V) -> (*batch, V, J) float64 (NaN -> 0)."""
    target = batch + (V, J)
    if weights is None:
        return np.ones(target)
    w = check_array(weights, None, field="weights")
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


def _triangulate_fast_batch(pts: np.ndarray, w: np.ndarray, Pn: np.ndarray, pp: np.ndarray, C: np.ndarray,
                            scale: float, batch: tuple[int, ...], V: int, J: int, min_weight: float,
                            depth_reweight: bool, chunk_size: int, min_views: int, max_sv_ratio: float,
                            min_angle_deg: float) -> TriangulationResult:
    """The "fast" method for shared projections: pts (*batch, V, J, 2), w (*batch, V, J) weights."""
    N = int(np.prod(batch)) if batch else 1
    B = N * J
    pts = pts.reshape(N, V, J, 2)
    w = w.reshape(N, V, J)
    X_c, ratio_f = np.empty((3, B)), np.empty(B)
    behind, angle_f = np.empty(B, bool), np.zeros(B)
    num_views = np.empty(B, np.int64)
    step = max(1, int(chunk_size) // J)                                          # frames per chunk
    for n0 in range(0, N, step):
        n1 = min(N, n0 + step)
        sl = slice(n0 * J, n1 * J)
        # component-major (V, b) arrays, b = frames x joints: gathered chunk by chunk (in cache),
        # then every step is a contiguous elementwise operation or a small matrix product
        u = np.moveaxis(pts[n0:n1, :, :, 0], 1, 0).reshape(V, -1)
        v = np.moveaxis(pts[n0:n1, :, :, 1], 1, 0).reshape(V, -1)
        wv = np.moveaxis(w[n0:n1], 1, 0).reshape(V, -1)
        missing = ~(np.isfinite(u) & np.isfinite(v))
        if missing.any():
            u, v, wv = np.where(missing, 0.0, u), np.where(missing, 0.0, v), np.where(missing, 0.0, wv)
        mx = wv.max(0)
        with np.errstate(divide="ignore"):
            wv = wv * np.where(mx > 0, 1.0 / mx, 0.0)
        wv[wv <= min_weight] = 0.0
        X_c[:, sl], ratio_f[sl], depth, angle_f[sl] = triangulate_fast(
            u, v, wv, Pn, pp, C, scale, depth_reweight, min_angle_deg > 0)
        used = wv > 0
        behind[sl] = np.any(used & ~(depth > 0), axis=0)
        num_views[sl] = used.sum(0)
    return _finish(X_c.T, ratio_f, behind, angle_f, num_views, batch, J, min_views, max_sv_ratio, min_angle_deg)


def check_options(*, min_views: Any = 2, method: Any = "fast", depth_reweight: Any = False, min_weight: Any = 1e-6,
                  max_sv_ratio: Any = 0.5, min_angle_deg: Any = 1.0, chunk_size: Any = 16_384) -> tuple:
    """:func:`triangulate`'s options checked and converted, in its order; ArgumentError (also a
    ValueError and a TypeError) naming the option otherwise: "min_views must be an integer >= 1, got 'two'"."""
    return (check_int(min_views, "min_views", minimum=1), check_choice(method, METHODS, "method"),
            check_bool(depth_reweight, "depth_reweight"), check_number(min_weight, "min_weight", minimum=0.0, below=1.0),
            check_number(max_sv_ratio, "max_sv_ratio", above=0.0, allow_inf=True),
            check_number(min_angle_deg, "min_angle_deg", minimum=0.0, below=180.0),
            check_int(chunk_size, "chunk_size", minimum=1))


def triangulate(points_2d: Any, projections: Any, weights: Any = None, *, min_views: int = 2,
                method: str = "fast", depth_reweight: bool = False, min_weight: float = 1e-6,
                max_sv_ratio: float = 0.5, min_angle_deg: float = 1.0,
                chunk_size: int = 16_384) -> TriangulationResult:
    """Weighted DLT triangulation of many joints in many frames at once (arrays only).

    points_2d (..., V, J, 2) pinhole (undistorted) pixels, NaN = missing (weight 0).
    projections (V, 3, 4), or per-frame projections (..., V, 3, 4) broadcastable to the
    points' batch. (For a CameraRig or a list of Cameras, which also undistort the points,
    use :func:`handvis.triangulation.triangulate` or :meth:`CameraRig.triangulate`.)
    weights (..., V, J) per view and joint, or (..., V) per view; None = all ones.
    min_views: fewer usable views -> NaN and ``too_few_views``. method: "fast" (default: the
    4x4 normal matrices of all points from one matrix product, then the smallest eigenvector
    by closed-form 3x3 solves and two inverse-iteration steps, see :func:`handvis.triangulation.dlt_fast.smallest_eigvec`; the world is
    conditioned once for the whole rig; per-frame projections use "eigh"), "svd" (SVD of the
    (2V, 4) matrix, world conditioned per point) or "eigh" (numpy eigh of the 4x4 normal
    matrix). All three give the same point to ~1e-12 relative on exact data and the same
    accuracy on noisy data; "fast"'s sv_ratio is sqrt(lambda_1 / mu_min(A)), an upper bound
    on sigma4/sigma3. depth_reweight: second pass with rows scaled by w / z_v(X0).
    Points are flagged ``degenerate`` when sv_ratio > max_sv_ratio or the widest angle
    between used rays is below min_angle_deg; ``behind_camera`` when a used camera sees
    the point at depth <= 0. See the module docstring for the weighting convention.
    """
    min_views, method, depth_reweight, min_weight, max_sv_ratio, min_angle_deg, chunk_size = check_options(
        min_views=min_views, method=method, depth_reweight=depth_reweight, min_weight=min_weight,
        max_sv_ratio=max_sv_ratio, min_angle_deg=min_angle_deg, chunk_size=chunk_size)
    pts = _as_points(points_2d)
    P = check_projections(projections, pts)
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
    Pn = _normalize_projections(P)
    C = _centers(Pn)                                                            # (..., V, 3)
    pp = np.einsum("...vrk,...vk->...vr", Pn[..., :2, :3], Pn[..., 2, :3])      # principal points
    Mrows = Pn[..., :2, :3]
    scale = float(np.mean(np.linalg.norm(np.cross(Mrows[..., 0, :], Pn[..., 2, :3]), axis=-1)))
    scale = scale if np.isfinite(scale) and scale > 0 else 1.0
    N = int(np.prod(batch)) if batch else 1
    B = N * J
    shared = P.ndim == 3
    if method == "fast" and not shared:
        method = "eigh"  # per-frame projections have no fixed per-view forms
    w = _broadcast_weights(weights, batch, V, J)
    if method == "fast":
        return _triangulate_fast_batch(pts, w, Pn, pp, C, scale, batch, V, J, min_weight, depth_reweight,
                                       chunk_size, min_views, max_sv_ratio, min_angle_deg)
    missing = ~(np.isfinite(pts[..., 0]) & np.isfinite(pts[..., 1]))
    w[missing] = 0.0
    mx = w.max(axis=-2, keepdims=True)
    w = np.where(mx > 0, w / np.where(mx > 0, mx, 1.0), 0.0)
    w[w <= min_weight] = 0.0
    x = np.where(missing[..., None], 0.0, pts)

    if not shared:
        Pn_n = np.broadcast_to(Pn, batch + (V, 3, 4)).reshape(N, V, 3, 4)
        C_n = np.broadcast_to(C, batch + (V, 3)).reshape(N, V, 3)
        pp_n = np.broadcast_to(pp, batch + (V, 2)).reshape(N, V, 2)

    # Point-major flat layout: point p = (frame n, joint j) with n = p // J.
    x_f = np.moveaxis(x.reshape(N, V, J, 2), 2, 1).reshape(B, V, 2)
    w_f = np.moveaxis(w.reshape(N, V, J), 2, 1).reshape(B, V)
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
    behind = np.any(used_f & ~(depth_f > 0), axis=1)
    return _finish(X_f, ratio_f, behind, angle_f, used_f.sum(1), batch, J, min_views, max_sv_ratio, min_angle_deg)


def _finish(X_f: np.ndarray, ratio_f: np.ndarray, behind: np.ndarray, angle_f: np.ndarray, num_views: np.ndarray,
            batch: tuple[int, ...], J: int, min_views: int, max_sv_ratio: float, min_angle_deg: float
            ) -> TriangulationResult:
    """Flags and the result's shapes from flat arrays: X_f (B, 3), the rest (B,), B = prod(batch) * J.
    ``behind``: some used camera sees the point at depth <= 0."""
    too_few = num_views < int(min_views)
    X_f[too_few] = np.nan
    ratio_f[too_few] = np.nan
    behind = behind & ~too_few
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
