"""The procedural hand renderer: exact visibility labels, z-buffer, determinism and the writers."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from handvis.data import hand_model as hm
from handvis.data import synth_writer as sw
from handvis.data import synthetic as syn

SIZE = 160
# Hand frame -> camera: palm towards the camera with fingers up; back towards the camera;
# radial (thumb/index) side towards the camera, i.e. the hand seen edge-on.
PALM = np.diag([1.0, -1.0, -1.0])
BACK = np.diag([-1.0, -1.0, 1.0])
EDGE = np.array([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]])


def _camera(f: float = 190.0, size: int = SIZE) -> syn.Camera:
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    return syn.Camera(K, np.eye(3), np.zeros(3), width=size, height=size)


def _place(pose: hm.HandPose, R: np.ndarray, centre=(0.0, 0.0, 0.45), is_right=True):
    skel = hm.forward_kinematics(pose, is_right)
    return R, np.asarray(centre) - R @ skel.joints.mean(0)


def _render(pose_name: str, R: np.ndarray, extra=(), centre=(0.0, 0.0, 0.45), is_right=True, camera=None):
    pose = hm.pose_preset(pose_name)
    R, T = _place(pose, R, centre, is_right)
    return syn.render_posed_hand(pose, R, T, camera or _camera(), is_right, extra=extra)


def _obj_material():
    return syn.Material(np.array([0.2, 0.4, 0.8]), syn.OBJECT_BASE)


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
    box = syn.Box(tip * 0.8, np.eye(3), np.array([0.012, 0.012, 0.01]), _obj_material())
    s = syn.render_posed_hand(pose, R, T, cam, is_right, extra=[box])
    assert s.labels[8] == "object_occluded"
    assert s.labels[20] == "visible" and s.labels[4] == "visible"  # far from the box
    # The box really is what the z-buffer shows at the tip.
    u, v = np.rint(s.keypoints_2d[8]).astype(int)
    assert s.part_ids[v, u] == syn.OBJECT_BASE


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
    centres, radii = syn.joint_spheres(skel)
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


def test_left_hand_is_the_mirror_of_the_right():
    pose = hm.pose_preset("pinch")
    right = hm.forward_kinematics(pose, True).joints
    left = hm.forward_kinematics(pose, False).joints
    assert np.allclose(left, right * np.array([-1.0, 1.0, 1.0]))
    # Realistic sizes: middle finger MCP->tip and wrist->middle MCP.
    assert 0.085 < np.linalg.norm(right[12] - right[9]) + 0 < 0.11
    assert 0.06 < np.linalg.norm(right[9] - right[0]) < 0.08


def test_sampled_poses_respect_joint_limits():
    rng = np.random.default_rng(1)
    for _ in range(50):
        p = hm.sample_pose(rng)
        assert np.all(p.angles >= hm.JOINT_LIMITS[..., 0] - 1e-12)
        assert np.all(p.angles <= hm.JOINT_LIMITS[..., 1] + 1e-12)


def test_random_samples_are_deterministic_and_cover_all_labels():
    counts = {lab: 0 for lab in syn.LABELS}
    for i in range(16):
        a = syn.render_hand_sample(np.random.default_rng([3, i]), size=128)
        if i < 3:
            b = syn.render_hand_sample(np.random.default_rng([3, i]), size=128)
            assert np.array_equal(a.image, b.image) and np.array_equal(a.labels, b.labels)
        assert a.image.shape == (128, 128, 3) and a.image.dtype == np.uint8
        assert a.depth.shape == (128, 128) and a.part_ids.shape == (128, 128)
        assert a.keypoints_2d.shape == (21, 2) and a.joints_3d.shape == (21, 3)
        x0, y0, x1, y1 = a.box
        assert 0 <= x0 < x1 <= 128 and 0 <= y0 < y1 <= 128
        for lab in a.labels:
            counts[lab] += 1
    assert all(counts[lab] > 0 for lab in ("visible", "self_occluded", "object_occluded")), counts


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_hint_writer_fields_determinism_parallel_and_resume(tmp_path):
    n = 6
    a, b = tmp_path / "serial", tmp_path / "parallel"
    assert sw.write_hint_dataset(a, n, seed=5, size=96, workers=1, val_frac=0.3, test_frac=0.3) == n
    assert sw.write_hint_dataset(b, n, seed=5, size=96, workers=2, val_frac=0.3, test_frac=0.3) == n
    files_a, files_b = _tree(a), _tree(b)
    assert files_a == files_b  # parallel == serial, byte for byte
    assert len(files_a) == 2 * n and not any(".tmp" in k for k in files_a)
    # Resuming writes nothing new and changes nothing.
    assert sw.write_hint_dataset(a, n, seed=5, size=96, workers=1, val_frac=0.3, test_frac=0.3) == 0
    assert _tree(a) == files_a
    # Another seed gives other images.
    c = tmp_path / "other"
    sw.write_hint_dataset(c, 2, seed=6, size=96, val_frac=0.3, test_frac=0.3)
    assert set(_tree(c).values()).isdisjoint(files_a.values())

    for name, data in files_a.items():
        sub, fname = name.split("/")
        assert sub in {f"{s}_synth_img" for s in sw.SPLITS}
        stem, ext = fname.rsplit(".", 1)
        assert stem[-2:] in ("_r", "_l") and ext in ("jpg", "json")
        assert (stem + (".json" if ext == "jpg" else ".jpg")) in {n.split("/")[1] for n in files_a}
        if ext != "json":
            continue
        rec = json.loads(data)
        assert set(rec) == {"keypoints", "bbox", "occlusion", "existence", "labels", "is_right"}
        assert np.asarray(rec["keypoints"]).shape == (21, 2)
        assert len(rec["occlusion"]) == len(rec["existence"]) == len(rec["labels"]) == 21
        assert rec["is_right"] == (stem[-2:] == "_r")
        x0, y0, x1, y1 = rec["bbox"]
        assert x1 - x0 >= 20 and y1 - y0 >= 20  # the HInt loader keeps it
        occ, ex = np.asarray(rec["occlusion"]), np.asarray(rec["existence"])
        labels = np.asarray(rec["labels"])
        target = (ex > 0.5) & (occ < 0.5)
        assert np.array_equal(target, labels == "visible")
        assert np.array_equal(ex == 0, labels == "outside")
        assert not np.any((labels == "outside") & (occ == 1))


def test_multiview_scene_parses_and_keypoints_are_projections(tmp_path):
    assert sw.write_multiview_scene(tmp_path, seed=2, index=0, n_views=3, width=128, height=96)
    folder = tmp_path / sw.MULTIVIEW_DIR / "scene_00000"
    scene = json.loads((folder / "scene.json").read_text())
    assert scene["format"] == "handvis-multiview" and scene["version"] == 1 and scene["units"] == "m"
    cams = scene["cameras"]
    assert len(cams) == 3
    hand = scene["frames"][0]["hands"][0]
    X = np.asarray(hand["joints_3d"])
    assert X.shape == (21, 3) and len(hand["views"]) == 3
    for cam, view in zip(cams, hand["views"]):
        K, R, t = np.asarray(cam["K"]), np.asarray(cam["R"]), np.asarray(cam["t"])
        xc = X @ R.T + t
        assert np.all(xc[:, 2] > 0.3)  # cameras are 0.4-0.8 m from the hand
        uv = xc @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        assert np.allclose(uv, np.asarray(view["keypoints_2d"]), atol=0.01)
        vis, lab = np.asarray(view["visibility"]), np.asarray(view["label"])
        assert np.array_equal(vis == 1, lab == "visible")
        assert (folder / view["image"]).is_file()
        assert view["box"] is None or (view["box"][2] > view["box"][0] and view["box"][3] > view["box"][1])
    assert not sw.write_multiview_scene(tmp_path, seed=2, index=0, n_views=3, width=128, height=96)
