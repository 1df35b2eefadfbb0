"""`handvis evaluate`: metrics tables and plots for one or several models over dataset subsets."""
from __future__ import annotations

import argparse

from handvis.joints import VISIBLE_THRESHOLD


HELP = "evaluate models (e.g. the seeds of a run) per subset and overall; writes CSV/JSON/Markdown and plots"
EXAMPLES = """  handvis evaluate runs/ours/seed0 runs/ours/seed1 --root /data/HInt --out runs/ours/eval
  handvis evaluate synth --root synth_data --data hint"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("models", nargs="+", help="model folders, run folders (<out>/seed<k> -> its best/), or names")
    from handvis.data import DATASET_KINDS  # noqa: PLC0415 (choices from the registry)

    p.add_argument("--data", default="hint", choices=DATASET_KINDS, help="dataset format")
    p.add_argument("--root", required=True, help="dataset root (HInt folder, COCO json, or jsonl file)")
    p.add_argument("--subsets", default=None,
                   help="comma-separated subsets (HInt default: the TEST_* subsets in --root, e.g. "
                        "TEST_ego4d_img,TEST_epick_img,TEST_newdays_img or TEST_synth_img)")
    p.add_argument("--out", default="runs/eval", help="output folder")
    p.add_argument("--threshold", type=float, default=VISIBLE_THRESHOLD)
    p.add_argument("--min-box", type=float, default=20.0,
                   help="hands whose box is narrower or lower than this many pixels are left out (default 20, the "
                        "paper's; real photos' far-away hands are 10-30 px)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--device", default="cpu")
    p.add_argument("--read-at", choices=("auto", "landmarks", "keypoints"), default="auto",
                   help="where the embedded models read each hand's joints: 'auto' (default) at the dataset's "
                        "keypoints where a JSONL record says they are a detector's (keypoints_from: the points "
                        "handvis predict reads), else at the model's own landmarks; 'keypoints' at any "
                        "keypoints given; 'landmarks' always at the model's own")
    p.add_argument("--examples", type=int, default=10, help="number of example crops to draw")
    p.add_argument("--trust-checkpoint", action="store_true", help="allow full unpickling of .pt checkpoints")
    p.add_argument("--quiet", action="store_true")


def with_flag_hint(fn, *args, **kwargs):
    """Call ``fn``; an UnsafeCheckpointError also names this command's --trust-checkpoint flag."""
    from handvis.errors import UnsafeCheckpointError

    try:
        return fn(*args, **kwargs)
    except UnsafeCheckpointError as exc:
        raise UnsafeCheckpointError(f"{exc} With this command, --trust-checkpoint opts in too.") from None


def default_subsets(kind: str, root) -> list:
    """The subsets to evaluate when --subsets is not given.

    HInt: the paper's three TEST_* subsets when they are all there, else the TEST_* subsets that
    exist in ``root`` (``handvis synth`` writes TEST_synth_img), else every subset there.
    Other formats: the whole file (``[None]``).
    """
    from handvis.training.config import HINT_TEST
    from handvis.data.hint import discover_subsets

    if kind != "hint":
        return [None]
    if not root.is_dir():
        return list(HINT_TEST)  # the dataset reports the missing root
    found = discover_subsets(root)
    if all(s in found for s in HINT_TEST):
        return list(HINT_TEST)
    tests = [s for s in found if s.upper().startswith("TEST")]
    if not found:
        from handvis.errors import ConfigError

        raise ConfigError(f"{root} holds no subset (a folder of images with their annotations, HInt layout); "
                          "give the folder that holds them, e.g. one `handvis synth --out DIR` wrote", field="--root")
    return tests or found


def model_labels(specs: list[str]) -> list[str]:
    """A table label per model: a folder's name, with as many parent folders as tell it apart
    (``run2/seed0``, ``run3/seed0``); a name as given."""
    from pathlib import Path

    parts = [Path(s).parts if Path(s).exists() else (s,) for s in specs]
    labels = []
    for i, p in enumerate(parts):
        k = 1
        while k < len(p) and sum(q[-k:] == p[-k:] for q in parts) > 1:
            k += 1
        label = "/".join(p[-k:])
        while label in labels:  # the same model given twice
            label += "_"
        labels.append(label)
    return labels


def resolve_model_path(spec: str) -> str:
    from pathlib import Path

    path = Path(spec)
    if path.is_dir() and not (path / "config.json").exists() and (path / "best" / "config.json").exists():
        return str(path / "best")
    return spec


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import sys

    from handvis.data import build_dataset
    from handvis.evaluation.evaluate import (metrics_table, predict_subsets, renderer_labels, save_predictions, write_plots,
                                  write_tables)
    from handvis.models.net import load_model

    from handvis.io.atomic import ensure_writable_dir
    from handvis.errors import ConfigError

    if not 0.0 <= args.threshold <= 1.0:
        raise ConfigError(f"must be in [0, 1], got {args.threshold}", field="--threshold")
    for flag, value, low in (("--batch-size", args.batch_size, 1), ("--workers", args.workers, 0),
                             ("--examples", args.examples, 0), ("--min-box", args.min_box, 1)):
        if value < low:
            raise ConfigError(f"must be at least {low}, got {value}", field=flag)
    out = ensure_writable_dir(args.out, field="--out")
    names = {}
    for spec, label in zip(args.models, model_labels(args.models)):
        path = resolve_model_path(spec)
        names[label] = with_flag_hint(load_model, path, device=args.device, trust_checkpoint=args.trust_checkpoint)
    subsets = ([s.strip() for s in args.subsets.split(",") if s.strip()] if args.subsets
               else default_subsets(args.data, Path(args.root)))
    datasets = {}
    for s in subsets:
        datasets[s or "all"] = build_dataset(args.data, args.root, subsets=[s] if s else None, augment="none",
                                             min_bbox_side=args.min_box)
    result = predict_subsets(names, datasets, batch_size=args.batch_size, num_workers=args.workers,
                             device=args.device, progress=not args.quiet, read_at=args.read_at)
    table = metrics_table(result, threshold=args.threshold,
                          labels={s: renderer_labels(ds) for s, ds in datasets.items()})
    save_predictions(result, out)
    paths = write_tables(table, out)
    paths += write_plots(result, table, out, datasets, num_examples=args.examples)
    for s, preds in result[next(iter(result))].items():
        if preds.skipped:
            print(f"handvis evaluate: {s}: skipped {len(preds.skipped)} unreadable sample(s): "
                  f"{'; '.join(preds.skipped[:5])}", file=sys.stderr)
    print((out / "metrics.md").read_text())
    print("wrote: " + ", ".join(str(p) for p in paths))
    return 0
