"""`handvis predict` never loses or overwrites a file, and says what it did (issue 13 points 2, 6-8;
issue 14 point 4). Runs the verb's run() in-process on small drawn images with the tiny test net."""
from __future__ import annotations

import json
import os
import sys

import cv2
import numpy as np
import pytest

from handvis.errors import ConfigError
from tests.test_pipeline import _predict_args, boxes_json, scene
from tests.test_reliability_server import bomb_png


def write(path, img):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return path


def entry(boxes, sides):
    return [{"box": [float(v) for v in b], "is_right": bool(s)} for b, s in zip(boxes, sides)]


def _named_inputs(tmp_path, src, out, model_dir, hands_per_name: dict):
    """Drawn images under ``src`` with the given names and hand counts, and predict's arguments for them."""
    entries = {}
    for i, (name, n) in enumerate(hands_per_name.items()):
        img, boxes, sides = scene(i, n_hands=n)
        write(src / name, img)
        entries[name] = entry(boxes, sides)
    return _predict_args([src], out, model=model_dir, boxes=boxes_json(tmp_path, entries))


def test_out_equal_to_the_input_folder_never_overwrites_an_input(tmp_path, model_dir):
    src = tmp_path / "photos"
    img, boxes, sides = scene(0)
    photo = write(src / "x.png", img)
    before = photo.read_bytes()
    cli, args = _predict_args([src], src, model=model_dir, boxes=boxes_json(tmp_path, {"x.png": entry(boxes, sides)}))
    with pytest.raises(ConfigError, match="would overwrite the input") as exc:
        cli.run(args)
    assert str(photo) in str(exc.value) and "--out" in str(exc.value)
    assert photo.read_bytes() == before and sorted(p.name for p in src.iterdir()) == ["x.png"]
    # A jpg in the same folder has other output names: allowed, and the input stays as it was.
    jpg = write(src / "y.jpg", img)
    jpg_before = jpg.read_bytes()
    cli, args = _predict_args([jpg], src, model=model_dir, boxes=boxes_json(tmp_path, {"y.jpg": entry(boxes, sides)}))
    assert cli.run(args) == 0
    assert jpg.read_bytes() == jpg_before and (src / "y.png").is_file() and (src / "y.json").is_file()


def test_inputs_with_the_same_stem_each_keep_their_result(tmp_path, model_dir, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    entries = {}
    for i, path in enumerate([a / "x.jpg", a / "x.png", b / "x.jpg"]):
        img, boxes, sides = scene(i, n_hands=1 + i % 2)
        write(path, img)
        entries[path.name] = entry(boxes, sides)  # keyed by file name: a/x.jpg and b/x.jpg share one entry
    boxes_file = boxes_json(tmp_path, entries)
    out = tmp_path / "out"
    cli, args = _predict_args([a / "x.jpg", a / "x.png", b / "x.jpg"], out, model=model_dir, boxes=boxes_file)
    assert cli.run(args) == 0
    records = {p.relative_to(out).as_posix(): json.loads(p.read_text()) for p in out.rglob("*.json")}
    assert sorted(records) == ["a/x_jpg.json", "a/x_png.json", "b/x.json"]
    assert len(records["a/x_jpg.json"]["hands"]) == 1 and len(records["a/x_png.json"]["hands"]) == 2
    assert records["a/x_png.json"]["file"] == "x.png"
    for name in records:
        assert (out / name).with_suffix(".png").is_file()
    # Unique stems keep the short flat names.
    out2 = tmp_path / "out2"
    cli, args = _predict_args([a / "x.png"], out2, model=model_dir, boxes=boxes_file)
    assert cli.run(args) == 0 and (out2 / "x.json").is_file()


def test_predict_prints_a_line_per_input_and_a_total(tmp_path, model_dir, capsys):
    src = tmp_path / "in"
    img, boxes, sides = scene(0)
    write(src / "two.png", img)
    write(src / "none.png", img)
    cli, args = _predict_args([src], tmp_path / "out", model=model_dir,
                              boxes=boxes_json(tmp_path, {"two.png": entry(boxes, sides), "none.png": []}))
    assert cli.run(args) == 0
    out = capsys.readouterr().out.splitlines()
    two = next(line for line in out if "two.png:" in line)
    none = next(line for line in out if "none.png:" in line)
    assert "2 hands" in two and str(tmp_path / "out" / "two.png") in two and "two.json" in two
    assert "no hands found" in none
    assert "2 images, 2 hands (1 with no hands found)" in out[-1] and str(tmp_path / "out") in out[-1]


def test_a_boxes_file_without_an_entry_for_an_image_is_a_warning(tmp_path, model_dir, capsys):
    img, boxes, sides = scene(0)
    write(tmp_path / "listed.png", img)
    write(tmp_path / "forgotten.png", img)
    cli, args = _predict_args([tmp_path / "listed.png", tmp_path / "forgotten.png"], tmp_path / "out",
                              model=model_dir, boxes=boxes_json(tmp_path, {"listed.png": entry(boxes, sides)}))
    assert cli.run(args) == 0
    err = capsys.readouterr().err
    assert "forgotten.png" in err and "no entry" in err and "listed.png" not in err


def test_a_huge_box_is_dropped_with_a_warning(tmp_path, model_dir, capsys):
    img, boxes, sides = scene(0, n_hands=1)
    write(tmp_path / "a.png", img)
    huge = {"box": [0, 0, 1e12, 1e12], "is_right": True}
    cli, args = _predict_args([tmp_path / "a.png"], tmp_path / "out", model=model_dir,
                              boxes=boxes_json(tmp_path, {"a.png": [huge] + entry(boxes, sides)}))
    assert cli.run(args) == 0  # the old code died with "ValueError: array is too big"
    assert "dropped a hand box" in capsys.readouterr().err
    assert len(json.loads((tmp_path / "out" / "a.json").read_text())["hands"]) == 1


@pytest.mark.skipif(sys.platform == "win32" or os.geteuid() == 0, reason="root can write to read-only folders")
def test_an_unwritable_out_is_a_clear_error(tmp_path, model_dir):
    img, boxes, sides = scene(0, n_hands=1)
    write(tmp_path / "a.png", img)
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        cli, args = _predict_args([tmp_path / "a.png"], locked / "out", model=model_dir,
                                  boxes=boxes_json(tmp_path, {"a.png": entry(boxes, sides)}))
        with pytest.raises(ConfigError, match="cannot write"):
            cli.run(args)
    finally:
        locked.chmod(0o700)


def test_an_out_that_is_a_file_is_a_clear_error(tmp_path, model_dir):
    # Works as root too: a regular file cannot hold the outputs.
    img, boxes, sides = scene(0, n_hands=1)
    write(tmp_path / "a.png", img)
    (tmp_path / "taken").write_text("a file")
    cli, args = _predict_args([tmp_path / "a.png"], tmp_path / "taken", model=model_dir,
                              boxes=boxes_json(tmp_path, {"a.png": entry(boxes, sides)}))
    with pytest.raises(ConfigError, match="--out") as exc:
        cli.run(args)
    assert "cannot write" in str(exc.value) and str(tmp_path / "taken") in str(exc.value)


def test_a_decompression_bomb_is_refused_from_its_header(tmp_path, model_dir, capsys, monkeypatch):
    (tmp_path / "bomb.png").write_bytes(bomb_png(3000, 3000))
    img, boxes, sides = scene(0, n_hands=1)
    write(tmp_path / "ok.png", img)
    cli, args = _predict_args([tmp_path / "bomb.png", tmp_path / "ok.png"], tmp_path / "out", model=model_dir,
                              boxes=boxes_json(tmp_path, {"ok.png": entry(boxes, sides)}), max_pixels=1e6)
    assert cli.run(args) == 1
    err = capsys.readouterr().err
    assert "bomb.png" in err and "3000x3000" in err and "--max-pixels" in err
    assert (tmp_path / "out" / "ok.json").is_file() and not (tmp_path / "out" / "bomb.json").exists()
    monkeypatch.setenv("HANDVIS_MAX_PIXELS", "100")  # the environment sets it when the flag is absent
    cli, args = _predict_args([tmp_path / "ok.png"], tmp_path / "out3", model=model_dir,
                              boxes=boxes_json(tmp_path, {"ok.png": entry(boxes, sides)}))
    assert cli.run(args) == 1 and "HANDVIS_MAX_PIXELS" in capsys.readouterr().err


def test_a_video_over_the_pixel_limit_is_refused_before_decoding(tmp_path, model_dir, capsys):
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for i in range(3):
        w.write(np.full((48, 64, 3), 40 * i, np.uint8))
    w.release()
    cli, args = _predict_args([path], tmp_path / "out", model=model_dir, boxes=boxes_json(tmp_path, {}),
                              max_pixels=1000)
    assert cli.run(args) == 1
    err = capsys.readouterr().err
    assert "v.avi" in err and "64x48" in err and not (tmp_path / "out" / "v.jsonl").exists()


def test_dotted_file_names_keep_their_whole_stem(tmp_path, model_dir):
    """``clip.flv_000040_l.jpg`` and ``..._r.jpg`` (Panoptic's names) each get their own outputs."""
    src, out = tmp_path / "src", tmp_path / "out"
    cli, args = _named_inputs(tmp_path, src, out, model_dir, {"ex2_2.flv_000040_l.jpg": 1, "ex2_2.flv_000040_r.jpg": 2})
    assert cli.run(args) == 0
    records = {p.name: json.loads(p.read_text()) for p in out.glob("*.json")}
    assert sorted(records) == ["ex2_2.flv_000040_l.json", "ex2_2.flv_000040_r.json"]
    assert [len(records[n]["hands"]) for n in sorted(records)] == [1, 2]
    assert sorted(p.name for p in out.glob("*.png")) == ["ex2_2.flv_000040_l.png", "ex2_2.flv_000040_r.png"]


def test_out_equal_to_an_input_folder_is_refused_before_its_overlays_become_inputs(tmp_path, model_dir):
    src = tmp_path / "photos"
    img, boxes, sides = scene(0)
    write(src / "q.jpg", img)
    cli, args = _predict_args([src], src, model=model_dir, boxes=boxes_json(tmp_path, {"q.jpg": entry(boxes, sides)}))
    with pytest.raises(ConfigError, match="is an input folder") as exc:
        cli.run(args)
    assert exc.value.field == "--out" and sorted(p.name for p in src.iterdir()) == ["q.jpg"]


@pytest.mark.parametrize("device, why", [("bogus", "unknown device"), ("cuda:7", "cuda")])
def test_a_device_this_machine_lacks_is_one_clear_error_before_any_output(tmp_path, model_dir, device, why):
    img, boxes, sides = scene(0)
    photo = write(tmp_path / "x.png", img)
    out = tmp_path / "out"
    cli, args = _predict_args([photo], out, model=model_dir, device=device,
                              boxes=boxes_json(tmp_path, {"x.png": entry(boxes, sides)}))
    with pytest.raises(ConfigError, match=why) as exc:
        cli.run(args)
    assert exc.value.field == "device" and not out.exists()


def test_a_boxes_file_with_another_detector_is_refused_not_ignored(tmp_path, model_dir):
    img, boxes, sides = scene(0)
    photo = write(tmp_path / "x.png", img)
    cli, args = _predict_args([photo], tmp_path / "out", model=model_dir, detector="whole",
                              boxes=boxes_json(tmp_path, {"x.png": entry(boxes, sides)}))
    with pytest.raises(ConfigError, match="cannot be combined with --detector whole") as exc:
        cli.run(args)
    assert exc.value.field == "boxes"


def test_load_model_takes_the_same_dtype_names_as_the_pipeline():
    import torch

    import handvis

    net = handvis.load_model("synth", dtype="bf16")
    assert next(net.backbone.parameters()).dtype == torch.bfloat16
    with pytest.raises(ConfigError, match="unknown dtype"):
        handvis.load_model("synth", dtype="fp8")


def test_a_video_whose_stored_results_are_corrupt_fails_alone_on_resume(tmp_path, model_dir, capsys):
    from tests.test_video import make_video

    vids = tmp_path / "vids"
    vids.mkdir()
    for name in ("a.avi", "b.avi"):
        make_video(vids / name, n=4)
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.jsonl").write_text('{"frame": 0, "hands": []}\nnot json\n{"frame": 2, "hands": []}\n')
    cli, args = _predict_args([vids / "a.avi", vids / "b.avi"], out, model=model_dir, detector="whole",
                              resume=True, no_video=True)
    assert cli.run(args) == 1
    err = capsys.readouterr().err
    assert "a.jsonl" in err and "line 2 is not a results line" in err
    assert len((out / "b.jsonl").read_text().splitlines()) == 4  # the other video went on


def test_an_unknown_model_name_lists_the_models_not_the_weight_files():
    from handvis import load_model
    from handvis.errors import WeightsNotFoundError

    with pytest.raises(WeightsNotFoundError, match="unknown model 'litte'; the models are lite, synth") as exc:
        load_model("litte")
    assert "best.pt, best_hamer.pt" not in str(exc.value)


def test_a_broken_video_gives_handvis_line_without_ffmpegs_own(tmp_path):
    import subprocess

    good = tmp_path / "good.mp4"
    writer = cv2.VideoWriter(str(good), cv2.VideoWriter_fourcc(*"mp4v"), 10, (64, 48))
    for i in range(5):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(good.read_bytes()[:40])  # the header without its index ("moov atom not found")
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_FFMPEG_LOGLEVEL"}
    run = subprocess.run([sys.executable, "-m", "handvis", "predict", str(broken), "--out", str(tmp_path / "o")],
                         capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 1 and "broken.mp4: cannot open this video" in run.stderr
    assert "moov atom" not in run.stderr and "@ 0x" not in run.stderr


def test_a_name_that_still_collides_gets_a_number_not_an_error(tmp_path, model_dir):
    src, out = tmp_path / "names", tmp_path / "out"
    # x.JPG -> x_jpg (beside x_png), the name x_jpg.jpg has too
    cli, args = _named_inputs(tmp_path, src, out, model_dir, {"x.JPG": 2, "x.png": 1, "x_jpg.jpg": 1})
    assert cli.run(args) == 0
    records = {p.name: json.loads(p.read_text()) for p in out.glob("*.json")}
    assert sorted(records) == ["x_jpg.json", "x_jpg_2.json", "x_png.json"]
    assert records["x_jpg.json"]["file"] == "x.JPG" and records["x_jpg_2.json"]["file"] == "x_jpg.jpg"
    assert [len(records[n]["hands"]) for n in ("x_jpg.json", "x_png.json", "x_jpg_2.json")] == [2, 1, 1]
