"""Datasets that yield (crop, target, mask, meta): HInt, COCO-WholeBody hands, JSON lines.

``build_dataset`` is the factory by kind. It lives here, above the readers, so that the readers
import :mod:`handvis.data.base` and nothing imports back (no import loop).
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from handvis.errors import ConfigError

if TYPE_CHECKING:  # the readers (and torch) load only when a dataset is built: `handvis --help` stays fast
    from handvis.data.base import HandCropDataset

__all__ = ["DATASET_KINDS", "build_dataset"]

DATASET_KINDS = ("hint", "coco", "jsonl")


def build_dataset(kind: str, root: str | Path, subsets: Sequence[str] | str | None = None,
                  **kwargs) -> "HandCropDataset":
    """Build a dataset by kind.

    - ``hint``: ``root`` holds ``<subset>/<base>.{json,jpg}`` (``HIntDataset``);
    - ``coco``: ``root`` is a COCO folder (``annotations/*wholebody*<split>*.json`` and
      ``<subset>/`` images, subsets like ``val2017``) or one annotation JSON (``CocoWholeBodyHands``);
    - ``jsonl``: ``root`` is a ``.jsonl`` file or a folder of ``<subset>.jsonl`` files (``JsonlHands``).

    Other keyword arguments (augment, seed, normalize, strict, ...) go to the dataset.
    """
    if isinstance(subsets, str):
        subsets = [subsets]
    if kind == "hint":
        from handvis.data.hint import HIntDataset
        return HIntDataset(root, subsets, **kwargs)
    if kind in ("coco", "coco_wholebody"):
        from handvis.data.coco_wholebody import CocoWholeBodyHands
        return CocoWholeBodyHands.from_root(root, subsets, **kwargs)
    if kind == "jsonl":
        from handvis.data.jsonl import JsonlHands
        return JsonlHands.from_root(root, subsets, **kwargs)
    raise ConfigError(f"unknown dataset kind {kind!r}; choose one of {list(DATASET_KINDS)}", field="kind")
