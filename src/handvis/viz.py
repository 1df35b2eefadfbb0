"""Overlays in the paper's style: green = visible, red = occluded.

- joint colour for probability v: RGB(int((1 - v) * 255), int(v * 255), 50);
- bones take the colour of the lower of their two joints, width 2, anti-aliased;
- joints are filled circles of radius 4 with a white outline;
- joints that the model says are outside the frame (presence below 0.5, when the
  model predicts presence) get a hollow grey marker instead;
- the box is RGB (0, 200, 255) with the label "R 0.93" (side and detector score);
- without keypoints the 21 probabilities are drawn as a compact bar chart next to
  the box (one bar per joint, grouped by finger, with the threshold as a white line);
- a legend (colour bar from occluded to visible) in the bottom-left corner.

All functions take and return RGB uint8 images; OpenCV only draws.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from .joints import BONES, NUM_JOINTS

BOX_COLOR = (0, 200, 255)
OUTSIDE_COLOR = (150, 150, 150)
JOINT_RADIUS = 4
BONE_WIDTH = 2
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def vis_color(v: float) -> tuple[int, int, int]:
    """RGB colour of a joint with visibility probability ``v`` in [0, 1]."""
    v = float(np.clip(v, 0.0, 1.0))
    return int((1 - v) * 255), int(v * 255), 50


def draw_hands(image_rgb: np.ndarray, hands: Sequence, *, threshold: float = 0.5, bones: bool = True,
               legend: bool = True, presence_threshold: float = 0.5) -> np.ndarray:
    """A copy of ``image_rgb`` (H, W, 3) uint8 with every hand (HandResult-like) drawn on it."""
    img = np.ascontiguousarray(image_rgb.copy())
    for hand in hands:
        draw_hand(img, hand, threshold=threshold, bones=bones, presence_threshold=presence_threshold)
    if legend:
        draw_legend(img)
    return img


def draw_hand(img: np.ndarray, hand, *, threshold: float = 0.5, bones: bool = True,
              presence_threshold: float = 0.5) -> np.ndarray:
    """Draw one hand in place: box + label, then skeleton (or the per-joint bars)."""
    vis = np.asarray(hand.visibility, np.float64).reshape(NUM_JOINTS)
    box = np.asarray(hand.box, np.float64)
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    cv2.rectangle(img, (x0, y0), (x1, y1), BOX_COLOR, 2, cv2.LINE_AA)
    label = f"{'R' if hand.is_right else 'L'} {float(hand.score):.2f}"
    if getattr(hand, "track_id", None) is not None:
        label += f" #{hand.track_id}"
    label_bottom = _label(img, label, (x0, y0))
    if hand.keypoints is None:
        draw_joint_bars(img, vis, box, threshold=threshold, top=max(y0, label_bottom + 2))
        return img
    kp = np.asarray(hand.keypoints, np.float64).reshape(NUM_JOINTS, 2)
    presence = getattr(hand, "presence", None)
    outside = (np.zeros(NUM_JOINTS, bool) if presence is None
               else np.asarray(presence, np.float64).reshape(NUM_JOINTS) < presence_threshold)
    pts = [(int(round(x)), int(round(y))) for x, y in kp]
    if bones:
        for a, b in BONES:
            colour = OUTSIDE_COLOR if (outside[a] or outside[b]) else vis_color(min(vis[a], vis[b]))
            cv2.line(img, pts[a], pts[b], colour, BONE_WIDTH if not (outside[a] or outside[b]) else 1, cv2.LINE_AA)
    for j, p in enumerate(pts):
        if outside[j]:
            cv2.circle(img, p, JOINT_RADIUS, OUTSIDE_COLOR, 1, cv2.LINE_AA)
            cv2.circle(img, p, 1, OUTSIDE_COLOR, -1)
        else:
            cv2.circle(img, p, JOINT_RADIUS, vis_color(vis[j]), -1, cv2.LINE_AA)
            cv2.circle(img, p, JOINT_RADIUS, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def draw_joint_bars(img: np.ndarray, vis: np.ndarray, box: np.ndarray, *, threshold: float = 0.5,
                    bar_w: int = 4, height: int = 36, top: int | None = None) -> tuple[int, int, int, int]:
    """Draw the 21 probabilities as bars beside ``box`` (in place); return the panel rectangle.

    The panel's top edge is at ``top`` (default: the box's top), kept inside the image.
    Bars are grouped wrist | thumb | index | middle | ring | pinky, left to right.
    """
    h_img, w_img = img.shape[:2]
    groups = [[0], [1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12], [13, 14, 15, 16], [17, 18, 19, 20]]
    gap, pad = 3, 3
    width = pad * 2 + NUM_JOINTS * bar_w + (len(groups) - 1) * gap
    panel_h = height + 2 * pad
    x0, y0, x1, _ = (int(round(v)) for v in box)
    px = x1 + 4 if x1 + 4 + width <= w_img else x0 - 4 - width
    px = int(np.clip(px, 0, max(w_img - width, 0)))
    py = int(np.clip(y0 if top is None else top, 0, max(h_img - panel_h, 0)))
    roi = img[py:py + panel_h, px:px + width]
    roi[:] = (roi.astype(np.float32) * 0.35).astype(np.uint8)  # darken the background for contrast
    x = px + pad
    for gi, group in enumerate(groups):
        for j in group:
            v = float(np.clip(vis[j], 0.0, 1.0))
            top = py + pad + int(round((1 - v) * height))
            cv2.rectangle(img, (x, top), (x + bar_w - 2, py + pad + height), vis_color(v), -1)
            x += bar_w
        x += gap if gi < len(groups) - 1 else 0
    ty = py + pad + int(round((1 - threshold) * height))
    cv2.line(img, (px + 1, ty), (px + width - 2, ty), (255, 255, 255), 1)
    return px, py, px + width, py + panel_h


def draw_legend(img: np.ndarray) -> np.ndarray:
    """A colour bar (occluded -> visible) in the bottom-left corner, in place (skipped on tiny images)."""
    h, w = img.shape[:2]
    if w < 200 or h < 80:
        return img
    bar_w, bar_h, pad = 100, 8, 6
    (tw, th), _ = cv2.getTextSize("occluded", _FONT, 0.4, 1)
    panel_w = pad * 4 + tw * 2 + bar_w
    panel_h = pad * 2 + max(th, bar_h) + 4
    x0, y0 = 4, h - panel_h - 4
    roi = img[y0:y0 + panel_h, x0:x0 + panel_w]
    roi[:] = (roi.astype(np.float32) * 0.3).astype(np.uint8)
    cy = y0 + panel_h // 2
    cv2.putText(img, "occluded", (x0 + pad, cy + th // 2), _FONT, 0.4, vis_color(0.0), 1, cv2.LINE_AA)
    bx = x0 + pad * 2 + tw
    for i in range(bar_w):
        cv2.line(img, (bx + i, cy - bar_h // 2), (bx + i, cy + bar_h // 2), vis_color(i / (bar_w - 1)), 1)
    cv2.putText(img, "visible", (bx + bar_w + pad, cy + th // 2), _FONT, 0.4, vis_color(1.0), 1, cv2.LINE_AA)
    return img


def _label(img: np.ndarray, text: str, corner: tuple[int, int]) -> int:
    """Draw ``text`` above the box corner (inside the image); return the label's bottom row."""
    (tw, th), base = cv2.getTextSize(text, _FONT, 0.5, 1)
    x, y = corner
    lh = th + base + 4
    y_top = y - lh
    if y_top < 0:  # no room above the box: put the label inside it, still on the image
        y_top = int(np.clip(y, 0, max(img.shape[0] - lh, 0)))
    x = int(np.clip(x, 0, max(img.shape[1] - tw - 4, 0)))
    cv2.rectangle(img, (x, y_top), (x + tw + 4, y_top + lh), BOX_COLOR, -1)
    cv2.putText(img, text, (x + 2, y_top + th + 2), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return y_top + lh
