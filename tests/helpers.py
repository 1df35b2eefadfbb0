"""Helpers several test modules share (fixtures built on them are in conftest.py)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from handvis.models.net import ModelConfig, build_model


def tiny_net(presence: bool = False, seed: int = 0):
    """A randomly initialised network on the tiny CNN backbone (fast; its outputs carry no meaning)."""
    torch.manual_seed(seed)
    return build_model(ModelConfig(backbone="tiny_cnn", presence=presence), pretrained=False).eval()


def edit_hint_annotation(path: Path, field: str, value: Any, index: int | None = None) -> None:
    """Set ``field`` (or its element ``index``) of a HInt JSON annotation, which may be a one-element list."""
    ann = json.loads(path.read_text())
    ann = ann[0] if isinstance(ann, list) else ann
    if index is None:
        ann[field] = value
    else:
        ann[field][index] = value
    path.write_text(json.dumps(ann))
