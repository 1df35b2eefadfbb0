"""Exact per-joint visibility labels from the z-buffer: visible, self/object occluded, outside."""
from __future__ import annotations

import numpy as np
import pytest

import handvis.synth.hand_model as hm
from handvis.triangulation.camera import Camera
from handvis.synth.labels import OBJECT_BASE, joint_spheres
from handvis.synth.primitives import Box, Material
from handvis.synth.samples import pinhole, render_posed_hand

SIZE = 160
# Hand frame -> camera: palm towards the camera with fingers up; back towards the camera;
# radial (thumb/index) side towards the camera, i.e. the hand seen edge-on.
PALM = np.diag([1.0, -1.0, -1.0])
BACK = np.diag([-1.0, -1.0, 1.0])
EDGE = np.array([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]])


def _camera(f: float = 190.0, size: int = SIZE) -> Camera:
    return pinhole(f, size, size)


def _place(pose: hm.HandPose, R: np.ndarray, centre=(0.0, 0.0, 0.45), is_right=True):
    skel = hm.forward_kinematics(pose, is_right)
    return R, np.asarray(centre) - R @ skel.joints.mean(0)


def _render(pose_name: str, R: np.ndarray, extra=(), centre=(0.0, 0.0, 0.45), is_right=True, camera=None):
    pose = hm.pose_preset(pose_name)
    R, T = _place(pose, R, centre, is_right)
    return render_posed_hand(pose, R, T, camera or _camera(), is_right, extra=extra)


def _obj_material():
    return Material(np.array([0.2, 0.4, 0.8]), OBJECT_BASE)


def test_open_palm_fingertips_visible_and_nothing_occluded():
    s = _render("open", PALM)
    tips = list(hm.FINGER_ORDER)
    assert all(s.labels[j] == "visible" for j in (4, 8, 12, 16, 20)), (tips, s.labels)
    assert (s.labels == "visible").sum() >= 19
    assert s.visibility.dtype == np.uint8 and s.visibility.shape == (21,)
    assert np.array_equal(s.visibility, (s.labels == "visible").astype(np.uint8))


@pytest.mark.parametrize("is_right", [True, False])
def test_joint_behind_box_is_object_occluded(is_right):
    pose = hm.pose_preset("open")
    R, T = _place(pose, PALM, is_right=is_right)
    cam = _camera()
    skel = hm.forward_kinematics(pose, is_right)
    tip = skel.joints[8] @ R.T + T  # index tip in the camera frame (= world)
    box = Box(tip * 0.8, np.eye(3), np.array([0.012, 0.012, 0.01]), _obj_material())
    s = render_posed_hand(pose, R, T, cam, is_right, extra=[box])
    assert s.labels[8] == "object_occluded"
    assert s.labels[20] == "visible" and s.labels[4] == "visible"  # far from the box
    # The box really is what the z-buffer shows at the tip.
    u, v = np.rint(s.keypoints_2d[8]).astype(int)
    assert s.part_ids[v, u] == OBJECT_BASE


def test_joints_outside_the_frame_are_outside():
    # Shift the hand so that the fingers leave the top of the image.
    s = _render("open", PALM, centre=(0.0, -0.16, 0.45))
    kp = s.keypoints_2d
    out_of_frame = (kp[:, 0] < 0) | (kp[:, 0] > SIZE - 1) | (kp[:, 1] < 0) | (kp[:, 1] > SIZE - 1)
    assert out_of_frame.any() and not out_of_frame.all()
    assert np.array_equal(s.labels == "outside", out_of_frame)
    assert s.labels[0] != "outside"


def test_edge_on_and_fist_have_self_occlusion():
    edge = _render("open", EDGE)
    # Seen from the index side, the middle/ring/pinky fingers hide behind the index finger.
    assert (edge.labels == "self_occluded").sum() >= 5
    assert edge.labels[8] == "visible"
    fist = _render("fist", BACK)
    assert (fist.labels == "self_occluded").sum() >= 8
    # Seen from the back of a fist the tucked fingertips are hidden, the knuckles are not.
    assert all(fist.labels[j] == "self_occluded" for j in (8, 12, 16))
    assert all(fist.labels[j] == "visible" for j in (5, 9, 13))
    for s in (edge, fist):
        assert not (s.labels == "object_occluded").any()


def test_zbuffer_depth_at_visible_joints_is_front_of_joint_sphere():
    s = _render("open", PALM)
    skel = hm.forward_kinematics(hm.pose_preset("open"), True)
    centres, radii = joint_spheres(skel)
    R, T = _place(hm.pose_preset("open"), PALM)
    c = centres @ R.T + T
    front = c - radii[:, None] * c / np.linalg.norm(c, axis=1, keepdims=True)
    uv = front @ s.K.T
    uv = uv[:, :2] / uv[:, 2:]
    checked = 0
    for j in (3, 4, 6, 7, 8, 10, 11, 12, 14, 15, 16, 18, 19, 20):
        assert s.labels[j] == "visible"
        u, v = np.rint(uv[j]).astype(int)
        assert abs(float(s.depth[v, u]) - front[j, 2]) < 0.003, j
        checked += 1
    assert checked == 14
    assert np.isinf(s.depth[0, 0]) and s.part_ids[0, 0] == 0  # background corner
