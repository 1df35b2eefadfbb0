"""The embedded model's backbone: one token per joint from MediaPipe's hand-landmark network.

A globally pooled feature says *what* is in a crop, not *where*, so it cannot tell which of
the 21 joints is hidden.  This backbone runs MediaPipe's landmark network (pretrained by
Google on real hands; ported in :mod:`handvis.models.mediapipe_hand`) once and builds, for
each joint, a token from

* local evidence: the network's 28x28, 14x14 and 7x7 block outputs sampled at the joint's
  predicted position (an object over a joint changes what is seen there);
* geometry: self-occlusion margins ray cast through a hand volume placed on the predicted
  3D landmarks (:mod:`handvis.models.occlusion_geometry`), the palm's facing and the joint's
  relative depth;
* where the joint is: its position in the crop, whether it lies outside the crop or over the
  black padding of an image border (what the presence output needs), the hand's size;
* how much to trust the landmarks: MediaPipe's own hand flag and handedness score;
* which joint it is (one-hot), so that one shared head serves all 21.

The backbone module (``mediapipe_joints``, in :mod:`handvis.models.backbones.mediapipe`) takes
(B, 3, 256, 256) crops in 0..255 and gives (B, C, 21, 1), a "feature map" whose height runs
over the joints, so the feature cache, training and evaluation treat it like any other
backbone; this module builds the tokens from one pass of the network.  The network is
frozen: there is nothing here to train.
"""
from __future__ import annotations

import zlib

import torch
import torch.nn.functional as F

from handvis.joints import NUM_JOINTS
from handvis.models import occlusion_geometry as geo

# Block outputs of graph.json: 28x28x40, 14x14x112, 7x7x192 (linear bottlenecks, before expansion).
TAPS: tuple[str, ...] = ("t120", "t142", "t157")
TAP_CHANNELS = 40 + 112 + 192
INPUT = 224
# MediaPipe's z is relative depth "at roughly the scale of x"; 1.5 x its value matches the
# renderer's true depth in crop units best (fitted on renders, where the truth is known).
Z_SCALE = 1.5
# geometry (5) + palm facing, x, y, outside, padding, hand flag, handedness, hand size (8)
CONTEXT_CHANNELS = geo.NUM_FEATURES + 8


def token_channels(local: bool = True) -> int:
    """C of the (B, C, 21, 1) output."""
    return (TAP_CHANNELS if local else 0) + CONTEXT_CHANNELS + NUM_JOINTS


def joint_tokens(img: torch.Tensor, heads: dict[str, torch.Tensor], maps: dict[str, torch.Tensor],
                 local: bool = True) -> torch.Tensor:
    """Per-joint tokens from one pass of MediaPipe's network (see module doc).

    Args:
        img: the network input (B, 3, 224, 224) RGB in [0, 1].
        heads: MediaPipe's heads for it (``landmarks`` (B, 21, 3) in 224-px units, ``hand_flag``,
            ``handedness`` (B,)).
        maps: the block outputs named in :data:`TAPS`, (B, C_t, h, w) each (unused when not ``local``).
    Returns:
        (B, C, 21, 1) with C = ``token_channels(local)``.
    """
    lm = heads["landmarks"].float()                                   # (B, 21, 3), 224-px units
    b = lm.shape[0]
    uv = lm[..., :2] / INPUT * 2 - 1                                  # [-1, 1] over the crop
    grid = uv[:, :, None, :].to(img.dtype)                            # (B, 21, 1, 2)
    parts = []
    if local:
        for t in TAPS:
            parts.append(F.grid_sample(maps[t], grid.to(maps[t].dtype), mode="bilinear",
                                       padding_mode="border", align_corners=False).float())
    points = torch.cat([lm[..., :2], lm[..., 2:] * Z_SCALE], -1)
    g = geo.occlusion_features(points)                                # (B, 21, 5)
    facing = geo.palm_facing(points)[:, None].expand(b, NUM_JOINTS)
    outside = (uv.abs() > 1).any(-1).float()
    pad = border_padding(img, uv)
    size = (geo.hand_scale(lm) / INPUT)[:, None].expand(b, NUM_JOINTS)
    flag = heads["hand_flag"].float()[:, None].expand(b, NUM_JOINTS)
    hand = heads["handedness"].float()[:, None].expand(b, NUM_JOINTS)
    context = torch.cat([g, torch.stack([facing, uv[..., 0].clamp(-2, 2), uv[..., 1].clamp(-2, 2), outside,
                                         pad, flag, hand, size], -1)], -1)       # (B, 21, 13)
    parts.append(context.transpose(1, 2)[..., None])
    onehot = torch.eye(NUM_JOINTS, device=lm.device, dtype=torch.float32)
    parts.append(onehot[None, :, :, None].expand(b, NUM_JOINTS, NUM_JOINTS, 1))
    return torch.cat(parts, 1)                                         # (B, C, 21, 1)


def geometry_vote(tokens: torch.Tensor, local: bool = True) -> torch.Tensor:
    """The ray cast's own vote for each joint, read from its tokens (B, C, 21, 1) -> (B, 21): the
    logit of 1 - ``occlusion_geometry.hidden_score``, -8 x the larger of the capsule and palm
    margins (the margins as the tokens hold them, clipped to [-3, 3]; the vote clipped to [-8, 8]).
    The visibility calibration adds it, weighted, where the joints are read at given keypoints."""
    c = TAP_CHANNELS if local else 0
    caps, palm = tokens[:, c, :, 0].float(), tokens[:, c + 2, :, 0].float()
    return (-8.0 * torch.maximum(caps, palm)).clamp(-8.0, 8.0)


def jitter_landmarks(points: torch.Tensor, ids: list[str], *, xy: float, z: float, seed: int = 0) -> torch.Tensor:
    """True joints plus the error of a landmark network: (B, 21, 3) -> (B, 21, 3).

    Independent Gaussian noise per joint, with std ``xy`` (x and y) and ``z`` (depth) times the
    hand's wrist-to-middle-knuckle length in the image.  Each sample's noise is drawn from its
    own generator, seeded by its id and ``seed``, so a cache is the same however it is batched
    or sharded.  Rows with NaN (no 3D joints) stay NaN.
    """
    out = points.detach().cpu().double().clone()
    scale = geo.hand_scale(out[..., :2])                                      # (B,) in the image plane
    std = torch.tensor([xy, xy, z], dtype=torch.float64)
    for i, name in enumerate(ids):
        g = torch.Generator().manual_seed(zlib.crc32(f"{seed}:{name}".encode()))
        out[i] += torch.randn((NUM_JOINTS, 3), generator=g, dtype=torch.float64) * std * scale[i]
    return out.to(points.dtype)


def border_padding(img: torch.Tensor, uv: torch.Tensor, radius: int = 7) -> torch.Tensor:
    """How much black padding surrounds each joint: img (B, 3, H, W) in [0, 1], uv (B, J, 2) in [-1, 1].

    crop.py pastes zeros where a crop runs over the image border; a joint there is outside the
    image (what the presence output predicts).  The value is the padding fraction of the
    (2 radius + 1)^2 box around the joint (clipped at the crop's edge), bilinearly interpolated
    like ``grid_sample`` (align_corners=False, zeros outside); a joint outside the crop counts as
    padding.  Box sums come from an integral image, so only the 4 pixels round each joint are
    visited.  -> (B, J).
    """
    b, j = uv.shape[:2]
    h, w = img.shape[-2:]
    mask = (img.amax(1) <= 1e-3).to(torch.float64)                          # (B, H, W)
    integral = F.pad(mask.cumsum(1).cumsum(2), (1, 0, 1, 0))                # (B, H+1, W+1)
    x = ((uv[..., 0].double() + 1) * w - 1) / 2                            # pixel coordinates
    y = ((uv[..., 1].double() + 1) * h - 1) / 2
    x0, y0 = x.floor(), y.floor()
    out = torch.zeros(b, j, dtype=torch.float64, device=img.device)
    rows = torch.arange(b, device=img.device)[:, None]
    for dx in (0, 1):
        for dy in (0, 1):
            px, py = x0 + dx, y0 + dy
            wt = (1 - (x - px).abs()) * (1 - (y - py).abs())
            valid = (px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
            c0 = (px - radius).clamp(0, w - 1).long()
            c1 = (px + radius).clamp(0, w - 1).long()
            r0 = (py - radius).clamp(0, h - 1).long()
            r1 = (py + radius).clamp(0, h - 1).long()
            total = (integral[rows, r1 + 1, c1 + 1] - integral[rows, r0, c1 + 1]
                     - integral[rows, r1 + 1, c0] + integral[rows, r0, c0])
            mean = total / ((r1 - r0 + 1) * (c1 - c0 + 1))
            out = out + torch.where(valid, wt * mean, torch.zeros_like(mean))
    out = out.float()
    return torch.where((uv.abs() > 1).any(-1), torch.ones_like(out), out)


__all__ = ["joint_tokens", "border_padding", "geometry_vote", "jitter_landmarks", "token_channels", "TAPS"]
