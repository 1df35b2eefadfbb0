"""`handvis triangulate`: compare visibility weighting schemes for multi-view triangulation."""
from __future__ import annotations

import argparse

from handvis.errors import ConfigError

HELP = "triangulate multi-view 2D keypoints with visibility weights and compare weighting schemes"
# The simulation holds about 130 KB per frame and view at its peak (the occlusion test of every joint
# against every bone in every view): 4 GB at this many. A rig of more than 64 cameras is no hand rig.
MAX_SIM_FRAME_VIEWS = 32_000
MAX_SIM_VIEWS = 64
EXAMPLES = """  handvis triangulate --simulate 50 --out tri_sim
  handvis triangulate handvis-demo/detections.npz --out tri_demo
  handvis triangulate --dataset dexycb --root /data/DexYCB --predictions preds.npz --out tri_dexycb"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Triangulate 2D keypoints (unweighted, detector-confidence, predicted-visibility and oracle weights) "
        "and write triangulation.csv/.json/.md and a box plot. Inputs: a predictions NPZ with cameras, "
        "a dataset with --dataset/--root/--predictions, or the synthetic benchmark with --simulate N.")
    parser.add_argument("predictions_npz", nargs="?", help="predictions NPZ (handvis-multiview format) with cameras")
    parser.add_argument("--out", default="triangulation", help="output folder (default: ./triangulation)")
    from handvis.triangulation.dlt import METHODS  # noqa: PLC0415 (choices from the registries)
    from handvis.triangulation.readers import DATASETS  # noqa: PLC0415

    parser.add_argument("--dataset", choices=DATASETS,
                        help="read cameras and ground truth from this dataset")
    parser.add_argument("--root", help="dataset root (for multiview: the scene folder)")
    parser.add_argument("--predictions", help="predictions NPZ aligned with the dataset's frames")
    parser.add_argument("--simulate", type=int, metavar="N", help=f"run the synthetic study with N frames per setting (N x --views at most {MAX_SIM_FRAME_VIEWS})")
    parser.add_argument("--views", type=int, default=8, help=f"cameras in the synthetic rig, 2-{MAX_SIM_VIEWS} (default 8)")
    parser.add_argument("--auc", type=float, nargs="+", default=[0.67, 0.8, 0.94, 1.0],
                        help="ROC-AUCs of the simulated visibility against the true one, each in [0.5, 1] "
                             "(0.5 = chance, 1 = perfect)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulation, >= 0")
    parser.add_argument("--method", choices=METHODS, default="fast",
                        help="DLT solver (default fast, the library's: closed-form normal equations; svd and eigh "
                             "give the same points)")
    parser.add_argument("--depth-reweight", action="store_true", help="second DLT pass with rows / depth")
    parser.add_argument("--min-views", type=int, default=2,
                        help="fewest views with a detection for a joint to be triangulated, >= 2")
    parser.add_argument("--occluded-weight", type=float, default=0.02,
                        help="oracle weight of occluded joints, in [0, 1] (visible joints weigh 1)")
    parser.add_argument("--frame-step", type=int, default=1, help="use every k-th dataset frame")
    parser.add_argument("--no-plot", action="store_true", help="skip the box plot")


def check_arguments(args: argparse.Namespace) -> None:
    """Refuse values that would crash the DLT or quietly give all-NaN tables, before any work."""
    modes = sum(x is not None for x in (args.predictions_npz, args.dataset, args.simulate))
    if modes != 1:
        raise ConfigError("give exactly one of: PRED.npz, --dataset (with --root and --predictions), --simulate N",
                          field="arguments")
    if args.dataset is not None and not (args.root and args.predictions):
        raise ConfigError("--dataset needs --root and --predictions", field="--dataset")
    if args.min_views < 2:
        raise ConfigError(f"must be >= 2 (a point needs two views), got {args.min_views}", field="--min-views")
    if not 0.0 <= args.occluded_weight <= 1.0:  # also refuses NaN
        raise ConfigError(f"must be in [0, 1], got {args.occluded_weight}", field="--occluded-weight")
    if args.frame_step < 1:
        raise ConfigError(f"must be >= 1, got {args.frame_step}", field="--frame-step")
    # Refused rather than mapped to a valid seed: numpy's SeedSequence takes only seeds >= 0, and any
    # mapping (abs, modulo 2**32) would give two seeds the same simulation without saying so.
    if args.seed < 0:
        raise ConfigError(f"must be >= 0, got {args.seed}", field="--seed")
    if args.simulate is None:
        return
    if args.simulate < 1:
        raise ConfigError(f"must be >= 1, got {args.simulate}", field="--simulate")
    if not 2 <= args.views <= MAX_SIM_VIEWS:
        raise ConfigError(f"must be 2-{MAX_SIM_VIEWS} (a point needs two views), got {args.views}", field="--views")
    if args.simulate * args.views > MAX_SIM_FRAME_VIEWS:
        raise ConfigError(f"frames x --views must be at most {MAX_SIM_FRAME_VIEWS} (about 130 KB of memory "
                          f"each, 4 GB in all), got {args.simulate} x {args.views}", field="--simulate")
    if args.min_views > args.views:
        raise ConfigError(f"{args.min_views} is more than the {args.views} --views: every joint would be NaN",
                          field="--min-views")
    for auc in args.auc:
        if not 0.5 <= auc <= 1.0:  # an AUC under 0.5 is a visibility worse than chance
            raise ConfigError(f"each must be in [0.5, 1], got {auc}", field="--auc")


def run(args: argparse.Namespace) -> int:
    from handvis.io.atomic import ensure_writable_dir
    from handvis.triangulation import study

    check_arguments(args)
    ensure_writable_dir(args.out, field="--out")
    kw = dict(method=args.method, depth_reweight=args.depth_reweight, min_views=args.min_views,
              occluded_weight=args.occluded_weight)
    if args.simulate is not None:
        comps = study.run_simulation(args.simulate, num_views=args.views, seed=args.seed, aucs=args.auc, **kw)
    elif args.dataset is not None:
        reader_kwargs = {} if args.dataset == "multiview" else {"frame_step": args.frame_step}
        comps = [study.run_dataset(args.dataset, args.root, args.predictions, reader_kwargs=reader_kwargs, **kw)]
    else:
        comps = [study.run_predictions(args.predictions_npz, **kw)]
    paths = study.write_outputs(comps, args.out, plot=not args.no_plot, params={k: v for k, v in vars(args).items() if not k.startswith("_")})
    print(open(paths["md"]).read())
    print(f"wrote to {args.out}/: " + ", ".join(str(p) for p in paths.values()))
    return 0
