"""Backbone registry: name -> builder of a frozen-able feature extractor.

Every backbone takes the (B, 3, 256, 256) ImageNet-normalised RGB crop of
``handvis.crop.to_tensor`` and returns a feature map (B, C, h, w); it exposes
``feat_dim`` (= C). The ViTs of WiLoR and HaMeR take the centre 256x192 of the
crop themselves (columns 32:-32), as the published code does.

Published backbones are never silently random: ``build_backbone(name)`` loads
pretrained weights (from ``weights=`` or the named default file, see
handvis.hub) and building without them needs an explicit ``pretrained=False``.

State-dict layouts match the published HVD full checkpoints: wilor
``backbone.<vit key>``, hamer ``vit.<key>``, resnet ``body.{0..7}.*``, cspnext
``stem.*`` / ``stageN.*``, torchvision ViT ``vit.*``.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F

from handvis.errors import CheckpointError, ShapeError
from handvis.models.vit import ViTConfig, ViT

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _check_crop(x: torch.Tensor, name: str, sizes: tuple[tuple[int, int], ...]) -> None:
    if x.ndim != 4 or x.shape[1] != 3 or tuple(x.shape[2:]) not in sizes:
        want = " or ".join(f"(B, 3, {h}, {w})" for h, w in sizes)
        raise ShapeError(f"backbone {name} needs {want}, got {tuple(x.shape)}")


# --------------------------------------------------------------------------- WiLoR and HaMeR

class _HandViT(nn.Module):
    """Common part: slice 256x256 -> 256x192 and run the ViT."""

    name = ""
    vit_attr = ""

    def __init__(self, vit: ViT):
        super().__init__()
        setattr(self, self.vit_attr, vit)
        self.feat_dim = vit.feat_dim

    @property
    def encoder(self) -> ViT:
        """The ViT itself (attribute ``backbone`` for WiLoR, ``vit`` for HaMeR)."""
        return self._modules[self.vit_attr]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, 256, 256) or (B, 3, 256, 192) -> (B, C, 16, 12)."""
        H, W = self.encoder.cfg.img_size
        _check_crop(x, self.name, ((H, H), (H, W)))
        if x.shape[-1] != W:
            cut = (x.shape[-1] - W) // 2
            x = x[..., cut:x.shape[-1] - cut]
        return self.encoder(x)


class WiLoRBackbone(_HandViT):
    """WiLoR's ViT-H (with MANO tokens); ``forward_mano`` gives its decoders too."""

    name = "wilor"
    vit_attr = "backbone"   # full HVD checkpoints: backbone.backbone.<vit key>

    def forward_mano(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        H, W = self.encoder.cfg.img_size
        _check_crop(x, self.name, ((H, H), (H, W)))
        if x.shape[-1] != W:
            x = x[..., (x.shape[-1] - W) // 2:(x.shape[-1] + W) // 2]
        return self.encoder.forward_mano(x)


class HaMeRBackbone(_HandViT):
    name = "hamer"
    vit_attr = "vit"        # full HVD checkpoints: backbone.vit.<vit key>


def build_wilor(*, pretrained: bool = True, weights: str | Path | None = None, mano_mean: str | Path | None = None,
                trust_checkpoint: bool = False, **vit_kwargs) -> WiLoRBackbone:
    bb = WiLoRBackbone(ViT(ViTConfig(mano_tokens=True, **vit_kwargs)))
    if pretrained:
        from handvis import hub, weights as W

        path = hub.resolve(weights or "wilor_final.ckpt")
        bb.load_report = W.load_wilor_vit(bb.encoder, path, mano_mean=mano_mean, trust_checkpoint=trust_checkpoint)
        bb.weights_ref = _weights_ref(path, weights or "wilor_final.ckpt")
    return bb


def build_hamer(*, pretrained: bool = True, weights: str | Path | None = None, trust_checkpoint: bool = False,
                **vit_kwargs) -> HaMeRBackbone:
    bb = HaMeRBackbone(ViT(ViTConfig(mano_tokens=False, **vit_kwargs)))
    if pretrained:
        from handvis import hub, weights as W

        path = hub.resolve(weights or "hamer.ckpt")
        bb.load_report = W.load_hamer_vit(bb.encoder, path, trust_checkpoint=trust_checkpoint)
        bb.weights_ref = _weights_ref(path, weights or "hamer.ckpt")
    return bb


def _weights_ref(path: Path, name: str | Path) -> dict:
    """Name + sha256 of the backbone weights (stored with heads trained on them)."""
    from handvis import hub

    side = path.with_name(path.name + ".sha256")
    digest = side.read_text().split()[0] if side.exists() and side.read_text().strip() else hub.sha256_file(path)
    return {"name": Path(str(name)).name, "sha256": digest}


# --------------------------------------------------------------------------- ResNet (plain torch, torchvision names)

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
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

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
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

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


class ResNetBackbone(nn.Module):
    """conv1 ... layer4 of a ResNet; (B,3,256,256) -> (B, 512 or 2048, 8, 8)."""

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
        if x.ndim != 4 or x.shape[1] != 3:
            raise ShapeError(f"backbone {self.name} needs (B, 3, H, W), got {tuple(x.shape)}")
        return self.body(x)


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
        from handvis import hub, weights as W

        path = hub.resolve(weights or f"{name}.pth")
        sd = W.read_checkpoint(path, trust_checkpoint=trust_checkpoint)
        sd = sd.get("state_dict", sd) if isinstance(sd, dict) else sd
        try:
            state = sd if any(k.startswith("body.") for k in sd) else torchvision_resnet_to_body(sd)
        except (KeyError, ValueError, AttributeError):
            raise CheckpointError(f"not torchvision ResNet weights; looks like {W.describe_state_dict(sd)}",
                                  path=path) from None
        W.load_strict(bb, state, path=path, what=f"the {name} backbone")
        bb.weights_ref = _weights_ref(path, weights or f"{name}.pth")
    return bb


# --------------------------------------------------------------------------- CSPNeXt (MMDet names)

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


class CSPNeXtBackbone(nn.Module):
    """MMDet's CSPNeXt (P5), last stage only: (B,3,256,256) -> (B, C, 8, 8)."""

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
        if x.ndim != 4 or x.shape[1] != 3:
            raise ShapeError(f"backbone {self.name} needs (B, 3, H, W), got {tuple(x.shape)}")
        x = self.stem(x)
        for i in range(1, 5):
            x = getattr(self, f"stage{i}")(x)
        return x


def build_cspnext(size: str, *, pretrained: bool = True, weights: str | Path | None = None,
                  trust_checkpoint: bool = False) -> CSPNeXtBackbone:
    bb = CSPNeXtBackbone(size)
    if pretrained:
        from handvis import hub, weights as W

        default = f"cspnext_{size}.pth"
        path = hub.resolve(weights or default)
        obj = W.read_checkpoint(path, trust_checkpoint=trust_checkpoint)
        sd = obj.get("state_dict", obj) if isinstance(obj, dict) else obj
        state = {k[len("backbone."):]: v for k, v in sd.items() if k.startswith("backbone.")} or dict(sd)
        # Older checkpoints lack num_batches_tracked; it does not change inference.
        for k, v in bb.state_dict().items():
            if k.endswith("num_batches_tracked"):
                state.setdefault(k, v)
        W.load_strict(bb, state, path=path, what=f"the {bb.name} backbone")
        bb.weights_ref = _weights_ref(path, weights or default)
    return bb


# --------------------------------------------------------------------------- torchvision ViT (optional)

_TV_VIT = {"vit_b_16": ("vit_b_16", 768, 14), "vit_b_32": ("vit_b_32", 768, 7), "vit_l_16": ("vit_l_16", 1024, 14),
           "vit_l_32": ("vit_l_32", 1024, 7), "vit_h_14": ("vit_h_14", 1280, 16)}


def _torchvision():
    try:
        return importlib.import_module("torchvision")
    except Exception as e:  # ImportError, or a build that does not match our torch
        raise ImportError(f"this backbone needs torchvision, which cannot be imported here ({e}); install a "
                          "torchvision build that matches your torch") from None


class TorchvisionViT(nn.Module):
    """A torchvision ViT as a feature map: resize to 224, drop the class token."""

    def __init__(self, name: str, pretrained: bool, weights: str | Path | None):
        super().__init__()
        tv = _torchvision()
        fn_name, self.feat_dim, self.grid = _TV_VIT[name]
        self.name = name
        tv_weights = None
        if pretrained and weights is None:
            enum = tv.models.get_model_weights(fn_name)
            tv_weights = enum.IMAGENET1K_SWAG_LINEAR_V1 if name == "vit_h_14" else enum.DEFAULT
        self.vit = getattr(tv.models, fn_name)(weights=tv_weights)
        if pretrained and weights is not None:
            from handvis import weights as W

            W.load_strict(self.vit, W.read_checkpoint(weights), path=weights, what=f"torchvision {name}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=(224, 224), mode="bilinear", align_corners=False)
        t = self.vit._process_input(x)
        t = torch.cat([self.vit.class_token.expand(t.shape[0], -1, -1), t], dim=1)
        t = self.vit.encoder(t)[:, 1:]
        return t.transpose(1, 2).reshape(t.shape[0], self.feat_dim, self.grid, self.grid)


# --------------------------------------------------------------------------- MediaPipe (lazy) and a test CNN

class MediaPipeHandWrapper(nn.Module):
    """ImageNet-normalised 256 crop -> [0,1] 224x224 -> MediaPipe hand model -> (B,1152,7,7)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model
        self.feat_dim = int(getattr(model, "feat_dim", 1152))
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def network_input(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised (B, 3, S, S) crop -> MediaPipe's (B, 3, 224, 224) RGB in [0, 1]."""
        x = (x * self.std.to(x.dtype) + self.mean.to(x.dtype)).clamp(0, 1)
        return F.interpolate(x, size=(224, 224), mode="bilinear", align_corners=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(self.network_input(x))

    def features_and_landmarks(self, x: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Normalised crops -> (features (B, 1152, 7, 7), MediaPipe's heads) from one network pass."""
        return self.model(self.network_input(x), return_landmarks=True)


def build_mediapipe_hand(*, pretrained: bool = True, weights: str | Path | None = None,
                         **_) -> MediaPipeHandWrapper:
    """MediaPipe's hand-landmark network; its weights ship with handvis (``weights`` = another assets folder)."""
    try:
        mod = importlib.import_module("handvis.models.mediapipe_hand")
    except ImportError as e:
        raise ImportError(f"the mediapipe_hand backbone is not available ({e})") from None
    if not pretrained:
        raise ValueError("mediapipe_hand is built from its shipped graph and weights; pretrained=False is not offered")
    return MediaPipeHandWrapper(mod.load_mediapipe_hand_backbone(assets=weights))


def _build_mediapipe_joints(**kwargs) -> nn.Module:
    from handvis.models.joint_tokens import build_mediapipe_joints

    return build_mediapipe_joints(**kwargs)


class TinyCNN(nn.Module):
    """A small random CNN for tests: (B,3,H,W) -> (B, C, H/32, W/32). Never a real model."""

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
        return self.body(x)


def build_tiny_cnn(*, pretrained: bool = False, feat_dim: int = 32, **_) -> TinyCNN:
    return TinyCNN(feat_dim)


# --------------------------------------------------------------------------- registry

@dataclass(frozen=True)
class BackboneSpec:
    builder: Callable[..., nn.Module]
    feat_dim: int | None           # None when it depends on kwargs
    default_weights: str | None    # hub name of the default weight file
    published_head: str | None = None   # hub name of the authors' head, if any
    bundled: bool = False          # weights ship inside handvis (no file to resolve)


BACKBONES: dict[str, BackboneSpec] = {
    "wilor": BackboneSpec(build_wilor, 1280, "wilor_final.ckpt", "best.pt"),
    "hamer": BackboneSpec(build_hamer, 1280, "hamer.ckpt", "best_hamer.pt"),
    **{n: BackboneSpec(lambda n=n, **kw: build_resnet(n, **kw), 512 if n in ("resnet18", "resnet34") else 2048,
                       f"{n}.pth") for n in _RESNET},
    **{f"cspnext_{s}": BackboneSpec(lambda s=s, **kw: build_cspnext(s, **kw), int(1024 * w), f"cspnext_{s}.pth")
       for s, (_, w) in _CSPNEXT_SIZE.items()},
    **{n: BackboneSpec(lambda n=n, pretrained=True, weights=None, **kw: TorchvisionViT(n, pretrained, weights),
                       d, None) for n, (_, d, _) in _TV_VIT.items()},
    "mediapipe_hand": BackboneSpec(build_mediapipe_hand, 1152, None, bundled=True),
    # per-joint tokens (B, C, 21, 1); C is 378, or 34 with local=False
    "mediapipe_joints": BackboneSpec(_build_mediapipe_joints, None, None, bundled=True),
    "tiny_cnn": BackboneSpec(build_tiny_cnn, None, None),
}
ALIASES = {"cspnext": "cspnext_m", "vit_b": "vit_b_16", "vit_l": "vit_l_16", "vit_h": "vit_h_14"}


def canonical_name(name: str) -> str:
    name = ALIASES.get(name, name)
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; choose one of {', '.join(sorted(BACKBONES))}")
    return name


def build_backbone(name: str, *, pretrained: bool = True, weights: str | Path | None = None,
                   **kwargs) -> nn.Module:
    """Build a backbone by registry name.

    ``pretrained=True`` (default) loads ``weights`` (a path or hub name) or the
    backbone's default file; ``pretrained=False`` gives random weights and must
    be asked for explicitly. Extra ``kwargs`` go to the builder (e.g. the ViT's
    ``depth``, ``embed_dim``, ``num_heads`` for tiny test models).
    """
    spec = BACKBONES[canonical_name(name)]
    if weights is not None:
        kwargs["weights"] = weights
    return spec.builder(pretrained=pretrained, **kwargs)
