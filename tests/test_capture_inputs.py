"""handvis capture on recordings unlike pose2sim-demo: caliscope calibrations and timestamps, low frame
rates, the sync decision, units, and the faults the files reveal before detection."""
from __future__ import annotations

import dataclasses
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from handvis.capture.detect import ViewDetections
from handvis.capture.filters import DEFAULT_CUTOFF_HZ, choose_filter
from handvis.capture.inputs import (VideoHeader, check_common_frames, check_frame_rates, check_sizes,
                                    match_cameras)
from handvis.capture.inputs import NoHandsError, check_detections as _check_detections
from handvis.capture.run import guess_units, reconstruct
from handvis.capture.sync import clearly_better
from handvis.capture.timestamps import FrameTable, gather_frames, read_timestamps, table_from_offsets
from handvis.errors import AnnotationError, CalibrationError, ConfigError
from handvis.triangulation.calibration import load_calibration
from handvis.triangulation.rig import Camera, CameraRig
from tests.test_capture import detections, rig4, scene

CALISCOPE = Path("/work/shared/data/caliscope-charuco")


def _caliscope_toml(rig: CameraRig, path: Path) -> Path:
    """The rig written as caliscope writes camera_array.toml ([cameras.<id>], 3x3 rotation, metres)."""
    lines = []
    for i, cam in enumerate(rig):
        lines += [f"[cameras.{i}]", f"cam_id = {i}", "rotation_count = 0", "error = 0.4", "ignore = false",
                  f"size = [{cam.width}, {cam.height}]", f"matrix = {cam.K.tolist()}",
                  f"distortions = {cam.dist.tolist()}", f"translation = {cam.t.tolist()}",
                  f"rotation = {cam.R.tolist()}"]
        lines.append("")
    path.write_text("\n".join(lines))
    return path


def test_caliscope_camera_array_is_read_in_cam_id_order_with_caliscope_names(tmp_path):
    rig = rig4()
    got = load_calibration(_caliscope_toml(rig, tmp_path / "camera_array.toml"))
    assert got.names == ["cam_0", "cam_1", "cam_2", "cam_3"]
    for a, b in zip(got, rig):
        np.testing.assert_allclose(np.hstack([a.K @ a.R, a.K @ a.t[:, None]]), np.hstack([b.K @ b.R, b.K @ b.t[:, None]]),
                                   rtol=1e-12, atol=1e-9)
        assert (a.width, a.height) == (b.width, b.height)
    # videos cam_0.mp4 ... pair with those names
    assert match_cameras([Path("x/cam_2.mp4"), Path("x/cam_0.mp4")], got.names) == [2, 0]


def test_caliscope_ignored_cameras_are_skipped_and_missing_extrinsics_named(tmp_path):
    rig = rig4()
    ignored = _caliscope_toml(rig, tmp_path / "a.toml")
    lines = ignored.read_text().splitlines()
    assert lines[lines.index("[cameras.1]") + 4] == "ignore = false"
    lines[lines.index("[cameras.1]") + 4] = "ignore = true"
    ignored.write_text("\n".join(lines))
    got = load_calibration(ignored)
    assert got.names == ["cam_0", "cam_2", "cam_3"]
    lines = _caliscope_toml(rig, tmp_path / "c.toml").read_text().splitlines()
    block = lines.index("[cameras.2]")
    assert lines[block + 8].startswith("translation")
    del lines[block + 8]                                          # cameras.2 before caliscope's extrinsic step
    bad = tmp_path / "b.toml"
    bad.write_text("\n".join(lines))
    with pytest.raises(CalibrationError, match=r"field 'cameras.2.translation'.*extrinsic"):
        load_calibration(bad)
    rotated = _caliscope_toml(rig, tmp_path / "d.toml")
    rotated.write_text(rotated.read_text().replace("rotation_count = 0", "rotation_count = 1", 1))
    with pytest.raises(CalibrationError, match="rotation_count"):
        load_calibration(rotated)


@pytest.mark.skipif(not (CALISCOPE / "camera_array.toml").is_file(), reason="caliscope-charuco not in /work/shared")
def test_the_real_caliscope_calibration_loads():
    rig = load_calibration(CALISCOPE / "camera_array.toml")
    assert rig.names == ["cam_0", "cam_1", "cam_2", "cam_3"]
    assert all((c.width, c.height) == (1280, 720) and abs(c.dist[0]) > 0.05 for c in rig)
    spread = np.linalg.norm(rig.centers() - rig.centers().mean(0), axis=1).mean()
    assert 0.2 < spread < 3.0                                     # metres: webcams around a desk


def test_a_transposed_camera_matrix_and_a_short_opencv_matrix_are_named(tmp_path):
    K = np.array([[900.0, 0, 640], [0, 900, 360], [0, 0, 1]])
    with pytest.raises(CalibrationError, match="upper triangular"):
        Camera(K=K.T, R=np.eye(3), t=np.zeros(3), name="c")
    yml = tmp_path / "cam.yml"
    yml.write_text("%YAML:1.0\n---\nK: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
                   "   data: [ 900., 0., 640., 0., 900. ]\nR: !!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n"
                   "   data: [ 0., 0., 0. ]\nt: !!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n   data: [ 0., 0., 0. ]\n")
    with pytest.raises(CalibrationError, match=r"cam.yml: field 'K': the matrix is declared 3x3 but its 'data' "
                                                r"holds 5 numbers"):
        load_calibration(yml)


def _csv(path: Path, rows) -> Path:
    path.write_text("sync_index,cam_id,frame_index,frame_time\n" + "".join(f"{s},{c},{f},{t}\n" for s, c, f, t in rows))
    return path


def test_timestamps_pair_frames_by_sync_index_with_dropped_frames(tmp_path):
    # 3 cameras, frames counted from 26 like caliscope's; cam 1 dropped sync 28, cam 2 starts one frame late
    rows = []
    for s in range(26, 31):
        for c in range(3):
            if (c, s) == (1, 28):
                continue
            rows.append((s, c, s if c != 2 else s + 1, s / 6 + 0.001 * c))
    table = read_timestamps(_csv(tmp_path / "timestamps.csv", rows), ["cam_0", "cam_1", "cam_2"], [5, 4, 5])
    assert table.frames[:, 0].tolist() == [0, 1, 2, 3, 4]        # the videos hold frames 26.. in order
    assert table.frames[:, 1].tolist() == [0, 1, -1, 2, 3]       # the dropped frame is -1, the rest keep order
    assert table.frames[:, 2].tolist() == [0, 1, 2, 3, 4]
    assert np.nanmax(table.spread_s) == pytest.approx(0.002)
    x = [np.arange(5.0), np.arange(4.0), np.arange(5.0) + 10]
    got = gather_frames(x, table)
    assert got.shape == (5, 3) and np.isnan(got[2, 1]) and got[3, 1] == 2 and got[0, 2] == 10
    assert not gather_frames([np.ones(5, bool)] * 3, FrameTable(np.array([[0, -1, 1]]), np.zeros((1, 3))))[0, 1]
    assert "dropped cam_1 1" in table.describe(["cam_0", "cam_1", "cam_2"])
    # a calibrated camera left out of this capture: its rows are skipped
    two = read_timestamps(tmp_path / "timestamps.csv", ["cam_0", "cam_2"], [5, 5], calibrated=["cam_0", "cam_1", "cam_2"])
    assert two.frames.shape == (5, 2) and two.frames[:, 1].tolist() == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("rows, counts, field, match", [
    ([(0, 0, 0, 0.0), (0, 7, 0, 0.0)], [1], "cam_id", "cam_id '7' is none of the videos' cameras"),
    ([(0, 0, 0, 0.0), (0, 0, 0, 0.0)], [1], "sync_index", "appears twice"),
    ([(0, 0, "x", 0.0)], [1], "frame_index", "whole number"),
    ([(s, 0, s + 10, 0.0) for s in range(5)], [3], "frame_index", "but its video has only 3"),
    ([(0, 0, 0, 0.0)], [1, 1], "cam_id", "no frame of camera"),
])
def test_bad_timestamps_are_named(tmp_path, rows, counts, field, match):
    names = ["cam_0", "cam_1"][:len(counts)]
    with pytest.raises(AnnotationError, match=rf"timestamps.csv: field '{field}':.*{match}"):
        read_timestamps(_csv(tmp_path / "timestamps.csv", rows), names, counts)


def test_timestamps_without_their_columns_are_named(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("frame,camera\n0,0\n")
    with pytest.raises(AnnotationError, match="field 'sync_index'"):
        read_timestamps(path, ["cam_0"], [1])


def test_the_default_filter_follows_the_frame_rate():
    assert choose_filter("butterworth", 60.0)[:2] == ("butterworth", DEFAULT_CUTOFF_HZ)
    method, _, why = choose_filter("butterworth", 6.0)
    assert method == "none" and "6 fps" in why and "--cutoff" in why
    assert choose_filter("butterworth", 6.0, 2.0)[:2] == ("butterworth", 2.0)    # the user's choice holds
    with pytest.raises(ConfigError, match="--cutoff.*below 3 Hz"):
        choose_filter("butterworth", 6.0, 8.0)
    assert choose_filter("none", 60.0)[0] == "none"


def test_a_shift_is_kept_only_where_it_clearly_beats_no_shift():
    rng = np.random.default_rng(0)
    base = rng.uniform(5, 15, 60)
    assert clearly_better(base * 0.5, base)[0]                    # half the error in every frame
    same, why = clearly_better(base + rng.normal(0, 2, 60), base)
    assert not same and "sign test" in why
    few, why = clearly_better(base[:5] * 0.5, base[:5])
    assert not few and why.startswith("cannot tell")


def test_auto_offsets_keep_zero_on_a_short_synchronised_clip():
    rig = rig4()
    body, hands = scene(F=14, seed=5)
    dets, _ = detections(rig, body, hands, offsets=(0, 0, 0, 0), seed=5, noise=3.0)
    logs = []
    res = reconstruct(dets, rig, offsets=None, max_offset=6, log=logs.append)
    assert res.offsets.tolist() == [0, 0, 0, 0]
    assert res.frames.shape == (14, 4)


def test_auto_offsets_still_find_a_real_shift():
    rig = rig4()
    body, hands = scene(F=40, seed=8)
    dets, _ = detections(rig, body, hands, offsets=(0, 3, 0, 0), seed=8, false=0.0)
    logs = []
    res = reconstruct(dets, rig, offsets=None, max_offset=5, filter="none", log=logs.append)
    assert res.offsets.tolist() == [0, 3, 0, 0]


def test_a_frame_table_reconstructs_like_the_offsets_it_encodes():
    rig = rig4()
    body, hands = scene(F=30, seed=9)
    dets, _ = detections(rig, body, hands, offsets=(0, 2, 0, 0), seed=9, false=0.0)
    by_offsets = reconstruct(dets, rig, offsets=[0, 2, 0, 0], filter="none", log=lambda *_: None)
    table = table_from_offsets([d.num_frames for d in dets], [0, 2, 0, 0])
    by_table = reconstruct(dets, rig, frame_table=table, filter="none", log=lambda *_: None)
    np.testing.assert_allclose(by_table.points_3d, by_offsets.points_3d, equal_nan=True)
    assert by_table.offsets.tolist() == [0, 2, 0, 0]
    # a dropped frame in one view: that view is missing there, the others still triangulate
    table.frames[5, 1] = -1
    dropped = reconstruct(dets, rig, frame_table=table, filter="none", log=lambda *_: None)
    assert not dropped.views_used[5, 1].any() and dropped.valid[5].sum() > 30


def test_units_are_guessed_from_the_hands_size():
    rig = rig4()
    body, hands = scene(F=20, seed=1)
    dets, _ = detections(rig, body, hands, seed=1, false=0.0)
    res = reconstruct(dets, rig, offsets=[0, 0, 0, 0], filter="none", log=lambda *_: None)
    assert guess_units(rig, res.points_3d_raw)[0] == "m"
    cm = CameraRig([Camera(c.K, c.R, c.t * 100, c.dist, width=c.width, height=c.height, name=c.name) for c in rig])
    unit, why = guess_units(cm, res.points_3d_raw * 100)
    assert unit == "cm" and "hands' size" in why
    assert guess_units(cm, res.points_3d_raw * 1000)[0] == "mm"


def _header(name, w=1280, h=720, fps=6.0, frames=20):
    return VideoHeader(Path(f"{name}.mp4"), w, h, fps, frames)


def test_header_checks_refuse_before_detection():
    rig = rig4()
    with pytest.raises(CalibrationError, match=r"'cam02' is calibrated for 1080x1920 px but its video cam02.mp4 is "
                                               r"1280x720"):
        check_sizes([_header("cam01", 1080, 1920), _header("cam02")], list(rig)[:2], "calib.toml")
    check_sizes([_header("cam01", 1072, 1920)], list(rig)[:1])   # a few px: a centred crop, allowed
    with pytest.raises(ConfigError, match=r"different frame rates \(a.mp4 60, b.mp4 30 fps\).*--timestamps"):
        check_frame_rates([_header("a", fps=60), _header("b", fps=30)])
    assert check_frame_rates([_header("a", fps=30), _header("b", fps=29.97)]) == 30
    assert check_frame_rates([_header("a", fps=60), _header("b", fps=30)], have_timestamps=True) == 30
    with pytest.raises(ConfigError, match="--offsets.*no common frame"):
        check_common_frames([_header("a", frames=10), _header("b", frames=10)], [0, 12])
    check_common_frames([_header("a", frames=10), _header("b", frames=10)], [0, 3])


def test_videos_partly_named_after_cameras_are_refused_not_paired_by_order():
    names = ["cam01", "cam02", "cam03"]
    with pytest.raises(CalibrationError, match=r"front.mp4 name\(s\) no camera .* rename them after their cameras "
                                               r"\(cam01\)"):
        match_cameras([Path("front.mp4"), Path("cam02.mp4"), Path("cam03.mp4")], names)
    logs = []
    assert match_cameras([Path("a.mp4"), Path("b.mp4"), Path("c.mp4")], names, logs.append) == [0, 1, 2]
    assert "paired in order" in logs[0]
    with pytest.raises(CalibrationError, match="more than once"):
        match_cameras([Path("cam01.mp4"), Path("x/cam01.mp4")], names)


def test_videos_named_loosely_after_cameras_are_matched_by_name_not_by_order():
    # a shell's cam*.mp4 lists cam1, cam10, cam11, cam12, cam2, ...: pairing by order would swap cameras
    names = [f"cam_{i:02d}" for i in range(1, 13)]
    videos = [Path(f"cam{i}.mp4") for i in sorted(range(1, 13), key=str)]
    logs = []
    got = match_cameras(videos, names, logs.append)
    assert [names[i] for i in got] == [f"cam_{int(v.stem[3:]):02d}" for v in videos]
    assert "ignoring case, separators and leading zeros" in logs[0] and "cam10.mp4 -> cam_10" in logs[0]
    # ambiguous keys (cam_1 and cam01 are the same loosely) fall back to the strict rules
    with pytest.raises(CalibrationError, match=r"cam1.mp4 name\(s\) no camera .* rename them"):
        match_cameras([Path("cam1.mp4"), Path("cam2.mp4")], ["cam_1", "cam01", "cam2"])


def test_a_calibration_missing_a_camera_is_named_as_such():
    # every camera of the file has its video and one video is left over: the file lacks its camera
    with pytest.raises(CalibrationError, match=r"cam_3.mp4 name\(s\) no camera of the calibration rig.toml "
                                               r"\(cam_0, cam_1, cam_2\).*missing their camera") as info:
        match_cameras([Path(f"cam_{i}.mp4") for i in range(4)], ["cam_0", "cam_1", "cam_2"], calibration="rig.toml")
    assert "()" not in str(info.value)


def _empty_view(n=5, width=1280, height=720):
    K = 4
    return ViewDetections(body=np.full((n, 33, 2), np.nan), body_vis=np.zeros((n, 33)),
                          hands=np.full((n, K, 21, 2), np.nan), hand_vis=np.zeros((n, K, 21)),
                          hand_score=np.zeros((n, K)), hand_looks_right=np.zeros((n, K), bool), width=width,
                          height=height, fps=6.0)


def test_a_room_with_nobody_is_one_error_and_a_blind_camera_a_warning():
    headers = [_header("cam_0", frames=5), _header("cam_1", frames=5)]
    with pytest.raises(NoHandsError, match="no hand was found in any frame of the 2 videos"):
        _check_detections([_empty_view(), _empty_view()], headers, ["cam_0", "cam_1"], None, None, print)
    seen = _empty_view()
    seen.hand_score[2, 0] = 0.9
    short = dataclasses.replace(_empty_view(3))
    logs = []
    _check_detections([seen, short], headers, ["cam_0", "cam_1"], None, None, logs.append)
    assert any("cam_1.mp4 (cam_1) stopped decoding after 3 of its 5 frames" in x for x in logs)
    assert any("cam_1 sees no hand" in x and "no person" in x for x in logs)
    table = FrameTable(np.array([[0, 4]]), np.zeros((1, 2)), Path("timestamps.csv"))
    with pytest.raises(ConfigError, match="cam_1.mp4 has 3 decodable frames, but the timestamps need 5"):
        _check_detections([seen, short], headers, ["cam_0", "cam_1"], None, table, logs.append)


def test_a_damaged_detection_cache_is_detected_again_not_fatal(tmp_path):
    bad = tmp_path / "cam01.npz"
    bad.write_bytes(b"PK\x03\x04 this is not a whole zip file")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert ViewDetections.load(bad, "key") is None
    assert any("damaged detection cache" in str(w.message) for w in caught)


@pytest.mark.skipif(not (CALISCOPE / "cam_0.mp4").is_file(), reason="caliscope-charuco not in /work/shared")
def test_capture_at_6_fps_with_default_flags_and_with_timestamps(tmp_path):
    """The real 6 fps webcams, no flags but the calibration: accepted, no filter, and the summary says why."""
    pytest.importorskip("mediapipe")
    videos = [str(CALISCOPE / f"cam_{i}.mp4") for i in range(3)]
    cmd = [sys.executable, "-m", "handvis", "capture", *videos, "--calibration", str(CALISCOPE / "camera_array.toml"),
           "--out", str(tmp_path / "out"), "--max-frames", "4", "--no-overlays", "--no-plot", "--quiet"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "filter: none: at 6 fps" in run.stdout and "Traceback" not in run.stderr
    assert (tmp_path / "out" / "hands3d.trc").is_file()
    run = subprocess.run(cmd + ["--timestamps", str(CALISCOPE / "timestamps.csv")], capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "sync: 4 frames from timestamps.csv" in run.stdout
    bad = subprocess.run(cmd + ["--timestamps", str(CALISCOPE / "timestamps.csv"), "--offsets", "0,0,0"],
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "either --offsets or --timestamps" in bad.stderr


def test_a_killed_run_leaves_no_partial_file_behind_for_the_next(tmp_path):
    """Temporary files of a run killed with -9 (a hidden half overlay) are removed by the next run."""
    from handvis.capture.run import run_capture

    out = tmp_path / "out"
    (out / "cache").mkdir(parents=True)
    stale = [out / ".overlay_cam01.mp4.abc123.tmp.mp4", out / "cache" / ".cam01.npz.x1.tmp.npz"]
    for s in stale:
        s.write_bytes(b"half")
    logs = []
    with pytest.raises(ConfigError):   # the videos are missing: refused, but only after the clean-up
        run_capture([tmp_path / "cam01.mp4", tmp_path / "cam02.mp4"], _caliscope_toml(rig4(), tmp_path / "c.toml"),
                    out, log=logs.append)
    assert not any(s.exists() for s in stale)


@pytest.mark.skipif(not (CALISCOPE / "cam_0.mp4").is_file(), reason="caliscope-charuco not in /work/shared")
def test_kill_9_of_capture_leaves_no_detection_worker_running(tmp_path):
    pytest.importorskip("mediapipe")
    import os
    import signal
    import time

    videos = [str(CALISCOPE / f"cam_{i}.mp4") for i in range(4)]
    proc = subprocess.Popen([sys.executable, "-m", "handvis", "capture", *videos, "--calibration",
                             str(CALISCOPE / "camera_array.toml"), "--out", str(tmp_path / "out"), "--workers", "2",
                             "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def children(pid: int) -> list[int]:
        try:
            return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
        except OSError:
            return []

    deadline = time.time() + 120
    workers: list[int] = []
    while time.time() < deadline and len(workers) < 2:   # the pool's two workers (plus its resource tracker)
        workers = [c for c in children(proc.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text(
            errors="ignore").replace("\0", " ") and "resource_tracker" not in Path(f"/proc/{c}/cmdline").read_text(
            errors="ignore")]
        time.sleep(0.5)
    assert len(workers) >= 2, "the detection workers never started"
    time.sleep(2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    time.sleep(3)
    alive = [w for w in workers if Path(f"/proc/{w}").exists() and "Z" not in
             Path(f"/proc/{w}/stat").read_text().split(")")[-1].split()[0]]
    for w in alive:   # do not leave them behind even when the test fails
        os.kill(w, signal.SIGKILL)
    assert alive == [], "detection workers outlived their parent"


def test_the_same_video_twice_is_refused(tmp_path):
    from handvis.capture.inputs import read_headers

    video = tmp_path / "cam01.mp4"
    video.write_bytes(b"not read: refused before opening")
    with pytest.raises(ConfigError, match="given twice"):
        read_headers([video, tmp_path / "." / "cam01.mp4"])


def test_the_detection_cache_follows_the_visibility_model(tmp_path):
    """A new default model or calibration must not reuse visibilities cached by the old one."""
    from handvis.capture.detect import _cache_key, _settings

    video = tmp_path / "cam01.mp4"
    video.write_bytes(b"x")
    default = _cache_key(video, _settings())
    assert default == _cache_key(video, _settings())

    class Net:
        config = {"backbone": "lite"}
        calibration = None

    class Pipe:
        net, score_at = Net(), "keypoints"

    other = Pipe()
    assert _cache_key(video, _settings(pipeline=other)) != default
    calibrated = Pipe()
    calibrated.net = Net()
    calibrated.net.calibration = {"bias": 1.684}
    assert _cache_key(video, _settings(pipeline=calibrated)) != _cache_key(video, _settings(pipeline=other))


def test_two_views_keep_a_real_shift_and_drop_an_unsupported_one():
    """With two cameras no view can be left out: the shift must beat no shift on both views' own error."""
    rig = rig4().subset([0, 1])
    body, hands = scene(F=40, seed=11)
    shifted, _ = detections(rig, body, hands, offsets=(0, 3), seed=11, false=0.0)
    logs = []
    res = reconstruct(shifted, rig, offsets=None, max_offset=5, filter="none", log=logs.append)
    assert res.offsets.tolist() == [0, 3] and any("shifted: +3 frames is clearly better" in x for x in logs)
    body, hands = scene(F=12, seed=12)
    short, _ = detections(rig, body, hands, offsets=(0, 0), seed=12, false=0.0, noise=4.0)
    res = reconstruct(short, rig, offsets=None, max_offset=5, filter="none", log=lambda *_: None)
    assert res.offsets.tolist() == [0, 0]
