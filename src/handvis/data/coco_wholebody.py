"""COCO-WholeBody hands: left and right hand boxes and 21 keypoints per person annotation.

Annotation JSON: ``images`` (id, file_name) and ``annotations`` with
``{right,left}hand_valid``, ``{right,left}hand_box`` (x, y, w, h) and
``{right,left}hand_kpts`` (63 numbers: x, y, v per joint). Joint order is already
the handvis (OpenPose) order.

The flag ``v``: one real annotation file mixes two kinds of hands (jin-s13/COCO-WholeBody's
own val file has 1454 of one and 2502 of the other), so the kind is decided per hand:

- integer flags (every v of the hand is 0, 1 or 2): COCO's rule. target = v == 2 (visible);
  mask = v in {1, 2} (labelled; 1 = labelled but occluded); v = 0 is "not labelled" -> mask 0.
- float scores (every v in [0, 1], some not an integer): confidences of the annotation process
  (the dataset author: any v > 0 is a reliable keypoint, issue #32), not visibility. By default
  (``score_hands="mask"``) such a hand is masked out of the visibility targets, so it is skipped
  and counted (``score_masked``); ``score_hands="threshold"`` reads them as a visibility score
  instead: mask = v > 0, target = v >= ``score_threshold`` (default 0.5).
- anything else (negative, above 2, a non-integer above 1): the hand is ``malformed``
  (skipped and counted; ``strict=True`` raises AnnotationError naming the annotation).

``flag_convention="coco"`` reads every hand as integer flags (a float hand is malformed,
never rounded); ``"score"`` reads every hand as scores; ``"auto"`` (default) decides per hand.
How many hands of each kind were read is in ``hand_kinds`` and in the dataset's warning.

``presence`` is not annotated in COCO; it is set to the mask. A hand is kept when
``{side}hand_valid`` is true, its box has w and h >= ``min_bbox_side`` (20 px) and at
least one keypoint is labelled (mask > 0).
"""
from __future__ import annotations

import json
import re
import warnings
from collections import Counter
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from handvis.errors import AnnotationError
from handvis.joints import NUM_JOINTS
from handvis.data.base import MIN_BBOX_SIDE, DatasetReport, DatasetWarning, HandCropDataset, HandRecord, float_array

SIDES = (("right", True), ("left", False))
FLAG_CONVENTIONS = ("auto", "coco", "score")
SCORE_HANDS = ("mask", "threshold")


def hand_flag_kind(flags: np.ndarray, path: str = "") -> str:
    """'flags' when every v is 0, 1 or 2; 'scores' when every v is in [0, 1] and some is not an integer.

    Anything else raises AnnotationError (the hand is malformed).
    """
    v = np.asarray(flags, dtype=np.float64).reshape(-1)
    if v.size and np.all(v == np.round(v)) and v.min() >= 0 and v.max() <= 2:
        return "flags"
    if v.size and v.min() >= 0 and v.max() <= 1:
        return "scores"
    lo, hi = (v.min(), v.max()) if v.size else (float("nan"), float("nan"))
    raise AnnotationError(f"keypoint flags in [{lo:g}, {hi:g}] are neither COCO's integers 0/1/2 nor scores in "
                          "[0, 1]", path=path, field="hand_kpts")


def flags_to_labels(v: np.ndarray, convention: str, score_threshold: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(21,) flags -> target (21,), mask (21,) float32 under ``convention`` ('coco' or 'score')."""
    v = np.asarray(v, dtype=np.float64)
    if convention == "coco":
        return (v == 2).astype(np.float32), ((v == 1) | (v == 2)).astype(np.float32)
    if convention == "score":
        mask = v > 0
        return (mask & (v >= score_threshold)).astype(np.float32), mask.astype(np.float32)
    raise AnnotationError(f"unknown flag convention {convention!r}; choose one of {FLAG_CONVENTIONS}",
                          field="flag_convention")


def _read_as(kind: str, flag_convention: str, score_hands: str, where: str) -> str | None:
    """How to read one hand: 'coco', 'score', or None (masked out); AnnotationError when it cannot be read."""
    if flag_convention == "coco":
        if kind != "flags":
            raise AnnotationError("float scores where integer flags 0/1/2 were asked for (flag_convention='coco'); "
                                  "they are not rounded", path=where, field="hand_kpts")
        return "coco"
    if flag_convention == "score":
        return "score"
    if kind == "flags":
        return "coco"
    return "score" if score_hands == "threshold" else None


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
                        score_threshold: float = 0.5, score_hands: str = "mask", strict: bool = False,
                        check_images: bool = True) -> tuple[list[HandRecord], DatasetReport, Counter]:
    """Parse one COCO-WholeBody annotation file into hand records.

    Returns (records, report, kinds): ``kinds`` counts the valid hands read as 'flags' and 'scores'.
    """
    annotation_file, image_dir = Path(annotation_file), Path(image_dir)
    path = str(annotation_file)
    if flag_convention not in FLAG_CONVENTIONS:
        raise AnnotationError(f"unknown flag convention {flag_convention!r}; choose one of {FLAG_CONVENTIONS}",
                              field="flag_convention")
    if score_hands not in SCORE_HANDS:
        raise AnnotationError(f"unknown score_hands {score_hands!r}; choose one of {SCORE_HANDS}",
                              field="score_hands")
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
    kinds: Counter = Counter()
    # One listing of the image folder instead of a stat per hand.
    listing = {p.name for p in image_dir.iterdir()} if check_images and image_dir.is_dir() else set()

    def image_exists(p: Path) -> bool:
        return p.name in listing if p.parent == image_dir else p.is_file()

    records: list[HandRecord] = []
    for k, ann in enumerate(data["annotations"]):
        where = f"{path} (annotation {k}, id {ann.get('id') if isinstance(ann, dict) else '?'})"
        try:
            if not isinstance(ann, dict):
                raise AnnotationError("expected an object", path=where)
            hands = list(_hands(ann, where))
        except AnnotationError as e:
            if strict:
                raise
            report.add(subset, "malformed", where, str(e))
            continue
        for side, is_right, box_xywh, kpts in hands:
            try:
                kind = hand_flag_kind(kpts[:, 2], where)
                if np.any(kpts[:, 2] > 0):  # a hand without any label is of neither kind (it is no_labels)
                    kinds[kind] += 1
                reading = _read_as(kind, flag_convention, score_hands, where)
            except AnnotationError as e:
                if strict:
                    raise
                report.add(subset, "malformed", where, f"{side} hand: {e}")
                continue
            file_name = images.get(ann.get("image_id"))
            if file_name is None:
                if strict:
                    raise AnnotationError(f"image_id {ann.get('image_id')!r} is not in 'images'", path=where,
                                          field="image_id")
                report.add(subset, "malformed", where, "image_id not in images")
                continue
            if reading is None:
                report.add(subset, "score_masked", where, f"{side} hand has float scores, not visibility flags")
                continue
            x, y, w, h = box_xywh
            if w < min_bbox_side or h < min_bbox_side:
                report.add(subset, "small_box", where, f"{side} hand box {box_xywh.tolist()}")
                continue
            target, mask = flags_to_labels(kpts[:, 2], reading, score_threshold)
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
    return records, report, kinds


def _split_of(subset: str) -> str:
    """'val2017' -> 'val', 'train' -> 'train'."""
    return re.sub(r"\d+$", "", subset)


class CocoWholeBodyHands(HandCropDataset):
    """Hands of COCO-WholeBody (or any file in its format).

    Args:
        annotation_file: the COCO-WholeBody JSON.
        image_dir: the folder of its images.
        subset: the name used in meta and reports (default: the image folder's name).
        flag_convention: 'auto' (per hand, see the module docstring), 'coco' or 'score'.
        score_hands: 'mask' (default: float-score hands carry no visibility and are masked out) or
            'threshold' (read them as scores).
        score_threshold: visible when v >= this, where hands are read as scores.
        min_bbox_side, strict, augment, seed, normalize: as for HIntDataset.
    ``self.hand_kinds[subset]`` counts the hands read with integer 'flags' and float 'scores';
    ``self.flag_convention`` is 'coco', 'score' or 'mixed' (both kinds read).
    """

    def __init__(self, annotation_file: str | Path, image_dir: str | Path, subset: str | None = None, *,
                 min_bbox_side: float = MIN_BBOX_SIDE, flag_convention: str = "auto",
                 score_threshold: float = 0.5, score_hands: str = "mask", strict: bool = False, warn: bool = True,
                 **kwargs):
        self._init_many([(annotation_file, image_dir, subset or Path(image_dir).name)],
                        min_bbox_side=min_bbox_side, flag_convention=flag_convention,
                        score_threshold=score_threshold, score_hands=score_hands, strict=strict, warn=warn,
                        **kwargs)

    def _init_many(self, sources, *, min_bbox_side, flag_convention, score_threshold, score_hands, strict, warn,
                   **kwargs):
        records: list[HandRecord] = []
        report = DatasetReport()
        self.hand_kinds: dict[str, Counter] = {}
        for annotation_file, image_dir, subset in sources:
            recs, rep, kinds = scan_coco_wholebody(annotation_file, image_dir, subset, min_bbox_side=min_bbox_side,
                                                   flag_convention=flag_convention, score_threshold=score_threshold,
                                                   score_hands=score_hands, strict=strict)
            records.extend(recs)
            report.merge(rep)
            self.hand_kinds[subset] = kinds
        if warn:
            for subset, kinds in self.hand_kinds.items():
                if kinds["scores"]:
                    masked = (" are annotation confidences, not visibility: their joints are masked out of the "
                              "visibility targets (score_hands='threshold' reads them as scores)")
                    how = masked if flag_convention == "auto" and score_hands == "mask" else " were read as scores"
                    warnings.warn(f"COCO-WholeBody {subset}: {kinds['flags']} hands with integer flags 0/1/2 and "
                                  f"{kinds['scores']} with float scores; the float ones{how}", DatasetWarning,
                                  stacklevel=3)
        if not records:
            raise AnnotationError(f"no usable hands:\n{report.summary()}",
                                  path=", ".join(str(s[0]) for s in sources), field="annotations")
        total: Counter = sum(self.hand_kinds.values(), Counter())
        used = {"coco": "flags", "score": "scores"}.get(flag_convention)
        self.flag_convention = flag_convention if used else (
            "coco" if not total["scores"] else "score" if not total["flags"] else "mixed")
        self.flag_conventions = {s: self.flag_convention for s in self.hand_kinds}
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
        init_keys = ("min_bbox_side", "flag_convention", "score_threshold", "score_hands", "strict", "warn")
        defaults = {"min_bbox_side": MIN_BBOX_SIDE, "flag_convention": "auto", "score_threshold": 0.5,
                    "score_hands": "mask", "strict": False, "warn": True}
        opts = {k: kwargs.pop(k, defaults[k]) for k in init_keys}
        self._init_many(sources, **opts, **kwargs)
        return self
