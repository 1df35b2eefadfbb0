"""A second look for hands the first pass missed: the hands found are painted out and MediaPipe
Hands looks at the whole frame again; a hand it finds then is kept only where MediaPipe's own
hand-presence score, read on the crop MediaPipe would take around those landmarks, is high.

Why: MediaPipe's palm detector keeps its strongest palms (non-maximum suppression, then
``max_num_hands``), so next to a clearly seen hand another one that touches something (a hand
resting on a knee beside a raised hand, a hand on an object) can lose every time, whatever the
threshold; with the found hands grey it has no rival. What the painted frame gives is not
trusted as it is: painting makes faces and forearms look like hands to the palm detector, and a
half-painted hand comes back as a fragment of itself. Each new hand is therefore re-read on the
*unpainted* frame by MediaPipe's landmark network (the PyTorch port in
``handvis.models.mediapipe_hand``), on the rotated square MediaPipe itself derives from 21
landmarks (``hand_roi``), and kept when its hand flag reaches ``min_presence`` (0.9). Feet and
faces look like hands to that network too (a foot of pose2sim-demo scores 0.91, a face of the
gesture photos 0.68), so where there is a person the caller also passes ``where``: `body` keeps a
new hand only off the person or at one of their wrists, the rule of its own whole-frame pass. With
both, on the 41 real photos of ``benchmarks/hands_found.py --presence`` the first pass's hands on
seen hands score 0.71-1.0, the second look's new hands on seen hands 0.96 and 0.97 and its one
false hand (a forearm) 0.39.

Passes (``LOOKS``): "masked" (the whole frame with the found hands painted out, repeated once
with what it found painted out too), "flipped" (the whole frame mirrored, nothing painted).
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

LOOKS = ("masked", "flipped")
MIN_PRESENCE = 0.9
ROI_SIZE = 224                                  # the landmark network's input
_ROI_POINTS = [0, 1, 2, 3, 5, 6, 9, 10, 13, 14, 17, 18]   # wrist, thumb base, each finger's MCP and PIP

Hand = tuple  # (keypoints (21, 2) px, score, is_right)


def hand_roi(keypoints: np.ndarray) -> tuple[np.ndarray, float, float]:
    """MediaPipe's hand crop from 21 landmarks (px): (centre (2,), side px, rotation rad clockwise).

    As MediaPipe's HandLandmarksToRect + RectTransformation: the hand is turned so that the wrist ->
    middle-knuckle direction (averaged with the index and ring knuckles) points up, the square is
    twice the extent of the palm and finger bases in that frame, shifted by 0.1 of their height
    towards the fingertips (MediaPipe's ``shift_y = -0.1``).
    """
    kp = np.asarray(keypoints, np.float64).reshape(21, 2)
    knuckles = ((kp[5] + kp[13]) / 2 + kp[9]) / 2
    d = knuckles - kp[0]
    angle = float(np.pi / 2 - np.arctan2(-d[1], d[0]))
    angle = (angle + np.pi) % (2 * np.pi) - np.pi
    c, s = np.cos(angle), np.sin(angle)
    to_hand = np.array([[c, s], [-s, c]])       # image -> the upright hand's frame
    pts = kp[_ROI_POINTS]
    mid = (pts.min(0) + pts.max(0)) / 2
    rp = (pts - mid) @ to_hand.T
    lo, hi = rp.min(0), rp.max(0)
    width, height = hi - lo
    centre_hand = (lo + hi) / 2 + np.array([0.0, -0.1 * height])   # MediaPipe's shift_y = -0.1
    centre = mid + centre_hand @ to_hand          # back to the image (to_hand is orthonormal)
    return centre, float(2.0 * max(width, height)), angle


def roi_to_image(centre, side: float, angle: float, size: int = ROI_SIZE) -> np.ndarray:
    """(2, 3) affine map from the pixels of a (size, size) ROI crop to image pixels."""
    c, s = np.cos(angle), np.sin(angle)
    k = side / size
    a = np.array([[c * k, -s * k], [s * k, c * k]])
    t = np.asarray(centre, np.float64) - a @ np.array([size / 2.0, size / 2.0])
    return np.hstack([a, t[:, None]])


def roi_crop(image_rgb: np.ndarray, centre, side: float, angle: float, size: int = ROI_SIZE) -> np.ndarray:
    """The rotated square (centre, side, angle clockwise) of the image as a (size, size, 3) crop,
    black outside the frame; the crop's up is the hand's up."""
    import cv2

    return cv2.warpAffine(np.ascontiguousarray(image_rgb), roi_to_image(centre, side, angle, size), (size, size),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT)


def paint_out(image_rgb: np.ndarray, hands: Sequence[np.ndarray], grow: float = 0.15,
              colour: int = 128) -> np.ndarray:
    """A copy of the image with each hand's landmark hull (grown by ``grow`` about its centre)
    filled grey."""
    import cv2

    out = image_rgb.copy()
    for kp in hands:
        hull = cv2.convexHull(np.asarray(kp, np.float32).reshape(-1, 1, 2)).reshape(-1, 2).astype(np.float64)
        centre = hull.mean(0)
        hull = centre + (hull - centre) * (1.0 + grow)
        cv2.fillConvexPoly(out, np.round(hull).astype(np.int32), (colour, colour, colour))
    return out


class HandPresence:
    """``presence(image_rgb, [keypoints (21, 2)]) -> (N,)``: MediaPipe's hand flag, read by its
    landmark network (handvis's PyTorch port, loaded on first use) on ``hand_roi`` of each hand."""

    def __init__(self):
        self._net = None

    def __call__(self, image_rgb: np.ndarray, hands: Sequence[np.ndarray]) -> np.ndarray:
        if not len(hands):
            return np.zeros(0)
        import torch  # noqa: PLC0415 (heavy; only when a second look finds something)

        if self._net is None:
            from handvis.models.mediapipe_hand import load_mediapipe_hand_backbone  # noqa: PLC0415

            self._net = load_mediapipe_hand_backbone()
        crops = np.stack([roi_crop(image_rgb, *hand_roi(kp)) for kp in hands])
        x = torch.as_tensor(crops).permute(0, 3, 1, 2).float() / 255.0
        with torch.inference_mode():
            return self._net(x, return_landmarks=True)[1]["hand_flag"].float().numpy().astype(np.float64)


def second_look(image_rgb: np.ndarray, found: Sequence[Hand], look: Callable[[np.ndarray], list[Hand]],
                presence: Callable[[np.ndarray, Sequence[np.ndarray]], np.ndarray], *,
                same_hand: Callable[[np.ndarray, np.ndarray], bool], looks: Sequence[str] = ("masked",),
                min_presence: float = MIN_PRESENCE, where: Callable[[np.ndarray], bool] | None = None
                ) -> list[Hand]:
    """New hands (keypoints, score, is_right) that ``look`` (MediaPipe Hands on a whole frame) finds
    on the passes ``looks`` and that are not one of ``found`` (``same_hand``) nor of each other,
    each where ``where(keypoints)`` allows (None: anywhere) and with presence >= ``min_presence``
    on the unpainted image."""
    unknown = [name for name in looks if name not in LOOKS]
    if unknown:
        raise ValueError(f"unknown second look {unknown[0]!r}; choose from {LOOKS}")
    known = [np.asarray(kp, np.float64) for kp, _, _ in found]
    new: list[Hand] = []

    def keep(cands: list[Hand]) -> bool:
        cands = [c for c in cands if (where is None or where(c[0])) and not any(same_hand(c[0], k) for k in known)]
        if not cands:
            return False
        ok = presence(image_rgb, [c[0] for c in cands]) >= min_presence
        added = False
        for cand, good in sorted(zip(cands, ok), key=lambda x: -x[0][1]):
            if good and not any(same_hand(cand[0], k) for k in known):
                new.append(cand)
                known.append(cand[0])
                added = True
        return added

    if "masked" in looks and known:
        for _ in range(2):  # the second round paints out what the first found as well
            if not keep(look(paint_out(image_rgb, known))):
                break
    if "flipped" in looks:
        w = image_rgb.shape[1]
        flipped = []
        for kp, score, right in look(np.ascontiguousarray(image_rgb[:, ::-1])):
            kp = kp.copy()
            kp[:, 0] = w - kp[:, 0]
            flipped.append((kp, score, not right))
        keep(flipped)
    return new
