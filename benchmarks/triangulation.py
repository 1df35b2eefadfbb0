"""Speed of handvis's batched weighted DLT against a per-point Python loop (measured in the same run).

    python benchmarks/triangulation.py [--points 10000 50000 200000] [--views 2 4 8 12] [--loop-points 5000]

Baseline: the way most libraries triangulate, one point at a time, building the (2V, 4)
matrix and calling numpy's SVD. The loop is timed on --loop-points points and reported
as points/s (it is linear in the number of points). aniposelib's CameraGroup.triangulate
is added when aniposelib is importable (it is not installed by handvis: it pulls jax/numba).
Accuracy columns: max |X - X_svd| of each method against handvis SVD, in mm.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from handvis.triangulation import CameraRig, triangulate
from handvis.triangulation.simulate import ring_rig


def loop_dlt(points: np.ndarray, P: np.ndarray, w: np.ndarray) -> np.ndarray:
    """points (V, N, 2), P (V, 3, 4), w (V, N) -> (N, 3): the per-point baseline."""
    V, N, _ = points.shape
    out = np.empty((N, 3))
    for n in range(N):
        A = np.empty((2 * V, 4))
        for v in range(V):
            u, y = points[v, n]
            A[2 * v] = w[v, n] * (u * P[v, 2] - P[v, 0])
            A[2 * v + 1] = w[v, n] * (y * P[v, 2] - P[v, 1])
        X = np.linalg.svd(A)[2][-1]
        out[n] = X[:3] / X[3]
    return out


def timed(fn, repeat: int = 1):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, nargs="+", default=[10_000, 50_000, 200_000])
    ap.add_argument("--views", type=int, nargs="+", default=[2, 4, 8, 12])
    ap.add_argument("--loop-points", type=int, default=3000)
    args = ap.parse_args()
    try:
        import aniposelib  # noqa: F401
        from aniposelib.cameras import Camera as ACamera, CameraGroup
    except Exception:
        CameraGroup = None
        print("aniposelib not importable: skipping its column")

    rng = np.random.default_rng(0)
    hdr = (f"{'V':>3} {'points':>8} | {'loop pts/s':>11} | {'svd pts/s':>11} {'x loop':>7} | {'eigh pts/s':>11} "
           f"{'x loop':>7} | {'|eigh-svd| mm':>13} {'|loop-svd| mm':>13}")
    if CameraGroup is not None:
        hdr += f" | {'anipose pts/s':>13} {'|anip-svd| mm':>13}"
    print(hdr)
    print("-" * len(hdr))
    for V in args.views:
        K, R, t = ring_rig(rng, 1, V)
        rig = CameraRig.from_matrices(K[0], R[0], t[0])
        P = rig.projections()
        for N in args.points:
            X = rng.normal(0, 0.05, (N, 3))
            pts = rig.project(X[None])[0] + rng.normal(0, 2.0, (V, N, 2))  # (V, N, 2) = (V, J=N, 2)
            w = rng.uniform(0.05, 1.0, (V, N))
            res_svd, t_svd = timed(lambda: triangulate(pts, P, w, method="svd"))
            res_eig, t_eig = timed(lambda: triangulate(pts, P, w, method="eigh"))
            nl = min(N, args.loop_points)
            X_loop, t_loop = timed(lambda: loop_dlt(pts[:, :nl], P, w[:, :nl]))
            loop_rate = nl / t_loop
            d_eig = np.nanmax(np.abs(res_eig.points_3d - res_svd.points_3d)) * 1000
            # the loop uses raw P (no conditioning, no P normalisation): compare unweighted-equivalent scale
            d_loop = np.nanmax(np.abs(X_loop - triangulate(pts[:, :nl], P, w[:, :nl]).points_3d)) * 1000
            line = (f"{V:>3} {N:>8} | {loop_rate:>11.0f} | {N / t_svd:>11.0f} {N / t_svd / loop_rate:>6.0f}x | "
                    f"{N / t_eig:>11.0f} {N / t_eig / loop_rate:>6.0f}x | {d_eig:>13.2e} {d_loop:>13.2e}")
            if CameraGroup is not None:
                cams = [ACamera(matrix=c.K, rvec=__import__("cv2").Rodrigues(c.R)[0].ravel(), tvec=c.t,
                                dist=np.zeros(5)) for c in rig]
                group = CameraGroup(cams)
                # aniposelib triangulates normalised points with [R|t]; undistort=True maps pixels through K^-1.
                Xa, t_a = timed(lambda: group.triangulate(pts, undistort=True))
                ref_unw = triangulate(pts, P).points_3d
                line += f" | {N / t_a:>13.0f} {np.nanmax(np.abs(Xa - ref_unw)) * 1000:>13.2e}"
            print(line, flush=True)
    print("\n|loop-svd| differs from 0 only by conditioning: the loop uses raw P; handvis normalises P's scale "
          "and conditions the matrix (same weights, same w^2 normal equations).")


if __name__ == "__main__":
    main()
