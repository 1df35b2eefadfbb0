"""HInt hands: ``<root>/<subset>/<base>.{json,jpg}`` pairs with per-joint occlusion and existence.

Any subset names work: the real ones are ``{TRAIN,VAL,TEST}_{ego4d,epick,newdays}_img``
(and ``{VAL,TEST}_ego4d_seq``), the synthetic ones ``{TRAIN,VAL,TEST}_synth_img``.

One JSON per hand, either a dict or a list whose first element is used:

- ``bbox``: xyxy, flat ``[x0, y0, x1, y1]`` or nested ``[[...]]``, with x1 > x0 and y1 > y0;
- ``keypoints``: 21 x 2 image pixels (optional here; used for drawing);
- ``occlusion``: 21 values, 1 = occluded;
- ``existence``: 21 values, 0 = outside the image;
- ``joints_3d`` (21 x 3, camera frame) with ``K`` (3 x 3): optional (``handvis synth`` writes
  them); read as each joint's depth relative to the hand (:func:`joint_depth_px`), which
  ``data.landmarks: true_3d`` trains on.

Labels as in the published recipe: ``target = (existence > .5) & (occlusion < .5)``,
``mask`` = all ones (out of frame counts as not visible), ``presence = existence > .5``.
If ``occlusion`` or ``existence`` is missing or has a length other than 21, it
defaults to zeros (occlusion) or ones (existence); such hands are kept and counted
(``occlusion_defaulted`` / ``existence_defaulted``).

Skipped and counted per subset (see ``report``): ``bad_labels`` (an occlusion or
existence value outside [0, 1], e.g. 7 or -1: a broken label is not guessed at), ``bad_side`` (the base name does
not end in ``_r`` or ``_l``), ``missing_image`` (a JSON without its image, e.g.
Ego4D frames not downloaded: the published loader skipped these silently),
``malformed`` (unparseable JSON, a bbox that is not 4 numbers or has x1 <= x0,
non-numeric values; the file is recorded; ``strict=True`` raises AnnotationError
instead), ``small_box`` (w or h below ``min_bbox_side``, 20 px).

All JSONs are parsed once, at construction; images are read in ``__getitem__``.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from handvis.errors import AnnotationError
from handvis.joints import NUM_JOINTS
from handvis.data.base import (MIN_BBOX_SIDE, DatasetReport, HandCropDataset, HandRecord, check_box_xyxy, find_image,
                   float_array)


def discover_subsets(root: Path) -> list[str]:
    """Sub-folders of ``root`` that hold at least one JSON file, sorted."""
    out = []
    with os.scandir(root) as it:
        for entry in it:
            if entry.is_dir() and any(n.endswith(".json") for n in os.listdir(entry.path)):
                out.append(entry.name)
    return sorted(out)


def side_of(base: str) -> bool | None:
    """True for ``*_r``, False for ``*_l``, None otherwise."""
    if base.endswith("_r"):
        return True
    if base.endswith("_l"):
        return False
    return None


def _per_joint(ann: dict, key: str, default: float, path: str, notes: list[str]) -> np.ndarray:
    """A 21-vector from ``ann[key]``; the default when missing or of another length (noted)."""
    if key not in ann or ann[key] is None:
        notes.append(f"{key}_defaulted")
        return np.full(NUM_JOINTS, default)
    arr = float_array(ann[key], None, path=path, field_name=key).reshape(-1)
    if arr.size != NUM_JOINTS:
        notes.append(f"{key}_defaulted")
        return np.full(NUM_JOINTS, default)
    return arr


def joint_depth_px(joints_3d: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(21, 3) camera-frame joints and (3, 3) intrinsics -> (21,) depth in image pixels.

    Each joint's depth behind the hand's mean depth, at the scale of the image's x and y
    (weak perspective: metres times focal length over mean depth), larger = farther, the
    convention of MediaPipe's landmark z.
    """
    z = joints_3d[:, 2]
    focal = 0.5 * (K[0, 0] + K[1, 1])
    return (z - z.mean()) * focal / z.mean()


def _depth(ann: dict, path: str, notes: list[str]) -> np.ndarray | None:
    if ann.get("joints_3d") is None or ann.get("K") is None:
        return None
    try:  # optional extras: a broken one loses the depth, not the hand's visibility labels
        X = float_array(ann["joints_3d"], None, path=path, field_name="joints_3d")
        K = float_array(ann["K"], None, path=path, field_name="K")
    except AnnotationError:
        notes.append("joints_3d_ignored")
        return None
    if X.shape != (NUM_JOINTS, 3) or K.shape != (3, 3) or np.any(X[:, 2] <= 0) or K[0, 0] <= 0 or K[1, 1] <= 0:
        notes.append("joints_3d_ignored")
        return None
    return joint_depth_px(X, K)


def parse_hint_annotation(text: str | bytes, path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                  np.ndarray | None, list[str], np.ndarray | None]:
    """Parse one HInt JSON.

    Returns box (4,) xyxy, occlusion (21,), existence (21,), keypoints (21, 2) or None,
    notes (labels that fell back to defaults) and depth (21,) image pixels or None (see
    :func:`joint_depth_px`). Raises AnnotationError naming path and field.
    """
    try:
        ann: Any = json.loads(text)
    except (ValueError, UnicodeDecodeError) as e:
        raise AnnotationError(f"not valid JSON ({e})", path=path) from None
    if isinstance(ann, list):
        if not ann:
            raise AnnotationError("empty list", path=path)
        ann = ann[0]
    if not isinstance(ann, dict):
        raise AnnotationError(f"expected an object (or a list of objects), got {type(ann).__name__}", path=path)
    if "bbox" not in ann:
        raise AnnotationError("missing", path=path, field="bbox")
    box = check_box_xyxy(float_array(ann["bbox"], (4,), path=path, field_name="bbox"), path=path)
    notes: list[str] = []
    occlusion = _per_joint(ann, "occlusion", 0.0, path, notes)
    existence = _per_joint(ann, "existence", 1.0, path, notes)
    keypoints = None
    if ann.get("keypoints") is not None:
        kp = float_array(ann["keypoints"], None, path=path, field_name="keypoints")
        if kp.ndim == 2 and kp.shape[0] == NUM_JOINTS and kp.shape[1] >= 2:
            keypoints = kp[:, :2]
        elif kp.size == NUM_JOINTS * 2:
            keypoints = kp.reshape(NUM_JOINTS, 2)
        else:
            notes.append("keypoints_ignored")
    depth = _depth(ann, path, notes) if keypoints is not None else None
    return box, occlusion, existence, keypoints, notes, depth


def label_problem(occlusion: np.ndarray, existence: np.ndarray) -> str:
    """'' when both label vectors are in [0, 1] (HInt uses 0 and 1), else what is wrong (field first)."""
    for name, arr in (("occlusion", occlusion), ("existence", existence)):
        out = arr[(arr < 0) | (arr > 1)]
        if out.size:
            return f"{name} has {out[0]:g} (values must be 0 or 1; 1 = {'occluded' if name == 'occlusion' else 'in the image'})"
    return ""


def scan_hint_subset(root: Path, subset: str, *, min_bbox_side: float = MIN_BBOX_SIDE,
                     strict: bool = False) -> tuple[list[HandRecord], DatasetReport]:
    """Parse every JSON of one subset folder into records (sorted by base name) and a report."""
    folder = root / subset
    report = DatasetReport()
    report.counts[subset]["kept"] += 0  # a subset with nothing usable still shows up
    names = set(os.listdir(folder))
    records: list[HandRecord] = []
    for json_name in sorted(n for n in names if n.endswith(".json")):
        base = json_name[:-5]
        path = folder / json_name
        is_right = side_of(base)
        if is_right is None:
            report.add(subset, "bad_side", path, "name must end in _r or _l")
            continue
        image_path = find_image(folder, base, names)
        if image_path is None:
            report.add(subset, "missing_image", path, f"no {base}.jpg")
            continue
        try:
            box, occlusion, existence, keypoints, notes, depth = parse_hint_annotation(path.read_bytes(), str(path))
        except AnnotationError as e:
            if strict:
                raise
            report.add(subset, "malformed", path, str(e))
            continue
        bad = label_problem(occlusion, existence)
        if bad:
            if strict:
                raise AnnotationError(bad, path=path, field=bad.split(" ", 1)[0])
            report.add(subset, "bad_labels", path, bad)
            continue
        if box[2] - box[0] < min_bbox_side or box[3] - box[1] < min_bbox_side:
            report.add(subset, "small_box", path, f"box {box.tolist()} smaller than {min_bbox_side} px")
            continue
        for note in notes:
            report.add(subset, note, path)
        present = existence > 0.5
        records.append(HandRecord(
            image_path=str(image_path), box=box, is_right=is_right,
            target=(present & (occlusion < 0.5)).astype(np.float32),
            mask=np.ones(NUM_JOINTS, np.float32), presence=present.astype(np.float32),
            keypoints=None if keypoints is None else keypoints.astype(np.float32),
            subset=subset, name=base, source=str(path),
            depth=None if depth is None else depth.astype(np.float32)))
        report.add(subset, "kept")
    return records, report


class HIntDataset(HandCropDataset):
    """HInt (or synthetic HInt-layout) hands from ``root``'s subset folders.

    Args:
        root: folder holding one sub-folder per subset.
        subsets: subset folder names; None = every sub-folder with JSON files.
        min_bbox_side: drop boxes with w or h below this (pixels).
        strict: raise AnnotationError on the first malformed JSON instead of counting it.
        augment, seed, normalize, size, expand: see ``HandCropDataset``.

    Raises AnnotationError when a requested subset folder does not exist, when
    ``strict`` and a subset has no usable hand, or when no requested subset has any.
    """

    def __init__(self, root: str | Path, subsets: Sequence[str] | None = None, *,
                 min_bbox_side: float = MIN_BBOX_SIDE, strict: bool = False, warn: bool = True, **kwargs):
        root = Path(root)
        if not root.is_dir():
            raise AnnotationError("HInt root folder does not exist", path=root)
        subsets = list(subsets) if subsets is not None else discover_subsets(root)
        if not subsets:
            raise AnnotationError("no subset folders with JSON files", path=root)
        records: list[HandRecord] = []
        report = DatasetReport()
        for subset in subsets:
            folder = root / subset
            if not folder.is_dir():
                raise AnnotationError("subset folder does not exist", path=folder, field="subsets")
            recs, rep = scan_hint_subset(root, subset, min_bbox_side=min_bbox_side, strict=strict)
            if not recs and strict:
                raise AnnotationError(f"no usable hands ({rep.summary()})", path=folder, field="subsets")
            records.extend(recs)
            report.merge(rep)
        if not records:
            raise AnnotationError(f"no usable hands in any requested subset:\n{report.summary()}", path=root,
                                  field="subsets")
        self.root = root
        super().__init__(records, report, **kwargs)
        if warn:
            empty = [s for s in subsets if report.kept(s) == 0]
            report.warn(f"HInt {root}" + (f" (empty subsets: {', '.join(empty)})" if empty else ""))
