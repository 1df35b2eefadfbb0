"""Hand detectors and 2D keypoint sources behind one small interface (see base.py).

Optional back ends (ultralytics, mediapipe, wilor-mini) are imported only when used.
"""
from __future__ import annotations

from pathlib import Path

from handvis.errors import ConfigError
from handvis.detectors.base import Detection, Detector, KeypointSource, WholeImageDetector, cache_dir, resolve_weight_file
from handvis.detectors.body_guided import BodyGuidedHandsDetector
from handvis.detectors.boxes_file import BoxesFileDetector, load_boxes_file
from handvis.detectors.mediapipe_hands import MediaPipeHandsDetector, mediapipe_available
from handvis.detectors.yolo import YoloHandDetector, ultralytics_available

DETECTORS = ("boxes", "body", "mediapipe", "yolo", "whole")

__all__ = [
    "Detection", "Detector", "KeypointSource", "WholeImageDetector", "BoxesFileDetector", "load_boxes_file",
    "MediaPipeHandsDetector", "BodyGuidedHandsDetector", "YoloHandDetector", "make_detector", "default_detector_kind",
    "mediapipe_available", "ultralytics_available", "cache_dir", "resolve_weight_file", "DETECTORS",
]


def default_detector_kind(boxes: str | Path | None = None) -> str:
    """'boxes' when a boxes file is given, else 'body' (MediaPipe Pose + Hands) when MediaPipe is
    installed, else ConfigError."""
    if boxes is not None:
        return "boxes"
    if mediapipe_available():
        return "body"
    from handvis.detectors.mediapipe_hands import INSTALL_COMMAND  # noqa: PLC0415

    raise ConfigError("no hand detector available: pass --boxes boxes.json (see docs/json_schema.md), "
                      f"or install MediaPipe: {INSTALL_COMMAND}", field="detector")


def make_detector(kind: str | None = None, *, boxes: str | Path | None = None, weights: str | Path | None = None,
                  device: str = "cpu", video: bool = False, is_right: bool = True):
    """Build a detector by name (None picks a default): 'boxes' (a JSON file), 'body' (MediaPipe Hands
    around MediaPipe Pose's wrists, and on the whole frame where there is no person), 'mediapipe'
    (MediaPipe Hands on the whole frame only), 'yolo', 'whole' (the image is one hand crop)."""
    kind = kind or default_detector_kind(boxes)
    if boxes is not None and kind != "boxes":  # a boxes file would be silently ignored
        raise ConfigError(f"--boxes {boxes} gives the hands itself; it cannot be combined with --detector {kind} "
                          "(drop one of them)", field="boxes")
    try:
        return _make(kind, boxes, weights, device, video, is_right)
    except ImportError as exc:  # an optional back end is missing: a user error with a fix
        raise ConfigError(str(exc), field="detector") from None


def _make(kind, boxes, weights, device, video, is_right):
    if kind == "boxes":
        if boxes is None:
            raise ConfigError("--detector boxes needs --boxes FILE.json", field="boxes")
        return BoxesFileDetector(boxes)
    if kind == "yolo":
        return YoloHandDetector(weights, device=device)
    if kind == "mediapipe":
        return MediaPipeHandsDetector(static_image_mode=not video)
    if kind == "body":
        return BodyGuidedHandsDetector(video=video)
    if kind == "whole":
        return WholeImageDetector(is_right=is_right)
    raise ConfigError(f"unknown detector '{kind}'; choose one of {', '.join(DETECTORS)}", field="detector")
