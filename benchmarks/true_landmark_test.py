"""What would a model do if its landmarks were as good as on real hands? Held-out renders, tokens on their true joints.

    python benchmarks/true_landmark_test.py --root data/synth [--models lite,<folder>] [--noise 0.12 0.25]

For joint-token models (``lite``): the renders of ``TEST_synth_img`` (never trained on) are read
with their true 3D joints (``joints_3d``/``K``, written by ``handvis synth``), jittered by
``--noise`` (std in wrist-to-middle-knuckle lengths for x/y and depth; the default is about the
landmark network's error on real hands, ``benchmarks/landmark_error.py``), and the tokens are built
on those joints instead of the network's own.  Printed per model: mAP and within-hand ROC-AUC on
the network's own landmarks (the path every image takes) and on the true ones with and without
noise.  The noise is seeded per hand, so two models see the same joints.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
import torch


def predictions(net, dataset, noise: tuple[float, float] | None, batch: int = 64) -> np.ndarray:
    """(N, 21) visibility of ``net`` on ``dataset``: own landmarks (noise None) or the true ones, jittered."""
    from handvis.data.base import collate
    from handvis.models.joint_tokens import jitter_landmarks

    out = []
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch, collate_fn=collate)
    with torch.inference_mode():
        for b in loader:
            if noise is None:
                tokens = net.backbone(b["image"])
            else:
                points = jitter_landmarks(b["keypoints_3d"], b["ids"], xy=noise[0], z=noise[1], seed=0)
                tokens = net.backbone.features_and_landmarks(b["image"], landmarks=points)[0]
            out.append(torch.sigmoid(net.head.forward_outputs(tokens)["visible"]).numpy())
    return np.concatenate(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", required=True, help="a `handvis synth` output folder (with joints_3d in its JSONs)")
    ap.add_argument("--subset", default="TEST_synth_img")
    ap.add_argument("--models", default="lite", help="comma-separated joint-token model names or folders")
    ap.add_argument("--noise", type=float, nargs=2, default=(0.12, 0.25), metavar=("XY", "Z"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    import handvis
    from handvis import metrics as M
    from handvis.data import build_dataset

    ds = build_dataset("hint", args.root, subsets=[args.subset], augment="none")
    if not any(r.depth is not None for r in ds.records):
        print(f"{args.root}/{args.subset}: no joints_3d in the annotations (render them with this handvis)",
              file=sys.stderr)
        return 2
    labels = ds.labels()
    conditions = (("own landmarks", None), ("true joints", (0.0, 0.0)),
                  (f"true + noise {args.noise[0]:g}/{args.noise[1]:g}", tuple(args.noise)))
    print(f"{len(ds)} hands of {args.subset}; mAP / within-hand ROC-AUC")
    print(f"{'model':>28}  " + "  ".join(f"{name:>24}" for name, _ in conditions))
    for name in [m for m in args.models.split(",") if m]:
        net = handvis.load_model(name).eval()
        if not getattr(net.backbone, "accepts_landmarks", False):
            print(f"{name}: not a joint-token model, skipped", file=sys.stderr)
            continue
        cells = []
        for _, noise in conditions:
            m = M.visibility_metrics(predictions(net, ds, noise), labels["target"], labels["mask"])
            cells.append(f"{m['mAP']:.3f} / {m['within_hand_auc']:.3f}")
        print(f"{name:>28}  " + "  ".join(f"{c:>24}" for c in cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
