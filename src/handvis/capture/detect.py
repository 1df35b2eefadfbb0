"""Per-view detection: body pose, hand candidates in wrist-guided crops, visibility of every hand.

Hands in full-body footage are small (40-80 px in a 1080x1920 frame), too small for
MediaPipe's palm detector on the whole frame. So each frame of a view goes through:

1. MediaPipe Pose (video mode) -> 33 body landmarks; its wrists, elbows and hand points
   say where the hands are and how big they are;
2. a square crop around each body wrist (one crop for both when they overlap), upscaled,
   through the pipeline's MediaPipe Hands detector (static mode) -> hand candidates with 21
   keypoints. Every hand found in a crop is kept, whatever side the crop was for: which
   hand it is gets decided later across views, by geometry (:mod:`handvis.capture.associate`);
   When the body gives no wrist crop (no person found, or the arms are off the frame: close-up
   footage of hands at a table), MediaPipe Hands runs on the whole frame instead (up to two
   hands), where close-up hands are large enough for its palm detector;
3. the visibility model (the pipeline's default model, so a new embedded default is picked up
   without a change here) -> P(visible) of the 21 joints of every candidate.

Results of one view are a :class:`ViewDetections`; :func:`detect_view` caches them as
``<cache>/<camera>.npz`` keyed by the video's size and time stamp and the settings, so a
second run (or a run after a crash) skips detection for the views already done.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np

from handvis.atomic import atomic_path
from handvis.errors import ImageReadError

__all__ = ["ViewDetections", "detect_view", "BODY_WRIST", "BODY_ELBOW", "BODY_HAND_POINTS", "MAX_CANDIDATES"]

MAX_CANDIDATES = 4            # hand candidates kept per frame and view
BODY_WRIST = {"left": 15, "right": 16}      # MediaPipe Pose landmark indices (the person's sides)
BODY_ELBOW = {"left": 13, "right": 14}
BODY_HAND_POINTS = {"left": (17, 19, 21), "right": (18, 20, 22)}   # pinky, index, thumb
NUM_BODY = 33


@dataclass
class ViewDetections:
    """Everything detected in one view. F = frames of this video, K = MAX_CANDIDATES.

    body (F, 33, 2) px, NaN where no body; body_vis (F, 33) MediaPipe Pose visibility;
    hands (F, K, 21, 2) px candidates (NaN rows = no candidate); hand_vis (F, K, 21) visibility
    probabilities of the embedded model; hand_score (F, K) MediaPipe's handedness score (0 = no
    candidate); hand_looks_right (F, K) MediaPipe's side read as how the hand looks in the image;
    width, height the frame size; fps.
    """

    body: np.ndarray
    body_vis: np.ndarray
    hands: np.ndarray
    hand_vis: np.ndarray
    hand_score: np.ndarray
    hand_looks_right: np.ndarray
    width: int
    height: int
    fps: float

    @property
    def num_frames(self) -> int:
        return len(self.body)

    @property
    def num_candidates(self) -> np.ndarray:
        """(F,) hand candidates per frame."""
        return (self.hand_score > 0).sum(1)

    def save(self, path: Path, key: str) -> None:
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, key=np.array(key), **{fl.name: np.asarray(getattr(self, fl.name)) for fl in fields(self)})

    @classmethod
    def load(cls, path: Path, key: str) -> "ViewDetections | None":
        """The cached detections if ``path`` exists and was made with ``key``, else None."""
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["key"]) != key:
                    return None
                values = {fl.name: z[fl.name] for fl in fields(cls)}
        except (OSError, KeyError, ValueError):
            return None
        values["width"], values["height"] = int(values["width"]), int(values["height"])
        values["fps"] = float(values["fps"])
        return cls(**values)


def _cache_key(video: Path, settings: dict) -> str:
    st = video.stat()
    blob = json.dumps({"video": str(video.resolve()), "size": st.st_size, "mtime": int(st.st_mtime),
                       "settings": settings}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()


def _hand_crop(body: np.ndarray, body_vis: np.ndarray, side: str, shape: tuple[int, int],
               min_side: float) -> np.ndarray | None:
    """Square crop (4,) xyxy around one body wrist, sized by the forearm and hand points."""
    wrist = body[BODY_WRIST[side]]
    if not np.all(np.isfinite(wrist)):
        return None
    hand_pts = body[list(BODY_HAND_POINTS[side])]
    tip = np.nanmean(hand_pts, axis=0)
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


def _crop_image(image: np.ndarray, box: np.ndarray, size: int) -> tuple[np.ndarray, float, np.ndarray]:
    """Square crop of ``box`` (padded with black outside the frame) resized to ``size``.
    Returns (crop, scale crop px per image px, top-left corner in the image)."""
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


def _dedupe(cands: list[tuple[np.ndarray, float, bool]]) -> list[tuple[np.ndarray, float, bool]]:
    """Drop candidates whose keypoints lie on an earlier, higher-scored one (the same hand found
    in both wrist crops)."""
    cands = sorted(cands, key=lambda c: -c[1])
    keep: list[tuple[np.ndarray, float, bool]] = []
    for kp, score, right in cands:
        size = float(np.ptp(kp, axis=0).max()) + 1.0
        if all(np.median(np.linalg.norm(kp - k2, axis=1)) > 0.25 * size for k2, _, _ in keep):
            keep.append((kp, score, right))
    return keep[:MAX_CANDIDATES]


def _settings(crop_size: int = 256, min_crop: float = 96.0, pose_scale: float = 0.5, max_frames: int | None = None,
              min_detection: float = 0.2, min_tracking: float = 0.3) -> dict:
    """What the cached detections depend on (besides the video)."""
    return {"crop": crop_size, "min_crop": min_crop, "pose_scale": pose_scale, "max_frames": max_frames,
            "min_detection": min_detection, "min_tracking": min_tracking, "version": 3}


def load_cached(video: str | Path, cache_dir: str | Path, max_frames: int | None = None) -> "ViewDetections | None":
    """The cached detections of ``video`` made with detect_view's default settings, or None."""
    video = Path(video)
    path = Path(cache_dir) / f"{video.stem}.npz"
    return ViewDetections.load(path, _cache_key(video, _settings(max_frames=max_frames))) if path.is_file() else None


class _TrackingHands:
    """MediaPipe Hands (tracking mode, ``max_hands`` hands) -> [Detection] through the pipeline
    detector's own conversion (``detection_from_landmarks``), with MediaPipe's tracking threshold exposed."""

    def __init__(self, mp, min_detection: float, min_tracking: float, max_hands: int = 1):
        self._hands = mp.solutions.hands.Hands(static_image_mode=False, max_num_hands=max_hands, model_complexity=1,
                                               min_detection_confidence=min_detection,
                                               min_tracking_confidence=min_tracking)

    def __call__(self, image_rgb: np.ndarray) -> list:
        from handvis.detectors.mediapipe_hands import detection_from_landmarks

        h, w = image_rgb.shape[:2]
        res = self._hands.process(np.ascontiguousarray(image_rgb))
        out = []
        for lms, hd in zip(res.multi_hand_landmarks or [], res.multi_handedness or []):
            kp = np.array([[p.x * w, p.y * h] for p in lms.landmark], float)
            cat = hd.classification[0]
            out.append(detection_from_landmarks(kp, cat.label, float(cat.score)))
        return out

    def close(self) -> None:
        self._hands.close()


def detect_view(video: str | Path, *, cache_dir: str | Path | None = None, crop_size: int = 256,
                min_crop: float = 96.0, pose_scale: float = 0.5, max_frames: int | None = None,
                min_detection: float = 0.2, min_tracking: float = 0.3,
                pipeline: Any = None, progress: bool = True, desc: str | None = None,
                on_frame: Callable[[int, np.ndarray], None] | None = None) -> ViewDetections:
    """Body pose, hand candidates and visibility for every frame of one video.

    pose_scale: the frame is downscaled by this factor for MediaPipe Pose (its network sees 256
    px anyway; the full frame only costs conversion time). crop_size: side of the upscaled
    wrist crops given to MediaPipe Hands. pipeline: a HandVisibilityPipeline (default: one with
    the pipeline's default model). max_frames: stop after this many frames (tests).
    """
    import cv2

    from handvis.crop import crop_hands
    from handvis.detectors.mediapipe_hands import _import_hands
    from handvis.integrations.mediapipe import torch_threads
    from handvis.video import read_frames, video_info

    video = Path(video)
    info = video_info(video)
    settings = _settings(crop_size, min_crop, pose_scale, max_frames, min_detection, min_tracking)
    cache_path = None
    if cache_dir is not None:
        cache_path = Path(cache_dir) / f"{video.stem}.npz"
        cached = ViewDetections.load(cache_path, _cache_key(video, settings))
        if cached is not None:
            return cached
    try:
        _import_hands()
        import mediapipe as mp
    except ImportError as exc:
        raise ImportError(f"handvis capture needs MediaPipe (mediapipe==0.10.14, see docs/mediapipe.md): {exc}") \
            from None
    if pipeline is None:
        from handvis.pipeline import HandVisibilityPipeline
        pipeline = HandVisibilityPipeline()  # the pipeline's default (embedded) model
    from tqdm import tqdm

    pose = mp.solutions.pose.Pose(static_image_mode=False, model_complexity=1, enable_segmentation=False)
    # One MediaPipe Hands per body side, in tracking mode: its crop follows that wrist, so after
    # the first detection MediaPipe tracks the hand's landmarks from frame to frame (no palm
    # detection: faster, and it keeps motion-blurred hands the palm detector misses).
    # Low thresholds: a false or wrong hand is rejected later by geometry, a missed one is lost.
    hands_det = {side: _TrackingHands(mp, min_detection, min_tracking) for side in ("left", "right")}
    whole_frame = _TrackingHands(mp, min_detection, min_tracking, max_hands=2)  # frames with no wrist crop
    total = info.frame_count if max_frames is None else min(info.frame_count or max_frames, max_frames)
    body, body_vis, hands, scores, rights = [], [], [], [], []
    crops, crop_index = [], []
    bar = tqdm(total=total or None, desc=desc or f"detect {video.name}", unit="frame", disable=None if progress else True)
    try:
        for k, frame in read_frames(video, max_frames=max_frames, strict=False):
            h, w = frame.shape[:2]
            small = cv2.resize(frame, None, fx=pose_scale, fy=pose_scale, interpolation=cv2.INTER_AREA) \
                if pose_scale != 1 else frame
            res = pose.process(small)
            b = np.full((NUM_BODY, 2), np.nan)
            bv = np.zeros(NUM_BODY)
            if res.pose_landmarks is not None:
                lm = res.pose_landmarks.landmark
                b = np.array([[p.x * w, p.y * h] for p in lm], float)
                bv = np.array([p.visibility for p in lm], float)
            found: list[tuple[np.ndarray, float, bool]] = []
            cropped = False
            for side in ("left", "right"):
                box = _hand_crop(b, bv, side, (h, w), min_crop)
                if box is None:
                    continue
                cropped = True
                crop, scale, corner = _crop_image(frame, box, crop_size)
                for det in hands_det[side](crop):
                    found.append((det.keypoints / scale + corner, det.score, det.is_right))
            if not cropped:
                found.extend((det.keypoints, det.score, det.is_right) for det in whole_frame(frame))
            found = _dedupe(found)
            kp = np.full((MAX_CANDIDATES, 21, 2), np.nan)
            sc = np.zeros(MAX_CANDIDATES)
            rt = np.zeros(MAX_CANDIDATES, bool)
            if found:
                det_boxes = []
                for i, (pts, score, right) in enumerate(found):
                    kp[i], sc[i], rt[i] = pts, max(score, 1e-3), right
                    lo, hi = pts.min(0), pts.max(0)
                    pad = 0.12 * max(float((hi - lo).max()), 1.0)
                    det_boxes.append(np.concatenate([lo - pad, hi + pad]))
                c, _ = crop_hands(frame, np.stack(det_boxes), rt[:len(found)])
                crops.append(c)
                crop_index.extend((len(body), i) for i in range(len(found)))
            body.append(b)
            body_vis.append(bv)
            hands.append(kp)
            scores.append(sc)
            rights.append(rt)
            if on_frame is not None:
                on_frame(k, frame)
            bar.update(1)
    finally:
        bar.close()
        pose.close()
        for det in (*hands_det.values(), whole_frame):
            det.close()
    if not body:
        raise ImageReadError("no frames could be decoded", path=video)
    vis = np.zeros((len(body), MAX_CANDIDATES, 21))
    if crops:
        with torch_threads(1):
            v, _ = pipeline.predict_crops(np.concatenate(crops))
        for (f, i), row in zip(crop_index, v):
            vis[f, i] = row
    out = ViewDetections(body=np.stack(body), body_vis=np.stack(body_vis), hands=np.stack(hands), hand_vis=vis,
                         hand_score=np.stack(scores), hand_looks_right=np.stack(rights), width=info.width,
                         height=info.height, fps=info.fps)
    if cache_path is not None:
        out.save(cache_path, _cache_key(video, settings))
    return out
