"""handvis-multiview reader: a ``scene.json`` with cameras and per-view hands (docs/multiview_format.md)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import numpy as np

from handvis.errors import AnnotationError
from handvis.joints import NUM_JOINTS as J
from handvis.triangulation.rig import CameraRig
from handvis.triangulation.readers._files import field_array
from handvis.triangulation.readers.frame import MultiViewFrame

__all__ = ["read_multiview"]


def read_multiview(scene: str | Path) -> Iterator[MultiViewFrame]:
    """Frames of a handvis-multiview ``scene.json`` (a folder holding it, or the file itself)."""
    path = Path(scene)
    if path.is_dir():
        path = path / "scene.json"
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise AnnotationError(f"cannot read ({exc.strerror})", path=path) from None
    except json.JSONDecodeError as exc:
        raise AnnotationError(f"not valid JSON ({exc})", path=path) from None
    if not isinstance(data, dict) or data.get("format") != "handvis-multiview":
        raise AnnotationError("not a handvis-multiview file", path=path, field="format")
    if data.get("version") != 1:
        raise AnnotationError(f"unsupported version {data.get('version')!r}", path=path, field="version")
    rig = CameraRig.from_dicts(data.get("cameras"), source=str(path))
    V = len(rig)
    frames = data.get("frames")
    if not isinstance(frames, list):
        raise AnnotationError("must be a list", path=path, field="frames")
    for fi, fr in enumerate(frames):
        _need(isinstance(fr, dict), "must be an object with 'hands'", path, f"frames[{fi}]")
        hands = fr.get("hands") or []
        _need(isinstance(hands, list), "must be a list of hands", path, f"frames[{fi}].hands")
        for hi, hand in enumerate(hands):
            where = f"frames[{fi}].hands[{hi}]"
            _need(isinstance(hand, dict), "must be an object with 'views'", path, where)
            views = hand.get("views") or []
            _need(isinstance(views, list), "must be a list (one per camera)", path, f"{where}.views")
            if len(views) != V:
                raise AnnotationError(f"has {len(views)} views but there are {V} cameras", path=path,
                                      field=f"{where}.views")
            for v, view in enumerate(views):
                _need(isinstance(view, dict), "must be an object", path, f"{where}.views[{v}]")
            j3 = hand.get("joints_3d")
            if j3 is not None:
                j3 = field_array(hand, "joints_3d", (J, 3), path, f"{where}.joints_3d")
            gt2d = np.full((V, J, 2), np.nan)
            gvis = np.full((V, J), np.nan)
            images = []
            for v, view in enumerate(views):
                img = view.get("image")
                images.append(None if img is None else str(path.parent / img))
                if view.get("keypoints_2d") is not None:  # 21 [u, v] pairs
                    gt2d[v] = field_array(view, "keypoints_2d", (J, 2), path, f"{where}.views[{v}].keypoints_2d")
                if view.get("visibility") is not None:
                    gvis[v] = field_array(view, "visibility", (J,), path, f"{where}.views[{v}].visibility")
            if j3 is not None and np.all(np.isnan(gt2d)):
                gt2d = rig.project(j3)
            yield MultiViewFrame("multiview", path.parent.name, str(fr.get("index", fi)),
                                 "right" if hand.get("is_right", True) else "left", rig, images,
                                 gt_joints_3d=j3, gt_points_2d=gt2d,
                                 gt_visibility=None if np.all(np.isnan(gvis)) else gvis)


def _need(ok: bool, message: str, path, field: str) -> None:
    """AnnotationError naming the file and the field unless ``ok`` (a malformed scene.json entry)."""
    if not ok:
        raise AnnotationError(message, path=path, field=field)
