import math

import numpy as np
import pytest
import torch

from handvis.crop import (crop_hand, crop_hands, crop_to_image, crop_window, image_to_crop, to_tensor,
                          to_uint8, validate_box, vit_slice)
from handvis.errors import BoxError


def _coords_image(h=100, w=120):
    """An image whose R channel is the column and G the row, so crops reveal where they came from."""
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = np.arange(w)[None, :]
    img[..., 1] = np.arange(h)[:, None]
    img[..., 2] = 7
    return img


def test_window_by_hand():
    # box 40 wide, 20 high at (10, 30): centre (30, 40), side 1.25 * 40 = 50 -> left 5, top 15.
    win = crop_window([10, 30, 50, 50], (100, 120))
    assert (win.origin_x, win.origin_y, win.side) == (5, 15, 50)
    # Non-integer corner: left = 0.3 floors to 0; side 12.5 rounds (half to even) to 12.
    win = crop_window([1.55, 1.55, 11.55, 11.55], (100, 120))
    assert win.origin_x == math.floor(6.55 - 6.25) == 0 and win.side == 12


def test_crop_inside_is_exact_resample_of_source():
    img = _coords_image()
    # side = 1.25 * 64 = 80 -> with size=80 the resize is the identity, so pixels are copied exactly.
    crop, win = crop_hand(img, [20, 10, 84, 74], True, size=80)
    assert (win.origin_x, win.origin_y, win.side) == (12, 2, 80)
    assert crop[0, 0, 0] == 12 and crop[0, 0, 1] == 2
    assert crop[79, 79, 0] == 91 and crop[79, 79, 1] == 81
    assert np.all(crop[..., 2] == 7)


def test_crop_at_corner_pads_with_zeros():
    img = _coords_image()
    # Box at the top-left corner: centre (4, 4), side 10 -> window starts at -1, so row/col 0 is padding.
    crop, win = crop_hand(img, [0, 0, 8, 8], True, size=10)
    assert (win.origin_x, win.origin_y, win.side) == (-1, -1, 10)
    assert np.all(crop[0, :, 2] == 0) and np.all(crop[:, 0, 2] == 0)
    assert np.all(crop[1:, 1:, 2] == 7)
    assert crop[1, 1, 0] == 0 and crop[5, 3, 0] == 2 and crop[5, 3, 1] == 4
    # Bottom-right corner of a 100x120 image.
    crop, win = crop_hand(img, [112, 92, 120, 100], True, size=10)
    assert win.origin_x == 111 and np.all(crop[:, -1, 2] == 0) and np.all(crop[-1, :, 2] == 0)
    assert crop[0, 0, 0] == 111 and crop[8, 8, 0] == 119


def test_left_hand_is_mirrored():
    img = _coords_image()
    right, _ = crop_hand(img, [20, 10, 84, 74], True)
    left, _ = crop_hand(img, [20, 10, 84, 74], False)
    assert np.array_equal(left, right[:, ::-1])


def test_inverse_maps_round_trip():
    img = _coords_image(300, 400)
    for is_right in (True, False):
        _, win = crop_hand(img, [101.3, 47.9, 187.2, 160.4], is_right)
        pts = np.array([[120.0, 60.0], [180.5, 150.25], [101.3, 47.9]])
        back = crop_to_image(image_to_crop(pts, win), win)
        np.testing.assert_allclose(back, pts, atol=1e-9)
    # The crop pixel at the image point's location shows that point (256/80 upsampling, right hand).
    crop, win = crop_hand(img, [20, 10, 84, 74], True)
    u, v = image_to_crop(np.array([50.0, 40.0]), win)
    assert abs(crop[int(round(v)), int(round(u)), 0] - 50) <= 1 and abs(crop[int(round(v)), int(round(u)), 1] - 40) <= 1


@pytest.mark.parametrize("box", [[10, 10, 10, 30], [10, 10, 5, 30], [np.nan, 0, 10, 10], [0, 0, 1], [500, 500, 600, 600]])
def test_bad_boxes_raise(box):
    with pytest.raises(BoxError, match="box"):
        crop_hand(_coords_image(), box, True)


def test_partially_outside_box_is_fine():
    crop, _ = crop_hand(_coords_image(), [-30, -30, 20, 20], True)
    assert crop.shape == (256, 256, 3) and crop.sum() > 0


def test_crops_stay_uint8_and_to_tensor_only_changes_the_layout():
    img = _coords_image()
    crops, wins = crop_hands(img, [[20, 10, 84, 74], [0, 0, 50, 60]], [True, False])
    assert crops.dtype == np.uint8 and crops.shape == (2, 256, 256, 3)
    x = to_tensor(crops)   # no normalisation here: the network applies its backbone's own mean/std
    assert x.shape == (2, 3, 256, 256) and x.dtype == torch.uint8
    assert np.array_equal(x.permute(0, 2, 3, 1).numpy(), crops)
    assert to_tensor(crops[0]).shape == (1, 3, 256, 256)
    assert np.array_equal(to_uint8(x), crops) and np.array_equal(to_uint8(x.float()), crops)
    assert vit_slice(x).shape == (2, 3, 256, 192)
    assert torch.equal(vit_slice(x), x[..., 32:224])


def test_validate_box_returns_floats():
    assert validate_box([1, 2, 3, 4]).dtype == np.float64
