"""`handvis extract CONFIG.yaml [key=value ...]`: build the feature caches of an experiment ahead of training."""
from __future__ import annotations

import argparse

HELP = "run the frozen backbone once over the train/val splits and cache the features (sharded, resumable)"
EXAMPLES = """  handvis extract configs/table1/ours.yaml data.root=/data/HInt --splits train,val"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="experiment YAML (see configs/)")
    p.add_argument("overrides", nargs="*", help="key.sub=value overrides")
    p.add_argument("--splits", default="train,val", help="comma-separated splits to extract (train,val,test)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--shard-size", type=int, default=1024,
                   help="rows per shard file: the unit of resuming and of the work each torchrun rank takes")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from handvis.training import distributed
    from handvis.training.config import load_config
    import torch

    from handvis.training.trainer import build_net, check_data_root, init_seed, prepare_cache, resolve_device

    from handvis.errors import ConfigError

    splits = [s.strip() for s in args.splits.split(",") if s.strip()]
    unknown = [s for s in splits if s not in ("train", "val", "test")]
    if unknown or not splits:
        raise ConfigError(f"must be a comma-separated subset of train,val,test, got {args.splits!r}", field="--splits")
    if args.shard_size < 1:
        raise ConfigError(f"must be at least 1, got {args.shard_size}", field="--shard-size")
    cfg = load_config(args.config, args.overrides)
    check_data_root(cfg)  # before the backbone: a missing dataset is the first thing to fix
    distributed.init()  # under torchrun the ranks split the shards (docs/distributed.md)
    device = distributed.local_device(resolve_device(cfg.train.device))
    torch.manual_seed(init_seed(cfg))  # as `handvis train` does, so a random-init backbone matches its cache
    net = build_net(cfg).to(device).eval()
    root = Path(cfg.train.cache_dir) if cfg.train.cache_dir else Path(cfg.out) / "features"
    for split in splits:
        cache = prepare_cache(net, cfg, split, root / split, device=device, progress=not args.quiet,
                              shard_size=args.shard_size)
        skipped = f"; skipped {len(cache.skipped)} unreadable: {'; '.join(cache.skipped[:3])}" if cache.skipped else ""
        if distributed.is_main():
            print(f"{split}: {len(cache)} rows of {cache.feature_shape} in {cache.folder}{skipped}")
    return 0
