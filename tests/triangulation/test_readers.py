"""Dataset readers on tiny fake folders in the real on-disk layouts (DexYCB, HO3D v3, H2O, handvis-multiview)."""
from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import yaml

from handvis.errors import AnnotationError, CalibrationError
from handvis.joints import MANO_TO_OPENPOSE
from handvis.triangulation import triangulate
from handvis.triangulation.readers import (read_dexycb, read_h2o, read_ho3d, read_multiview, safe_load_pickle,
                                            stack_frames)
from handvis.triangulation.simulate import random_hand, ring_rig


def _world(n=1, seed=0):
    hand, _, _ = random_hand(np.random.default_rng(seed), n)
    return hand


def _rig_arrays(V, seed=0):
    K, R, t = ring_rig(np.random.default_rng(seed), 1, V)
    return K[0], R[0], t[0]


def _cam_to_world(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R.T, -R.T @ t
    return T


def test_dexycb_layout(tmp_path):
    serials = [f"84{i}" for i in range(3)]
    K, R, t = _rig_arrays(3)
    (tmp_path / "calibration" / "intrinsics").mkdir(parents=True)
    for s, k in zip(serials, K):
        (tmp_path / "calibration" / "intrinsics" / f"{s}_640x480.yml").write_text(yaml.safe_dump(
            {"color": {"fx": float(k[0, 0]), "fy": float(k[1, 1]), "ppx": float(k[0, 2]), "ppy": float(k[1, 2])},
             "depth": {"fx": 1.0}}))
    ext = {s: _cam_to_world(r, tt)[:3].ravel().tolist() for s, r, tt in zip(serials, R, t)}
    (tmp_path / "calibration" / "extrinsics_x1").mkdir(parents=True)
    (tmp_path / "calibration" / "extrinsics_x1" / "extrinsics.yml").write_text(
        yaml.safe_dump({"master": serials[0], "extrinsics": ext}))
    X = _world(2)
    subj = tmp_path / "20200820-subject-03"
    for i in range(5):  # only sequence index 4 is in s0 test
        seq = subj / f"20200820_1{i:02d}"
        seq.mkdir(parents=True)
        (seq / "meta.yml").write_text(yaml.safe_dump({"serials": serials, "num_frames": 2, "extrinsics": "x1",
                                                      "mano_sides": ["left"], "ycb_ids": [1]}))
        for v, s in enumerate(serials):
            (seq / s).mkdir()
            for f in range(2):
                xc = X[f] @ R[v].T + t[v]
                uv = xc @ K[v].T
                j2 = uv[:, :2] / uv[:, 2:]
                j3 = xc
                if v == 2 and f == 1:
                    j2, j3 = -np.ones_like(j2), -np.ones_like(j3)
                np.savez(seq / s / f"labels_{f:06d}.npz", seg=np.zeros((4, 4), np.uint8), pose_y=np.zeros((1, 3, 4)),
                         pose_m=np.zeros((1, 51)), joint_3d=j3[None].astype(np.float32),
                         joint_2d=j2[None].astype(np.float32))
    frames = list(read_dexycb(tmp_path))
    assert len(frames) == 2 and frames[0].sequence.endswith("20200820_104") and frames[0].hand == "left"
    assert frames[0].images[1].endswith("841/color_000000.jpg")
    np.testing.assert_allclose(frames[0].gt_joints_3d, X[0], atol=1e-5)
    assert np.isnan(frames[1].gt_points_2d[2]).all()
    st = stack_frames(frames)
    res = triangulate(st["gt_points_2d"], st["P"])
    np.testing.assert_allclose(res.points_3d, X, atol=1e-4)
    assert (res.num_views == [[3] * 21, [2] * 21]).all()
    # malformed: a missing key in the intrinsics and a label with the wrong shape
    bad = tmp_path / "calibration" / "intrinsics" / f"{serials[1]}_640x480.yml"
    good = bad.read_text()
    bad.write_text(yaml.safe_dump({"color": {"fx": 1.0}}))
    with pytest.raises(CalibrationError, match=r"841_640x480.yml.*field 'color'"):
        list(read_dexycb(tmp_path))
    bad.write_text(good)
    lab = subj / "20200820_104" / serials[0] / "labels_000001.npz"
    np.savez(lab, joint_3d=np.zeros((1, 20, 3)), joint_2d=np.zeros((1, 21, 2)))
    with pytest.raises(AnnotationError, match=r"labels_000001.npz.*field 'joint_3d'"):
        list(read_dexycb(tmp_path))


def test_ho3d_layout_and_safe_pickle(tmp_path):
    K, R, t = _rig_arrays(3, seed=2)
    cdir = tmp_path / "calibration" / "AP1" / "calibration"
    cdir.mkdir(parents=True)
    order = [1, 0, 2]
    (cdir / "cam_orders.txt").write_text(" ".join(map(str, order)) + "\n")
    for i in range(3):
        (cdir / f"cam_{i}_intrinsics.txt").write_text(
            f"fx:{K[i][0, 0]}, fy:{K[i][1, 1]}, ppx:{K[i][0, 2]}, ppy:{K[i][1, 2]}, width:640, height:480")
        np.savetxt(cdir / f"trans_{i}.txt", _cam_to_world(R[i], t[i]))
    X = _world(2, seed=3)
    inv = np.argsort(MANO_TO_OPENPOSE)  # handvis -> MANO order
    for i, cid in enumerate(order):
        d = tmp_path / "evaluation" / f"AP1{cid}"
        (d / "meta").mkdir(parents=True)
        (d / "rgb").mkdir()
        for f in range(2):
            xc = X[f] @ R[i].T + t[i]
            gl = xc[inv] * np.array([1, -1, -1])
            meta = {"camMat": K[i], "handJoints3D": gl if f == 0 else gl[0], "objRot": None}
            with open(d / "meta" / f"{f:04d}.pkl", "wb") as fh:
                pickle.dump(meta, fh, protocol=2)
    frames = list(read_ho3d(tmp_path, sequences=["AP1"]))
    assert len(frames) == 2 and len(frames[0].rig) == 3 and frames[0].rig.names == ["AP11", "AP10", "AP12"]
    np.testing.assert_allclose(frames[0].gt_joints_3d, X[0], atol=1e-9)
    assert frames[1].gt_joints_3d is None  # root-only evaluation meta
    assert frames[0].images[0].endswith("AP11/rgb/0000.jpg")
    res = triangulate(frames[0].gt_points_2d, frames[0].rig)
    np.testing.assert_allclose(res.points_3d, X[0], atol=1e-9)

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps({"handJoints3D": Evil()}))
    with pytest.raises(AnnotationError, match="refusing to load 'builtins.print'"):
        safe_load_pickle(evil)
    arr = safe_load_pickle(tmp_path / "evaluation" / "AP10" / "meta" / "0000.pkl")["handJoints3D"]
    assert arr.shape == (21, 3)
    (cdir / "trans_1.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(CalibrationError, match=r"trans_1.txt.*expected 16 numbers"):
        list(read_ho3d(tmp_path, sequences=["AP1"]))


def test_h2o_layout_with_moving_camera(tmp_path):
    K, R, t = _rig_arrays(5, seed=4)
    X = _world(2, seed=5)
    seq = tmp_path / "subject4" / "h1" / "0"
    for c in range(5):
        d = seq / f"cam{c}"
        for sub in ("cam_pose", "hand_pose", "rgb"):
            (d / sub).mkdir(parents=True)
        (d / "cam_intrinsics.txt").write_text(f"{K[c][0, 0]} {K[c][1, 1]} {K[c][0, 2]} {K[c][1, 2]} 1280 720")
        for f in range(2):
            Rf, tf = R[c], t[c] + (np.array([0.01 * f, 0, 0]) if c == 4 else 0)  # the head camera moves
            np.savetxt(d / "cam_pose" / f"{f:06d}.txt", _cam_to_world(Rf, tf).reshape(1, 16))
            xc = X[f] @ Rf.T + tf
            hp = np.concatenate([[0.0], np.zeros(63), [1.0], xc.ravel()])
            (d / "hand_pose" / f"{f:06d}.txt").write_text(" ".join(f"{v:.12g}" for v in hp) + " ")
    frames = list(read_h2o(tmp_path))
    assert len(frames) == 2 and all(f.hand == "right" for f in frames)
    assert frames[0].rig[0].width == 1280
    assert not np.allclose(frames[0].rig[4].t, frames[1].rig[4].t)
    st = stack_frames(frames)
    res = triangulate(st["gt_points_2d"], st["P"])
    np.testing.assert_allclose(res.points_3d, X, atol=1e-7)
    (seq / "cam0" / "hand_pose" / "000001.txt").write_text("1 2 3")
    with pytest.raises(AnnotationError, match=r"000001.txt.*field 'hand_pose'.*128"):
        list(read_h2o(tmp_path))


def test_multiview_scene_json(tmp_path):
    K, R, t = _rig_arrays(3, seed=6)
    X = _world(1, seed=7)[0]
    cams = [{"name": f"cam{v}", "width": 640, "height": 480, "K": K[v].tolist(), "R": R[v].tolist(),
             "t": t[v].tolist()} for v in range(3)]
    views = [{"image": f"images/000000_cam{v}.jpg", "keypoints_2d": None, "visibility": [1] * 21, "box": None}
             for v in range(3)]
    scene = {"format": "handvis-multiview", "version": 1, "units": "m", "cameras": cams,
             "frames": [{"index": 0, "hands": [{"is_right": False, "joints_3d": X.tolist(), "views": views}]}]}
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    (fr,) = list(read_multiview(tmp_path))
    assert fr.hand == "left" and fr.images[2].endswith("images/000000_cam2.jpg")
    np.testing.assert_allclose(triangulate(fr.gt_points_2d, fr.rig).points_3d, X, atol=1e-9)
    assert fr.gt_visibility.shape == (3, 21)
    scene["frames"][0]["hands"][0]["views"] = views[:2]
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    with pytest.raises(AnnotationError, match=r"frames\[0\].hands\[0\].views"):
        list(read_multiview(tmp_path))
    import copy

    for bad, where in ((lambda sc: sc["frames"].__setitem__(0, 5), r"frames\[0\]"),
                       (lambda sc: sc["frames"][0].__setitem__("hands", 5), r"frames\[0\].hands"),
                       (lambda sc: sc["frames"][0]["hands"].__setitem__(0, None), r"frames\[0\].hands\[0\]"),
                       (lambda sc: sc["frames"][0]["hands"][0]["views"].__setitem__(0, None),
                        r"frames\[0\].hands\[0\].views\[0\]")):
        broken = copy.deepcopy(scene)
        broken["frames"][0]["hands"][0]["views"] = copy.deepcopy(views)
        bad(broken)
        (tmp_path / "scene.json").write_text(json.dumps(broken))
        with pytest.raises(AnnotationError, match=where):  # wrongly typed entries: named, not a traceback
            list(read_multiview(tmp_path))
    cams[1]["t"] = [0, "x", 0]
    scene["cameras"] = cams
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    with pytest.raises(CalibrationError, match=r"camera 'cam1'.*|field 't'"):
        list(read_multiview(tmp_path))


def test_predictions_files_that_are_not_predictions_say_what_they_are(tmp_path):
    from handvis.triangulation.study import load_predictions

    text = tmp_path / "notes.npz"
    text.write_text("not an archive")
    with pytest.raises(AnnotationError, match="not an NPZ file"):
        load_predictions(text)
    capture = tmp_path / "hands3d.npz"
    np.savez(capture, points_2d=np.zeros((3, 4, 2, 21, 2)), points_3d=np.zeros((3, 2, 21, 3)),
             views_used=np.zeros((3, 4, 2, 21), bool))
    with pytest.raises(AnnotationError, match="`handvis capture`'s output"):
        load_predictions(capture)
    good = tmp_path / "p.npz"
    np.savez(good, points_2d=np.zeros((3, 4, 21, 2)), visibility=np.full((3, 4, 21), 0.5))
    truncated = tmp_path / "cut.npz"
    truncated.write_bytes(good.read_bytes()[:100])
    with pytest.raises(AnnotationError, match="malformed"):
        load_predictions(truncated, need_cameras=False)
    np.savez(good, points_2d=np.zeros((3, 4, 21, 2)), visibility=np.full((3, 4, 21), -0.5))
    with pytest.raises(AnnotationError, match="probabilities in") as exc:
        load_predictions(good, need_cameras=False)
    assert exc.value.field == "visibility" and str(good) in str(exc.value)
