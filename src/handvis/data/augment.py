"""Training augmentation: box jitter before the crop, then image operations on the crop.

The operations, order and parameters are those of the published Hand Visibility
Detector recipe (HInt and COCO presets):

- before the crop: box jitter, ``cx, cy += U(-0.1, 0.1) * side`` and
  ``side *= U(0.85, 1.15)`` with ``side = max(w, h)`` (the box keeps its aspect;
  the crop only looks at its longer side);
- on the uint8 RGB crop, after left hands were mirrored, in this fixed order:
  1. color jitter (always): brightness ``x * b``, then contrast
     ``(x - mean) * c + mean`` with ``mean`` the scalar mean of the whole patch;
     ``b, c ~ U(0.8, 1.2)``; clipped and truncated to uint8;
  2. HSV (p 1.0), an Ultralytics-style lookup table: hue ``(x + r_h * 180) mod 180``,
     saturation ``x * (1 + r_s)``, value ``x * (1 + r_v)``, ``r ~ U(-1, 1) * gain``;
  3. grayscale (p 0.1 HInt, 0.2 COCO);
  4. Gaussian blur (p 0.3, kernel in {3, 5, 7}, sigma ~ U(0.1, 2));
  5. affine: rotation ``U(-30, 30)`` degrees and scale ``U(0.8, 1.2)`` about the
     centre, bilinear, zero border;
  6. horizontal flip (p 0.5), labels unchanged.

The flip keeps the reference default although, after left hands were mirrored
into right hands, it shows the model left-looking hands during training only
(reference quirk 5); set ``hflip_p=0`` to train on right-looking hands only.

Randomness: every draw comes from an explicit ``numpy.random.Generator`` made by
``rng_for(seed, epoch, index)``, so a sample's augmentation depends only on those
three numbers, never on the number of loader workers or the order samples are read.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation parameters; ``AugmentConfig.hint()``, ``.coco()`` and ``.none()`` are the presets."""

    enabled: bool = True
    # box jitter (before the crop)
    bbox_shift: float = 0.1
    bbox_scale: tuple[float, float] = (0.85, 1.15)
    # 1. color jitter
    color_jitter_p: float = 1.0
    brightness: tuple[float, float] = (0.8, 1.2)
    contrast: tuple[float, float] = (0.8, 1.2)
    # 2. hsv
    hsv_p: float = 1.0
    hsv_h: float = 0.5
    hsv_s: float = 0.7
    hsv_v: float = 0.5
    # 3. grayscale
    grayscale_p: float = 0.1
    # 4. gaussian blur
    blur_p: float = 0.3
    blur_kernels: tuple[int, ...] = (3, 5, 7)
    blur_sigma: tuple[float, float] = (0.1, 2.0)
    # 5. affine
    affine_p: float = 1.0
    rotation_deg: float = 30.0
    scale: tuple[float, float] = (0.8, 1.2)
    # 6. horizontal flip
    hflip_p: float = 0.5

    @classmethod
    def hint(cls, **overrides) -> "AugmentConfig":
        """The HInt training preset."""
        return dataclasses.replace(cls(), **overrides)

    @classmethod
    def coco(cls, **overrides) -> "AugmentConfig":
        """The COCO-WholeBody preset: gentler hue and value, more grayscale."""
        return dataclasses.replace(cls(hsv_h=0.015, hsv_s=0.7, hsv_v=0.4, grayscale_p=0.2), **overrides)

    @classmethod
    def none(cls) -> "AugmentConfig":
        """No augmentation at all (evaluation, feature caching)."""
        return cls(enabled=False)

    @classmethod
    def preset(cls, name: str, **overrides) -> "AugmentConfig":
        """'hint', 'coco' or 'none' by name (for configs)."""
        presets = {"hint": cls.hint, "coco": cls.coco, "none": lambda **kw: dataclasses.replace(cls.none(), **kw)}
        if name not in presets:
            from handvis.errors import ConfigError
            raise ConfigError(f"unknown augmentation preset {name!r}; choose one of {sorted(presets)}",
                              field="augment")
        return presets[name](**overrides)


def rng_for(seed: int, epoch: int, index: int, copy: int = 0) -> np.random.Generator:
    """The random generator of one sample in one epoch (or one augmented ``copy`` of a feature cache),
    independent of worker count and reading order."""
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(epoch), int(index), int(copy)]))


def resolve(augment: "AugmentConfig | str | None") -> "AugmentConfig":
    """An AugmentConfig from a config, a preset name ('hint', 'coco', 'none') or None (= none)."""
    if augment is None:
        return AugmentConfig.none()
    if isinstance(augment, str):
        return AugmentConfig.preset(augment)
    if isinstance(augment, AugmentConfig):
        return augment
    from handvis.errors import ConfigError
    raise ConfigError(f"expected an AugmentConfig or a preset name, got {type(augment).__name__}", field="augment")


# ---------------------------------------------------------------- box jitter
def jitter_box(box_xyxy, rng: np.random.Generator, shift: float = 0.1,
               scale: tuple[float, float] = (0.85, 1.15)) -> np.ndarray:
    """A new (4,) xyxy box: centre moved by ``U(-shift, shift) * side`` per axis, size times ``U(*scale)``.

    ``side = max(w, h)``; both w and h are scaled so the box keeps its aspect.
    """
    x0, y0, x1, y1 = np.asarray(box_xyxy, dtype=np.float64).reshape(4)
    w, h = x1 - x0, y1 - y0
    side = max(w, h)
    cx = (x0 + x1) / 2.0 + rng.uniform(-shift, shift) * side
    cy = (y0 + y1) / 2.0 + rng.uniform(-shift, shift) * side
    f = rng.uniform(*scale)
    w, h = w * f, h * f
    return np.array([cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0])


# ---------------------------------------------------------------- deterministic operations
def brightness_contrast(img: np.ndarray, brightness: float, contrast: float) -> np.ndarray:
    """``x * b``, then ``(x - mean) * c + mean`` (scalar mean of the patch); clip, truncate to uint8."""
    x = img.astype(np.float32) * np.float32(brightness)
    mean = x.mean()
    x = (x - mean) * np.float32(contrast) + mean
    return np.clip(x, 0, 255).astype(np.uint8)


def hsv_shift(img: np.ndarray, r_h: float, r_s: float, r_v: float) -> np.ndarray:
    """Shift hue by ``r_h * 180`` (OpenCV hue is 0-179) and scale saturation/value by ``1 + r``.

    All-zero ``r`` returns the input unchanged (the uint8 HSV round trip is not lossless).
    """
    if r_h == 0 and r_s == 0 and r_v == 0:
        return img.copy()
    hue, sat, val = cv2.split(cv2.cvtColor(img, cv2.COLOR_RGB2HSV))
    x = np.arange(256, dtype=np.float32)
    lut_h = np.mod(x + np.float32(r_h * 180.0), 180.0).astype(np.uint8)
    lut_s = np.clip(x * np.float32(1.0 + r_s), 0, 255).astype(np.uint8)
    lut_v = np.clip(x * np.float32(1.0 + r_v), 0, 255).astype(np.uint8)
    hsv = cv2.merge((cv2.LUT(hue, lut_h), cv2.LUT(sat, lut_s), cv2.LUT(val, lut_v)))
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def grayscale(img: np.ndarray) -> np.ndarray:
    """Luma (OpenCV's RGB->GRAY weights) copied into all three channels."""
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    return np.repeat(g[:, :, None], 3, axis=2)


def gaussian_blur(img: np.ndarray, kernel: int, sigma: float) -> np.ndarray:
    """Gaussian blur with a ``kernel x kernel`` window and standard deviation ``sigma``."""
    return cv2.GaussianBlur(img, (int(kernel), int(kernel)), float(sigma))


def affine_matrix(shape: tuple[int, ...], angle_deg: float, scale: float) -> np.ndarray:
    """(2, 3) matrix rotating by ``angle_deg`` (counter-clockwise) and scaling about the image centre."""
    h, w = shape[:2]
    return cv2.getRotationMatrix2D((w / 2.0, h / 2.0), float(angle_deg), float(scale))


def rotate_scale(img: np.ndarray, angle_deg: float, scale: float) -> np.ndarray:
    """Rotate and scale about the centre: bilinear, zero (black) border, same size."""
    if angle_deg == 0 and scale == 1:
        return img.copy()
    h, w = img.shape[:2]
    return cv2.warpAffine(img, affine_matrix(img.shape, angle_deg, scale), (w, h), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))


def hflip(img: np.ndarray) -> np.ndarray:
    """Mirror left-right."""
    return np.ascontiguousarray(img[:, ::-1])


# ---------------------------------------------------------------- the random pipeline
def augment_crop(img: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig,
                 keypoints: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Apply the six image operations in the reference order to one uint8 RGB crop.

    Args:
        img: (S, S, 3) uint8 RGB crop (left hands already mirrored).
        rng: the sample's generator (see ``rng_for``).
        keypoints: optional (21, 2) crop pixels, moved with the affine and the flip.
    Returns:
        (S, S, 3) uint8 crop and the moved keypoints (or None).
    """
    if not cfg.enabled:
        return img, keypoints
    kp = None if keypoints is None else np.asarray(keypoints, dtype=np.float64).copy()
    if rng.random() < cfg.color_jitter_p:
        img = brightness_contrast(img, rng.uniform(*cfg.brightness), rng.uniform(*cfg.contrast))
    if rng.random() < cfg.hsv_p:
        r = rng.uniform(-1.0, 1.0, 3) * np.array([cfg.hsv_h, cfg.hsv_s, cfg.hsv_v])
        img = hsv_shift(img, *r)
    if rng.random() < cfg.grayscale_p:
        img = grayscale(img)
    if rng.random() < cfg.blur_p:
        img = gaussian_blur(img, rng.choice(cfg.blur_kernels), rng.uniform(*cfg.blur_sigma))
    if rng.random() < cfg.affine_p:
        angle = rng.uniform(-cfg.rotation_deg, cfg.rotation_deg)
        scale = rng.uniform(*cfg.scale)
        if kp is not None:
            m = affine_matrix(img.shape, angle, scale)
            kp = kp @ m[:, :2].T + m[:, 2]
        img = rotate_scale(img, angle, scale)
    if rng.random() < cfg.hflip_p:
        img = hflip(img)
        if kp is not None:
            kp[:, 0] = (img.shape[1] - 1) - kp[:, 0]
    return img, None if kp is None else kp.astype(np.float32)
