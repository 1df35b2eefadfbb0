"""The photo look: same hands and labels as the plain look, a different image; each effect does its job."""
from __future__ import annotations

import json

import numpy as np
import pytest

from handvis.synth import photo
from handvis.synth.samples import render_hand_sample, sample_multiview


def test_photo_look_changes_the_image_not_the_hand():
    for i in range(4):
        plain = render_hand_sample(np.random.default_rng([3, i]), size=96)
        look = render_hand_sample(np.random.default_rng([3, i]), size=96, look="photo")
        again = render_hand_sample(np.random.default_rng([3, i]), size=96, look="photo")
        assert np.array_equal(look.image, again.image)  # a seed fixes the look
        assert np.array_equal(plain.keypoints_2d, look.keypoints_2d)
        assert np.array_equal(plain.labels, look.labels) and np.array_equal(plain.depth, look.depth)
        assert np.abs(plain.image.astype(int) - look.image.astype(int)).mean() > 1.0


def _detail(img: np.ndarray) -> float:
    """Mean absolute difference between neighbouring pixels: what a loss of resolution removes."""
    g = img.astype(np.float64).mean(-1)
    return float(np.abs(np.diff(g, axis=0)).mean() + np.abs(np.diff(g, axis=1)).mean())


def test_small_look_is_the_photo_hand_with_far_less_detail():
    """The small look (a far-away hand): the same hand and labels as the photo look, with far less
    detail: every image loses at least 3x of its resolution, the photo look only sometimes."""
    detail_photo, detail_small = [], []
    for i in range(6):
        look = render_hand_sample(np.random.default_rng([5, i]), size=128, look="photo")
        small = render_hand_sample(np.random.default_rng([5, i]), size=128, look="small")
        assert np.array_equal(look.keypoints_2d, small.keypoints_2d) and np.array_equal(look.labels, small.labels)
        assert small.image.shape == look.image.shape and small.image.dtype == np.uint8
        detail_photo.append(_detail(look.image))
        detail_small.append(_detail(small.image))
        sharp = render_hand_sample(np.random.default_rng([5, i]), size=128).image
        assert _detail(photo.camera_effects(sharp, np.random.default_rng(i), far_away=True)) < 0.6 * _detail(sharp)
    assert np.mean(detail_small) < 0.7 * np.mean(detail_photo)


def test_unknown_look_is_refused():
    with pytest.raises(ValueError, match="look"):
        render_hand_sample(np.random.default_rng(0), size=64, look="cartoon")


def test_ambient_occlusion_darkens_a_crevice_only():
    h = w = 40
    depth = np.full((h, w), np.inf, np.float32)
    depth[5:35, 5:35] = 0.40
    depth[18:22, 18:22] = 0.42            # a pit 2 cm deep in a flat surface
    part = np.where(np.isfinite(depth), 1, 0).astype(np.int16)
    rgb = np.full((h, w, 3), 0.6, np.float32)
    out = photo.ambient_occlusion(rgb, depth, part, focal_px=400.0, rng=np.random.default_rng(0))
    assert out[20, 20, 0] < 0.45                     # the pit is shaded
    assert np.allclose(out[8, 30], 0.6, atol=0.02)   # the flat surface far from it is not
    assert np.array_equal(out[0], rgb[0])            # the background never is


def test_skin_texture_touches_hand_pixels_only():
    part = np.zeros((32, 32), np.int16)
    part[8:24, 8:24] = 3      # a finger segment
    part[0:4, 0:4] = 40       # an object
    rgb = np.full((32, 32, 3), 0.5, np.float32)
    out = photo.skin_texture(rgb, part, np.random.default_rng(1))
    assert out[8:24, 8:24].std() > 0.005
    assert np.array_equal(out[part != 3], rgb[part != 3])


def test_camera_effects_keep_the_image_format():
    img = (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8)
    for seed in range(6):
        out = photo.camera_effects(img, np.random.default_rng(seed))
        assert out.shape == img.shape and out.dtype == np.uint8


def test_multiview_photo_look_keeps_labels():
    a = sample_multiview(np.random.default_rng(4), n_views=2, width=64, height=48)
    b = sample_multiview(np.random.default_rng(4), n_views=2, width=64, height=48, look="photo")
    for va, vb in zip(a.views, b.views):
        assert np.array_equal(va["labels"], vb["labels"])


def test_cli_writes_photo_renders(tmp_path, capsys):
    from handvis.cli import main

    assert main(["synth", "--out", str(tmp_path / "p"), "--n", "2", "--look", "photo",
                 "--val-frac", "0", "--test-frac", "0"]) == 0
    records = sorted((tmp_path / "p" / "TRAIN_synth_img").glob("*.json"))
    assert len(records) == 2 and "keypoints" in json.loads(records[0].read_text())
