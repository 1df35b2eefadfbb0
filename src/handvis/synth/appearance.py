"""Random appearance: skin tones, object colours and patterns, textured backgrounds, key lights.

Every function draws from the generator it is given, in a fixed order, so a seed fixes the look.
"""
from __future__ import annotations

import cv2
import numpy as np

from handvis.synth.primitives import Lighting, Material

__all__ = ["random_skin", "random_color", "object_material", "random_background", "random_light"]

# Skin albedos (linear-ish RGB in [0,1]) from very light to very dark.
_SKIN_ANCHORS = np.array([
    [0.96, 0.80, 0.71], [0.92, 0.72, 0.60], [0.84, 0.62, 0.48], [0.74, 0.52, 0.38],
    [0.60, 0.40, 0.28], [0.46, 0.30, 0.20], [0.34, 0.21, 0.14],
])


def random_skin(rng: np.random.Generator) -> np.ndarray:
    """(3, 3): back-of-hand skin, palm skin and nail colours."""
    x = rng.uniform(0, len(_SKIN_ANCHORS) - 1)
    i = int(x)
    j = min(i + 1, len(_SKIN_ANCHORS) - 1)
    skin = _SKIN_ANCHORS[i] * (1 - (x - i)) + _SKIN_ANCHORS[j] * (x - i)
    skin = np.clip(skin * rng.uniform(0.92, 1.05) + rng.normal(0, 0.015, 3), 0.05, 1.0)
    palm = np.clip(skin + (np.array([1.0, 0.78, 0.70]) - skin) * 0.35, 0, 1)
    nail = np.clip(skin * 0.55 + np.array([0.92, 0.78, 0.76]) * 0.45, 0, 1)
    return np.stack([skin, palm, nail])


def random_color(rng: np.random.Generator) -> np.ndarray:
    """A random RGB colour (3,) in [0, 1], not too grey and not too dark (drawn in HSV)."""
    hsv = np.uint8([[[rng.integers(0, 180), rng.integers(30, 255), rng.integers(40, 255)]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(float) / 255.0


def object_material(rng: np.random.Generator, part: int) -> Material:
    """A plain, checkered or striped material with part id ``part`` for an object."""
    pattern = int(rng.choice(3, p=[0.6, 0.2, 0.2]))
    return Material(random_color(rng), part, random_color(rng), pattern, float(rng.uniform(0.008, 0.03)),
                    spec=float(rng.uniform(0.1, 0.5)), shininess=float(rng.uniform(20, 60)))


def _background_layer(rng: np.random.Generator, kind: str, height: int, width: int) -> np.ndarray:
    """One background layer (H, W, 3) float32 of the given kind."""
    c1, c2 = random_color(rng), random_color(rng)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    ang = rng.uniform(0, np.pi)
    along = (xx * np.cos(ang) + yy * np.sin(ang)) / max(height, width)
    if kind == "gradient":
        w = np.clip(along - along.min(), 0, None)
        w = (w / max(w.max(), 1e-6))[..., None]
    elif kind == "noise":
        w = np.zeros((height, width), np.float32)
        for octave, amp in ((4, 0.5), (12, 0.3), (40, 0.2)):
            small = rng.random((octave, octave)).astype(np.float32)
            w += amp * cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
        w = np.clip(w, 0, 1)[..., None]
    elif kind == "stripes":
        freq = rng.uniform(3, 25)
        w = (0.5 + 0.5 * np.sin(along * freq * 2 * np.pi))[..., None]
        if rng.random() < 0.5:
            w = (w > 0.5).astype(np.float32)
    elif kind == "checker":
        cell = rng.uniform(4, 24) / max(height, width)
        ortho = (-xx * np.sin(ang) + yy * np.cos(ang)) / max(height, width)
        w = ((np.floor(along / cell) + np.floor(ortho / cell)) % 2)[..., None].astype(np.float32)
    else:  # blobs
        img = np.empty((height, width, 3), np.float32)
        img[:] = c1
        for _ in range(int(rng.integers(3, 12))):
            centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            rad = int(rng.integers(max(height, width) // 20, max(height, width) // 4))
            cv2.circle(img, centre, rad, random_color(rng).tolist(), -1)
        return cv2.GaussianBlur(img, (0, 0), rng.uniform(2, 12))
    return (c1 * (1 - w) + c2 * w).astype(np.float32)


_BACKGROUND_KINDS = ("gradient", "noise", "stripes", "checker", "blobs")


def random_background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A textured background (H, W, 3) float32 in [0, 1]: noise, gradient, stripes, checker, blobs.

    Drawn at half resolution and upsampled (backgrounds are smooth; this halves the cost).
    """
    full_h, full_w = height, width
    height, width = max(16, (height + 1) // 2), max(16, (width + 1) // 2)
    kinds = _BACKGROUND_KINDS
    bg = _background_layer(rng, kinds[int(rng.integers(len(kinds)))], height, width)
    if rng.random() < 0.5:
        bg = bg * (1 - 0.4) + _background_layer(rng, kinds[int(rng.integers(len(kinds)))], height, width) * 0.4
    if rng.random() < 0.4:
        bg = cv2.GaussianBlur(bg, (0, 0), rng.uniform(0.5, 1.5))
    bg = np.clip(bg * rng.uniform(0.6, 1.1), 0, 1).astype(np.float32)
    if (bg.shape[0], bg.shape[1]) != (full_h, full_w):
        bg = cv2.resize(bg, (full_w, full_h), interpolation=cv2.INTER_LINEAR)
    return bg


def random_light(rng: np.random.Generator) -> Lighting:
    """A key light from the camera's side of the scene, slightly tinted."""
    direction = np.array([rng.uniform(-1, 1), rng.uniform(-1, 0.4), -rng.uniform(0.35, 1.3)])
    tint = np.clip(1.0 + rng.normal(0, 0.05, 3), 0.85, 1.1)
    return Lighting(direction, tint, ambient=float(rng.uniform(0.22, 0.42)), diffuse=float(rng.uniform(0.6, 0.9)))
