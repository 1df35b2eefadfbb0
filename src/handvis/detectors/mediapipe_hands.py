"""Hand boxes, sides and 21 keypoints from MediaPipe Hands (install: ``INSTALL_COMMAND`` below).

Needs mediapipe 0.10.14..0.10.21 (the last versions with ``mp.solutions`` and the
bundled hand models; 0.10.14 is the one that accepts numpy 2). Runs offline.
Its package metadata pulls jax, jaxlib and opencv-contrib-python, which the hand tracker
never uses (and opencv-contrib clashes with opencv-python-headless), so it is installed
with ``--no-deps`` after the few packages it does need.

Log noise: MediaPipe's native code prints TFLite/absl lines ("Created TensorFlow Lite
XNNPACK delegate", "All log messages before absl::InitializeLog()", "Feedback manager
requires a model with a single signature") when a graph starts, and its protobuf code
warns "SymbolDatabase.GetPrototype() is deprecated" on each image. None of them is a
problem; they read like errors, so they are dropped. Only those exact lines: anything
else the native code prints while MediaPipe runs is passed on to stderr.

Handedness: MediaPipe labels hands as if the image were a mirrored selfie, so its "Left"
always looks like a right hand in the image. ``Detection.is_right`` is how the hand looks
(it decides whether the crop is mirrored), so the label is always swapped. ``mirrored=True``
(selfie frames flipped for display) only changes ``extra["person_is_right"]``.
MediaPipe's 21 landmarks are already in handvis joint order (wrist, thumb..pinky).
"""
from __future__ import annotations

import os
import re
import sys
import tempfile
import warnings
from contextlib import contextmanager

import numpy as np

from handvis.detectors.base import Detection

INSTALL_COMMAND = 'pip install "protobuf>=4.25.3,<5" attrs flatbuffers matplotlib && pip install --no-deps mediapipe==0.10.14'
INSTALL_HINT = (f"MediaPipe is not installed; install it with `{INSTALL_COMMAND}` (in a handvis checkout: "
                '`pip install -e ".[mediapipe]" && pip install --no-deps mediapipe==0.10.14`; docs/mediapipe.md)')

# Native log lines that are not problems (see the module doc); matched against each stderr line.
_NOISE = re.compile(r"(INFO: Created TensorFlow Lite XNNPACK delegate for CPU"
                    r"|WARNING: All log messages before absl::InitializeLog\(\) is called are written to STDERR"
                    r"|^[IW]\d{4} [\d:.]+\s+\d+ \S+\.cc:\d+\] (Feedback manager requires a model with a single "
                    r"signature|Created TensorFlow Lite|Initialized TensorFlow Lite))")


@contextmanager
def quiet_protobuf_deprecation():
    """Drop protobuf's GetPrototype() deprecation warning (MediaPipe's call, once per image) here only.

    A local filter, put in front of the caller's (so it holds inside a caller's
    ``catch_warnings(record=True)`` + ``simplefilter("always")`` too); every other warning passes.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"SymbolDatabase\.GetPrototype\(\) is deprecated",
                                category=UserWarning)
        yield


@contextmanager
def quiet_native_logs():
    """Capture what native code writes to file descriptor 2; pass on all but the known noise.

    Python's ``sys.stderr`` is flushed first, so real messages keep their order.
    """
    _flush_stderr()
    try:
        saved = os.dup(2)
    except OSError:  # no file descriptor 2 (e.g. a detached service): nothing to filter
        yield
        return
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            _flush_stderr()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            kept = [ln for ln in tmp.read().splitlines(keepends=True)
                    if ln.strip() and not _NOISE.search(ln.decode("utf-8", "replace"))]
            if kept:
                os.write(2, b"".join(kept))


def _flush_stderr() -> None:
    try:
        sys.stderr.flush()
    except (AttributeError, OSError, ValueError):
        pass


def mediapipe_available() -> bool:
    """True when ``mediapipe.solutions.hands`` can be imported."""
    try:
        _import_hands()
    except ImportError:
        return False
    return True


def _import_hands():
    import mediapipe as mp  # noqa: PLC0415 (optional dependency)

    solutions = getattr(mp, "solutions", None)
    if solutions is None:
        raise ImportError("this mediapipe has no mp.solutions (versions after 0.10.21); "
                          "install mediapipe==0.10.14")
    return solutions.hands


class MediaPipeHandsDetector:
    """``detector(image_rgb) -> [Detection]`` with boxes from MediaPipe's landmarks.

    Args:
        static_image_mode: True for unrelated images; False lets MediaPipe track between
            video frames (faster, steadier).
        max_num_hands: most hands per image.
        min_confidence: MediaPipe's min_detection_confidence.
        model_complexity: 0 (lite) or 1 (full, finds more hands).
        mirrored: the input is a mirrored selfie image (see module doc).
        box_margin: the landmark bounding box grows by this fraction of its longer side on
            each side, because landmarks sit on the joints and the skin extends past them.
    """

    def __init__(self, *, static_image_mode: bool = True, max_num_hands: int = 4, min_confidence: float = 0.3,
                 model_complexity: int = 1, mirrored: bool = False, box_margin: float = 0.12):
        try:
            hands = _import_hands()
        except ImportError as exc:
            raise ImportError(f"{INSTALL_HINT} ({exc})") from None
        with quiet_native_logs(), quiet_protobuf_deprecation():
            self._hands = hands.Hands(static_image_mode=static_image_mode, max_num_hands=max_num_hands,
                                      model_complexity=model_complexity, min_detection_confidence=min_confidence)
            # The graph starts its TFLite models in background threads, which log shortly after;
            # one blank image waits for that inside the capture (and finds no hand, so a video
            # tracker starts empty).
            self._hands.process(np.zeros((64, 64, 3), np.uint8))
        self.mirrored = bool(mirrored)
        self.box_margin = float(box_margin)

    def __call__(self, image_rgb: np.ndarray, name: str | None = None) -> list[Detection]:
        h, w = image_rgb.shape[:2]
        # Every call: the landmark model starts (and logs) on the first image with a hand, which
        # may be many frames in; the redirect costs microseconds against MediaPipe's milliseconds.
        with quiet_native_logs(), quiet_protobuf_deprecation():
            res = self._hands.process(np.ascontiguousarray(image_rgb))
        if not res.multi_hand_landmarks:
            return []
        out = []
        for lms, hd in zip(res.multi_hand_landmarks, res.multi_handedness or [None] * len(res.multi_hand_landmarks)):
            kp = np.array([[lm.x * w, lm.y * h] for lm in lms.landmark], dtype=np.float64)  # (21, 2) px
            label, score = "Right", 1.0
            if hd is not None and hd.classification:
                label, score = hd.classification[0].label, float(hd.classification[0].score)
            out.append(detection_from_landmarks(kp, label, score, mirrored=self.mirrored, box_margin=self.box_margin))
        return out

    def close(self) -> None:
        self._hands.close()


def detection_from_landmarks(keypoints: np.ndarray, label: str, score: float, *, mirrored: bool = False,
                             box_margin: float = 0.12) -> Detection:
    """A Detection from MediaPipe's (21, 2) pixel landmarks and its handedness label."""
    kp = np.asarray(keypoints, dtype=np.float64).reshape(21, 2)
    lo, hi = kp.min(axis=0), kp.max(axis=0)
    pad = box_margin * max(float((hi - lo).max()), 1.0)
    box = np.concatenate([lo - pad, hi + pad])
    says_right = label.lower().startswith("r")
    # MediaPipe's label depends only on the pixels: its "Left" always *looks* like a right hand.
    # ``is_right`` is how the hand looks (it decides the crop's mirroring); ``mirrored`` (a selfie
    # flipped for display) only changes which of the person's hands that is.
    is_right = not says_right
    return Detection(box=box, is_right=is_right, score=score, keypoints=kp,
                     extra={"source": "mediapipe", "mediapipe_label": label,
                            "person_is_right": says_right if mirrored else is_right})
