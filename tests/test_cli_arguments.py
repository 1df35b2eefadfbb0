"""Bad command-line values are refused up front: one line naming the argument, exit status 2, no
traceback, and nothing written. Each verb runs in-process; no test runs a detector or a long export."""
from __future__ import annotations

import inspect
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from handvis.cli import main

IMAGE_NAME = "hand.png"


def assert_refused(code: int, capsys, *needles: str) -> str:
    """Exit status 2 and exactly one stderr line, naming every needle; returns that line."""
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def a_file(tmp_path: Path) -> Path:
    """An existing regular file, given where an output folder is expected."""
    path = tmp_path / "taken"
    path.write_text("not a folder")
    return path


def tiny_videos(tmp_path: Path, fps: float = 30.0, size: tuple[int, int] = (64, 48)) -> list[str]:
    """Two 3-frame videos cam01.mp4 and cam02.mp4 (read for their frame rate and size only)."""
    from handvis.inference.video import VideoWriter

    paths = []
    for name in ("cam01", "cam02"):
        path = tmp_path / f"{name}.mp4"
        writer = VideoWriter(path, fps, size)
        for _ in range(3):
            writer.write(np.full((size[1], size[0], 3), 90, np.uint8))
        writer.close()
        paths.append(str(path))
    return paths


def calibration(tmp_path: Path) -> str:
    """An OpenCV-style JSON calibration of cameras cam01 and cam02."""
    K = [[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]
    cams = [{"name": f"cam0{i + 1}", "K": K, "R": np.eye(3).tolist(), "t": [0.1 * i, 0, 0], "width": 64,
             "height": 48} for i in range(2)]
    path = tmp_path / "calib.json"
    path.write_text(json.dumps({"cameras": cams}))
    return str(path)


# ----------------------------------------------------------------------------------------- capture

@pytest.mark.parametrize("flag, value", [("--overlay-scale", "0"), ("--overlay-scale", "1.5"), ("--ransac-px", "0"),
                                         ("--ransac-px", "-3"), ("--units", "furlong"), ("--max-offset", "-2"),
                                         ("--cutoff", "0"), ("--cutoff", "nan"), ("--workers", "0")])
def test_capture_refuses_bad_numbers_before_reading_the_videos(tmp_path, capsys, flag, value):
    out = tmp_path / "capture"
    code = main(["capture", str(tmp_path / "cam01.mp4"), str(tmp_path / "cam02.mp4"),
                 "--calibration", str(tmp_path / "none.toml"), "--out", str(out), flag, value])
    assert_refused(code, capsys, flag, value)
    assert not out.exists()


def test_capture_refuses_a_cutoff_above_the_videos_nyquist_frequency(tmp_path, capsys):
    out = tmp_path / "capture"
    code = main(["capture", *tiny_videos(tmp_path, fps=10.0), "--calibration", calibration(tmp_path),
                 "--out", str(out), "--cutoff", "5"])
    assert_refused(code, capsys, "--cutoff", "Nyquist", "5 Hz")
    assert not out.exists()


def test_capture_refuses_an_overlay_too_small_to_see(tmp_path, capsys):
    out = tmp_path / "capture"
    code = main(["capture", *tiny_videos(tmp_path, size=(64, 48)), "--calibration", calibration(tmp_path),
                 "--out", str(out), "--overlay-scale", "0.5"])
    assert_refused(code, capsys, "--overlay-scale", "32x24")
    assert not out.exists()


def test_overlay_caption_is_white_text_on_a_filled_box_that_fits_the_frame():
    from handvis.capture.outputs import draw_caption

    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (480, 270, 3), dtype=np.uint8)        # a busy frame, narrower than the text
    before = img.copy()
    draw_caption(img, "cam01 frame 12  orange=left blue=right  dots=detections used, rings=3D reprojected")
    black = (img == 0).all(-1)
    height, width = np.argmin(black[:, 0]), np.argmin(black[0])       # the box, from the top left corner
    assert 0 < height < 30 and 0 < width < img.shape[1]              # one line, shrunk to fit the frame
    box = img[:height, :width]
    assert (box[..., 0] == box[..., 1]).all() and (box[..., 1] == box[..., 2]).all()  # no background shows
    assert (box[..., 0] > 100).sum() > 100                           # the white text is there
    assert (img[:height, width:] == before[:height, width:]).all()  # nothing drawn past the box


# ------------------------------------------------------------------------------------- triangulate

@pytest.mark.parametrize("args, flag", [(["--views", "0"], "--views"), (["--views", "1"], "--views"),
                                        (["--min-views", "0"], "--min-views"),
                                        (["--views", "3", "--min-views", "4"], "--min-views"),
                                        (["--auc", "1.7"], "--auc"), (["--auc", "0.9", "0.3"], "--auc"),
                                        (["--occluded-weight", "2"], "--occluded-weight")])
def test_triangulate_refuses_bad_numbers(tmp_path, capsys, args, flag):
    out = tmp_path / "tri"
    assert_refused(main(["triangulate", "--simulate", "5", "--no-plot", "--out", str(out), *args]), capsys, flag)
    assert not out.exists()


def test_triangulate_default_method_is_the_librarys():
    from handvis.cli import _verb_parser
    from handvis.triangulation import dlt

    args = _verb_parser("triangulate").parse_args(["--simulate", "1"])
    assert args.method == inspect.signature(dlt.triangulate).parameters["method"].default == "fast"


# -------------------------------------------------------------------------------------------- demo

@pytest.mark.parametrize("args, flag", [(["--scenes", "-3"], "--scenes"), (["--scenes", "0"], "--scenes"),
                                        (["--views", "9"], "--views"), (["--threshold", "2"], "--threshold")])
def test_demo_refuses_bad_numbers_before_making_its_folder(tmp_path, capsys, args, flag):
    out = tmp_path / "demo"
    assert_refused(main(["demo", "--out", str(out), *args]), capsys, flag)
    assert not out.exists()


def one_hand_image(tmp_path: Path) -> tuple[str, str]:
    """A generated image and a boxes file with one right hand in it (no detector to run)."""
    image = tmp_path / IMAGE_NAME
    cv2.imwrite(str(image), np.random.default_rng(0).integers(0, 256, (96, 128, 3), dtype=np.uint8))
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps({IMAGE_NAME: [{"box": [20, 10, 90, 80], "is_right": True}]}))
    return str(image), str(boxes)


def test_demo_image_writes_the_json_predict_writes(tmp_path, model_dir, capsys):
    image, boxes = one_hand_image(tmp_path)
    common = ["--boxes", boxes, "--model", str(model_dir)]
    assert main(["demo", "--image", image, "--out", str(tmp_path / "demo"), *common]) == 0
    assert main(["predict", image, "--out", str(tmp_path / "predict"), *common]) == 0
    demo = json.loads((tmp_path / "demo" / "hand.json").read_text())
    predict = json.loads((tmp_path / "predict" / "hand.json").read_text())
    assert demo == predict and len(demo["hands"]) == 1
    assert demo["file"] == IMAGE_NAME and demo["model"] == str(model_dir) and demo["threshold"] == 0.5


# ------------------------------------------------------------------------------ --out is a file

def test_out_that_is_a_file_is_refused_by_synth_and_demo(tmp_path, capsys):
    taken = a_file(tmp_path)
    image, boxes = one_hand_image(tmp_path)
    for argv in (["synth", "--n", "1"], ["demo", "--scenes", "1"], ["demo", "--image", image, "--boxes", boxes]):
        assert_refused(main([*argv, "--out", str(taken)]), capsys, "--out", str(taken))
    assert taken.read_text() == "not a folder"


def test_out_that_is_a_file_is_refused_by_capture_before_detection(tmp_path, capsys):
    taken = a_file(tmp_path)
    code = main(["capture", *tiny_videos(tmp_path), "--calibration", calibration(tmp_path), "--out", str(taken),
                 "--overlay-scale", "1"])
    assert_refused(code, capsys, "--out", str(taken))


# ------------------------------------------------------------------------------------------ export

def test_export_refuses_a_suffix_of_another_format_before_exporting(tmp_path, capsys):
    out = tmp_path / "lite.onnx"
    assert_refused(main(["export", "lite", "--format", "pt2", "--out", str(out)]), capsys, "--out", ".onnx", "pt2")
    assert not out.exists()


def test_export_refuses_an_out_inside_a_file_before_exporting(tmp_path, capsys):
    taken = a_file(tmp_path)
    assert_refused(main(["export", "lite", "--out", str(taken / "lite.pt2")]), capsys, "--out", str(taken))


def test_export_to_a_folder_writes_model_ext_inside_it(tmp_path, monkeypatch, capsys):
    import handvis.inference.export
    import handvis.models.net

    class Net:
        class config:
            presence = False

    written = []
    monkeypatch.setattr(handvis.models.net, "load_model", lambda name, **kw: Net())
    monkeypatch.setattr(handvis.inference.export, "export_model", lambda net, path, fmt: written.append((Path(path), fmt)))
    folder = tmp_path / "exports"
    folder.mkdir()
    assert main(["export", "lite", "--format", "onnx", "--out", str(folder)]) == 0
    assert written == [(folder / "lite.onnx", "onnx")]
