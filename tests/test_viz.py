"""Overlay colours, shapes, sizes and layout at known pixels."""
from __future__ import annotations

import numpy as np
import pytest

from handvis.inference.pipeline import HandResult
from handvis.inference.overlays import (BOX_COLOR, OCCLUDED_COLOR, OUTLINE_COLOR, OUTSIDE_COLOR, VISIBLE_COLOR, _Sizes,
                         draw_hands, draw_joint_bars, draw_legend, legend_rows, place_panel, vis_color)

# Machado et al. 2009, severity 1, in linear RGB: what deuteranopes and protanopes see.
DEUTAN = np.array([[0.367322, 0.860646, -0.227968], [0.280085, 0.672501, 0.047413], [-0.011820, 0.042940, 0.968881]])
PROTAN = np.array([[0.152286, 1.052583, -0.204868], [0.114503, 0.786281, 0.099216], [-0.003882, -0.048116, 1.051998]])


def _hand(vis, keypoints=None, presence=None, box=(40, 40, 200, 200), track_id=None):
    return HandResult(box=np.array(box, float), is_right=True, score=0.93, visibility=np.asarray(vis, float),
                      keypoints=keypoints, presence=presence, track_id=track_id)


def _spread_keypoints():
    """21 joints on a 7x3 grid, 20 px apart (far enough that markers do not touch)."""
    return np.array([[60 + 20 * (j % 7), 80 + 30 * (j // 7)] for j in range(21)], float)


def _linear(rgb):
    c = np.asarray(rgb, float) / 255
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def test_colour_map_ends_middle_and_clipping():
    assert vis_color(0.0) == OCCLUDED_COLOR and vis_color(1.0) == VISIBLE_COLOR
    assert vis_color(2.0) == VISIBLE_COLOR and vis_color(-1.0) == OCCLUDED_COLOR
    mid = vis_color(0.5)
    assert min(mid) > 200 and max(mid) - min(mid) < 10  # a light grey, not olive or brown


@pytest.mark.parametrize("sim", [None, DEUTAN, PROTAN], ids=["normal", "deutan", "protan"])
def test_colour_map_reads_for_colour_blind_users(sim):
    """Every step of 0.25 changes the colour clearly, also after simulating colour blindness."""
    cols = np.array([_linear(vis_color(v)) for v in np.linspace(0, 1, 5)])
    if sim is not None:
        cols = np.clip(cols @ sim.T, 0, 1)
    steps = np.linalg.norm(np.diff(cols, axis=0), axis=1)
    assert steps.min() > 0.12, steps
    assert np.linalg.norm(cols[0] - cols[-1]) > 0.4  # the two ends stay far apart


def test_visible_joints_are_discs_and_occluded_joints_rings_with_dark_outlines():
    vis = np.where(np.arange(21) % 2 == 0, 1.0, 0.0)
    kp = _spread_keypoints()
    img = np.full((260, 260, 3), 255, np.uint8)  # white background
    out = draw_hands(img, [_hand(vis, kp)], bones=False, legend=False)
    assert out is not img and img.min() == 255  # the input is not drawn on
    size = _Sizes.of(img, np.array([40, 40, 200, 200.0]))
    for j in range(21):
        x, y = kp[j].astype(int)
        if vis[j] == 1:
            assert tuple(out[y, x]) == VISIBLE_COLOR, j  # filled
        else:
            assert tuple(out[y, x]) == (127, 127, 127), j  # hollow: the background shows, dimmed
            ring = out[y, x + size.radius - 1]
            assert ring[0] > 150 and ring[2] < 80, (j, ring)  # vermillion band
        # a dark outline just outside the marker
        assert out[y, x + size.radius + 1].max() < 120, j


def test_markers_read_on_a_green_screen():
    green = np.zeros((260, 260, 3), np.uint8)
    green[:] = (0, 200, 60)
    kp = _spread_keypoints()
    out = draw_hands(green, [_hand(np.ones(21), kp)], bones=False, legend=False)
    x, y = kp[0].astype(int)
    assert tuple(out[y, x]) == VISIBLE_COLOR
    assert np.abs(out[y, x].astype(int) - green[0, 0]).sum() > 200


def test_bone_takes_the_lower_probability_of_its_joints():
    vis = np.ones(21)
    vis[1] = 0.0  # bone (0, 1) must be vermillion although the wrist is visible
    kp = _spread_keypoints()
    kp[0], kp[1] = (60, 100), (160, 100)  # a long horizontal bone, away from other joints
    kp[2:] = kp[2:] + [0, 100]
    out = draw_hands(np.zeros((300, 300, 3), np.uint8), [_hand(vis, kp, box=(0, 0, 299, 299))], legend=False)
    assert tuple(out[100, 110]) == OCCLUDED_COLOR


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
    assert tuple(out[y4, x4]) == VISIBLE_COLOR


def test_joints_off_the_image_are_drawn_without_error():
    kp = _spread_keypoints()
    kp[:5] = [[-30, 50], [300, 50], [50, -40], [50, 400], [-1e4, 1e4]]
    out = draw_hands(np.zeros((260, 260, 3), np.uint8), [_hand(np.zeros(21), kp)], legend=False)
    assert out.any()


def test_sizes_scale_with_the_image_and_the_hand():
    small = _Sizes.of(np.zeros((256, 256, 3)), np.array([0, 0, 200, 200.0]))
    video = _Sizes.of(np.zeros((1920, 1080, 3)), np.array([0, 0, 300, 300.0]))
    tiny_hand = _Sizes.of(np.zeros((1920, 1080, 3)), np.array([0, 0, 40, 40.0]))
    assert video.radius >= 3 * small.radius and video.font > 3 * small.font
    assert tiny_hand.radius < video.radius  # a far-away hand is not buried under its markers


def test_legend_scales_explains_the_label_and_stays_out_of_small_images():
    rows = legend_rows(0.5, keypoints=True, bars=True, presence=True, track=True)
    assert any("R/L = right/left hand" in r and "score" in r and "#track" in r for r in rows)
    assert any("disc: visible" in r and "ring: occluded" in r for r in rows)
    assert any(r.startswith("bars:") for r in rows)
    small = draw_legend(np.zeros((480, 640, 3), np.uint8))
    big = draw_legend(np.zeros((1920, 1080, 3), np.uint8))
    assert small is not None and big is not None
    assert (big[3] - big[1]) > 1.5 * (small[3] - small[1])  # larger on the big frame (width-bound)
    assert (small[2] - small[0]) <= 0.39 * 640 and (big[2] - big[0]) <= 0.39 * 1080
    assert draw_legend(np.zeros((200, 240, 3), np.uint8)) is None  # would cover the picture
    img = np.zeros((480, 640, 3), np.uint8)
    draw_legend(img)
    corner = img[small[1]:small[3], small[0]:small[2]].reshape(-1, 3)
    for v in (0.0, 1.0):  # the colour bar shows both ends
        assert (np.abs(corner.astype(int) - vis_color(v)).sum(1) < 12).any()


def test_box_colour_and_label():
    out = draw_hands(np.zeros((260, 260, 3), np.uint8), [_hand(np.ones(21), _spread_keypoints())], legend=False)
    assert tuple(out[120, 40]) == BOX_COLOR or tuple(out[120, 41]) == BOX_COLOR  # left edge
    tag = out[20:40, 40:90].reshape(-1, 3)  # the label's tag sits above the box's top-left corner
    assert (tag == np.array(BOX_COLOR, np.uint8)).all(-1).sum() > 300


def test_without_keypoints_the_probabilities_become_bars():
    vis = np.linspace(0, 1, 21)
    img = np.zeros((200, 300, 3), np.uint8)
    x0, y0, x1, y1 = draw_joint_bars(img, vis, np.array([20, 20, 100, 100.0]))
    assert x0 >= 100  # right of the box
    panel = img[y0:y1, x0:x1].reshape(-1, 3)
    assert (panel == np.array(vis_color(1.0), np.uint8)).all(-1).any()  # the pinky tip's full bar
    assert (panel == np.array(vis_color(0.5), np.uint8)).all(-1).any()


def test_bars_never_cover_a_neighbouring_hand():
    """Three hands side by side: each panel stays off the other hands' boxes (and each other)."""
    boxes = [(10, 60, 90, 140), (95, 60, 175, 140), (180, 60, 260, 140)]
    hands = [_hand(np.full(21, 0.8), None, box=b) for b in boxes]
    img = np.zeros((300, 270, 3), np.uint8)
    from handvis.inference.overlays import _overlaps, bars_size

    rects = []
    for i, b in enumerate(boxes):
        _, w, h = bars_size(np.array(b, float), img.shape)
        others = [o for j, o in enumerate(boxes) if j != i]
        rect = place_panel((w, h), np.array(b, float), img.shape, others + rects)
        assert not any(_overlaps(rect, o) for o in others + rects), (i, rect)
        assert 0 <= rect[0] and rect[2] <= 270 and 0 <= rect[1] and rect[3] <= 300
        rects.append(rect)
    out = draw_hands(img, hands, legend=False)
    assert out.any()


@pytest.mark.parametrize("shape", [(50, 60, 3), (480, 640, 3), (1920, 1080, 3)])
def test_draw_on_small_and_large_images(shape):
    img = np.zeros(shape, np.uint8)
    hand = _hand(np.full(21, 0.7), None, box=(5, 5, 40, 40), track_id=3)
    out = draw_hands(img, [hand])
    assert out.shape == shape and out.dtype == np.uint8 and out.any()
    assert OUTLINE_COLOR != BOX_COLOR
