"""COCO-WholeBody hands: left and right hand boxes and 21 keypoints per person annotation.

Annotation JSON: ``images`` (id, file_name) and ``annotations`` with
``{right,left}hand_valid``, ``{right,left}hand_box`` (x, y, w, h) and
``{right,left}hand_kpts`` (63 numbers: x, y, v per joint). Joint order is already
the handvis (OpenPose) order.

The flag ``v``: the published loader casts it to int and uses the COCO rule, but in
the real COCO-WholeBody files the hand ``v`` values are floats in [0, 1] (scores
of the annotation process; the dataset author: any value > 0 is a valid label,
jin-s13/COCO-WholeBody issue #32), so the cast masks almost every label. Here the
convention is detected once per file (``flag_convention="auto"``), from the ``v``
of every valid hand in it:

- ``"coco"`` (every v is an integer in {0, 1, 2} and some v is 2):
  target = v == 2 (visible); mask = v in {1, 2} (labelled; 1 = labelled but occluded);
  v = 0 is "not labelled" -> mask 0.
- ``"score"`` (otherwise, every v in [0, 1]): v is a visibility score.
  mask = v > 0 (labelled, as the dataset author says); target = v >= ``score_threshold``
  (default 0.5). A keypoint with v = 0 carries no label, whatever its coordinates.
- values outside both conventions (negative, above 2, or non-integers above 1):
  AnnotationError naming the file.

``presence`` is not annotated in COCO; it is set to the mask. A hand is kept when
``{side}hand_valid`` is true, its box has w and h >= ``min_bbox_side`` (20 px) and at
least one keypoint is labelled (mask > 0). Pass ``flag_convention`` explicitly to
override the detection (e.g. a 0/1 file that means COCO's 0/1).
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import AnnotationError
from ..joints import NUM_JOINTS
from .base import MIN_BBOX_SIDE, DatasetReport, HandCropDataset, HandRecord, float_array

SIDES = (("right", True), ("left", False))
FLAG_CONVENTIONS = ("auto", "coco", "score")


def detect_flag_convention(flags: np.ndarray, path: str = "") -> str:
    """'coco' for integer 0/1/2 flags with some 2, 'score' for values in [0, 1]; else AnnotationError."""
    v = np.asarray(flags, dtype=np.float64).reshape(-1)
    if v.size == 0:
        return "score"
    integer = np.all(v == np.round(v))
    if integer and v.min() >= 0 and v.max() <= 2 and np.any(v == 2):
        return "coco"
    if v.min() >= 0 and v.max() <= 1:
        return "score"
    raise AnnotationError(f"keypoint flags in [{v.min():g}, {v.max():g}] fit neither COCO 0/1/2 nor a [0, 1] score",
                          path=path, field="hand_kpts")


def flags_to_labels(v: np.ndarray, convention: str, score_threshold: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(21,) flags -> target (21,), mask (21,) float32 under ``convention`` ('coco' or 'score')."""
    v = np.asarray(v, dtype=np.float64)
    if convention == "coco":
        vi = np.round(v)
        return (vi == 2).astype(np.float32), ((vi == 1) | (vi == 2)).astype(np.float32)
    if convention == "score":
        mask = v > 0
        return (mask & (v >= score_threshold)).astype(np.float32), mask.astype(np.float32)
    raise AnnotationError(f"unknown flag convention {convention!r}; choose one of {FLAG_CONVENTIONS}",
                          field="flag_convention")


def _hands(ann: dict, path: str):
    """Yield (side_name, is_right, box xywh (4,), kpts (21, 3)) for each valid hand of one annotation."""
    for side, is_right in SIDES:
        if not ann.get(f"{side}hand_valid", False):
            continue
        box = float_array(ann.get(f"{side}hand_box"), (4,), path=path, field_name=f"{side}hand_box")
        kpts = float_array(ann.get(f"{side}hand_kpts"), (NUM_JOINTS, 3), path=path, field_name=f"{side}hand_kpts")
        yield side, is_right, box, kpts


def scan_coco_wholebody(annotation_file: str | Path, image_dir: str | Path, subset: str, *,
                        min_bbox_side: float = MIN_BBOX_SIDE, flag_convention: str = "auto",
                        score_threshold: float = 0.5, strict: bool = False,
                        check_images: bool = True) -> tuple[list[HandRecord], DatasetReport, str]:
    """Parse one COCO-WholeBody annotation file into hand records; returns (records, report, convention)."""
    annotation_file, image_dir = Path(annotation_file), Path(image_dir)
    path = str(annotation_file)
    if flag_convention not in FLAG_CONVENTIONS:
        raise AnnotationError(f"unknown flag convention {flag_convention!r}; choose one of {FLAG_CONVENTIONS}",
                              field="flag_convention")
    try:
        data = json.loads(annotation_file.read_bytes())
    except FileNotFoundError:
        raise AnnotationError("annotation file does not exist", path=path) from None
    except (ValueError, UnicodeDecodeError) as e:
        raise AnnotationError(f"not valid JSON ({e})", path=path) from None
    if not isinstance(data, dict) or not isinstance(data.get("images"), list) \
            or not isinstance(data.get("annotations"), list):
        raise AnnotationError("expected an object with 'images' and 'annotations' lists", path=path)
    images: dict[Any, str] = {}
    for im in data["images"]:
        if isinstance(im, dict) and "id" in im and "file_name" in im:
            images[im["id"]] = str(im["file_name"])

    report = DatasetReport()
    report.counts[subset]["kept"] += 0
    # First pass: the hands that parse, so the flag convention is judged on the whole file.
    hands = []
    for k, ann in enumerate(data["annotations"]):
        where = f"{path} (annotation {k}, id {ann.get('id') if isinstance(ann, dict) else '?'})"
        try:
            if not isinstance(ann, dict):
                raise AnnotationError("expected an object", path=where)
            for side, is_right, box, kpts in _hands(ann, where):
                hands.append((k, ann, side, is_right, box, kpts, where))
        except AnnotationError as e:
            if strict:
                raise
            report.add(subset, "malformed", where, str(e))
    convention = flag_convention
    if convention == "auto":
        flags = np.concatenate([h[5][:, 2] for h in hands]) if hands else np.zeros(0)
        convention = detect_flag_convention(flags, path)

    # One listing of the image folder instead of a stat per hand.
    listing = {p.name for p in image_dir.iterdir()} if check_images and image_dir.is_dir() else set()

    def image_exists(p: Path) -> bool:
        return p.name in listing if p.parent == image_dir else p.is_file()

    records: list[HandRecord] = []
    for k, ann, side, is_right, box_xywh, kpts, where in hands:
        file_name = images.get(ann.get("image_id"))
        if file_name is None:
            if strict:
                raise AnnotationError(f"image_id {ann.get('image_id')!r} is not in 'images'", path=where,
                                      field="image_id")
            report.add(subset, "malformed", where, "image_id not in images")
            continue
        x, y, w, h = box_xywh
        if w < min_bbox_side or h < min_bbox_side:
            report.add(subset, "small_box", where, f"{side} hand box {box_xywh.tolist()}")
            continue
        target, mask = flags_to_labels(kpts[:, 2], convention, score_threshold)
        if mask.sum() == 0:
            report.add(subset, "no_labels", where, f"{side} hand has no labelled keypoint")
            continue
        image_path = image_dir / file_name
        if check_images and not image_exists(image_path):
            report.add(subset, "missing_image", where, str(image_path))
            continue
        records.append(HandRecord(
            image_path=str(image_path), box=np.array([x, y, x + w, y + h]), is_right=is_right,
            target=target, mask=mask, presence=mask.copy(),
            keypoints=np.where(mask[:, None] > 0, kpts[:, :2], np.nan).astype(np.float32),
            subset=subset, name=f"{ann.get('id', k)}_{side[0]}", source=path))
        report.add(subset, "kept")
    return records, report, convention


def _split_of(subset: str) -> str:
    """'val2017' -> 'val', 'train' -> 'train'."""
    return re.sub(r"\d+$", "", subset)


class CocoWholeBodyHands(HandCropDataset):
    """Hands of COCO-WholeBody (or any file in its format).

    Args:
        annotation_file: the COCO-WholeBody JSON.
        image_dir: the folder of its images.
        subset: the name used in meta and reports (default: the image folder's name).
        flag_convention: 'auto' (per file, see the module docstring), 'coco' or 'score'.
        score_threshold: visible when v >= this, under the 'score' convention.
        min_bbox_side, strict, augment, seed, normalize: as for HIntDataset.
    ``self.flag_convention`` holds the convention used.
    """

    def __init__(self, annotation_file: str | Path, image_dir: str | Path, subset: str | None = None, *,
                 min_bbox_side: float = MIN_BBOX_SIDE, flag_convention: str = "auto",
                 score_threshold: float = 0.5, strict: bool = False, warn: bool = True, **kwargs):
        self._init_many([(annotation_file, image_dir, subset or Path(image_dir).name)],
                        min_bbox_side=min_bbox_side, flag_convention=flag_convention,
                        score_threshold=score_threshold, strict=strict, warn=warn, **kwargs)

    def _init_many(self, sources, *, min_bbox_side, flag_convention, score_threshold, strict, warn, **kwargs):
        records: list[HandRecord] = []
        report = DatasetReport()
        conventions = {}
        for annotation_file, image_dir, subset in sources:
            recs, rep, conv = scan_coco_wholebody(annotation_file, image_dir, subset, min_bbox_side=min_bbox_side,
                                                  flag_convention=flag_convention,
                                                  score_threshold=score_threshold, strict=strict)
            records.extend(recs)
            report.merge(rep)
            conventions[subset] = conv
        if not records:
            raise AnnotationError(f"no usable hands:\n{report.summary()}",
                                  path=", ".join(str(s[0]) for s in sources), field="annotations")
        self.flag_conventions = conventions
        self.flag_convention = next(iter(conventions.values())) if len(set(conventions.values())) == 1 else "mixed"
        super().__init__(records, report, **kwargs)
        if warn:
            report.warn("COCO-WholeBody hands")

    @classmethod
    def from_root(cls, root: str | Path, subsets: Sequence[str] | None = None, **kwargs) -> "CocoWholeBodyHands":
        """From a COCO folder (``annotations/*wholebody*<split>*.json`` + ``<subset>/`` images; subsets
        default to ``val2017``) or from one annotation JSON (images next to it, or ``image_dir=``)."""
        root = Path(root)
        if root.is_file():
            image_dir = kwargs.pop("image_dir", root.parent)
            return cls(root, image_dir, (subsets or [None])[0], **kwargs)
        if not root.is_dir():
            raise AnnotationError("COCO root does not exist", path=root)
        sources = []
        for subset in subsets or ["val2017"]:
            split = _split_of(subset)
            found = sorted((root / "annotations").glob(f"*wholebody*{split}*.json"))
            if not found:
                raise AnnotationError(f"no annotations/*wholebody*{split}*.json for subset {subset!r}", path=root,
                                      field="subsets")
            sources.append((found[0], root / subset, subset))
        self = cls.__new__(cls)
        init_keys = ("min_bbox_side", "flag_convention", "score_threshold", "strict", "warn")
        defaults = {"min_bbox_side": MIN_BBOX_SIDE, "flag_convention": "auto", "score_threshold": 0.5,
                    "strict": False, "warn": True}
        opts = {k: kwargs.pop(k, defaults[k]) for k in init_keys}
        self._init_many(sources, **opts, **kwargs)
        return self
