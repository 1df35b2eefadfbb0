"""The closed-form ("fast", default) DLT against the SVD, and the calibration readers."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from handvis.errors import CalibrationError
from handvis.triangulation import CameraRig, triangulate
from handvis.triangulation.calibration import load_calibration, read_opencv, read_qualisys, read_toml
from handvis.triangulation.dlt_fast import smallest_eigvec
from handvis.triangulation.simulate import ring_rig

QCA = Path("/work/shared/data/pose2sim-demo/Calib.qca.txt")


def ring(V=4, seed=0):
    K, R, t = ring_rig(np.random.default_rng(seed), 1, V)
    return CameraRig.from_matrices(K[0], R[0], t[0])


def test_fast_matches_svd_exact_and_noisy():
    rig = ring(4)
    rng = np.random.default_rng(0)
    X = rig.convergence_point() + rng.normal(0, 0.05, (50, 21, 3))
    pts = rig.project(X)
    w = rng.uniform(0.05, 1.0, pts.shape[:-1])
    fast = triangulate(pts, rig, w)
    assert fast.valid.all()
    assert np.abs(fast.points_3d - X).max() < 1e-9 * np.abs(X).max()
    noisy = pts + rng.normal(0, 2.0, pts.shape)
    a, b = triangulate(noisy, rig, w, method="fast"), triangulate(noisy, rig, w, method="svd")
    err_a = np.linalg.norm(a.points_3d - X, axis=-1)
    err_b = np.linalg.norm(b.points_3d - X, axis=-1)
    # the same answer up to far below the noise-induced error
    assert np.abs(a.points_3d - b.points_3d).max() < 1e-4 * np.median(err_b)
    assert abs(np.mean(err_a) - np.mean(err_b)) < 1e-6 * np.mean(err_b)
    # sv_ratio of "fast" is an upper bound of the SVD's sigma4/sigma3
    assert np.all(a.sv_ratio >= b.sv_ratio * (1 - 1e-6))
    np.testing.assert_array_equal(a.valid, b.valid)


def test_fast_zero_weight_equals_dropped_view_and_missing():
    rig = ring(5, seed=3)
    rng = np.random.default_rng(1)
    X = rig.convergence_point() + rng.normal(0, 0.05, (20, 21, 3))
    pts = rig.project(X) + rng.normal(0, 1.0, (20, 5, 21, 2))
    w = rng.uniform(0.1, 1.0, pts.shape[:-1])
    w0 = w.copy()
    w0[:, 1, ::2] = 0.0                      # view 1 unused for every other joint
    nan_pts = pts.copy()
    nan_pts[:, 1, ::2] = np.nan
    a = triangulate(pts, rig, w0).points_3d
    b = triangulate(nan_pts, rig, w).points_3d
    keep = [0, 2, 3, 4]
    c = triangulate(pts[:, keep][:, :, ::2], rig.subset(keep), w[:, keep][:, :, ::2]).points_3d
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a[:, ::2], c, rtol=0, atol=1e-9)


def test_fast_falls_back_for_per_frame_projections_and_flags():
    rig = ring(3)
    X = rig.convergence_point() + np.random.default_rng(2).normal(0, 0.05, (4, 21, 3))
    pts = rig.project(X)
    P = np.broadcast_to(rig.projections(), (4, 3, 3, 4))
    res = triangulate(pts, P)
    assert np.abs(res.points_3d - X).max() < 1e-9
    one = pts.copy()
    one[:, 1:] = np.nan
    r1 = triangulate(one, rig)
    assert r1.too_few_views.all() and np.isnan(r1.points_3d).all() and not r1.valid.any()
    with pytest.raises(ValueError, match="method"):
        triangulate(pts, rig, method="qr")


def test_smallest_eigvec_on_triangulation_like_matrices():
    """Matrices A'A whose rows nearly annihilate one vector (what a DLT gives: lambda_1 << lambda_2)."""
    rng = np.random.default_rng(4)
    x = np.concatenate([rng.normal(size=(300, 3)), np.ones((300, 1))], 1)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    A = rng.normal(size=(300, 8, 4))
    A -= np.einsum("bri,bi->br", A, x)[..., None] * x[:, None]          # rows orthogonal to x
    A += rng.normal(0, 2e-3, A.shape)                                      # "noise" (2 px at f = 1000)
    M = np.einsum("bri,brj->bij", A, A)
    iu = np.triu_indices(4)
    y, ratio = smallest_eigvec(M[:, iu[0], iu[1]].T, iterations=2)
    evals, evecs = np.linalg.eigh(M)
    v = evecs[:, :, 0]
    np.testing.assert_allclose(y.T, v[:, :3] / v[:, 3:], rtol=1e-7, atol=1e-9)   # eigh itself is good to ~1e-9 here
    assert np.all(ratio >= np.sqrt(evals[:, 0] / evals[:, 1]) - 1e-12)


@pytest.mark.skipif(not QCA.is_file(), reason="pose2sim-demo calibration not in /work/shared/data")
def test_qualisys_reader_on_the_real_calibration():
    rig = load_calibration(QCA)
    assert rig.names == ["cam01", "cam02", "cam03", "cam04"]
    c = rig[0]
    assert (c.width, c.height) == (1088, 1920)
    np.testing.assert_allclose(c.K[0, 0], 107599.671875 / 64)
    np.testing.assert_allclose(c.K[:2, 2], [34110.316406 / 64, 60680.792969 / 64])
    np.testing.assert_allclose(c.center, [1460.2323709212087, -1909.1590482454608, 1896.5058524092062])
    np.testing.assert_allclose(c.dist, [-0.046183, 0.139983, 0.000608, 0.00069, 0.0])
    # the four cameras look at one spot in front of all of them, near the room's centre, z up
    X = rig.convergence_point()
    assert np.all(rig.depths(X[None])[:, 0] > 2000) and np.linalg.norm(X[:2]) < 1500
    up = rig.project(np.stack([X, X + [0, 0, 500.0]]))
    assert np.all(up[:, 1, 1] < up[:, 0, 1])       # higher in the world = higher in the image


def test_qualisys_errors_name_the_field(tmp_path):
    bad = tmp_path / "c.qca.txt"
    bad.write_text('<calibration><cameras><camera serial="a"><fov_video left="0" top="0" right="9" bottom="9"/>'
                   '<intrinsic focalLengthU="64"/></camera></cameras></calibration>')
    with pytest.raises(CalibrationError, match="transform"):
        read_qualisys(bad)
    bad.write_text("<calibration")
    with pytest.raises(CalibrationError, match="not valid Qualisys XML"):
        read_qualisys(bad)
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "missing.toml")
    with pytest.raises(CalibrationError, match="unknown calibration format"):
        (tmp_path / "x.txt").write_text("")
        load_calibration(tmp_path / "x.txt")


def _cams(rig):
    import cv2
    return [(c.name, c.K, c.dist, cv2.Rodrigues(c.R)[0].ravel(), c.t) for c in rig]


def test_toml_json_and_yaml_readers_round_trip(tmp_path):
    import cv2

    rig = ring(3, seed=5)
    for c in rig:
        c.dist = np.array([0.01, -0.02, 0.001, 0.0, 0.0])
    # Pose2Sim TOML: arbitrary table names in file order, 4 distortion terms, size [w, h]
    text = ""
    for name, K, d, r, t in _cams(rig)[::-1]:
        text += (f"[int_{name}_img]\nname = \"{name}\"\nsize = [640.0, 480.0]\nmatrix = {K.tolist()}\n"
                 f"distortions = {d[:4].tolist()}\nrotation = {r.tolist()}\ntranslation = {t.tolist()}\n"
                 "fisheye = false\n\n")
    text += "[metadata]\nadjusted = false\nerror = 0.0\n"
    (tmp_path / "Calib.toml").write_text(text)
    got = read_toml(tmp_path / "Calib.toml")
    assert got.names == rig.names[::-1] and got[0].width == 640
    np.testing.assert_allclose(got[-1].R, rig[0].R, atol=1e-12)
    np.testing.assert_allclose(got[-1].dist, rig[0].dist)
    # JSON with rvec and a 3x3 R
    entries = [{"name": n, "K": K.tolist(), "dist": d.tolist(), "rvec": r.tolist(), "t": t.tolist()}
               for n, K, d, r, t in _cams(rig)]
    entries[1]["R"] = rig[1].R.tolist()
    del entries[1]["rvec"]
    (tmp_path / "c.json").write_text(json.dumps({"cameras": entries}))
    got = read_opencv(tmp_path / "c.json")
    for a, b in zip(got, rig):
        np.testing.assert_allclose(a.P, b.P, atol=1e-9)
    # EasyMocap-style OpenCV YAML
    fs = cv2.FileStorage(str(tmp_path / "c.yml"), cv2.FILE_STORAGE_WRITE)
    fs.startWriteStruct("names", cv2.FileNode_SEQ)
    for c in rig:
        fs.write("", c.name)
    fs.endWriteStruct()
    for n, K, d, r, t in _cams(rig):
        fs.write(f"K_{n}", K)
        fs.write(f"dist_{n}", d.reshape(1, 5))
        fs.write(f"R_{n}", r.reshape(3, 1))
        fs.write(f"T_{n}", t.reshape(3, 1))
    fs.release()
    got = load_calibration(tmp_path / "c.yml")
    assert got.names == rig.names
    for a, b in zip(got, rig):
        np.testing.assert_allclose(a.P, b.P, atol=1e-9)
    # fisheye and missing fields are refused with the field named
    (tmp_path / "f.toml").write_text(text.replace("fisheye = false", "fisheye = true"))
    with pytest.raises(CalibrationError, match="fisheye"):
        read_toml(tmp_path / "f.toml")
    (tmp_path / "m.json").write_text(json.dumps({"cameras": [{"name": "a", "K": np.eye(3).tolist()}]}))
    with pytest.raises(CalibrationError, match="cameras\\[0\\].R"):
        read_opencv(tmp_path / "m.json")


def test_cli_simulate_without_out_writes_a_default_folder(tmp_path, monkeypatch, capsys):
    from handvis.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["triangulate", "--simulate", "20", "--views", "3", "--auc", "0.9", "--no-plot"]) == 0
    assert (tmp_path / "triangulation" / "triangulation.json").is_file()
    assert "wrote to triangulation/" in capsys.readouterr().out


def _write_yaml(path, names, entries):
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.startWriteStruct("names", cv2.FileNode_SEQ)
    for n in names:
        fs.write("", n)
    fs.endWriteStruct()
    for key, value in entries.items():
        fs.write(key, value)
    fs.release()


def test_easymocap_intri_and_extri_files_are_read_as_one_rig(tmp_path):
    """EasyMocap writes intri.yml (K, dist) and extri.yml (R Rodrigues, Rot 3x3, T) side by side;
    either file given reads both. Without its partner the missing half is named."""
    rig = ring(3, seed=7)
    for c in rig:
        c.dist = np.array([-0.2, 0.05, 0.001, -0.002, 0.0])
    names = [f"{i + 1:02d}" for i in range(3)]                  # EasyMocap's camera names: "01", "02", ...
    cams = list(zip(names, _cams(rig)))
    intri = {}
    extri = {}
    for n, (_, K, d, r, t) in cams:
        intri[f"K_{n}"], intri[f"dist_{n}"] = K, d.reshape(1, 5)
        extri[f"R_{n}"], extri[f"T_{n}"] = r.reshape(3, 1), t.reshape(3, 1)
    extri["Rot_02"] = rig[1].R                                  # a 3x3 wins over the Rodrigues vector
    _write_yaml(tmp_path / "intri.yml", names, intri)
    _write_yaml(tmp_path / "extri.yml", names, extri)
    for given in ("intri.yml", "extri.yml"):
        got = load_calibration(tmp_path / given)
        assert got.names == names
        for a, b in zip(got, rig):
            np.testing.assert_allclose(a.P, b.P, atol=1e-9)
            np.testing.assert_allclose(a.dist, b.dist)
    (tmp_path / "extri.yml").unlink()
    with pytest.raises(CalibrationError, match=r"camera '01' has no R / T: EasyMocap keeps them in extri.yml") as info:
        load_calibration(tmp_path / "intri.yml")
    assert "intri.yml" in str(info.value)


def test_panoptic_calibration_json_keeps_its_distortion_and_names_cameras_like_its_videos(tmp_path):
    """CMU Panoptic: cameras with type/panel/node, 'distCoef', 't' as a column and 'resolution';
    HD camera "00_03" is filmed in hd_00_03.mp4."""
    rig = ring(2, seed=9)
    d = [-0.25, 0.1, 0.0005, -0.001, 0.0]
    cams = [{"name": f"00_{i:02d}", "type": "hd", "resolution": [1920, 1080], "panel": 0, "node": i,
             "K": K.tolist(), "distCoef": d, "R": c.R.tolist(), "t": t.reshape(3, 1).tolist()}
            for i, (c, (_, K, _, _, t)) in enumerate(zip(rig, _cams(rig)))]
    cams.append({**cams[0], "name": "01_01", "type": "vga", "resolution": [640, 480], "panel": 1, "node": 1})
    (tmp_path / "calibration_171204_pose1.json").write_text(json.dumps({"calibDataSource": "x", "cameras": cams}))
    got = load_calibration(tmp_path / "calibration_171204_pose1.json")
    assert got.names == ["hd_00_00", "hd_00_01", "vga_01_01"]
    np.testing.assert_allclose(got[0].dist, d)                  # distortion not silently dropped
    assert (got[0].width, got[0].height) == (1920, 1080) and (got[2].width, got[2].height) == (640, 480)
    np.testing.assert_allclose(got[1].P, rig[1].P, atol=1e-9)


def test_a_distortion_under_an_unknown_name_is_refused_not_dropped(tmp_path):
    rig = ring(2, seed=1)
    cams = [{"name": n, "K": K.tolist(), "dist_coeffs": [-0.3, 0.1, 0, 0, 0], "rvec": r.tolist(), "t": t.tolist()}
            for n, K, _, r, t in _cams(rig)]
    (tmp_path / "c.json").write_text(json.dumps({"cameras": cams}))
    with pytest.raises(CalibrationError, match=r"distortion field 'dist_coeffs' is not one handvis reads") as info:
        load_calibration(tmp_path / "c.json")
    assert "cameras[0].dist_coeffs" in str(info.value)
    for c in cams:                                              # a field that only sounds like it is kept
        c["focus_distance"] = c.pop("dist_coeffs")
    (tmp_path / "c.json").write_text(json.dumps({"cameras": cams}))
    kept = load_calibration(tmp_path / "c.json")[0]
    assert kept.dist is None or not np.any(kept.dist)


def test_caliscope_older_config_toml_cameras_follow_caliscope_rules(tmp_path):
    """Older caliscope sessions keep cameras as [cam_<port>] tables in config.toml (3x3 rotation,
    'port', 'ignore', 'rotation_count') beside tables that are not cameras ([charuco])."""
    rig = ring(3, seed=4)

    def table(i, c, **extra):
        lines = [f"[cam_{i}]", f"port = {i}", "size = [640, 480]", f"matrix = {c.K.tolist()}",
                 "distortions = [-0.3, 0.1, 0.0, 0.0, 0.0]", f"translation = {c.t.tolist()}",
                 f"rotation = {c.R.tolist()}"] + [f"{k} = {v}" for k, v in extra.items()]
        return "\n".join(lines) + "\n\n"

    head = "fps_recording = 24\n\n"
    board = '[charuco]\ncolumns = 4\nrows = 5\ndictionary = "DICT_4X4_1000"\n'
    text = head + table(0, rig[0]) + table(1, rig[1], ignore="true") + table(2, rig[2], ignore="false") + board
    (tmp_path / "config.toml").write_text(text)
    got = load_calibration(tmp_path / "config.toml")
    assert got.names == ["cam_0", "cam_2"]                       # the ignored camera is left out
    np.testing.assert_allclose(got[1].P, rig[2].P, atol=1e-9)
    (tmp_path / "config.toml").write_text(head + table(0, rig[0]) + table(1, rig[1], rotation_count=1) + board)
    with pytest.raises(CalibrationError, match=r"camera 'cam_1' is calibrated on frames rotated 90 degrees") as info:
        load_calibration(tmp_path / "config.toml")
    assert "cam_1.rotation_count" in str(info.value)
