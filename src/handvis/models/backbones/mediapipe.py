"""MediaPipe's hand-landmark network as backbones: its pooled 7x7 map, or one token per joint.

The network (ported in :mod:`handvis.models.mediapipe_hand`; graph and weights ship inside
handvis, Apache-2.0) takes RGB in [0, 1] at 224x224: its TFLite metadata gives mean 0,
std 255. So the crops (B, 3, 256, 256) in 0..255 are resized to 224 (bilinear, half-pixel
centres, as ``mediapipe_hand.crop_to_input``) and divided by 255, bit for bit the input
``crop_to_input`` gives the network.
"""
from __future__ import annotations

import importlib
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from handvis.models.joint_tokens import TAPS, Z_SCALE, geometry_vote, joint_tokens, token_channels
from handvis.models.backbones.registry import UNIT_MEAN, UNIT_STD, Backbone, check_crop, register_backbone

INPUT_SIZE = (224, 224)
_LICENCE = "Apache-2.0 (Google's MediaPipe hand_landmark_full; NOTICE in handvis/assets/mediapipe_hand)"


def _load_network(weights: str | Path | None, name: str) -> nn.Module:
    try:
        mod = importlib.import_module("handvis.models.mediapipe_hand")
    except ImportError as e:
        raise ImportError(f"the {name} backbone is not available ({e})") from None
    return mod.load_mediapipe_hand_backbone(assets=weights)


class _MediaPipeInput(Backbone):
    """Crops in 0..255 -> MediaPipe's input."""

    def __init__(self, model: nn.Module):
        super().__init__(UNIT_MEAN, UNIT_STD)
        self.model = model

    def network_input(self, x: torch.Tensor) -> torch.Tensor:
        """Crops (B, 3, S, S) in 0..255 -> MediaPipe's (B, 3, 224, 224) RGB in [0, 1]."""
        check_crop(x, type(self).__name__)
        x = x.to(torch.float32)
        if tuple(x.shape[-2:]) != INPUT_SIZE:
            x = F.interpolate(x, size=INPUT_SIZE, mode="bilinear", align_corners=False, antialias=False)
        return self.normalise(x).clamp(0.0, 1.0)

    def features_and_crop_landmarks(self, x: torch.Tensor, landmarks: torch.Tensor | None = None
                                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Crops (B, 3, S, S) -> (features, the 2D joints (B, 21, 2) in crop pixels they were read
        at), one pass.

        ``landmarks`` (B, 21, 2) in crop pixels (a detector's keypoints; rows with a NaN are
        ignored): a backbone that ``accepts_landmarks`` reads each joint there, with its own
        depth, instead of at its own landmarks; others ignore them and return their own.
        """
        if landmarks is not None and getattr(self, "accepts_landmarks", False):
            feats, heads = self.features_and_landmarks(x, landmarks=landmarks)
        else:
            feats, heads = self.features_and_landmarks(x)
        k = INPUT_SIZE[0] / x.shape[-1]  # inverse of replace_landmarks' pixel-centre mapping
        return feats, (heads["landmarks"][..., :2].float() + 0.5) / k - 0.5


def replace_landmarks(predicted: torch.Tensor, crop_points: torch.Tensor, crop_size: int) -> torch.Tensor:
    """Given crop-pixel joints (B, 21, 3), or (B, 21, 2) whose depth is the predicted one ->
    MediaPipe's landmark convention (224-px units, its z scale), row by row where they are
    finite; the ``predicted`` landmarks (B, 21, 3) elsewhere."""
    k = INPUT_SIZE[0] / crop_size
    crop_points = crop_points.to(predicted.device)
    xy = (crop_points[..., :2] + 0.5) * k - 0.5              # pixel centres, as the bilinear resize maps them
    if crop_points.shape[-1] >= 3:
        z = crop_points[..., 2:3] * k / Z_SCALE               # joint_tokens multiplies z back by Z_SCALE
    else:                                                     # 2D keypoints: the network's own depth
        z = predicted[..., 2:3].to(xy.dtype)
    given = torch.cat([xy, z], -1).to(predicted.dtype)
    ok = torch.isfinite(given).all(-1).all(-1)[:, None, None]
    return torch.where(ok, given, predicted)


class MediaPipeHandWrapper(_MediaPipeInput):
    """Crops (B, 3, 256, 256) in 0..255 -> MediaPipe hand model -> (B, 1152, 7, 7)."""

    def __init__(self, model: nn.Module):
        super().__init__(model)
        self.feat_dim = int(getattr(model, "feat_dim", 1152))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(self.network_input(x))

    def features_and_landmarks(self, x: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Crops -> (features (B, 1152, 7, 7), MediaPipe's heads) from one network pass."""
        return self.model(self.network_input(x), return_landmarks=True)


def upright_rotation(landmarks: torch.Tensor) -> torch.Tensor:
    """(B, 21, >=2) landmarks -> (B, 2, 2) rotations R that turn the hand upright: R maps the
    direction from the wrist to the middle of the knuckles (MediaPipe's own rule: the mean of the
    index and ring knuckles, averaged with the middle knuckle) onto (0, -1), "up" in image
    coordinates.  A hand whose landmarks collapse to a point keeps its orientation (R = I)."""
    lm = landmarks[..., :2].float()
    mid = ((lm[:, 5] + lm[:, 13]) / 2 + lm[:, 9]) / 2
    d = mid - lm[:, 0]
    n = d.norm(dim=-1, keepdim=True)
    d = torch.where(n > 1e-6, d / n.clamp_min(1e-6), torch.tensor([0.0, -1.0], device=d.device))
    dx, dy = d[:, 0], d[:, 1]
    return torch.stack([torch.stack([-dy, dx], -1), torch.stack([-dx, -dy], -1)], -2)


def rotate_points(points: torch.Tensor, R: torch.Tensor, size: int) -> torch.Tensor:
    """(B, N, >=2) pixel points of a size x size image -> the same points after rotating the image
    about its centre by R (B, 2, 2); further columns (depth) unchanged."""
    c = (size - 1) / 2.0
    xy = torch.einsum("bij,bnj->bni", R.to(points.dtype), points[..., :2] - c) + c
    return torch.cat([xy, points[..., 2:]], -1)


def rotate_images(img: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """(B, C, S, S) images rotated about their centres by R (B, 2, 2): the output pixel at q shows
    the input at R^T q (centred coordinates); what comes from outside the input is black (0)."""
    theta = torch.cat([R.transpose(1, 2), torch.zeros(R.shape[0], 2, 1, dtype=R.dtype, device=R.device)], 2)
    grid = F.affine_grid(theta.to(img.dtype), list(img.shape), align_corners=False)
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


class MediaPipeJointTokens(_MediaPipeInput):
    """Crops (B, 3, 256, 256) in 0..255 -> (B, C, 21, 1) per-joint tokens (handvis.models.joint_tokens).

    ``upright``: MediaPipe's network was trained on crops in which the hand points up, and its
    landmarks are much worse on a hand that points elsewhere (a hand hanging down, a render in any
    orientation).  With ``upright=True`` a first pass finds the hand's orientation, the crop is
    rotated about its centre so that the hand points up (same scale), and the tokens come from a
    second pass on the rotated crop (2.3-2.5x `lite`'s time on an idle core, measured).  The heads
    keep their landmarks in the unrotated crop's coordinates, so callers map them back as before.
    """

    accepts_landmarks = True  # features_and_landmarks(x, landmarks=...) builds tokens on given joints

    def __init__(self, model: nn.Module, local: bool = True, upright: bool = False, upright_min_flag: float = 0.0):
        super().__init__(model)
        self.local = bool(local)
        self.upright = bool(upright)
        # Turn only crops whose first pass finds a hand (MediaPipe's hand flag at least this): on a
        # hand the network cannot read (tiny, blurred) the first pass's orientation is a guess.
        self.upright_min_flag = float(upright_min_flag)
        self.feat_dim = token_channels(self.local)

    def geometry_vote(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, C, 21, 1) tokens of this backbone -> (B, 21) the ray cast's vote (joint_tokens.geometry_vote)."""
        return geometry_vote(tokens, self.local)

    def landmarks(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """MediaPipe's heads for a crop batch; landmarks (B, 21, 3) in 224-px units."""
        return self.model(self.network_input(x), return_landmarks=True)[1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features_and_landmarks(x)[0]

    def features_and_landmarks(self, x: torch.Tensor, landmarks: torch.Tensor | None = None
                               ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Crops -> (tokens (B, C, 21, 1), MediaPipe's heads) from one network pass.

        ``landmarks`` (B, 21, 3), crop pixels with z the depth relative to the hand (the
        dataset's ``keypoints_3d``; NaN rows are ignored): build the tokens on these instead of
        the network's own landmarks (training on the true hand, see ``data.landmarks``).
        (B, 21, 2): a detector's 2D keypoints, read with the network's own depth.
        """
        img = self.network_input(x)
        R = None
        if self.upright:
            first = self.model(img, return_landmarks=True)[1]
            R = upright_rotation(first["landmarks"])
            if self.upright_min_flag > 0:
                keep = (first["hand_flag"] >= self.upright_min_flag)[:, None, None]
                R = torch.where(keep, R, torch.eye(2, dtype=R.dtype, device=R.device).expand_as(R))
            img = rotate_images(img, R)
            if landmarks is not None:
                landmarks = rotate_points(landmarks, R, x.shape[-1])
        heads, maps = self.model.forward_taps(img, TAPS if self.local else ())
        if landmarks is not None:
            heads = {**heads, "landmarks": replace_landmarks(heads["landmarks"], landmarks, x.shape[-1])}
        tokens = joint_tokens(img, heads, maps, self.local)
        if R is not None:  # landmarks back in the unrotated crop (R^T undoes R)
            heads = {**heads, "landmarks": rotate_points(heads["landmarks"], R.transpose(1, 2), INPUT_SIZE[0])}
        return tokens, heads


@register_backbone("mediapipe_hand", feat_dim=1152, mean=UNIT_MEAN, std=UNIT_STD, bundled=True, licence=_LICENCE,
                   note="MediaPipe's landmark network, pooled 7x7 map (the 'synth' model)")
def build_mediapipe_hand(*, pretrained: bool = True, weights: str | Path | None = None,
                         **_) -> MediaPipeHandWrapper:
    """MediaPipe's hand-landmark network; its weights ship with handvis (``weights`` = another assets folder)."""
    if not pretrained:
        raise ValueError("mediapipe_hand is built from its shipped graph and weights; pretrained=False is not offered")
    return MediaPipeHandWrapper(_load_network(weights, "mediapipe_hand"))


# per-joint tokens (B, C, 21, 1); C is 378, or 34 with local=False
@register_backbone("mediapipe_joints", feat_dim=None, mean=UNIT_MEAN, std=UNIT_STD, bundled=True, licence=_LICENCE,
                   note="one token per joint from MediaPipe's landmark network (the default 'lite' model)")
def build_mediapipe_joints(*, pretrained: bool = True, weights: str | Path | None = None, local: bool = True,
                           **_) -> MediaPipeJointTokens:
    """The joint-token backbone on the shipped MediaPipe network (``weights`` = another assets folder)."""
    if not pretrained:
        raise ValueError("mediapipe_joints is built from the shipped MediaPipe network; pretrained=False is not "
                         "offered")
    return MediaPipeJointTokens(_load_network(weights, "mediapipe_joints"), local=local)


@register_backbone("mediapipe_joints_upright", feat_dim=None, mean=UNIT_MEAN, std=UNIT_STD, bundled=True,
                   licence=_LICENCE, note="mediapipe_joints on the crop turned so that the hand points up (2 passes)")
def build_mediapipe_joints_upright(*, pretrained: bool = True, weights: str | Path | None = None, local: bool = True,
                                   upright_min_flag: float = 0.0, **_) -> MediaPipeJointTokens:
    """``mediapipe_joints`` with ``upright=True``: a first pass finds the hand's orientation, the
    tokens come from the crop rotated so that the hand points up (see MediaPipeJointTokens)."""
    if not pretrained:
        raise ValueError("mediapipe_joints_upright is built from the shipped MediaPipe network; pretrained=False is "
                         "not offered")
    return MediaPipeJointTokens(_load_network(weights, "mediapipe_joints_upright"), local=local, upright=True,
                                upright_min_flag=upright_min_flag)
