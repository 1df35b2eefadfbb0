"""Quality figures of a capture that need no ground truth.

* reprojection error of every output joint in every view it used, against that view's 2D
  detection (px);
* leave-one-view-out error: a joint with >= 3 used views is triangulated again without view v
  and projected into v (px) -- how well the other views predict a view they did not see;
* coverage: of the frames in which a hand is seen by >= 2 views, the fraction in which it is
  output (both hands: frames in which both are seen);
* distance of the hand's 3D wrist to the body's 3D wrist (an independent check that the hands
  are where the arms are).
"""
from __future__ import annotations

import numpy as np

from handvis.triangulation.rig import triangulate  # takes the rig (undistorts)

__all__ = ["reprojection_errors", "leave_one_out_errors", "coverage", "wrist_distance", "hand_output"]


def reprojection_errors(points_3d: np.ndarray, points_2d: np.ndarray, views_used: np.ndarray, rig) -> np.ndarray:
    """(F, V, H, 21) px error of points_3d (F, H, 21, 3) in the used views, NaN elsewhere.
    points_2d (F, V, H, 21, 2) distorted px as detected; views_used (F, V, H, 21) bool."""
    proj = np.moveaxis(rig.project(points_3d), -3, 1)                          # (F, V, H, 21, 2)
    err = np.linalg.norm(proj - points_2d, axis=-1)
    return np.where(views_used, err, np.nan)


def leave_one_out_errors(points_2d: np.ndarray, weights: np.ndarray, views_used: np.ndarray, rig) -> np.ndarray:
    """(F, V, H, 21) px: joints with >= 3 used views, triangulated without view v, measured in v."""
    F, V, H, J = views_used.shape
    pts = np.moveaxis(points_2d, 1, 2)                                         # (F, H, V, 21, 2)
    used = np.moveaxis(views_used, 1, 2)                                       # (F, H, V, 21)
    w = np.moveaxis(weights, 1, 2) * used
    enough = used.sum(2) >= 3                                                  # (F, H, 21)
    out = np.full((F, V, H, J), np.nan)
    for v in range(V):
        wv = w.copy()
        wv[:, :, v] = 0.0
        X = triangulate(pts, rig, wv, min_views=2).points_3d                   # (F, H, 21, 3)
        pv = rig[v].project(X)                                                 # (F, H, 21, 2)
        e = np.linalg.norm(pv - pts[:, :, v], axis=-1)
        out[:, v] = np.where(enough & used[:, :, v], e, np.nan)
    return out


def hand_output(valid: np.ndarray, min_joints: int = 11) -> np.ndarray:
    """(F, H) a hand counts as output in a frame when >= min_joints of its joints are valid."""
    return valid.sum(-1) >= min_joints


def coverage(valid: np.ndarray, seen_views: np.ndarray) -> dict[str, float]:
    """valid (F, H, 21); seen_views (F, H) number of views that see each hand.

    Returns per-hand and both-hands fractions of the frames seen by >= 2 views in which the
    hand(s) are output, and the frame counts."""
    out = hand_output(valid)
    seen = seen_views >= 2
    res: dict[str, float] = {}
    for h in range(valid.shape[1]):
        n = int(seen[:, h].sum())
        res[f"hand{h}_frames_seen"] = n
        res[f"hand{h}_fraction"] = float(out[seen[:, h], h].mean()) if n else float("nan")
    both = seen.all(1)
    res["both_frames_seen"] = int(both.sum())
    res["both_fraction"] = float(out[both].all(1).mean()) if both.any() else float("nan")
    return res


def wrist_distance(points_3d: np.ndarray, valid: np.ndarray, body_wrists: np.ndarray) -> np.ndarray:
    """(F, H) distance between each hand's joint 0 and the body's wrist (F, H, 3), NaN if either
    is missing."""
    d = np.linalg.norm(points_3d[:, :, 0] - body_wrists, axis=-1)
    return np.where(valid[:, :, 0], d, np.nan)
