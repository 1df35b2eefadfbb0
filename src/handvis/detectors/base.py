"""The one small interface every hand detector and 2D keypoint source implements.

A detector maps an RGB image to a list of ``Detection``; a keypoint source adds
21 keypoints to detections it is given. Both are plain callables, so a lambda
or a function works as well as a class.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np

from handvis._check import as_side, check_array, check_number
from handvis.errors import ShapeError


@dataclass
class Detection:
    """One detected hand.

    box: (4,) float xyxy pixels. is_right: the hand's side in the (unmirrored) image.
    score: detector confidence in [0, 1]. keypoints: (21, 2) pixels in handvis joint
    order, or None. extra: anything else a detector knows (e.g. MediaPipe's raw label).
    """

    box: np.ndarray
    is_right: bool
    score: float = 1.0
    keypoints: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        box = check_array(self.box, None, field="box")
        if box.size != 4:
            raise ShapeError(f"a Detection's box must be 4 numbers x0 y0 x1 y1, got shape {box.shape}", field="box")
        self.box = box.reshape(4)
        self.is_right = as_side(self.is_right, "is_right")  # "left" is a left hand, not a true value
        self.score = check_number(self.score, "score", allow_inf=True)
        if self.keypoints is not None:
            kp = check_array(self.keypoints, None, field="keypoints")
            if kp.size != 42:
                raise ShapeError(f"a Detection's keypoints must be (21, 2) pixels, got shape {kp.shape}",
                                 field="keypoints")
            self.keypoints = kp.reshape(21, 2)


@runtime_checkable
class Detector(Protocol):
    """``detector(image_rgb (H, W, 3) uint8, name=None) -> list[Detection]``.

    ``name`` is the image's file name (or ``video.mp4#frame``); only detectors that
    read annotations use it.
    """

    def __call__(self, image_rgb: np.ndarray, name: str | None = None) -> list[Detection]: ...


@runtime_checkable
class KeypointSource(Protocol):
    """``source(image_rgb, detections) -> list[(21, 2) array | None]``, one per detection."""

    def __call__(self, image_rgb: np.ndarray, detections: Sequence[Detection]) -> list[np.ndarray | None]: ...


class WholeImageDetector:
    """Treats the whole image as one hand (for crops that already show one hand).

    The box is shrunk by the crop's 1.25 expansion so that the crop covers the image.
    """

    def __init__(self, is_right: bool = True, expand: float = 1.25):
        self.is_right = as_side(is_right, "is_right")
        self.expand = check_number(expand, "expand", above=0.0)

    def __call__(self, image_rgb: np.ndarray, name: str | None = None) -> list[Detection]:
        h, w = image_rgb.shape[:2]
        side = max(h, w) / self.expand
        cx, cy = w / 2.0, h / 2.0
        box = (cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2)
        return [Detection(box=np.array(box), is_right=self.is_right, score=1.0, extra={"source": "whole_image"})]


def cache_dir() -> Path:
    """handvis's cache folder (``$HANDVIS_CACHE`` or ``~/.cache/handvis``; the same as handvis.models.hub)."""
    from handvis.models.hub import cache_dir as _hub_cache_dir  # noqa: PLC0415

    return _hub_cache_dir()


def resolve_weight_file(filename: str, explicit: str | Path | None = None, *, hint: str = "") -> Path:
    """Find a weight file: an explicit path, else handvis.models.hub (cache, then download), else the cache.

    Raises WeightsNotFoundError naming the file and where to get it.
    """
    from handvis.errors import WeightsNotFoundError

    if explicit is not None:
        p = Path(explicit).expanduser()
        if p.is_file():
            return p
        raise WeightsNotFoundError(f"weight file not found. {hint}".strip(), path=p)
    try:  # the shared resolver: the cache, then a verified download (unless offline)
        from handvis.models import hub  # noqa: PLC0415
    except ImportError:
        hub = None
    if hub is not None and filename in getattr(hub, "REGISTRY", {}):
        found = hub.resolve(filename)  # raises WeightsNotFoundError with the file's sources
        if hint and not Path(found).is_file():
            raise WeightsNotFoundError(f"'{filename}' is not a file. {hint}", path=found)
        return Path(found)
    for cand in (cache_dir() / filename, cache_dir() / "wilor" / filename, cache_dir() / "pretrained_models" / filename):
        if cand.is_file():
            return cand
    raise WeightsNotFoundError(f"'{filename}' is not available locally (looked in {cache_dir()}). {hint}".strip())
