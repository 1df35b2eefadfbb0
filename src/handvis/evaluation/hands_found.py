"""Hands found against the hands a person sees: detected boxes matched one to one to seen boxes.

A detection is *found* when it is matched to a seen hand (IoU >= ``min_iou``; pairs are taken
best IoU first, each hand and detection at most once), *unsure* when it is left over but lies
on a place marked unsure (a hand a person cannot tell is there), else *false*: a detection on
no real hand, or a second detection of a hand already matched. Boxes drawn by eye are rough
(5-15 px), so ``min_iou`` is lenient (0.3): a hand box of 40 px moved by 10 px still matches.

``load_hands_seen`` reads the fixture format of ``tests/data/hands_seen.json``:
``{"images": {name: {"seen": [[x0, y0, x1, y1], ...], "unsure": [...], "note": ...}}}``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handvis.inference.tracking import box_iou

MIN_IOU = 0.3


@dataclass
class HandsFound:
    """found / seen / false for one image (or summed over images with ``+``).

    matched: (detection index, seen index) pairs; false_idx: indices of the false detections.
    """

    found: int
    seen: int
    false: int
    unsure: int = 0
    matched: list[tuple[int, int]] = field(default_factory=list)
    false_idx: list[int] = field(default_factory=list)

    def __add__(self, other: "HandsFound") -> "HandsFound":
        return HandsFound(self.found + other.found, self.seen + other.seen, self.false + other.false,
                          self.unsure + other.unsure)


def count_found(detected, seen, unsure=(), min_iou: float = MIN_IOU) -> HandsFound:
    """Match detected boxes (N, 4) xyxy to seen boxes (M, 4) one to one by IoU (best first).

    Left-over detections on an ``unsure`` box (K, 4) (IoU >= min_iou) are neither found nor false.
    """
    det = np.asarray(detected, np.float64).reshape(-1, 4)
    seen = np.asarray(seen, np.float64).reshape(-1, 4)
    unsure = np.asarray(unsure, np.float64).reshape(-1, 4)
    iou = box_iou(det, seen)
    pairs = sorted(((iou[i, j], i, j) for i in range(len(det)) for j in range(len(seen)) if iou[i, j] >= min_iou),
                   reverse=True)
    used_d, used_s, matched = set(), set(), []
    for _, i, j in pairs:
        if i not in used_d and j not in used_s:
            used_d.add(i)
            used_s.add(j)
            matched.append((i, j))
    left = [i for i in range(len(det)) if i not in used_d]
    on_unsure = box_iou(det[left], unsure).max(axis=1) >= min_iou if len(unsure) and left else np.zeros(len(left), bool)
    false_idx = [i for i, u in zip(left, on_unsure) if not u]
    return HandsFound(found=len(matched), seen=len(seen), false=len(false_idx), unsure=int(np.sum(on_unsure)),
                      matched=sorted(matched), false_idx=false_idx)


def load_hands_seen(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """image name -> (seen boxes (M, 4), unsure boxes (K, 4)) from a hands-seen JSON file."""
    images = json.loads(Path(path).read_text())["images"]
    return {name: (np.asarray(v["seen"], np.float64).reshape(-1, 4),
                   np.asarray(v.get("unsure", []), np.float64).reshape(-1, 4)) for name, v in images.items()}
