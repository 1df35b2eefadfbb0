"""Hands across video frames: track ids that hold, sides that agree, smoothed visibility.

Per processed frame (``assign``):

1. Duplicates go: hand detectors (MediaPipe in video mode in particular) report one hand
   twice; of two boxes with IoU above ``dedupe_iou`` (or keypoints within 15 % of the hand's
   size) the one with the higher score stays.
2. Association: each track predicts its box with a constant-velocity model (velocity is an
   average of its last moves, so a hand that left the detector for a few frames is looked
   for where it went). A hand and a track are a candidate pair when the hand's centre lies
   within ``gate`` track sizes of the prediction (the gate widens with every frame the track
   was not seen). Cost = centre distance / size + (1 - IoU) + mean keypoint distance / size
   (when both have keypoints) + 0.5 when the detector's side disagrees with the track's.
   Pairs are taken cheapest first (greedy; with the few hands of a frame it equals the
   optimal assignment in all but contrived cases and needs no solver).
3. Track memory: a track not matched for more than ``max_age`` processed frames is dropped;
   ids are never reused.
4. Sides: the detector's left/right label flips now and then, so a track's side is a
   score-weighted, decaying vote over its detections; each hand is given its track's side.
   With ``hands_per_side=1`` (one person, the default) a frame never holds two hands of one
   side: the hand whose track has the weaker vote takes the other side, and hands beyond
   one per side (the lowest scores) are dropped. Videos of several people:
   ``hands_per_side=None``.

``update(hands)`` does all of that plus smoothing for HandResults. Smoothing is an
exponential moving average of the per-joint logits: ``s_t = alpha * s_(t-1) + (1 - alpha) * l_t``,
with ``alpha = smoothing`` in [0, 1); 0 turns it off. Averaging logits rather than
probabilities keeps confident frames confident. The paper names temporally consistent
visibility as future work; this is the simplest such filter, per processed frame (so it
depends on --frame-skip). ``process_video`` calls ``assign`` on detections before the
network runs, so the crop of a hand is mirrored by its track's side, then ``smooth``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from handvis._check import check_int, check_number
from handvis.inference.pipeline import HandResult

_EPS = 1e-6
_SIDE_SWITCH = 1.5  # |side vote| beyond which a track's side follows the vote (about 2-3 confident labels)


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


def _centre(box: np.ndarray) -> np.ndarray:
    return np.array([(box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0])


def _size(box: np.ndarray) -> float:
    return max(float(box[2] - box[0]), float(box[3] - box[1]), 1.0)


@dataclass
class Track:
    track_id: int
    box: np.ndarray
    is_right: bool
    logits: np.ndarray | None  # (21,) smoothed visibility logits, None until the first prediction
    last_frame: int
    hits: int = 1
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))  # px per processed frame
    side_vote: float = 0.0  # > 0 right, < 0 left (score-weighted, decaying); is_right follows it with hysteresis
    keypoints: np.ndarray | None = None  # (21, 2) at the last match

    def predicted_box(self, step: int) -> np.ndarray:
        shift = self.velocity * min(step - self.last_frame, 10)  # do not extrapolate far
        return self.box + np.concatenate([shift, shift])


class HandTracker:
    """Assigns track ids and consistent sides to each frame's hands and smooths their visibility.

    Args:
        iou_threshold: a pair whose IoU is below this must be close by centre (inside the gate).
        max_age: processed frames a track survives without a match (at 60 fps, 30 = half a second).
        smoothing: EMA factor alpha in [0, 1) on visibility logits (0 = off).
        gate: how far (in track sizes) a hand may be from a track's predicted centre, one frame on.
        hands_per_side: most hands per side in one frame (1: one person); None = no limit.
        dedupe_iou: boxes of one frame overlapping more than this are one hand.
    """

    def __init__(self, iou_threshold: float = 0.3, max_age: int = 30, smoothing: float = 0.0, *,
                 gate: float = 1.0, hands_per_side: int | None = 1, dedupe_iou: float = 0.5):
        self.iou_threshold = check_number(iou_threshold, "iou_threshold", minimum=0.0, maximum=1.0)
        self.max_age = check_int(max_age, "max_age", minimum=0)
        self.smoothing = check_number(smoothing, "smoothing", minimum=0.0, below=1.0)
        self.gate = check_number(gate, "gate", minimum=0.0, allow_inf=True)
        self.hands_per_side = None if hands_per_side is None else check_int(hands_per_side, "hands_per_side",
                                                                             minimum=1)
        self.dedupe_iou = check_number(dedupe_iou, "dedupe_iou", minimum=0.0, maximum=1.0)
        self.tracks: list[Track] = []
        self.next_id = 0
        self.step = 0  # processed frames so far
        self.dropped = 0  # duplicate or surplus hands removed so far

    # -- association -----------------------------------------------------------------------
    def assign(self, hands: list) -> list[int]:
        """Associate one frame's hands (Detection or HandResult) with tracks, in place.

        Removes duplicates and surplus hands from ``hands``, sets each remaining hand's
        ``is_right`` to its track's side, and returns their track ids (same order).
        """
        self.step += 1
        hands[:] = self._dedupe(hands)
        pairs = self._associate(hands)
        ids: list[int | None] = [None] * len(hands)
        for h_idx, t_idx in pairs:
            self._match(self.tracks[t_idx], hands[h_idx])
            ids[h_idx] = self.tracks[t_idx].track_id
        for h_idx, hand in enumerate(hands):
            if ids[h_idx] is None:
                track = Track(self.next_id, np.asarray(hand.box, np.float64).copy(), bool(hand.is_right), None,
                              self.step, side_vote=(1.0 if hand.is_right else -1.0) * max(float(hand.score), 0.1),
                              keypoints=_kp(hand))
                self.next_id += 1
                self.tracks.append(track)
                ids[h_idx] = track.track_id
        by_id = {t.track_id: t for t in self.tracks}
        keep = self._sides(hands, [by_id[i] for i in ids])
        hands[:] = [hands[k] for k in keep]
        self.tracks = [t for t in self.tracks if self.step - t.last_frame <= self.max_age]
        return [ids[k] for k in keep]

    def _dedupe(self, hands: list) -> list:
        order = sorted(range(len(hands)), key=lambda i: -float(hands[i].score))
        kept: list = []
        for i in order:
            h = hands[i]
            if any(self._same_hand(h, k) for k in kept):
                self.dropped += 1
                continue
            kept.append(h)
        return [h for h in hands if any(h is k for k in kept)]

    def _same_hand(self, a, b) -> bool:
        box_a, box_b = np.asarray(a.box, np.float64), np.asarray(b.box, np.float64)
        if box_iou(box_a, box_b)[0, 0] > self.dedupe_iou:
            return True
        ka, kb = _kp(a), _kp(b)
        if ka is not None and kb is not None:
            return float(np.linalg.norm(ka - kb, axis=1).mean()) < 0.15 * min(_size(box_a), _size(box_b))
        return False

    def _associate(self, hands: list) -> list[tuple[int, int]]:
        if not hands or not self.tracks:
            return []
        cost = np.full((len(hands), len(self.tracks)), np.inf)
        for ti, t in enumerate(self.tracks):
            age = self.step - t.last_frame
            pred = t.predicted_box(self.step)
            size = _size(t.box)
            gate = self.gate * (1.0 + 0.25 * (age - 1))  # a hand unseen for a while may have gone further
            side = t.side_vote >= 0
            for hi, h in enumerate(hands):
                box = np.asarray(h.box, np.float64)
                iou = float(box_iou(box, pred)[0, 0])
                dist = float(np.linalg.norm(_centre(box) - _centre(pred))) / size
                if iou < self.iou_threshold and dist > gate:
                    continue
                if max(_size(box), size) > 2.5 * min(_size(box), size):  # a different object, not this hand
                    continue
                c = dist + (1.0 - iou) + (0.5 if bool(h.is_right) != side else 0.0)
                kp, tkp = _kp(h), t.keypoints
                if kp is not None and tkp is not None:
                    c += float(np.linalg.norm(kp - (tkp + t.velocity * min(age, 10)), axis=1).mean()) / size
                cost[hi, ti] = c
        pairs, used_h, used_t = [], set(), set()
        for flat in np.argsort(cost, axis=None):
            h, t = divmod(int(flat), cost.shape[1])
            if not np.isfinite(cost[h, t]):
                break
            if h in used_h or t in used_t:
                continue
            pairs.append((h, t))
            used_h.add(h)
            used_t.add(t)
        return pairs

    def _match(self, track: Track, hand) -> None:
        box = np.asarray(hand.box, np.float64)
        age = max(self.step - track.last_frame, 1)
        move = (_centre(box) - _centre(track.box)) / age
        track.velocity = move if track.hits == 1 else 0.5 * track.velocity + 0.5 * move
        track.box, track.last_frame, track.hits = box.copy(), self.step, track.hits + 1
        track.keypoints = _kp(hand)
        # decaying vote: a long history of "right" is not undone by one "left" label
        track.side_vote = 0.9 * track.side_vote + (1.0 if hand.is_right else -1.0) * max(float(hand.score), 0.1)
        if abs(track.side_vote) >= _SIDE_SWITCH and (track.side_vote > 0) != track.is_right:
            track.is_right = track.side_vote > 0  # hysteresis: one odd label does not flip the side

    def _sides(self, hands: list, tracks: list[Track]) -> list[int]:
        """Give each hand its track's side; enforce hands_per_side; return the indices kept."""
        keep = list(range(len(hands)))
        for hand, track in zip(hands, tracks):
            hand.is_right = track.is_right
        if self.hands_per_side is None:
            return keep
        limit = self.hands_per_side
        if len(keep) > 2 * limit:  # more hands than one person has: keep the best-scored
            keep = sorted(keep, key=lambda i: -float(hands[i].score))[:2 * limit]
            self.dropped += len(hands) - len(keep)
        for side in (True, False):
            same = [i for i in keep if hands[i].is_right == side]
            other = sum(1 for i in keep if hands[i].is_right != side)
            # the least certain hands of a crowded side (shortest, weakest vote) move to the other side
            for i in sorted(same, key=lambda i: (tracks[i].hits, abs(tracks[i].side_vote)))[:max(len(same) - limit, 0)]:
                if other < limit:
                    hands[i].is_right = tracks[i].is_right = not side
                    tracks[i].side_vote = (1.0 if not side else -1.0) * _SIDE_SWITCH
                    other += 1
        return sorted(keep)

    # -- smoothing ----------------------------------------------------------------------
    def smooth(self, hands: list[HandResult], ids: list[int]) -> list[HandResult]:
        """Set track ids and the smoothed visibility of one frame's predicted hands (after ``assign``)."""
        by_id = {t.track_id: t for t in self.tracks}
        for hand, tid in zip(hands, ids):
            hand.track_id = tid
            track = by_id.get(tid)
            raw = np.asarray(hand.visibility, np.float64)
            if track is None:
                continue
            if track.logits is None:
                track.logits = logit(raw)
            else:
                track.logits = self.smoothing * track.logits + (1.0 - self.smoothing) * logit(raw)
            if self.smoothing > 0:
                hand.visibility_raw = raw
                hand.visibility = sigmoid(track.logits)
        return hands

    def update(self, hands: list[HandResult]) -> list[HandResult]:
        """``assign`` + ``smooth`` for one frame of HandResults, in place (and returned)."""
        ids = self.assign(hands)
        return self.smooth(hands, ids)

    def restore(self, hands: list[HandResult]) -> None:
        """Replay one already processed frame (read back from a results file) without re-predicting.

        ``hands`` carry their stored track ids, sides and (smoothed) visibility.
        """
        self.step += 1
        by_id = {t.track_id: t for t in self.tracks}
        for hand in hands:
            if hand.track_id is None:
                continue
            tid = int(hand.track_id)
            if tid in by_id:
                t = by_id[tid]
                self._match(t, hand)
                t.logits = logit(hand.visibility)
            else:
                t = Track(tid, hand.box.copy(), hand.is_right, logit(hand.visibility), self.step,
                          side_vote=(1.0 if hand.is_right else -1.0) * max(float(hand.score), 0.1),
                          keypoints=_kp(hand))
                self.tracks.append(t)
                by_id[tid] = t
            self.next_id = max(self.next_id, tid + 1)
        self.tracks = [t for t in self.tracks if self.step - t.last_frame <= self.max_age]


def _kp(hand) -> np.ndarray | None:
    kp = getattr(hand, "keypoints", None)
    return None if kp is None else np.asarray(kp, np.float64).reshape(-1, 2)
