"""Would better 2D keypoints from the same network help capture? Each hand capture found is read again
by MediaPipe's landmark network (handvis's PyTorch port) on the crop its own keypoints give (MediaPipe's
tracker reads a frame on the crop of the *previous* frame's hand, which lags at 6 fps), and on mirrored,
scaled and rotated copies of that crop (test-time augmentation); the reads replace or join MediaPipe's
keypoints and capture reconstructs again on the same frames.

    OMP_NUM_THREADS=1 python benchmarks/capture.py --out capture-benchmark      # detections, once
    OMP_NUM_THREADS=1 python benchmarks/keypoint_reread.py --bench capture-benchmark [--only NAME ...]

Prints per recording: reprojection mean / median and leave-one-view-out median (all frames and the odd,
held-out ones) for each keypoint source, with uniform and camera-noise weights, and the time the reads
took (CPU capability and load stated). MediaPipe's own keypoints are the baseline row of each table.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "src"))
sys.path.insert(0, str(HERE))

from capture import SHARED, recordings  # noqa: E402  (benchmarks/capture.py: the same recordings)

# name -> (scale of the crop's side, extra rotation (rad), mirrored)
VARIANTS = {"crop": (1.0, 0.0, False), "mirrored": (1.0, 0.0, True), "x1.1": (1.1, 0.0, False),
            "x0.9": (0.9, 0.0, False), "+10 deg": (1.0, np.radians(10), False), "-10 deg": (1.0, np.radians(-10), False)}
# row label -> the keypoint sources averaged ("mediapipe" = the detector's own); 3 or more: median
SOURCES = {"mediapipe (capture's keypoints)": ["mediapipe"], "re-read on its own crop": ["crop"],
           "mediapipe + re-read": ["mediapipe", "crop"], "re-read + mirrored": ["crop", "mirrored"],
           "median of the 6 reads": list(VARIANTS), "median of mediapipe + the 6 reads": ["mediapipe", *VARIANTS]}


def load_detections(path: Path):
    from handvis.capture.detect import ViewDetections

    with np.load(path, allow_pickle=False) as z:
        vals = {fl.name: z[fl.name] for fl in dataclasses.fields(ViewDetections)}
    vals["width"], vals["height"], vals["fps"] = int(vals["width"]), int(vals["height"]), float(vals["fps"])
    return ViewDetections(**vals)


def reread(video: Path, hands: np.ndarray, net) -> dict[str, np.ndarray]:
    """hands (F, K, 21, 2) px -> {variant: (F, K, 21, 2) px} read by the landmark network."""
    import torch

    from handvis.detectors.second_look import hand_roi, roi_crop, roi_to_image
    from handvis.inference.video import read_frames

    out = {k: np.full(hands.shape, np.nan) for k in VARIANTS}
    for f, rgb in read_frames(video, strict=False):
        if f >= len(hands):
            break
        ks = np.flatnonzero(np.isfinite(hands[f, :, 0, 0]))
        if not len(ks):
            continue
        crops, maps, meta = [], [], []
        for k in ks:
            centre, side, angle = hand_roi(hands[f, k])
            for name, (scale, turn, mirrored) in VARIANTS.items():
                crop = roi_crop(rgb, centre, side * scale, angle + turn)
                crops.append(np.ascontiguousarray(crop[:, ::-1]) if mirrored else crop)
                maps.append(roi_to_image(centre, side * scale, angle + turn))
                meta.append((k, name, mirrored))
        x = torch.as_tensor(np.stack(crops)).permute(0, 3, 1, 2).float() / 255.0
        with torch.inference_mode():
            lm = net(x, return_landmarks=True)[1]["landmarks"][..., :2].float().numpy()
        for i, (k, name, mirrored) in enumerate(meta):
            p = lm[i].copy()
            if mirrored:
                p[:, 0] = crops[i].shape[1] - 1 - p[:, 0]
            out[name][f, k] = p @ maps[i][:, :2].T + maps[i][:, 2]
    return out


def with_keypoints(dets, reads, sources):
    out = []
    for d, r in zip(dets, reads):
        stack = np.stack([d.hands if s == "mediapipe" else r[s] for s in sources])
        h = np.nanmedian(stack, 0) if len(stack) > 2 else stack.mean(0)
        out.append(dataclasses.replace(d, hands=np.where(np.isfinite(d.hands), h, np.nan)))
    return out


def main() -> None:
    import torch

    from handvis.capture.run import reconstruct
    from handvis.models.mediapipe_hand import load_mediapipe_hand_backbone
    from handvis.triangulation.calibration import load_calibration

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", type=Path, default=SHARED)
    ap.add_argument("--bench", type=Path, default=Path("capture-benchmark"), help="benchmarks/capture.py's --out")
    ap.add_argument("--only", nargs="+", help="recordings (default: those with detections in --bench)")
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    warnings.simplefilter("ignore", RuntimeWarning)
    print(f"CPU: {torch.backends.cpu.get_cpu_capability()}, {os.cpu_count()} cores; torch threads {torch.get_num_threads()}")
    net = load_mediapipe_hand_backbone()
    recs = recordings(args.shared, args.bench)
    for name in args.only or [n for n in recs if "detections_of" not in recs[n]]:
        rec = recs[name]
        folder = args.bench / name
        if not (folder / "hands3d.npz").is_file():
            print(f"\n## {name}: no capture output in {folder} (run benchmarks/capture.py first), skipped")
            continue
        with np.load(folder / "hands3d.npz", allow_pickle=False) as z:   # the cameras and offsets capture used
            cameras, offsets = [str(c) for c in z["camera_names"]], [int(o) for o in z["offsets"]]
        videos = {Path(v).stem: Path(v) for v in rec["videos"]}
        if "resample" in rec:
            videos = {c: args.bench / "videos" / name / v.name for c, v in videos.items()}
        videos = [videos[c] for c in cameras]
        dets = [load_detections(folder / "cache" / f"{c}.npz") for c in cameras]
        full = load_calibration(rec["calibration"])
        rig = full.subset([list(full.names).index(c) for c in cameras])
        load0, t0 = os.getloadavg()[0], time.perf_counter()
        reads = [reread(v, d.hands, net) for v, d in zip(videos, dets)]
        took = time.perf_counter() - t0
        n = int(sum(np.isfinite(d.hands[:, :, 0, 0]).sum() for d in dets))
        print(f"\n## {name}: {n} hands read {len(VARIANTS)} ways in {took:.0f} s ({1000 * took / max(n * len(VARIANTS), 1):.1f} ms "
              f"per read, crop included; load {load0:.1f} -> {os.getloadavg()[0]:.1f}); offsets {offsets}")
        print("| keypoints | weights | reprojection mean / median (px) | leave-one-view-out median: all / held-out (px) |")
        print("|---|---|---|---|")
        for weights in ("uniform", "camera-noise"):
            for label, sources in SOURCES.items():
                r = reconstruct(with_keypoints(dets, reads, sources), rig, offsets=offsets,
                                weights=weights, log=lambda *_: None)   # the default filter for the frame rate
                print(f"| {label} | {weights} | {np.nanmean(r.reprojection):.2f} / {np.nanmedian(r.reprojection):.2f} | "
                      f"{np.nanmedian(r.leave_one_out):.2f} / {np.nanmedian(r.leave_one_out[1::2]):.2f} |", flush=True)


if __name__ == "__main__":
    main()
