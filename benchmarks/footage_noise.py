"""Can a recording judge visibility at all?  Two checks of the multi-view agreement labels.

    python benchmarks/footage_noise.py [--cache .cache/real_hands] [--offsets-tried "0,0,0,0;0,1,1,1"]
    python benchmarks/footage_noise.py --footage my/rig --calibration my/rig/calib.toml --offsets 0,2,0

`benchmarks/real_hands.py` labels a (hand, view, joint) "agrees" when its detection lies within tau
of the joint triangulated from the other views, and asks whether visibility predicts it.  That
only measures visibility if disagreement comes from the joint, not from the rig.  On the same
hands (the detections and groups `real_hands.py` caches; run it first, or this runs its detector):

1. calibration: the extrinsics of every camera but the first are refitted to the hands of the
   first half of the frames (triangulate, then ``cv2.solvePnP`` per camera, in turn), and the
   median leave-one-view-out error is printed for both halves.  A fixed calibration error falls on
   both halves; an error that falls on the fitted half only changes from frame to frame.
2. synchronisation: the median leave-one-view-out error and the share of joints that agree, on the
   same frames, for other frame offsets (each view's cached detections shifted; hands regrouped by
   geometry).  The given offsets are the baseline row (ratio 1.00).
"""
from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import real_hands as RH  # noqa: E402  (the footage, its cached detections and the metric's pieces)


def lovo_summary(rig, hands: list[np.ndarray]) -> tuple[float, float]:
    """Median leave-one-view-out error (px) and share of joints within tau, over hands (V, 21, 2)."""
    errs, agree = [], []
    for pts in hands:
        e, a = RH.agreement(rig, pts)
        ok = np.isfinite(e)
        errs.append(e[ok])
        agree.append(a[ok])
    return float(np.median(np.concatenate(errs))), float(np.concatenate(agree).mean())


def refit_extrinsics(rig, hands: list[np.ndarray], rounds: int):
    """A copy of ``rig`` whose cameras but the first have their R, t refitted to ``hands``."""
    import cv2

    from handvis.triangulation import triangulate

    rig = copy.deepcopy(rig)
    for _ in range(rounds):
        X = np.concatenate([triangulate(np.nan_to_num(p), rig, np.isfinite(p[..., 0]).astype(float)).points_3d
                            for p in hands])                                   # (N, 3)
        x = np.concatenate(hands, axis=1)                                      # (V, N, 2)
        for v in range(1, len(rig)):
            ok = np.isfinite(x[v, :, 0]) & np.isfinite(X).all(1)
            cam = rig[v]
            rvec = cv2.Rodrigues(np.asarray(cam.R, float))[0]
            tvec = np.asarray(cam.t, float).reshape(3, 1)
            _, rvec, tvec = cv2.solvePnP(X[ok], x[v, ok], np.asarray(cam.K, float), np.asarray(cam.dist, float),
                                         rvec, tvec, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
            cam.R, cam.t = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return rig


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--footage", type=Path, help="a folder of one video per camera (default: pose2sim-demo)")
    ap.add_argument("--calibration", type=Path)
    ap.add_argument("--offsets", help="the recording's frame offsets, e.g. 0,0,4,0 (pose2sim-demo's by default)")
    ap.add_argument("--frames", type=int, help="frames used (default: all common frames)")
    ap.add_argument("--shared", type=Path, default=RH.DEFAULT_SHARED)
    ap.add_argument("--cache", type=Path, default=Path(".cache/real_hands"))
    ap.add_argument("--rounds", type=int, default=3, help="refit rounds (triangulate, then solvePnP)")
    ap.add_argument("--offsets-tried", default="0,0,0,0;0,0,2,0;0,1,1,1;0,1,2,1",
                    help="';'-separated offset vectors to compare with the given ones")
    args = ap.parse_args(argv)

    folder = args.footage or args.shared / "pose2sim-demo"
    footage = RH.Footage(folder, args.calibration, args.offsets, args.frames)
    rig, det, kept = RH.footage_instances(footage, args.cache)
    if not kept:
        raise SystemExit(f"{folder}: no hand is seen by 3 or more views")
    V = len(rig)

    print(f"\n1. calibration refit ({folder.name}, {len(kept)} hands seen by >= 3 views)")
    half = footage.frames // 2
    fit = [RH.hand_points(det["kp"][:, i], m) for i, m in kept if i < half]
    held = [RH.hand_points(det["kp"][:, i], m) for i, m in kept if i >= half]
    if not fit or not held:
        raise SystemExit("too few hands in one half of the frames for the refit check")
    refit = refit_extrinsics(rig, fit, args.rounds)
    print(f"{'calibration':>22}  {'fitted half (px)':>17}  {'held-out half (px)':>19}")
    for name, r in (("given", rig), (f"refitted, {args.rounds} rounds", refit)):
        print(f"{name:>22}  {lovo_summary(r, fit)[0]:17.1f}  {lovo_summary(r, held)[0]:19.1f}")

    tried = [footage.offsets.astype(int)]
    for text in filter(None, args.offsets_tried.split(";")):
        o = np.array([int(x) for x in text.split(",")])
        if o.size != V:
            raise SystemExit(f"--offsets-tried: {text!r} has {o.size} offsets for {V} videos")
        tried.append(o)
    # Cached detection k of view v is its video frame k + given[v]; offsets o read index k + o[v] - given[v].
    shifts = [o - tried[0] for o in tried]
    lo = max(0, -min(int(s.min()) for s in shifts))
    hi = footage.frames - max(0, max(int(s.max()) for s in shifts))
    if hi - lo < 10:
        raise SystemExit("the offsets tried leave fewer than 10 common frames of the cached detections")
    print(f"\n2. frame offsets (frames {lo}-{hi - 1} of the cached detections; hands regrouped by geometry)")
    print(f"{'offsets':>14}  {'hands':>6}  {'median LOVO (px)':>17}  {'ratio':>6}  {'agree':>6}")
    base = None
    for n, (o, s) in enumerate(zip(tried, shifts)):
        hands = []
        for i in range(lo, hi):
            frame_det = np.stack([det["kp"][v, i + s[v]] for v in range(V)])
            for m in RH.associate(rig, frame_det):
                if (m >= 0).sum() >= 3:
                    hands.append(RH.hand_points(frame_det, m))
        med, agree = lovo_summary(rig, hands)
        base = med if base is None else base
        label = ",".join(map(str, o.tolist())) + (" (given)" if n == 0 else "")
        print(f"{label:>14}  {len(hands):6d}  {med:17.1f}  {med / base:6.2f}  {agree:6.1%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
