"""torchvision's ResNets (plain torch, torchvision parameter names kept under ``body.N``).

Full HVD checkpoints store them as ``body.{0..7}.*`` (a Sequential); torchvision's
own files (conv1.*, layer1.*, ..., fc.*) are mapped by :func:`torchvision_resnet_to_body`.
"""
from __future__ import annotations

from functools import partial
from pathlib import Path

import torch
import torch.nn as nn

from handvis.io import weights as W
from handvis.io.weight_cache import HubFile, Source
from handvis.errors import CheckpointError
from handvis.models.backbones.registry import Backbone, load_weight_file, register_backbone

_TV = "https://download.pytorch.org/models/"


def _tv_file(name: str, file: str) -> HubFile:
    """torchvision's file; its name carries the first hex digits of its sha256."""
    return HubFile(name, (Source(url=_TV + file),), sha256_prefix=file.rsplit("-", 1)[1].split(".")[0],
                   what=f"torchvision ImageNet weights ({file})", licence="BSD-3-Clause")


def _downsample(cin: int, cout: int, stride: int) -> nn.Module | None:
    """torchvision's shortcut projection (1x1 conv + BN) where the block changes size, else None."""
    if stride == 1 and cin == cout:
        return None
    return nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, width: int, stride: int = 1):
        super().__init__()
        cout = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _downsample(cin, cout, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + idt)


class Bottleneck(nn.Module):
    """torchvision's v1.5 bottleneck: the stride sits on the 3x3 conv."""

    expansion = 4

    def __init__(self, cin: int, width: int, stride: int = 1):
        super().__init__()
        cout = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, cout, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _downsample(cin, cout, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + idt)


_RESNET = {"resnet18": (BasicBlock, (2, 2, 2, 2)), "resnet34": (BasicBlock, (3, 4, 6, 3)),
           "resnet50": (Bottleneck, (3, 4, 6, 3)), "resnet101": (Bottleneck, (3, 4, 23, 3)),
           "resnet152": (Bottleneck, (3, 8, 36, 3))}
# torchvision's top-level names -> index in ``body`` (HVD keeps them in a Sequential).
_RESNET_BODY = {"conv1": 0, "bn1": 1, "layer1": 4, "layer2": 5, "layer3": 6, "layer4": 7}


class ResNetBackbone(Backbone):
    """conv1 ... layer4 of a ResNet; crops (B,3,256,256) in 0..255 -> (B, 512 or 2048, 8, 8)."""

    def __init__(self, name: str):
        super().__init__()
        block, counts = _RESNET[name]
        self.name = name
        layers: list[nn.Module] = [nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64),
                                   nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1)]
        cin = 64
        for i, n in enumerate(counts):
            width = 64 * 2 ** i
            blocks = []
            for j in range(n):
                blocks.append(block(cin, width, stride=2 if (j == 0 and i > 0) else 1))
                cin = width * block.expansion
            layers.append(nn.Sequential(*blocks))
        self.body = nn.Sequential(*layers)
        self.feat_dim = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(self.normalise(x))


def torchvision_resnet_to_body(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """torchvision ResNet keys (conv1.*, layer1.*, ...; fc.* dropped) -> ``body.N.*``."""
    out = {}
    for k, v in sd.items():
        top, rest = k.split(".", 1)
        if top == "fc":
            continue
        if top not in _RESNET_BODY:
            raise KeyError(k)
        out[f"body.{_RESNET_BODY[top]}.{rest}"] = v
    return out


def build_resnet(name: str, *, pretrained: bool = True, weights: str | Path | None = None,
                 trust_checkpoint: bool = False) -> ResNetBackbone:
    bb = ResNetBackbone(name)
    if pretrained:
        load_weight_file(bb, weights, f"{name}.pth", trust_checkpoint=trust_checkpoint, to_state=resnet_state)
    return bb


def resnet_state(sd: dict, path: Path) -> dict:
    """A ResNet file's state dict -> ours: ``body.*`` kept, torchvision's names mapped."""
    try:
        return sd if any(k.startswith("body.") for k in sd) else torchvision_resnet_to_body(sd)
    except (KeyError, ValueError, AttributeError):
        raise CheckpointError(f"not torchvision ResNet weights; looks like {W.describe_state_dict(sd)}",
                              path=path) from None


# name -> torchvision's published file
_FILES = {"resnet18": "resnet18-f37072fd.pth", "resnet34": "resnet34-b627a593.pth",
          "resnet50": "resnet50-11ad3fa6.pth", "resnet101": "resnet101-cd907fc2.pth",
          "resnet152": "resnet152-f82ba261.pth"}
for _name, (_block, _) in _RESNET.items():
    register_backbone(_name, feat_dim=512 * _block.expansion, weights=_tv_file(f"{_name}.pth", _FILES[_name]),
                      note="torchvision ImageNet ResNet")(partial(build_resnet, _name))
