"""Weighted DLT, cameras, robust variants and the scheme comparison (handvis.triangulation)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from handvis.errors import CalibrationError, ShapeError
from handvis.triangulation import Camera, CameraRig, compare_schemes, reprojection_error, triangulate
from handvis.triangulation.robust import triangulate_irls, triangulate_ransac
from handvis.triangulation.simulate import ring_rig, simulate

CALIB = Path(__file__).parents[1] / "data" / "calib-12cam-aniposelib.toml"  # real rig, see tests/data/README.md


def ring(V=6, seed=0):
    K, R, t = ring_rig(np.random.default_rng(seed), 1, V)
    return CameraRig.from_matrices(K[0], R[0], t[0])


@pytest.fixture(scope="module")
def real_rig():
    return CameraRig.from_aniposelib_toml(CALIB)


def scene_points(rig, n, spread, seed=0):
    rng = np.random.default_rng(seed)
    return rig.convergence_point() + rng.normal(0, spread, (n, 21, 3))


@pytest.fixture(params=["ring", "real"])
def setup(request, real_rig):
    """(rig, X (F,21,3), scale): a generated rig in metres and the real one in millimetres."""
    if request.param == "ring":
        rig = ring(6)
        return rig, scene_points(rig, 30, 0.04), 1.0
    return real_rig, scene_points(real_rig, 30, 30.0), 700.0


def test_real_calibration_loads(real_rig):
    assert len(real_rig) == 12 and real_rig.has_distortion
    assert real_rig[0].name == "cam088" and (real_rig[0].width, real_rig[0].height) == (1440, 1080)
    import cv2
    R, _ = cv2.Rodrigues(np.array([-0.2086149123730471, -2.9777040215474617, 0.4090300882278155]))
    np.testing.assert_allclose(real_rig[1].R, R, atol=1e-12)


@pytest.mark.parametrize("method", ["svd", "eigh"])
def test_noise_free_recovery(setup, method):
    rig, X, scale = setup
    pts = rig.project(X)
    w = np.random.default_rng(1).uniform(0.05, 1.0, pts.shape[:-1])
    for weights in (None, w):
        res = triangulate(pts, rig, weights, method=method)
        assert res.valid.all() and (res.num_views == len(rig)).all()
        assert np.abs(res.points_3d - X).max() < 1e-9 * scale
        assert np.nanmax(reprojection_error(res.points_3d, pts, rig)) < 1e-6


def test_weight_scale_zero_weight_and_permutation(setup):
    rig, X, scale = setup
    rng = np.random.default_rng(2)
    pts = rig.project(X) + rng.normal(0, 2.0, (len(X), len(rig), 21, 2))
    w = rng.uniform(0.02, 1.0, pts.shape[:-1])
    ref = triangulate(pts, rig, w).points_3d
    tol = 1e-9 * scale
    for c in (1e-30, 3.7, 1e20):
        assert np.abs(triangulate(pts, rig, c * w).points_3d - ref).max() < tol
    w0 = w.copy()
    w0[:, 2] = 0.0
    keep = [v for v in range(len(rig)) if v != 2]
    a = triangulate(pts, rig, w0).points_3d
    b = triangulate(pts[:, keep], rig.subset(keep), w[:, keep]).points_3d
    assert np.abs(a - b).max() < tol
    assert np.abs(a - ref).max() > 100 * tol  # the dropped view did matter
    perm = rng.permutation(len(rig))
    c = triangulate(pts[:, perm], rig.subset(perm), w[:, perm]).points_3d
    assert np.abs(c - ref).max() < tol
    # NaN detection == zero weight; per-view weights broadcast over joints
    pn = pts.copy()
    pn[:, 2] = np.nan
    assert np.abs(triangulate(pn, rig, w).points_3d - a).max() < tol
    wv = rng.uniform(0.1, 1, (len(X), len(rig)))
    np.testing.assert_allclose(triangulate(pts, rig, wv).points_3d,
                               triangulate(pts, rig, np.repeat(wv[..., None], 21, -1)).points_3d, atol=tol)


def test_svd_and_eigh_agree(setup):
    rig, X, scale = setup
    pts = rig.project(X) + np.random.default_rng(3).normal(0, 3.0, (len(X), len(rig), 21, 2))
    w = np.random.default_rng(4).uniform(0.02, 1.0, pts.shape[:-1])
    for dr in (False, True):
        a = triangulate(pts, rig, w, method="svd", depth_reweight=dr).points_3d
        b = triangulate(pts, rig, w, method="eigh", depth_reweight=dr).points_3d
        assert np.abs(a - b).max() < 1e-6 * scale  # 1e-6 m (1e-3 mm on the real rig... scaled)


def test_too_few_views_gives_nan_and_flag():
    rig = ring(4)
    X = scene_points(rig, 5, 0.04)
    pts = rig.project(X)
    pts[:, 1:, :3] = np.nan          # joints 0-2 seen by one view only
    w = np.ones(pts.shape[:-1])
    w[:, 2:, 3] = 0.0                # joint 3: two views with weight > 0
    w[:, 1:, 4] = 1e-9               # joint 4: one view above min_weight
    res = triangulate(pts, rig, w)
    assert np.isnan(res.points_3d[:, [0, 1, 2, 4]]).all()
    assert res.too_few_views[:, [0, 1, 2, 4]].all() and not res.valid[:, [0, 1, 2, 4]].any()
    assert res.valid[:, 3].all() and (res.num_views[:, 3] == 2).all()
    res3 = triangulate(pts, rig, w, min_views=3)
    assert res3.too_few_views[:, 3].all() and res3.valid[:, 5:].all()
    allnan = np.full_like(pts, np.nan)
    r = triangulate(allnan, rig)
    assert np.isnan(r.points_3d).all() and r.too_few_views.all() and (r.num_views == 0).all()


def test_two_views_match_cv2(real_rig):
    import cv2

    rig2 = real_rig.subset([2, 5])
    P = rig2.projections()
    X = scene_points(real_rig, 20, 30.0).reshape(-1, 3)
    pts = rig2.project(X[None], distort=False)[0]           # (2, N, 2) pinhole pixels
    for noise in (0.0, 0.5):
        p = pts + np.random.default_rng(5).normal(0, noise, pts.shape)
        h = cv2.triangulatePoints(P[0], P[1], p[0].T.copy(), p[1].T.copy())
        ref = (h[:3] / h[3]).T
        ours = triangulate(p, P).points_3d
        err = np.abs(ref - X).max()
        assert np.abs(ours - ref).max() < (1e-7 if noise == 0 else 0.01 * err + 1e-7)


def test_distortion_round_trip_and_distorted_triangulation(real_rig):
    import cv2

    X = scene_points(real_rig, 10, 30.0)
    cam = real_rig[1]
    uv = cam.project(X.reshape(-1, 3))
    ref, _ = cv2.projectPoints(X.reshape(-1, 3), cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.dist)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-8)
    und = cam.undistort_points(uv)
    np.testing.assert_allclose(und, cam.project(X.reshape(-1, 3), distort=False), atol=1e-6)
    dist = Camera(cam.K, cam.R, cam.t, [0.1, -0.05, 0.002, -0.001, 0.01])
    p = dist.project(X.reshape(-1, 3))
    cvu = cv2.undistortPoints(p.reshape(-1, 1, 2), dist.K, dist.dist, P=dist.K).reshape(-1, 2)
    np.testing.assert_allclose(dist.undistort_points(p), cvu, atol=1e-3)
    # triangulating distorted pixels through the rig undistorts them first
    res = real_rig.triangulate(real_rig.project(X))
    assert np.abs(res.points_3d - X).max() < 1e-5
    naive = triangulate(real_rig.project(X), real_rig.projections())
    assert np.abs(naive.points_3d - X).max() > 1e-2


def test_behind_camera_and_degenerate_flags():
    rig = ring(4)
    # a point behind camera 0: reflect the scene centre through camera 0's centre
    C0 = rig[0].center
    Xb = 2 * C0 - rig.convergence_point()
    X = np.stack([rig.convergence_point(), Xb])[None]          # (1, 2, 3)
    P = rig.projections()
    pts = np.stack([np.einsum("ij,nj->ni", p, np.c_[X[0], np.ones(2)]) for p in P])
    pts = (pts[..., :2] / pts[..., 2:])[None]                  # (1, V, 2, 2), exact incl. behind
    res = triangulate(pts, P)
    assert not res.behind_camera[0, 0] and res.behind_camera[0, 1] and not res.valid[0, 1]
    # nearly parallel rays: two cameras a millimetre apart
    c = rig[0]
    shifted = Camera(c.K, c.R, c.t + np.array([1e-3, 0, 0]))
    rig2 = CameraRig([c, shifted])
    Xs = scene_points(rig2, 1, 0.01)
    r2 = triangulate(rig2.project(Xs) + 0.5, rig2)
    assert r2.degenerate.all() and not r2.valid.any()
    assert (r2.max_angle_deg < 1.0).all()


def test_bad_inputs_raise_clear_errors(tmp_path):
    rig = ring(3)
    pts = rig.project(scene_points(rig, 2, 0.04))
    with pytest.raises(ShapeError, match="rig has 3 cameras"):
        triangulate(pts[:, :2], rig)
    with pytest.raises(ShapeError, match=r"points_2d must have shape"):
        triangulate(pts[..., :1], rig)
    with pytest.raises(ShapeError, match="weights"):
        triangulate(pts, rig, np.ones((2, 3, 5)))
    with pytest.raises(ShapeError, match="projections"):
        triangulate(pts, np.ones((3, 3, 3)))
    with pytest.raises(ShapeError, match="per-frame projections"):
        triangulate(pts, np.ones((5, 3, 3, 4)))
    with pytest.raises(CalibrationError):
        triangulate(pts, np.full((3, 3, 4), np.nan))
    with pytest.raises(ValueError, match="weights"):
        triangulate(pts, rig, -np.ones((2, 3)))
    K = np.eye(3)
    with pytest.raises(CalibrationError, match=r"camera 'bad'.*field 't'|field 't'.*camera 'bad'"):
        Camera(K, np.eye(3), [0, np.nan, 0], name="bad")
    with pytest.raises(CalibrationError, match="'R'"):
        Camera(K, np.ones((3, 3)), [0, 0, 0])
    bad = tmp_path / "calib.toml"
    bad.write_text(CALIB.read_text().replace("[ 1440, 1080,]", "[ 1440, 1080,]\nx=1", 1).replace(
        "rotation = [ 0.009981332783519342, -0.007185191353484399, -0.00980537942882917,]",
        "rotation = [ 0.1, nan, 0.2,]") if CALIB.exists() else "")
    if CALIB.exists():
        with pytest.raises(CalibrationError, match=r"calib.toml.*cam_0.rotation"):
            CameraRig.from_aniposelib_toml(bad)
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps({"cameras": [{"name": "c0", "K": [[1, 0, 0], [0, 1, 0]], "R": np.eye(3).tolist(),
                                              "t": [0, 0, 0]}]}))
    with pytest.raises(CalibrationError, match=r"scene.json.*'K'.*shape"):
        CameraRig.from_scene_json(scene)


def test_projection_constructor_and_per_frame_projections():
    rig = ring(5, seed=3)
    P = rig.projections()
    rig2 = CameraRig.from_projections(P * np.array([2.0, -3.0, 0.5, 1.0, 7.0])[:, None, None])
    for a, b in zip(rig, rig2):
        np.testing.assert_allclose(a.K, b.K, atol=1e-9)
        np.testing.assert_allclose(a.R, b.R, atol=1e-12)
        np.testing.assert_allclose(a.t, b.t, atol=1e-12)
    # P's arbitrary scale/sign must not change the result (it would silently re-weight views)
    X = scene_points(rig, 4, 0.04)
    pts = rig.project(X) + np.random.default_rng(0).normal(0, 2, (4, 5, 21, 2))
    a = triangulate(pts, P).points_3d
    b = triangulate(pts, P * np.array([2.0, -3.0, 0.5, 1.0, 7.0])[:, None, None]).points_3d
    assert np.abs(a - b).max() < 1e-12
    # per-frame projections (F, V, 3, 4): every frame has its own rig
    b2 = simulate(6, 4, seed=1)
    res = triangulate(b2.gt_points_2d, b2.projections)
    assert np.abs(res.points_3d - b2.joints_3d).max() < 1e-9


def test_depth_reweight_reduces_pixel_error():
    # 3 far cameras and one near camera (like H2O's head camera): the plain DLT under-weights the near one
    rng = np.random.default_rng(7)
    cams = []
    for i, (r, az) in enumerate([(1.2, 0.0), (1.2, 2.1), (1.2, 4.2), (0.35, 1.0)]):
        C = r * np.array([np.cos(az), np.sin(az), 0.3])
        z = -C / np.linalg.norm(C)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        cams.append(Camera(np.array([[610.0, 0, 320], [0, 610, 240], [0, 0, 1]]), R, -R @ C))
    rig = CameraRig(cams)
    X = rng.normal(0, 0.03, (400, 21, 3))
    pts = rig.project(X) + rng.normal(0, 2.0, (400, 4, 21, 2))
    e0 = np.nanmean(reprojection_error(triangulate(pts, rig).points_3d, pts, rig))
    e1 = np.nanmean(reprojection_error(triangulate(pts, rig, depth_reweight=True).points_3d, pts, rig))
    assert e1 < 0.95 * e0


@pytest.fixture(scope="module")
def bench():
    return simulate(500, 8, seed=0, auc=0.9)


def test_synthetic_benchmark_ordering(bench):
    assert 0.2 < bench.occluded_fraction < 0.45
    assert abs(bench.visibility_auc - 0.9) < 0.02
    comp = compare_schemes(bench.points_2d, bench.projections, visibility=bench.visibility,
                           view_conf=bench.view_conf, gt_visibility=bench.gt_visibility,
                           gt_points_2d=bench.gt_points_2d, gt_joints_3d=bench.joints_3d, dataset="sim")
    rows = {r["scheme"]: r for r in comp.rows}
    assert list(rows) == ["unweighted", "view_conf", "visibility", "oracle"]
    u, vc, vis, orc = (rows[k]["gt_mean"] for k in rows)
    assert orc < vis <= 0.9 * u
    assert abs(vc / u - 1) < 0.10
    assert rows["oracle"]["mpjpe_mean_mm"] < rows["visibility"]["mpjpe_mean_mm"] < rows["unweighted"]["mpjpe_mean_mm"]
    # the occluded joints carry the improvement
    assert rows["visibility"]["gt_occluded_mean"] < rows["unweighted"]["gt_occluded_mean"]
    assert rows["visibility"]["gt_mean_change_pct"] < -10
    md = comp.to_markdown()
    assert md.count("\n") == 6 and "visibility" in md
    csv_lines = comp.to_csv().strip().splitlines()
    assert len(csv_lines) == 5 and csv_lines[0].startswith("dataset,scheme")


def test_robust_variants_beat_plain_dlt(bench):
    sub = slice(0, 120)
    pts, P, gt = bench.points_2d[sub], bench.projections[sub], bench.gt_points_2d[sub]
    base = np.nanmean(reprojection_error(triangulate(pts, P).points_3d, gt, P))
    res, inliers = triangulate_ransac(pts, P, bench.view_conf[sub], threshold_px=10.0)
    assert inliers.shape == pts.shape[:-1]
    assert np.nanmean(reprojection_error(res.points_3d, gt, P)) < 0.8 * base
    # visible joints are inliers far more often than occluded ones
    vis = bench.gt_visibility[sub] > 0.5
    assert inliers[vis].mean() > inliers[~vis].mean() + 0.2
    for loss in ("huber", "cauchy"):
        r = triangulate_irls(pts, P, bench.visibility[sub], loss=loss)
        assert np.nanmean(reprojection_error(r.points_3d, gt, P)) < 0.8 * base
    # noise-free: robust variants are exact too
    r0, _ = triangulate_ransac(gt, P, max_pairs=5)
    assert np.abs(r0.points_3d - bench.joints_3d[sub]).max() < 1e-9


def test_cli_simulate_and_predictions(tmp_path, bench):
    from handvis.cli import triangulate as cli

    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    out = tmp_path / "sim"
    assert cli.run(parser.parse_args(["--simulate", "40", "--auc", "0.9", "--views", "4", "--out", str(out),
                                      "--no-plot"])) == 0
    rows = json.loads((out / "triangulation.json").read_text())["rows"]
    assert [r["scheme"] for r in rows] == ["unweighted", "view_conf", "visibility", "oracle"]
    assert (out / "triangulation.csv").read_text().count("\n") == 5
    # predictions NPZ with K/R/t cameras (shared rig) round trip
    rig = ring(4)
    X = scene_points(rig, 8, 0.04)
    pts = rig.project(X)
    npz = tmp_path / "pred.npz"
    np.savez(npz, points_2d=pts, K=np.stack([c.K for c in rig]), R=np.stack([c.R for c in rig]),
             t=np.stack([c.t for c in rig]), gt_joints_3d=X, visibility=np.ones(pts.shape[:-1]))
    out2 = tmp_path / "pred"
    assert cli.run(parser.parse_args([str(npz), "--out", str(out2)])) == 0
    rows = json.loads((out2 / "triangulation.json").read_text())["rows"]
    assert rows[0]["mpjpe_mean_mm"] < 1e-6 and rows[0]["det_mean"] < 1e-6
    from handvis.errors import ConfigError
    with pytest.raises(ConfigError):
        cli.run(parser.parse_args([str(npz), "--simulate", "3", "--out", str(out2)]))


def test_aniposelib_camera_order(real_rig):
    """Views come in aniposelib's order (CameraGroup.load sorts table names as strings), so a
    (C, N, 2) array made for aniposelib triangulates view by view with the same cameras."""
    import tomllib

    data = tomllib.loads(CALIB.read_text())
    names = [c.name for c in real_rig]
    assert names[:3] == [data["cam_0"]["name"], data["cam_1"]["name"], data["cam_10"]["name"]]
    assert names[-1] == data["cam_9"]["name"] and len(names) == 12
