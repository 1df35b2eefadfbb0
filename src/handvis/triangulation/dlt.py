# Over 500 lines: three interchangeable solvers (svd, eigh, closed-form "fast") share weights, conditioning, flags.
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
from typing import Any

import numpy as np

from handvis._check import check_array
from handvis.errors import CalibrationError, HandvisError, ShapeError

__all__ = ["TriangulationResult", "triangulate", "check_projections", "InvalidWeightsError"]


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


# The 10 distinct entries of a symmetric 4x4 matrix, row-major upper triangle.
_IU = np.triu_indices(4)


def _fast_gram(Q: np.ndarray) -> np.ndarray:
    """(4V, 10) matrix G such that coef (b, 4V) @ G = upper triangle of the normal matrix (b, 10).

    Q (V, 3, 4) conditioned projections with rows q1, q2, q3. For pixel (u, v) and weight w the
    view adds ``w^2 [(u^2+v^2) q3q3' - u (q1q3'+q3q1') - v (q2q3'+q3q2') + q1q1' + q2q2']`` to
    ``A'A`` (rows ``u q3 - q1`` and ``v q3 - q2``), so the per-point coefficients are
    ``[w^2 (u^2+v^2), -w^2 u, -w^2 v, w^2]`` and one matrix product forms every normal matrix.
    """
    q1, q2, q3 = Q[:, 0], Q[:, 1], Q[:, 2]
    outer = lambda a, b: a[:, :, None] * b[:, None, :]  # noqa: E731
    mats = np.stack([outer(q3, q3), outer(q1, q3) + outer(q3, q1), outer(q2, q3) + outer(q3, q2),
                     outer(q1, q1) + outer(q2, q2)], axis=1)                    # (V, 4, 4, 4)
    return mats[:, :, _IU[0], _IU[1]].reshape(-1, 10)


def _smallest_eigvec(m: np.ndarray, iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Smallest eigenvector of symmetric PSD 4x4 matrices given by their upper triangles m (10, b).

    Writes M = [[A, b], [b', c]] and the eigenvector as [y, 1]. The start y0 = -A^-1 b is the
    least-squares point with X4 = 1 (exact on noise-free data). Then inverse iteration with M,
    whose inverse follows from A^-1 and the Schur complement s = c + b'y0 (block inverse):
    ``y <- y0 + s A^-1 y / (1 + y0'y)``. Each step shrinks the error by lambda_1/lambda_2 of M,
    ~1e-5 or less for triangulation, so two steps agree with the SVD's null vector to ~1e-12.
    Every solve is a closed-form (adjugate) 3x3 solve over the whole batch. Returns y (3, b)
    (Euclidean coordinates) and sqrt(l / mu) (b,), with l = s / (1 + |y0|^2) >= lambda_1 (the
    Rayleigh quotient of [y0, 1]) and mu <= mu_min(A) <= lambda_2(M) (Cauchy interlacing): an
    upper bound on sigma4/sigma3 of the DLT matrix.
    """
    a00, a01, a02, b0, a11, a12, b1, a22, b2, c = m
    # cofactors (adjugate) of A
    k00, k11, k22 = a11 * a22 - a12 * a12, a00 * a22 - a02 * a02, a00 * a11 - a01 * a01
    k01, k02, k12 = a02 * a12 - a01 * a22, a01 * a12 - a02 * a11, a01 * a02 - a00 * a12
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        det_a = a00 * k00 + a01 * k01 + a02 * k02
        inv = 1.0 / det_a

        def solve(p0, p1, p2):  # A^-1 p
            return ((k00 * p0 + k01 * p1 + k02 * p2) * inv, (k01 * p0 + k11 * p1 + k12 * p2) * inv,
                    (k02 * p0 + k12 * p1 + k22 * p2) * inv)

        y00, y01, y02 = solve(-b0, -b1, -b2)
        schur = c + b0 * y00 + b1 * y01 + b2 * y02
        n0 = 1.0 + y00 * y00 + y01 * y01 + y02 * y02
        y0, y1, y2 = y00, y01, y02
        for _ in range(int(iterations)):
            z0, z1, z2 = solve(y0, y1, y2)
            f = schur / (1.0 + y00 * y0 + y01 * y1 + y02 * y2)
            y0, y1, y2 = y00 + f * z0, y01 + f * z1, y02 + f * z2
        lam = np.maximum(schur, 0.0) / n0
        # mu_min(A): Newton on the characteristic cubic from mu = det / s2 (<= mu_min, harmonic
        # bound). The cubic is concave and increasing left of its first root, so every step stays
        # below mu_min: the ratio stays an upper bound.
        tr, s2 = a00 + a11 + a22, k00 + k11 + k22
        mu = det_a / s2
        for _ in range(2):
            fm = ((mu - tr) * mu + s2) * mu - det_a
            mu = mu - fm / ((3.0 * mu - 2.0 * tr) * mu + s2)
        ratio = np.sqrt(lam / mu)
    return np.stack([y0, y1, y2]), np.where(np.isfinite(ratio), np.minimum(ratio, 1.0), 1.0)


def _similarity(m: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Upper triangles (10, b) of H' M H for H = [[d I, c], [0, 1]] (X = d X' + c), c (3, b), d (b,)."""
    a00, a01, a02, b0, a11, a12, b1, a22, b2, cc = m
    # A c + b
    g0 = a00 * c[0] + a01 * c[1] + a02 * c[2] + b0
    g1 = a01 * c[0] + a11 * c[1] + a12 * c[2] + b1
    g2 = a02 * c[0] + a12 * c[1] + a22 * c[2] + b2
    # c'Ac + 2 b'c + cc = c'(A c + b) + b'c + cc
    c_new = c[0] * g0 + c[1] * g1 + c[2] * g2 + b0 * c[0] + b1 * c[1] + b2 * c[2] + cc
    d2 = d * d
    return np.stack([a00 * d2, a01 * d2, a02 * d2, g0 * d, a11 * d2, a12 * d2, g1 * d, a22 * d2, g2 * d, c_new])


def _triangulate_fast(u: np.ndarray, v: np.ndarray, w: np.ndarray, Pn: np.ndarray, pp: np.ndarray, C: np.ndarray,
                      scale: float, depth_reweight: bool, angles: bool
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form weighted DLT of B points with shared projections, component-major layout.

    u, v (V, B) pixels (anything where w = 0), w (V, B) normalised weights (0 = unused),
    Pn (V, 3, 4) normalised projections, pp (V, 2) principal points, C (V, 3) centres.
    Returns X (3, B), sv ratio (B,), depths (V, B) and the widest angle between used rays
    in degrees (B,) (zeros when ``angles`` is False).
    """
    V = len(Pn)
    # One world similarity for the whole rig (X = d X' + c0), and the pixel conditioning of
    # _solve_chunk: the per-view 4x4 forms are then fixed and one matrix product gives every
    # point's normal matrix.
    c0 = C.mean(0)
    d = float(np.linalg.norm(C - c0, axis=-1).mean())
    d = d if np.isfinite(d) and d > 0 else 1.0
    P1 = Pn.copy()
    P1[:, :2, :] = (Pn[:, :2, :] - pp[:, :, None] * Pn[:, 2:3, :]) / scale
    H = np.eye(4)
    H[:3, :3] *= d
    H[:3, 3] = c0
    G = _fast_gram(P1 @ H)                                                      # (4V, 10)
    us = (u - pp[:, 0:1]) * (1.0 / scale)
    vs = (v - pp[:, 1:2]) * (1.0 / scale)
    r2 = us * us + vs * vs

    # The world conditioning must depend only on the views a point uses (so that a zero weight
    # and a dropped view give the same answer, as in _solve_chunk): points that do not use every
    # view get their normal matrix moved to the similarity of their used views' centres.
    used = w > 0
    full = np.all(used, axis=0)
    partial = np.flatnonzero(~full)
    full_all = len(partial) == 0
    if len(partial):
        Cr = (C - c0) / d                                                        # centres, rig-conditioned
        up = used[:, partial].astype(np.float64)                                 # (V, b)
        n = np.maximum(up.sum(0), 1.0)
        cp = (Cr.T @ up) / n                                                     # (3, b) used views' centre
        dist = np.sqrt(np.maximum(np.sum(Cr * Cr, 1)[:, None] - 2.0 * (Cr @ cp) + np.sum(cp * cp, 0), 0.0))
        dp = (dist * up).sum(0) / n
        dp = np.where(np.isfinite(dp) & (dp > 0), dp, 1.0)

    def solve(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w2 = weights * weights
        coef = np.empty((V, 4) + w2.shape[1:])
        np.multiply(w2, r2, out=coef[:, 0])
        np.multiply(w2, us, out=coef[:, 1])
        np.negative(coef[:, 1], out=coef[:, 1])
        np.multiply(w2, vs, out=coef[:, 2])
        np.negative(coef[:, 2], out=coef[:, 2])
        coef[:, 3] = w2
        m = G.T @ coef.reshape(4 * V, -1)                                        # (10, B)
        if len(partial):
            m[:, partial] = _similarity(m[:, partial], cp, dp)
        y, ratio = _smallest_eigvec(m)
        if len(partial):
            y[:, partial] = y[:, partial] * dp + cp
        return y * d + c0[:, None], ratio

    X, ratio = solve(w)
    with np.errstate(invalid="ignore"):
        depth = Pn[:, 2, :3] @ X + Pn[:, 2, 3:4]                                 # (V, B)
    if depth_reweight:
        with np.errstate(invalid="ignore"):
            ok = depth > 0
        w2 = np.where(ok, w / np.where(ok, depth, 1.0), w)
        mx = w2.max(0, keepdims=True)
        w2 = np.where(mx > 0, w2 / np.where(mx > 0, mx, 1.0), 0.0)
        redo = np.all(ok | ~(w > 0), axis=0)
        X2, ratio2 = solve(w2)
        X = np.where(redo, X2, X)
        ratio = np.where(redo, ratio2, ratio)
        with np.errstate(invalid="ignore"):
            depth = Pn[:, 2, :3] @ X + Pn[:, 2, 3:4]
    angle = np.zeros(X.shape[1])
    if angles and V > 1:
        # cos of the angle at X between the rays to C_i and C_j from |X|^2, X.C and C.C only, in
        # float32 (the angle is only compared with a threshold of ~1 degree; 0.02 degree resolution)
        Xr = (X - c0[:, None]).astype(np.float32)                               # rig-centred
        Cr = (C - c0).astype(np.float32)
        CC = Cr @ Cr.T
        with np.errstate(invalid="ignore", divide="ignore"):
            XC = Cr @ Xr                                                        # (V, B)
            X2 = Xr[0] * Xr[0] + Xr[1] * Xr[1] + Xr[2] * Xr[2]
            rn = 1.0 / np.sqrt(X2 - 2.0 * XC + np.diag(CC)[:, None])            # 1 / |X - C_v|
            cmin = np.ones(X.shape[1], np.float32)
            for i in range(V):
                for j in range(i + 1, V):
                    cos = (X2 - XC[i] - XC[j] + CC[i, j]) * (rn[i] * rn[j])
                    if not full_all:
                        cos = np.where(used[i] & used[j], cos, np.float32(1.0))
                    np.minimum(cmin, cos, out=cmin)
            angle = np.degrees(np.arccos(np.clip(cmin, -1.0, 1.0))).astype(np.float64)
    return X, ratio, depth, angle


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
        X_c[:, sl], ratio_f[sl], depth, angle_f[sl] = _triangulate_fast(
            u, v, wv, Pn, pp, C, scale, depth_reweight, min_angle_deg > 0)
        used = wv > 0
        behind[sl] = np.any(used & ~(depth > 0), axis=0)
        num_views[sl] = used.sum(0)
    return _finish(X_c.T, ratio_f, behind, angle_f, num_views, batch, J, min_views, max_sv_ratio, min_angle_deg)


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
    by closed-form 3x3 solves and two inverse-iteration steps, see :func:`_smallest_eigvec`; the world is
    conditioned once for the whole rig; per-frame projections use "eigh"), "svd" (SVD of the
    (2V, 4) matrix, world conditioned per point) or "eigh" (numpy eigh of the 4x4 normal
    matrix). All three give the same point to ~1e-12 relative on exact data and the same
    accuracy on noisy data; "fast"'s sv_ratio is sqrt(lambda_1 / mu_min(A)), an upper bound
    on sigma4/sigma3. depth_reweight: second pass with rows scaled by w / z_v(X0).
    Points are flagged ``degenerate`` when sv_ratio > max_sv_ratio or the widest angle
    between used rays is below min_angle_deg; ``behind_camera`` when a used camera sees
    the point at depth <= 0. See the module docstring for the weighting convention.
    """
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
    if int(min_views) < 1:
        raise ValueError("min_views must be >= 1")
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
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
