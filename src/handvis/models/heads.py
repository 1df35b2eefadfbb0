"""Visibility heads: feature map (B, C, h, w) -> 21 logits (B, 21).

* ``VisibilityHead`` ("gau"): the published Hand Visibility Detector head,
  1x1 conv C->d, tokens over the h*w positions, fc, a Gated Attention Unit,
  1x1 conv d->21, global average pool. State-dict names and shapes are those
  of the published ``best.pt`` (827,541 parameters for C=1280, d=256).
* ``NoGAUHead`` ("no_gau"): the same without the GAU (ablation, table 3).
* ``KimHead`` ("kim"): Kim et al.'s two-layer linear head on globally pooled
  features (ablation, table 3).
* ``JointTokenHead`` ("joint"): one token per joint (B, C, 21, 1), from the
  ``mediapipe_joints`` backbone; the embedded ``lite`` model's head.
* ``HandRelativeJointTokenHead`` ("joint_relative"): the same, reading each
  joint's local features relative to the rest of its hand (the render gap is
  mostly hand-wide).
* ``HeadEnsemble``: several trained heads of one kind, logits averaged (the
  model config's ``members``).

Every head can optionally add a second output, 21 "presence" logits (is the
joint inside the image?), from its own small layer. It is off by default so
the published head loads strictly and unchanged.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from handvis.joints import NUM_JOINTS


class GAU(nn.Module):
    """Gated Attention Unit over a token sequence (B, N, d) -> (B, N, d).

    As published (it differs from mmpose's RTMCC block): LayerNorm eps 1e-5
    with affine, SiLU on u and v only (``base`` stays linear), kernel
    ReLU(q k^T / sqrt(s))^2 without 1/N, a plain residual, biases on both
    projections.
    """

    def __init__(self, dim: int, expansion: int = 2, s: int = 128):
        super().__init__()
        self.s = s
        self.e = expansion * dim
        self.gamma = nn.Parameter(torch.randn(2, s) * 0.02)
        self.beta = nn.Parameter(torch.zeros(2, s))
        self.uv_proj = nn.Linear(dim, 2 * self.e + s)
        self.out_proj = nn.Linear(self.e, dim)
        self.norm = nn.LayerNorm(dim, eps=1e-5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u, v, base = torch.split(self.uv_proj(self.norm(x)), [self.e, self.e, self.s], dim=-1)
        u, v = F.silu(u), F.silu(v)
        q = base * self.gamma[0] + self.beta[0]
        k = base * self.gamma[1] + self.beta[1]
        kernel = F.relu(q @ k.transpose(-1, -2) / math.sqrt(self.s)).square()  # (B, N, N)
        return x + self.out_proj(u * (kernel @ v))


class _Head(nn.Module):
    """Shared interface: ``forward -> (B, 21)``, ``forward_outputs -> dict``."""

    presence: bool

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.forward_outputs(feat)["visible"]

    def forward_outputs(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError


class VisibilityHead(_Head):
    """The published head. ``feat (B, C, h, w) -> logits (B, 21)``."""

    def __init__(self, in_channels: int = 1280, hidden_dim: int = 256, num_joints: int = NUM_JOINTS,
                 gau_s: int = 128, presence: bool = False):
        super().__init__()
        self.presence = presence
        self.conv_in = nn.Conv2d(in_channels, hidden_dim, kernel_size=1)
        self.fc = nn.Linear(hidden_dim, hidden_dim)
        self.gau = GAU(hidden_dim, expansion=2, s=gau_s)
        self.conv_out = nn.Conv2d(hidden_dim, num_joints, kernel_size=1)
        if presence:
            self.conv_presence = nn.Conv2d(hidden_dim, num_joints, kernel_size=1)

    def mix(self, feat: torch.Tensor) -> torch.Tensor:
        """conv_in, fc and GAU over the h*w tokens (row-major): (B, d, h, w)."""
        x = self.conv_in(feat)
        B, D, H, W = x.shape
        tokens = self.gau(self.fc(x.flatten(2).transpose(1, 2)))
        return tokens.transpose(1, 2).reshape(B, D, H, W)

    def forward_outputs(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        x = self.mix(feat)
        out = {"visible": F.adaptive_avg_pool2d(self.conv_out(x), 1).flatten(1)}
        if self.presence:
            out["presence"] = F.adaptive_avg_pool2d(self.conv_presence(x), 1).flatten(1)
        return out


class NoGAUHead(VisibilityHead):
    """The published head minus its GAU (same names otherwise)."""

    def __init__(self, in_channels: int = 1280, hidden_dim: int = 256, num_joints: int = NUM_JOINTS,
                 presence: bool = False):
        super().__init__(in_channels, hidden_dim, num_joints, presence=presence)
        del self.gau
        self.gau = nn.Identity()


class KimHead(_Head):
    """Kim et al.: global average pool, Linear C->hidden, ReLU, Linear hidden->21."""

    def __init__(self, in_channels: int = 2048, hidden_dim: int = 256, num_joints: int = NUM_JOINTS,
                 presence: bool = False):
        super().__init__()
        self.presence = presence
        self.fc1 = nn.Linear(in_channels, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, num_joints)
        if presence:
            self.fc_presence = nn.Linear(hidden_dim, num_joints)

    def forward_outputs(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        h = F.relu(self.fc1(feat.mean(dim=(2, 3))))
        out = {"visible": self.fc2(h)}
        if self.presence:
            out["presence"] = self.fc_presence(h)
        return out


class JointTokenHead(_Head):
    """Per-joint tokens (B, C, 21, 1) -> logits (B, 21): the embedded model's head.

    BatchNorm over the token channels (they mix landmark geometry and CNN activations of very
    different scales), a two-layer projection to d, the Gated Attention Unit across the 21
    joint tokens (so a joint can look at its neighbours: a curled finger hides its tip), then
    one logit per token.  Each joint's token carries its own one-hot identity, so one set of
    weights serves all joints.
    """

    def __init__(self, in_channels: int, hidden_dim: int = 128, num_joints: int = NUM_JOINTS,
                 gau_s: int = 64, presence: bool = False):
        super().__init__()
        self.presence = presence
        self.norm_in = nn.BatchNorm1d(in_channels)
        self.proj = nn.Sequential(nn.Linear(in_channels, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, hidden_dim))
        self.gau = GAU(hidden_dim, expansion=2, s=gau_s)
        # The published init draws the query and key scales (gamma) with independent signs, so for
        # some seeds q.k starts negative for almost every pair of tokens; ReLU(q.k)^2 is then zero
        # with zero gradient and the attention across joints never comes alive (measured: seed 1 of
        # the embedded recipe kept 4 % of its kernel above zero and ended 0.03 mAP lower). Same-sign
        # scales make each token's q.k with itself, and with tokens like it, start positive.
        with torch.no_grad():
            self.gau.gamma.abs_()
        self.out = nn.Linear(hidden_dim, 1)
        if presence:
            self.out_presence = nn.Linear(hidden_dim, 1)

    def forward_outputs(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        if feat.ndim != 4 or feat.shape[-1] != 1:
            raise ValueError(f"JointTokenHead needs (B, C, J, 1) joint tokens, got {tuple(feat.shape)}")
        x = self.norm_in(feat[..., 0]).transpose(1, 2)          # (B, J, C)
        x = self.gau(self.proj(x))                               # (B, J, d)
        out = {"visible": self.out(x)[..., 0]}
        if self.presence:
            out["presence"] = self.out_presence(x)[..., 0]
        return out


class HandRelativeJointTokenHead(JointTokenHead):
    """JointTokenHead that reads each joint's local features relative to the rest of its hand.

    The first ``local_channels`` channels of a token (the landmark network's activations sampled
    at the joint) are standardised over the hand's 21 joints before the head sees them: (x -
    mean_j x) / (std_j x + eps).  What renders and real photos differ in most is hand-wide
    (skin, light, blur, noise): a probe on single joints' local features tells photo-look
    renders from real crops with ROC-AUC 0.95, and with 0.87 after this standardisation
    (``benchmarks/render_gap.py``), whereas an occluder changes a joint against its neighbours,
    which survives.  The geometry, context and identity channels pass unchanged.  Measured
    against ``joint`` on the embedded recipe it was not better (docs/model_card_lite.md), so ``lite``
    does not use it.
    """

    def __init__(self, in_channels: int, hidden_dim: int = 128, num_joints: int = NUM_JOINTS,
                 gau_s: int = 64, presence: bool = False, local_channels: int | None = None):
        if local_channels is None:
            from handvis.models.joint_tokens import TAP_CHANNELS

            local_channels = TAP_CHANNELS
        if not 0 < local_channels < in_channels:
            raise ValueError(f"local_channels must be in (0, {in_channels}), got {local_channels}")
        super().__init__(in_channels, hidden_dim, num_joints, gau_s, presence)
        self.local_channels = local_channels

    def forward_outputs(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        if feat.ndim != 4 or feat.shape[-1] != 1:
            raise ValueError(f"JointTokenHead needs (B, C, J, 1) joint tokens, got {tuple(feat.shape)}")
        local, rest = feat[:, :self.local_channels].float(), feat[:, self.local_channels:]
        local = (local - local.mean(2, keepdim=True)) / (local.std(2, keepdim=True) + 1e-3)
        return super().forward_outputs(torch.cat([local.to(feat.dtype), rest], 1))


class HeadEnsemble(_Head):
    """Several independently trained heads on one backbone pass: their logits averaged.

    The heads of one recipe trained from different seeds disagree on real hands about as much
    as two different recipes do (the renders cannot pin down what a head reads on a photo);
    averaging them removes that seed noise at the cost of one extra head pass each (0.4 ms,
    against 20-30 ms for the landmark network).  The logits are averaged (the geometric mean
    of the members' odds), so the ensemble gives logits like any head, for the visibility and
    the presence outputs alike.  Built by :func:`build_head` when the model config asks for
    ``members`` > 1; assembled from trained seeds by :mod:`handvis.models.ensemble`.
    """

    def __init__(self, members: list[_Head]):
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 heads, got {len(members)}")
        kinds = {(type(m), m.presence) for m in members}
        if len(kinds) != 1:
            raise ValueError(f"the heads of an ensemble must be of one kind, got {sorted(str(k) for k in kinds)}")
        self.members = nn.ModuleList(members)
        self.presence = members[0].presence

    def forward_outputs(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        outs = [m.forward_outputs(feat) for m in self.members]
        return {k: torch.stack([o[k] for o in outs]).mean(0) for k in outs[0]}


HEADS: dict[str, type[_Head]] = {"gau": VisibilityHead, "no_gau": NoGAUHead, "kim": KimHead,
                                 "joint": JointTokenHead, "joint_relative": HandRelativeJointTokenHead}


def build_head(kind: str, in_channels: int, hidden_dim: int = 256, presence: bool = False,
               members: int = 1) -> _Head:
    """Build a head by name (a key of :data:`HEADS`); ``members`` > 1 builds a :class:`HeadEnsemble` of them."""
    try:
        cls = HEADS[kind]
    except KeyError:
        raise ValueError(f"unknown head {kind!r}; choose one of {sorted(HEADS)}") from None
    if members > 1:
        return HeadEnsemble([cls(in_channels=in_channels, hidden_dim=hidden_dim, presence=presence)
                             for _ in range(members)])
    return cls(in_channels=in_channels, hidden_dim=hidden_dim, presence=presence)
