"""Helpers several test modules share (fixtures built on them are in conftest.py)."""
from __future__ import annotations

import torch

from handvis.models.net import ModelConfig, build_model


def tiny_net(presence: bool = False, seed: int = 0):
    """A randomly initialised network on the tiny CNN backbone (fast; its outputs carry no meaning)."""
    torch.manual_seed(seed)
    return build_model(ModelConfig(backbone="tiny_cnn", presence=presence), pretrained=False).eval()
