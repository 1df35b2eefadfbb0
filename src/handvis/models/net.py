"""VisibilityNet: a frozen backbone, feature dropout, and a visibility head.

``forward(x (B,3,256,256) normalised crop) -> logits (B,21)``; sigmoid gives
the probability that each joint is visible. ``load_model`` builds one from the
published checkpoints, from our own folders, or from the shipped ``synth``
model; ``build_model`` builds one from a :class:`ModelConfig`.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from handvis.errors import CheckpointError, ConfigError
from handvis.models.backbones import BACKBONES, build_backbone, canonical_name
from handvis.models.heads import HEADS, build_head

log = logging.getLogger("handvis.models")

_ASSETS = Path(__file__).resolve().parent.parent / "assets"
# Models that ship inside the package. "lite" is the default: per-joint tokens from MediaPipe's
# landmark network (local features + self-occlusion geometry); "synth" is the first embedded
# model (a GAU head on MediaPipe's pooled 7x7 map), kept for comparison and old scripts.
SHIPPED = {"lite": _ASSETS / "lite", "synth": _ASSETS / "synth"}
DEFAULT_MODEL = "lite"


@dataclass
class ModelConfig:
    """Everything needed to rebuild the network (weights come separately)."""

    backbone: str
    head: str = "gau"            # "gau" (published), "no_gau", "kim"
    hidden_dim: int = 256
    dropout: float = 0.1         # Dropout2d on the feature map, training only
    presence: bool = False       # second output: is the joint inside the image?
    freeze_backbone: bool = True
    backbone_kwargs: dict = field(default_factory=dict)

    def __post_init__(self):
        try:
            self.backbone = canonical_name(self.backbone)
        except ValueError as e:
            raise ConfigError(str(e), field="backbone") from None
        if self.head not in HEADS:
            raise ConfigError(f"unknown head {self.head!r}; choose one of {sorted(HEADS)}", field="head")
        if not 0.0 <= float(self.dropout) < 1.0:
            raise ConfigError(f"dropout must be in [0, 1), got {self.dropout}", field="dropout")

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown model config keys {sorted(unknown)}", field="model")
        return cls(**d)


class VisibilityNet(nn.Module):
    def __init__(self, backbone: nn.Module, head: nn.Module, config: ModelConfig):
        super().__init__()
        self.config = config
        self.backbone = backbone
        self.head = head
        self.dropout = nn.Dropout2d(config.dropout) if config.dropout > 0 else nn.Identity()
        self.feat_dim = int(backbone.feat_dim)
        # Name + sha256 of the backbone weights, recorded when they were loaded from a file.
        self.backbone_weights: dict | None = getattr(backbone, "weights_ref", None)
        self.provenance: dict = {}
        if config.freeze_backbone:
            for p in self.backbone.parameters():
                p.requires_grad_(False)
            self.backbone.eval()

    # ---- mode, device, dtype

    def train(self, mode: bool = True) -> "VisibilityNet":
        """Frozen backbones stay in eval() (no drop-path, no BN updates)."""
        super().train(mode)
        if self.config.freeze_backbone:
            self.backbone.eval()
        return self

    @property
    def device(self) -> torch.device:
        return next(self.head.parameters()).device

    @property
    def backbone_dtype(self) -> torch.dtype:
        p = next(self.backbone.parameters(), None)
        return p.dtype if p is not None else torch.float32

    def to_dtype(self, dtype: torch.dtype | None) -> "VisibilityNet":
        """Cast the backbone (the expensive part) to ``dtype``; the head stays float32."""
        if dtype is not None:
            self.backbone.to(dtype=dtype)
        return self

    # ---- forward paths

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(B,3,256,256) crop -> backbone feature map (B, C, h, w) (no_grad when frozen)."""
        x = x.to(device=self.device, dtype=self.backbone_dtype)
        if self.config.freeze_backbone:
            with torch.no_grad():
                return self.backbone(x)
        return self.backbone(x)

    def head_outputs(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Feature map (B,C,h,w) -> {"visible": (B,21)[, "presence": (B,21)]}; dropout in train mode."""
        if feat.ndim != 4 or feat.shape[1] != self.feat_dim:
            from handvis.errors import ShapeError

            raise ShapeError(f"the head needs features (B, {self.feat_dim}, h, w), got {tuple(feat.shape)}")
        feat = feat.to(dtype=next(self.head.parameters()).dtype)
        return self.head.forward_outputs(self.dropout(feat))

    def head_logits(self, feat: torch.Tensor) -> torch.Tensor:
        """Feature map -> visibility logits (B, 21); for training on cached features."""
        return self.head_outputs(feat)["visible"]

    def forward_outputs(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """A crop batch (B,3,256,256) or a feature map (B,C,h,w) -> dict of logits."""
        is_feat = x.ndim == 4 and x.shape[1] == self.feat_dim and x.shape[1] != 3
        return self.head_outputs(x if is_feat else self.features(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B,3,256,256) ImageNet-normalised RGB crop -> logits (B,21)."""
        return self.head_outputs(self.features(x))["visible"]

    @torch.no_grad()
    def predict_proba(self, x: torch.Tensor) -> torch.Tensor:
        """Probabilities (B, 21) that each joint is visible (float32)."""
        return torch.sigmoid(self.forward(x).float())

    @torch.no_grad()
    def predict(self, image_rgb: np.ndarray, boxes, is_right, *, batch_size: int = 32) -> np.ndarray:
        """Visibility (N, 21) in [0,1] for N hand boxes (xyxy) in an RGB uint8 image (H, W, 3)."""
        from handvis import crop

        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        sides = np.broadcast_to(np.asarray(is_right, dtype=bool), (len(boxes),))
        if len(boxes) == 0:
            return np.zeros((0, 21), dtype=np.float32)
        was_training = self.training
        self.eval()
        try:
            out = []
            for i in range(0, len(boxes), max(int(batch_size), 1)):
                crops = crop.crop_hands(image_rgb, boxes[i:i + batch_size], sides[i:i + batch_size])
                if isinstance(crops, tuple):  # (crops, windows)
                    crops = crops[0]
                out.append(self.predict_proba(crop.to_tensor(crops)).cpu().numpy())
        finally:
            self.train(was_training)
        return np.concatenate(out).astype(np.float32)

    def save_pretrained(self, folder: str | Path, *, include_backbone: bool = False,
                        provenance: dict | None = None) -> Path:
        from handvis.weights import save_pretrained

        return save_pretrained(self, folder, include_backbone=include_backbone, provenance=provenance)


# --------------------------------------------------------------------------- building

def build_model(config: ModelConfig | dict, *, pretrained: bool = True, backbone_weights: str | Path | None = None,
                trust_checkpoint: bool = False) -> VisibilityNet:
    """A VisibilityNet with a freshly initialised head.

    The backbone gets its pretrained weights (``backbone_weights`` or its
    default file) unless ``pretrained=False`` is given explicitly.
    """
    if isinstance(config, dict):
        config = ModelConfig.from_dict(config)
    kwargs: dict[str, Any] = dict(config.backbone_kwargs)
    if trust_checkpoint:
        kwargs["trust_checkpoint"] = True
    bb = build_backbone(config.backbone, pretrained=pretrained, weights=backbone_weights, **kwargs)
    head = build_head(config.head, in_channels=bb.feat_dim, hidden_dim=config.hidden_dim, presence=config.presence)
    return VisibilityNet(bb, head, config)


def _finish(net: VisibilityNet, device, dtype) -> VisibilityNet:
    net.to(device)
    net.to_dtype(dtype)
    return net.eval()


def load_model(name_or_path: str | Path = DEFAULT_MODEL, *, head: str | Path | None = None, backbone: str | Path | None = None,
               device: str | torch.device = "cpu", dtype: torch.dtype | None = None,
               trust_checkpoint: bool = False, backbone_kwargs: dict | None = None,
               mano_mean: str | Path | None = None) -> VisibilityNet:
    """Load a ready-to-use VisibilityNet (eval mode).

    ``name_or_path`` is one of

    * a backbone name with a published head: ``load_model("wilor")`` =
      ``load_model("wilor", head="best.pt", backbone="wilor_final.ckpt")``;
      ``load_model("hamer")`` uses best_hamer.pt and hamer.ckpt;
    * a published head file (``best.pt`` layout): the backbone is read from
      its config (its weights from ``backbone=`` or the default file, unless
      the checkpoint is a full one);
    * a folder in our format (``model.safetensors`` + ``config.json``), or
      one of the models shipped with handvis: ``"lite"`` (the default, used when no
      name is given) and ``"synth"`` (the first embedded model).

    ``backbone`` is a path or hub name of the backbone weights; ``head`` a
    path or hub name of a head checkpoint (best.pt layout or our folder).
    ``backbone_kwargs`` sets the encoder's size (tiny test models).
    ``dtype`` casts the backbone (e.g. torch.bfloat16); the head stays float32.
    """
    from handvis import hub
    from handvis import weights as W

    name = str(name_or_path)
    if name in SHIPPED or W.is_pretrained_folder(name):
        # A complete model already has its head: a head= that would be ignored is an error, not a no-op.
        if head is not None:
            raise ConfigError(f"'{name}' is a complete model with its own head; head={str(head)!r} cannot be "
                              "applied to it (pass the head file as the model instead)", field="head")
    if name in SHIPPED:
        folder = SHIPPED[name]
        if not W.is_pretrained_folder(folder):
            raise CheckpointError(f"the shipped model '{name}' is missing from this installation", path=folder)
        return _finish(_from_folder(folder, backbone, trust_checkpoint, backbone_kwargs, mano_mean), device, dtype)
    if W.is_pretrained_folder(name):
        return _finish(_from_folder(Path(name), backbone, trust_checkpoint, backbone_kwargs, mano_mean), device, dtype)
    for given in (name, head):
        if given is not None and Path(given).is_dir():
            _not_a_model_folder(Path(given))

    try:
        bb_name = canonical_name(name)
    except ValueError:
        bb_name = None
    if bb_name is None:
        head, bb_name = name, None
    else:
        spec = BACKBONES[bb_name]
        if head is None:
            if spec.published_head is None:
                raise CheckpointError(f"no published head exists for backbone '{bb_name}'; pass head=<file>")
            head = spec.published_head
    if head is not None and W.is_pretrained_folder(head):
        net = _from_folder(Path(head), backbone, trust_checkpoint, backbone_kwargs, mano_mean)
        if bb_name is not None and net.config.backbone != bb_name:
            raise CheckpointError(f"this head was trained on backbone '{net.config.backbone}', not '{bb_name}'",
                                  path=head)
        return _finish(net, device, dtype)
    head_path = hub.resolve(head)
    ck = W.read_hvd_checkpoint(head_path, trust_checkpoint=trust_checkpoint)
    try:
        ck_bb = canonical_name(ck.backbone)
    except ValueError as e:
        raise CheckpointError(str(e), path=head_path, field="config.model.backbone") from None
    if bb_name is not None and ck_bb != bb_name:
        raise CheckpointError(f"this head was trained on backbone '{ck.backbone}' (config.model.backbone), "
                              f"not '{bb_name}'", path=head_path, field="config.model.backbone")
    config = ModelConfig(backbone=ck_bb, head="gau", hidden_dim=ck.hidden_dim,
                         dropout=float((ck.config.get("model") or {}).get("dropout", 0.1) or 0.0),
                         backbone_kwargs=dict(backbone_kwargs or {}))
    full = not ck.head_only
    extra = {"mano_mean": mano_mean} if (config.backbone == "wilor" and not full) else {}
    if full:
        net = build_model(config, pretrained=False)
        _load_head(net, ck.head_state, head_path)
        W.load_strict(net.backbone, ck.backbone_state, path=head_path, what=f"the {config.backbone} backbone")
        net.backbone_weights = {"name": head_path.name, "sha256": None, "embedded": True}
    else:
        if extra:
            config.backbone_kwargs = {**config.backbone_kwargs, **extra}
        net = build_model(config, pretrained=True, backbone_weights=backbone, trust_checkpoint=trust_checkpoint)
        config.backbone_kwargs = dict(backbone_kwargs or {})
        _load_head(net, ck.head_state, head_path)
    net.provenance = {"source": str(head_path), "format": "hvd", "head_only": ck.head_only}
    return _finish(net, device, dtype)


def _load_head(net: VisibilityNet, state: dict, path: Path) -> None:
    from handvis import weights as W

    w = state.get("conv_in.weight", state.get("fc1.weight"))
    if isinstance(w, torch.Tensor) and w.ndim >= 2 and w.shape[1] != net.feat_dim:
        raise CheckpointError(f"the head expects C={w.shape[1]} features but backbone '{net.config.backbone}' "
                              f"gives C={net.feat_dim}; the file looks like {W.describe_state_dict(state)}",
                              path=path)
    W.load_strict(net.head, state, path=path, what=f"the '{net.config.head}' head (C={net.feat_dim})")


def _not_a_model_folder(folder: Path) -> None:
    """CheckpointError for a folder that is not a model folder, saying what it lacks (or is instead)."""
    from handvis import weights as W

    if (folder / "best" / W.CONFIG_FILE).is_file():
        raise CheckpointError(f"a training run folder, not a model folder: use {folder / 'best'} "
                              f"(or {folder / 'last'})", path=folder)
    has = "has model.safetensors but " if (folder / W.WEIGHTS_FILE).is_file() else ""
    raise CheckpointError(f"not a model folder: it {has}has no {W.CONFIG_FILE} (a handvis model folder holds "
                          f"{W.WEIGHTS_FILE} and {W.CONFIG_FILE}, as written by save_pretrained)", path=folder)


def _from_folder(folder: Path, backbone: str | Path | None, trust_checkpoint: bool,
                 backbone_kwargs: dict | None, mano_mean) -> VisibilityNet:
    from handvis import weights as W

    config, state = W.read_pretrained(folder)
    try:
        mcfg = ModelConfig.from_dict(dict(W.check_model_config(config["model"], folder / W.CONFIG_FILE)))
    except (ConfigError, TypeError, ValueError) as e:
        raise CheckpointError(f"bad model config ({e})", path=folder / W.CONFIG_FILE, field="model") from None
    if backbone_kwargs:
        mcfg.backbone_kwargs = {**mcfg.backbone_kwargs, **backbone_kwargs}
    head_state = {k[5:]: v for k, v in state.items() if k.startswith("head.")}
    bb_state = {k[9:]: v for k, v in state.items() if k.startswith("backbone.")}
    other = [k for k in state if not k.startswith(("head.", "backbone."))]
    if other:
        raise CheckpointError(f"unexpected keys: {other[:5]}", path=folder / W.WEIGHTS_FILE)
    if bb_state:
        if backbone is not None:
            raise ConfigError(f"{folder} stores its own backbone weights; backbone={str(backbone)!r} cannot be "
                              "applied to it", field="backbone")
        try:
            net = build_model(mcfg, pretrained=False)
        except (TypeError, ValueError) as e:  # e.g. backbone_kwargs of the wrong type in a hand-edited config
            raise CheckpointError(f"cannot build the model config.json describes ({type(e).__name__}: {e})",
                                  path=folder / W.CONFIG_FILE, field="model") from None
        W.load_strict(net.backbone, bb_state, path=folder / W.WEIGHTS_FILE, what=f"the {mcfg.backbone} backbone")
        net.backbone_weights = None
    else:
        ref = config.get("backbone_weights") or {}
        weights = backbone if backbone is not None else ref.get("name")
        spec = BACKBONES[mcfg.backbone]
        if weights is None and spec.default_weights is None and not spec.bundled:
            raise CheckpointError(f"the folder stores no backbone and '{mcfg.backbone}' has no default weights; "
                                  "pass backbone=<file>", path=folder)
        if mcfg.backbone == "wilor" and mano_mean is not None:
            mcfg.backbone_kwargs = {**mcfg.backbone_kwargs, "mano_mean": mano_mean}
        net = build_model(mcfg, pretrained=True, backbone_weights=weights, trust_checkpoint=trust_checkpoint)
        mcfg.backbone_kwargs.pop("mano_mean", None)
        want, got = ref.get("sha256"), (net.backbone_weights or {}).get("sha256")
        if want and got and want != got:
            raise CheckpointError(f"the head was trained on backbone weights {ref.get('name')} with sha256 "
                                  f"{want[:16]}..., but the file given has {got[:16]}...",
                                  path=folder / W.CONFIG_FILE, field="backbone_weights")
    W.load_strict(net.head, head_state, path=folder / W.WEIGHTS_FILE, what=f"the '{mcfg.head}' head")
    net.provenance = dict(config.get("provenance") or {})
    return net


__all__ = ["ModelConfig", "VisibilityNet", "build_model", "load_model", "DEFAULT_MODEL", "SHIPPED"]
