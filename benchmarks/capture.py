"""``handvis capture`` on every real recording we have, against the plain route, in one table.

    OMP_NUM_THREADS=1 python benchmarks/capture.py [--shared /work/shared/data] [--out capture-benchmark]
                                                   [--reuse] [--only NAME ...]

Recordings (``--only`` picks some): ``pose2sim-demo`` (60 fps, full bodies, Qualisys calibration, true
offsets (0, 0, 4, 0)); ``caliscope-charuco`` (6 fps webcams, strong distortion, a board in the hands,
caliscope's calibration, true offsets 0; also run with its ``timestamps.csv``); ``pose2sim-10fps`` and
``pose2sim-6fps``: pose2sim-demo resampled by keeping every 6th / 10th frame, cam03 starting 4 frames
later so that the resampled views are synchronised (true offsets 0).

Routes, each on the same frames (the capture's synchronisation):
- plain: what a new user would write: MediaPipe Hands on the full frames of every view (tracking mode,
  2 hands), each hand's side from MediaPipe's label, every view that has that side, unweighted DLT of
  the undistorted points;
- capture (default flags; the time is of this run, from the videos to the last file, detection
  included unless ``--reuse``), and capture with ``--weights uniform`` / ``visibility`` / ``camera-noise``
  (visibility x each camera's noise, fitted on the even frames);
- oracle: capture whose weights are 1 where a view's joint agrees with the other views (leave-one-view-out
  error below tau = max(8 px, 12 % of the hand's box diagonal)) and 0.05 elsewhere, as in
  ``benchmarks/real_hands.py``; "gain" = (uniform - visibility) / (uniform - oracle) of the
  leave-one-view-out median.

Figures over the joints each route outputs: reprojection error mean / median against the 2D
detections of the views used; leave-one-view-out median (joints with >= 3 views), over all frames and
over the odd frames only (those the camera noise was not fitted on); both hands output
(>= 11 joints) in the frames where the body's wrists are visible in >= 2 views (all frames where no
body is found); median distance of the hand's wrist to the wrist triangulated from MediaPipe Pose.
The CPU (``torch.backends.cpu.get_cpu_capability()``) and the load average are printed with the times.
"""
from __future__ import annotations

import argparse
import os
import shutil
import time
from pathlib import Path

import numpy as np

from handvis.capture import metrics
from handvis.capture.outputs import UNIT_METRES
from handvis.capture.run import run_capture
from handvis.triangulation import triangulate
from handvis.triangulation.calibration import load_calibration

HERE = Path(__file__).resolve().parent
SHARED = HERE.parent.parent / "shared" / "data"


def recordings(shared: Path, out: Path) -> dict[str, dict]:
    p2s, cal = shared / "pose2sim-demo", shared / "caliscope-charuco"
    p2s_videos = [p2s / f"cam0{i}.mp4" for i in range(1, 5)]
    recs = {
        "pose2sim-demo": dict(videos=p2s_videos, calibration=p2s / "Calib.qca.txt", truth=(0, 0, 4, 0)),
        "caliscope-charuco": dict(videos=[cal / f"cam_{i}.mp4" for i in range(4)], calibration=cal / "camera_array.toml",
                                  truth=(0, 0, 0, 0)),
        "caliscope-charuco+timestamps": dict(videos=[cal / f"cam_{i}.mp4" for i in range(4)],
                                             calibration=cal / "camera_array.toml", truth=(0, 0, 0, 0),
                                             timestamps=cal / "timestamps.csv", detections_of="caliscope-charuco"),
    }
    for step, fps in ((6, 10), (10, 6)):
        recs[f"pose2sim-{fps}fps"] = dict(videos=p2s_videos, calibration=p2s / "Calib.qca.txt", truth=(0, 0, 0, 0),
                                          resample=(step, (0, 0, 4, 0)))
    return recs


def resample(videos: list[Path], step: int, starts: tuple[int, ...], folder: Path) -> list[Path]:
    """Every ``step``-th frame of each video from frame ``starts[v]``, at fps / step (same names)."""
    from handvis.inference.video import VideoWriter, read_frames, video_info

    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for video, start in zip(videos, starts):
        path = folder / video.name
        if not path.is_file():
            info = video_info(video)
            tmp = folder / f".{video.name}"
            writer = None
            for k, frame in read_frames(video, strict=False):
                if k >= start and (k - start) % step == 0:
                    if writer is None:
                        writer = VideoWriter(tmp, info.fps / step, (frame.shape[1], frame.shape[0]))
                    writer.write(frame)
            writer.close()
            tmp.rename(path)
        out.append(path)
    return out


def plain_detections(video: Path, cache: Path) -> np.ndarray:
    """(F, 2, 21, 2) MediaPipe Hands on full frames: [left, right] by MediaPipe's label, NaN if none."""
    if cache.is_file():
        return np.load(cache)
    import mediapipe as mp

    from handvis.detectors.mediapipe_hands import detection_from_landmarks
    from handvis.inference.video import read_frames

    hands = mp.solutions.hands.Hands(static_image_mode=False, max_num_hands=2, model_complexity=1,
                                     min_detection_confidence=0.3)
    out = []
    for _, frame in read_frames(video, strict=False):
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


def plain_route(videos: list[Path], rig, frames: np.ndarray, cache: Path) -> dict:
    """The plain route's figures on the capture's frame table frames (F, V)."""
    per_view = [plain_detections(v, cache / f"{v.stem}.npy") for v in videos]
    F, V = frames.shape
    pts = np.full((F, V, 2, 21, 2), np.nan)
    for v, det in enumerate(per_view):
        ok = (frames[:, v] >= 0) & (frames[:, v] < len(det))
        pts[ok, v] = det[frames[ok, v]]
    pts = np.moveaxis(pts, 2, 1)                                                        # (F, H, V, 21, 2)
    res = triangulate(pts, rig, min_views=2)
    valid = res.valid
    X = np.where(valid[..., None], res.points_3d, np.nan)
    used = np.isfinite(pts[..., 0]) & valid[:, :, None, :]
    p2, u2 = np.moveaxis(pts, 2, 1), np.moveaxis(used, 2, 1)                            # (F, V, H, 21, ...)
    return {"X": X, "valid": valid, "reproj": metrics.reprojection_errors(X, p2, u2, rig),
            "loo": metrics.leave_one_out_errors(p2, np.ones(u2.shape), u2, rig), "views": u2}


def oracle(points_2d: np.ndarray, visibility: np.ndarray, rig) -> np.ndarray:
    """Weights (F, H, V, 21): 1 where a view's joint agrees with the others' triangulation, else 0.05."""
    F, H, V, J, _ = points_2d.shape
    have = np.isfinite(points_2d[..., 0])
    w = np.ones((F, H, V, J))
    lo, hi = np.nanmin(points_2d, axis=3), np.nanmax(points_2d, axis=3)                  # (F, H, V, 2)
    with np.errstate(invalid="ignore"):
        tau = np.maximum(8.0, 0.12 * np.linalg.norm(hi - lo, axis=-1))                   # (F, H, V)
    for v in range(V):
        others = have.astype(float)
        others[:, :, v] = 0.0
        X = triangulate(points_2d, rig, others, min_views=2)
        err = np.linalg.norm(rig[v].project(X.points_3d) - points_2d[:, :, v], axis=-1)    # (F, H, J)
        known = X.valid & have[:, :, v] & np.isfinite(err)
        w[:, :, v] = np.where(known & ~(err < tau[:, :, v, None]), 0.05, 1.0)
    return w


def figures(reproj, loo, valid, seen, X, body_wrists, views, units) -> dict:
    cov = metrics.coverage(valid, seen)
    wd = metrics.wrist_distance(X, valid, body_wrists)
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return {"reprojection mean (px)": np.nanmean(reproj), "reprojection median (px)": np.nanmedian(reproj),
                    "leave-one-view-out median (px)": np.nanmedian(loo),
                    "the same, held-out frames (px)": np.nanmedian(loo[1::2]),
                    "both hands output (%)": 100 * cov["both_fraction"],
                    "wrist to body wrist (cm)": np.nanmedian(wd) * 100 * UNIT_METRES[units],
                    "views per joint": float(views.sum(1)[views.any(1)].mean()) if views.any() else np.nan}


def run_one(name: str, rec: dict, out: Path, reuse: bool) -> dict:
    folder = out / rec.get("detections_of", name)
    videos = rec["videos"]
    if "resample" in rec:
        step, starts = rec["resample"]
        videos = resample(videos, step, starts, out / "videos" / name)
    if not reuse and "detections_of" not in rec:
        shutil.rmtree(folder / "cache", ignore_errors=True)
    kw = dict(timestamps=rec.get("timestamps"), progress=False, log=lambda *_: None)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    default = run_capture(videos, rec["calibration"], folder, **kw)                     # default flags
    took = time.perf_counter() - t0
    quick = dict(kw, overlays=False, plot=False, offsets=None if rec.get("timestamps") else default.offsets,
                 timestamps=rec.get("timestamps"))
    runs = {"capture (default)": default}
    for label, weights in (("uniform", "uniform"), ("visibility", "visibility"), ("camera-noise", "camera-noise"),
                           ("oracle", oracle)):
        runs[label] = run_capture(videos, rec["calibration"], folder, weights=weights, write=True, **quick)
    rig = load_calibration(rec["calibration"]).subset([list(load_calibration(rec["calibration"]).names).index(str(n))
                                                       for n in default.camera_names])
    plain = plain_route(videos, rig, default.frames, folder / "plain_cache")
    units = default.units
    table = {"plain": figures(plain["reproj"], plain["loo"], plain["valid"], default.seen_views, plain["X"],
                              default.body_wrists, plain["views"], units)}
    for label, r in runs.items():
        table[label] = figures(r.reprojection, r.leave_one_out, r.valid, r.seen_views, r.points_3d, r.body_wrists,
                               r.views_used, units)
    return {"table": table, "took": took, "load": (load0, os.getloadavg()[0]), "offsets": default.offsets.tolist(),
            "truth": list(rec["truth"]), "frames": int(default.points_3d.shape[0]), "fps": default.fps,
            "filter": default.figures.get("filter"), "weights": default.figures.get("weights")}


def print_result(name: str, res: dict) -> None:
    t = res["table"]
    cols = list(t)
    print(f"\n## {name}: {res['frames']} frames at {res['fps']:g} fps; offsets {tuple(res['offsets'])} "
          f"(true {tuple(res['truth'])}{', found' if res['offsets'] == res['truth'] else ', WRONG'}); "
          f"filter {res['filter']}; default weights {res['weights']}")
    print(f"capture with default flags took {res['took']:.0f} s; load average {res['load'][0]:.1f} before / "
          f"{res['load'][1]:.1f} after")
    print("| figure | " + " | ".join(cols) + " | capture vs plain |")
    print("|---|" + "---|" * (len(cols) + 1))
    for k in t["plain"]:
        cells = [f"{t[c][k]:.1f}" if np.isfinite(t[c][k]) else "n/a" for c in cols]
        d, p = t["capture (default)"][k], t["plain"][k]
        rel = f"{100 * (d - p) / p:+.0f} %" if np.isfinite(d) and np.isfinite(p) and p else ""
        print(f"| {k} | " + " | ".join(cells) + f" | {rel} |")
    for key in ("leave-one-view-out median (px)", "the same, held-out frames (px)"):
        u, o = t["uniform"][key], t["oracle"][key]
        parts = []
        for label in ("visibility", "camera-noise"):
            w = t[label][key]
            if u > o:
                parts.append(f"{label} {w:.2f} px ({100 * (u - w) / (u - o):+.0f} % of the oracle's gain)")
            else:  # no gain to share: say so instead of a ratio of nothing
                parts.append(f"{label} {w:.2f} px (the oracle is no better than uniform here)")
        print(f"{key}: uniform {u:.2f}, oracle {o:.2f}; " + "; ".join(parts))
    print("(targets: weighted <= uniform and >= 30 % of the oracle's gain; camera-noise is fitted on the even "
          "frames, so the held-out row is the honest one)")


def main() -> None:
    import torch

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", type=Path, default=SHARED)
    ap.add_argument("--out", type=Path, default=Path("capture-benchmark"))
    ap.add_argument("--reuse", action="store_true", help="keep the detection caches of an earlier run")
    ap.add_argument("--only", nargs="+", help="recordings to run (default: all)")
    args = ap.parse_args()
    os.environ.setdefault("GLOG_minloglevel", "2")
    recs = recordings(args.shared, args.out)
    print(f"CPU: {torch.backends.cpu.get_cpu_capability()}, {os.cpu_count()} cores; "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}")
    for name in args.only or list(recs):
        if not all(Path(v).is_file() for v in recs[name]["videos"]):
            print(f"\n## {name}: not in {args.shared}, skipped")
            continue
        print_result(name, run_one(name, recs[name], args.out, args.reuse))


if __name__ == "__main__":
    main()
