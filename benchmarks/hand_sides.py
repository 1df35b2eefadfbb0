"""How often a hand's side is wrong on real footage, and what a wrong side costs the embedded model.

    python benchmarks/hand_sides.py [--footage ../shared/data/pose2sim-demo] [--renders data/synth]

1. Footage (pose2sim-demo, no hand labels): ``handvis capture`` settles each hand's side by
   multi-view geometry (3D hands anchored to the triangulated body wrists). Every hand view it
   used is compared with two single-view sides from the capture's own detector
   (``BodyGuidedHandsDetector`` in video mode, as capture runs it): MediaPipe Hands' handedness
   (how the hand looks, ``extra["looks_right"]``) and the side of the body wrist the hand is at
   (``body_side``, what the detector gives since this change; "-" where the hand is at neither
   wrist). Baseline: the handedness.
2. Renders (``--renders``, a ``handvis synth`` folder; optional): ``lite`` on ``VAL_synth_img``
   with the true sides and with every side swapped (a wrong side mirrors its crop the wrong way).
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def footage_table(footage: Path, frames: int | None) -> None:
    from handvis.capture.run import run_capture
    from handvis.detectors.body_guided import BodyGuidedHandsDetector, body_side
    from handvis.inference.video import read_frames

    videos = sorted(footage.glob("cam*.mp4"))
    calib = next(iter(sorted(footage.glob("*.qca.txt")) + sorted(footage.glob("*.toml"))))
    with tempfile.TemporaryDirectory() as tmp:
        result = run_capture(videos, calib, Path(tmp), max_frames=frames, progress=False, write=False,
                             overlays=False, plot=False, log=lambda *_: None)
    sides = [str(s) == "right" for s in result.side]  # result hand index -> is_right
    print(f"\n{footage.name}: {len(videos)} cameras, {result.points_2d.shape[0]} frames; hand views capture used, "
          "by whose side agrees with capture's multi-view side")
    print(f"{'camera':>8} {'hand views':>11} {'handedness wrong':>17} {'body wrist wrong':>17} {'at no wrist':>12} "
          f"{'detector wrong':>15}")
    total = {"n": 0, "looks": 0, "final": 0}
    for v, video in enumerate(videos):
        det = BodyGuidedHandsDetector(video=True, whole_frame="fallback", max_hands=2)
        found = {}
        for k, frame in read_frames(video, max_frames=None if frames is None else frames + int(result.offsets[v])):
            found[k] = [(d.keypoints, d.extra["looks_right"], body_side(d.keypoints, det.body)) for d in det(frame)]
        det.close()
        n = looks_wrong = body_wrong = no_wrist = final_wrong = 0
        for f in range(result.points_2d.shape[0]):
            for h in range(2):
                pts = result.points_2d[f, v, h]
                if not np.isfinite(pts).all():
                    continue
                match = [c for c in found.get(f + int(result.offsets[v]), []) if np.abs(c[0] - pts).max() < 1e-3]
                if not match:
                    continue
                _, looks, at = match[0]
                n += 1
                looks_wrong += looks != sides[h]
                if at is None:
                    no_wrist += 1
                else:
                    body_wrong += at != sides[h]
                final_wrong += (looks if at is None else at) != sides[h]  # the detector's rule
        pct = lambda x, m=None: f"{x} ({100 * x / max(n if m is None else m, 1):.0f} %)"  # noqa: E731
        print(f"{result.camera_names[v]:>8} {n:>11} {pct(looks_wrong):>17} {pct(body_wrong, n - no_wrist):>17} "
              f"{no_wrist:>12} {pct(final_wrong):>15}")
        total["n"] += n
        total["looks"] += looks_wrong
        total["final"] += final_wrong
    print(f"{'all':>8} {total['n']:>11} {total['looks']:>17} {'':>17} {'':>12} {total['final']:>15}")


def renders_table(root: Path, limit: int = 494) -> None:
    import cv2
    import torch

    import handvis
    from handvis import metrics as M

    net = handvis.load_model("lite").eval()
    probs = {True: [], False: []}
    target = []
    for js in sorted((root / "VAL_synth_img").glob("*.json"))[:limit]:
        a = json.loads(js.read_text())
        img = cv2.cvtColor(cv2.imread(str(js.with_suffix(".jpg"))), cv2.COLOR_BGR2RGB)
        box, right = np.asarray(a["bbox"], float), js.stem.endswith("_r")
        target.append((np.asarray(a["existence"]) > 0.5) & (np.asarray(a["occlusion"]) < 0.5))
        with torch.no_grad():
            for true_side in (True, False):
                probs[true_side].append(net.predict(img, box[None], [right if true_side else not right])[0])
    t = np.asarray(target, float)
    print(f"\nlite on {len(t)} VAL_synth_img renders: mAP / within-hand ROC-AUC / F1@0.5")
    for true_side, label in ((True, "true sides"), (False, "every side swapped")):
        r = M.visibility_metrics(np.asarray(probs[true_side]), t, np.ones_like(t))
        print(f"  {label:>20}: {r['mAP']:.3f} / {r['within_hand_auc']:.3f} / {r['f1']:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--footage", type=Path, default=HERE.parent.parent / "shared" / "data" / "pose2sim-demo")
    ap.add_argument("--frames", type=int, default=None, help="frames of each video (default: all)")
    ap.add_argument("--renders", type=Path, help="a `handvis synth` folder with VAL_synth_img (optional)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    footage_table(args.footage, args.frames)
    if args.renders is not None:
        renders_table(args.renders)


if __name__ == "__main__":
    main()
