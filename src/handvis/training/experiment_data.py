"""An experiment's data: the datasets of its splits and their feature caches.

``build_datasets`` reads the data section of a config; ``prepare_cache`` extracts (or reuses) the
frozen backbone's features of a split, one cache per data subset (``features.CacheUnion`` joins
them), so adding a subset to a config extracts only that subset.
"""
from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Sequence

from handvis.training import distributed
from handvis.io.atomic import ensure_writable_dir, remove_stale_temps
from handvis.training.config import ExperimentConfig
from handvis.errors import ConfigError, HandvisError


def init_seed(cfg: ExperimentConfig) -> int:
    """The seed a backbone is built from (``handvis extract`` and every training seed use it)."""
    return cfg.seeds[0] if cfg.seeds else 0


def check_data_root(cfg: ExperimentConfig) -> None:
    """ConfigError naming ``data.root`` when it is unset or does not exist."""
    root = cfg.data.root
    if not root:
        raise ConfigError("not set: give the dataset, e.g. data.root=/path/to/dataset", field="data.root")
    if not Path(root).exists():
        raise ConfigError("data root does not exist (set data.root=/path/to/dataset)", path=root,
                          field="data.root")


def build_datasets(cfg: ExperimentConfig, split: str, *, augment: bool, copy: int = 0, seed: int = 0,
                   subsets: Sequence[str] | None = None):
    """The dataset of ``split`` (train/val/test) per the data section (or of ``subsets`` of it)."""
    from handvis.data import build_dataset

    d = cfg.data
    check_data_root(cfg)
    if subsets is None:
        subsets = split_subsets(cfg, split)
    return build_dataset(d.kind, d.root, subsets=subsets, min_bbox_side=d.min_bbox_side,
                         augment=d.augment if augment else "none", seed=seed, copy=copy)


def split_subsets(cfg: ExperimentConfig, split: str) -> list[str]:
    d = cfg.data
    return list({"train": d.train_subsets, "val": d.val_subsets, "test": d.test_subsets}[split] or [])


def prepare_cache(net, cfg: ExperimentConfig, split: str, folder: Path, *, device, progress=True, shard_size=1024):
    """Extract (or reuse) the feature cache of one split. Training splits get ``augment_copies`` copies.

    A split of several subsets gets one cache per subset, ``folder/<subset>``, read as one
    (features.CacheUnion): adding a subset to the config extracts only the new one. A split of one
    subset keeps its cache in ``folder`` itself (so going from one subset to two extracts both).
    """
    from handvis.training.feature_cache import CacheUnion

    subsets = split_subsets(cfg, split)
    if len(subsets) < 2:
        return _prepare_part(net, cfg, split, None, folder, device=device, progress=progress, shard_size=shard_size)
    if len(set(subsets)) < len(subsets):
        raise ConfigError(f"a subset is listed twice: {subsets}", field=f"data.{split}_subsets")
    if distributed.is_main() and (folder / "manifest.json").is_file():
        size = sum(f.stat().st_size for f in folder.glob("shard_*")) / 1e9
        warnings.warn(f"{folder} holds a cache in one folder (a split of one subset, or the layout before caches "
                      f"per subset); with {len(subsets)} subsets each gets its own, so it is not used (delete its "
                      f"manifest.json and shard_* files to free {size:.1f} GB)", stacklevel=2)
    parts = [_prepare_part(net, cfg, split, [name], folder / re.sub(r"[^A-Za-z0-9._-]", "_", name),
                           device=device, progress=progress, shard_size=shard_size) for name in subsets]
    return CacheUnion(folder, parts)


def _prepare_part(net, cfg: ExperimentConfig, split: str, subsets: list[str] | None, folder: Path, *, device,
                  progress: bool, shard_size: int):
    """The cache of ``subsets`` of ``split`` (None: all of the split's) in ``folder``."""
    from handvis.training.feature_cache import ExtractSettings, FeatureCache, extract_features, ids_sha, module_fingerprint

    augmented = cfg.data.augment_copies if split == "train" else 0
    source = cfg.data.landmarks if split == "train" else "predicted"
    # "both": one more copy of every training hand, unaugmented, on its true joints (the last copy)
    copies = augmented + (source == "both")
    base = build_datasets(cfg, split, augment=False, subsets=subsets)
    ids = base.sample_ids()
    dataset = f"{cfg.data.kind}:{Path(cfg.data.root).resolve()}:{split}" + (f":{subsets[0]}" if subsets else "")
    settings = ExtractSettings(
        backbone=cfg.model.backbone, weights_fingerprint=module_fingerprint(net.backbone),
        dataset=dataset, sample_ids_sha=ids_sha(ids),
        crop={"size": 256, "expand": 1.25}, augment=cfg.data.augment if augmented else "none", copies=copies,
        seed=init_seed(cfg), dtype=cfg.train.cache_dtype,
        landmarks=None if source == "predicted" else {"source": source, "noise": list(cfg.data.landmark_noise)})
    batch_fn = None
    if source != "predicted":
        from handvis.training.true_landmarks import check_true_joints, true_landmark_features

        check_true_joints(base, cfg.data.root)
        batch_fn = true_landmark_features(net, cfg.data.landmark_noise, settings.seed, device,
                                          first_copy=0 if source == "true_3d" else copies)
    if (folder / "manifest.json").exists():  # a complete cache is only read (it may be on read-only storage)
        try:
            return FeatureCache(folder, expect=settings)
        except HandvisError as exc:
            if "incomplete" not in str(exc):
                raise
    if distributed.is_main():  # (the other ranks wait for it in extract_features)
        ensure_writable_dir(folder, field="train.cache_dir")
        remove_stale_temps(folder)  # shards of a killed extraction that never got their final name

    def dataset_for_copy(k: int):
        if k == 0 or k > augmented:  # the clean pass, and the true-landmark copy of "both"
            return base
        return build_datasets(cfg, split, augment=True, copy=k, seed=settings.seed, subsets=subsets)

    return extract_features(lambda x: net.features(x), dataset_for_copy, folder, settings, sample_ids=ids,
                            shard_size=shard_size, batch_size=min(cfg.train.batch_size, 64),
                            num_workers=cfg.data.num_workers,
                            device=device, progress=progress, batch_fn=batch_fn)
