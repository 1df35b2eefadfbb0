"""A boxes file without an entry for an image says so on every path: `handvis predict` on files, on a
folder and on videos, `handvis demo --image`, and the Python pipeline and process_video (reliability
round 3). The message: "x.png: the boxes file b.json has no entry for 'x.png' (nor 'x'): no hands"."""
from __future__ import annotations

import json
import warnings

import pytest

from handvis import cli
from handvis.detectors import BoxesFileDetector
from handvis.errors import HandvisWarning
from handvis.inference.pipeline import HandVisibilityPipeline
from handvis.inference.video import process_video
from tests.helpers import tiny_net
from tests.test_reliability_predict import entry, write
from tests.test_pipeline import scene
from tests.test_video import BrightnessNet, make_video


@pytest.fixture
def photos(tmp_path):
    """photos/listed.png (in the boxes file) and photos/forgotten.png (not), and the boxes file."""
    img, boxes, sides = scene(0)
    write(tmp_path / "photos" / "listed.png", img)
    write(tmp_path / "photos" / "forgotten.png", img)
    path = tmp_path / "boxes.json"
    path.write_text(json.dumps({"listed.png": entry(boxes, sides)}))
    return tmp_path / "photos", path


def _no_entry_lines(err: str, name: str) -> list[str]:
    return [line for line in err.splitlines() if "no entry" in line and name in line]


@pytest.mark.parametrize("as_folder", [False, True])
def test_predict_warns_once_per_unlisted_image_for_files_and_folders(photos, tmp_path, model_dir, capsys, as_folder):
    folder, boxes = photos
    inputs = [str(folder)] if as_folder else [str(folder / "listed.png"), str(folder / "forgotten.png")]
    assert cli.main(["predict", *inputs, "--out", str(tmp_path / "out"), "--model", str(model_dir),
                     "--boxes", str(boxes)]) == 0
    err = capsys.readouterr().err
    lines = _no_entry_lines(err, "forgotten.png")
    assert len(lines) == 1, err
    assert lines[0].startswith("handvis predict: warning: ") and "(nor 'forgotten'): no hands" in lines[0]
    assert not _no_entry_lines(err, "listed.png")
    assert json.loads((tmp_path / "out" / "forgotten.json").read_text())["hands"] == []


def test_predict_and_demo_warn_for_a_video_and_an_image_the_file_does_not_list(tmp_path, model_dir, capsys):
    clip = tmp_path / "clip.avi"
    boxes = make_video(clip, n=4)
    other = tmp_path / "other.avi"
    other.write_bytes(clip.read_bytes())  # the same frames under a name the boxes file does not have
    assert cli.main(["predict", str(clip), str(other), "--out", str(tmp_path / "out"), "--model", str(model_dir),
                     "--boxes", str(boxes), "--no-video"]) == 0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "no entry" in line]
    assert len(lines) == 1 and "other.avi" in lines[0] and "any frame" in lines[0], err  # once, not per frame
    assert lines[0].startswith("handvis predict: warning: ")

    img, _, _ = scene(1)
    write(tmp_path / "alone.png", img)
    assert cli.main(["demo", "--image", str(tmp_path / "alone.png"), "--boxes", str(boxes), "--model",
                     str(model_dir), "--out", str(tmp_path / "demo")]) == 0
    err = capsys.readouterr().err
    assert len(_no_entry_lines(err, "alone.png")) == 1 and "handvis demo: warning:" in err, err


def test_the_python_pipeline_with_a_boxes_file_warns_once_per_image(photos):
    folder, boxes = photos
    img, _, _ = scene(0)
    for detector in (BoxesFileDetector(boxes), str(boxes)):
        pipe = HandVisibilityPipeline(tiny_net(), detector)
        with pytest.warns(HandvisWarning, match=r"has no entry for 'forgotten.png' \(nor 'forgotten'\): no hands"):
            assert pipe(img, name="forgotten.png") == []
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert pipe(img, name="forgotten.png") == []  # said once is enough
            assert len(pipe(img, name="listed.png")) == 2
        with pytest.warns(HandvisWarning, match="came without one"):  # no name: nothing to look up
            assert pipe(img) == []


def test_process_video_warns_once_when_no_frame_is_listed_and_not_for_unlisted_frames(tmp_path):
    clip = tmp_path / "clip.avi"
    boxes = make_video(clip, n=5)
    listed = json.loads(boxes.read_text())
    del listed["clip.avi#2"]  # a frame without an entry is a frame without listed hands: no warning
    boxes.write_text(json.dumps(listed))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        process_video(HandVisibilityPipeline(BrightnessNet(), str(boxes)), clip, tmp_path / "a", progress=False,
                      write_video=False)
    other = tmp_path / "unlisted.avi"
    other.write_bytes(clip.read_bytes())
    with pytest.warns(HandvisWarning) as record:
        summary = process_video(HandVisibilityPipeline(BrightnessNet(), str(boxes)), other, tmp_path / "b",
                                progress=False, write_video=False)
    assert summary.processed == 5
    msgs = [str(w.message) for w in record if "no entry" in str(w.message)]
    assert msgs == [f"unlisted.avi: the boxes file {boxes} has no entry for any frame of 'unlisted.avi': no hands"]
    assert all(json.loads(line)["hands"] == [] for line in (tmp_path / "b" / "unlisted.jsonl").read_text().splitlines())
