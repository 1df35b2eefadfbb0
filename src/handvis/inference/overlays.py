"""Overlays: each joint's visibility probability as colour, the threshold's decision as shape.

- colour for probability v (``vis_color``): a diverging map from vermillion (0, occluded) through
  light grey (0.5, undecided) to blue (1, visible). Vermillion and blue stay apart for the
  common colour-vision deficiencies (unlike red and green), and every value is a clear,
  light-or-saturated colour (no olive or brown midpoint);
- shape for the decision at ``threshold``: a filled disc = visible, a ring = occluded; every
  marker and bone has a dark outline, so it reads on skin, green screens, white and black;
- joints the model says are outside the frame (presence below 0.5, when the model predicts
  presence) get a small grey ring with a dot; bones take the colour of the lower of their joints;
- the box is RGB (0, 200, 255) with the label "R 0.93 #2": R/L = right/left hand, then the
  detector's score, then the track id in videos;
- without keypoints the 21 probabilities are a bar chart (one bar per joint, grouped wrist |
  thumb | index | middle | ring | pinky, the threshold as a white line), placed beside the
  box where it covers no other hand, else inside the box;
- a legend in the bottom-left corner explains all of the above.

Sizes (markers, lines, text, legend) scale with the image, and markers also with the hand, so
overlays read on 256 px crops and on 1080x1920 video alike. ``scale_for(image)`` is the factor.

All functions take and return RGB uint8 images; OpenCV only draws.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from handvis.joints import BONES, NUM_JOINTS, VISIBLE_THRESHOLD

BOX_COLOR = (0, 200, 255)
OUTSIDE_COLOR = (150, 150, 150)
OUTLINE_COLOR = (20, 20, 20)
OCCLUDED_COLOR = (213, 94, 0)  # vermillion (Okabe-Ito)
VISIBLE_COLOR = (0, 114, 178)  # blue (Okabe-Ito)
# Anchors of the diverging colour map (probability, RGB); linear in between.
_CMAP_AT = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
_CMAP_RGB = np.array([OCCLUDED_COLOR, (238, 160, 105), (232, 232, 232), (120, 178, 226), VISIBLE_COLOR], float)
JOINT_GROUPS = ([0], [1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12], [13, 14, 15, 16], [17, 18, 19, 20])
GROUP_LETTERS = "WTIMRP"  # wrist, thumb, index, middle, ring, pinky
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_AA = cv2.LINE_AA


def vis_color(v: float) -> tuple[int, int, int]:
    """RGB colour of a joint with visibility probability ``v`` in [0, 1] (clipped)."""
    v = float(np.clip(v, 0.0, 1.0))
    return tuple(int(round(float(np.interp(v, _CMAP_AT, _CMAP_RGB[:, c])))) for c in range(3))


def scale_for(image_or_shape) -> float:
    """Drawing scale of an image: 1 at 512 px on the longer side, in [0.75, 4]."""
    shape = getattr(image_or_shape, "shape", image_or_shape)
    return float(np.clip(max(shape[0], shape[1]) / 512.0, 0.75, 4.0))


@dataclass
class _Sizes:
    """Pixel sizes for one hand: radius of a joint marker, bone width, outline, box line, font."""

    radius: int
    bone: int
    outline: int
    box: int
    font: float
    text: int

    @classmethod
    def of(cls, img: np.ndarray, box: np.ndarray) -> "_Sizes":
        s = scale_for(img)
        hand = max(float(box[2] - box[0]), float(box[3] - box[1]), 1.0)
        # hand / 22: a finger's joints are about hand / 12 apart, so the discs of a 50-110 px hand in a
        # 1080p frame stay apart instead of covering the fingers they label
        radius = int(round(np.clip(min(5.0 * s, hand / 22.0), 3, 5.0 * s)))
        bone = int(round(np.clip(min(2.0 * s, hand / 40.0), 1, 2.0 * s)))
        font = float(np.clip(min(0.5 * s, hand / 110.0), 0.35, 0.5 * s))  # a small hand gets a small tag
        return cls(radius=radius, bone=bone, outline=max(1, int(round(radius / 4))), box=int(np.clip(round(min(1.5 * s, hand / 25.0)), 2, max(2.0, 1.5 * s))),
                   font=font, text=max(1, int(round(font * 2))))


def draw_hands(image_rgb: np.ndarray, hands: Sequence, *, threshold: float = VISIBLE_THRESHOLD, bones: bool = True,
               legend: bool = True, presence_threshold: float = 0.5) -> np.ndarray:
    """A copy of ``image_rgb`` (H, W, 3) uint8 with every hand (HandResult-like) drawn on it.

    Bar panels (hands without keypoints) avoid the other hands' boxes and each other.
    """
    img = np.ascontiguousarray(image_rgb.copy())
    boxes = [np.asarray(h.box, np.float64).reshape(4) for h in hands]
    taken: list[tuple[int, int, int, int]] = []  # labels and bar panels drawn so far
    for i, hand in enumerate(hands):
        others = [tuple(int(round(v)) for v in b) for j, b in enumerate(boxes) if j != i]
        taken += draw_hand(img, hand, threshold=threshold, bones=bones, presence_threshold=presence_threshold,
                           others=others, taken=taken)
    if legend:
        draw_legend(img, threshold=threshold, keypoints=any(h.keypoints is not None for h in hands),
                    bars=any(h.keypoints is None for h in hands),
                    presence=any(getattr(h, "presence", None) is not None for h in hands),
                    track=any(getattr(h, "track_id", None) is not None for h in hands))
    return img


def draw_hand(img: np.ndarray, hand, *, threshold: float = VISIBLE_THRESHOLD, bones: bool = True,
              presence_threshold: float = 0.5, others: Sequence[tuple[int, int, int, int]] = (),
              taken: Sequence[tuple[int, int, int, int]] = ()) -> list[tuple[int, int, int, int]]:
    """Draw one hand in place: box + label, then skeleton (or the per-joint bars).

    ``others``: the other hands' boxes, which the bars keep off; ``taken``: labels and bar panels
    already drawn, which the label and the bars keep off (rectangles x0, y0, x1, y1).
    Returns the rectangles drawn besides the box (label, and bar panel when bars were drawn).
    """
    vis = np.asarray(hand.visibility, np.float64).reshape(NUM_JOINTS)
    box = np.asarray(hand.box, np.float64).reshape(4)
    size = _Sizes.of(img, box)
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    cv2.rectangle(img, (x0, y0), (x1, y1), BOX_COLOR, size.box, _AA)
    label_rect = _label(img, box_label(hand), (x0, y0, x1, y1), size, taken)
    if hand.keypoints is None:
        avoid = list(others) + list(taken) + [label_rect]
        return [label_rect, draw_joint_bars(img, vis, box, threshold=threshold, avoid=avoid)]
    kp = np.asarray(hand.keypoints, np.float64).reshape(NUM_JOINTS, 2)
    presence = getattr(hand, "presence", None)
    outside = (np.zeros(NUM_JOINTS, bool) if presence is None
               else np.asarray(presence, np.float64).reshape(NUM_JOINTS) < presence_threshold)
    pts = [(int(round(x)), int(round(y))) for x, y in kp]
    if bones:
        for a, b in BONES:  # dark outlines first, so no bone's outline covers another's colour
            if size.bone >= 2 and not (outside[a] or outside[b]):
                cv2.line(img, pts[a], pts[b], OUTLINE_COLOR, size.bone + 2 * size.outline, _AA)
        for a, b in BONES:
            if outside[a] or outside[b]:
                cv2.line(img, pts[a], pts[b], OUTSIDE_COLOR, 1, _AA)
            else:
                cv2.line(img, pts[a], pts[b], vis_color(min(vis[a], vis[b])), size.bone, _AA)
    for j, p in enumerate(pts):
        if outside[j]:
            draw_marker(img, p, None, size.radius, size.outline)
        else:
            draw_marker(img, p, vis[j], size.radius, size.outline, visible=vis[j] >= threshold)
    return [label_rect]


def box_label(hand) -> str:
    """'R 0.93' (side, detector score), plus ' #2' (track id) in videos."""
    label = f"{'R' if hand.is_right else 'L'} {float(hand.score):.2f}"
    if getattr(hand, "track_id", None) is not None:
        label += f" #{hand.track_id}"
    return label


def draw_marker(img: np.ndarray, centre: tuple[int, int], v: float | None, radius: int, outline: int, *,
                visible: bool = True) -> None:
    """One joint marker in place: a filled disc (visible), a ring (occluded), or grey (v None: outside).

    Disc: colour inside ``radius`` with a dark outline around it. Ring: the same, with its
    centre (inside radius/2) given back to the image at half brightness, so it reads as hollow.
    Outside: a thin grey ring with a grey dot.
    """
    if v is None:
        cv2.circle(img, centre, radius, OUTSIDE_COLOR, 1, _AA)
        cv2.circle(img, centre, max(1, radius // 4), OUTSIDE_COLOR, -1, cv2.LINE_8)
        return
    hole = int(radius // 2) if not visible else 0
    cx, cy = centre
    y0, y1 = max(cy - hole, 0), min(cy + hole + 1, img.shape[0])
    x0, x1 = max(cx - hole, 0), min(cx + hole + 1, img.shape[1])
    before = img[y0:y1, x0:x1].copy() if hole else None  # (empty when the joint is off the image)
    cv2.circle(img, centre, radius + outline, OUTLINE_COLOR, -1, _AA)
    cv2.circle(img, centre, radius, vis_color(v), -1, _AA)
    if hole:
        cv2.circle(img, centre, hole, OUTLINE_COLOR, max(1, outline), _AA)  # inner outline
        if y1 > y0 and x1 > x0:  # (a joint off the image has no hole to give back)
            yy, xx = np.mgrid[y0:y1, x0:x1]
            inside = (yy - cy) ** 2 + (xx - cx) ** 2 < (hole - max(1, outline)) ** 2
            img[y0:y1, x0:x1][inside] = before[inside] // 2  # the image shows through, dimmed


def _overlaps(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def bars_size(box: np.ndarray, image_shape) -> tuple[int, int, int]:
    """(bar width, panel width, panel height) in px for a hand box: about the box's width, readable."""
    s = scale_for(image_shape)
    box_w = max(float(box[2] - box[0]), 1.0)
    bar_w = int(np.clip(round(box_w * 0.7 / (NUM_JOINTS + 5)), max(2, round(2 * s)), max(3, round(6 * s))))
    gap, pad = max(2, bar_w // 2), max(2, bar_w // 2)
    width = 2 * pad + NUM_JOINTS * bar_w + (len(JOINT_GROUPS) - 1) * gap
    return bar_w, width, int(round(width * 0.45))


def place_panel(size: tuple[int, int], box: np.ndarray, image_shape,
                avoid: Sequence[tuple[int, int, int, int]] = ()) -> tuple[int, int, int, int]:
    """Where a (width, height) panel goes: right of, left of, below, above ``box``, else inside it.

    The first candidate that lies inside the image and overlaps nothing in ``avoid`` wins.
    """
    w, h = size
    h_img, w_img = image_shape[:2]
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    m = 3
    candidates = [(x1 + m, y0), (x0 - m - w, y0), (x0, y1 + m), (x0, y0 - m - h),
                  (x1 + m, y1 - h), (x0 - m - w, y1 - h), (x1 - w, y1 + m), (x1 - w, y0 - m - h)]
    for px, py in candidates:
        rect = (px, py, px + w, py + h)
        if px >= 0 and py >= 0 and rect[2] <= w_img and rect[3] <= h_img and not any(_overlaps(rect, a) for a in avoid):
            return rect
    # inside the box (bottom left), kept on the image
    px = int(np.clip(max(x0, 0) + m, 0, max(w_img - w, 0)))
    py = int(np.clip(min(y1, h_img) - m - h, 0, max(h_img - h, 0)))
    return px, py, px + w, py + h


def draw_joint_bars(img: np.ndarray, vis: np.ndarray, box: np.ndarray, *, threshold: float = VISIBLE_THRESHOLD,
                    avoid: Sequence[tuple[int, int, int, int]] = ()) -> tuple[int, int, int, int]:
    """Draw the 21 probabilities as bars next to ``box`` (in place); return the panel rectangle.

    Bars are grouped wrist | thumb | index | middle | ring | pinky, left to right, in the
    overlay's colours, on a darkened panel; the white line is the threshold.
    """
    bar_w, width, height = bars_size(box, img.shape)
    px, py, qx, qy = place_panel((width, height), box, img.shape, avoid)
    gap = pad = max(2, bar_w // 2)
    roi = img[py:qy, px:qx]
    roi[:] = (roi.astype(np.float32) * 0.3).astype(np.uint8)  # darken the background for contrast
    letters = height >= 28
    font = 0.3 * height / 28
    (_, th), _ = cv2.getTextSize("W", _FONT, font, 1)
    bottom = qy - pad - (th + pad if letters else 0)
    full = bottom - (py + pad)
    x = px + pad
    for gi, group in enumerate(JOINT_GROUPS):
        gx = x
        for j in group:
            v = float(np.clip(vis[j], 0.0, 1.0))
            top = bottom - max(int(round(v * full)), 1)
            cv2.rectangle(img, (x, top), (x + bar_w - 2, bottom), vis_color(v), -1)
            x += bar_w
        if letters:
            cv2.putText(img, GROUP_LETTERS[gi], (gx, qy - pad), _FONT, font, (230, 230, 230), 1, _AA)
        x += gap if gi < len(JOINT_GROUPS) - 1 else 0
    ty = bottom - int(round(threshold * full))
    cv2.line(img, (px + 1, ty), (qx - 2, ty), (255, 255, 255), 1)
    return px, py, qx, qy


def legend_rows(threshold: float = VISIBLE_THRESHOLD, *, keypoints: bool = True, bars: bool = False, presence: bool = False,
                track: bool = False) -> list[str]:
    """The legend's text, row by row (the colour bar row first)."""
    rows = ["visibility: occluded 0 ... 1 visible"]
    if keypoints:
        rows.append(f"disc: visible (p >= {threshold:.2f})   ring: occluded" + ("   grey: outside" if presence else ""))
    if bars:
        rows.append("bars: joints W T I M R P (wrist..pinky), white line = threshold")
    rows.append("box: R/L = right/left hand, detector score" + (", #track" if track else ""))
    return rows


def draw_legend(img: np.ndarray, *, threshold: float = VISIBLE_THRESHOLD, keypoints: bool = True, bars: bool = False,
                presence: bool = False, track: bool = False) -> tuple[int, int, int, int] | None:
    """The legend (colour bar, marker shapes, box label) bottom-left, in place; returns its rectangle.

    It scales with the image, takes at most 38 % of its width and 25 % of its height, and is left out on images
    too small to hold it readably (None).
    """
    h, w = img.shape[:2]
    rows = legend_rows(threshold, keypoints=keypoints, bars=bars, presence=presence, track=track)
    base = 0.35  # font scale at 1x
    (tw, th), _ = cv2.getTextSize(max(rows[1:], key=len), _FONT, base, 1)
    pad, line = 6, th + 10
    unit_w = 2 * pad + max(tw, 240)
    unit_h = 2 * pad + line * len(rows)
    s = min(scale_for(img) * 0.7, 0.38 * w / unit_w, 0.25 * h / unit_h)
    if s < 0.55:
        return None
    font, thick = base * s, max(1, int(round(s)))
    pad_s, line_s = int(round(pad * s)), int(round(line * s))
    pw, ph = int(round(unit_w * s)), int(round(unit_h * s))
    x0, y0 = int(round(4 * s)), h - ph - int(round(4 * s))
    roi = img[y0:y0 + ph, x0:x0 + pw]
    roi[:] = (roi.astype(np.float32) * 0.25).astype(np.uint8)
    white = (240, 240, 240)
    th_s = int(round(th * s))
    # row 0: "occluded" [colour bar with the threshold tick] "visible"
    y = y0 + pad_s + th_s
    cv2.putText(img, "occluded", (x0 + pad_s, y), _FONT, font, white, thick, _AA)
    (ow, _), _ = cv2.getTextSize("occluded", _FONT, font, thick)
    (vw, _), _ = cv2.getTextSize("visible", _FONT, font, thick)
    bx0, bx1 = x0 + 2 * pad_s + ow, x0 + pw - 2 * pad_s - vw
    for i in range(bx0, bx1):
        cv2.line(img, (i, y - th_s), (i, y), vis_color((i - bx0) / max(bx1 - bx0 - 1, 1)), 1)
    tx = bx0 + int(round(threshold * (bx1 - bx0)))
    cv2.line(img, (tx, y - th_s - 2), (tx, y + 2), white, thick)
    cv2.putText(img, "visible", (bx1 + pad_s, y), _FONT, font, white, thick, _AA)
    r = max(2, th_s // 2)
    for k, text in enumerate(rows[1:], start=1):
        y = y0 + pad_s + th_s + k * line_s
        if text.startswith("disc"):  # the marker shapes themselves, in front of their words
            draw_marker(img, (x0 + pad_s + r, y - th_s // 2), 1.0, r, max(1, r // 4), visible=True)
            x = x0 + pad_s + 3 * r
            parts = text.split("   ")
            for part in parts:
                if part.startswith("ring"):
                    draw_marker(img, (x + r, y - th_s // 2), 0.0, r, max(1, r // 4), visible=False)
                    x += 3 * r
                if part.startswith("grey"):
                    draw_marker(img, (x + r, y - th_s // 2), None, r, max(1, r // 4))
                    x += 3 * r
                word = part.split(": ", 1)[1]
                cv2.putText(img, word, (x, y), _FONT, font, white, thick, _AA)
                (ww, _), _ = cv2.getTextSize(word + "  ", _FONT, font, thick)
                x += ww
        elif text.startswith("box"):
            sample = "R 0.93" + (" #2" if track else "")
            (sw, _), _ = cv2.getTextSize(sample, _FONT, font, thick)
            cv2.rectangle(img, (x0 + pad_s, y - th_s - 2), (x0 + pad_s + sw + 4, y + 3), BOX_COLOR, -1)
            cv2.putText(img, sample, (x0 + pad_s + 2, y), _FONT, font, (0, 0, 0), thick, _AA)
            cv2.putText(img, text.split(": ", 1)[1], (x0 + 2 * pad_s + sw + 4, y), _FONT, font, white, thick, _AA)
        else:
            cv2.putText(img, text, (x0 + pad_s, y), _FONT, font, white, thick, _AA)
    return x0, y0, x0 + pw, y0 + ph


def _label(img: np.ndarray, text: str, box: tuple[int, int, int, int], size: _Sizes,
           avoid: Sequence[tuple[int, int, int, int]] = ()) -> tuple[int, int, int, int]:
    """Draw ``text`` on a filled tag at the box's top-left corner; return the tag's rectangle.

    Above the box when there is room and no earlier label is there, else below it, else just
    inside its top edge; always on the image.
    """
    (tw, th), base = cv2.getTextSize(text, _FONT, size.font, size.text)
    h_img, w_img = img.shape[:2]
    x0, y0, _, y1 = box
    lw, lh = tw + 4, th + base + 4
    x = int(np.clip(x0, 0, max(w_img - lw, 0)))
    rect = None
    for y_top in (y0 - lh, y1 + 1, y0):
        cand = (x, int(np.clip(y_top, 0, max(h_img - lh, 0))), x + lw, int(np.clip(y_top, 0, max(h_img - lh, 0))) + lh)
        if 0 <= y_top <= h_img - lh and not any(_overlaps(cand, a) for a in avoid):
            rect = cand
            break
    if rect is None:
        y_top = int(np.clip(y0 - lh if y0 - lh >= 0 else y0, 0, max(h_img - lh, 0)))
        rect = (x, y_top, x + lw, y_top + lh)
    cv2.rectangle(img, rect[:2], rect[2:], BOX_COLOR, -1)
    cv2.putText(img, text, (rect[0] + 2, rect[1] + th + 2), _FONT, size.font, (0, 0, 0), size.text, _AA)
    return rect
