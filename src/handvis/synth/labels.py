"""Per-joint visibility labels from a rendered z-buffer and part-id buffer, and the hand's box.

A joint is ``visible`` iff the point of its joint sphere nearest to the camera is not
covered in the z-buffer; otherwise the part id at that pixel says who covers it
(``self_occluded`` by the hand itself, ``object_occluded`` by an object or the second
hand); joints projecting outside the image are ``outside``.

Part ids: 0 background; 1..31 the annotated hand (1..20 the segment ending at that joint,
see hand_model.PART_*); 32..63 objects; 64..95 the second hand (64 + its hand part id).
"""
from __future__ import annotations

import numpy as np

import handvis.synth.hand_model as hm
from handvis.joints import FINGERTIPS, NUM_JOINTS
from handvis.synth.render import NEAR

__all__ = ["LABELS", "VISIBLE", "SELF_OCCLUDED", "OBJECT_OCCLUDED", "OUTSIDE", "OBJECT_BASE", "SECOND_HAND_BASE",
           "VIS_TOL", "joint_spheres", "label_joints", "hand_box"]

LABELS: tuple[str, ...] = ("visible", "self_occluded", "object_occluded", "outside")
VISIBLE, SELF_OCCLUDED, OBJECT_OCCLUDED, OUTSIDE = range(4)
OBJECT_BASE = 32
SECOND_HAND_BASE = 64
# Depth tolerance of the visibility test: a joint counts as covered only if something is
# this much nearer than its front point (absorbs the knuckle bumps and the rounding of
# the cone-to-cap seams).
VIS_TOL = 0.003


def joint_spheres(skel: hm.HandSkeleton) -> tuple[np.ndarray, np.ndarray]:
    """Centres (21, 3) and radii (21,) of the joint spheres in the hand frame.

    Fingertip keypoints lie on the end of the surface, so their sphere is the tip cap.
    """
    centres = skel.joints.copy()
    for tip in FINGERTIPS:
        centres[tip] = skel.joints[tip] - skel.direction[tip] * skel.radius[tip]
    return centres, skel.radius.copy()


def label_joints(keypoints_2d: np.ndarray, centres_cam: np.ndarray, radii: np.ndarray, K: np.ndarray,
                 depth: np.ndarray, part_ids: np.ndarray, part_offset: int = 0) -> np.ndarray:
    """Per-joint label codes (21,) in LABELS order from a rendered z-buffer.

    keypoints_2d (21, 2) pixels; centres_cam (21, 3) joint sphere centres in the camera frame;
    radii (21,); depth (H, W) and part_ids (H, W) from the same render. A joint is covered
    when the z-buffer at its front point's pixel is nearer than that point by more than
    VIS_TOL; covering by the joint's own adjacent segments counts only beyond its radius
    (those segments enclose the joint, they do not hide it).
    """
    H, W = depth.shape
    labels = np.full(NUM_JOINTS, VISIBLE, np.int64)
    front = centres_cam - radii[:, None] * centres_cam / np.linalg.norm(centres_cam, axis=1, keepdims=True)
    uvf = front @ K.T
    uvf = uvf[:, :2] / uvf[:, 2:]
    for j in range(NUM_JOINTS):
        u, v = keypoints_2d[j]
        if not (0.0 <= u <= W - 1 and 0.0 <= v <= H - 1) or centres_cam[j, 2] <= NEAR:
            labels[j] = OUTSIDE
            continue
        i = int(np.clip(np.rint(uvf[j, 0]), 0, W - 1))
        k = int(np.clip(np.rint(uvf[j, 1]), 0, H - 1))
        zb, pid = float(depth[k, i]), int(part_ids[k, i])
        gap = front[j, 2] - zb  # > 0: something is in front of the joint's front point
        if gap <= VIS_TOL:
            continue
        own = pid - part_offset
        if 0 < own <= hm.HAND_PART_MAX:
            if own in hm.adjacent_parts(j) and gap <= radii[j] + VIS_TOL:
                continue
            labels[j] = SELF_OCCLUDED
        else:
            labels[j] = OBJECT_OCCLUDED
    return labels


def hand_box(keypoints_2d: np.ndarray, part_ids: np.ndarray, part_offset: int = 0) -> np.ndarray | None:
    """Tight xyxy box (4,) of the hand's rendered pixels (forearm excluded) and its joints.

    keypoints_2d (21, 2) pixels; part_ids (H, W). Joints outside the image are clipped onto
    its border; None if no part of the hand is in view.
    """
    H, W = part_ids.shape
    own = part_ids.astype(np.int32) - part_offset
    mask = (own > 0) & (own <= hm.HAND_PART_MAX) & (own != hm.PART_FOREARM)
    kp = keypoints_2d
    inside = (kp[:, 0] >= 0) & (kp[:, 0] <= W - 1) & (kp[:, 1] >= 0) & (kp[:, 1] <= H - 1)
    if not mask.any() and not inside.any():
        return None
    xs, ys = [np.clip(kp[:, 0], 0, W)], [np.clip(kp[:, 1], 0, H)]
    if mask.any():
        yy, xx = np.nonzero(mask)
        xs += [np.array([xx.min() - 0.5, xx.max() + 0.5])]
        ys += [np.array([yy.min() - 0.5, yy.max() + 0.5])]
    x = np.concatenate(xs)
    y = np.concatenate(ys)
    return np.array([max(x.min(), 0.0), max(y.min(), 0.0), min(x.max(), W), min(y.max(), H)])
