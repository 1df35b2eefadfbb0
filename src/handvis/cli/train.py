"""`handvis train CONFIG.yaml [key=value ...]`: train one or several seeds of an experiment."""
from __future__ import annotations

import argparse
import json

HELP = "train a visibility head (or a whole model) from a YAML config; resumes from <out>/seed<k>/last"
EXAMPLES = """  handvis train lite data.root=synth_data        # the embedded default model
  handvis train table1/ours data.root=/data/HInt
  handvis train defaults data.root=/data/HInt train.epochs=10 --seeds 0"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="experiment YAML (see configs/); use 'defaults' for the built-in defaults")
    p.add_argument("overrides", nargs="*", help="key.sub=value overrides, e.g. train.epochs=10 data.root=/data/HInt")
    p.add_argument("--seeds", type=str, default=None, help="comma-separated seeds (default: the config's `seeds`)")
    p.add_argument("--no-resume", action="store_true", help="start over even if <out>/seed<k>/last exists")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def parse_seeds(text: str) -> list[int]:
    """'0,1,2' -> [0, 1, 2]; ConfigError naming --seeds otherwise."""
    from handvis.errors import ConfigError

    parts = [p.strip() for p in text.split(",") if p.strip()]
    try:
        seeds = [int(p) for p in parts]
    except ValueError:
        raise ConfigError(f"must be comma-separated integers like 0,1,2, got {text!r}", field="--seeds") from None
    if not seeds or any(s < 0 for s in seeds):
        raise ConfigError(f"must be comma-separated integers >= 0 like 0,1,2, got {text!r}", field="--seeds")
    return seeds


def run(args: argparse.Namespace) -> int:
    from handvis.training import distributed
    from handvis.training.config import load_config
    from handvis.training.trainer import run_training

    cfg = load_config(None if args.config == "defaults" else args.config, args.overrides)
    seeds = parse_seeds(args.seeds) if args.seeds is not None else (cfg.seeds or [cfg.train.seed])
    metric = cfg.train.select_metric
    for seed in seeds:
        out = run_training(cfg, seed=seed, progress=not args.quiet, resume=not args.no_resume)
        best = out / "best" / "config.json"
        summary = json.loads(best.read_text()).get("provenance", {}) if best.exists() else {}
        value = summary.get("best_" + metric)
        shown = f"{value:.3f}" if isinstance(value, (int, float)) else "n/a (no epoch improved it)"
        what = f"best {metric} = {shown}"
        if not cfg.data.val_subsets and isinstance(value, (int, float)):  # no validation: selected by training loss
            what = f"no validation split: best = the lowest training loss, {-value:.3f}"
        if distributed.is_main():  # under torchrun every rank trains; one reports
            print(f"seed {seed}: {out} ({what})")
    if cfg.ensemble and distributed.is_main():
        write_ensemble(cfg)
    return 0


def write_ensemble(cfg) -> None:
    """<out>/ensemble from the best checkpoints of all the config's seeds, once they all exist."""
    from pathlib import Path

    from handvis.models.ensemble import assemble_ensemble

    root = Path(cfg.out)
    folders = [root / f"seed{s}" / "best" for s in cfg.seeds]
    missing = [str(f.parent.name) for f in folders if not (f / "config.json").is_file()]
    if missing:
        print(f"ensemble: not written yet; {', '.join(missing)} not trained (run the remaining seeds)")
        return
    out = assemble_ensemble(folders, root / "ensemble")
    print(f"ensemble of seeds {', '.join(map(str, cfg.seeds))}: {out}")
