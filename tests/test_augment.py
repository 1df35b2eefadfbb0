"""Augmentation: each operation does what it says, draws are seeded, probabilities are honoured."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from handvis.data import augment as A


def _crop(seed=0, size=64):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (size, size, 3), dtype=np.uint8), (5, 5), 1.5)
    img[: size // 4, :, 0] = 250  # a red band at the top
    return img


def test_presets():
    h, c, n = A.AugmentConfig.hint(), A.AugmentConfig.coco(), A.AugmentConfig.none()
    assert (h.hsv_h, h.hsv_s, h.hsv_v, h.grayscale_p) == (0.5, 0.7, 0.5, 0.1)
    assert (c.hsv_h, c.hsv_s, c.hsv_v, c.grayscale_p) == (0.015, 0.7, 0.4, 0.2)
    for cfg in (h, c):
        assert cfg.blur_p == 0.3 and cfg.blur_kernels == (3, 5, 7) and cfg.blur_sigma == (0.1, 2.0)
        assert cfg.rotation_deg == 30 and cfg.scale == (0.8, 1.2) and cfg.hflip_p == 0.5
        assert cfg.bbox_shift == 0.1 and cfg.bbox_scale == (0.85, 1.15)
    assert not n.enabled
    assert A.AugmentConfig.hint(hflip_p=0).hflip_p == 0
    assert A.AugmentConfig.preset("coco") == c
    img = _crop()
    out, kp = A.augment_crop(img, A.rng_for(0, 0, 0), n)
    assert out is img and kp is None


def test_same_seed_same_output_and_independent_samples():
    img = _crop()
    cfg = A.AugmentConfig.hint()
    a, _ = A.augment_crop(img, A.rng_for(5, 2, 17), cfg)
    b, _ = A.augment_crop(img, A.rng_for(5, 2, 17), cfg)
    np.testing.assert_array_equal(a, b)
    others = [A.augment_crop(img, A.rng_for(*k), cfg)[0] for k in [(6, 2, 17), (5, 3, 17), (5, 2, 18)]]
    assert all(not np.array_equal(a, o) for o in others)
    box = np.array([10.0, 20.0, 50.0, 80.0])
    np.testing.assert_array_equal(A.jitter_box(box, A.rng_for(1, 0, 0)), A.jitter_box(box, A.rng_for(1, 0, 0)))


def test_jitter_box_ranges():
    box = np.array([100.0, 50.0, 140.0, 130.0])  # w 40, h 80 -> side 80
    rng = np.random.default_rng(0)
    boxes = np.stack([A.jitter_box(box, rng) for _ in range(2000)])
    dc = (boxes[:, :2] + boxes[:, 2:]) / 2 - np.array([120.0, 90.0])
    assert np.abs(dc).max() <= 0.1 * 80 + 1e-9 and np.abs(dc).max() > 0.09 * 80
    f = (boxes[:, 3] - boxes[:, 1]) / 80
    assert f.min() >= 0.85 - 1e-9 and f.max() <= 1.15 + 1e-9 and f.max() - f.min() > 0.28
    np.testing.assert_allclose((boxes[:, 2] - boxes[:, 0]) / (boxes[:, 3] - boxes[:, 1]), 0.5)  # aspect kept
    assert A.jitter_box(box, rng).shape == (4,)


def test_brightness_contrast():
    img = _crop()
    np.testing.assert_array_equal(A.brightness_contrast(img, 1.0, 1.0), img)
    brighter = A.brightness_contrast(img, 1.2, 1.0)
    np.testing.assert_array_equal(brighter, np.clip(img.astype(np.float32) * 1.2, 0, 255).astype(np.uint8))
    flat = A.brightness_contrast(img, 1.0, 0.0)  # zero contrast -> the scalar mean everywhere
    assert np.ptp(flat) == 0 and abs(int(flat[0, 0, 0]) - img.mean()) < 1


def test_hsv():
    img = _crop()
    np.testing.assert_array_equal(A.hsv_shift(img, 0, 0, 0), img)
    gray = A.hsv_shift(img, 0.0, -1.0, 0.0)  # saturation to zero -> equal channels
    assert np.abs(gray.astype(int) - gray[..., :1]).max() <= 1
    darker = A.hsv_shift(img, 0.0, 0.0, -0.5)
    assert darker.mean() < img.mean() * 0.6
    hue = A.hsv_shift(img, 1 / 3, 0.0, 0.0)  # +60 OpenCV hue = +120 deg: red -> blue
    band = hue[: img.shape[0] // 4].reshape(-1, 3).mean(0)
    assert band[2] > band[0]


def test_grayscale_blur_flip():
    img = _crop()
    g = A.grayscale(img)
    assert g.shape == img.shape and np.array_equal(g[..., 0], g[..., 1]) and np.array_equal(g[..., 1], g[..., 2])
    blurred = A.gaussian_blur(img, 7, 2.0)
    assert blurred.shape == img.shape and np.abs(np.diff(blurred.astype(int), axis=1)).mean() < \
        np.abs(np.diff(img.astype(int), axis=1)).mean()
    np.testing.assert_array_equal(A.hflip(img), img[:, ::-1])


def test_affine():
    img = _crop()
    np.testing.assert_array_equal(A.rotate_scale(img, 0.0, 1.0), img)
    m = A.affine_matrix(img.shape, 0.0, 1.0)
    np.testing.assert_allclose(m, [[1, 0, 0], [0, 1, 0]], atol=1e-12)
    rot = A.rotate_scale(img, 30.0, 1.0)
    assert (rot[0, 0] == 0).all() and (rot[-1, -1] == 0).all()  # corners rotated out -> zero border
    np.testing.assert_array_equal(A.rotate_scale(img, 180.0, 1.0)[1:, 1:], img[1:, 1:][::-1, ::-1])
    small = A.rotate_scale(img, 0.0, 0.8)
    assert (small[:4] == 0).all()  # shrinking about the centre leaves a black frame


def test_keypoints_follow_the_geometry():
    img = np.zeros((64, 64, 3), np.uint8)
    kp = np.array([[20.0, 12.0]] * 21)
    img[12, 20] = 255
    cfg = A.AugmentConfig(color_jitter_p=0, hsv_p=0, grayscale_p=0, blur_p=0, hflip_p=1.0,
                          rotation_deg=25, scale=(0.9, 1.1))
    out, kp2 = A.augment_crop(img, A.rng_for(0, 0, 1), cfg, kp)
    y, x = np.unravel_index(np.argmax(out[..., 0]), out.shape[:2])
    assert np.hypot(kp2[0, 0] - x, kp2[0, 1] - y) < 1.5


def _which_applied(cfg, n=1500):
    """Fraction of draws in which each probabilistic op ran, from the images themselves."""
    img = _crop(size=32)
    gray = flipped = 0
    for i in range(n):
        only_gray = dataclasses.replace(cfg, color_jitter_p=0, hsv_p=0, blur_p=0, affine_p=0, hflip_p=0)
        out, _ = A.augment_crop(img, A.rng_for(0, 0, i), only_gray)
        gray += bool(np.array_equal(out[..., 0], out[..., 1]) and np.array_equal(out[..., 1], out[..., 2]))
        only_flip = dataclasses.replace(cfg, color_jitter_p=0, hsv_p=0, grayscale_p=0, blur_p=0, affine_p=0)
        out, _ = A.augment_crop(img, A.rng_for(0, 0, i), only_flip)
        flipped += bool(np.array_equal(out, img[:, ::-1]))
    return gray / n, flipped / n


@pytest.mark.parametrize("preset", ["hint", "coco"])
def test_probabilities_are_honoured(preset):
    cfg = A.AugmentConfig.preset(preset)
    gray, flip = _which_applied(cfg)
    assert abs(gray - cfg.grayscale_p) < 0.035
    assert abs(flip - 0.5) < 0.05
    img = _crop(size=32)
    only_blur = dataclasses.replace(cfg, color_jitter_p=0, hsv_p=0, grayscale_p=0, affine_p=0, hflip_p=0)
    blurred = np.mean([not np.array_equal(A.augment_crop(img, A.rng_for(1, 0, i), only_blur)[0], img)
                       for i in range(1000)])
    assert abs(blurred - 0.3) < 0.05
    no_flip = A.AugmentConfig.preset(preset, hflip_p=0, color_jitter_p=0, hsv_p=0, grayscale_p=0, blur_p=0,
                                     affine_p=0)
    assert all(np.array_equal(A.augment_crop(img, A.rng_for(2, 0, i), no_flip)[0], img) for i in range(50))
