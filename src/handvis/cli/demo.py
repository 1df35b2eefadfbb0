"""`handvis demo`: the method end to end offline on rendered scenes, or on one image (:mod:`handvis.inference.demo`)."""
from __future__ import annotations

import argparse
from pathlib import Path

from handvis.errors import ConfigError
from handvis.inference.demo import MAX_SCENES
from handvis.joints import VISIBLE_THRESHOLD


HELP = "run handvis end to end offline: render scenes, predict visibility, overlays, weighted triangulation"
EXAMPLES = """  handvis demo                                  # 24 rendered scenes, overlays + triangulation in ./handvis-demo
  handvis demo --scenes 4 --out /tmp/demo       # a quick look
  handvis demo --image hand.jpg --boxes boxes.json"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="handvis-demo", help="output folder (default: ./handvis-demo)")
    p.add_argument("--scenes", type=int, default=24, help=f"number of rendered multi-view scenes, 1-{MAX_SCENES} (default 24)")
    p.add_argument("--views", type=int, default=6, help="cameras per scene, 2-8 (default 6)")
    p.add_argument("--seed", type=int, default=0, help="seed of the rendered scenes and the simulated detector")
    p.add_argument("--model", default="lite", help="model name or folder (default: the embedded 'lite')")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, ...)")
    p.add_argument("--threshold", type=float, default=VISIBLE_THRESHOLD, help="probability above which a joint is 'visible'")
    p.add_argument("--image", default=None, help="run on this image instead of rendered scenes")
    p.add_argument("--boxes", default=None, help="with --image: a boxes JSON (see docs/json_schema.md)")


def check_arguments(args: argparse.Namespace) -> None:
    """Refuse values that would crash the demo or give a table of NaN, before anything is written."""
    if not 0.0 <= args.threshold <= 1.0:  # also refuses NaN
        raise ConfigError(f"must be in [0, 1], got {args.threshold}", field="--threshold")
    if args.image:
        for flag, path in (("--image", args.image), ("--boxes", args.boxes)):
            if path and not Path(path).is_file():
                raise ConfigError(f"no such file: {path}", field=flag)
        return
    if not 1 <= args.scenes <= MAX_SCENES:  # the demo keeps every scene's record for results.json
        raise ConfigError(f"must be 1-{MAX_SCENES} (more scenes: `handvis synth --multiview-scenes N`), "
                          f"got {args.scenes}", field="--scenes")
    if not 2 <= args.views <= 8:
        raise ConfigError(f"must be 2-8, got {args.views}", field="--views")
    # Refused rather than mapped to a valid seed: numpy's SeedSequence takes only seeds >= 0, and any
    # mapping (abs, modulo 2**32) would give two seeds the same scenes without saying so.
    if args.seed < 0:
        raise ConfigError(f"must be >= 0, got {args.seed}", field="--seed")


def run(args: argparse.Namespace) -> int:
    from handvis.io.atomic import ensure_writable_dir
    from handvis.inference.demo import demo_image, render_demo

    check_arguments(args)
    ensure_writable_dir(args.out, field="--out")
    common = dict(out=args.out, model=args.model, device=args.device, threshold=args.threshold)
    try:
        if args.image:
            from handvis.cli.predict import warnings_to_stderr  # noqa: PLC0415

            with warnings_to_stderr("demo"):  # e.g. a boxes file without an entry for the image
                demo_image(args.image, boxes=args.boxes, **common)
        else:
            render_demo(scenes=args.scenes, views=args.views, seed=args.seed, **common)
    except OSError as exc:  # a full disk or a folder made read-only while the demo writes (inputs raise HandvisError)
        raise ConfigError(f"cannot write there ({exc.strerror or exc})", path=exc.filename or args.out,
                          field="--out") from None
    return 0
