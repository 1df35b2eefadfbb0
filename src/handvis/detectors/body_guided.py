"""Hands found through the body: MediaPipe Pose's wrists say where a person's hands are, and
MediaPipe Hands reads each hand in an upscaled crop around its wrist.

Why: hands in full-body footage are small (40-80 px in a 1080x1920 frame), too small for
MediaPipe's palm detector on the whole frame, which there finds feet and knees instead. On
pose2sim-demo's four cameras (400 frames, ``benchmarks/footage_detectors.py``) the whole-frame
detector has a hand at 181 of the 800 body wrists (242 of its 451 detections at a wrist), this
one at 619 (621 of its 654), for 2.5-2.7x the time per frame (122-128 against 48 ms on one core); on the
24 close-up photos of ``real-hands`` (12 at 1x and 2x) it finds a hand in 23 against 22.

Each frame:
1. MediaPipe Pose (on a downscaled copy: its network sees 256 px anyway) -> 33 body landmarks;
2. a square crop around each body wrist, sized by the forearm and the body's hand points,
   upscaled and given to a MediaPipe Hands of its own (one per side; in video mode it tracks);
3. MediaPipe Hands on the whole frame as well: where there is no person (close-up hands) it
   finds the hands; where there is one, a whole-frame hand is kept only if it lies off that
   person (another person's hand: MediaPipe Pose follows one person) or close to one of their
   wrists (a hand large enough for the palm detector); the rest (feet, knees) are dropped;
4. the same hand found twice is kept once (the higher score);
5. on still images, a second look (``second_look.py``): the hands found are painted out and
   MediaPipe Hands reads the whole frame again, so a hand that lost to a neighbour in the palm
   detector (a hand touching another or an object) is found; each such hand is kept only where
   MediaPipe's hand-presence score on its own crop is at least 0.9 and, as in step 3, off the
   person or at one of their wrists;
6. a hand at one of the person's wrists takes that wrist's side (``body_side``): MediaPipe Hands'
   handedness is read from the hand's look alone and often flips on a hand seen from the back,
   and a wrong side mirrors the embedded model's crop the wrong way (held-out renders: mAP 0.917
   -> 0.839, within-hand ROC-AUC 0.854 -> 0.731). ``benchmarks/hand_sides.py`` on pose2sim-demo,
   against the sides ``handvis capture`` settles by multi-view geometry (525 hand views): the
   handedness is wrong on 111 (51 % of cam01's), this rule on 57; MediaPipe Pose itself swaps the
   person's sides in 45 of cam02's views (a frontal pose, one arm raised), where the handedness
   was right.

``whole_frame="fallback"`` (what ``handvis capture`` uses) runs step 3 only on frames where the
body gives no wrist crop, as capture rejects wrong hands later by multi-view geometry.
"""
from __future__ import annotations

import numpy as np

from handvis.detectors.base import Detection
from handvis.detectors.mediapipe_hands import INSTALL_HINT, _import_hands, detection_from_landmarks, quiet_native_logs, \
    quiet_protobuf_deprecation
from handvis.detectors.second_look import LOOKS, MIN_PRESENCE, HandPresence, second_look

__all__ = ["BodyGuidedHandsDetector", "wrist_crop", "crop_square", "dedupe_hands", "body_side", "BODY_WRIST",
           "BODY_ELBOW", "BODY_HAND_POINTS", "NUM_BODY"]

BODY_WRIST = {"left": 15, "right": 16}      # MediaPipe Pose landmark indices (the person's sides)
BODY_ELBOW = {"left": 13, "right": 14}
BODY_HAND_POINTS = {"left": (17, 19, 21), "right": (18, 20, 22)}   # pinky, index, thumb
NUM_BODY = 33
WHOLE_FRAME_MODES = ("others", "fallback")


def wrist_crop(body: np.ndarray, side: str, shape: tuple[int, int], min_side: float) -> np.ndarray | None:
    """Square crop (4,) xyxy around one body wrist (body (33, 2) px), sized by the forearm and
    the hand points; None when that wrist is missing or the crop misses the frame (shape (H, W))."""
    wrist = body[BODY_WRIST[side]]
    if not np.all(np.isfinite(wrist)):
        return None
    hand_pts = body[list(BODY_HAND_POINTS[side])]
    tip = np.nanmean(hand_pts, axis=0) if np.isfinite(hand_pts).any() else np.full(2, np.nan)
    forearm = float(np.linalg.norm(wrist - body[BODY_ELBOW[side]]))
    reach = float(np.linalg.norm(tip - wrist)) if np.all(np.isfinite(tip)) else 0.0
    # a hand is about 0.7 forearm long; MediaPipe's hand points sit near the knuckles
    size = max(0.7 * forearm if np.isfinite(forearm) else 0.0, 2.2 * reach, min_side / 3.0)
    # centre on the palm (between the wrist and the hand points); generous margins because the
    # body's wrist lags fast hands and motion blur makes them look bigger
    centre = (wrist + tip) / 2.0 if np.all(np.isfinite(tip)) else wrist
    half = 1.6 * size
    h, w = shape
    x0, y0, x1, y1 = centre[0] - half, centre[1] - half, centre[0] + half, centre[1] + half
    if x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h:
        return None
    return np.array([x0, y0, x1, y1])


def body_side(keypoints: np.ndarray, body: np.ndarray) -> bool | None:
    """The side (True = right) of the body wrist a hand (keypoints (21, 2) px) is at, from body
    (33, 2) px; None when it is at neither wrist (further than half the hand's size from both) or
    about as near to both (hands together), where only the hand's own look can tell."""
    wrist = keypoints[0]
    size = max(float(np.ptp(keypoints, axis=0).max()), 1.0)
    d = {side: float(np.linalg.norm(wrist - body[BODY_WRIST[side]])) for side in ("left", "right")}
    d = {side: v for side, v in d.items() if np.isfinite(v)}
    if not d:
        return None
    near = min(d, key=d.get)
    if d[near] > 0.5 * size:
        return None
    other = d.get("right" if near == "left" else "left", np.inf)
    if other < 1.5 * d[near]:
        return None
    return near == "right"


def crop_square(image: np.ndarray, box: np.ndarray, size: int) -> tuple[np.ndarray, float, np.ndarray]:
    """Square crop of ``box`` (padded with black outside the frame) resized to ``size``.
    Returns (crop, scale in crop px per image px, top-left corner in the image)."""
    import cv2

    x0, y0 = int(np.floor(box[0])), int(np.floor(box[1]))
    side = int(np.ceil(max(box[2] - box[0], box[3] - box[1])))
    h, w = image.shape[:2]
    out = np.zeros((side, side, 3), np.uint8)
    sx0, sy0, sx1, sy1 = max(0, x0), max(0, y0), min(w, x0 + side), min(h, y0 + side)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = image[sy0:sy1, sx0:sx1]
    scale = size / side
    interp = cv2.INTER_LINEAR if scale > 1 else cv2.INTER_AREA
    return cv2.resize(out, (size, size), interpolation=interp), scale, np.array([x0, y0], float)


def _same_hand(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two (21, 2) keypoint sets are one hand found twice: joint for joint on it, or, as
    a point set, on it (the same hand read with the other chirality: thumb and pinky swapped)."""
    size = max(float(np.ptp(a, axis=0).max()), float(np.ptp(b, axis=0).max())) + 1.0
    if np.median(np.linalg.norm(a - b, axis=1)) <= 0.25 * size:
        return True
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    # pose2sim-demo cam01, 60 frames: such duplicates 0.09-0.25 of the hand's size, two hands >= 4.8
    return float(d.min(1).mean() + d.min(0).mean()) / 2 <= 0.3 * size


def dedupe_hands(cands: list[tuple[np.ndarray, float, bool]], most: int | None = None
                 ) -> list[tuple[np.ndarray, float, bool]]:
    """(keypoints (21, 2), score, looks_right) candidates, best first, without those that are a
    higher-scored one found again (``_same_hand``); at most ``most``."""
    cands = sorted(cands, key=lambda c: -c[1])
    keep: list[tuple[np.ndarray, float, bool]] = []
    for kp, score, right in cands:
        if not any(_same_hand(kp, k2) for k2, _, _ in keep):
            keep.append((kp, score, right))
    return keep[:most]


class _Hands:
    """One MediaPipe Hands -> [(keypoints (21, 2) px, score, looks_right)] for an image."""

    def __init__(self, hands_module, *, video: bool, max_hands: int, min_detection: float, min_tracking: float):
        self._hands = hands_module.Hands(static_image_mode=not video, max_num_hands=max_hands, model_complexity=1,
                                         min_detection_confidence=min_detection,
                                         min_tracking_confidence=min_tracking)

    def __call__(self, image_rgb: np.ndarray) -> list[tuple[np.ndarray, float, bool]]:
        h, w = image_rgb.shape[:2]
        res = self._hands.process(np.ascontiguousarray(image_rgb))
        out = []
        for lms, hd in zip(res.multi_hand_landmarks or [], res.multi_handedness or []):
            kp = np.array([[p.x * w, p.y * h] for p in lms.landmark], float)
            cat = hd.classification[0]
            det = detection_from_landmarks(kp, cat.label, float(cat.score))  # the detectors' side convention
            out.append((kp, det.score, det.is_right))
        return out

    def close(self) -> None:
        self._hands.close()


class BodyGuidedHandsDetector:
    """``detector(image_rgb) -> [Detection]``: hands found around MediaPipe Pose's wrists (module doc).

    Args:
        video: consecutive frames of one video (Pose and Hands track between frames).
        whole_frame: "others" (default) also keeps whole-frame hands off the person or near
            their wrists; "fallback" runs the whole frame only when the body gives no wrist crop.
        max_hands: most hands per image.
        min_detection, min_tracking: MediaPipe Hands' thresholds (low: a missed hand is lost).
        crop_size: side of the upscaled wrist crops; min_crop: smallest crop side in frame px.
        pose_scale: the frame is downscaled by this factor for MediaPipe Pose.
        second_look: passes of ``second_look.py`` run after the first ("masked", "flipped"); None
            (default) = ("masked",) on still images and none in video mode (each costs a
            whole-frame pass per frame, and trackers hold hands between frames).
        min_presence: the hand-presence score a hand found by a second look needs.

    After each call, ``body`` (33, 2) px (NaN where no person) and ``body_vis`` (33,) hold the
    frame's body landmarks and their visibility, and ``side_from_body`` says for each hand whether
    its side came from the body (else from MediaPipe's handedness), ``looks_right`` what
    MediaPipe's handedness says and ``from_second_look`` whether a second look found it.
    """

    def __init__(self, *, video: bool = False, whole_frame: str = "others", max_hands: int = 4,
                 min_detection: float = 0.2, min_tracking: float = 0.3, crop_size: int = 256,
                 min_crop: float = 96.0, pose_scale: float = 0.5, second_look: tuple[str, ...] | None = None,
                 min_presence: float = MIN_PRESENCE):
        if whole_frame not in WHOLE_FRAME_MODES:
            raise ValueError(f"whole_frame must be one of {WHOLE_FRAME_MODES}, got {whole_frame!r}")
        looks = (() if video else ("masked",)) if second_look is None else tuple(second_look)
        if any(name not in LOOKS for name in looks):
            raise ValueError(f"second_look must name passes from {LOOKS}, got {second_look!r}")
        try:
            hands = _import_hands()
            import mediapipe as mp  # noqa: PLC0415 (optional dependency)
        except ImportError as exc:
            raise ImportError(f"{INSTALL_HINT} ({exc})") from None
        self.whole_frame, self.max_hands = whole_frame, int(max_hands)
        self.crop_size, self.min_crop, self.pose_scale = int(crop_size), float(min_crop), float(pose_scale)
        self.second_look, self.min_presence = looks, float(min_presence)
        opts = dict(video=video, min_detection=min_detection, min_tracking=min_tracking)
        with quiet_native_logs(), quiet_protobuf_deprecation():
            self._pose = mp.solutions.pose.Pose(static_image_mode=not video, model_complexity=1,
                                                enable_segmentation=False)
            # one Hands per body side: in video mode its crop follows that wrist and it tracks the hand
            self._sides = {side: _Hands(hands, max_hands=1, **opts) for side in ("left", "right")}
            self._whole = _Hands(hands, max_hands=max(2, self.max_hands), **opts)
            # the second look reads unrelated (painted, mirrored) frames: never in tracking mode
            self._look = _Hands(hands, max_hands=max(2, self.max_hands), **{**opts, "video": False}) if looks else None
            # The graphs start their TFLite models in background threads, which log shortly after
            # construction, outside this block; one blank image each waits for that here (and finds
            # nothing, so every tracker starts empty).
            blank = np.zeros((64, 64, 3), np.uint8)
            self._pose.process(blank)
            for stream in (*self._sides.values(), self._whole, self._look):
                if stream is not None:
                    stream(blank)
        self._presence = HandPresence()
        self.body = np.full((NUM_BODY, 2), np.nan)
        self.body_vis = np.zeros(NUM_BODY)
        self.side_from_body: list[bool] = []
        self.looks_right: list[bool] = []
        self.from_second_look: list[bool] = []

    def hands(self, image_rgb: np.ndarray) -> list[tuple[np.ndarray, float, bool]]:
        """(keypoints (21, 2) px, score, is_right) of every hand in the frame, best first; the side is
        the body wrist's where the hand is at one (``body_side``), else MediaPipe's handedness."""
        import cv2

        h, w = image_rgb.shape[:2]
        # Pose's network reads 256 px anyway: downscale large frames only (a tiny one would vanish)
        small = image_rgb if self.pose_scale == 1 or min(h, w) * self.pose_scale < 256 else cv2.resize(
            image_rgb, None, fx=self.pose_scale, fy=self.pose_scale, interpolation=cv2.INTER_AREA)
        with quiet_native_logs(), quiet_protobuf_deprecation():
            res = self._pose.process(np.ascontiguousarray(small))
            self.body = np.full((NUM_BODY, 2), np.nan)
            self.body_vis = np.zeros(NUM_BODY)
            if res.pose_landmarks is not None:
                lm = res.pose_landmarks.landmark
                self.body = np.array([[p.x * w, p.y * h] for p in lm], float)
                self.body_vis = np.array([p.visibility for p in lm], float)
            found: list[tuple[np.ndarray, float, bool]] = []
            cropped = False
            for side, det in self._sides.items():
                box = wrist_crop(self.body, side, (h, w), self.min_crop)
                if box is None:
                    continue
                cropped = True
                crop, scale, corner = crop_square(image_rgb, box, self.crop_size)
                found += [(kp / scale + corner, score, right) for kp, score, right in det(crop)]
            if not cropped or self.whole_frame == "others":
                found += [c for c in self._whole(image_rgb) if not cropped or self._off_person_or_at_wrist(c[0])]
            kept = dedupe_hands(found, self.max_hands)
            first = len(kept)
            if self.second_look and first < self.max_hands:
                kept += second_look(image_rgb, kept, self._look, self._presence, same_hand=_same_hand,
                                    looks=self.second_look, min_presence=self.min_presence,
                                    where=self._off_person_or_at_wrist if cropped else None)
                kept = kept[:self.max_hands]
        self.from_second_look = [i >= first for i in range(len(kept))]
        at_wrist = [body_side(kp, self.body) for kp, _, _ in kept]
        self.side_from_body = [side is not None for side in at_wrist]
        self.looks_right = [right for _, _, right in kept]
        return [(kp, score, right if side is None else side) for (kp, score, right), side in zip(kept, at_wrist)]

    def _off_person_or_at_wrist(self, kp: np.ndarray) -> bool:
        """A whole-frame hand to keep next to the wrist crops: off the person's body box, or
        within a hand's length of one of their wrists."""
        body = self.body[np.isfinite(self.body).all(1)]
        centre = kp.mean(0)
        lo, hi = body.min(0), body.max(0)
        pad = 0.05 * float((hi - lo).max())
        if np.any(centre < lo - pad) or np.any(centre > hi + pad):
            return True
        wrists = self.body[[BODY_WRIST["left"], BODY_WRIST["right"]]]
        wrists = wrists[np.isfinite(wrists).all(1)]
        reach = max(float(np.ptp(kp, axis=0).max()), 1.0)
        return bool(len(wrists)) and float(np.linalg.norm(wrists - kp[0], axis=1).min()) < reach

    def __call__(self, image_rgb: np.ndarray, name: str | None = None) -> list[Detection]:
        out = []
        hands = self.hands(image_rgb)
        for (kp, score, right), from_body, looks, second in zip(hands, self.side_from_body, self.looks_right,
                                                                 self.from_second_look):
            det = detection_from_landmarks(kp, "Left" if right else "Right", score)  # MediaPipe's label back
            det.extra.update(source="mediapipe_body", side_from="body" if from_body else "mediapipe",
                             looks_right=bool(looks),  # MediaPipe's handedness, whatever the side
                             second_look=bool(second))
            det.extra.pop("mediapipe_label", None)  # (rebuilt from the side above, not MediaPipe's)
            out.append(det)
        return out

    def close(self) -> None:
        self._pose.close()
        for det in (*self._sides.values(), self._whole, self._look):
            if det is not None:
                det.close()
