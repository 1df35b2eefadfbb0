"""MMDet's CSPNeXt backbones (RTMDet / RTMPose), MMDet parameter names (``stem.*``, ``stageN.*``)."""
from __future__ import annotations

from functools import partial
from pathlib import Path

import torch
import torch.nn as nn

from handvis.io.weight_cache import HubFile, Source
from handvis.models.backbones.registry import Backbone, load_weight_file, register_backbone

_MM = "https://download.openmmlab.com/mmdetection/v3.0/rtmdet/cspnext_rsb_pretrain/"


def _mm_file(name: str, file: str) -> HubFile:
    """OpenMMLab's file; its name carries the first hex digits of its sha256."""
    return HubFile(name, (Source(url=_MM + file),), sha256_prefix=file.rsplit("-", 1)[1].split(".")[0],
                   what=f"OpenMMLab CSPNeXt ImageNet weights ({file})", licence="Apache-2.0")


# (deepen, widen) per size; stages: (in, out, blocks, add_identity, spp) before scaling.
_CSPNEXT_SIZE = {"tiny": (0.167, 0.375), "s": (0.33, 0.5), "m": (0.67, 0.75), "l": (1.0, 1.0), "x": (1.33, 1.25)}
_CSPNEXT_STAGES = ((64, 128, 3, True, False), (128, 256, 6, True, False),
                   (256, 512, 6, True, False), (512, 1024, 3, False, True))


class ConvModule(nn.Module):
    """MMCV ConvModule: conv (no bias) -> BN (eps 1e-3, momentum 0.03, as MMDet) -> SiLU."""

    def __init__(self, cin: int, cout: int, k: int, stride: int = 1, groups: int = 1, act: bool = True):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride, k // 2, groups=groups, bias=False)
        self.bn = nn.BatchNorm2d(cout, eps=1e-3, momentum=0.03)
        self.activate = nn.SiLU(inplace=True) if act else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.activate(self.bn(self.conv(x)))


class DepthwiseSeparableConvModule(nn.Module):
    def __init__(self, cin: int, cout: int, k: int):
        super().__init__()
        self.depthwise_conv = ConvModule(cin, cin, k, groups=cin)
        self.pointwise_conv = ConvModule(cin, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pointwise_conv(self.depthwise_conv(x))


class CSPNeXtBlock(nn.Module):
    def __init__(self, c: int, add_identity: bool):
        super().__init__()
        self.conv1 = ConvModule(c, c, 3)
        self.conv2 = DepthwiseSeparableConvModule(c, c, 5)
        self.add_identity = add_identity

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv2(self.conv1(x))
        return out + x if self.add_identity else out


class ChannelAttention(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.global_avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Conv2d(c, c, 1, bias=True)
        self.act = nn.Hardsigmoid(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.act(self.fc(self.global_avgpool(x)))


class CSPLayer(nn.Module):
    def __init__(self, cin: int, cout: int, n: int, add_identity: bool):
        super().__init__()
        mid = cout // 2
        self.main_conv = ConvModule(cin, mid, 1)
        self.short_conv = ConvModule(cin, mid, 1)
        self.final_conv = ConvModule(2 * mid, cout, 1)
        self.blocks = nn.Sequential(*(CSPNeXtBlock(mid, add_identity) for _ in range(n)))
        self.attention = ChannelAttention(2 * mid)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.cat((self.blocks(self.main_conv(x)), self.short_conv(x)), dim=1)
        return self.final_conv(self.attention(y))


class SPPBottleneck(nn.Module):
    def __init__(self, cin: int, cout: int, kernels: tuple[int, ...] = (5, 9, 13)):
        super().__init__()
        mid = cin // 2
        self.conv1 = ConvModule(cin, mid, 1)
        self.poolings = nn.ModuleList(nn.MaxPool2d(k, 1, k // 2) for k in kernels)
        self.conv2 = ConvModule(mid * (len(kernels) + 1), cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv1(x)
        return self.conv2(torch.cat([x] + [p(x) for p in self.poolings], dim=1))


class CSPNeXtBackbone(Backbone):
    """MMDet's CSPNeXt (P5), last stage only: crops (B,3,256,256) in 0..255 -> (B, C, 8, 8)."""

    def __init__(self, size: str = "m"):
        super().__init__()
        deepen, widen = _CSPNEXT_SIZE[size]
        self.name = f"cspnext_{size}"
        c0 = int(_CSPNEXT_STAGES[0][0] * widen)
        self.stem = nn.Sequential(ConvModule(3, c0 // 2, 3, 2), ConvModule(c0 // 2, c0 // 2, 3),
                                  ConvModule(c0 // 2, c0, 3))
        for i, (cin, cout, n, add_id, spp) in enumerate(_CSPNEXT_STAGES, start=1):
            cin, cout = int(cin * widen), int(cout * widen)
            layers: list[nn.Module] = [ConvModule(cin, cout, 3, 2)]
            if spp:
                layers.append(SPPBottleneck(cout, cout))
            layers.append(CSPLayer(cout, cout, max(round(n * deepen), 1), add_id))
            setattr(self, f"stage{i}", nn.Sequential(*layers))
        self.feat_dim = int(_CSPNEXT_STAGES[-1][1] * widen)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.stem(self.normalise(x))
        for i in range(1, 5):
            x = getattr(self, f"stage{i}")(x)
        return x


def build_cspnext(size: str, *, pretrained: bool = True, weights: str | Path | None = None,
                  trust_checkpoint: bool = False) -> CSPNeXtBackbone:
    bb = CSPNeXtBackbone(size)
    if pretrained:
        load_weight_file(bb, weights, f"cspnext_{size}.pth", trust_checkpoint=trust_checkpoint,
                         to_state=lambda sd, path: cspnext_state(sd, bb))
    return bb


def cspnext_state(sd: dict, bb: nn.Module) -> dict:
    """An MMDet checkpoint's state dict -> ours: ``backbone.*`` keys without the prefix (or all keys)."""
    state = {k[len("backbone."):]: v for k, v in sd.items() if k.startswith("backbone.")} or dict(sd)
    # Older checkpoints lack num_batches_tracked; it does not change inference.
    for k, v in bb.state_dict().items():
        if k.endswith("num_batches_tracked"):
            state.setdefault(k, v)
    return state


_FILES = {"tiny": "cspnext-tiny_imagenet_600e-3a2dd350.pth", "s": "cspnext-s_imagenet_600e-ea671761.pth",
          "m": "cspnext-m_8xb256-rsb-a1-600e_in1k-ecb3bbd9.pth", "l": "cspnext-l_8xb256-rsb-a1-600e_in1k-6a760974.pth",
          "x": "cspnext-x_8xb256-rsb-a1-600e_in1k-b3f78edd.pth"}
for _size, (_, _widen) in _CSPNEXT_SIZE.items():
    register_backbone(f"cspnext_{_size}", feat_dim=int(_CSPNEXT_STAGES[-1][1] * _widen),
                      weights=_mm_file(f"cspnext_{_size}.pth", _FILES[_size]),
                      aliases=("cspnext",) if _size == "m" else (),
                      note="OpenMMLab CSPNeXt (ImageNet)")(partial(build_cspnext, _size))
