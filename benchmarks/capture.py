"""``handvis capture`` on the real pose2sim-demo footage, against the plain route, in one run.

    OMP_NUM_THREADS=1 python benchmarks/capture.py [--data /work/shared/data/pose2sim-demo] [--out DIR]
                                                   [--reuse] [--frames N]

handvis: ``run_capture`` with its defaults (offsets auto, overlays, plot), timed from the
videos to the last file (``--reuse`` keeps the per-view detection cache of an earlier run, so
only the steps after detection are timed again).

Plain route (what a new user would write): MediaPipe Hands on the full frames of every view
(tracking mode, 2 hands), each hand's side from MediaPipe's own label (read the right way round
for unmirrored cameras), every view that has that side, unweighted DLT; the same offsets as
handvis found, so only the hands differ.

Figures, for both, over the joints each route outputs: reprojection error mean / median
against the 2D detections of the views used; leave-one-view-out median (joints with >= 3
views); both hands output (>= 11 joints) in the frames where the body's wrists are visible in
>= 2 views; median distance of the hand's wrist to the wrist triangulated from MediaPipe Pose;
the targets of issue 12 beside them. The machine's load average is printed with the time.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from handvis.capture import metrics
from handvis.capture.run import run_capture
from handvis.triangulation.calibration import load_calibration
from handvis.triangulation import triangulate

DATA = Path("/work/shared/data/pose2sim-demo")
TARGETS = {"offsets": "(0, 0, 4, 0)", "reprojection mean (px)": "<= 40", "reprojection median (px)": "<= 10",
           "leave-one-view-out median (px)": "<= 20", "both hands output": ">= 80 %", "wrist to body wrist (cm)": "<= 5",
           "time (s)": "< 120"}


def plain_detections(video: Path, cache: Path, max_frames: int | None) -> np.ndarray:
    """(F, 2, 21, 2) MediaPipe Hands on full frames: [left, right] by MediaPipe's label, NaN if none."""
    if cache.is_file():
        return np.load(cache)
    import mediapipe as mp
    from tqdm import tqdm

    from handvis.detectors.mediapipe_hands import detection_from_landmarks
    from handvis.inference.video import read_frames

    hands = mp.solutions.hands.Hands(static_image_mode=False, max_num_hands=2, model_complexity=1,
                                     min_detection_confidence=0.3)
    out = []
    for _, frame in tqdm(read_frames(video, max_frames=max_frames, strict=False), desc=f"plain {video.name}",
                         unit="frame"):
        h, w = frame.shape[:2]
        res = hands.process(frame)
        row = np.full((2, 21, 2), np.nan)
        best = np.zeros(2)
        for lms, hd in zip(res.multi_hand_landmarks or [], res.multi_handedness or []):
            kp = np.array([[p.x * w, p.y * h] for p in lms.landmark])
            cat = hd.classification[0]
            det = detection_from_landmarks(kp, cat.label, cat.score)
            s = int(det.is_right)                                    # the side as it looks = the person's
            if cat.score > best[s]:
                row[s], best[s] = kp, cat.score
        out.append(row)
    hands.close()
    arr = np.stack(out)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.save(cache, arr)
    return arr


def plain_route(data: Path, rig, offsets: np.ndarray, out: Path, F: int, max_frames: int | None) -> dict:
    """Figures of the plain route, aligned to the capture's F frames."""
    V = len(rig)
    per_view = [plain_detections(data / f"{rig[v].name}.mp4", out / "plain_cache" / f"{rig[v].name}.npy", max_frames)
                for v in range(V)]
    pts = np.stack([p[int(o):int(o) + F] for p, o in zip(per_view, offsets)], axis=1)   # (F, V, 2, 21, 2)
    pts = np.moveaxis(pts, 2, 1)                                                        # (F, H, V, 21, 2)
    res = triangulate(pts, rig, min_views=2)
    valid = res.valid
    X = np.where(valid[..., None], res.points_3d, np.nan)
    used = np.isfinite(pts[..., 0]) & valid[:, :, None, :]
    p2 = np.moveaxis(pts, 2, 1)                                                         # (F, V, H, 21, 2)
    u2 = np.moveaxis(used, 2, 1)
    reproj = metrics.reprojection_errors(X, p2, u2, rig)
    loo = metrics.leave_one_out_errors(p2, np.ones(u2.shape), u2, rig)
    return {"X": X, "valid": valid, "reproj": reproj, "loo": loo, "views": u2}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--out", type=Path, default=Path("capture-benchmark"))
    ap.add_argument("--reuse", action="store_true", help="keep the detection caches of an earlier run")
    ap.add_argument("--frames", type=int, help="only the first N frames (quick check)")
    args = ap.parse_args()
    os.environ.setdefault("GLOG_minloglevel", "2")
    if not (args.data / "Calib.qca.txt").is_file():
        raise SystemExit(f"no pose2sim-demo footage at {args.data}")
    if not args.reuse:
        import shutil
        shutil.rmtree(args.out / "cache", ignore_errors=True)
    videos = sorted(args.data.glob("cam*.mp4"))
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    res = run_capture(videos, args.data / "Calib.qca.txt", args.out, max_frames=args.frames)
    took = time.perf_counter() - t0
    load1 = os.getloadavg()[0]
    rig = load_calibration(args.data / "Calib.qca.txt").subset([0, 1, 2, 3])
    F = res.points_3d.shape[0]
    plain = plain_route(args.data, rig, res.offsets, args.out, F, args.frames)
    cov_h = metrics.coverage(res.valid, res.seen_views)
    cov_p = metrics.coverage(plain["valid"], res.seen_views)
    wd_h = metrics.wrist_distance(res.points_3d, res.valid, res.body_wrists)
    wd_p = metrics.wrist_distance(plain["X"], plain["valid"], res.body_wrists)
    scale = 0.1 if res.units == "mm" else 100.0                                         # -> cm

    def fig(r, loo, cov, wd, views):
        return {"reprojection mean (px)": np.nanmean(r), "reprojection median (px)": np.nanmedian(r),
                "leave-one-view-out median (px)": np.nanmedian(loo), "leave-one-view-out mean (px)": np.nanmean(loo),
                "both hands output": 100 * cov["both_fraction"], "left hand output": 100 * cov["hand0_fraction"],
                "right hand output": 100 * cov["hand1_fraction"], "wrist to body wrist (cm)": np.nanmedian(wd) * scale,
                "joints output": float(np.isfinite(r).any(1).sum()),
                "views per joint": float(views.sum(1)[views.any(1)].mean())}

    h = fig(res.reprojection, res.leave_one_out, cov_h, wd_h, res.views_used)
    p = fig(plain["reproj"], plain["loo"], cov_p, wd_p, plain["views"])
    print(f"\npose2sim-demo: {len(videos)} videos, {F} common frames; offsets found {tuple(res.offsets.tolist())}"
          f" (target {TARGETS['offsets']}); both hands seen by >= 2 views in {cov_h['both_frames_seen']} frames")
    if res.sync is not None:
        print(res.sync.describe(list(res.camera_names)))
    print(f"handvis capture took {took:.1f} s (target < 120 s) on {os.cpu_count()} CPUs, load average "
          f"{load0:.1f} before / {load1:.1f} after, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}; "
          "steps: " + ", ".join(f"{k} {v:.1f}" for k, v in res.timings.items()))
    hdr = f"{'figure':<32} {'handvis capture':>16} {'plain route':>12} {'target':>8}"
    print(hdr)
    print("-" * len(hdr))
    for k in h:
        unit = " %" if "output" in k and "joints" not in k else ""
        print(f"{k:<32} {h[k]:>14.1f}{unit or '  '} {p[k]:>10.1f}{unit or '  '} {TARGETS.get(k, ''):>8}")
    print("\nplain route: MediaPipe Hands on full frames, its own labels, all views, unweighted DLT, same offsets.")


if __name__ == "__main__":
    main()
