"""WiLoR's and HaMeR's ViT-H backbones, their published files, and their checkpoint key filters.

Both ViTs take the centre 256x192 of the 256x256 crop (columns 32:-32), as the
published code does, and give (B, 1280, 16, 12).

Published layouts read here:

* WiLoR ``wilor_final.ckpt``: Lightning, ``state_dict`` with ``backbone.*``
  (the ViT, maybe with its ``init_*`` buffers) next to ``refine_net.*``,
  ``mano.*`` and others that we ignore (and report as ignored).
* HaMeR ``hamer.ckpt``: Lightning, ``state_dict``; the 389 ``backbone.*``
  tensors are the ViT.
* Full HVD checkpoints (``best.pt`` layout, see handvis.io.weights): the net's
  state dict holds ``backbone.backbone.<vit key>`` (WiLoR) or
  ``backbone.vit.<vit key>`` (HaMeR); the attribute names below give that layout.
"""
from __future__ import annotations

import logging
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
import torch.nn as nn

from handvis.io import weight_cache as cache
from handvis.io import weights as W
from handvis.io.weight_cache import HubFile, Source
from handvis.errors import CheckpointError
from handvis.models.backbones.registry import Backbone, check_crop, register_backbone, weights_ref
from handvis.models.vit import ViT, ViTConfig

log = logging.getLogger("handvis.io.weights")

_HVD = "ryhara/hand-visibility-detector"
_WM = "warmshao/WiLoR-mini"
_WL_SPACE = "rolpotamias/WiLoR"

BEST_PT = HubFile("best.pt", (Source(_HVD, "best.pt"),),
                  what="Hand Visibility Detector head for the WiLoR backbone", licence="non-commercial (HVD)")
BEST_HAMER_PT = HubFile("best_hamer.pt", (Source(_HVD, "best_hamer.pt"),),
                        what="Hand Visibility Detector head for the HaMeR backbone", licence="non-commercial (HVD)")
WILOR_CKPT = HubFile("wilor_final.ckpt", (Source(_WM, "pretrained_models/wilor_final.ckpt"),
                                          Source(_WL_SPACE, "pretrained_models/wilor_final.ckpt", "space")),
                     what="WiLoR checkpoint (ViT-H backbone + refinement)", licence="CC-BY-NC-ND 4.0")
MANO_MEAN = HubFile("mano_mean_params.npz", (Source(_WM, "pretrained_models/mano_mean_params.npz"),),
                    what="MANO mean pose/shape/camera (WiLoR's init_* tokens)", licence="see WiLoR")
HAMER_CKPT = HubFile("hamer.ckpt", (Source("geopavlakos/HaMeR", "_DATA/hamer_ckpts/checkpoints/hamer.ckpt",
                                           "space"),),
                     what="HaMeR checkpoint (ViT-H backbone + MANO head), about 2.5 GB", licence="see HaMeR")
# WiLoR's hand detector lives in the same repositories; it is not a backbone file (handvis.models.hub lists it).
DETECTOR_PT = HubFile("detector.pt", (Source(_WM, "pretrained_models/detector.pt"),
                                      Source(_WL_SPACE, "pretrained_models/detector.pt", "space")),
                      what="WiLoR hand detector (Ultralytics YOLO)", licence="CC-BY-NC-ND 4.0")


class _HandViT(Backbone):
    """Common part: normalise, slice 256x256 -> 256x192 and run the ViT."""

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

    def vit_input(self, x: torch.Tensor) -> torch.Tensor:
        """Crops (B, 3, H, H) or (B, 3, H, W) in 0..255 -> the normalised centre (B, 3, H, W) of the ViT."""
        H, W = self.encoder.cfg.img_size
        check_crop(x, self.name, ((H, H), (H, W)))
        if x.shape[-1] != W:
            cut = (x.shape[-1] - W) // 2
            x = x[..., cut:x.shape[-1] - cut]
        return self.normalise(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, 256, 256) or (B, 3, 256, 192) crops in 0..255 -> (B, C, 16, 12)."""
        return self.encoder(self.vit_input(x))


class WiLoRBackbone(_HandViT):
    """WiLoR's ViT-H (with MANO tokens); ``forward_mano`` gives its decoders too."""

    name = "wilor"
    vit_attr = "backbone"   # full HVD checkpoints: backbone.backbone.<vit key>

    def forward_mano(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.encoder.forward_mano(self.vit_input(x))


class HaMeRBackbone(_HandViT):
    name = "hamer"
    vit_attr = "vit"        # full HVD checkpoints: backbone.vit.<vit key>


@register_backbone("wilor", feat_dim=1280, weights=WILOR_CKPT, head=BEST_PT, extra_files=(MANO_MEAN,),
                   note="WiLoR ViT-H (the published Hand Visibility Detector backbone)")
def build_wilor(*, pretrained: bool = True, weights: str | Path | None = None, mano_mean: str | Path | None = None,
                trust_checkpoint: bool = False, **vit_kwargs) -> WiLoRBackbone:
    bb = WiLoRBackbone(ViT(ViTConfig(mano_tokens=True, **vit_kwargs)))
    if pretrained:
        path = cache.resolve(weights or WILOR_CKPT.name)
        bb.load_report = load_wilor_vit(bb.encoder, path, mano_mean=mano_mean, trust_checkpoint=trust_checkpoint)
        bb.weights_ref = weights_ref(path, weights or WILOR_CKPT.name)
    return bb


@register_backbone("hamer", feat_dim=1280, weights=HAMER_CKPT, head=BEST_HAMER_PT,
                   note="HaMeR ViT-H")
def build_hamer(*, pretrained: bool = True, weights: str | Path | None = None, trust_checkpoint: bool = False,
                **vit_kwargs) -> HaMeRBackbone:
    bb = HaMeRBackbone(ViT(ViTConfig(mano_tokens=False, **vit_kwargs)))
    if pretrained:
        path = cache.resolve(weights or HAMER_CKPT.name)
        bb.load_report = load_hamer_vit(bb.encoder, path, trust_checkpoint=trust_checkpoint)
        bb.weights_ref = weights_ref(path, weights or HAMER_CKPT.name)
    return bb


# --------------------------------------------------------------------------- checkpoint key filters

@dataclass
class LoadReport:
    """What a loader took from a file, and what it left out on purpose."""

    path: str
    loaded: int
    ignored: dict[str, int] = field(default_factory=dict)   # top-level prefix -> key count
    notes: list[str] = field(default_factory=list)


def _lightning_state(obj: Any, path: Path) -> W.StateDict:
    if isinstance(obj, Mapping) and "state_dict" in obj:
        return W.as_state_dict(obj["state_dict"], path, "state_dict")
    if isinstance(obj, Mapping) and "model" in obj and "config" in obj:
        raise CheckpointError("this is a Hand Visibility Detector checkpoint (best.pt layout), not a "
                              "backbone checkpoint; pass it as head=", path=path)
    return W.as_state_dict(obj, path)


def mano_mean_params(path: str | Path) -> dict[str, torch.Tensor]:
    """``init_hand_pose (1,96)``, ``init_betas (1,10)``, ``init_cam (1,3)`` from mano_mean_params.npz."""
    path = Path(path)
    try:
        with np.load(path) as z:
            raw = {k: np.asarray(z[k], dtype=np.float32) for k in ("pose", "shape", "cam")}
    except KeyError as e:
        raise CheckpointError(f"missing array {e} (needs pose, shape, cam)", path=path) from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise CheckpointError(f"cannot read the npz ({e})", path=path) from None
    out = {"init_hand_pose": raw["pose"], "init_betas": raw["shape"], "init_cam": raw["cam"]}
    return {k: torch.from_numpy(v.reshape(1, -1).copy()) for k, v in out.items()}


def load_wilor_vit(vit: nn.Module, path: str | Path, *, mano_mean: str | Path | None = None,
                   trust_checkpoint: bool = False, assign: bool = False) -> LoadReport:
    """Load WiLoR's ``backbone.*`` weights (and init_* buffers) into ``vit``.

    The ``init_*`` buffers come from the checkpoint or, when absent, from
    ``mano_mean`` (default: the ``mano_mean_params.npz`` weight name).
    """
    path = Path(path)
    sd = _lightning_state(W.read_checkpoint(path, trust_checkpoint=trust_checkpoint), path)
    if "pose_emb.weight" in sd:  # already a bare ViT state dict
        state, ignored = dict(sd), {}
    else:
        state, ignored = W.split_prefix(sd, "backbone.")
    if not state:
        raise CheckpointError(f"no 'backbone.' weights; the file looks like {W.describe_state_dict(sd)}", path=path)
    if "pose_emb.weight" not in state:
        raise CheckpointError(f"not WiLoR weights (no pose_emb / MANO tokens); the file looks like "
                              f"{W.describe_state_dict(sd)}", path=path)
    notes = []
    init_keys = ("init_hand_pose", "init_betas", "init_cam")
    if not all(k in state for k in init_keys):
        npz = cache.resolve(mano_mean if mano_mean is not None else MANO_MEAN.name)
        for k, v in mano_mean_params(npz).items():
            state.setdefault(k, v)
        notes.append(f"init_* buffers from {npz}")
    W.load_strict(vit, state, path=path, what="the WiLoR ViT", assign=assign)
    report = LoadReport(str(path), len(state), ignored, notes)
    if ignored:
        log.info("%s: ignored %s", path, ", ".join(f"{k}.* ({n})" for k, n in sorted(ignored.items())))
    return report


def load_hamer_vit(vit: nn.Module, path: str | Path, *, trust_checkpoint: bool = False,
                   assign: bool = False) -> LoadReport:
    """Load HaMeR's 389 ``backbone.*`` tensors into the plain ViT ``vit``."""
    path = Path(path)
    sd = _lightning_state(W.read_checkpoint(path, trust_checkpoint=trust_checkpoint), path)
    if "blocks.0.attn.qkv.weight" in sd:
        state, ignored = dict(sd), {}
    else:
        state, ignored = W.split_prefix(sd, "backbone.")
    if "pose_emb.weight" in state:
        raise CheckpointError("these are WiLoR weights (the ViT has MANO tokens), not HaMeR's; "
                              "use the backbone 'wilor' for them", path=path)
    if not state:
        raise CheckpointError(f"no 'backbone.' weights; the file looks like {W.describe_state_dict(sd)}", path=path)
    W.load_strict(vit, state, path=path, what="the HaMeR ViT", assign=assign)
    return LoadReport(str(path), len(state), ignored)
