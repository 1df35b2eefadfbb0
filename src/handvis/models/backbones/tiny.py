"""A small random CNN for tests and examples. Never a real model: it has no weights to load."""
from __future__ import annotations

import torch
import torch.nn as nn

from handvis.models.backbones.registry import Backbone, register_backbone


class TinyCNN(Backbone):
    """Crops (B, 3, H, W) in 0..255 -> (B, C, H/32, W/32), ImageNet-normalised first like the real ones."""

    def __init__(self, feat_dim: int = 32):
        super().__init__()
        chans = [3, 8, 16, 16, 32, feat_dim]
        self.body = nn.Sequential(*(m for a, b in zip(chans, chans[1:])
                                    for m in (nn.Conv2d(a, b, 3, 2, 1), nn.ReLU())))
        # He init keeps the activations' spread through the ReLUs, so even a random
        # net gives features that vary with the input (PyTorch's default init collapses them).
        for m in self.body:
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)
        self.feat_dim = feat_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(self.normalise(x))


@register_backbone("tiny_cnn", feat_dim=None, licence="none (random weights)", note="random CNN for tests")
def build_tiny_cnn(*, pretrained: bool = False, feat_dim: int = 32, **_) -> TinyCNN:
    return TinyCNN(feat_dim)
