"""How much of capture's error on caliscope-charuco is the rig's (calibration, sync), and how much the
hands' 2D keypoints: the ChArUco board the person turns, detected in every view to sub-pixel, is
triangulated and left out one view at a time exactly as capture's hands are.

    python benchmarks/charuco_floor.py [--recording ../shared/data/caliscope-charuco]
                                       [--capture capture-benchmark/caliscope-charuco]

The board's corners are points whose 2D positions are nearly exact, so their leave-one-view-out error
is what calibration and synchronisation alone cost at the hands' depth. ``--capture`` (a
``handvis capture`` output folder of the same recording, e.g. the one ``benchmarks/capture.py``
writes) prints the hands' figures per camera beside the board's.
"""
from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from handvis.capture import metrics  # noqa: E402
from handvis.triangulation.calibration import load_calibration  # noqa: E402
from handvis.triangulation.rig import triangulate  # noqa: E402

RECORDING = Path(__file__).resolve().parents[2] / "shared" / "data" / "caliscope-charuco"
INCH_M = 0.0254


def board_detector(board_toml: Path):
    """cv2's ChArUco detector for caliscope's ``charuco.toml`` -> (detector, number of inner corners)."""
    import cv2

    spec = tomllib.loads(board_toml.read_text())
    try:
        cols, rows = int(spec["columns"]), int(spec["rows"])
        square = (float(spec["square_size_override_cm"]) / 100 if spec.get("square_size_override_cm")
                  else float(spec["board_width"]) * INCH_M / cols)
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec["dictionary"]))
        marker = float(spec.get("aruco_scale", 0.75)) * square
    except (KeyError, AttributeError, ValueError) as exc:
        raise SystemExit(f"{board_toml}: cannot read the board ({type(exc).__name__}: {exc})") from None
    params = cv2.aruco.DetectorParameters()
    params.detectInvertedMarker = bool(spec.get("inverted", False))
    board = cv2.aruco.CharucoBoard((cols, rows), square, marker, dictionary)
    return cv2.aruco.CharucoDetector(board, detectorParams=params), (cols - 1) * (rows - 1)


def board_corners(video: Path, detector, corners: int) -> np.ndarray:
    """(F, corners, 2) px of each frame's detected inner corners, NaN where not found."""
    import cv2

    cap = cv2.VideoCapture(str(video))
    out = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        found, ids, _, _ = detector.detectBoard(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
        p = np.full((corners, 2), np.nan)
        if ids is not None:
            p[ids.ravel()] = found.reshape(-1, 2)
        out.append(p)
    if not out:
        raise SystemExit(f"{video}: no frame could be decoded")
    return np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording", type=Path, default=RECORDING)
    ap.add_argument("--capture", type=Path, help="a handvis capture output folder of the same recording")
    args = ap.parse_args()
    rig = load_calibration(args.recording / "camera_array.toml")
    detector, n = board_detector(args.recording / "charuco.toml")
    per_view = [board_corners(args.recording / f"{name}.mp4", detector, n) for name in rig.names]
    F = min(len(p) for p in per_view)
    pts = np.stack([p[:F] for p in per_view], 1)[:, :, None]                   # (F, V, 1, corners, 2)
    seen = np.isfinite(pts[..., 0])                                            # (F, V, 1, corners)
    pts = np.nan_to_num(pts)
    X = triangulate(np.moveaxis(pts, 1, 2), rig, np.moveaxis(seen, 1, 2).astype(float), min_views=2).points_3d
    reproj = metrics.reprojection_errors(X, pts, seen & (seen.sum(1, keepdims=True) >= 2), rig)
    loo = metrics.leave_one_out_errors(pts, seen.astype(float), seen, rig)
    hands = None
    if args.capture is not None:
        with np.load(args.capture / "hands3d.npz", allow_pickle=False) as z:
            names = [str(c) for c in z["camera_names"]]
            hands = {"loo": z["leave_one_out_px"], "reproj": z["reprojection_px"], "names": names}
    print(f"{args.recording.name}: {F} frames, {n} board corners, cameras {', '.join(rig.names)}")
    print("| camera | board corners seen (per frame) | board leave-one-view-out median (px) |"
          + (" hands leave-one-view-out median (px) |" if hands else ""))
    print("|---|---|---|" + ("---|" if hands else ""))
    for v, name in enumerate(rig.names):
        row = f"| {name} | {seen[:, v].sum(-1).mean():.1f} | {np.nanmedian(loo[:, v]):.2f} |"
        if hands and name in hands["names"]:
            row += f" {np.nanmedian(hands['loo'][:, hands['names'].index(name)]):.2f} |"
        print(row)
    row = f"| all | {seen.sum(-1).sum(1).mean():.1f} | {np.nanmedian(loo):.2f} |"
    print(row + (f" {np.nanmedian(hands['loo']):.2f} |" if hands else ""))
    print(f"board reprojection error: mean {np.nanmean(reproj):.2f}, median {np.nanmedian(reproj):.2f} px "
          f"({int(np.isfinite(loo).sum())} left-out corner views)"
          + (f"; hands: mean {np.nanmean(hands['reproj']):.2f}, median {np.nanmedian(hands['reproj']):.2f} px"
             if hands else ""))


if __name__ == "__main__":
    main()
