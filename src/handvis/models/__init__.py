"""Network components: backbones, heads and the visibility network.

Names are imported lazily so that ``handvis.models.config`` (used by handvis.training.config) needs no torch.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "BACKBONES": "handvis.models.backbones", "build_backbone": "handvis.models.backbones",
    "HEADS": "handvis.models.heads", "GAU": "handvis.models.heads", "KimHead": "handvis.models.heads",
    "NoGAUHead": "handvis.models.heads", "VisibilityHead": "handvis.models.heads", "build_head": "handvis.models.heads",
    "ModelConfig": "handvis.models.config", "VisibilityNet": "handvis.models.net", "build_model": "handvis.models.net",
    "load_model": "handvis.models.net", "ViT": "handvis.models.vit", "ViTConfig": "handvis.models.vit",
    "hamer_vit": "handvis.models.vit", "wilor_vit": "handvis.models.vit",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'handvis.models' has no attribute {name!r}")


def __dir__():
    return __all__
