"""How far are the landmark network's joints from the truth, on renders and on real hands?

    python benchmarks/landmark_error.py [--renders data/synth --subset TEST_synth_img] [--shared ../shared/data]

The embedded ``lite`` model reads visibility from geometry built on MediaPipe's predicted
landmarks.  This prints, per data set, the per-hand median distance between predicted and true
2D joints, in units of the hand's wrist-to-middle-knuckle length (quantiles over hands), with
MediaPipe's hand flag.  It is what sets ``data.landmark_noise`` in ``configs/lite.yaml``: the
renders' landmarks are far worse than real hands' (so a head trained on them alone learns to
distrust the geometry), and the noise added to the renders' true joints is sized like the real
error.  Baseline rows: the same hands with the true joints (error 0 by definition is not
printed) and a "mean hand" that puts the joints at their average crop position.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

HERE = Path(__file__).resolve().parent
DEFAULT_SHARED = HERE.parent.parent / "shared" / "data"


def hand_errors(backbone, image: np.ndarray, box, is_right: bool, keypoints: np.ndarray) -> tuple[float, float, np.ndarray]:
    """(median error / hand scale, hand flag, true joints in crop pixels (21, 2))."""
    from handvis import crop as C

    crops, windows = C.crop_hands(image, np.asarray([box], float), [is_right])
    with torch.inference_mode():
        heads = backbone.landmarks(C.to_tensor(crops))
    predicted = (heads["landmarks"][0, :, :2].numpy() + 0.5) * C.CROP_SIZE / 224 - 0.5
    truth = C.image_to_crop(np.asarray(keypoints, float), windows[0])
    scale = max(np.linalg.norm(truth[9] - truth[0]), 1e-6)
    return float(np.median(np.linalg.norm(predicted - truth, axis=1)) / scale), float(heads["hand_flag"][0]), truth


def render_rows(root: Path, subset: str, limit: int):
    for js in sorted((root / subset).glob("*.json"))[:limit]:
        ann = json.loads(js.read_text())
        img = cv2.cvtColor(cv2.imread(str(js.with_suffix(".jpg"))), cv2.COLOR_BGR2RGB)
        yield "renders", img, ann["bbox"], js.stem.endswith("_r"), ann["keypoints"]


def real_rows(shared: Path):
    root = shared / "real-hands"
    for line in (root / "hands.jsonl").read_text().splitlines():
        r = json.loads(line)
        if any(k is None for k in r["keypoints"]):
            continue
        source = r["source"].split(" ")[0]
        if source.startswith("coco") and r.get("visible") is None:
            continue
        img = cv2.cvtColor(cv2.imread(str(root / r["image"])), cv2.COLOR_BGR2RGB)
        yield source, img, r["box_xyxy"], r.get("side") != "left", r["keypoints"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--renders", type=Path, default=None, help="a `handvis synth` output folder")
    ap.add_argument("--subset", default="TEST_synth_img")
    ap.add_argument("--limit", type=int, default=400, help="renders to use")
    ap.add_argument("--shared", type=Path, default=DEFAULT_SHARED)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    import handvis

    backbone = handvis.load_model("lite").backbone
    groups: dict[str, list] = {}
    rows = list(real_rows(args.shared)) if (args.shared / "real-hands").is_dir() else []
    if args.renders is not None:
        rows += list(render_rows(args.renders, args.subset, args.limit))
    if not rows:
        print("nothing to measure: pass --renders and/or --shared", file=sys.stderr)
        return 2
    for name, img, box, right, kp in rows:
        groups.setdefault(name, []).append(hand_errors(backbone, img, box, right, np.asarray(kp, float)))
    print(f"{'data':>28} {'hands':>6} {'median error / hand scale: p25':>32} {'p50':>6} {'p75':>6}"
          f" {'mean-hand p50':>14} {'hand flag p50':>14}")
    for name, res in groups.items():
        err = np.array([r[0] for r in res])
        flag = np.array([r[1] for r in res])
        truth = np.stack([r[2] for r in res])
        scale = np.linalg.norm(truth[:, 9] - truth[:, 0], axis=1)
        mean_hand = np.median(np.linalg.norm(truth - truth.mean(0), axis=2), axis=1) / scale
        q = np.quantile(err, [0.25, 0.5, 0.75])
        print(f"{name:>28} {len(res):>6} {q[0]:>32.2f} {q[1]:>6.2f} {q[2]:>6.2f} {np.median(mean_hand):>14.2f}"
              f" {np.median(flag):>14.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
