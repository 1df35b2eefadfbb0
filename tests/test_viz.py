"""Overlay colours and layout at known pixels."""
from __future__ import annotations

import numpy as np
import pytest

from handvis.pipeline import HandResult
from handvis.viz import BOX_COLOR, OUTSIDE_COLOR, draw_hands, draw_joint_bars, vis_color


def _hand(vis, keypoints=None, presence=None, box=(40, 40, 200, 200)):
    return HandResult(box=np.array(box, float), is_right=True, score=0.93, visibility=np.asarray(vis, float),
                      keypoints=keypoints, presence=presence)


def _spread_keypoints():
    """21 joints on a 7x3 grid, 20 px apart (far enough that markers do not touch)."""
    return np.array([[60 + 20 * (j % 7), 80 + 30 * (j // 7)] for j in range(21)], float)


def test_vis_color_matches_the_paper_formula():
    assert vis_color(1.0) == (0, 255, 50)
    assert vis_color(0.0) == (255, 0, 50)
    assert vis_color(0.5) == (127, 127, 50)
    assert vis_color(2.0) == (0, 255, 50)  # clipped


def test_joint_centres_are_green_when_visible_and_red_when_occluded():
    vis = np.where(np.arange(21) % 2 == 0, 1.0, 0.0)
    kp = _spread_keypoints()
    img = np.zeros((260, 260, 3), np.uint8)
    out = draw_hands(img, [_hand(vis, kp)], bones=False, legend=False)
    assert out is not img and img.max() == 0  # the input is not drawn on
    for j in range(21):
        x, y = kp[j].astype(int)
        expected = (0, 255, 50) if vis[j] == 1 else (255, 0, 50)
        assert tuple(out[y, x]) == expected, j
        # the white outline sits on the radius-4 ring
        assert out[y, x + 4].min() > 100, j


def test_bone_takes_the_lower_probability_of_its_joints():
    vis = np.ones(21)
    vis[1] = 0.0  # bone (0, 1) must be red although the wrist is visible
    kp = _spread_keypoints()
    kp[0], kp[1] = (60, 100), (160, 100)  # a long horizontal bone, away from other joints
    kp[2:] = kp[2:] + [0, 100]
    out = draw_hands(np.zeros((300, 300, 3), np.uint8), [_hand(vis, kp, box=(0, 0, 299, 299))],
                     legend=False)
    mid = out[100, 110]
    assert mid[0] > 200 and mid[1] < 60  # red


def test_outside_joints_get_a_hollow_grey_marker():
    kp = _spread_keypoints()
    presence = np.ones(21)
    presence[3] = 0.0
    out = draw_hands(np.zeros((260, 260, 3), np.uint8), [_hand(np.ones(21), kp, presence)], bones=False,
                     legend=False)
    x, y = kp[3].astype(int)
    assert tuple(out[y, x]) == OUTSIDE_COLOR  # centre dot
    assert tuple(out[y, x + 2]) == (0, 0, 0)  # hollow between dot and ring
    x4, y4 = kp[4].astype(int)
    assert tuple(out[y4, x4]) == (0, 255, 50)


def test_box_colour_and_label():
    out = draw_hands(np.zeros((260, 260, 3), np.uint8), [_hand(np.ones(21), _spread_keypoints())], legend=False)
    assert tuple(out[120, 40]) == BOX_COLOR or tuple(out[120, 41]) == BOX_COLOR  # left edge, 2 px wide
    # the label background sits above the box's top-left corner
    assert tuple(out[30, 45]) == BOX_COLOR


def test_without_keypoints_the_probabilities_become_bars():
    vis = np.linspace(0, 1, 21)
    img = np.zeros((200, 300, 3), np.uint8)
    x0, y0, x1, y1 = draw_joint_bars(img, vis, np.array([20, 20, 100, 100.0]))
    assert x0 >= 100  # right of the box
    panel = img[y0:y1, x0:x1]
    assert (panel == np.array(vis_color(1.0), np.uint8)).all(-1).any()  # a full green bar
    # the wrist bar (v=0) is empty, the pinky tip bar (v=1) reaches the top of the panel
    col_last = x1 - 3 - 2  # last bar's column
    assert tuple(img[y0 + 4, col_last]) == vis_color(1.0)


@pytest.mark.parametrize("shape", [(50, 60, 3), (480, 640, 3)])
def test_draw_on_small_and_large_images_and_legend(shape):
    img = np.zeros(shape, np.uint8)
    hand = _hand(np.full(21, 0.7), None, box=(5, 5, 40, 40))
    out = draw_hands(img, [hand])
    assert out.shape == shape and out.dtype == np.uint8 and out.any()
    if shape[1] >= 200:  # legend bottom-left: both end colours present
        corner = out[-40:, :250].reshape(-1, 3)
        assert (corner == np.array(vis_color(0.0), np.uint8)).all(-1).any()
        assert (corner == np.array(vis_color(1.0), np.uint8)).all(-1).any()
