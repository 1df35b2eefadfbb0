"""The record every multi-view dataset reader yields, and stacking records into arrays.

One :class:`MultiViewFrame` per (frame, hand): the rig for that frame (a new one per frame
where a camera moves, e.g. H2O's head camera), ground truth in handvis joint order and world
coordinates (metres), and per-view image paths.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from handvis.errors import AnnotationError
from handvis.joints import NUM_JOINTS as J
from handvis.triangulation.rig import CameraRig

__all__ = ["MultiViewFrame", "stack_frames"]


@dataclass
class MultiViewFrame:
    """One hand in one synchronised multi-view frame. V = len(rig)."""

    dataset: str
    sequence: str
    frame: str
    hand: str                                  # "right" / "left"
    rig: CameraRig
    images: list[str | None]                   # per view
    gt_joints_3d: np.ndarray | None = None     # (J, 3) world
    gt_points_2d: np.ndarray | None = None     # (V, J, 2), NaN where unknown
    gt_visibility: np.ndarray | None = None    # (V, J), NaN where unknown
    meta: dict = field(default_factory=dict)


def stack_frames(frames: Sequence[MultiViewFrame]) -> dict[str, np.ndarray | None]:
    """Stack frames into arrays: P (F, Vmax, 3, 4) per-frame projections, gt_points_2d (F, Vmax, J, 2),
    gt_joints_3d (F, J, 3), gt_visibility (F, Vmax, J). Frames with fewer views are padded with
    copies of their first camera and NaN points (which triangulation ignores)."""
    if not frames:
        raise AnnotationError("no frames to stack", field="frames")
    Vmax = max(len(f.rig) for f in frames)
    F = len(frames)
    P = np.empty((F, Vmax, 3, 4))
    g2 = np.full((F, Vmax, J, 2), np.nan)
    g3 = np.full((F, J, 3), np.nan)
    gv = np.full((F, Vmax, J), np.nan)
    has2 = has3 = hasv = False
    for i, fr in enumerate(frames):
        p = fr.rig.projections()
        P[i, :len(p)] = p
        P[i, len(p):] = p[0]
        if fr.gt_points_2d is not None:
            g2[i, :len(p)] = fr.gt_points_2d
            has2 = True
        if fr.gt_joints_3d is not None:
            g3[i] = fr.gt_joints_3d
            has3 = True
        if fr.gt_visibility is not None:
            gv[i, :len(p)] = fr.gt_visibility
            hasv = True
    return {"P": P, "gt_points_2d": g2 if has2 else None, "gt_joints_3d": g3 if has3 else None,
            "gt_visibility": gv if hasv else None, "num_views": np.array([len(f.rig) for f in frames])}
