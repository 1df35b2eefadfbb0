"""VisibilityNet: a frozen backbone, feature dropout, and a visibility head.

``forward(crops) -> logits (B, 21)``, where ``crops`` is the (B, 3, 256, 256)
RGB batch of ``handvis.crop.to_tensor``, uint8 (or float) in 0..255: the
backbone applies its own normalisation. Sigmoid gives the probability that
each joint is visible; ``head_outputs(features)`` runs the head alone (training
on cached features). ``load_model`` dispatches to the loaders of the shipped
models, of our own folders and of the published checkpoints; ``build_model``
builds one from a :class:`ModelConfig`.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from handvis._check import check_bool
from handvis.errors import ArgumentError, CheckpointError, ConfigError
from handvis.errors import ShapeError
from handvis.models.backbones import BACKBONES, build_backbone, canonical_name
from handvis.models.config import ModelConfig
from handvis.models.heads import build_head
from handvis.models.visibility_calibration import VisibilityCalibration

log = logging.getLogger("handvis.models")

_ASSETS = Path(__file__).resolve().parent.parent / "assets"
# Models that ship inside the package. "lite" is the default: per-joint tokens from MediaPipe's
# landmark network (local features + self-occlusion geometry); "synth" is the first embedded
# model (a GAU head on MediaPipe's pooled 7x7 map), kept for comparison and old scripts.
SHIPPED = {"lite": _ASSETS / "lite", "synth": _ASSETS / "synth"}
DEFAULT_MODEL = "lite"


def _check_crops(crops: torch.Tensor) -> None:
    if crops.ndim != 4 or crops.shape[1] != 3:
        raise ShapeError(f"the network needs crops (B, 3, H, W) in 0..255 (handvis.crop.to_tensor), got "
                         f"{tuple(crops.shape)}")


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
        # An affine map of the visible logits that comes with the model (models/visibility_calibration.py):
        # the embedded `lite` is trained on renders and calibrated for real photos by it. None: the head's own.
        self.calibration: VisibilityCalibration | None = None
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

    def features(self, crops: torch.Tensor) -> torch.Tensor:
        """Crops (B, 3, 256, 256) in 0..255 (uint8 or float) -> feature map (B, C, h, w).

        The backbone normalises the crops itself; no_grad when it is frozen.
        """
        _check_crops(crops)
        crops = crops.to(device=self.device)
        if self.config.freeze_backbone:
            with torch.no_grad():
                return self.backbone(crops)
        return self.backbone(crops)

    def head_outputs(self, features: torch.Tensor) -> dict[str, torch.Tensor]:
        """Feature map (B, C, h, w) -> {"visible": (B, 21)[, "presence": (B, 21)]}; dropout in train mode.

        The model's ``calibration`` (if any) maps the visible logits: every path to a probability
        (predict, the pipeline, the MediaPipe add-on, evaluate, export) runs through here."""
        if features.ndim != 4 or features.shape[1] != self.feat_dim:
            raise ShapeError(f"the head needs features (B, {self.feat_dim}, h, w), got {tuple(features.shape)}")
        features = features.to(dtype=next(self.head.parameters()).dtype)
        out = self.head.forward_outputs(self.dropout(features))
        if self.calibration is not None:
            out = {**out, "visible": self.calibration.apply(out["visible"])}
        return out

    def head_logits(self, features: torch.Tensor) -> torch.Tensor:
        """Feature map -> visibility logits (B, 21); for training on cached features."""
        return self.head_outputs(features)["visible"]

    def forward_outputs(self, crops: torch.Tensor) -> dict[str, torch.Tensor]:
        """Crops (B, 3, 256, 256) in 0..255 -> {"visible": (B, 21)[, "presence": (B, 21)]} logits."""
        return self.head_outputs(self.features(crops))

    @property
    def reads_keypoints(self) -> bool:
        """Whether ``outputs_and_landmarks(crops, keypoints)`` reads each joint at given keypoints
        (the joint-token backbones); other models see only the crop."""
        return bool(getattr(self.backbone, "accepts_landmarks", False))

    def outputs_and_landmarks(self, crops: torch.Tensor, keypoints: torch.Tensor | None = None
                              ) -> tuple[dict[str, torch.Tensor], torch.Tensor | None]:
        """Crops (B, 3, S, S) -> (``forward_outputs``, the 2D joints (B, 21, 2) in crop pixels the
        visibility was scored at, or None for a backbone that predicts none), from one backbone pass.

        The embedded models score each joint where their landmark network put it, or, given
        ``keypoints`` (B, 21, 2) in crop pixels (a detector's; rows with a NaN are ignored), where
        those put it, so the visibility belongs to the points a user draws or triangulates. Rows read
        at given keypoints also get the calibration's keypoint term (models/visibility_calibration.py).
        """
        landmark_pass = getattr(self.backbone, "features_and_crop_landmarks", None)
        if landmark_pass is None:
            return self.forward_outputs(crops), None
        _check_crops(crops)
        if keypoints is not None and tuple(keypoints.shape) != (crops.shape[0], 21, 2):
            raise ShapeError(f"keypoints must be (B, 21, 2) in crop pixels for {crops.shape[0]} crops, got "
                             f"{tuple(keypoints.shape)}")
        given = None
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.config.freeze_backbone):
            crops = crops.to(device=self.device)
            if keypoints is not None and self.reads_keypoints:
                feats, landmarks = landmark_pass(crops, landmarks=keypoints)
                given = torch.isfinite(keypoints).all(-1).all(-1)   # rows read there (others: own landmarks)
            else:
                feats, landmarks = landmark_pass(crops)
        out = self.head_outputs(feats)
        vote = getattr(self.backbone, "geometry_vote", None)
        if given is not None and self.calibration is not None and vote is not None:
            out = {**out, "visible": self.calibration.at_keypoints(out["visible"], vote(feats), given)}
        return out, landmarks

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        """Crops (B, 3, 256, 256) RGB in 0..255 (uint8 or float) -> visibility logits (B, 21)."""
        return self.forward_outputs(crops)["visible"]

    @torch.no_grad()
    def predict_proba(self, crops: torch.Tensor) -> torch.Tensor:
        """Probabilities (B, 21) that each joint is visible (float32), for crops as in ``forward``."""
        return torch.sigmoid(self.forward(crops).float())

    @torch.no_grad()
    def predict(self, image_rgb: np.ndarray, boxes, is_right, *, keypoints=None, batch_size: int = 32) -> np.ndarray:
        """Visibility (N, 21) in [0,1] for N hand boxes (xyxy) in an RGB uint8 image (H, W, 3).

        ``keypoints`` (N, 21, 2) image pixels (a detector's; NaN rows: none): where a model that
        ``reads_keypoints`` reads each joint (see ``outputs_and_landmarks``).
        """
        from handvis import crop
        from handvis._check import check_array, check_int

        batch_size = check_int(batch_size, "batch_size", minimum=1)
        crop.check_image(image_rgb)
        boxes, sides = crop.boxes_and_sides(boxes, is_right)
        if len(boxes) == 0:
            return np.zeros((0, 21), dtype=np.float32)
        if keypoints is not None:
            keypoints = check_array(keypoints, None, field="keypoints")
            if keypoints.shape != (len(boxes), 21, 2):
                raise ShapeError(f"keypoints must be ({len(boxes)}, 21, 2) image pixels, got {keypoints.shape}",
                                 field="keypoints")
        was_training = self.training
        self.eval()
        try:
            out = []
            for i in range(0, len(boxes), int(batch_size)):
                crops, windows = crop.crop_hands(image_rgb, boxes[i:i + batch_size], sides[i:i + batch_size])
                x = crop.to_tensor(crops)
                if keypoints is not None and self.reads_keypoints:
                    at = np.stack([crop.image_to_crop(kp, w) for kp, w in zip(keypoints[i:i + batch_size], windows)])
                    logits = self.outputs_and_landmarks(x, torch.as_tensor(at, dtype=torch.float32))[0]["visible"]
                    out.append(torch.sigmoid(logits.float()).cpu().numpy())
                else:
                    out.append(self.predict_proba(x).cpu().numpy())
        finally:
            self.train(was_training)
        return np.concatenate(out).astype(np.float32)

    def save_pretrained(self, folder: str | Path, *, include_backbone: bool = False,
                        provenance: dict | None = None) -> Path:
        from handvis.io.weights import save_pretrained

        return save_pretrained(self, folder, include_backbone=include_backbone, provenance=provenance)


# --------------------------------------------------------------------------- building

def build_model(config: ModelConfig | dict, *, pretrained: bool | None = None,
                backbone_weights: str | Path | None = None, trust_checkpoint: bool = False,
                backbone_extra: dict | None = None) -> VisibilityNet:
    """A VisibilityNet with a freshly initialised head.

    The backbone gets its pretrained weights (``backbone_weights``, else
    ``config.backbone_weights``, else its default file) unless ``pretrained``
    (default ``config.pretrained``) is False. ``backbone_extra`` are builder
    arguments that are not part of the architecture (e.g. WiLoR's ``mano_mean``
    file) and are not stored in the config.
    """
    if isinstance(config, dict):
        config = ModelConfig.from_dict(config)
    pretrained = config.pretrained if pretrained is None else pretrained
    weights = backbone_weights if backbone_weights is not None else config.backbone_weights
    kwargs: dict[str, Any] = {**config.backbone_kwargs, **(backbone_extra or {})}
    if trust_checkpoint:
        kwargs["trust_checkpoint"] = True
    bb = build_backbone(config.backbone, pretrained=pretrained, weights=weights, **kwargs)
    head = build_head(config.head, in_channels=bb.feat_dim, hidden_dim=config.hidden_dim, presence=config.presence,
                      members=config.members)
    return VisibilityNet(bb, head, config)


def _finish(net: VisibilityNet, device, dtype) -> VisibilityNet:
    from handvis.io.devices import resolve_device, resolve_dtype

    dev = resolve_device(device)
    net.to(dev)
    net.to_dtype(resolve_dtype(dtype, dev))
    return net.eval()


def load_model(name_or_path: str | Path = DEFAULT_MODEL, *, head: str | Path | None = None,
               backbone: str | Path | None = None, device: str | torch.device = "cpu",
               dtype: torch.dtype | None = None, trust_checkpoint: bool = False, backbone_kwargs: dict | None = None,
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
    ``dtype`` casts the backbone (torch.bfloat16 or "bf16", ...; "auto": bf16 where ``device`` runs it
    natively, else fp32, see handvis.io.devices); the head stays float32.
    ``device`` and ``dtype`` are checked before anything loads (handvis.io.devices).
    """
    from handvis.io import weights as W
    from handvis.io.devices import resolve_device, resolve_dtype

    resolve_dtype(dtype, resolve_device(device))  # fail before minutes of loading, naming the argument
    if not isinstance(name_or_path, (str, os.PathLike)):
        raise ArgumentError(f"name_or_path must be a model name ({', '.join(SHIPPED)}, wilor, hamer, ...), a model "
                            f"folder or a checkpoint file, got {type(name_or_path).__name__} {name_or_path!r}",
                            field="name_or_path")
    for arg, value in (("head", head), ("backbone", backbone), ("mano_mean", mano_mean)):
        if value is not None and not isinstance(value, (str, os.PathLike)):
            raise ArgumentError(f"{arg} must be a file path or hub name, got {type(value).__name__} {value!r}",
                                field=arg)
    if backbone_kwargs is not None and not isinstance(backbone_kwargs, dict):
        raise ArgumentError(f"backbone_kwargs must be a dict, got {type(backbone_kwargs).__name__}",
                            field="backbone_kwargs")
    trust_checkpoint = check_bool(trust_checkpoint, "trust_checkpoint")

    name = str(name_or_path)
    opts = dict(backbone=backbone, trust_checkpoint=trust_checkpoint, backbone_kwargs=backbone_kwargs,
                mano_mean=mano_mean)
    if name in SHIPPED or W.is_pretrained_folder(name):
        # A complete model already has its head: a head= that would be ignored is an error, not a no-op.
        if head is not None:
            raise ConfigError(f"'{name}' is a complete model with its own head; head={str(head)!r} cannot be "
                              "applied to it (pass the head file as the model instead)", field="head")
        net = load_shipped(name, **opts) if name in SHIPPED else load_folder(Path(name), **opts)
        return _finish(net, device, dtype)
    for given in (name, head):
        if given is not None and Path(given).is_dir():
            _not_a_model_folder(Path(given))
    try:
        bb_name = canonical_name(name)
    except ValueError:  # not a backbone name: the model is a head file
        _known_model_or_file(name)
        return _finish(load_published(name, **opts), device, dtype)
    if head is None:
        head = BACKBONES[bb_name].published_head
        if head is None:
            raise CheckpointError(f"no published head exists for backbone '{bb_name}'; pass head=<file>")
    if W.is_pretrained_folder(head):
        net = load_folder(Path(head), **opts)
        if net.config.backbone != bb_name:
            raise CheckpointError(f"this head was trained on backbone '{net.config.backbone}', not '{bb_name}'",
                                  path=head)
        return _finish(net, device, dtype)
    return _finish(load_published(head, expect_backbone=bb_name, **opts), device, dtype)


def _known_model_or_file(name: str) -> None:
    """Refuse a model name that is none of the models, naming the models (not the weight files)."""
    from handvis.io.weight_cache import REGISTRY, local_path
    from handvis.errors import WeightsNotFoundError

    looks_like_a_path = "/" in name or "\\" in name or Path(name).suffix != ""
    if looks_like_a_path or Path(name).expanduser().exists() or name in REGISTRY or local_path(name).exists():
        return
    published = ", ".join(b for b, spec in sorted(BACKBONES.items()) if spec.published_head)
    raise WeightsNotFoundError(f"unknown model {name!r}; the models are {', '.join(SHIPPED)} (shipped with handvis), "
                               f"{published} (published heads, downloaded once), a model folder (model.safetensors "
                               "+ config.json) or a head file (best.pt)")


def load_shipped(name: str, **opts) -> VisibilityNet:
    """One of the models that ship inside handvis (:data:`SHIPPED`), on the CPU in float32."""
    from handvis.io import weights as W

    folder = SHIPPED[name]
    if not W.is_pretrained_folder(folder):
        raise CheckpointError(f"the shipped model '{name}' is missing from this installation", path=folder)
    return load_folder(folder, **opts)


def load_published(head: str | Path, *, expect_backbone: str | None = None, backbone: str | Path | None = None,
                   trust_checkpoint: bool = False, backbone_kwargs: dict | None = None,
                   mano_mean: str | Path | None = None) -> VisibilityNet:
    """A published Hand Visibility Detector checkpoint (``best.pt`` layout; path or hub name).

    A head-only file gets its backbone from ``backbone`` (path or hub name) or the
    backbone's default file; a full one carries it. ``expect_backbone`` refuses a head
    trained on another backbone.
    """
    from handvis.models import hub
    from handvis.io import weights as W

    head_path = hub.resolve(head)
    ck = W.read_hvd_checkpoint(head_path, trust_checkpoint=trust_checkpoint)
    try:
        ck_bb = canonical_name(ck.backbone)
    except ValueError as e:
        raise CheckpointError(str(e), path=head_path, field="config.model.backbone") from None
    if expect_backbone is not None and ck_bb != expect_backbone:
        raise CheckpointError(f"this head was trained on backbone '{ck.backbone}' (config.model.backbone), "
                              f"not '{expect_backbone}'", path=head_path, field="config.model.backbone")
    config = ModelConfig(backbone=ck_bb, head="gau", hidden_dim=ck.hidden_dim,
                         dropout=float((ck.config.get("model") or {}).get("dropout", 0.1) or 0.0),
                         backbone_kwargs=dict(backbone_kwargs or {}))
    if not ck.head_only:
        net = build_model(config, pretrained=False)
        _load_head(net, ck.head_state, head_path)
        W.load_strict(net.backbone, ck.backbone_state, path=head_path, what=f"the {config.backbone} backbone")
        net.backbone_weights = {"name": head_path.name, "sha256": None, "embedded": True}
    else:
        extra = {"mano_mean": mano_mean} if config.backbone == "wilor" else {}
        net = build_model(config, pretrained=True, backbone_weights=backbone, trust_checkpoint=trust_checkpoint,
                          backbone_extra=extra)
        _load_head(net, ck.head_state, head_path)
    net.provenance = {"source": str(head_path), "format": "hvd", "head_only": ck.head_only}
    return net


def _load_head(net: VisibilityNet, state: dict, path: Path) -> None:
    from handvis.io import weights as W

    w = state.get("conv_in.weight", state.get("fc1.weight"))
    if isinstance(w, torch.Tensor) and w.ndim >= 2 and w.shape[1] != net.feat_dim:
        raise CheckpointError(f"the head expects C={w.shape[1]} features but backbone '{net.config.backbone}' "
                              f"gives C={net.feat_dim}; the file looks like {W.describe_state_dict(state)}",
                              path=path)
    W.load_strict(net.head, state, path=path, what=f"the '{net.config.head}' head (C={net.feat_dim})")


def _not_a_model_folder(folder: Path) -> None:
    """CheckpointError for a folder that is not a model folder, saying what it lacks (or is instead)."""
    from handvis.io import weights as W

    if (folder / "best" / W.CONFIG_FILE).is_file():
        raise CheckpointError(f"a training run folder, not a model folder: use {folder / 'best'} "
                              f"(or {folder / 'last'})", path=folder)
    has = "has model.safetensors but " if (folder / W.WEIGHTS_FILE).is_file() else ""
    raise CheckpointError(f"not a model folder: it {has}has no {W.CONFIG_FILE} (a handvis model folder holds "
                          f"{W.WEIGHTS_FILE} and {W.CONFIG_FILE}, as written by save_pretrained)", path=folder)


def load_folder(folder: Path, *, backbone: str | Path | None = None, trust_checkpoint: bool = False,
                backbone_kwargs: dict | None = None, mano_mean: str | Path | None = None) -> VisibilityNet:
    """A model folder in our format (``model.safetensors`` + ``config.json``, see save_pretrained).

    Without stored backbone weights, the backbone comes from ``backbone`` or the file
    config.json names (checked against its recorded sha256).
    """
    from handvis.io import weights as W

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
        extra = {"mano_mean": mano_mean} if (mcfg.backbone == "wilor" and mano_mean is not None) else {}
        net = build_model(mcfg, pretrained=True, backbone_weights=weights, trust_checkpoint=trust_checkpoint,
                          backbone_extra=extra)
        want, got = ref.get("sha256"), (net.backbone_weights or {}).get("sha256")
        if want and got and want != got:
            raise CheckpointError(f"the head was trained on backbone weights {ref.get('name')} with sha256 "
                                  f"{want[:16]}..., but the file given has {got[:16]}...",
                                  path=folder / W.CONFIG_FILE, field="backbone_weights")
    W.load_strict(net.head, head_state, path=folder / W.WEIGHTS_FILE, what=f"the '{mcfg.head}' head")
    net.provenance = dict(config.get("provenance") or {})
    net.calibration = VisibilityCalibration.from_config(config, folder / W.CONFIG_FILE)
    return net


__all__ = ["ModelConfig", "VisibilityNet", "build_model", "load_model", "load_shipped", "load_folder",
           "load_published", "DEFAULT_MODEL", "SHIPPED"]

