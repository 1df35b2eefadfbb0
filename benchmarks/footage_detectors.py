"""Which detector finds the hands of real full-body footage: MediaPipe Hands on the whole frame
(`--detector mediapipe`) against hands found around MediaPipe Pose's wrists (`--detector body`).

    python benchmarks/footage_detectors.py [--footage ../shared/data/pose2sim-demo] [--frames 100]

The footage has no hand labels, so a detection counts as "at a wrist" when its wrist keypoint
lies within 60 px of a body wrist of MediaPipe Pose (run once per frame for both rows; in these
1080x1920 frames hands are 40-80 px); "wrists with a hand" counts the body wrists in the frame
that have a detection at them. Both detectors run in video mode, as `handvis predict` runs them
on a video. Time is per frame, the whole-frame detector is the baseline.

A second table runs both on the close-up photos of ``real-hands`` (Panoptic and FreiHAND, each
at its size and at 2x; static mode): the body-guided detector must not lose the hands that the
whole-frame one finds where MediaPipe Pose finds no person, or a wrong one.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
AT_WRIST_PX = 60.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--footage", type=Path, default=HERE.parent.parent / "shared" / "data" / "pose2sim-demo")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--photos", type=Path, default=HERE.parent.parent / "shared" / "data" / "real-hands" / "images")
    args = ap.parse_args()

    from handvis.detectors import make_detector
    from handvis.detectors.body_guided import BODY_WRIST
    from handvis.inference.video import read_frames

    videos = sorted(args.footage.glob("cam*.mp4"))
    if not videos:
        raise SystemExit(f"{args.footage}: no cam*.mp4 videos")
    rows = {"mediapipe (whole frame, baseline)": "mediapipe", "body (around Pose's wrists)": "body"}
    totals = {name: np.zeros(5) for name in rows}  # detections, at a wrist, wrists, wrists with a hand, seconds
    frames_seen = 0
    for video in videos:
        dets = {name: make_detector(kind, video=True) for name, kind in rows.items()}
        body = dets["body (around Pose's wrists)"]
        for _, frame in read_frames(video, max_frames=args.frames):
            frames_seen += 1
            found = {}
            for name, det in dets.items():
                t0 = time.perf_counter()
                found[name] = det(frame)
                totals[name][4] += time.perf_counter() - t0
            wrists = body.body[[BODY_WRIST["left"], BODY_WRIST["right"]]]
            wrists = wrists[np.isfinite(wrists).all(1)]
            for name, hands in found.items():
                at = [np.linalg.norm(wrists - h.keypoints[0], axis=1) if len(wrists) else np.full(0, np.inf)
                      for h in hands]
                totals[name][0] += len(hands)
                totals[name][1] += sum(bool(len(d)) and d.min() < AT_WRIST_PX for d in at)
                totals[name][2] += len(wrists)
                totals[name][3] += sum(any(d[k] < AT_WRIST_PX for d in at) for k in range(len(wrists)))
        for det in dets.values():
            det.close()
    print(f"{len(videos)} videos, {frames_seen} frames, load average {os.getloadavg()[0]:.1f}")
    print(f"{'detector':>36}  {'detections':>10}  {'at a wrist':>10}  {'wrists with a hand':>20}  "
          f"{'ms/frame':>9}  {'x baseline':>10}")
    base = None
    for name, (n, at, wr, hit, sec) in totals.items():
        ms = 1000 * sec / max(frames_seen, 1)
        base = base or ms
        print(f"{name:>36}  {int(n):>10}  {int(at):>10}  {f'{int(hit)} / {int(wr)}':>20}  {ms:9.1f}  {ms / base:10.2f}")
    photos(args.photos, rows)


def photos(folder: Path, rows: dict[str, str]) -> None:
    import cv2

    from handvis.detectors import make_detector

    files = [f for sub in ("panoptic", "freihand") for f in sorted((folder / sub).glob("*.jpg"))]
    if not files:
        print(f"{folder}: no panoptic/ or freihand/ photos; second table skipped")
        return
    dets = {name: make_detector(kind) for name, kind in rows.items()}
    counts = {name: [0, 0] for name in rows}   # images with a hand, hands
    n = 0
    for f in files:
        image = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB)
        for scale in (1, 2):
            x = image if scale == 1 else cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
            n += 1
            for name, det in dets.items():
                k = len(det(x))
                counts[name][0] += k > 0
                counts[name][1] += k
    print(f"\nclose-up photos ({len(files)} images at 1x and 2x)")
    print(f"{'detector':>36}  {'images with a hand':>18}  {'hands':>6}")
    for name, (with_hand, hands) in counts.items():
        print(f"{name:>36}  {f'{with_hand} / {n}':>18}  {hands:>6}")


if __name__ == "__main__":
    main()
