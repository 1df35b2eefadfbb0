"""torchvision's ViTs as feature maps (optional: needs a torchvision that matches torch).

Default weights are torchvision's own (its weight enums download them); ``weights=``
gives a local file instead. Full HVD checkpoints store them as ``vit.*``.
"""
from __future__ import annotations

import importlib
from functools import partial
from pathlib import Path

import torch
import torch.nn.functional as F

from handvis.io import weights as W
from handvis.errors import ConfigError
from handvis.models.backbones.registry import Backbone, register_backbone

# name -> feature width
_TV_VIT = {"vit_b_16": 768, "vit_b_32": 768, "vit_l_16": 1024, "vit_l_32": 1024, "vit_h_14": 1280}
_ALIASES = {"vit_b_16": ("vit_b",), "vit_l_16": ("vit_l",), "vit_h_14": ("vit_h",)}


def _torchvision():
    try:
        return importlib.import_module("torchvision")
    except Exception as e:  # ImportError, or a build that does not match our torch
        raise ImportError(f"this backbone needs torchvision, which cannot be imported here ({e}); install a "
                          "torchvision build that matches your torch") from None


class TorchvisionViT(Backbone):
    """A torchvision ViT as a feature map: normalise, resize to its image size, drop the class token.

    Crops (B, 3, H, W) in 0..255 -> (B, C, g, g) with g = image_size / patch_size.
    ``vit_kwargs`` go to torchvision's builder (e.g. ``image_size``, ``dropout``).
    """

    def __init__(self, name: str, pretrained: bool, weights: str | Path | None, *, trust_checkpoint: bool = False,
                 **vit_kwargs):
        super().__init__()
        tv = _torchvision()
        self.name = name
        tv_weights = None
        if pretrained and weights is None:
            enum = tv.models.get_model_weights(name)
            tv_weights = enum.IMAGENET1K_SWAG_LINEAR_V1 if name == "vit_h_14" else enum.DEFAULT
        try:
            self.vit = getattr(tv.models, name)(weights=tv_weights, **vit_kwargs)
        except (TypeError, ValueError) as e:  # an unknown keyword, or one that contradicts the weights
            raise ConfigError(f"torchvision {name} cannot be built with {vit_kwargs} ({e})",
                              field="backbone_kwargs") from None
        self.feat_dim = int(self.vit.hidden_dim)
        self.grid = int(self.vit.image_size // self.vit.patch_size)
        if pretrained and weights is not None:
            W.load_strict(self.vit, W.read_checkpoint(weights, trust_checkpoint=trust_checkpoint), path=weights,
                          what=f"torchvision {name}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.normalise(x)
        size = self.vit.image_size
        x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
        t = self.vit._process_input(x)
        t = torch.cat([self.vit.class_token.expand(t.shape[0], -1, -1), t], dim=1)
        t = self.vit.encoder(t)[:, 1:]
        return t.transpose(1, 2).reshape(t.shape[0], self.feat_dim, self.grid, self.grid)


def build_tv_vit(name: str, *, pretrained: bool = True, weights: str | Path | None = None,
                 trust_checkpoint: bool = False, **vit_kwargs) -> TorchvisionViT:
    return TorchvisionViT(name, pretrained, weights, trust_checkpoint=trust_checkpoint, **vit_kwargs)


for _name, _dim in _TV_VIT.items():
    register_backbone(_name, feat_dim=_dim, aliases=_ALIASES.get(_name, ()),
                      licence="see torchvision (vit_h_14 SWAG weights: CC-BY-NC 4.0)",
                      note="torchvision ImageNet ViT (weights from torchvision)")(
        partial(build_tv_vit, _name))
