"""Hands from a JSON-lines file: the simple format for users' own data.

One object per line (blank lines and lines starting with ``#`` are ignored)::

    {"image": "imgs/0001.jpg", "box": [x0, y0, x1, y1], "is_right": true,
     "visibility": [21 values 0/1], "mask": [21, optional], "presence": [21, optional],
     "keypoints": [[x, y] x 21, optional], "keypoints_from": "optional: the detector that gave them",
     "id": "optional name"}

``image`` is relative to the JSON-lines file (or absolute). ``visibility`` is the
target (1 visible). ``mask`` defaults to all ones; ``presence`` defaults to the mask. Also read, the
spelling of labelled-hand files such as ``real-hands/*.jsonl``: ``box_xyxy`` for ``box``, ``side``
("left" / "right") for ``is_right``, and ``visible`` (0, 1 or null = unlabelled, masked out; a hand
whose ``visible`` is null has no labels and is skipped, counted as ``no_labels``) for ``visibility``;
``side`` null (a source that did not keep it) is read as a right hand and counted as ``side_defaulted``.
``keypoints_from`` says the keypoints are a detector's (e.g. ``handvis predict``'s), not an
annotator's: ``handvis evaluate`` then reads the hand's joints at them, as predict does. The subset
name is the file's stem. A malformed line raises AnnotationError naming
``file:line`` and the field; with ``strict=False`` it is counted (``malformed``)
and skipped. Boxes with w or h below ``min_bbox_side`` are counted as ``small_box``.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from handvis._check import as_side
from handvis.errors import AnnotationError
from handvis.joints import NUM_JOINTS
from handvis.data.base import MIN_BBOX_SIDE, DatasetReport, HandCropDataset, HandRecord, check_box_xyxy, float_array


def _labels(obj: dict, key: str, where: str, default: np.ndarray | None) -> np.ndarray:
    if obj.get(key) is None:
        if default is None:
            raise AnnotationError("missing", path=where, field=key)
        return default
    arr = float_array(obj[key], (NUM_JOINTS,), path=where, field_name=key)
    if not np.all((arr == 0) | (arr == 1)):
        raise AnnotationError("values must be 0 or 1", path=where, field=key)
    return arr.astype(np.float32)


def _first_key(obj: dict, keys: tuple[str, ...], where: str, why: str = "") -> str:
    """The first of ``keys`` the line has (the others are accepted spellings), or AnnotationError."""
    for k in keys:
        if k in obj:
            return k
    also = f" (or {', '.join(repr(k) for k in keys[1:])})" if len(keys) > 1 else ""
    raise AnnotationError(f"missing{also}{' ' + why if why else ''}", path=where, field=keys[0])


def parse_line(obj: Any, folder: Path, where: str) -> dict:
    """Check one parsed line; returns image path, box, is_right, target, mask, presence, keypoints, name."""
    if not isinstance(obj, dict):
        raise AnnotationError(f"expected an object, got {type(obj).__name__}", path=where)
    image = obj.get("image")
    if not isinstance(image, str) or not image:
        raise AnnotationError("expected an image path string", path=where, field="image")
    box_key = _first_key(obj, ("box", "box_xyxy"), where)
    box = check_box_xyxy(float_array(obj[box_key], (4,), path=where, field_name=box_key), path=where,
                         field_name=box_key)
    side_key = _first_key(obj, ("is_right", "side"), where, "(true / \"right\" for a right hand, false / \"left\" "
                                                           "for a left one)")
    side_unknown = side_key == "side" and obj["side"] is None   # such files: "the source did not keep it"
    is_right = True if side_unknown else as_side(obj[side_key], side_key, path=where, error=AnnotationError)
    mask = _labels(obj, "mask", where, np.ones(NUM_JOINTS, np.float32))
    if "visibility" not in obj and "visible" in obj:   # null = unlabelled (unsure), masked out
        raw = [None] * NUM_JOINTS if obj["visible"] is None else obj["visible"]   # (a file's lines skip these)
        if (not isinstance(raw, list) or len(raw) != NUM_JOINTS
                or any(v is not None and (isinstance(v, bool) or v not in (0, 1)) for v in raw)):
            raise AnnotationError(f"expected {NUM_JOINTS} values 0, 1 or null", path=where, field="visible")
        if "mask" not in obj:
            mask = np.array([v is not None for v in raw], np.float32)
        obj = dict(obj, visibility=[0 if v is None else v for v in raw])
    target = _labels(obj, "visibility", where, None)
    presence = _labels(obj, "presence", where, mask.copy())
    keypoints = None
    if obj.get("keypoints") is not None:
        keypoints = float_array(obj["keypoints"], (NUM_JOINTS, 2), path=where,
                                field_name="keypoints").astype(np.float32)
    image_path = Path(image) if Path(image).is_absolute() else folder / image
    return {"image_path": image_path, "box": box, "is_right": is_right, "target": target, "mask": mask,
            "presence": presence, "keypoints": keypoints, "name": str(obj.get("id", "")),
            "keypoints_given": keypoints is not None and bool(obj.get("keypoints_from")), "side_unknown": side_unknown}


def scan_jsonl(path: str | Path, subset: str | None = None, *, min_bbox_side: float = MIN_BBOX_SIDE,
               strict: bool = True, check_images: bool = True) -> tuple[list[HandRecord], DatasetReport]:
    """Parse a JSON-lines file into records and a report."""
    path = Path(path)
    subset = subset or path.stem
    report = DatasetReport()
    report.counts[subset]["kept"] += 0
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise AnnotationError("file does not exist", path=path) from None
    except UnicodeDecodeError as e:
        raise AnnotationError(f"not UTF-8 text ({e})", path=path) from None
    records: list[HandRecord] = []
    for number, line in enumerate(lines, start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        where = f"{path}:{number}"
        try:
            try:
                obj = json.loads(line)
            except ValueError as e:
                raise AnnotationError(f"not valid JSON ({e})", path=where) from None
            if isinstance(obj, dict) and "visibility" not in obj and "visible" in obj and obj["visible"] is None:
                report.add(subset, "no_labels", where, "visible is null: a hand without labels")
                continue
            item = parse_line(obj, path.parent, where)
        except AnnotationError as e:
            if strict:
                raise
            report.add(subset, "malformed", where, str(e))
            continue
        box = item["box"]
        if box[2] - box[0] < min_bbox_side or box[3] - box[1] < min_bbox_side:
            report.add(subset, "small_box", where, f"box {box.tolist()}")
            continue
        if check_images and not item["image_path"].is_file():
            report.add(subset, "missing_image", where, str(item["image_path"]))
            continue
        records.append(HandRecord(
            image_path=str(item["image_path"]), box=box, is_right=item["is_right"], target=item["target"],
            mask=item["mask"], presence=item["presence"], keypoints=item["keypoints"], subset=subset,
            name=item["name"] or f"{number}", source=where, keypoints_given=item["keypoints_given"]))
        report.add(subset, "kept")
        if item["side_unknown"]:
            report.add(subset, "side_defaulted", where, "side is null: read as a right hand")
    return records, report


class JsonlHands(HandCropDataset):
    """Hands from one or more JSON-lines files (see the module docstring).

    Args:
        paths: a ``.jsonl`` file or a list of them (one subset each, named by the stem).
        strict: True (default) raises on the first malformed line; False counts and skips it.
        min_bbox_side, augment, seed, normalize: as for HIntDataset.
    """

    def __init__(self, paths: str | Path | Sequence[str | Path], *, min_bbox_side: float = MIN_BBOX_SIDE,
                 strict: bool = True, warn: bool = True, **kwargs):
        if isinstance(paths, (str, Path)):
            paths = [paths]
        records: list[HandRecord] = []
        report = DatasetReport()
        for p in paths:
            recs, rep = scan_jsonl(p, min_bbox_side=min_bbox_side, strict=strict)
            records.extend(recs)
            report.merge(rep)
        if not records:
            raise AnnotationError(f"no usable hands:\n{report.summary()}", path=", ".join(map(str, paths)))
        super().__init__(records, report, **kwargs)
        if warn:
            report.warn("JSON-lines hands")

    @classmethod
    def from_root(cls, root: str | Path, subsets: Sequence[str] | None = None, **kwargs) -> "JsonlHands":
        """A ``.jsonl`` file, or a folder of ``<subset>.jsonl`` files (all of them when subsets is None)."""
        root = Path(root)
        if root.is_file():
            return cls(root, **kwargs)
        if not root.is_dir():
            raise AnnotationError("does not exist", path=root)
        if subsets is None:
            paths = sorted(root.glob("*.jsonl"))
            if not paths:
                raise AnnotationError("no .jsonl files", path=root)
        else:
            paths = [root / f"{s}.jsonl" for s in subsets]
            for p in paths:
                if not p.is_file():
                    raise AnnotationError("subset file does not exist", path=p, field="subsets")
        return cls(paths, **kwargs)
