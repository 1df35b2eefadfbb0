"""The files of ``handvis capture``: hands3d.npz, hands3d.trc, overlay videos, error plot, summary.

* ``hands3d.npz``: points_3d (F, H, 21, 3) in the calibration's units, valid (F, H, 21),
  views_used (F, V, H, 21), points_2d (F, V, H, 21, 2) (NaN where missing), visibility
  (F, V, H, 21), side (H,), fps, offsets (V,), frames (F, V) (the video frame of each capture frame and
  view, -1 where a camera dropped it), camera_names (V,), plus points_3d_raw (before
  filtering), reprojection_px and leave_one_out_px (F, V, H, 21), units;
* ``hands3d.trc``: the 42 joints as markers ``L_wrist ... R_pinky_tip`` (Pose2Sim/OpenSim's
  marker format; missing values are empty fields);
* ``overlay_<camera>.mp4``: each view with the detections it used (filled dots) and the 3D
  result reprojected (rings and bones), so a wrong hand or a bad joint shows as a gap;
* ``errors.png``: per-joint reprojection error over time for each hand;
* ``summary.json`` and ``summary.md``: the figures printed at the end.

Every file is written under a temporary name and renamed when complete.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from handvis.io.atomic import atomic_path, write_text
from handvis.joints import JOINT_NAMES

UNIT_METRES = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}   # the units a TRC may name, in metres

__all__ = ["write_all", "write_npz", "write_trc", "write_overlays", "write_error_plot", "summary_table"]

SIDE_PREFIX = {"left": "L", "right": "R"}
BONES = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10), (10, 11), (11, 12),
         (0, 13), (13, 14), (14, 15), (15, 16), (0, 17), (17, 18), (18, 19), (19, 20), (5, 9), (9, 13), (13, 17)]


def write_npz(result, path: Path) -> Path:
    fields = dict(points_3d=result.points_3d, valid=result.valid, views_used=result.views_used,
                  points_2d=result.points_2d, visibility=result.visibility, side=result.side,
                  fps=np.float64(result.fps), offsets=result.offsets, camera_names=result.camera_names,
                  points_3d_raw=result.points_3d_raw, reprojection_px=result.reprojection,
                  leave_one_out_px=result.leave_one_out, units=np.array(result.units))
    if result.frames is not None:
        fields["frames"] = result.frames
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **fields)
    return path


def write_trc(points_3d: np.ndarray, sides: Sequence[str], fps: float, units: str, path: Path) -> Path:
    """TRC file of (F, H, 21, 3) points; markers named <L|R>_<joint>; NaN -> empty field."""
    F, H = points_3d.shape[:2]
    names = [f"{SIDE_PREFIX.get(str(s), str(s))}_{j}" for s in sides for j in JOINT_NAMES]
    lines = ["PathFileType\t4\t(X/Y/Z)\t" + path.name,
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
             f"{fps:.2f}\t{fps:.2f}\t{F}\t{len(names)}\t{units}\t{fps:.2f}\t1\t{F}",
             "Frame#\tTime\t" + "\t\t\t".join(names) + "\t\t",
             "\t\t" + "\t".join(f"X{i}\tY{i}\tZ{i}" for i in range(1, len(names) + 1)),
             ""]
    flat = points_3d.reshape(F, -1)
    for f in range(F):
        vals = "\t".join("" if not np.isfinite(x) else f"{x:.3f}" for x in flat[f])
        lines.append(f"{f + 1}\t{f / fps:.5f}\t{vals}")
    write_text(path, "\n".join(lines) + "\n")
    return path


def _num(value: float, fmt: str, scale: float = 1.0) -> str:
    """A figure for the summary; "n/a" where the recording cannot give it (NaN)."""
    return format(scale * value, fmt) if np.isfinite(value) else "n/a"


def summary_table(result) -> str:
    """The Markdown table printed at the end of ``handvis capture``."""
    fig = result.figures
    u = fig.get("units", "")
    loo = (f"{_num(fig['leave_one_out_mean_px'], '.1f')} / {_num(fig['leave_one_out_median_px'], '.1f')}"
           if np.isfinite(fig["leave_one_out_median_px"]) else "n/a (needs joints seen by 3 or more views)")
    both = (f"{_num(fig['both_hands_fraction'], '.0f', 100)} % of {fig['both_hands_frames_seen']}"
            if fig["both_hands_frames_seen"] else "n/a (no frame sees both hands in 2 or more views)")
    rows = [("frames x views", f"{fig['frames']} x {fig['views']}"),
            ("offsets", ", ".join(f"{n}={o}" for n, o in zip(result.camera_names, result.offsets))),
            ("joints output (of frames x 2 x 21)", f"{fig['joints_output']} ({_num(fig['views_per_joint'], '.2f')} "
                                                   "views each)"),
            ("reprojection error mean / median (px)",
             f"{_num(fig['reprojection_mean_px'], '.1f')} / {_num(fig['reprojection_median_px'], '.1f')}"),
            ("leave-one-view-out error mean / median (px)", loo),
            ("both hands output (frames both seen by >= 2 views)", both),
            ("left / right hand output", f"{_num(fig['left_fraction'], '.0f', 100)} % / "
                                         f"{_num(fig['right_fraction'], '.0f', 100)} %"),
            ("wrist to body-pose wrist, median (cm)", _num(fig["wrist_to_body_median"], ".1f",
                                                            100 * UNIT_METRES.get(u, float("nan")))),
            ("units", f"{u}, {fig['units_how']}" if fig.get("units_how") else u),
            ("sides set by the body's wrists", f"{_num(fig['sides_from_body'], '.0f', 100)} %")]
    if "weights" in fig:
        compared = fig.get("weights_compared") or {}
        if any(np.isfinite(v) for v in compared.values() if v is not None):
            how = " (leave-one-view-out median on the odd frames: " + ", ".join(
                f"{k} {_num(v, '.2f')} px" for k, v in compared.items()) + ")"
        elif compared:   # two views: none can be left out
            how = " (not compared: no joint of the held-out frames is seen by 3 or more views)"
        else:
            how = ""
        rows.append(("weights", fig["weights"] + how))
    if fig.get("camera_noise_px"):
        rows.append(("camera noise, median over joints (px)", ", ".join(
            f"{k} {_num(v, '.1f')}" for k, v in fig["camera_noise_px"].items())))
    if result.timings:
        rows.append(("time (s)", ", ".join(f"{k} {v:.1f}" for k, v in result.timings.items())))
    w = max(len(r[0]) for r in rows)
    out = [f"| {'figure'.ljust(w)} | value |", f"|{'-' * (w + 2)}|-------|"]
    out += [f"| {a.ljust(w)} | {b} |" for a, b in rows]
    return "\n".join(out)


def write_error_plot(result, path: Path) -> Path | None:
    """Per-joint reprojection error over time (one panel per hand); None without matplotlib."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    err = result.reprojection                                                   # (F, V, H, 21)
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            per = np.nanmean(err, axis=1)                                        # (F, H, 21)
    t = np.arange(len(per)) / result.fps
    fig, axes = plt.subplots(len(result.side), 1, figsize=(10, 3.2 * len(result.side)), sharex=True, squeeze=False)
    cmap = plt.get_cmap("viridis")
    for h, side in enumerate(result.side):
        ax = axes[h, 0]
        for j in range(per.shape[-1]):
            ax.plot(t, per[:, h, j], color=cmap(j / 20), lw=0.8, alpha=0.8)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            ax.plot(t, np.nanmedian(per[:, h], axis=-1), color="k", lw=2, label="median over joints")
        ax.set_ylabel(f"{side} hand\nreprojection error (px)")
        ax.legend(loc="upper right")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time (s); colour = joint (wrist dark, little-finger tip yellow)")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    return path


def draw_caption(img: np.ndarray, text: str, *, margin: int = 4, largest: float = 1.0) -> None:
    """White text on a filled black box at the top left of ``img``, shrunk to fit its width.

    A box, not an outline: a thick black stroke under a thin white one does not line up with it
    in OpenCV's Hershey fonts, and on a busy frame the two read as garbled text.
    """
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    scale = largest
    # shrunk step by step: Hershey glyph advances are rounded, so width is not proportional to scale
    while scale > 0.1 and cv2.getTextSize(text, font, scale, 1)[0][0] > img.shape[1] - 2 * margin:
        scale *= 0.95
    (w, h), baseline = cv2.getTextSize(text, font, scale, 1)
    cv2.rectangle(img, (0, 0), (w + 2 * margin, h + baseline + 2 * margin), (0, 0, 0), -1)
    cv2.putText(img, text, (margin, margin + h), font, scale, (255, 255, 255), 1, cv2.LINE_AA)


def write_overlays(result, videos: Sequence[Path], rig, out_dir: Path, *, scale: float = 0.5,
                   progress: bool = True) -> list[Path]:
    """One overlay video per view: used detections (dots) and the reprojected 3D hands (bones)."""
    import cv2
    from tqdm import tqdm

    from handvis.inference.video import VideoWriter, read_frames

    F, V, H = result.points_2d.shape[:3]
    proj = np.moveaxis(rig.project(result.points_3d), -3, 1)                     # (F, V, H, 21, 2)
    colours = [(255, 140, 0), (0, 160, 255)]                                    # left orange, right blue (RGB)
    paths = []
    bar = tqdm(total=F * V, desc="overlay videos", unit="frame", disable=None if progress else True)
    for v, video in enumerate(videos):
        name = str(result.camera_names[v])
        path = out_dir / f"overlay_{name}.mp4"
        writer = None
        # video frame -> capture frame (the table of timestamps or offsets; a dropped frame has none)
        table = result.frames if result.frames is not None else np.arange(F)[:, None] + np.asarray(result.offsets)
        capture_frame = {int(k): f for f, k in enumerate(table[:, v]) if k >= 0}
        last = max(capture_frame, default=-1)
        with atomic_path(path) as tmp:
            for k, frame in read_frames(video, strict=False):
                if k > last:
                    break
                f = capture_frame.get(k)
                if f is None:
                    continue
                img = cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale != 1 else frame
                img = np.ascontiguousarray(img)
                if writer is None:  # H.264 through PyAV when installed (browsers play it), else mp4v
                    writer = VideoWriter(tmp, result.fps, (img.shape[1], img.shape[0]))
                r = max(2, int(round(3 * scale * 2)))
                for h in range(H):
                    col = colours[h % 2]
                    for a, b in BONES:
                        pa, pb = proj[f, v, h, a] * scale, proj[f, v, h, b] * scale
                        if np.all(np.isfinite(pa)) and np.all(np.isfinite(pb)):
                            cv2.line(img, tuple(int(x) for x in pa), tuple(int(x) for x in pb), col, 1, cv2.LINE_AA)
                    for j in range(21):
                        d = result.points_2d[f, v, h, j] * scale
                        if result.views_used[f, v, h, j] and np.all(np.isfinite(d)):
                            cv2.circle(img, tuple(int(x) for x in d), r, (255, 255, 255), -1, cv2.LINE_AA)
                        p = proj[f, v, h, j] * scale
                        if np.all(np.isfinite(p)):
                            cv2.circle(img, tuple(int(x) for x in p), r, col, 1, cv2.LINE_AA)
                draw_caption(img, f"{name} frame {f}  orange=left blue=right  dots=detections used, "
                                  "rings=3D reprojected")
                writer.write(img)
                bar.update(1)
            if writer is not None:
                writer.close()
        paths.append(path)
    bar.close()
    return paths


def write_all(result, out_dir: Path, *, videos: Sequence[Path], rig, overlays: bool = True, plot: bool = True,
              overlay_scale: float = 0.5, progress: bool = True, log=print) -> dict[str, Any]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, Any] = {"npz": write_npz(result, out_dir / "hands3d.npz"),
                               "trc": write_trc(result.points_3d, [str(s) for s in result.side], result.fps,
                                                result.units, out_dir / "hands3d.trc")}
    if plot:
        p = write_error_plot(result, out_dir / "errors.png")
        if p is None:
            log("matplotlib is not installed: no errors.png (pip install matplotlib)")
        else:
            written["plot"] = p
    if overlays:
        written["overlays"] = write_overlays(result, videos, rig, out_dir, scale=overlay_scale, progress=progress)
    summary = {"figures": result.figures, "timings": result.timings,
               "sync": None if result.sync is None else {
                   "offsets": result.sync.offsets.tolist(), "shifts": result.sync.shifts.tolist(),
                   "costs_px": np.where(np.isfinite(result.sync.costs), result.sync.costs, -1).round(3).tolist(),
                   "clarity": [float(c) if np.isfinite(c) else None for c in result.sync.clarity]}}
    write_text(out_dir / "summary.json", json.dumps(summary, indent=1))
    write_text(out_dir / "summary.md", summary_table(result) + "\n")
    written["summary"] = out_dir / "summary.md"
    return written
