"""Fit a model's visibility calibration on labelled real hands, with leave-one-hand-out figures.

    python tools/fit_visibility_calibration.py [--model lite] [--labelled ../shared/data/real-hands/readable.jsonl]
                                               [--write src/handvis/assets/lite [--geometry]] [--with-scale]

Up to three numbers (``models/visibility_calibration.py``), fitted by maximum likelihood on the
labelled joints in two stages: a constant added to every visible logit (the correction for the
renders' prior of hidden joints against real photos'), then, for the hands read at given keypoints,
a weight on the ray cast's own vote and a second constant (written only with ``--geometry``).  Each hand is read as ``handvis predict`` reads it: at the
file's ``keypoints`` when the record has ``keypoints_from`` (readable.jsonl's are predict's, frozen),
else at the model's own landmarks.  Printed: the head as trained, the leave-one-hand-out figures
(each hand scored with numbers fitted on the other hands, both stages: the honest estimate for hands
not seen) of the bias alone and of the bias with the vote, and the in-sample figures of the numbers
fitted on every hand, and whether the vote's gain is spread over the hands.  ``--write`` stores the
bias (and with ``--geometry`` the vote), with how they were fitted and their cross-validated
figures, in the model folder's config.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

import handvis
from handvis import crop as C
from handvis import metrics as M
from handvis.io.atomic import write_json
from handvis.models.visibility_calibration import CONFIG_KEY, VisibilityCalibration, fit_bias

HERE = Path(__file__).resolve().parent
DEFAULT_LABELLED = HERE.parent.parent / "shared" / "data" / "real-hands" / "readable.jsonl"


def labelled_logits(net, labelled: Path) -> dict:
    """The labelled hands of a JSON-lines file through the net as it is (no calibration): logits (N, 21),
    the ray cast's vote (N, 21), given (N,) whether the hand was read at the file's keypoints,
    target, mask (N, 21), ids."""
    rows = [json.loads(x) for x in labelled.read_text().splitlines() if x.strip()]
    rows = [r for r in rows if r.get("visible") is not None]
    logits, votes, given, own, own_votes = [], [], [], [], []
    for r in rows:
        img = cv2.cvtColor(cv2.imread(str(labelled.parent / r["image"])), cv2.COLOR_BGR2RGB)
        crops, (win,) = C.crop_hands(img, np.array([r["box_xyxy"]], float), np.array([r.get("side") != "left"]))
        x = C.to_tensor(crops)
        kp = None
        if r.get("keypoints_from") and r.get("keypoints") is not None:
            kp = torch.as_tensor(C.image_to_crop(np.asarray(r["keypoints"], float), win)[None], dtype=torch.float32)
        with torch.no_grad():
            feats = (net.backbone.features_and_landmarks(x, landmarks=kp) if kp is not None
                     else net.backbone.features_and_landmarks(x))[0]
            logits.append(net.head_outputs(feats)["visible"][0].double().numpy())
            votes.append(net.backbone.geometry_vote(feats)[0].double().numpy())
            feats = net.backbone.features_and_landmarks(x)[0]       # the same hand at the network's own landmarks
            own.append(net.head_outputs(feats)["visible"][0].double().numpy())
            own_votes.append(net.backbone.geometry_vote(feats)[0].double().numpy())
        given.append(kp is not None)
    return {"z": np.stack(logits), "vote": np.stack(votes), "given": np.array(given),
            "z_own": np.stack(own), "vote_own": np.stack(own_votes),
            "t": np.array([[0 if v is None else v for v in r["visible"]] for r in rows], float),
            "m": np.array([[v is not None for v in r["visible"]] for r in rows], float),
            "ids": [str(r.get("id", i)) for i, r in enumerate(rows)]}


def _nll(z, t, m) -> float:
    p = np.clip(1 / (1 + np.exp(-z)), 1e-12, 1 - 1e-12)[m > 0.5]
    return float(-np.sum(np.where(t[m > 0.5] > 0.5, np.log(p), np.log(1 - p))))


def fit_geometry(z, vote, t, m, weights=np.arange(0.0, 0.505, 0.01)) -> tuple[float, float]:
    """(weight, bias) of the best likelihood of sigmoid(z + weight * vote + bias): the weight on a grid,
    the bias fitted for each.  z: the logits already calibrated by the bias of every hand."""
    best = min((_nll(z + w * vote + fit_bias(z + w * vote, t, m), t, m), w) for w in weights)
    w = float(best[1])
    return w, fit_bias(z + w * vote, t, m)


def fit_scale_bias(z, t, m) -> tuple[float, float]:
    """(scale, bias) of the best likelihood: the scale on a grid 0.50-1.50, the bias fitted for each."""
    best = None
    for scale in np.arange(0.5, 1.505, 0.01):
        b = fit_bias(scale * z, t, m)
        p = np.clip(1 / (1 + np.exp(-(scale * z + b))), 1e-12, 1 - 1e-12)[m > 0.5]
        nll = -np.sum(np.where(t[m > 0.5] > 0.5, np.log(p), np.log(1 - p)))
        best = (nll, scale, b) if best is None or nll < best[0] else best
    return best[1], best[2]


def figures(logits, target, mask) -> dict[str, float]:
    m = M.visibility_metrics(1 / (1 + np.exp(-logits)), target, mask)
    return {k: round(float(m[k]), 4) for k in ("within_hand_auc", "roc_auc", "ap_occluded", "mAP", "f1",
                                                 "f1_all_visible", "ece")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="lite", help="model name or folder (its own calibration is ignored)")
    ap.add_argument("--labelled", type=Path, default=DEFAULT_LABELLED)
    ap.add_argument("--write", type=Path, help="model folder whose config.json gets the fitted calibration")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--with-scale", action="store_true", help="also print a scale + bias, leave-one-hand-out")
    ap.add_argument("--geometry", action="store_true",
                    help="--write the vote of the ray cast at given keypoints as well (off in the shipped lite: it "
                         "costs renders read at their own landmarks, docs/calibration.md)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not args.labelled.is_file():
        print(f"labelled hands not found: {args.labelled}", file=sys.stderr)
        return 2
    net = handvis.load_model(args.model)
    net.calibration = None
    d = labelled_logits(net, args.labelled)
    z, vote, given, t, m = d["z"], d["vote"], d["given"], d["t"], d["m"]
    n = len(z)
    bias = fit_bias(z, t, m)
    w, gb = fit_geometry(z[given] + bias, vote[given], t[given], m[given]) if given.any() else (0.0, 0.0)
    cv_bias, cv_both, folds = np.empty_like(z), np.empty_like(z), []
    for i in range(n):                          # leave one hand out: both stages fitted on the others
        rest = np.arange(n) != i
        b_i = fit_bias(z[rest], t[rest], m[rest])
        k = rest & given
        w_i, gb_i = fit_geometry(z[k] + b_i, vote[k], t[k], m[k])
        cv_bias[i] = z[i] + b_i
        cv_both[i] = cv_bias[i] + (w_i * vote[i] + gb_i if given[i] else 0.0)
        folds.append((b_i, w_i, gb_i))
    folds = np.array(folds)
    shipped = z + bias + np.where(given[:, None], w * vote + gb, 0.0)
    rows = {"as trained": figures(z, t, m), "bias, LOHO": figures(cv_bias, t, m),
            "bias + vote, LOHO": figures(cv_both, t, m), "bias + vote, all hands": figures(shipped, t, m)}
    if args.with_scale:  # the two-parameter alternative (a temperature as well), not what --write stores
        cv2_ = np.empty_like(z)
        for i in range(n):
            rest = np.arange(n) != i
            scale, b = fit_scale_bias(z[rest], t[rest], m[rest])
            cv2_[i] = scale * z[i] + b
        rows["scale+bias, LOHO"] = figures(cv2_, t, m)
    occluded = int(((t < 0.5) & (m > 0.5)).sum())
    print(f"{args.labelled}: {n} hands ({int(given.sum())} read at their keypoints), {int(m.sum())} labelled joints, "
          f"{occluded} occluded")
    print(f"bias {bias:+.3f} (folds {folds[:, 0].min():+.3f} .. {folds[:, 0].max():+.3f}); at keypoints: vote weight "
          f"{w:.2f} (folds {folds[:, 1].min():.2f} .. {folds[:, 1].max():.2f}), bias {gb:+.3f} "
          f"(folds {folds[:, 2].min():+.3f} .. {folds[:, 2].max():+.3f})")
    keys = list(rows["as trained"])
    print(f"{'':>24}  " + "  ".join(f"{k:>15}" for k in keys))
    for name, row in rows.items():
        print(f"{name:>24}  " + "  ".join(f"{row[k]:15.3f}" for k in keys))
    z_own, v_own = d["z_own"], d["vote_own"]
    print("the same hands read at the network's own landmarks, with the numbers fitted on all hands:")
    for name, zz in (("as trained", z_own), ("bias", z_own + bias), ("bias + vote", z_own + bias + w * v_own + gb)):
        row = figures(zz, t, m)
        print(f"{name:>24}  " + "  ".join(f"{row[k]:15.3f}" for k in keys))
    # Is the vote's gain spread over hands? Errors at 0.5 hand by hand, and a bootstrap over hands.
    ok = m > 0.5
    err_b = ((cv_bias >= 0) != (t > 0.5)) & ok
    err_v = ((cv_both >= 0) != (t > 0.5)) & ok
    better, worse = int((err_v.sum(1) < err_b.sum(1)).sum()), int((err_v.sum(1) > err_b.sum(1)).sum())
    rng = np.random.default_rng(0)
    gains = []
    for _ in range(2000):
        idx = rng.integers(0, n, n)
        gains.append(figures(cv_both[idx], t[idx], m[idx])["f1"] - figures(cv_bias[idx], t[idx], m[idx])["f1"])
    gains = np.array(gains)
    print(f"errors at 0.5, leave-one-hand-out: bias {int(err_b.sum())}, bias + vote {int(err_v.sum())} ({better} hands "
          f"fewer, {worse} more); F1 gain over 2000 resamples of the hands: mean {gains.mean():+.3f}, 90 % "
          f"{np.quantile(gains, 0.05):+.3f} .. {np.quantile(gains, 0.95):+.3f}, positive in {100 * (gains > 0).mean():.0f} %")
    if args.write is not None:
        cfg_path = args.write / "config.json"
        config = json.loads(cfg_path.read_text())
        method = ("a bias on the visible logit of every hand, then, for hands read at given keypoints, a weight on "
                  "the ray cast's vote and a second bias (maximum likelihood, in that order)" if args.geometry else
                  "one bias on the visible logit, maximum likelihood")
        fitted = {"method": method,
                  "data": args.labelled.name, "hands": n, "read_at_keypoints": int(given.sum()), "joints": int(m.sum()),
                  "occluded": occluded, "folds_bias": [round(float(x), 4) for x in (folds[:, 0].min(), folds[:, 0].max())],
                  "folds_geometry_weight": [round(float(x), 4) for x in (folds[:, 1].min(), folds[:, 1].max())],
                  "leave_one_hand_out": rows["bias + vote, LOHO" if args.geometry else "bias, LOHO"],
                  "leave_one_hand_out_with_the_vote" if not args.geometry else "leave_one_hand_out_bias_only":
                      rows["bias, LOHO" if args.geometry else "bias + vote, LOHO"],
                  "vote_fitted": {"geometry_weight": round(w, 4), "geometry_bias": round(gb, 4)},
                  "as_trained": rows["as trained"],
                  "command": "python tools/fit_visibility_calibration.py --write " + str(args.write)}
        cal = VisibilityCalibration(bias=round(bias, 4), geometry_weight=round(w, 4) if args.geometry else 0.0,
                                    geometry_bias=round(gb, 4) if args.geometry else 0.0, fitted=fitted)
        config[CONFIG_KEY] = cal.to_dict()
        write_json(cfg_path, config)
        print(f"wrote {CONFIG_KEY} into {cfg_path}")
    print(f"torch threads {args.threads}, load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
