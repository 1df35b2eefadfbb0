"""The ``handvis synth`` verb: write procedural hands with exact per-joint visibility labels."""
from __future__ import annotations

import argparse
import os
import re

from handvis.io.atomic import ensure_writable_dir
from handvis.errors import ConfigError

HELP = "render synthetic hands with exact visibility labels (HInt layout and multi-view scenes)"
EXAMPLES = """  handvis synth --out synth_data --n 200
  handvis synth --out synth_mv --n 0 --multiview-scenes 10 --views 6"""


def _size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)x(\d+)", text.strip())
    if not m:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 320x240, got {text!r}")
    return int(m.group(1)), int(m.group(2))


# --occluders -> write_hint_dataset's occluders (None: random, about half the images)
OCCLUDERS = {"some": None, "all": True, "none": False}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder (created; existing samples are kept)")
    parser.add_argument("--n", type=int, default=0, help="single-hand images in the HInt layout")
    parser.add_argument("--multiview-scenes", type=int, default=0, help="multi-view scenes to write")
    parser.add_argument("--views", type=int, default=4, help="cameras per multi-view scene (2-8)")
    parser.add_argument("--seed", type=int, default=0, help="seed, >= 0; each sample is seeded by (seed, index)")
    parser.add_argument("--workers", type=int, default=1,
                        help="processes (0 = all cores; never more than the cores or the samples)")
    parser.add_argument("--size", type=int, default=256, help="side of the square single-hand images, 32-2048")
    parser.add_argument("--mv-size", type=_size, default=(320, 240), help="multi-view image WIDTHxHEIGHT, each 32-2048")
    parser.add_argument("--val-frac", type=float, default=0.1, help="fraction of images in VAL_synth_img")
    parser.add_argument("--test-frac", type=float, default=0.1, help="fraction of images in TEST_synth_img")
    parser.add_argument("--name", default="synth",
                        help="subset folders TRAIN/VAL/TEST_<name>_img, e.g. a second seed's images beside the first")
    parser.add_argument("--quality", type=int, default=92, help="JPEG quality")
    parser.add_argument("--look", choices=("plain", "photo", "small"), default="plain",
                        help="'photo' adds skin texture, ambient occlusion and camera effects (blur, "
                             "lost resolution, JPEG) to the renders; 'small' is the photo look of hands "
                             "seen from far away (3-12x less resolution: hands of about 10-40 px)")
    parser.add_argument("--occluders", choices=tuple(OCCLUDERS), default="some",
                        help="objects (or the other hand) in front of the hand: in about half the images "
                             "('some'), in every image ('all', for data rich in object occlusion) or in none")


def check_arguments(args: argparse.Namespace) -> None:
    """Refuse values that would crash a worker, allocate gigabytes or quietly do nothing, before any work."""
    from handvis.synth.writer import SIZE_RANGE  # noqa: PLC0415 (the writer imports cv2)

    lo, hi = SIZE_RANGE
    if args.n < 0:
        raise ConfigError(f"must be >= 0, got {args.n}", field="--n")
    if args.multiview_scenes < 0:
        raise ConfigError(f"must be >= 0, got {args.multiview_scenes}", field="--multiview-scenes")
    if not 2 <= args.views <= 8:
        raise ConfigError(f"must be between 2 and 8, got {args.views}", field="--views")
    # Refused rather than mapped to a valid seed: numpy's SeedSequence takes only seeds >= 0, and any
    # mapping (abs, modulo 2**32) would give two seeds the same images without saying so.
    if args.seed < 0:
        raise ConfigError(f"must be >= 0, got {args.seed}", field="--seed")
    if not lo <= args.size <= hi:
        raise ConfigError(f"must be {lo}-{hi} (pixels), got {args.size}", field="--size")
    if not all(lo <= side <= hi for side in args.mv_size):
        raise ConfigError(f"both sides must be {lo}-{hi} (pixels), got {args.mv_size[0]}x{args.mv_size[1]}",
                          field="--mv-size")
    if not (0 <= args.val_frac and 0 <= args.test_frac and args.val_frac + args.test_frac < 1):  # refuses NaN
        raise ConfigError("need 0 <= val, test and val + test < 1", field="--val-frac/--test-frac")
    if not 1 <= args.quality <= 100:
        raise ConfigError(f"must be 1-100, got {args.quality}", field="--quality")
    if not re.fullmatch(r"[A-Za-z0-9-]+", args.name):
        raise ConfigError(f"letters, digits and '-' only, got {args.name!r}", field="--name")
    if args.n == 0 and args.multiview_scenes == 0:
        raise ConfigError("nothing to do: give --n and/or --multiview-scenes", field="--n")
    if args.workers < 0:
        raise ConfigError(f"must be >= 0 (0 = all cores), got {args.workers}", field="--workers")


def _workers_line(requested: int, used: int, work: int, what: str) -> str:
    """What `--workers` became, and why where it is not what was asked."""
    from handvis.synth.writer import usable_cores  # noqa: PLC0415

    cores = usable_cores()
    line = f"{what}: {used} worker process{'es' if used > 1 else ''}"
    if requested == used:
        return line
    if requested == 0 and used == cores:
        return f"{line} (--workers 0: all {cores} cores)"
    limits = [f"the {cores} cores"] if used == cores else []
    if used == work:
        limits.append(f"the number of {what} ({work})")
    return f"{line} (--workers {requested} capped at {' and at '.join(limits)})"


def run(args: argparse.Namespace) -> int:
    check_arguments(args)
    ensure_writable_dir(args.out, field="--out")

    from handvis.synth import writer as synth_writer  # heavy imports only when the verb runs

    try:
        if args.n:
            workers = synth_writer.capped_workers(args.workers, args.n)
            print(_workers_line(args.workers, workers, args.n, "images"), flush=True)
            new = synth_writer.write_hint_dataset(args.out, args.n, args.seed, args.size, workers,
                                                  args.val_frac, args.test_frac, args.quality, name=args.name,
                                                  look=args.look, occluders=OCCLUDERS[args.occluders])
            print(f"images: {new} written, {args.n - new} already there -> {args.out}")
        if args.multiview_scenes:
            w, h = args.mv_size
            workers = synth_writer.capped_workers(args.workers, args.multiview_scenes)
            print(_workers_line(args.workers, workers, args.multiview_scenes, "multi-view scenes"), flush=True)
            new = synth_writer.write_multiview_dataset(args.out, args.multiview_scenes, args.views, args.seed,
                                                       w, h, workers, args.quality, look=args.look)
            print(f"multi-view scenes: {new} written, {args.multiview_scenes - new} already there "
                  f"-> {os.path.join(args.out, synth_writer.MULTIVIEW_DIR)}")
    except OSError as exc:  # a full disk (--n 10**9 fills one) or a folder made read-only during the run
        raise ConfigError(f"cannot write there ({exc.strerror or exc}); the samples written so far are whole "
                          "and a rerun keeps them", path=exc.filename or args.out, field="--out") from None
    return 0
