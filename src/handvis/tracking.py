"""Hands across video frames: box association, track ids and temporal smoothing of visibility.

Association is greedy on IoU (highest first) and never pairs a left with a right
hand; with the few hands of a frame greedy equals the optimal assignment in all
but contrived cases and needs no solver. A track that is not matched for more
than ``max_age`` processed frames is dropped; its id is never reused.

Smoothing is an exponential moving average of the per-joint logits:
``s_t = alpha * s_(t-1) + (1 - alpha) * l_t``, with ``alpha = smoothing`` in [0, 1);
0 turns it off. Averaging logits rather than probabilities keeps confident frames
confident. The paper names temporally consistent visibility as future work; this
is the simplest such filter, per processed frame (so it depends on --frame-skip).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ConfigError
from .pipeline import HandResult

_EPS = 1e-6


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes a (N, 4) and b (M, 4), xyxy -> (N, M)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), _EPS, 1 - _EPS)
    return np.log(p / (1 - p))


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))


@dataclass
class Track:
    track_id: int
    box: np.ndarray
    is_right: bool
    logits: np.ndarray  # (21,) smoothed visibility logits
    last_frame: int
    hits: int = 1


class HandTracker:
    """Assigns track ids to each frame's hands and smooths their visibility.

    Args:
        iou_threshold: least IoU between a track's last box and a new box to match.
        max_age: processed frames a track survives without a match.
        smoothing: EMA factor alpha in [0, 1) on visibility logits (0 = off).
    """

    def __init__(self, iou_threshold: float = 0.3, max_age: int = 10, smoothing: float = 0.0):
        if not 0.0 <= smoothing < 1.0:
            raise ConfigError(f"smoothing must be in [0, 1), got {smoothing}", field="smoothing")
        self.iou_threshold = float(iou_threshold)
        self.max_age = int(max_age)
        self.smoothing = float(smoothing)
        self.tracks: list[Track] = []
        self.next_id = 0
        self.step = 0  # processed frames so far

    def update(self, hands: list[HandResult]) -> list[HandResult]:
        """Match ``hands`` (one frame) to tracks; set track_id and smoothed visibility in place."""
        self.step += 1
        pairs = self._associate(hands)
        matched_hands = {h for h, _ in pairs}
        for h_idx, t_idx in pairs:
            hand, track = hands[h_idx], self.tracks[t_idx]
            raw = np.asarray(hand.visibility, np.float64)
            track.logits = self.smoothing * track.logits + (1.0 - self.smoothing) * logit(raw)
            track.box, track.last_frame, track.hits = hand.box.copy(), self.step, track.hits + 1
            hand.track_id = track.track_id
            if self.smoothing > 0:
                hand.visibility_raw = raw
                hand.visibility = sigmoid(track.logits)
        for h_idx, hand in enumerate(hands):
            if h_idx in matched_hands:
                continue
            track = Track(self.next_id, hand.box.copy(), hand.is_right, logit(hand.visibility), self.step)
            self.next_id += 1
            self.tracks.append(track)
            hand.track_id = track.track_id
        self.tracks = [t for t in self.tracks if self.step - t.last_frame <= self.max_age]
        return hands

    def restore(self, hands: list[HandResult]) -> None:
        """Replay one already processed frame (read back from a results file) without re-predicting.

        ``hands`` carry their stored track ids and (smoothed) visibility.
        """
        self.step += 1
        by_id = {t.track_id: t for t in self.tracks}
        for hand in hands:
            if hand.track_id is None:
                continue
            tid = int(hand.track_id)
            if tid in by_id:
                t = by_id[tid]
                t.box, t.logits, t.last_frame, t.hits = hand.box.copy(), logit(hand.visibility), self.step, t.hits + 1
            else:
                t = Track(tid, hand.box.copy(), hand.is_right, logit(hand.visibility), self.step)
                self.tracks.append(t)
                by_id[tid] = t
            self.next_id = max(self.next_id, tid + 1)
        self.tracks = [t for t in self.tracks if self.step - t.last_frame <= self.max_age]

    def _associate(self, hands: list[HandResult]) -> list[tuple[int, int]]:
        if not hands or not self.tracks:
            return []
        iou = box_iou(np.stack([h.box for h in hands]), np.stack([t.box for t in self.tracks]))
        same_side = np.array([[h.is_right == t.is_right for t in self.tracks] for h in hands])
        iou = np.where(same_side, iou, -1.0)
        pairs, used_h, used_t = [], set(), set()
        for flat in np.argsort(-iou, axis=None):
            h, t = divmod(int(flat), iou.shape[1])
            if iou[h, t] < self.iou_threshold:
                break
            if h in used_h or t in used_t:
                continue
            pairs.append((h, t))
            used_h.add(h)
            used_t.add(t)
        return pairs
