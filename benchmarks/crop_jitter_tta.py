"""Does averaging `lite` over jittered crops (test-time augmentation) rank real hands' joints better?

    python benchmarks/crop_jitter_tta.py [--labelled ../shared/data/real-hands/readable.jsonl]

Each labelled hand is read at its file's keypoints (as ``handvis predict`` does) in crops whose box is
scaled (0.9, 1.1, 1.2) or shifted (6 % of its side, four ways); rows: each crop alone (the first, the
box as given, is the baseline) and the mean logit over groups of them. Columns as
``benchmarks/real_hands.py`` (within-hand ROC-AUC, AP of the occluded class, F1@0.5 against calling
every joint visible, ECE).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "src"))
sys.path.insert(0, str(HERE))

from real_hands import DEFAULT_SHARED, labelled_keypoints  # noqa: E402

# name -> (box scale, shift x, shift y) in units of the box's longer side
CROPS = {"box as given (baseline)": (1.0, 0, 0), "scaled 0.9": (0.9, 0, 0), "scaled 1.1": (1.1, 0, 0),
         "scaled 1.2": (1.2, 0, 0), "shifted +x": (1.0, 0.06, 0), "shifted -x": (1.0, -0.06, 0),
         "shifted +y": (1.0, 0, 0.06), "shifted -y": (1.0, 0, -0.06)}
GROUPS = {"mean logit: given + scaled 0.9, 1.1": [0, 1, 2], "mean logit: given + 4 shifts": [0, 4, 5, 6, 7],
          "mean logit: all 8": list(range(8))}


def main() -> None:
    import handvis
    from handvis import metrics as M

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--labelled", type=Path, default=DEFAULT_SHARED / "real-hands" / "readable.jsonl")
    args = ap.parse_args()
    net = handvis.load_model("lite")
    rows = [json.loads(line) for line in args.labelled.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r.get("visible") is not None]
    probs = {name: [] for name in CROPS}
    for r in rows:
        img = cv2.cvtColor(cv2.imread(str(args.labelled.parent / r["image"])), cv2.COLOR_BGR2RGB)
        box = np.array(r["box_xyxy"], float)
        centre, size = (box[:2] + box[2:]) / 2, box[2:] - box[:2]
        for name, (scale, dx, dy) in CROPS.items():
            c = centre + np.array([dx, dy]) * size.max()
            moved = np.concatenate([c - size * scale / 2, c + size * scale / 2])[None]
            probs[name].append(net.predict(img, moved, np.array([r.get("side") != "left"]),
                                           keypoints=labelled_keypoints(r))[0])
    target = np.array([[0 if v is None else v for v in r["visible"]] for r in rows])
    mask = np.array([[v is not None for v in r["visible"]] for r in rows])
    logits = {k: np.log(np.clip(np.array(v), 1e-6, 1 - 1e-6) / np.clip(1 - np.array(v), 1e-6, 1)) for k, v in probs.items()}
    names = list(CROPS)
    table = {k: 1 / (1 + np.exp(-logits[k])) for k in names}
    for label, idx in GROUPS.items():
        table[label] = 1 / (1 + np.exp(-np.mean([logits[names[i]] for i in idx], 0)))
    print(f"{args.labelled.name}: {len(rows)} hands, {int(mask.sum())} labelled joints, {int((mask & (target == 0)).sum())} occluded")
    print("| crops | within-hand ROC-AUC | AP(occluded) | F1@0.5 (all visible) | ECE |")
    print("|---|---|---|---|---|")
    for label, p in table.items():
        m = M.visibility_metrics(p, target, mask)
        print(f"| {label} | {m['within_hand_auc']:.3f} | {m['ap_occluded']:.3f} | {m['f1']:.3f} ({m['f1_all_visible']:.3f}) | "
              f"{m['ece']:.3f} |")


if __name__ == "__main__":
    main()
