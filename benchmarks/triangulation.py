"""Speed and accuracy of handvis's triangulation core against a plain batched numpy SVD DLT
(and aniposelib's CameraGroup.triangulate when it is installed), measured in the same run.

    python benchmarks/triangulation.py [--frames 23391] [--joints 21] [--views 4] [--repeat 3]

The default size is the H2O test split: 23,391 frames x 21 joints x 4 views. Rows:

* handvis fast: ``handvis.triangulate(points, P, weights)`` with its defaults (method "fast": the
  4x4 normal matrices from one matrix product, closed-form 3x3 solves and two inverse-iteration steps for
  the smallest eigenvector), including every flag it returns (views, depth, ray angles,
  degeneracy);
* handvis svd: the same call with ``method="svd"``;
* plain SVD: the (2V, 4) weighted DLT matrices of all points and one batched ``np.linalg.svd``,
  no conditioning and no flags (what most code does);
* aniposelib: ``CameraGroup.triangulate(points, undistort=True)`` (unweighted; not installed by
  handvis: it pulls numba/jax).

Accuracy on exact data: max |X - X_true| / max |X_true| (relative). On noisy data (2 px): mean
3D error, and the largest difference to the plain SVD relative to that mean error.
Set OMP_NUM_THREADS=1 on a shared machine; timings are the best of --repeat interleaved rounds.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from handvis.triangulation import CameraRig, triangulate
from handvis.triangulation.simulate import ring_rig


def plain_svd(points: np.ndarray, P: np.ndarray, w: np.ndarray) -> np.ndarray:
    """points (F, V, J, 2), P (V, 3, 4), w (F, V, J) -> (F, J, 3): batched SVD of the raw DLT rows."""
    F, V, J, _ = points.shape
    x = np.moveaxis(points, 2, 1).reshape(-1, V, 2)
    ww = np.moveaxis(w, 2, 1).reshape(-1, V)[..., None]
    A = np.concatenate([(x[..., 0:1] * P[None, :, 2] - P[None, :, 0]) * ww,
                        (x[..., 1:2] * P[None, :, 2] - P[None, :, 1]) * ww], axis=1)     # (B, 2V, 4)
    Xh = np.linalg.svd(A)[2][:, -1]
    return (Xh[:, :3] / Xh[:, 3:]).reshape(F, J, 3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=23_391)
    ap.add_argument("--joints", type=int, default=21)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--noise", type=float, default=2.0, help="pixel noise of the noisy run")
    args = ap.parse_args()
    try:
        from aniposelib.cameras import Camera as ACamera, CameraGroup
    except ImportError:
        CameraGroup = None
    rng = np.random.default_rng(0)
    K, R, t = ring_rig(rng, 1, args.views)
    rig = CameraRig.from_matrices(K[0], R[0], t[0])
    P = rig.projections()
    F, J, V = args.frames, args.joints, args.views
    X = rig.convergence_point() + rng.normal(0, 0.05, (F, J, 3))
    exact = rig.project(X)                                                         # (F, V, J, 2)
    noisy = exact + rng.normal(0, args.noise, exact.shape)
    w = rng.uniform(0.05, 1.0, exact.shape[:-1])
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{F} frames x {J} joints x {V} views = {F * J} points, weights U(0.05, 1); "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, load average {load:.1f}, "
          f"{os.cpu_count()} CPUs")
    methods = {"handvis fast": lambda p: triangulate(p, P, w).points_3d,
               "handvis svd": lambda p: triangulate(p, P, w, method="svd").points_3d,
               "plain SVD": lambda p: plain_svd(p, P, w)}
    if CameraGroup is not None:
        import cv2
        group = CameraGroup([ACamera(matrix=c.K, rvec=cv2.Rodrigues(c.R)[0].ravel(), tvec=c.t, dist=np.zeros(5))
                             for c in rig])
        methods["aniposelib (unweighted)"] = lambda p: group.triangulate(
            np.moveaxis(p, 1, 0).reshape(V, -1, 2), undistort=True).reshape(F, J, 3)
    # interleaved (every method once per round, best of the rounds) so that a change of the
    # machine's load during the run hits every method alike
    best = {name: np.inf for name in methods}
    outs = {}
    for _ in range(args.repeat):
        for name, fn in methods.items():
            t0 = time.perf_counter()
            outs[name] = fn(exact)
            best[name] = min(best[name], time.perf_counter() - t0)
    rows = {name: (best[name], outs[name], fn(noisy)) for name, fn in methods.items()}
    ref_noisy = rows["plain SVD"][2]
    t_plain = rows["plain SVD"][0]
    err_plain = np.nanmean(np.linalg.norm(ref_noisy - X, axis=-1))
    hdr = (f"{'method':<24} {'time (s)':>9} {'speed-up':>9} {'exact: max rel err':>19} "
           f"{'noisy: mean err (mm)':>21} {'|X - plain SVD| / mean err':>27}")
    print(hdr)
    print("-" * len(hdr))
    for name, (t_, ex, no) in rows.items():
        rel = np.nanmax(np.abs(ex - X)) / np.abs(X).max()
        err = np.nanmean(np.linalg.norm(no - X, axis=-1))
        diff = np.nanmax(np.linalg.norm(no - ref_noisy, axis=-1)) / err_plain
        print(f"{name:<24} {t_:>9.3f} {t_plain / t_:>8.1f}x {rel:>19.1e} {err * 1000:>21.4f} {diff:>27.1e}")
    if CameraGroup is None:
        print("aniposelib is not installed here (pip install aniposelib): no aniposelib row")
    print("The weighted DLT minimises an algebraic error that depends on the world frame; handvis conditions "
          "the world and the pixels, the plain SVD does not, so on noisy data they differ slightly: the last "
          "column shows by how much, relative to the noise-induced error.")


if __name__ == "__main__":
    main()
