"""How far are renders from real photos, as the embedded model sees them?

    python benchmarks/render_gap.py --renders data/synth:TRAIN_synth_img,data/photo:TRAIN_photo_img
                                    [--shared ../shared/data] [--cache .cache/real_hands] [--n 400]

The embedded ``lite`` model reads per-joint tokens of MediaPipe's landmark network (local
features at each joint plus ray-cast geometry).  A head trained on renders can only use on
real photos what renders and photos share, so the distance between the two token
distributions is a label-free measure of the render gap.  Real crops: every second frame of
the four ``pose2sim-demo`` videos (hands found as in ``real_hands.py``) and all hands of
``real-hands/hands.jsonl``; render crops: ``--n`` random hands of each render set.

Per render set (the first one is the baseline of the ratios):
- probe AUC: a cross-validated logistic regression telling real from render on the
  joint-averaged tokens (0.5 = indistinguishable, 1 = always told apart);
- Frechet distance of the joint-averaged tokens in a 32-dimensional PCA basis fitted on the
  real crops only (so render sets are compared in the same basis), for all channels, the
  local features alone and the geometry/context channels alone;
- per joint: a gradient-boosted probe (5 folds grouped by hand) on each joint's local
  features, as they are and standardised over the hand's 21 joints (what the
  ``joint_relative`` head reads).  The drop between the two is the part of the gap that is
  hand-wide (light, skin, blur).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import real_hands  # noqa: E402  (detections and video reading are shared with the real-data benchmark)


def _tokens(net, crops) -> np.ndarray:
    """crops (B, 3, 256, 256) tensor -> (B, C, 21) joint tokens."""
    import torch

    with torch.no_grad():
        return net.features(crops).float()[..., 0].numpy()       # (B, C, 21, 1) -> (B, C, 21)


def real_tokens(net, shared: Path, cache: Path) -> np.ndarray:
    """(N, C, 21) joint tokens of the real crops."""
    from handvis import crop as C

    def crop(img, box, right):
        return C.to_tensor(C.crop_hands(img, np.asarray(box, float).reshape(1, 4), np.asarray([right]))[0])

    rows = []
    det = real_hands.detect_all(shared, 96, cache)
    for v in range(4):
        frames = real_hands.read_frames(shared / "pose2sim-demo" / f"cam0{v + 1}.mp4", real_hands.OFFSETS[v], 96)
        for f in range(0, len(frames), 2):
            for k in range(det["box"].shape[2]):
                if np.isfinite(det["box"][v, f, k, 0]):
                    rows.append(_tokens(net, crop(frames[f], det["box"][v, f, k], det["right"][v, f, k]))[0])
    root = shared / "real-hands"
    for line in (root / "hands.jsonl").read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            img = cv2.cvtColor(cv2.imread(str(root / r["image"])), cv2.COLOR_BGR2RGB)
            rows.append(_tokens(net, crop(img, r["box_xyxy"], r.get("side") != "left"))[0])
    return np.array(rows)


def render_tokens(net, spec: str, n: int) -> np.ndarray:
    """(n, C, 21) joint tokens of n random hands of a ROOT:SUBSET render set."""
    from handvis.data import build_dataset

    root, _, subset = spec.rpartition(":")
    ds = build_dataset("hint", root, subsets=[subset], min_bbox_side=20, augment="none")
    idx = np.random.default_rng(1).choice(len(ds), min(n, len(ds)), replace=False)
    return np.concatenate([_tokens(net, ds[int(i)]["image"][None]) for i in idx])


def probe_auc(real: np.ndarray, render: np.ndarray, folds: int = 5) -> float:
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import roc_auc_score
    from sklearn.preprocessing import StandardScaler

    X = np.concatenate([real, render])
    y = np.r_[np.ones(len(real)), np.zeros(len(render))]
    perm = np.random.default_rng(0).permutation(len(X))
    fold = np.arange(len(X)) % folds
    score = np.zeros(len(X))
    for k in range(folds):
        tr, te = perm[fold != k], perm[fold == k]
        sc = StandardScaler().fit(X[tr])
        clf = LogisticRegression(C=0.05, max_iter=3000).fit(sc.transform(X[tr]), y[tr])
        score[te] = clf.decision_function(sc.transform(X[te]))
    return float(roc_auc_score(y, score))


def hand_relative(local: np.ndarray) -> np.ndarray:
    """(N, C, 21) -> the same standardised over each hand's joints (as the joint_relative head does)."""
    return (local - local.mean(2, keepdims=True)) / (local.std(2, keepdims=True, ddof=1) + 1e-3)


def joint_probe_auc(real: np.ndarray, render: np.ndarray, folds: int = 5) -> float:
    """Real vs render told apart from single joints' features: (N, C, 21) each -> cross-validated
    ROC-AUC of a gradient-boosted probe, folds grouped by hand (a hand's joints never sit on
    both sides of a split)."""
    from sklearn.ensemble import HistGradientBoostingClassifier
    from sklearn.metrics import roc_auc_score
    from sklearn.model_selection import GroupKFold, cross_val_predict

    rows = [x.transpose(0, 2, 1).reshape(-1, x.shape[1]) for x in (real, render)]
    X = np.concatenate(rows)
    y = np.r_[np.ones(len(rows[0])), np.zeros(len(rows[1]))]
    hand = np.r_[np.repeat(np.arange(len(real)), 21), len(real) + np.repeat(np.arange(len(render)), 21)]
    p = cross_val_predict(HistGradientBoostingClassifier(max_iter=100, random_state=0), X, y, groups=hand,
                          cv=GroupKFold(folds), method="predict_proba")[:, 1]
    return float(roc_auc_score(y, p))


def frechet(real: np.ndarray, render: np.ndarray, dims: int = 32) -> float:
    from scipy import linalg
    from sklearn.decomposition import PCA

    mu, sd = real.mean(0), real.std(0) + 1e-6
    pca = PCA(min(dims, real.shape[1], len(real) - 1), random_state=0).fit((real - mu) / sd)
    a, b = pca.transform((real - mu) / sd), pca.transform((render - mu) / sd)
    ca, cb = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    root = linalg.sqrtm(ca @ cb).real
    return float(((a.mean(0) - b.mean(0)) ** 2).sum() + np.trace(ca + cb - 2 * root))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--renders", required=True, help="comma-separated ROOT:SUBSET render sets; the first is the baseline")
    ap.add_argument("--shared", type=Path, default=real_hands.DEFAULT_SHARED)
    ap.add_argument("--cache", type=Path, default=HERE.parent / ".cache" / "real_hands")
    ap.add_argument("--n", type=int, default=400, help="render hands per set")
    ap.add_argument("--model", default="lite")
    args = ap.parse_args(argv)
    import torch

    import handvis
    from handvis.models.joint_tokens import TAP_CHANNELS, CONTEXT_CHANNELS

    torch.set_num_threads(1)
    if not (args.shared / "pose2sim-demo").is_dir():
        print(f"real data not found under {args.shared} (pass --shared)", file=sys.stderr)
        return 2
    t0 = time.time()
    net = handvis.load_model(args.model).eval()
    real_joints = real_tokens(net, args.shared, args.cache)                 # (N, C, 21)
    real = real_joints.mean(2)
    local, context = slice(0, TAP_CHANNELS), slice(TAP_CHANNELS, TAP_CHANNELS + CONTEXT_CHANNELS)
    rows = []
    for spec in args.renders.split(","):
        r_joints = render_tokens(net, spec, args.n)
        r = r_joints.mean(2)
        rows.append((spec, len(r), probe_auc(real, r), frechet(real, r), frechet(real[:, local], r[:, local]),
                     frechet(real[:, context], r[:, context], 8),
                     joint_probe_auc(real_joints[:, local], r_joints[:, local]),
                     joint_probe_auc(hand_relative(real_joints[:, local]), hand_relative(r_joints[:, local]))))
    print(f"\nreal crops: {len(real)} (pose2sim-demo every 2nd frame + real-hands); tokens of '{args.model}'")
    width = max(len(r[0]) for r in rows)
    print(f"{'render set':>{width}}  {'hands':>5}  {'probe AUC':>9}  {'FD all':>8}  {'ratio':>5}  "
          f"{'FD local':>8}  {'FD geometry':>11}  {'joint probe':>11}  {'hand-relative':>13}")
    base = rows[0][3]
    for spec, n, auc, fd, fd_local, fd_ctx, joint_auc, rel_auc in rows:
        print(f"{spec:>{width}}  {n:5d}  {auc:9.3f}  {fd:8.1f}  {fd / base:5.2f}  {fd_local:8.1f}  {fd_ctx:11.2f}"
              f"  {joint_auc:11.3f}  {rel_auc:13.3f}")
    print(f"\n{time.time() - t0:.0f} s, torch threads 1, load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
