"""ViT-H/16 image encoders of WiLoR (with its 18 MANO tokens) and HaMeR (plain).

Both are the ViTPose-H layout the two hand models were trained with:
input exactly (B, 3, 256, 192), 16x16 patches on a 16x12 grid, 32 pre-norm
blocks of width 1280 with 16 heads, LayerNorm eps 1e-6, and a final
``last_norm``. The output feature map is ``img_feat (B, C, 16, 12)`` made of
the patch tokens after ``last_norm``.

Details that matter for loading the published weights (and that differ from
timm's ViT):

* the patch embedding is ``Conv2d(k=16, s=16, padding=2)``; on 256x192 the
  padding still yields a 16x12 grid, but shifts every patch by 2 pixels;
* ``pos_embed`` has a slot for a class token that is never used: each patch
  gets ``pos_embed[:, 1:] + pos_embed[:, :1]``; there is no interpolation;
* WiLoR prepends 18 input-independent tokens (16 pose, 1 shape, 1 camera,
  embedded from its MANO mean parameters) *without* position embedding, so
  210 tokens take part in attention. Dropping them changes the patch features.

Parameter and buffer names follow the published state dicts exactly.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn as nn
import torch.nn.functional as F

from handvis.errors import ShapeError

AttentionImpl = Literal["sdpa", "math"]

NUM_POSE_TOKENS = 16   # global orientation + 15 MANO joints, 6D each
POSE_REP_DIM = 6
NUM_BETAS = 10
CAM_DIM = 3
NUM_MANO_TOKENS = NUM_POSE_TOKENS + 2


@dataclass
class ViTConfig:
    """Size of the encoder. Defaults are ViT-H/16 as in WiLoR and HaMeR."""

    img_size: tuple[int, int] = (256, 192)
    patch_size: int = 16
    patch_padding: int = 2
    embed_dim: int = 1280
    depth: int = 32
    num_heads: int = 16
    mlp_ratio: float = 4.0
    drop_path_rate: float = 0.55
    ln_eps: float = 1e-6
    mano_tokens: bool = False          # True for WiLoR
    attention: AttentionImpl = "sdpa"  # "math" = explicit softmax, as the original code

    @property
    def grid(self) -> tuple[int, int]:
        h, w = self.img_size
        p, pad = self.patch_size, self.patch_padding
        return ((h + 2 * pad - p) // p + 1, (w + 2 * pad - p) // p + 1)


class DropPath(nn.Module):
    """Stochastic depth: drop a residual branch per sample, in train mode only."""

    def __init__(self, p: float):
        super().__init__()
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.p == 0.0 or not self.training:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask / keep

    def extra_repr(self) -> str:
        return f"p={self.p:.4f}"


class PatchEmbed(nn.Module):
    def __init__(self, cfg: ViTConfig):
        super().__init__()
        self.proj = nn.Conv2d(3, cfg.embed_dim, kernel_size=cfg.patch_size, stride=cfg.patch_size,
                              padding=cfg.patch_padding)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, h*w, C), row-major over the grid."""
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int, impl: AttentionImpl = "sdpa"):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"embed_dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.scale = self.head_dim ** -0.5
        self.impl: AttentionImpl = impl
        self.qkv = nn.Linear(dim, 3 * dim, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        if self.impl == "sdpa":
            out = F.scaled_dot_product_attention(q, k, v, scale=self.scale)
        else:
            attn = ((q * self.scale) @ k.transpose(-2, -1)).softmax(dim=-1)
            out = attn @ v
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()  # exact (erf) GELU
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(norm1 x), then x + mlp(norm2 x)."""

    def __init__(self, cfg: ViTConfig, drop_path: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.embed_dim, eps=cfg.ln_eps)
        self.attn = Attention(cfg.embed_dim, cfg.num_heads, cfg.attention)
        self.drop_path = DropPath(drop_path) if drop_path > 0 else nn.Identity()
        self.norm2 = nn.LayerNorm(cfg.embed_dim, eps=cfg.ln_eps)
        self.mlp = Mlp(cfg.embed_dim, int(cfg.embed_dim * cfg.mlp_ratio))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.drop_path(self.attn(self.norm1(x)))
        return x + self.drop_path(self.mlp(self.norm2(x)))


def rot6d_to_rotmat(x: torch.Tensor) -> torch.Tensor:
    """6D rotation (Zhou et al. 2019) to rotation matrix: (..., 6) -> (..., 3, 3).

    The 6 numbers are read as two 3-vectors (a1 = x[0:3], a2 = x[3:6]), which
    become the first two *columns* after Gram-Schmidt; the third is their cross
    product. This is the convention WiLoR's decoder was trained with.
    """
    a = x.reshape(*x.shape[:-1], 2, 3)
    b1 = F.normalize(a[..., 0, :], dim=-1)
    a2 = a[..., 1, :]
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)


class ViT(nn.Module):
    """ViTPose-style encoder; with ``cfg.mano_tokens`` it is WiLoR's encoder.

    ``forward(x (B,3,256,192)) -> img_feat (B, C, 16, 12)``.
    ``forward_mano(x)`` (WiLoR only) also returns the MANO decoder outputs.
    """

    def __init__(self, cfg: ViTConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ViTConfig()
        C = cfg.embed_dim
        gh, gw = cfg.grid
        self.patch_embed = PatchEmbed(cfg)
        # One extra slot: the pretraining (ViTPose/MAE) had a class token.
        self.pos_embed = nn.Parameter(torch.zeros(1, gh * gw + 1, C))
        if cfg.mano_tokens:
            # Filled from the checkpoint or mano_mean_params.npz (keys pose, shape, cam).
            self.register_buffer("init_hand_pose", torch.zeros(1, NUM_POSE_TOKENS * POSE_REP_DIM))
            self.register_buffer("init_betas", torch.zeros(1, NUM_BETAS))
            self.register_buffer("init_cam", torch.zeros(1, CAM_DIM))
            self.pose_emb = nn.Linear(POSE_REP_DIM, C)
            self.shape_emb = nn.Linear(NUM_BETAS, C)
            self.cam_emb = nn.Linear(CAM_DIM, C)
            self.decpose = nn.Linear(C, POSE_REP_DIM)
            self.decshape = nn.Linear(C, NUM_BETAS)
            self.deccam = nn.Linear(C, CAM_DIM)
        if cfg.depth > 1:
            rates = [cfg.drop_path_rate * i / (cfg.depth - 1) for i in range(cfg.depth)]
        else:
            rates = [0.0] * cfg.depth
        self.blocks = nn.ModuleList(Block(cfg, r) for r in rates)
        self.last_norm = nn.LayerNorm(C, eps=cfg.ln_eps)
        if not self.pos_embed.is_meta:
            nn.init.trunc_normal_(self.pos_embed, std=0.02)

    @property
    def feat_dim(self) -> int:
        return self.cfg.embed_dim

    @property
    def num_extra_tokens(self) -> int:
        return NUM_MANO_TOKENS if self.cfg.mano_tokens else 0

    def set_attention(self, impl: AttentionImpl) -> None:
        """Switch every block between SDPA and the explicit-softmax path."""
        if impl not in ("sdpa", "math"):
            raise ValueError(f"attention must be 'sdpa' or 'math', got {impl!r}")
        self.cfg.attention = impl
        for blk in self.blocks:
            blk.attn.impl = impl

    def _mano_tokens(self, batch: int) -> torch.Tensor:
        """The 18 prepended tokens (B, 18, C): 16 pose, then shape, then camera."""
        pose = self.pose_emb(self.init_hand_pose.reshape(1, NUM_POSE_TOKENS, POSE_REP_DIM))
        shape = self.shape_emb(self.init_betas).unsqueeze(1)
        cam = self.cam_emb(self.init_cam).unsqueeze(1)
        return torch.cat([pose, shape, cam], dim=1).expand(batch, -1, -1)

    def tokens(self, x: torch.Tensor) -> torch.Tensor:
        """All output tokens after ``last_norm``: (B, extra + h*w, C)."""
        H, W = self.cfg.img_size
        if x.ndim != 4 or tuple(x.shape[1:]) != (3, H, W):
            raise ShapeError(f"the ViT needs input (B, 3, {H}, {W}), got {tuple(x.shape)} "
                             "(its position embedding is not interpolated)")
        t = self.patch_embed(x)
        t = t + self.pos_embed[:, 1:] + self.pos_embed[:, :1]
        if self.cfg.mano_tokens:
            t = torch.cat([self._mano_tokens(x.shape[0]).to(t.dtype), t], dim=1)
        for blk in self.blocks:
            t = blk(t)
        return self.last_norm(t)

    def _img_feat(self, t: torch.Tensor) -> torch.Tensor:
        gh, gw = self.cfg.grid
        patches = t[:, self.num_extra_tokens:]
        return patches.reshape(t.shape[0], gh, gw, -1).permute(0, 3, 1, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, 256, 192) -> img_feat (B, C, 16, 12)."""
        return self._img_feat(self.tokens(x))

    def forward_mano(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """WiLoR's encoder outputs.

        Returns ``img_feat (B,C,16,12)``, ``hand_pose_6d (B,96)``,
        ``global_orient (B,1,3,3)``, ``hand_pose (B,15,3,3)``, ``betas (B,10)``
        and ``cam (B,3)``; each decoder output is added to its ``init_*`` mean.
        """
        if not self.cfg.mano_tokens:
            raise RuntimeError("forward_mano needs the WiLoR encoder (mano_tokens=True)")
        t = self.tokens(x)
        B = t.shape[0]
        pose_6d = self.decpose(t[:, :NUM_POSE_TOKENS]).reshape(B, -1) + self.init_hand_pose
        betas = self.decshape(t[:, NUM_POSE_TOKENS]) + self.init_betas
        cam = self.deccam(t[:, NUM_POSE_TOKENS + 1]) + self.init_cam
        rotmat = rot6d_to_rotmat(pose_6d.reshape(B, NUM_POSE_TOKENS, POSE_REP_DIM))
        return {
            "img_feat": self._img_feat(t),
            "hand_pose_6d": pose_6d,
            "global_orient": rotmat[:, :1],
            "hand_pose": rotmat[:, 1:],
            "betas": betas,
            "cam": cam,
        }


def wilor_vit(**overrides) -> ViT:
    """WiLoR's ViT-H/16 with the 18 MANO tokens (630,964,499 parameters)."""
    return ViT(ViTConfig(mano_tokens=True, **overrides))


def hamer_vit(**overrides) -> ViT:
    """HaMeR's plain ViT-H/16 (630,912,000 parameters)."""
    return ViT(ViTConfig(mano_tokens=False, **overrides))
