"""Pipeline mechanics with a small random test net (never a real model), detectors, `handvis predict`."""
from __future__ import annotations

import argparse
import json
import warnings

import cv2
import numpy as np
import pytest
import torch

from handvis.detectors import (BoxesFileDetector, Detection, WholeImageDetector, make_detector,
                               mediapipe_available, ultralytics_available)
from handvis.detectors.mediapipe_hands import detection_from_landmarks
from handvis.errors import AnnotationError, ConfigError, WeightsNotFoundError
from handvis.joints import JOINT_NAMES
from handvis.inference.pipeline import HandResult, HandVisibilityPipeline
from tests.helpers import tiny_net


def draw_hand(img: np.ndarray, cx: float, cy: float, scale: float = 1.0, right: bool = True) -> np.ndarray:
    """A cartoon hand (palm ellipse + 5 fingers) drawn in place; returns its (4,) box."""
    s = scale
    skin = (224, 172, 140)
    cv2.ellipse(img, (int(cx), int(cy)), (int(28 * s), int(34 * s)), 0, 0, 360, skin, -1)
    sign = 1 if right else -1
    tips = [(-40, -10), (-20, -75), (0, -82), (18, -76), (34, -60)]
    for k, (dx, dy) in enumerate(tips):
        base = (int(cx + sign * (dx * 0.5) * s), int(cy - 20 * s))
        if k == 0:
            base = (int(cx - sign * 22 * s), int(cy + 5 * s))
        cv2.line(img, base, (int(cx + sign * dx * s), int(cy + dy * s)), skin, max(int(11 * s), 2))
    return np.array([cx - 50 * s, cy - 90 * s, cx + 50 * s, cy + 40 * s])


def scene(seed: int, n_hands: int = 2, size=(240, 320)):
    rng = np.random.default_rng(seed)
    img = np.full((*size, 3), rng.integers(30, 90), np.uint8)
    boxes, sides = [], []
    for k in range(n_hands):
        cx = 80 + 160 * k + rng.uniform(-10, 10)
        boxes.append(draw_hand(img, cx, 140 + rng.uniform(-10, 10), 0.9, right=bool(k % 2 == 0)))
        sides.append(k % 2 == 0)
    return img, np.array(boxes), np.array(sides)


def boxes_json(tmp_path, entries: dict) -> str:
    path = tmp_path / "boxes.json"
    path.write_text(json.dumps(entries))
    return str(path)


def _entries(name, boxes, sides, keypoints=None):
    out = []
    for i, (b, s) in enumerate(zip(boxes, sides)):
        e = {"box": [float(v) for v in b], "is_right": bool(s), "score": 0.9}
        if keypoints is not None:
            e["keypoints"] = keypoints[i].tolist()
        out.append(e)
    return {name: out}


# --------------------------------------------------------------------------------- pipeline

def test_pipeline_on_drawn_images_with_the_boxes_file_detector(tmp_path):
    img, boxes, sides = scene(0)
    kp = np.stack([np.column_stack([np.linspace(b[0], b[2], 21), np.linspace(b[1], b[3], 21)]) for b in boxes])
    det = BoxesFileDetector(boxes_json(tmp_path, _entries("a.png", boxes, sides, kp)))
    pipe = HandVisibilityPipeline(tiny_net(presence=True), det)
    hands = pipe(img, name="dir/a.png")  # looked up by file name
    assert len(hands) == 2
    for h, b, s, k in zip(hands, boxes, sides, kp):
        assert isinstance(h, HandResult) and h.is_right == s
        np.testing.assert_allclose(h.box, b)
        np.testing.assert_allclose(h.keypoints, k)
        assert h.visibility.shape == (21,) and np.all((h.visibility > 0) & (h.visibility < 1))
        assert h.presence is not None and h.presence.shape == (21,)
    d = json.loads(json.dumps(hands[0].to_dict(threshold=0.5)))
    assert d["joint_names"] == list(JOINT_NAMES)
    assert d["visible"] == [v >= 0.5 for v in d["visibility"]]
    assert len(d["keypoints"]) == 21 and "presence" in d
    again = HandResult.from_dict(d)
    np.testing.assert_allclose(again.visibility, hands[0].visibility, atol=1e-4)
    assert pipe(img, name="unknown.png") == []  # not in the file: no hands


def test_one_forward_over_several_images_equals_per_image_calls(tmp_path):
    images, entries = [], {}
    for i in range(3):
        img, boxes, sides = scene(i, n_hands=1 + i % 2)
        images.append(img)
        entries.update(_entries(f"im{i}.png", boxes, sides))
    det = BoxesFileDetector(boxes_json(tmp_path, entries))
    pipe = HandVisibilityPipeline(tiny_net(), det, batch_size=3)  # 4 hands in 3 images: chunks 3 + 1
    calls = []
    orig = pipe.net.forward_outputs
    pipe.net.forward_outputs = lambda x: (calls.append(len(x)), orig(x))[1]
    batched = pipe.predict_batch(images, names=[f"im{i}.png" for i in range(3)])
    assert calls == [3, 1]  # hands of different images share a forward pass
    single = [pipe(img, name=f"im{i}.png") for i, img in enumerate(images)]
    assert [len(b) for b in batched] == [1, 2, 1]
    for b_hands, s_hands in zip(batched, single):
        for b, s in zip(b_hands, s_hands):
            np.testing.assert_allclose(b.visibility, s.visibility, atol=1e-5)


def test_left_hands_are_mirrored_before_the_net():
    img, boxes, _ = scene(3, n_hands=1)
    pipe = HandVisibilityPipeline(tiny_net(), None)
    right = pipe.predict_boxes(img, boxes, [True])[0].visibility
    left = pipe.predict_boxes(img, boxes, [False])[0].visibility
    flipped = np.ascontiguousarray(img[:, ::-1])
    assert not np.allclose(right, left, atol=1e-6)  # the side changes the crop
    # a crop flipped by mirroring the whole image and the side, for a box that is symmetric under the flip
    w = img.shape[1]
    sym = np.array([w / 2 - 60, 40, w / 2 + 60, 200])
    a = pipe.predict_boxes(img, sym, [True])[0].visibility
    b = pipe.predict_boxes(flipped, sym, [False])[0].visibility
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_degenerate_boxes_are_dropped_with_a_warning_and_partial_boxes_are_fine():
    img, boxes, _ = scene(1, n_hands=1)

    def detector(image, name=None):
        return [Detection(boxes[0], True, 0.9),
                Detection([50, 50, 50, 80], True, 0.9),          # zero width
                Detection([-100, -100, -10, -10], False, 0.9),    # entirely outside
                Detection([280, 200, 400, 330], False, 0.9),      # partly outside: kept
                Detection(boxes[0], True, 0.2)]                   # below conf
    pipe = HandVisibilityPipeline(tiny_net(), detector, conf=0.5)
    with pytest.warns(UserWarning, match="dropped a hand box") as rec:
        hands = pipe(img)
    assert len(rec) == 2
    assert len(hands) == 2 and [h.is_right for h in hands] == [True, False]


def test_frames_without_hands_and_keypoints_none():
    pipe = HandVisibilityPipeline(tiny_net(), lambda image, name=None: [], keypoints="none")
    assert pipe.predict_batch([np.zeros((64, 64, 3), np.uint8)] * 2) == [[], []]
    with pytest.raises(ConfigError, match="uint8"):
        pipe.predict_detections([np.zeros((64, 64), np.float32)], [[]])


def test_dtypes_bf16_on_cpu_is_close_to_fp32():
    img, boxes, sides = scene(2, n_hands=2)
    fp32 = HandVisibilityPipeline(tiny_net(), None).predict_boxes(img, boxes, sides)
    bf16 = HandVisibilityPipeline(tiny_net(), None, dtype="bf16")
    assert next(bf16.net.backbone.parameters()).dtype == torch.bfloat16
    got = bf16.predict_boxes(img, boxes, sides)
    for a, b in zip(fp32, got):
        np.testing.assert_allclose(a.visibility, b.visibility, atol=0.05)
    with pytest.raises(ConfigError, match="dtype"):
        HandVisibilityPipeline(tiny_net(), None, dtype="int8")


def test_whole_image_detector_covers_the_image():
    det = WholeImageDetector(is_right=False)(np.zeros((100, 200, 3), np.uint8))[0]
    side = 1.25 * (det.box[2] - det.box[0])
    assert det.is_right is False and side == pytest.approx(200)


# --------------------------------------------------------------------------------- detectors

def test_boxes_file_errors_name_the_file_and_the_field(tmp_path):
    cases = {
        '{"a.png": [{"box": [0, 0, 10], "is_right": true}]}': "a.png[0].box",
        '{"a.png": [{"box": [0, 0, 10, 10]}]}': "a.png[0].is_right",
        '{"a.png": [{"box": [10, 0, 5, 10], "is_right": true}]}': "a.png[0].box",
        '{"a.png": [{"box": [0, 0, 10, 10], "is_right": true, "keypoints": [[1, 2]]}]}': "a.png[0].keypoints",
        '{"a.png": [{"box": [0, 0, 10, 10], "is_right": true, "score": "high"}]}': "a.png[0].score",
        '{"a.png": [{"box": [0, 0, 10, 10], "is_right": true, "score": 5}]}': "a.png[0].score",
        '{"a.png": [{"box": [0, 0, NaN, 10], "is_right": true}]}': "a.png[0].box",
        '{"a.png": {"box": [0, 0, 10, 10]}}': "a.png",
        '[1, 2]': "top level",
        '{"a.png": [': "JSON",
    }
    for i, (text, where) in enumerate(cases.items()):
        path = tmp_path / f"b{i}.json"
        path.write_text(text)
        with pytest.raises(AnnotationError) as exc:
            BoxesFileDetector(path)
        assert str(path) in str(exc.value) and where in str(exc.value), (text, str(exc.value))
    with pytest.raises(AnnotationError, match="not found"):
        BoxesFileDetector(tmp_path / "missing.json")
    with pytest.raises(AnnotationError, match="confidence in \\[0, 1\\], got 5"):
        BoxesFileDetector(boxes_json(tmp_path, {"a.png": [{"box": [0, 0, 9, 9], "is_right": True, "score": 5}]}))
    with pytest.raises(AnnotationError, match="is_right': missing"):
        BoxesFileDetector(boxes_json(tmp_path, {"a.png": [{"box": [0, 0, 9, 9]}]}))
    typo = {"a.png": [{"box": [0, 0, 9, 9], "is_right": True, "keypoint": [[1, 2]] * 21}]}
    with pytest.warns(UserWarning, match="ignored key\\(s\\) 'keypoint'"):
        assert BoxesFileDetector(boxes_json(tmp_path, typo))(np.zeros((20, 20, 3), np.uint8), "a.png")[0].keypoints is None


def test_boxes_file_video_frames_fall_back_to_the_whole_video(tmp_path):
    det = BoxesFileDetector(boxes_json(tmp_path, {
        "clip.mp4": [{"box": [0, 0, 10, 10], "is_right": True}],
        "clip.mp4#3": [{"box": [5, 5, 30, 30], "is_right": False}, {"box": [1, 1, 9, 9], "is_right": True}]}))
    img = np.zeros((40, 40, 3), np.uint8)
    assert len(det(img, name="clip.mp4#0")) == 1
    assert len(det(img, name="/data/clip.mp4#3")) == 2
    assert det(img, name="clip.mp4#3")[0].is_right is False


def test_mediapipe_handedness_is_swapped_for_ordinary_photos():
    kp = np.column_stack([np.linspace(100, 200, 21), np.linspace(50, 150, 21)])
    d = detection_from_landmarks(kp, "Left", 0.8)  # MediaPipe assumes a mirrored selfie
    assert d.is_right is True and d.score == 0.8
    assert d.box[0] < 100 and d.box[2] > 200  # grown beyond the landmarks
    # In a selfie flipped for display the hand still *looks* right (the crop is not mirrored);
    # only the person's side changes.
    selfie = detection_from_landmarks(kp, "Left", 0.8, mirrored=True)
    assert selfie.is_right is True and selfie.extra["person_is_right"] is False
    assert d.extra["person_is_right"] is True
    np.testing.assert_allclose(d.keypoints, kp)


@pytest.mark.skipif(not mediapipe_available(), reason="mediapipe (handvis[mediapipe]) is not installed")
def test_mediapipe_finds_a_drawn_hand():
    # MediaPipe finds this cartoon on a light background (not on a dark one).
    img = np.full((480, 640, 3), 220, np.uint8)
    box = draw_hand(img, 320, 300, scale=2.0)
    dets = make_detector("mediapipe")(img)
    assert len(dets) >= 1 and dets[0].keypoints.shape == (21, 2)
    # The detected box overlaps the drawn hand.
    b = dets[0].box
    inter = max(0, min(b[2], box[2]) - max(b[0], box[0])) * max(0, min(b[3], box[3]) - max(b[1], box[1]))
    assert inter > 0.3 * (box[2] - box[0]) * (box[3] - box[1])


def test_missing_optional_detectors_give_install_hints(monkeypatch, tmp_path):
    monkeypatch.setenv("HANDVIS_CACHE", str(tmp_path))
    monkeypatch.setenv("HANDVIS_OFFLINE", "1")
    if not mediapipe_available():
        with pytest.raises(ConfigError, match=r"handvis\[mediapipe\]"):
            make_detector("mediapipe")
        with pytest.raises(ConfigError, match="--boxes"):
            make_detector(None)
    if not ultralytics_available():  # the package is checked before the weights (issue 14)
        with pytest.raises(ConfigError, match="ultralytics"):
            make_detector("yolo")
    else:
        with pytest.raises(WeightsNotFoundError, match="detector.pt"):
            make_detector("yolo")
    with pytest.raises(ConfigError, match="needs --boxes"):
        make_detector("boxes")


@pytest.mark.skipif(not ultralytics_available(), reason="ultralytics (handvis[detect]) is not installed")
def test_yolo_detector_runs_on_a_random_yolo(tmp_path, monkeypatch):
    monkeypatch.setenv("YOLO_CONFIG_DIR", str(tmp_path / "yolo_cfg"))
    from ultralytics import YOLO

    from handvis.detectors import YoloHandDetector

    path = tmp_path / "detector.pt"
    YOLO("yolov8n.yaml").save(str(path))
    # conf 0: a random network's boxes all pass, so the list is not empty and each entry is checked
    out = YoloHandDetector(path, conf=0.0)(np.zeros((128, 128, 3), np.uint8))
    assert len(out) > 0 and all(isinstance(d, Detection) and np.asarray(d.box).shape == (4,) for d in out)


def test_wilor_keypoints_name_the_licensed_mano_file(monkeypatch, tmp_path):
    monkeypatch.setenv("HANDVIS_CACHE", str(tmp_path))
    from handvis.detectors.wilor_keypoints import WiLoRKeypoints

    with pytest.raises(WeightsNotFoundError) as exc:
        WiLoRKeypoints()
    assert "MANO_RIGHT.pkl" in str(exc.value) and "mano.is.tue.mpg.de" in str(exc.value)


# --------------------------------------------------------------------------------- handvis predict

def _predict_args(paths, out, **kw):
    from handvis.cli import predict as predict_cli

    p = argparse.ArgumentParser()
    predict_cli.add_arguments(p)
    argv = [str(x) for x in paths] + ["--out", str(out)]
    for k, v in kw.items():
        flag = "--" + k.replace("_", "-")
        argv += [flag] if v is True else [flag, str(v)]
    return predict_cli, p.parse_args(argv)


def test_predict_cli_on_a_folder_with_a_bad_image(tmp_path, model_dir, capsys):
    src = tmp_path / "imgs"
    src.mkdir()
    entries = {}
    for i in range(2):
        img, boxes, sides = scene(i)
        cv2.imwrite(str(src / f"h{i}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        entries.update(_entries(f"h{i}.png", boxes, sides))
    (src / "broken.jpg").write_bytes(b"\xff\xd8\xff not really a jpeg")
    (src / "notes.txt").write_text("ignored")
    cli, args = _predict_args([src], tmp_path / "out", model=model_dir, boxes=boxes_json(tmp_path, entries),
                              save_crops=True)
    assert cli.run(args) == 1  # one input failed, the others were written
    err = capsys.readouterr().err
    assert "broken.jpg" in err and "not a readable image" in err
    for i in range(2):
        rec = json.loads((tmp_path / "out" / f"h{i}.json").read_text())
        assert rec["file"] == f"h{i}.png" and (rec["width"], rec["height"]) == (320, 240)
        assert len(rec["hands"]) == 2 and len(rec["hands"][0]["visibility"]) == 21
        overlay = cv2.imread(str(tmp_path / "out" / f"h{i}.png"))
        assert overlay.shape == (240, 320, 3)
        assert (tmp_path / "out" / f"h{i}_crops" / "hand0_R.png").is_file()
        assert (tmp_path / "out" / f"h{i}_crops" / "hand1_L.png").is_file()
    assert not (tmp_path / "out" / "broken.json").exists()


def test_predict_cli_without_a_detector_says_what_to_do(tmp_path):
    if mediapipe_available():
        pytest.skip("mediapipe is installed, so there is a default detector")
    img, _, _ = scene(0)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    cli, args = _predict_args([tmp_path / "a.png"], tmp_path / "out", model=tmp_path)
    with pytest.raises(ConfigError, match="--boxes"):
        cli.run(args)


def test_predict_cli_missing_path_exits_nonzero(tmp_path, capsys):
    cli, args = _predict_args([tmp_path / "nope.png"], tmp_path / "out")
    assert cli.run(args) == 1
    assert "no such file" in capsys.readouterr().err


def test_degenerate_box_in_predict_cli_is_a_warning_not_a_crash(tmp_path, model_dir, capsys):
    img, boxes, sides = scene(0, n_hands=1)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    entries = {"a.png": [{"box": [-50, -50, -10, -10], "is_right": True},
                         {"box": [float(v) for v in boxes[0]], "is_right": True}]}
    cli, args = _predict_args([tmp_path / "a.png"], tmp_path / "out", model=model_dir,
                              boxes=boxes_json(tmp_path, entries))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert cli.run(args) == 0
    assert "dropped a hand box" in capsys.readouterr().err
    assert len(json.loads((tmp_path / "out" / "a.json").read_text())["hands"]) == 1


def test_pipeline_on_rendered_hands_with_keypoints(tmp_path):
    from handvis.synth import samples as synthetic
    from handvis.inference.overlays import draw_hands

    rng = np.random.default_rng(5)
    samples = [synthetic.render_hand_sample(rng, size=160) for _ in range(3)]
    entries = {f"r{i}.png": [{"box": s.box.tolist(), "is_right": bool(s.is_right),
                              "keypoints": s.keypoints_2d.tolist()}] for i, s in enumerate(samples)}
    pipe = HandVisibilityPipeline(tiny_net(), BoxesFileDetector(boxes_json(tmp_path, entries)))
    results = pipe.predict_batch([s.image for s in samples], names=list(entries))
    for s, hands in zip(samples, results):
        (h,) = hands
        assert h.is_right == s.is_right
        np.testing.assert_allclose(h.keypoints, s.keypoints_2d)
        out = draw_hands(s.image, hands, legend=False)
        inside = [(int(round(x)), int(round(y))) for x, y in s.keypoints_2d if 0 <= x < 159.5 and 0 <= y < 159.5]
        changed = [not np.array_equal(out[y, x], s.image[y, x]) for x, y in inside]
        assert inside and all(changed)


@pytest.mark.parametrize("kind", ["boxes", "mediapipe"])
def test_embedded_model_with_each_installed_detector(kind, tmp_path):
    """The shipped offline model behind every detector that is installed here."""
    if kind == "mediapipe" and not mediapipe_available():
        pytest.skip("mediapipe (handvis[mediapipe]) is not installed")
    img = np.full((480, 640, 3), 220, np.uint8)
    box = draw_hand(img, 320, 300, scale=2.0)
    if kind == "boxes":
        path = tmp_path / "boxes.json"
        path.write_text(json.dumps({"frame.png": [{"box": box.tolist(), "is_right": True}]}))
        detector = make_detector("boxes", boxes=path)
    else:
        detector = make_detector("mediapipe")
    hands = HandVisibilityPipeline(model="synth", detector=detector)(img, name="frame.png")
    assert len(hands) == 1
    hand = hands[0]
    assert hand.visibility.shape == (21,) and hand.presence.shape == (21,)
    assert np.all((hand.visibility >= 0) & (hand.visibility <= 1)) and np.all(np.isfinite(hand.presence))
    d = hand.to_dict(0.5)
    assert len(d["visibility"]) == 21 and len(d["presence"]) == 21


def _argmax_landmark_net():
    """tiny_net whose backbone also 'predicts' all 21 joints at the brightest crop pixel: a landmark
    source whose right answer is known, to check the crop -> image mapping of the model's keypoints."""
    net = tiny_net()

    def features_and_crop_landmarks(x):
        s = x.float().sum(1).flatten(1).argmax(1)
        uv = torch.stack([s % x.shape[-1], s // x.shape[-1]], -1).float()
        return net.backbone(x), uv[:, None].expand(-1, 21, 2)

    net.backbone.features_and_crop_landmarks = features_and_crop_landmarks
    return net


@pytest.mark.parametrize("is_right", [True, False])
def test_the_models_own_landmarks_land_where_they_are_in_the_image(is_right):
    img = np.full((300, 400, 3), 40, np.uint8)
    img[181:184, 251:254] = 255  # the "joint": a 3x3 dot centred on (252, 182)
    box = np.array([200.0, 120.0, 300.0, 230.0])  # the dot is off the box centre in x and y
    (hand,) = HandVisibilityPipeline(_argmax_landmark_net(), None).predict_boxes(img, box, [is_right])
    assert hand.keypoints.shape == (21, 2)
    np.testing.assert_allclose(hand.keypoints, np.broadcast_to([252.0, 182.0], (21, 2)), atol=1.0)
    (strict,) = HandVisibilityPipeline(_argmax_landmark_net(), None, keypoints="detector").predict_boxes(
        img, box, [is_right])
    assert strict.keypoints is None
    np.testing.assert_allclose(strict.visibility, hand.visibility, atol=1e-6)  # same pass, same visibility


def test_detector_keypoints_win_in_auto_and_lose_in_model_mode():
    img = np.full((300, 400, 3), 40, np.uint8)
    img[181:184, 251:254] = 255
    given = np.tile([[210.0, 130.0]], (21, 1))

    def detector(image, name=None):
        return [Detection(np.array([200.0, 120.0, 300.0, 230.0]), True, 0.9, keypoints=given)]

    (auto,) = HandVisibilityPipeline(_argmax_landmark_net(), detector)(img)
    (model,) = HandVisibilityPipeline(_argmax_landmark_net(), detector, keypoints="model")(img)
    np.testing.assert_allclose(auto.keypoints, given)
    np.testing.assert_allclose(model.keypoints[0], [252.0, 182.0], atol=1.0)
    with pytest.raises(ConfigError, match="keypoints must be one of"):
        HandVisibilityPipeline(tiny_net(), detector, keypoints="wrist")


def test_mediapipe_crop_landmarks_invert_the_given_landmark_mapping():
    """features_and_crop_landmarks (network units -> crop pixels) is the inverse of replace_landmarks."""
    from handvis.models.backbones.mediapipe import replace_landmarks
    import handvis

    backbone = handvis.load_model("lite").backbone
    x = torch.from_numpy(np.random.default_rng(0).integers(0, 255, (2, 3, 256, 256))).float()
    with torch.no_grad():
        _, heads = backbone.features_and_landmarks(x)
        _, crop_px = backbone.features_and_crop_landmarks(x)
    own = heads["landmarks"]
    back = replace_landmarks(torch.zeros_like(own), torch.cat([crop_px, torch.zeros_like(crop_px[..., :1])], -1), 256)
    torch.testing.assert_close(back[..., :2], own[..., :2], atol=1e-4, rtol=0)


def test_2d_keypoints_replace_the_landmarks_position_and_keep_the_networks_depth():
    from handvis.models.backbones.mediapipe import replace_landmarks

    predicted = torch.randn(2, 21, 3) * 30 + 100
    given = torch.full((2, 21, 2), float("nan"))
    given[0] = torch.rand(21, 2) * 255
    out = replace_landmarks(predicted, given, 256)
    torch.testing.assert_close(out[0, :, :2], (given[0] + 0.5) * 224 / 256 - 0.5)
    torch.testing.assert_close(out[0, :, 2], predicted[0, :, 2])  # its own depth
    torch.testing.assert_close(out[1], predicted[1])  # a NaN row: the network's landmarks


@pytest.mark.parametrize("is_right", [True, False])
def test_the_embedded_model_reads_each_joint_at_the_detectors_keypoints(is_right):
    """score_at='keypoints' (the default): the visibility is read at the points the detector gives
    (and that are drawn and triangulated); its own landmarks given back reproduce 'model' mode."""
    import handvis
    from handvis.synth import samples as synthetic

    net = handvis.load_model("lite")
    s = synthetic.render_hand_sample(np.random.default_rng(3), size=224)
    img = s.image if is_right else np.ascontiguousarray(s.image[:, ::-1])  # a mirrored render is a left hand
    box = s.box.copy() if is_right else np.array([224 - s.box[2], s.box[1], 224 - s.box[0], s.box[3]])
    kp = s.keypoints_2d.copy()
    if not is_right:
        kp[:, 0] = 223 - kp[:, 0]
    right = bool(s.is_right) == is_right

    def detector(points):
        return lambda image, name=None: [Detection(box.copy(), right, 0.9, keypoints=points)]

    (own,) = HandVisibilityPipeline(net, detector(None), score_at="model")(img)
    (at_true,) = HandVisibilityPipeline(net, detector(kp))(img)
    (at_true_model,) = HandVisibilityPipeline(net, detector(kp), score_at="model")(img)
    (at_own,) = HandVisibilityPipeline(net, detector(own.keypoints))(img)
    np.testing.assert_allclose(at_true.keypoints, kp)
    np.testing.assert_allclose(at_true.visibility, net.predict(img, box[None], [right], keypoints=kp[None])[0],
                               atol=1e-5)
    np.testing.assert_allclose(at_true_model.visibility, own.visibility, atol=1e-6)
    assert np.abs(at_true.visibility - own.visibility).max() > 0.02  # other points, other reading
    np.testing.assert_allclose(at_own.visibility, own.visibility, atol=1e-4)  # crop <-> image round trip
    (hidden,) = HandVisibilityPipeline(net, detector(kp), keypoints="none")(img)
    assert hidden.keypoints is None  # not returned, still where the joints are read
    np.testing.assert_allclose(hidden.visibility, at_true.visibility, atol=1e-6)
    with pytest.raises(ConfigError, match="score_at must be one of"):
        HandVisibilityPipeline(net, None, score_at="detector")
    with pytest.raises(ConfigError, match="keypoints must be"):
        HandVisibilityPipeline(net, None).predict_crops(np.zeros((2, 256, 256, 3), np.uint8), np.zeros((2, 21)))


def test_api_inputs_that_would_give_silently_wrong_results_are_refused():
    from handvis.errors import BoxError, ShapeError

    net = tiny_net()
    img = np.full((120, 160, 3), 90, np.uint8)
    box = [40.0, 30.0, 100.0, 100.0]
    for bad, what in ((img.astype(np.float32) / 255, "uint8"), (img[..., 0], r"\(H, W, 3\)"),
                      (img.tolist(), "numpy arrays")):
        with pytest.raises(ConfigError, match=what):  # a float image in 0..1 used to crop to black
            net.predict(bad, [box], True)
    with pytest.raises(ConfigError, match="batch_size"):
        net.predict(img, [box], True, batch_size=0)  # used to return no rows
    pipe = HandVisibilityPipeline(net, None)
    with pytest.raises(ShapeError, match="scores") as exc:
        pipe.predict_boxes(img, [box, box], True, scores=[1.0])  # used to drop the second hand
    assert exc.value.field == "scores"
    with pytest.raises(ShapeError, match="scores"):
        pipe.predict_boxes(img, [box], True, scores=[float("nan")])
    with pytest.raises(ShapeError, match="is_right"):
        pipe.predict_boxes(img, [box, box, box], [True, False])
    with pytest.raises(ShapeError, match=r"boxes must be \(N, 4\)"):
        pipe.predict_boxes(img, [1.0, 2.0, 3.0], True)
    with pytest.raises(ShapeError, match="one list of detections per image"):
        pipe.predict_detections([img, img], [[]])
    with pytest.raises(ConfigError, match="conf must be a number"):
        HandVisibilityPipeline(net, None, conf="high")
    with pytest.warns(UserWarning, match="more than 4 times"):  # its crop canvas would take 43 GB
        assert pipe.predict_boxes(img, [[0, 0, 1e5, 1e5]], True) == []
    with pytest.raises(BoxError, match="more than 4 times"):
        net.predict(img, [[0, 0, 1e5, 1e5]], True)
