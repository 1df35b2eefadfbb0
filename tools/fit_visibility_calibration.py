"""Fit a model's visibility calibration on labelled real hands, with leave-one-hand-out figures.

    python tools/fit_visibility_calibration.py [--model lite] [--labelled ../shared/data/real-hands/readable.jsonl]
                                               [--write src/handvis/assets/lite]

One parameter, a constant added to every visible logit (``models/visibility_calibration.py``: the
correction for the renders' prior of hidden joints against real photos'), fitted by maximum
likelihood on the labelled joints.  Each hand is read as ``handvis predict`` reads it: at the file's
``keypoints`` when the record has ``keypoints_from`` (readable.jsonl's are predict's, frozen), else
at the model's own landmarks.  Printed: the head as trained, the leave-one-hand-out figures (each
hand scored with the constant fitted on the other hands: the honest estimate for hands not seen),
and the figures of the constant fitted on every hand (in-sample).  ``--write`` stores that constant,
with how it was fitted and its cross-validated figures, in the model folder's config.json.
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
from handvis.models.visibility_calibration import CONFIG_KEY, VisibilityCalibration, cross_validated, fit_bias

HERE = Path(__file__).resolve().parent
DEFAULT_LABELLED = HERE.parent.parent / "shared" / "data" / "real-hands" / "readable.jsonl"


def labelled_logits(net, labelled: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """(logits (N, 21) of the net as it is, targets, mask, ids) of the labelled hands of a JSON-lines file."""
    rows = [json.loads(x) for x in labelled.read_text().splitlines() if x.strip()]
    rows = [r for r in rows if r.get("visible") is not None]
    logits = []
    for r in rows:
        img = cv2.cvtColor(cv2.imread(str(labelled.parent / r["image"])), cv2.COLOR_BGR2RGB)
        crops, (win,) = C.crop_hands(img, np.array([r["box_xyxy"]], float), np.array([r.get("side") != "left"]))
        kp = None
        if r.get("keypoints_from") and r.get("keypoints") is not None:
            kp = torch.as_tensor(C.image_to_crop(np.asarray(r["keypoints"], float), win)[None], dtype=torch.float32)
        with torch.no_grad():
            logits.append(net.outputs_and_landmarks(C.to_tensor(crops), kp)[0]["visible"][0].double().numpy())
    target = np.array([[0 if v is None else v for v in r["visible"]] for r in rows], float)
    mask = np.array([[v is not None for v in r["visible"]] for r in rows], float)
    return np.stack(logits), target, mask, [str(r.get("id", i)) for i, r in enumerate(rows)]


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
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not args.labelled.is_file():
        print(f"labelled hands not found: {args.labelled}", file=sys.stderr)
        return 2
    net = handvis.load_model(args.model)
    net.calibration = None
    z, t, m, ids = labelled_logits(net, args.labelled)
    cv, folds = cross_validated(z, t, m)
    bias = fit_bias(z, t, m)
    rows = {"as trained": figures(z, t, m), "leave-one-hand-out": figures(cv, t, m),
            "fitted on all hands": figures(z + bias, t, m)}
    print(f"{args.labelled}: {len(ids)} hands, {int(m.sum())} labelled joints, {int(((t < 0.5) & (m > 0.5)).sum())} "
          f"occluded; bias {bias:+.3f} (folds {folds.min():+.3f} .. {folds.max():+.3f})")
    keys = list(rows["as trained"])
    print(f"{'':>20}  " + "  ".join(f"{k:>15}" for k in keys))
    for name, row in rows.items():
        print(f"{name:>20}  " + "  ".join(f"{row[k]:15.3f}" for k in keys))
    if args.write is not None:
        cfg_path = args.write / "config.json"
        config = json.loads(cfg_path.read_text())
        fitted = {"method": "one bias on the visible logit, maximum likelihood", "data": args.labelled.name,
                  "read_at": "the file's keypoints (keypoints_from), else the model's own landmarks",
                  "hands": len(ids), "joints": int(m.sum()), "occluded": int(((t < 0.5) & (m > 0.5)).sum()),
                  "bias_folds": [round(float(folds.min()), 4), round(float(folds.max()), 4)],
                  "leave_one_hand_out": rows["leave-one-hand-out"], "as_trained": rows["as trained"],
                  "command": "python tools/fit_visibility_calibration.py --write " + str(args.write)}
        config[CONFIG_KEY] = VisibilityCalibration(bias=round(bias, 4), fitted=fitted).to_dict()
        write_json(cfg_path, config)
        print(f"wrote {CONFIG_KEY} into {cfg_path}")
    print(f"torch threads {args.threads}, load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
