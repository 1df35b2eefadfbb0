"""Ground-truth (or precomputed) hand boxes read from a JSON file.

Format: an object mapping an image name to a list of hands::

    {
      "photo.jpg": [{"box": [x0, y0, x1, y1], "is_right": true, "score": 0.9,
                     "keypoints": [[x, y], ... 21 pairs]}],
      "clip.mp4#12": [...],          # frame 12 of a video
      "clip.mp4": [...]              # every frame of a video without its own entry
    }

``score`` (default 1.0) and ``keypoints`` (default none) are optional; ``is_right`` is true or
false, or "right"/"left" ("r"/"l", any case). A name is looked up as given, then by its file
name, then by its stem; a name that is not in the file has no hands, and the detector says so
once per image (a :class:`~handvis.errors.HandvisWarning`): "the boxes file boxes.json has no
entry for 'x.jpg' (nor 'x'): no hands", for a video once when no frame of it is listed.
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from handvis._check import as_side
from handvis.errors import AnnotationError, HandvisWarning
from handvis.detectors.base import Detection


class BoxesFileDetector:
    """Detector that returns the boxes listed for an image in a JSON file (see module doc)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.entries = load_boxes_file(self.path)
        self._warned: set[str | None] = set()

    def lookup(self, name: str | None) -> list[Detection] | None:
        """The detections listed for ``name``, or None when the file does not list it."""
        if name is None:
            return None
        frame = None
        base = str(name)
        if "#" in base:
            base, frame = base.rsplit("#", 1)
        candidates = []
        for key in (base, Path(base).name, Path(base).stem):
            if frame is not None:
                candidates.append(f"{key}#{frame}")
            candidates.append(key)
        for key in candidates:
            if key in self.entries:
                return [Detection(d.box.copy(), d.is_right, d.score,
                                  None if d.keypoints is None else d.keypoints.copy(), dict(d.extra))
                        for d in self.entries[key]]
        return None

    def __call__(self, image_rgb: np.ndarray, name: str | None = None) -> list[Detection]:
        found = self.lookup(name)
        if found is None:
            self._warn_unlisted(name)
            return []
        return found

    def lists_video(self, name: str) -> bool:
        """Whether any entry is for a frame of the video ``name`` (or the whole video)."""
        names = {name, Path(name).name, Path(name).stem}
        return any(k.split("#", 1)[0] in names or Path(k.split("#", 1)[0]).stem in names for k in self.entries)

    def _warn_unlisted(self, name: str | None) -> None:
        """One warning per image (per video) the file has no entry for: its hands are not silently none."""
        if name is None:
            key, text = None, (f"the boxes file {self.path} lists hands by image name, and an image came without "
                               "one: no hands (pass its file name: pipeline(image, name='x.jpg'))")
        elif "#" in str(name):  # a video frame: frames without an entry are frames without listed hands
            key = str(name).rsplit("#", 1)[0]
            if self.lists_video(key):
                return
            text = f"{key}: the boxes file {self.path} has no entry for any frame of '{Path(key).name}': no hands"
        else:
            key = str(name)
            text = (f"{key}: the boxes file {self.path} has no entry for '{Path(key).name}' "
                    f"(nor '{Path(key).stem}'): no hands")
        if key not in self._warned:
            self._warned.add(key)
            warnings.warn(text, HandvisWarning, stacklevel=3)


def load_boxes_file(path: str | Path) -> dict[str, list[Detection]]:
    """Parse a boxes JSON file into {name: [Detection]}; AnnotationError names file and field."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise AnnotationError("boxes file not found", path=path) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AnnotationError(f"not a readable JSON file ({exc})", path=path) from None
    if not isinstance(raw, dict):
        raise AnnotationError("the top level must be an object {image name: [hands]}", path=path)
    out: dict[str, list[Detection]] = {}
    unknown: set[str] = set()
    for name, hands in raw.items():
        if not isinstance(hands, list):
            raise AnnotationError("must be a list of hands", path=path, field=name)
        out[name] = [_parse_hand(hand, path, f"{name}[{i}]") for i, hand in enumerate(hands)]
        unknown.update(k for hand in hands for k in hand if k not in KNOWN_KEYS)
    if unknown:  # a typo ("keypoint") would otherwise be dropped without a word; extra fields are fine
        warnings.warn(f"{path}: ignored key(s) {', '.join(map(repr, sorted(unknown)))} (a hand has "
                      f"{', '.join(sorted(KNOWN_KEYS))})", HandvisWarning, stacklevel=2)
    return out


KNOWN_KEYS = {"box", "is_right", "score", "keypoints"}


def _parse_hand(hand: Any, path: Path, where: str) -> Detection:
    if not isinstance(hand, dict):
        raise AnnotationError("a hand must be an object with 'box' and 'is_right'", path=path, field=where)
    if "box" not in hand:
        raise AnnotationError("missing", path=path, field=f"{where}.box")
    box = _numbers(hand["box"], (4,), path, f"{where}.box")
    if not (box[2] > box[0] and box[3] > box[1]):
        raise AnnotationError(f"degenerate box {box.tolist()} (need x1 > x0 and y1 > y0)", path=path,
                              field=f"{where}.box")
    if "is_right" not in hand:
        raise AnnotationError("missing (true for a right hand, false for a left one)", path=path,
                              field=f"{where}.is_right")
    side = as_side(hand["is_right"], f"{where}.is_right", path=path, error=AnnotationError)
    score = hand.get("score", 1.0)
    if isinstance(score, bool) or not isinstance(score, (int, float)) or not 0.0 <= score <= 1.0:
        raise AnnotationError(f"must be a confidence in [0, 1], got {score!r}", path=path, field=f"{where}.score")
    kp = hand.get("keypoints")
    keypoints = None if kp is None else _numbers(kp, (21, 2), path, f"{where}.keypoints")
    return Detection(box=box, is_right=side, score=float(score), keypoints=keypoints, extra={"source": "boxes_file"})


def _numbers(value: Any, shape: tuple[int, ...], path: Path, field: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise AnnotationError(f"must be numbers of shape {shape}", path=path, field=field) from None
    if arr.shape != shape:
        raise AnnotationError(f"must be numbers of shape {shape}, got shape {arr.shape}", path=path, field=field)
    if not np.all(np.isfinite(arr)):
        raise AnnotationError(f"must be finite numbers, got {np.asarray(value).tolist()}", path=path, field=field)
    return arr
