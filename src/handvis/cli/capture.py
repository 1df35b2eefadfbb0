"""`handvis capture`: 3D hands from synchronised, calibrated videos."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from handvis.errors import ConfigError

HELP = "3D hands from N synchronised videos and their calibration (hands3d.npz, TRC, overlays)"
EXAMPLES = """  handvis capture cam01.mp4 cam02.mp4 cam03.mp4 cam04.mp4 --calibration Calib.qca.txt --out capture
  handvis capture videos/*.mp4 --calibration calib.toml --offsets 0,0,4,0 --filter none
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
                        help="Qualisys .qca.txt, Pose2Sim/aniposelib .toml, or OpenCV .yml/.json")
    parser.add_argument("--out", default="capture", help="output folder (default: ./capture)")
    parser.add_argument("--offsets", default="auto",
                        help="'auto' (default: estimated from the keypoints) or one integer per video: frame k of "
                             "the capture is frame k + offset of that video, e.g. 0,0,4,0")
    parser.add_argument("--max-offset", type=int, default=10, help="largest offset tried by --offsets auto "
                        "(frames, default 10)")
    from handvis.capture.filters import FILTERS  # noqa: PLC0415 (choices from the registry)

    parser.add_argument("--filter", choices=FILTERS, default="butterworth",
                        help="temporal filter of the 3D result (default: zero-phase Butterworth, order 4)")
    parser.add_argument("--cutoff", type=float, default=8.0, help="filter cut-off in Hz (default 8)")
    parser.add_argument("--ransac-px", type=float, default=15.0,
                        help="inlier threshold of the robust triangulation in px (default 15)")
    parser.add_argument("--weights", choices=("auto", "visibility", "uniform"), default="auto",
                        help="how views' joints are weighted in association and triangulation: 'visibility' (the "
                             "model's, as in the paper), 'uniform', or 'auto' (default): both, keeping the one with the "
                             "lower leave-one-view-out median on this recording")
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
        if not (math.isfinite(value) and value > 0):  # also refuses NaN
            raise ConfigError(f"must be a number > 0, got {value}", field=flag)
    if args.overlay_scale > 1:  # above 1 the overlay only interpolates the video's own pixels
        raise ConfigError(f"must be at most 1 (the videos' own size), got {args.overlay_scale}",
                          field="--overlay-scale")
    if args.units is not None and args.units not in TRC_UNITS:
        raise ConfigError(f"must be one of {', '.join(TRC_UNITS)} (the units a TRC file may name), got "
                          f"{args.units!r}", field="--units")


def check_against_videos(args: argparse.Namespace) -> None:
    """The checks that need the videos' frame rate and size, read from their headers (no frame decoded)."""
    from handvis.inference.video import video_info

    for video in args.videos:
        if not Path(video).is_file():
            raise ConfigError("video not found", field=str(video))
    infos = [video_info(video) for video in args.videos]
    nyquist = infos[0].fps / 2  # the 3D result is filtered at the first video's frame rate
    if args.filter == "butterworth" and args.cutoff >= nyquist:
        raise ConfigError(f"must be below {nyquist:g} Hz, the Nyquist frequency of {args.videos[0]} "
                          f"({infos[0].fps:g} fps), got {args.cutoff:g}", field="--cutoff")
    if args.no_overlays:
        return
    for video, info in zip(args.videos, infos):
        w, h = round(info.width * args.overlay_scale), round(info.height * args.overlay_scale)
        if min(w, h) < MIN_OVERLAY_PX:
            least = math.ceil(100 * MIN_OVERLAY_PX / min(info.width, info.height)) / 100
            raise ConfigError(f"{args.overlay_scale} makes the overlay of {video} {w}x{h} px; use at least "
                              f"{least:g}", field="--overlay-scale")


def run(args: argparse.Namespace) -> int:
    import os

    os.environ.setdefault("GLOG_minloglevel", "2")        # MediaPipe's C++ log lines
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    from handvis.io.atomic import ensure_writable_dir
    from handvis.capture.outputs import summary_table
    from handvis.capture.run import run_capture
    from handvis.capture.sync import parse_offsets
    from handvis.triangulation.calibration import load_calibration

    # Everything that can be refused is refused here, before detection (minutes) starts.
    check_arguments(args)
    offsets = parse_offsets(args.offsets, len(args.videos))
    check_against_videos(args)
    rig = load_calibration(args.calibration)
    out = ensure_writable_dir(args.out, field="--out")
    result = run_capture(args.videos, rig, out, offsets=offsets, max_offset=args.max_offset,
                         filter=args.filter, cutoff_hz=args.cutoff, ransac_px=args.ransac_px,
                         max_frames=args.max_frames, progress=not args.quiet, overlays=not args.no_overlays,
                         plot=not args.no_plot, overlay_scale=args.overlay_scale, units=args.units,
                         workers=args.workers, weights=args.weights)
    print(summary_table(result))
    print(f"wrote {out}/hands3d.npz, hands3d.trc, summary.md/json"
          + ("" if args.no_plot else ", errors.png")
          + ("" if args.no_overlays else ", " + ", ".join(f"overlay_{n}.mp4" for n in result.camera_names)))
    return 0
