"""The backbone registry: one :class:`BackboneSpec` per backbone holds every fact about it.

A family module (``hand_vit.py``, ``resnet.py``, ...) declares its specs next to its
builder with ``@register_backbone(...)``. Everything else is derived from the specs:
the hub's list of weight files (``handvis.models.hub``), the ``handvis download`` bundles,
the feature widths in error messages, and each backbone's input normalisation.

Input contract of every backbone: crops (B, 3, H, W) as uint8 or float in 0..255
(RGB, the 256x256 crops of ``handvis.crop``); the backbone applies its own
mean/std (:meth:`Backbone.normalise`) and returns a feature map (B, C, h, w) with
``C = feat_dim``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
import torch.nn as nn

from handvis.io import weight_cache as cache
from handvis.io import weights as W
from handvis.io.weight_cache import HubFile
from handvis.errors import ShapeError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# MediaPipe's TFLite metadata: input = pixel / 255, no mean/std step.
UNIT_MEAN = (0.0, 0.0, 0.0)
UNIT_STD = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class BackboneSpec:
    """Every fact of one backbone, in one place."""

    name: str
    builder: Callable[..., nn.Module]
    feat_dim: int | None                    # C of the feature map; None when it depends on kwargs
    mean: tuple[float, float, float] = IMAGENET_MEAN   # applied to pixel / 255 (RGB)
    std: tuple[float, float, float] = IMAGENET_STD
    weights: HubFile | None = None          # the default weight file (source, sha256, licence)
    head: HubFile | None = None             # the authors' published head, if any
    extra_files: tuple[HubFile, ...] = ()   # other files the default weights need
    bundled: bool = False                   # weights ship inside handvis (no file to resolve)
    licence: str = ""                       # of bundled weights (files carry their own)
    aliases: tuple[str, ...] = ()
    note: str = ""                          # one line for listings

    @property
    def default_weights(self) -> str | None:
        """Hub name of the default weight file."""
        return self.weights.name if self.weights else None

    @property
    def published_head(self) -> str | None:
        """Hub name of the published head."""
        return self.head.name if self.head else None

    @property
    def files(self) -> tuple[HubFile, ...]:
        """Every published file this backbone knows about."""
        return tuple(f for f in (self.head, self.weights, *self.extra_files) if f is not None)

    @property
    def download_bundle(self) -> list[str]:
        """Names ``handvis download <backbone>`` fetches: the head, the weights and what they need."""
        return [f.name for f in self.files]


BACKBONES: dict[str, BackboneSpec] = {}
ALIASES: dict[str, str] = {}


def register_backbone(name: str, *, feat_dim: int | None, **facts) -> Callable:
    """Decorator: register ``builder(*, pretrained, weights, **kwargs)`` under ``name`` with its facts.

    ``facts`` are the other :class:`BackboneSpec` fields. The spec's files become
    known to the weight cache by name. A family of sizes registers each size on
    ``functools.partial(builder, size)``.
    """

    def wrap(builder: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
        if name in BACKBONES:
            raise ValueError(f"backbone {name!r} registered twice")
        spec = BackboneSpec(name, builder, feat_dim, **facts)
        for f in spec.files:
            cache.register_file(f)
        BACKBONES[name] = spec
        for alias in spec.aliases:
            ALIASES[alias] = name
        return builder

    return wrap


def canonical_name(name: str) -> str:
    """The registered name for ``name`` or one of its aliases; ValueError naming the choices otherwise."""
    name = ALIASES.get(name, name)
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; choose one of {', '.join(sorted(BACKBONES))}")
    return name


def backbone_names(*, with_aliases: bool = False) -> list[str]:
    """Registered names, sorted (for CLI choices and listings)."""
    return sorted(BACKBONES) + (sorted(ALIASES) if with_aliases else [])


def published_models() -> list[str]:
    """Backbones with a published head: ``load_model(name)`` works for these."""
    return sorted(n for n, s in BACKBONES.items() if s.head is not None)


def backbones_with_width(c: int) -> str:
    """Registered backbones whose features have C=c channels, e.g. ``'wilor/hamer/cspnext_x/vit_h_14'``."""
    names = [n for n, s in BACKBONES.items() if s.feat_dim == c]
    return "/".join(names) if names else "unknown"


def build_backbone(name: str, *, pretrained: bool = True, weights: str | Path | None = None,
                   **kwargs) -> nn.Module:
    """Build a backbone by registry name.

    ``pretrained=True`` (default) loads ``weights`` (a path or hub name) or the
    backbone's default file; ``pretrained=False`` gives random weights and must
    be asked for explicitly. Extra ``kwargs`` go to the builder (e.g. the ViT's
    ``depth``, ``embed_dim``, ``num_heads`` for tiny test models). The module
    gets the spec's mean/std for :meth:`Backbone.normalise`.
    """
    spec = BACKBONES[canonical_name(name)]
    if weights is not None:
        kwargs["weights"] = weights
    bb = spec.builder(pretrained=pretrained, **kwargs)
    if isinstance(bb, Backbone):
        bb.set_normalisation(spec.mean, spec.std)
    return bb


# --------------------------------------------------------------------------- what every backbone shares

class Backbone(nn.Module):
    """Base of every backbone: owns its input normalisation.

    ``normalise(crops)``: (B, 3, H, W) uint8 or float in 0..255 -> float32
    ``(pixel / 255 - mean) / std``, computed in float32 in that order (the published
    preprocessing, bit for bit), then cast to the backbone's parameter dtype.
    """

    feat_dim: int = 0

    def __init__(self, mean=IMAGENET_MEAN, std=IMAGENET_STD):
        super().__init__()
        self.set_normalisation(mean, std)

    def set_normalisation(self, mean, std) -> None:
        # Plain floats, not buffers: net.to_dtype(bfloat16) must not round them (0.485 -> 0.484375).
        self.pixel_mean = tuple(float(v) for v in mean)
        self.pixel_std = tuple(float(v) for v in std)

    @property
    def param_dtype(self) -> torch.dtype:
        p = next(self.parameters(), None)
        return p.dtype if p is not None else torch.float32

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        """Crops (B, 3, H, W) in 0..255 -> normalised (B, 3, H, W) in the parameters' dtype."""
        check_crop(x, type(self).__name__)
        mean = torch.tensor(self.pixel_mean, dtype=torch.float32, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(self.pixel_std, dtype=torch.float32, device=x.device).view(1, 3, 1, 1)
        x = (x.to(torch.float32) / 255.0 - mean) / std
        return x.to(self.param_dtype)


def check_crop(x: torch.Tensor, name: str, sizes: tuple[tuple[int, int], ...] | None = None) -> None:
    """ShapeError unless ``x`` is (B, 3, H, W) (with (H, W) in ``sizes`` when given)."""
    if x.ndim != 4 or x.shape[1] != 3 or (sizes is not None and tuple(x.shape[2:]) not in sizes):
        want = " or ".join(f"(B, 3, {h}, {w})" for h, w in sizes) if sizes else "(B, 3, H, W)"
        raise ShapeError(f"backbone {name} needs crops {want}, got {tuple(x.shape)}")


def load_weight_file(bb: nn.Module, weights: str | Path | None, default: str, *, trust_checkpoint: bool,
                     to_state: Callable[[dict, Path], dict]) -> None:
    """Load ``weights`` (path or hub name; else ``default``) into ``bb`` strictly, recording its name + sha256.

    ``to_state(state_dict, path)`` is the family's checkpoint key filter (file keys -> ours);
    a Lightning-style ``{"state_dict": ...}`` wrapper is taken off first.
    """
    path = cache.resolve(weights or default)
    obj = W.read_checkpoint(path, trust_checkpoint=trust_checkpoint)
    sd = obj.get("state_dict", obj) if isinstance(obj, dict) else obj
    W.load_strict(bb, to_state(sd, path), path=path, what=f"the {getattr(bb, 'name', default)} backbone")
    bb.weights_ref = weights_ref(path, weights or default)


def weights_ref(path: Path, name: str | Path) -> dict:
    """Name + sha256 of the backbone weights (stored with heads trained on them)."""
    return {"name": Path(str(name)).name, "sha256": cache.file_sha256(path)}
