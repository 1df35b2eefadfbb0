"""The "photo" look: what separates a shaded mannequin from a photographed hand.

A plain render is a smooth, evenly lit capsule hand on a procedural background, saved once
as a high-quality JPEG.  A landmark network's local features (what the embedded model reads
at every joint) tell the two apart almost perfectly (``benchmarks/render_gap.py``), so a
head trained on plain renders learns cues that real photos do not have.  This module adds,
in this order:

1. clutter in the background: boxes, ellipses, edges, skin-coloured shapes, some out of focus;
2. skin texture: a multi-octave albedo variation and a fine speckle on hand pixels;
3. ambient occlusion from the depth buffer: crevices (between touching fingers, under a
   curled finger, where an object meets the hand) are darker, as in any photo, and this is
   an occlusion cue the plain look never shows;
4. camera effects on the finished uint8 image: white balance, vignetting, motion blur,
   a loss of resolution and JPEG compression at a random quality, each with its own
   probability.

The "small" look is the photo look of a hand photographed from far away: the finished image
always loses 3-12x of its resolution (a hand of median 116 px in a 256 px render is then seen
at about 10-40 px, the size of most COCO-WholeBody hands), is compressed at that size, as a
photo's small hand is, and is scaled back up, as a crop of it would be.  The photo look's
renders leave 24 px and up (docs/model_card_lite.md says what training on the small look did).

All draws come from the generator given, so a seed fixes the look.  The plain look never
calls this module, so its renders stay bit for bit what they were.
"""
from __future__ import annotations

import cv2
import numpy as np

from handvis.synth.hand_model import HAND_PART_MAX

__all__ = ["LOOKS", "clutter", "skin_texture", "ambient_occlusion", "camera_effects"]

LOOKS = ("plain", "photo", "small")


def _smooth_noise(rng: np.random.Generator, height: int, width: int, cells: int) -> np.ndarray:
    """(H, W) float32 noise in about [-1, 1], smooth over ``cells`` cells across the image."""
    small = rng.standard_normal((cells, cells)).astype(np.float32)
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)


def clutter(background: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """background (H, W, 3) float in [0, 1] -> a copy with things in it: shaded boxes, ellipses,
    edges and skin-coloured shapes (the body, another hand), some out of focus.

    Real hands are photographed in front of bodies, furniture and clutter; an empty gradient
    teaches a network that anything textured near a joint is the hand.
    """
    from handvis.synth.appearance import random_color, random_skin

    h, w = background.shape[:2]
    out = background.copy()
    for _ in range(int(rng.integers(2, 9))):
        mask = np.zeros((h, w), np.uint8)
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        size = int(rng.integers(max(4, min(h, w) // 12), max(5, min(h, w) // 2)))
        kind = rng.random()
        if kind < 0.4:
            box = cv2.boxPoints(((cx, cy), (size, size * rng.uniform(0.3, 1.5)), rng.uniform(0, 180)))
            cv2.fillConvexPoly(mask, box.astype(np.int32), 1)
        elif kind < 0.75:
            cv2.ellipse(mask, (cx, cy), (size // 2, max(1, int(size * rng.uniform(0.2, 0.7)))),
                        float(rng.uniform(0, 180)), 0, 360, 1, -1)
        else:
            p2 = (int(cx + size * np.cos(a := rng.uniform(0, np.pi))), int(cy + size * np.sin(a)))
            cv2.line(mask, (cx, cy), p2, 1, int(rng.integers(1, max(2, size // 6))))
        colour = random_skin(rng)[0] if rng.random() < 0.3 else random_color(rng)
        shade = 0.75 + 0.5 * np.clip(0.5 + 0.5 * _smooth_noise(rng, h, w, 3), 0, 1)
        layer = np.clip(colour[None, None] * shade[..., None], 0, 1).astype(np.float32)
        m = mask.astype(np.float32)
        if rng.random() < 0.5:  # out of focus
            sigma = float(rng.uniform(1, 6))
            m = cv2.GaussianBlur(m, (0, 0), sigma)
            layer = cv2.GaussianBlur(layer, (0, 0), sigma)
        out = out * (1 - m[..., None]) + layer * m[..., None]
    return out.astype(np.float32)


def skin_texture(rgb: np.ndarray, part: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """rgb (H, W, 3) float in [0, 1] -> a copy whose hand pixels carry blotches and speckle."""
    hand = (part > 0) & (part <= HAND_PART_MAX)
    if not hand.any():
        return rgb
    h, w = part.shape
    blotch = 0.5 * _smooth_noise(rng, h, w, 6) + 0.35 * _smooth_noise(rng, h, w, 18)
    speckle = rng.standard_normal((h, w)).astype(np.float32)
    speckle = cv2.GaussianBlur(speckle, (0, 0), 0.6)
    gain = 1.0 + float(rng.uniform(0.06, 0.15)) * blotch + float(rng.uniform(0.02, 0.06)) * speckle
    # redder where the skin is darker, as blood shows through thin skin
    tint = np.array([1.0, 0.97, 0.96], np.float32) ** (-blotch[..., None] * 0.8)
    out = rgb.copy()
    out[hand] = np.clip(rgb[hand] * (gain[hand, None] * tint[hand]), 0.0, 1.0)
    return out


def ambient_occlusion(rgb: np.ndarray, depth: np.ndarray, part: np.ndarray, focal_px: float,
                      rng: np.random.Generator) -> np.ndarray:
    """Darken foreground pixels whose neighbourhood lies nearer to the camera (screen-space AO).

    depth (H, W) metres, inf = background (which never occludes).  The neighbourhood is about
    1.5 cm at the hand's depth, a finger's width.
    """
    fg = part > 0
    if not fg.any():
        return rgb
    z = depth[fg]
    z_hand = float(np.median(z))
    radius_px = max(1.0, focal_px * 0.015 / max(z_hand, 1e-3))
    # The neighbourhood's mean depth over foreground pixels only (normalised convolution): the
    # background is at infinity and must neither darken silhouettes nor hide the gap between fingers.
    w = fg.astype(np.float32)
    filled = np.where(fg, depth, 0.0).astype(np.float32)
    near = cv2.GaussianBlur(filled, (0, 0), radius_px) / np.maximum(cv2.GaussianBlur(w, (0, 0), radius_px), 1e-6)
    deeper = filled - near
    # full shade 2 cm below the surroundings; a surface far behind (the forearm behind a fist)
    # is lit like any other, so the shade fades out beyond 3-6 cm
    occlusion = np.clip(deeper / 0.02, 0.0, 1.0) * np.clip((0.06 - deeper) / 0.03, 0.0, 1.0)
    strength = float(rng.uniform(0.3, 0.55))
    out = rgb.copy()
    out[fg] = rgb[fg] * (1.0 - strength * occlusion[fg])[:, None]
    return out


def _motion_kernel(rng: np.random.Generator) -> np.ndarray:
    length = int(rng.integers(3, 9))
    k = np.zeros((length, length), np.float32)
    k[length // 2] = 1.0 / length
    rot = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), float(rng.uniform(0, 180)), 1.0)
    k = cv2.warpAffine(k, rot, (length, length))
    return k / max(float(k.sum()), 1e-6)


def camera_effects(image: np.ndarray, rng: np.random.Generator, far_away: bool = False) -> np.ndarray:
    """uint8 RGB (H, W, 3) -> the same image as a consumer camera might have delivered it.

    far_away: the "small" look: always 3-12x less resolution, compressed
    at that size, then scaled back up."""
    h, w = image.shape[:2]
    x = image.astype(np.float32)
    x *= np.clip(1.0 + rng.normal(0, 0.06, 3), 0.85, 1.15).astype(np.float32)     # white balance
    if rng.random() < 0.3:                                                          # vignetting
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (0.5 * (w * w + h * h))
        x *= (1.0 - float(rng.uniform(0.1, 0.35)) * r2)[..., None]
    if rng.random() < 0.15:                                                         # hand or camera moved
        x = cv2.filter2D(x, -1, _motion_kernel(rng))
    out = np.clip(x + 0.5, 0, 255).astype(np.uint8)
    if far_away:
        return _far_away(out, rng)
    if rng.random() < 0.5:                                                          # a small, upscaled hand
        f = float(rng.uniform(1.5, 5.0))
        small = cv2.resize(out, (max(8, int(w / f)), max(8, int(h / f))), interpolation=cv2.INTER_AREA)
        out = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    if rng.random() < 0.6:                                                          # compressed once more
        quality = int(rng.integers(35, 90))
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out


def _far_away(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The image at 3-12x less resolution, JPEG-compressed at that size, scaled back up."""
    h, w = image.shape[:2]
    f = float(np.exp(rng.uniform(np.log(3.0), np.log(12.0))))       # log-uniform: as many 3-6x as 6-12x losses
    small = cv2.resize(image, (max(8, round(w / f)), max(8, round(h / f))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", small[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(50, 93))])
    if ok:
        small = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
    return np.ascontiguousarray(cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR))
