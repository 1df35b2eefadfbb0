"""`handvis capture`: 3D hands from synchronised, calibrated videos."""
from __future__ import annotations

import argparse
import math

from handvis.errors import ConfigError

HELP = "3D hands from N synchronised videos and their calibration (hands3d.npz, TRC, overlays)"
EXAMPLES = """  handvis capture cam01.mp4 cam02.mp4 cam03.mp4 cam04.mp4 --calibration Calib.qca.txt --out capture
  handvis capture videos/*.mp4 --calibration calib.toml --offsets 0,0,4,0 --filter none
  handvis capture cam_0.mp4 cam_1.mp4 cam_2.mp4 --calibration camera_array.toml --timestamps timestamps.csv
  handvis capture videos/*.mp4 --calibration cams.yml --out capture --no-overlays --max-frames 200"""

# Lengths a TRC header may name that OpenSim (and so Pose2Sim) read; the points are written in the
# calibration's units, so the header must say which of these they are.
TRC_UNITS = ("mm", "cm", "m")
# Overlay frames smaller than this on a side show nothing one can check.
MIN_OVERLAY_PX = 32


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Find the hands in every view (MediaPipe Pose guides MediaPipe Hands; the embedded model gives each "
        "joint's visibility), synchronise the views, associate detections across views by geometry, triangulate "
        "robustly with visibility as the RANSAC prior, filter over time and write DIR/hands3d.npz, "
        "DIR/hands3d.trc, one overlay video per view, DIR/errors.png and a summary. Detections are cached in "
        "DIR/cache, so a second run (or one after a crash) skips them.")
    parser.add_argument("videos", nargs="+", help="one video per camera (matched to cameras by name, e.g. "
                        "cam01.mp4 -> camera cam01, else in order)")
    parser.add_argument("--calibration", required=True,
                        help="Qualisys .qca.txt, Pose2Sim/aniposelib .toml, caliscope camera_array.toml, OpenCV "
                             ".yml/.json, EasyMocap intri.yml (with extri.yml beside it) or CMU Panoptic "
                             "calibration_<seq>.json")
    parser.add_argument("--out", default="capture", help="output folder (default: ./capture)")
    parser.add_argument("--offsets", default="auto",
                        help="'auto' (default: estimated from the keypoints; a view keeps 0 unless another shift is "
                             "clearly better) or one integer per video: frame k of the capture is frame k + offset of "
                             "that video, e.g. 0,0,4,0")
    parser.add_argument("--timestamps", metavar="FILE",
                        help="per-frame times of the cameras, caliscope's timestamps.csv (sync_index, cam_id, "
                             "frame_index, frame_time): frames of one sync_index were taken together; cameras may "
                             "drop frames. Replaces --offsets")
    parser.add_argument("--max-offset", type=int, default=10, help="largest offset tried by --offsets auto "
                        "(frames, default 10)")
    from handvis.capture.filters import FILTERS  # noqa: PLC0415 (choices from the registry)

    parser.add_argument("--filter", choices=FILTERS, default="butterworth",
                        help="temporal filter of the 3D result (default: zero-phase Butterworth, order 4)")
    parser.add_argument("--cutoff", type=float, default=None,
                        help="filter cut-off in Hz (default: 8 Hz where the recording has >= 20 fps; below that no "
                             "filter, since a low-pass there removes hand movement; the summary says which)")
    parser.add_argument("--ransac-px", type=float, default=15.0,
                        help="inlier threshold of the robust triangulation in px (default 15)")
    parser.add_argument("--weights", choices=("auto", "visibility", "uniform", "camera-noise"), default="auto",
                        help="how views' joints are weighted in association and triangulation: 'visibility' (the "
                             "model's, as in the paper), 'uniform', 'camera-noise' (visibility x each camera's noise "
                             "at each joint, learned from this recording's leave-one-view-out residuals on every "
                             "other frame), or 'auto' (default): all three, keeping the one with the lowest "
                             "leave-one-view-out median on the frames the noise was not fitted on")
    parser.add_argument("--units", help=f"units of the calibration for the TRC file: {', '.join(TRC_UNITS)} "
                        "(default: guessed, mm or m)")
    parser.add_argument("--no-overlays", action="store_true", help="skip the overlay videos")
    parser.add_argument("--overlay-scale", type=float, default=0.5,
                        help="size of the overlay videos relative to the input videos, at most 1 (default 0.5)")
    parser.add_argument("--no-plot", action="store_true", help="skip errors.png")
    parser.add_argument("--max-frames", type=int, help="only the first N frames of each video")
    parser.add_argument("--workers", type=int, help="processes detecting views in parallel (default 2 on >= 2 CPUs)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def check_arguments(args: argparse.Namespace) -> None:
    """Refuse values that would crash or quietly give nothing, before any file is read or written."""
    if len(args.videos) < 2:
        raise ConfigError(f"give at least 2 videos, got {len(args.videos)}", field="videos")
    for flag, value in (("--max-frames", args.max_frames), ("--workers", args.workers)):
        if value is not None and value < 1:
            raise ConfigError(f"must be >= 1, got {value}", field=flag)
    if args.max_offset < 0:
        raise ConfigError(f"must be >= 0 frames, got {args.max_offset}", field="--max-offset")
    for flag, value in (("--cutoff", args.cutoff), ("--ransac-px", args.ransac_px),
                        ("--overlay-scale", args.overlay_scale)):
        if value is None:
            continue
        if not (math.isfinite(value) and value > 0):  # also refuses NaN
            raise ConfigError(f"must be a number > 0, got {value}", field=flag)
    if args.overlay_scale > 1:  # above 1 the overlay only interpolates the video's own pixels
        raise ConfigError(f"must be at most 1 (the videos' own size), got {args.overlay_scale}",
                          field="--overlay-scale")
    if args.units is not None and args.units not in TRC_UNITS:
        raise ConfigError(f"must be one of {', '.join(TRC_UNITS)} (the units a TRC file may name), got "
                          f"{args.units!r}", field="--units")


def check_against_videos(args: argparse.Namespace) -> None:
    """The overlay size, from the videos' headers (no frame decoded). run_capture checks the rest
    (cameras, sizes, frame rates, the filter, offsets) before its detection starts."""
    from handvis.capture.inputs import read_headers

    from handvis.capture.filters import choose_filter
    from handvis.capture.inputs import check_frame_rates

    headers = read_headers(args.videos)
    choose_filter(args.filter, check_frame_rates(headers, args.timestamps is not None), args.cutoff)
    if args.no_overlays:
        return
    for h in headers:
        w, hh = round(h.width * args.overlay_scale), round(h.height * args.overlay_scale)
        if min(w, hh) < MIN_OVERLAY_PX:
            least = math.ceil(100 * MIN_OVERLAY_PX / min(h.width, h.height)) / 100
            raise ConfigError(f"{args.overlay_scale} makes the overlay of {h.path} {w}x{hh} px; use at least "
                              f"{least:g}", field="--overlay-scale")


def run(args: argparse.Namespace) -> int:
    import os

    os.environ.setdefault("GLOG_minloglevel", "2")        # MediaPipe's C++ log lines
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    from handvis.io.atomic import ensure_writable_dir
    from handvis.capture.outputs import summary_table
    from handvis.capture.run import check_inputs, run_capture
    from handvis.capture.sync import parse_offsets
    from handvis.triangulation.calibration import load_calibration

    # Everything that can be refused is refused here, before detection (minutes) starts.
    check_arguments(args)
    offsets = parse_offsets(args.offsets, len(args.videos))
    if args.timestamps is not None and offsets is not None:
        raise ConfigError("give either --offsets or --timestamps, not both", field="--timestamps")
    check_against_videos(args)
    rig = load_calibration(args.calibration)
    # the headers' checks (cameras, sizes, frame rates, the filter, offsets, timestamps) before --out is made
    check_inputs(args.videos, rig, offsets=offsets, timestamps=args.timestamps, filter=args.filter,
                 cutoff_hz=args.cutoff, max_frames=args.max_frames, log=lambda *_: None)
    out = ensure_writable_dir(args.out, field="--out")
    result = run_capture(args.videos, rig, out, offsets=offsets, timestamps=args.timestamps, max_offset=args.max_offset,
                         filter=args.filter, cutoff_hz=args.cutoff, ransac_px=args.ransac_px,
                         max_frames=args.max_frames, progress=not args.quiet, overlays=not args.no_overlays,
                         plot=not args.no_plot, overlay_scale=args.overlay_scale, units=args.units,
                         workers=args.workers, weights=args.weights)
    print(summary_table(result))
    print(f"wrote {out}/hands3d.npz, hands3d.trc, summary.md/json"
          + ("" if args.no_plot else ", errors.png")
          + ("" if args.no_overlays else ", " + ", ".join(f"overlay_{n}.mp4" for n in result.camera_names)))
    return 0
