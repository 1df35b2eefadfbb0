"""Which joints does the hand itself hide? Orthographic ray casting through a hand volume.

The hand is approximated by capsules along the finger bones (and the thumb's metacarpal)
plus a palm slab, four triangles fanned from the wrist to the thumb base and the four
knuckles.  A joint is hidden when, at the joint's own pixel, some part of that volume that
does not touch the joint lies nearer to the camera than the joint's front surface.
Orthographic rays suffice inside a hand crop (the hand is far from the camera compared
with its depth range).  Everything is batched torch, so it runs inside a backbone, on any
device and through ``torch.export``.

Points are ``(B, 21, 3)``: x, y in any pixel-like unit, z in the same unit, larger = farther
(MediaPipe's landmark convention).  All outputs are in units of the hand's scale
``s = |P[9] - P[0]|`` (wrist to middle knuckle), so they do not depend on the crop size.

With the renderer's true joints these margins separate self-occluded from visible joints
well; with a landmark network's predicted joints they are only as good as its landmarks
(see the model card), which is why they feed a learned head rather than a threshold.
"""
from __future__ import annotations

import torch

# Finger bones (parent, child) in OpenPose order, with the thumb's metacarpal (0, 1).
BONES: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3), (3, 4), (5, 6), (6, 7), (7, 8), (9, 10), (10, 11), (11, 12),
    (13, 14), (14, 15), (15, 16), (17, 18), (18, 19), (19, 20))
PALM_TRIANGLES: tuple[tuple[int, int, int], ...] = ((0, 1, 5), (0, 5, 9), (0, 9, 13), (0, 13, 17))
THUMB = (1, 2, 3, 4)
# Radii as fractions of the hand scale s (a finger is about 1.7 cm thick, wrist to middle
# knuckle about 9 cm); the thumb is thicker, the palm slab's half-thickness larger still.
FINGER_RADIUS = 0.10
THUMB_RADIUS = 0.12
PALM_HALF_THICKNESS = 0.14
OUTSIDE = -1.0  # margin reported where nothing covers the joint's pixel
NUM_FEATURES = 5


def hand_scale(points: torch.Tensor) -> torch.Tensor:
    """(B, 21, 3) -> (B,) wrist to middle-knuckle distance, floored so it never divides by 0."""
    return (points[:, 9] - points[:, 0]).norm(dim=-1).clamp_min(1e-3)


def _joint_radius(device, dtype) -> torch.Tensor:
    r = torch.full((21,), FINGER_RADIUS, device=device, dtype=dtype)
    r[list(THUMB)] = THUMB_RADIUS
    return r


def capsule_margins(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Cover by the finger capsules: (B, 21, 3) -> (margin (B, 21), coverage (B, 21)).

    margin: the largest depth by which a capsule's front surface lies in front of the joint's
    front point, over the capsules whose 2D outline contains the joint's pixel; for a capsule
    that does not cover the pixel, OUTSIDE minus the 2D distance to its outline (capsules
    that touch the joint are ignored).  coverage: how deep inside that
    capsule's outline the pixel is, 1 on its axis, 0 on its rim.
    """
    s = hand_scale(points)[:, None, None]                       # (B, 1, 1)
    p = points / s                                              # scale-free
    a_idx = torch.tensor([b[0] for b in BONES], device=p.device)
    b_idx = torch.tensor([b[1] for b in BONES], device=p.device)
    A, Bq = p[:, a_idx], p[:, b_idx]                            # (B, K, 3)
    radius = torch.where(torch.isin(b_idx, torch.tensor(THUMB, device=p.device)),
                         torch.tensor(THUMB_RADIUS, dtype=p.dtype, device=p.device),
                         torch.tensor(FINGER_RADIUS, dtype=p.dtype, device=p.device))  # (K,)
    d = (Bq - A)[..., :2]                                       # (B, K, 2)
    q = p[:, :, None, :2] - A[:, None, :, :2]                   # (B, J, K, 2)
    t = ((q * d[:, None]).sum(-1) / (d * d).sum(-1).clamp_min(1e-9)[:, None]).clamp(0, 1)  # (B, J, K)
    dist = (q - t[..., None] * d[:, None]).norm(dim=-1)         # 2D distance to the bone axis
    z_axis = A[:, None, :, 2] + t * (Bq[:, None, :, 2] - A[:, None, :, 2])
    inside = dist < radius
    front = z_axis - (radius ** 2 - dist ** 2).clamp_min(0).sqrt()
    joint_front = p[..., 2] - _joint_radius(p.device, p.dtype)  # (B, J)
    margin = joint_front[..., None] - front
    touches = (a_idx[None, :] == torch.arange(21, device=p.device)[:, None]) | \
              (b_idx[None, :] == torch.arange(21, device=p.device)[:, None])  # (J, K)
    # Outside a capsule's outline the margin falls off with the distance to it, so that
    # "just beside a nearer finger" (where small landmark errors hide joints) still counts.
    margin = torch.where(inside, margin, OUTSIDE - (dist - radius))
    margin = torch.where(touches[None], torch.full_like(margin, 2 * OUTSIDE), margin).amax(-1)
    cover = torch.where(inside & ~touches[None], 1 - dist / radius, torch.zeros_like(dist)).amax(-1)
    return margin, cover


def palm_margins(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Cover by the palm slab: (B, 21, 3) -> (margin (B, 21), inside (B, 21)).

    margin as in :func:`capsule_margins` (outside a triangle: OUTSIDE plus 3 x its smallest
    barycentric coordinate; triangles with the joint as a corner are ignored);
    inside: the smallest barycentric coordinate of the joint's pixel in the covering
    triangle (> 0 inside; 0 where no triangle covers it).
    """
    p = points / hand_scale(points)[:, None, None]
    xy, z = p[..., :2], p[..., 2]
    joint_front = z - _joint_radius(p.device, p.dtype)
    best = torch.full_like(z, 3 * OUTSIDE)
    best_in = torch.zeros_like(z)
    joints = torch.arange(21, device=p.device)
    for i, j, k in PALM_TRIANGLES:
        v0, v1, v2 = p[:, i], p[:, j], p[:, k]                 # (B, 3)
        e1, e2 = (v1 - v0)[:, :2], (v2 - v0)[:, :2]
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        det = torch.where(det.abs() < 1e-9, torch.full_like(det, 1e-9), det)[:, None]
        w = xy - v0[:, None, :2]                               # (B, J, 2)
        l1 = (w[..., 0] * e2[:, None, 1] - w[..., 1] * e2[:, None, 0]) / det
        l2 = (e1[:, None, 0] * w[..., 1] - e1[:, None, 1] * w[..., 0]) / det
        l0 = 1 - l1 - l2
        inside = torch.minimum(torch.minimum(l0, l1), l2)
        z_palm = l0 * v0[:, None, 2] + l1 * v1[:, None, 2] + l2 * v2[:, None, 2]
        margin = joint_front - (z_palm - PALM_HALF_THICKNESS)
        corner = (joints == i) | (joints == j) | (joints == k)
        margin = torch.where(inside > 0, margin, OUTSIDE + 3 * inside)  # falls off outside the outline
        margin = torch.where(corner[None], torch.full_like(margin, 2 * OUTSIDE), margin)
        take = margin > best
        best = torch.where(take, margin, best)
        best_in = torch.where(take, inside.clamp_min(0), best_in)
    return best, best_in


def palm_facing(points: torch.Tensor) -> torch.Tensor:
    """(B, 21, 3) -> (B,) z of the palm's unit normal for a right hand: < 0 palm towards the camera.

    Crops of left hands are mirrored upstream, so every hand reaching here looks right.
    """
    n = torch.linalg.cross(points[:, 5] - points[:, 0], points[:, 17] - points[:, 0], dim=-1)
    return n[:, 2] / n.norm(dim=-1).clamp_min(1e-9)


def occlusion_features(points: torch.Tensor) -> torch.Tensor:
    """(B, 21, 3) -> (B, 21, NUM_FEATURES) self-occlusion evidence per joint.

    Columns: capsule margin, capsule coverage, palm margin, palm inside, and the joint's depth
    relative to the hand's mean depth (all in hand-scale units, clipped to [-3, 3]).
    """
    caps, cover = capsule_margins(points)
    palm, inside = palm_margins(points)
    rel = (points[..., 2] - points[..., 2].mean(1, keepdim=True)) / hand_scale(points)[:, None]
    return torch.stack([caps, cover, palm, inside, rel], -1).clamp(-3, 3)


def hidden_score(points: torch.Tensor, sharpness: float = 8.0) -> torch.Tensor:
    """(B, 21, 3) -> (B, 21) in (0, 1): a soft "hidden by the hand" from the larger margin."""
    caps, _ = capsule_margins(points)
    palm, _ = palm_margins(points)
    return torch.sigmoid(sharpness * torch.maximum(caps, palm))


__all__ = ["capsule_margins", "palm_margins", "palm_facing", "occlusion_features", "hidden_score", "hand_scale",
           "NUM_FEATURES"]
