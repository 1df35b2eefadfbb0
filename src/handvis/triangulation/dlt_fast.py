"""The closed-form "fast" weighted DLT: every point's 4x4 normal matrix from one matrix product, then its
smallest eigenvector by closed-form 3x3 solves (no per-point SVD).

Pure numpy on component-major arrays ``(V, B)`` (B points, V views of one shared rig), the layout that
makes every step a contiguous elementwise operation. :func:`handvis.triangulation.dlt.triangulate` chooses
this solver (``method="fast"``, the default for shared projections), prepares its inputs (weights,
conditioning) and turns its outputs into a ``TriangulationResult``; the formulas live here apart from that
bookkeeping because they are one derivation, checked against the SVD in tests/triangulation/test_dlt_fast.py.
"""
from __future__ import annotations

import numpy as np

__all__ = ["fast_gram", "smallest_eigvec", "similarity", "triangulate_fast"]

# The 10 distinct entries of a symmetric 4x4 matrix, row-major upper triangle.
_IU = np.triu_indices(4)


def fast_gram(Q: np.ndarray) -> np.ndarray:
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


def smallest_eigvec(m: np.ndarray, iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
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


def similarity(m: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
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


def triangulate_fast(u: np.ndarray, v: np.ndarray, w: np.ndarray, Pn: np.ndarray, pp: np.ndarray, C: np.ndarray,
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
    G = fast_gram(P1 @ H)                                                      # (4V, 10)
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
            m[:, partial] = similarity(m[:, partial], cp, dp)
        y, ratio = smallest_eigvec(m)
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
