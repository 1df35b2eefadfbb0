"""handvis capture on generated multi-view scenes (known 3D; misses, false detections and wrong
side labels injected), its filters and files, and a few frames of the real pose2sim-demo clip."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from handvis.capture.associate import associate
from handvis.capture.detect import MAX_CANDIDATES, ViewDetections
from handvis.capture.filters import butterworth, one_euro, smooth
from handvis.capture.outputs import write_all, write_trc
from handvis.capture.run import reconstruct
from handvis.capture.sync import estimate_offsets_hands, parse_offsets
from handvis.capture.timestamps import gather_frames, table_from_offsets
from handvis.errors import ConfigError
from handvis.triangulation.rig import Camera, CameraRig

DEMO = Path("/work/shared/data/pose2sim-demo")
W, H, FPS = 1080, 1920, 60.0


def look_at(centre, target, f=1700.0):
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    return Camera(K, R, -R @ centre, width=W, height=H)


def rig4():
    target = np.array([0, 0, 1.0])
    cams = [look_at(np.array([3 * np.cos(a), 3 * np.sin(a), 1.6]), target) for a in np.radians([10, 100, 190, 280])]
    for i, c in enumerate(cams):
        c.name = f"cam{i + 1:02d}"
    return CameraRig(cams)


def hand_points(wrist, direction, spread):
    """21 joints: 5 fingers of 4 joints fanning out along ``direction``, 18 cm long."""
    d = direction / np.linalg.norm(direction)
    s = spread / np.linalg.norm(spread)
    pts = [wrist]
    for k, off in enumerate(np.linspace(-0.04, 0.04, 5)):
        base = wrist + 0.08 * d + off * s
        for t in range(1, 5):
            pts.append(base + 0.025 * t * d + 0.1 * off * t * s)
    return np.array(pts)


def scene(F=40, seed=0):
    """Body landmarks (F, 33, 3) and hands (F, 2, 21, 3), left then right, moving fast."""
    rng = np.random.default_rng(seed)
    t = np.arange(F) / FPS
    body = np.zeros((F, 33, 3)) + np.array([0, 0, 1.0])
    body += rng.normal(0, 0.02, (1, 33, 3))
    body[:, 0] = [0.1, 0, 1.65]                 # nose in front (+x)
    body[:, 11], body[:, 12] = [0, 0.2, 1.45], [0, -0.2, 1.45]     # left shoulder at +y (facing +x)
    body[:, 23], body[:, 24] = [0, 0.12, 0.95], [0, -0.12, 0.95]
    hands = np.zeros((F, 2, 21, 3))
    for h, side in enumerate((1, -1)):
        wrist = np.stack([0.3 + 0.15 * np.sin(2 * np.pi * 1.5 * t + h), side * (0.35 + 0.1 * np.cos(2 * np.pi * t)),
                          1.1 + 0.25 * np.sin(2 * np.pi * 1.2 * t + 2 * h)], 1)
        elbow = wrist + np.array([-0.2, 0, -0.1])
        body[:, 15 if h == 0 else 16] = wrist
        body[:, 13 if h == 0 else 14] = elbow
        for f in range(F):
            hands[f, h] = hand_points(wrist[f], np.array([1.0, 0.2 * side, 0.3]), np.array([0, 0, 1.0]))
        for j in (17, 19, 21) if h == 0 else (18, 20, 22):
            body[:, j] = hands[:, h, 9]
    return body, hands


def detections(rig, body, hands, *, offsets=(0, 0, 0, 0), noise=1.0, miss=0.1, false=0.2, seed=0):
    """One ViewDetections per camera; view v starts ``offsets[v]`` frames late (so its frame k+o is
    the scene's frame k). Candidates are shuffled, some hands missing, some false hands added,
    and MediaPipe's side label is random (it must not matter)."""
    rng = np.random.default_rng(seed)
    F = len(body)
    out, truth = [], []
    for v, cam in enumerate(rig):
        o = offsets[v]
        n = F + o
        bd = np.full((n, 33, 2), np.nan)
        bd[o:] = cam.project(body) + rng.normal(0, noise, (F, 33, 2))
        bv = np.zeros((n, 33))
        bv[o:] = 0.9
        kp = np.full((n, MAX_CANDIDATES, 21, 2), np.nan)
        score = np.zeros((n, MAX_CANDIDATES))
        slot_of = np.full((n, 2), -1)
        for f in range(F):
            slots = rng.permutation(MAX_CANDIDATES)
            for h in range(2):
                if rng.random() < miss:
                    continue
                kp[f + o, slots[h]] = cam.project(hands[f, h]) + rng.normal(0, noise, (21, 2))
                score[f + o, slots[h]] = 0.9
                slot_of[f + o, h] = slots[h]
            if rng.random() < false:  # a hand-shaped false detection somewhere else in the frame
                fake = cam.project(hands[f, 0]) + rng.uniform([-400, -600], [400, 600])
                kp[f + o, slots[2]] = fake
                score[f + o, slots[2]] = 0.8
        vis = np.where(score[..., None] > 0, rng.uniform(0.3, 1.0, (n, MAX_CANDIDATES, 21)), 0.0)
        out.append(ViewDetections(body=bd, body_vis=bv, hands=kp, hand_vis=vis, hand_score=score,
                                  hand_looks_right=rng.random((n, MAX_CANDIDATES)) < 0.5, width=W, height=H, fps=FPS))
        truth.append(slot_of)
    return out, truth


@pytest.fixture(scope="module")
def world():
    rig = rig4()
    body, hands = scene()
    return rig, body, hands


def test_association_is_geometric_and_drops_false_hands(world):
    rig, body, hands = world
    dets, truth = detections(rig, body, hands, miss=0.15, false=0.3, seed=1)
    table = table_from_offsets([d.num_frames for d in dets], np.zeros(4, int))
    cands, vis = gather_frames([d.hands for d in dets], table), gather_frames([d.hand_vis for d in dets], table)
    lr = gather_frames([d.hand_looks_right for d in dets], table)
    wr = np.stack([body[:, 15], body[:, 16]], 1)
    res = associate(cands, vis, lr, rig.projections(), body_wrists=wr, scale=0.22)
    truth = np.stack(truth, 2)                                    # (F, 2, V)
    have = truth >= 0
    # every true detection seen by >= 2 views is found, and nothing else is used
    enough = have.sum(-1) >= 2
    assert (res.members[enough[..., None] & have] == truth[enough[..., None] & have]).mean() > 0.97
    assert not np.any((res.members >= 0) & ~have)                 # no false or swapped detection
    assert (res.how[enough] == 1).all()                           # sides came from the body's wrists


def test_reconstruct_recovers_hands_offsets_and_sides(world):
    rig, body, hands = world
    dets, _ = detections(rig, body, hands, offsets=(0, 2, 0, 1), seed=2)
    logs = []
    res = reconstruct(dets, rig, offsets=None, max_offset=4, log=logs.append)
    assert res.offsets.tolist() == [0, 2, 0, 1] and "offsets" in logs[0]
    F = res.points_3d.shape[0]
    err = np.linalg.norm(res.points_3d - hands[:F], axis=-1)     # left = hand 0, right = hand 1
    assert np.nanmedian(err) < 0.01 and res.valid.mean() > 0.85
    assert list(res.side) == ["left", "right"]
    fig = res.figures
    assert fig["reprojection_median_px"] < 3 and fig["leave_one_out_median_px"] < 5
    assert fig["both_hands_fraction"] > 0.85 and fig["wrist_to_body_median"] < 0.02
    # views used per joint are recorded and only where a detection exists
    assert res.views_used.shape == (F, 4, 2, 21)
    assert not np.any(res.views_used & ~np.isfinite(res.points_2d[..., 0]))


def test_given_offsets_and_wrong_offsets(world):
    rig, body, hands = world
    dets, _ = detections(rig, body, hands, offsets=(0, 3, 0, 0), seed=3, false=0.0)
    good = reconstruct(dets, rig, offsets=[0, 3, 0, 0], filter="none")
    bad = reconstruct(dets, rig, offsets=[0, 0, 0, 0], filter="none")
    # the unsynchronised view disagrees: it is dropped from joints (fewer views) and what is left agrees less
    assert good.figures["leave_one_out_median_px"] < bad.figures["leave_one_out_median_px"]
    assert good.figures["views_per_joint"] > bad.figures["views_per_joint"] + 0.3
    assert parse_offsets("auto", 4) is None
    assert parse_offsets("1, 1, 5, 1", 4).tolist() == [0, 0, 4, 0]
    with pytest.raises(ConfigError, match="--offsets"):
        parse_offsets("0,0,4", 4)
    with pytest.raises(ConfigError, match="--offsets"):
        parse_offsets("a,b", 2)


def test_sync_of_hands_reports_a_clear_minimum(world):
    rig, body, hands = world
    dets, _ = detections(rig, body, hands, offsets=(1, 0, 3, 0), seed=4, false=0.0)
    P = rig.projections()
    s = estimate_offsets_hands([d.hands for d in dets], P, max_offset=5)
    assert s.offsets.tolist() == [1, 0, 3, 0]
    assert np.all(s.clarity[1:] > 1.5)


def test_filters_keep_gaps_and_cut_high_frequencies():
    t = np.arange(300) / FPS
    slow, fast = np.sin(2 * np.pi * 1.0 * t), 0.5 * np.sin(2 * np.pi * 20 * t)
    x = (slow + fast)[:, None].copy()
    x[100:104] = np.nan
    y = butterworth(x, FPS, cutoff_hz=6.0)
    assert np.isnan(y[100:104]).all() and np.isfinite(y[:100]).all()
    core = np.r_[20:80, 130:280]
    assert np.abs(y[core, 0] - slow[core]).max() < 0.05          # the 20 Hz part is gone
    z = one_euro(x, FPS)
    assert np.isnan(z[100:104]).all() and np.std(np.diff(z[130:280, 0])) < np.std(np.diff(x[130:280, 0]))
    np.testing.assert_array_equal(smooth(x, FPS, "none"), x)
    with pytest.raises(ConfigError, match="cut-off"):
        butterworth(x, FPS, cutoff_hz=40.0)


def test_outputs_files(world, tmp_path):
    rig, body, hands = world
    dets, _ = detections(rig, body, hands, seed=5)
    res = reconstruct(dets, rig, offsets=[0, 0, 0, 0])
    written = write_all(res, tmp_path, videos=[], rig=rig, overlays=False, plot=True, progress=False)
    z = np.load(written["npz"])
    F = res.points_3d.shape[0]
    assert z["points_3d"].shape == (F, 2, 21, 3) and z["valid"].shape == (F, 2, 21)
    assert z["views_used"].shape == (F, 4, 2, 21) and z["points_2d"].shape == (F, 4, 2, 21, 2)
    assert z["visibility"].shape == (F, 4, 2, 21) and list(z["side"]) == ["left", "right"]
    assert z["offsets"].shape == (4,) and list(z["camera_names"]) == rig.names and float(z["fps"]) == FPS
    lines = Path(written["trc"]).read_text().splitlines()
    assert lines[0].startswith("PathFileType") and lines[2].split("\t")[2:4] == [str(F), "42"]
    assert lines[3].split("\t")[2] == "L_wrist" and len(lines) == 6 + F
    assert len(lines[6].split("\t")) == 2 + 42 * 3
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["figures"]["frames"] == F and (tmp_path / "errors.png").stat().st_size > 1000


def test_overlay_videos_are_h264_and_show_every_frame(world, tmp_path):
    av = pytest.importorskip("av")
    import cv2

    from handvis.capture.outputs import write_overlays
    from handvis.inference.video import VideoWriter

    rig, body, hands = world
    dets, _ = detections(rig, body, hands, seed=5)
    res = reconstruct(dets, rig, offsets=[0, 0, 0, 0])
    F = res.points_3d.shape[0]
    videos = []
    for v in range(4):                     # grey frames the size of the cameras, one per capture frame
        path = tmp_path / f"in{v}.mp4"
        w = VideoWriter(path, FPS, (320, 240))
        for _ in range(F):
            w.write(np.full((240, 320, 3), 90, np.uint8))
        w.close()
        videos.append(path)
    paths = write_overlays(res, videos, rig, tmp_path / "out", scale=1.0, progress=False)
    assert len(paths) == 4
    with av.open(str(paths[0])) as c:
        stream = c.streams.video[0]
        assert stream.codec_context.name == "h264"
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(stream)]
    assert len(frames) == F
    assert any((np.abs(f.astype(int) - 90) > 60).any() for f in frames)   # something was drawn
    assert cv2.VideoCapture(str(paths[1])).isOpened()


def test_trc_marks_missing_values_empty(tmp_path):
    pts = np.zeros((2, 2, 21, 3))
    pts[1, 0, 0] = np.nan
    path = write_trc(pts, ["left", "right"], 30.0, "mm", tmp_path / "x.trc")
    row = path.read_text().splitlines()[7].split("\t")
    assert row[2:5] == ["", "", ""] and row[5] == "0.000"


@pytest.mark.skipif(not (DEMO / "cam01.mp4").is_file(), reason="pose2sim-demo footage not in /work/shared/data")
def test_real_clip_few_frames(tmp_path):
    pytest.importorskip("mediapipe")
    from handvis.capture.detect import detect_view
    from handvis.triangulation.calibration import load_calibration

    rig = load_calibration(DEMO / "Calib.qca.txt")
    d = detect_view(DEMO / "cam02.mp4", cache_dir=tmp_path, max_frames=3, progress=False)
    assert d.num_frames == 3 and (d.width, d.height) == (1080, 1920)
    assert np.isfinite(d.body[:, [15, 16]]).all()                 # both wrists found by the body pose
    assert d.num_candidates.max() >= 1
    found = d.hand_score > 0
    assert ((d.hand_vis[found] >= 0) & (d.hand_vis[found] <= 1)).all() and d.hand_vis[found].std() > 0
    # candidates lie near a body wrist, and the camera sees the body in front of it
    wr = d.body[:, None, [15, 16]]
    dist = np.linalg.norm(d.hands[:, :, 0, None] - wr, axis=-1).min(-1)
    assert np.nanmax(dist[found]) < 150
    again = detect_view(DEMO / "cam02.mp4", cache_dir=tmp_path, max_frames=3, progress=False)   # from the cache
    np.testing.assert_array_equal(again.hands, d.hands)
    assert rig[1].name == "cam02"


def test_cli_help_and_bad_arguments(tmp_path, capsys):
    from handvis.cli import main

    with pytest.raises(SystemExit):
        main(["capture", "--help"])
    text = capsys.readouterr().out
    assert "examples:" in text and "--offsets" in text and "--calibration" in text
    vid = tmp_path / "a.mp4"
    vid.write_bytes(b"")
    assert main(["capture", str(vid), str(vid), "--calibration", str(tmp_path / "none.toml"),
                 "--offsets", "0,1,2"]) == 2
    assert "--offsets" in capsys.readouterr().err
    assert main(["capture", str(vid), str(tmp_path / "missing.mp4"), "--calibration", "x.toml"]) == 2
    assert "missing.mp4" in capsys.readouterr().err


def test_body_sides_fixed_by_geometry_and_anatomy(world):
    from handvis.capture.body import SWAP, triangulate_body

    rig, body, hands = world
    dets, _ = detections(rig, body, hands, seed=6)
    b2d = np.stack([d.body for d in dets], 1)                       # (F, V, 33, 2)
    bv = np.stack([d.body_vis for d in dets], 1)
    b2d[:, 2] = b2d[:, 2][:, SWAP]                                   # view 2 mixes up left and right
    res = triangulate_body(b2d, bv, rig.projections())
    assert res.swapped[:, 2].all() and not res.swapped[:, [0, 1, 3]].any()
    np.testing.assert_allclose(res.wrist("left"), body[:, 15], atol=0.01)
    # every view swapped: geometry alone cannot tell, the nose in front of up x right does
    res = triangulate_body(np.stack([d.body for d in dets], 1)[:, :, SWAP], bv, rig.projections())
    assert res.swapped.all()
    np.testing.assert_allclose(res.wrist("right"), body[:, 16], atol=0.01)


def test_unclear_sync_refined_by_leave_one_out(world):
    from handvis.capture.run import _refine_unclear
    from handvis.capture.sync import SyncResult

    rig, body, hands = world
    dets, _ = detections(rig, body, hands, offsets=(0, 2, 0, 0), seed=7, false=0.0)
    unclear = SyncResult(offsets=np.array([0, 0, 0, 0]), shifts=np.arange(-3, 4), costs=np.ones((4, 7)),
                         clarity=np.array([np.inf, 1.0, 3.0, 3.0]), reference=0)
    logs = []
    off = _refine_unclear(dets, rig, unclear, unclear.offsets, radius=2, log=logs.append)
    assert off.tolist() == [0, 2, 0, 0] and logs and "cam02" in logs[0]     # only the unclear view moved


FREIHAND = Path("/work/shared/data/real-hands/images/freihand")


@pytest.mark.skipif(not FREIHAND.is_dir(), reason="real-hands images not in /work/shared/data")
def test_close_up_hands_are_found_without_a_body(tmp_path):
    """Close-up footage (no person for MediaPipe Pose): hands come from the whole frame."""
    pytest.importorskip("mediapipe")
    import cv2

    from handvis.capture.detect import detect_view

    image = cv2.imread(str(sorted(FREIHAND.glob("*.jpg"))[1]))           # a 224 x 224 close-up hand
    frame = cv2.resize(image, (448, 448), interpolation=cv2.INTER_CUBIC)
    video = tmp_path / "close.mp4"
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 30, (448, 448))
    for _ in range(4):
        out.write(frame)
    out.release()
    d = detect_view(video, max_frames=4, progress=False)
    assert not np.isfinite(d.body).any()                                  # no body in these frames
    assert (d.num_candidates >= 1).sum() >= 3
    found = d.hand_score > 0
    assert (d.hands[found] >= 0).all() and (d.hands[found] <= 448).all()  # in frame pixels


def _displaced_where(dets, informative: bool, seed: int = 11):
    """The detections with 40 % of their joints moved 10 px (inside RANSAC's 15 px), and the
    visibility low on the moved joints (informative) or on the others (misleading)."""
    rng = np.random.default_rng(seed)
    out = []
    for d in dets:
        moved = (rng.random(d.hand_vis.shape) < 0.4) & (d.hand_score[..., None] > 0)
        angle = rng.uniform(0, 2 * np.pi, moved.shape)
        shift = 10.0 * np.stack([np.cos(angle), np.sin(angle)], -1) * moved[..., None]
        low = moved if informative else ~moved
        vis = np.where(d.hand_score[..., None] > 0, np.where(low, 0.05, 1.0), 0.0)
        out.append(dataclasses.replace(d, hands=d.hands + shift, hand_vis=vis))
    return out


def test_capture_weights_auto_keeps_the_weighting_this_recording_prefers(world):
    rig, body, hands = world
    dets, _ = detections(rig, body, hands, seed=9, false=0.0, miss=0.0, noise=0.5)
    chosen = {}
    for informative in (True, False):
        d = _displaced_where(dets, informative)
        res = reconstruct(d, rig, offsets=[0, 0, 0, 0], weights="auto", log=lambda *_: None)
        compared = res.figures["weights_compared"]       # held-out frames' leave-one-view-out medians
        assert set(compared) == {"visibility", "uniform", "camera-noise"}
        assert res.figures["weights"] == min(compared, key=compared.get)
        held_out = res.leave_one_out[1::2]                  # the frames the camera noise was not fitted on
        assert np.nanmedian(held_out) == pytest.approx(min(compared.values()))
        chosen[informative] = res.figures["weights"]
        assert np.nanmax(res.visibility) == 1.0 and np.nanmin(res.visibility) == 0.05  # the model's, either way
    # equal cameras: the camera noise adds nothing, so informative visibility wins with or without it
    assert chosen[True] in ("visibility", "camera-noise") and chosen[False] == "uniform"
    with pytest.raises(ConfigError, match="weights"):
        reconstruct(dets, rig, offsets=[0, 0, 0, 0], weights="median")


def test_a_noisy_camera_is_learned_from_the_recording_and_weighted_down(world):
    from handvis.capture.weighting import CameraNoise, fit_frames

    rig, body, hands = world
    dets, _ = detections(rig, body, hands, seed=4, false=0.0, miss=0.0, noise=0.5)
    rng = np.random.default_rng(3)
    noisy = dets[2].hands + rng.normal(0, 5.0, dets[2].hands.shape)      # camera 2: 10x the others' noise
    dets[2] = dataclasses.replace(dets[2], hands=noisy)
    uniform = reconstruct(dets, rig, offsets=[0, 0, 0, 0], weights="uniform", log=lambda *_: None)
    noise = CameraNoise(uniform.leave_one_out, fit_frames(len(uniform.leave_one_out)))
    per_camera = np.median(noise.sigma, axis=1)
    assert per_camera.argmax() == 2 and per_camera[2] > 2 * per_camera.min()   # the others see it in their residuals too
    res = reconstruct(dets, rig, offsets=[0, 0, 0, 0], weights="auto", log=lambda *_: None)
    assert res.figures["weights"] == "camera-noise"
    compared = res.figures["weights_compared"]
    assert compared["camera-noise"] < 0.8 * compared["uniform"]
    assert res.figures["camera_noise_px"][rig.names[2]] == pytest.approx(per_camera[2], abs=0.01)
    explicit = reconstruct(dets, rig, offsets=[0, 0, 0, 0], weights="camera-noise", log=lambda *_: None)
    assert explicit.figures["weights"] == "camera-noise"
    np.testing.assert_allclose(explicit.points_3d, res.points_3d, equal_nan=True)
    # without residuals (2 views: none can be left out) every camera counts alike
    two = CameraNoise(np.full((6, 2, 2, 21), np.nan), np.ones(6, bool))
    assert np.all(two.sigma == two.sigma[0, 0])
    assert noise.learned and not two.learned and "not learned" in two.describe(["a", "b"])
    few = np.full((6, 3, 2, 21), np.nan)
    few[0, :, 0, :5] = [[2.0], [4.0], [9.0]]                          # 5 residuals per camera: too few to tell
    short = CameraNoise(few, np.ones(6, bool))
    assert not short.learned and "fewer than 20" in short.describe(["a", "b", "c"])
    res2 = reconstruct(dets[:2], rig.subset([0, 1]), offsets=[0, 0], weights="auto", log=lambda *_: None)
    assert "camera_noise_px" not in res2.figures    # no made-up per-camera figure where nothing was learned
    from handvis.capture.outputs import summary_table
    assert "not compared: no joint of the held-out frames is seen by 3 or more views" in summary_table(res2)
    assert "n/a px" not in summary_table(res2)


def test_sync_description_says_when_no_other_shift_could_be_scored():
    from handvis.capture.sync import SyncResult

    sync = SyncResult(offsets=np.array([0, 2]), shifts=np.arange(-2, 3), costs=np.zeros((2, 5)),
                      clarity=np.array([np.nan, np.inf]), reference=0)
    text = sync.describe(["a", "b"])
    assert "b 2 (the only shift that could be scored)" in text and "inf" not in text


def test_two_views_give_a_summary_without_nan(world):
    from handvis.capture.outputs import summary_table

    rig, body, hands = world
    dets, _ = detections(rig, body, hands, seed=5)
    res = reconstruct(dets[:2], rig.subset([0, 1]), offsets=[0, 0], weights="auto")
    table = summary_table(res)
    assert "nan" not in table.lower() and "n/a (needs joints seen by 3 or more views)" in table
    assert res.figures["joints_output"] > 0  # two views still triangulate


def test_a_video_with_no_camera_is_named(world):
    from handvis.capture.run import match_cameras
    from handvis.errors import CalibrationError

    rig = world[0].subset([0, 1, 2])
    videos = [Path(f"{n}.mp4") for n in world[0].names]  # 4 videos, the last one's camera is not in the rig
    with pytest.raises(CalibrationError, match=rf"{world[0].names[3]}.mp4 name\(s\) no camera"):
        match_cameras(videos, rig.names)
