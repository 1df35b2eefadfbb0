"""The Python API refuses wrong types and absurd values with one line naming the argument, reads a
hand's side one way everywhere, and predicts any number of hands in bounded memory (reliability
round 3). Small random test nets and drawn images only."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import handvis
from handvis import crop as crop_module
from handvis._check import as_side, as_sides, check_int, check_number
from handvis.detectors import BoxesFileDetector, Detection, WholeImageDetector
from handvis.errors import AnnotationError, ArgumentError, ConfigError, HandvisError
from handvis.inference import pipeline as pipeline_module
from handvis.inference.pipeline import HandVisibilityPipeline
from handvis.triangulation import CameraRig, triangulate_irls, triangulate_ransac
from handvis.triangulation import dlt
from tests.helpers import tiny_net
from tests.test_pipeline import scene


def one_line(exc: BaseException, *words: str) -> str:
    msg = str(exc)
    assert "\n" not in msg and "Traceback" not in msg, msg
    for w in words:
        assert w in msg, (w, msg)
    return msg


# ----------------------------------------------------------------------------- 1. triangulation options

def _problem():
    """points_2d (F, V, J, 2), projections (V, 3, 4) of a small exact scene."""
    P = np.stack([np.hstack([np.eye(3), np.array([[dx], [0.0], [5.0]])]) for dx in (-1.0, 0.0, 1.0, 2.0)])
    X = np.random.default_rng(0).normal(size=(2, 21, 3)) * 0.1
    Xh = np.concatenate([X, np.ones(X.shape[:-1] + (1,))], -1)
    uvw = np.einsum("vrk,fjk->fvjr", P, Xh)
    return uvw[..., :2] / uvw[..., 2:], P


DLT_BAD = [("min_views", "two", "min_views must be an integer >= 1, got 'two'"),
           ("min_views", 0, "min_views must be an integer >= 1"),
           ("min_views", True, "a bool"),
           ("min_views", 2.5, "min_views must be an integer"),
           ("min_weight", "0.1", "min_weight must be a number"),
           ("min_weight", -0.1, "min_weight"),
           ("min_weight", 1.0, "min_weight"),
           ("max_sv_ratio", None, "max_sv_ratio must be a number > 0"),
           ("max_sv_ratio", float("nan"), "max_sv_ratio"),
           ("min_angle_deg", "1", "min_angle_deg must be a number"),
           ("min_angle_deg", 200, "min_angle_deg"),
           ("chunk_size", "big", "chunk_size must be an integer >= 1"),
           ("chunk_size", 0, "chunk_size"),
           ("chunk_size", False, "a bool"),
           ("method", "qr", "method must be one of 'fast', 'svd', 'eigh'"),
           ("depth_reweight", "no", "depth_reweight must be True or False")]


@pytest.mark.parametrize("name, value, words", DLT_BAD)
def test_triangulation_options_of_the_wrong_type_name_the_option(name, value, words):
    pts, P = _problem()
    rig = CameraRig.from_projections(P)
    calls = [lambda **kw: handvis.triangulate(pts, P, **kw), lambda **kw: dlt.triangulate(pts, P, **kw),
             lambda **kw: handvis.triangulation.triangulate(pts, rig, **kw), lambda **kw: rig.triangulate(pts, **kw),
             lambda **kw: triangulate_ransac(pts, P, **kw), lambda **kw: triangulate_irls(pts, P, **kw),
             lambda **kw: rig.triangulate_ransac(pts, **kw)]
    for call in calls:
        if name == "depth_reweight" and call is calls[4]:
            continue
        with pytest.raises(ArgumentError) as exc:
            call(**{name: value})
        one_line(exc.value, words)
        assert exc.value.field == name
        assert isinstance(exc.value, ValueError) and isinstance(exc.value, TypeError)  # as before, and ConfigError
        assert isinstance(exc.value, ConfigError)


@pytest.mark.parametrize("fn, name, value", [
    (triangulate_ransac, "threshold_px", "10"), (triangulate_ransac, "threshold_px", -1.0),
    (triangulate_ransac, "max_pairs", 0), (triangulate_ransac, "seed", "zero"), (triangulate_ransac, "min_views", "2"),
    (triangulate_irls, "loss", "l2"), (triangulate_irls, "scale_px", 0), (triangulate_irls, "iterations", -1),
    (triangulate_irls, "iterations", "5"),
])
def test_robust_triangulation_options_name_the_option(fn, name, value):
    pts, P = _problem()
    with pytest.raises(ArgumentError) as exc:
        fn(pts, P, **{name: value})
    one_line(exc.value, name)
    assert exc.value.field == name


def test_good_triangulation_options_still_work_and_numpy_scalars_are_numbers():
    pts, P = _problem()
    ref = handvis.triangulate(pts, P)
    res = handvis.triangulate(pts, P, min_views=np.int64(2), chunk_size=np.int32(7), min_weight=np.float32(1e-6),
                              max_sv_ratio=np.inf, min_angle_deg=0, depth_reweight=np.bool_(False))
    np.testing.assert_allclose(res.points_3d, ref.points_3d, atol=1e-9)
    assert handvis.triangulate(pts, P, min_views=2.0).valid.all()  # an integral float is a count
    with pytest.raises(ArgumentError, match="undistort"):
        handvis.triangulation.triangulate(pts, CameraRig.from_projections(P), undistort="yes")


def test_the_checkers_themselves():
    assert check_int(np.int16(3), "n", minimum=1) == 3
    assert check_number(1, "x", minimum=0, maximum=1) == 1.0
    for bad in ("1", True, None, [1], float("nan")):
        with pytest.raises(ArgumentError):
            check_int(bad, "n")
    with pytest.raises(ArgumentError, match=r"x must be a number in \[0, 1\], got 2"):
        check_number(2, "x", minimum=0, maximum=1)
    with pytest.raises(ArgumentError, match="finite"):
        check_number(float("inf"), "x")


# ----------------------------------------------------------------------------- 2. predict arguments

IMG = np.full((120, 160, 3), 90, np.uint8)
BOX = [40.0, 30.0, 100.0, 100.0]


@pytest.mark.parametrize("call, field", [
    (lambda net, pipe: net.predict(IMG, "0 0 10 10", True), "boxes"),
    (lambda net, pipe: net.predict(IMG, {"box": BOX}, True), "boxes"),
    (lambda net, pipe: net.predict(IMG, [["a", "b", "c", "d"]], True), "boxes"),
    (lambda net, pipe: net.predict(IMG, [BOX], True, keypoints="none"), "keypoints"),
    (lambda net, pipe: net.predict(IMG, [BOX], True, batch_size="8"), "batch_size"),
    (lambda net, pipe: net.predict(IMG, [BOX], True, batch_size=-1), "batch_size"),
    (lambda net, pipe: pipe.predict_boxes(IMG, "0 0 10 10", True), "boxes"),
    (lambda net, pipe: pipe.predict_boxes(IMG, [BOX], True, scores="0.9"), "scores"),
    (lambda net, pipe: pipe.predict_boxes(IMG, [BOX], True, scores=["high"]), "scores"),
    (lambda net, pipe: pipe.predict_boxes(IMG, [BOX], "sideways"), "is_right"),
    (lambda net, pipe: pipe.predict_detections([IMG], "none"), "detections"),
    (lambda net, pipe: pipe.predict_detections([IMG], [None]), "detections"),
    (lambda net, pipe: pipe.predict_detections([IMG], [[{"box": BOX, "is_right": True}]]), "detections"),
    (lambda net, pipe: pipe.predict_detections([IMG], [[BOX]]), "detections"),
    (lambda net, pipe: pipe.predict_detections(IMG, [[]]), "images"),
    (lambda net, pipe: pipe.predict_crops(np.zeros((1, 256, 256, 3), np.uint8), keypoints="x"), "keypoints"),
])
def test_predict_arguments_of_the_wrong_type_name_the_argument(call, field):
    net = tiny_net()
    pipe = HandVisibilityPipeline(net, None)
    with pytest.raises(HandvisError) as exc:
        call(net, pipe)
    one_line(exc.value, field)
    assert exc.value.field == field or exc.value.field.startswith(field)


def test_a_detection_checks_what_it_is_given():
    for kw, field in (({"box": "0 0 10 10"}, "box"), ({"box": [1, 2, 3]}, "box"), ({"is_right": "sideways"}, "is_right"),
                      ({"score": "high"}, "score"), ({"keypoints": np.zeros((20, 2))}, "keypoints")):
        args = {"box": BOX, "is_right": True, **kw}
        with pytest.raises(HandvisError) as exc:
            Detection(**args)
        one_line(exc.value, field)
        assert exc.value.field == field
    assert Detection(BOX, "left").is_right is False and Detection(BOX, "R").is_right is True


# ----------------------------------------------------------------------------- 3. the detector argument

class CountingDetector:
    def __call__(self, image_rgb, name=None):
        return [Detection(BOX, True, 0.9)]


@pytest.mark.parametrize("bad, words", [
    (5, "detector must be a detector name"),
    ([Detection(BOX, True)], "got list"),
    (lambda image: [], "cannot be called as detector(image_rgb, name=None)"),
    (WholeImageDetector, "pass an instance, WholeImageDetector(...)"),
    ("bogus", "unknown detector 'bogus'"),
])
def test_a_detector_that_is_none_is_refused_when_the_pipeline_is_made(bad, words):
    with pytest.raises(ConfigError) as exc:
        HandVisibilityPipeline(tiny_net(), bad)
    one_line(exc.value, words)
    assert exc.value.field == "detector"


def test_a_pipeline_without_a_detector_says_how_to_get_one():
    # HandVisibilityPipeline() is made for given boxes; called on an image it names both ways on
    pipe = HandVisibilityPipeline(tiny_net())
    with pytest.raises(ConfigError) as exc:
        pipe(np.zeros((64, 64, 3), np.uint8))
    one_line(exc.value, 'detector="body"')
    assert "predict_boxes(image, boxes, is_right)" in str(exc.value) and exc.value.field == "detector"


def test_detectors_the_interface_allows_are_accepted(tmp_path):
    net = tiny_net()
    (tmp_path / "b.json").write_text(json.dumps({"a.png": [{"box": BOX, "is_right": "left"}]}))
    for det in (CountingDetector(), lambda image_rgb, name=None: [Detection(BOX, False)],
                lambda *args, **kw: [], WholeImageDetector(), None, str(tmp_path / "b.json"), tmp_path / "b.json",
                "whole"):
        pipe = HandVisibilityPipeline(net, det)
        if det is not None:
            pipe(IMG, name="a.png")
    hands = HandVisibilityPipeline(net, tmp_path / "b.json")(IMG, name="a.png")
    assert len(hands) == 1 and hands[0].is_right is False  # "left" in a boxes file is a left hand
    with pytest.raises(ConfigError, match="model must be"):
        HandVisibilityPipeline(5, None)


# ----------------------------------------------------------------------------- 4. sides

@pytest.mark.parametrize("value, side", [(True, True), (False, False), (1, True), (0, False), (np.int64(1), True),
                                         (np.bool_(False), False), ("right", True), ("Left", False), ("R", True),
                                         ("l", False), (" RIGHT ", True), (1.0, True), (np.array(0), False)])
def test_a_side_means_what_it_says(value, side):
    assert as_side(value) is side
    assert as_sides([value, value], 2).tolist() == [side, side]


@pytest.mark.parametrize("value", ["lefty", "", "true", "yes", 2, -1, 0.5, None, [True], {"side": "left"}, b"left"])
def test_any_other_side_is_refused_naming_the_field(value):
    with pytest.raises(ArgumentError) as exc:
        as_side(value, "sides")
    one_line(exc.value, "sides must be a side", "'right'", "'left'")


def test_a_string_side_mirrors_the_crop_as_it_says_everywhere(tmp_path):
    net = tiny_net()
    img, boxes, _ = scene(3, n_hands=2)
    left = net.predict(img, boxes, [False, False])
    right = net.predict(img, boxes, [True, True])
    assert not np.allclose(left, right)  # the test net sees the mirroring
    np.testing.assert_array_equal(net.predict(img, boxes, ["left", "l"]), left)
    np.testing.assert_array_equal(net.predict(img, boxes, "LEFT"), left)
    np.testing.assert_array_equal(net.predict(img, boxes, np.array([0, 0])), left)
    np.testing.assert_array_equal(net.predict(img, boxes, ["right", "R"]), right)
    with pytest.raises(ArgumentError, match=r"is_right\[1\]"):
        net.predict(img, boxes, ["left", "lft"])
    pipe = HandVisibilityPipeline(net, None)
    hands = pipe.predict_boxes(img, boxes, ["left", "right"])
    assert [h.is_right for h in hands] == [False, True]
    np.testing.assert_array_equal(hands[0].visibility, left[0])
    dets = [[Detection(b, s) for b, s in zip(boxes, ["l", "r"])]]
    assert [h.is_right for h in pipe.predict_detections([img], dets)[0]] == [False, True]
    d = Detection(boxes[0], True)
    d.is_right = "left"  # set after construction: still read, never "truthy"
    assert pipe.predict_detections([img], [[d]])[0][0].is_right is False
    with pytest.raises(ArgumentError, match=r"detections\[0\]\[0\].is_right"):
        d.is_right = "nope"
        pipe.predict_detections([img], [[d]])
    crop_l, _ = crop_module.crop_hand(img, boxes[0], "left")
    np.testing.assert_array_equal(crop_l, crop_module.crop_hand(img, boxes[0], False)[0])
    assert WholeImageDetector(is_right="left")(img)[0].is_right is False
    with pytest.raises(ArgumentError):
        crop_module.crop_hands(img, boxes, ["left", "maybe"])


def test_boxes_files_take_side_words_and_refuse_other_values(tmp_path):
    path = tmp_path / "b.json"
    path.write_text(json.dumps({"a.png": [{"box": BOX, "is_right": "Right"}, {"box": BOX, "is_right": "l"},
                                          {"box": BOX, "is_right": 0}]}))
    assert [d.is_right for d in BoxesFileDetector(path)(IMG, name="a.png")] == [True, False, False]
    for bad in ("lft", 2, None, [True]):
        path.write_text(json.dumps({"a.png": [{"box": BOX, "is_right": bad}]}))
        with pytest.raises(AnnotationError) as exc:
            BoxesFileDetector(path)
        one_line(exc.value, "b.json", "a.png[0].is_right")


def test_the_one_pass_tracker_reads_sides_the_same_way():
    from handvis.integrations.mediapipe import OnePassTracker

    tracker = OnePassTracker("lite")
    img, boxes, _ = scene(3, n_hands=1)
    left = tracker.predict(img, boxes, [False])
    assert tracker.predict(img, boxes, ["left"])[0].is_right is False
    np.testing.assert_array_equal(tracker.predict(img, boxes, "l")[0].visibility, left[0].visibility)
    with pytest.raises(ArgumentError, match="is_right"):
        tracker.predict(img, boxes, ["sinister"])


# ----------------------------------------------------------------------------- 5. bounded batches

def test_many_hands_go_through_in_bounded_batches_with_the_same_result(monkeypatch):
    net = tiny_net(presence=True)
    imgs, dets = [], []
    for seed in range(4):  # 4 images, 11 hands in all (batches of 3 span images)
        img, boxes, sides = scene(seed, n_hands=3 if seed != 2 else 2, size=(240, 480))
        imgs.append(img)
        dets.append([Detection(b, s, 0.9) for b, s in zip(boxes, sides)])
    n = sum(map(len, dets))
    big = HandVisibilityPipeline(net, None, batch_size=n).predict_detections(imgs, dets)

    sizes = []
    real = pipeline_module.crop_hands

    def counting_crop_hands(image, boxes, is_right, **kw):  # the real crop, counted
        sizes.append(len(boxes))
        return real(image, boxes, is_right, **kw)

    monkeypatch.setattr(pipeline_module, "crop_hands", counting_crop_hands)
    small = HandVisibilityPipeline(net, None, batch_size=3).predict_detections(imgs, dets)
    assert sum(sizes) == n and max(sizes) <= 3
    assert [len(h) for h in small] == [len(d) for d in dets]
    for hs, hb in zip(small, big):
        for a, b in zip(hs, hb):
            # one forward of 11 crops vs four of at most 3: equal up to the float rounding of the batch
            np.testing.assert_allclose(a.visibility, b.visibility, rtol=0, atol=1e-6)
            np.testing.assert_allclose(a.presence, b.presence, rtol=0, atol=1e-6)
            np.testing.assert_array_equal(a.box, b.box)
            assert a.is_right == b.is_right and a.score == b.score
    # bit for bit what cropping all 11 at once and running the same forward passes gave
    pipe3 = HandVisibilityPipeline(net, None, batch_size=3)
    all_crops = np.concatenate([real(img, np.stack([d.box for d in ds]), [d.is_right for d in ds])[0]
                                for img, ds in zip(imgs, dets)])
    vis, pres, _ = pipe3._run_crops(all_crops, landmarks=True)
    np.testing.assert_array_equal(np.stack([h.visibility for hs in small for h in hs]), vis)
    np.testing.assert_array_equal(np.stack([h.presence for hs in small for h in hs]), pres)
    # and per chunk of images, the crops held at once never exceed the batch
    sizes.clear()
    HandVisibilityPipeline(net, None, batch_size=2).predict_detections(imgs, dets)
    assert max(sizes) <= 2 and sum(sizes) == n


# ----------------------------------------------------------------------------- audit: absurd values

@pytest.mark.parametrize("kw, field", [
    ({"conf": 2}, "conf"), ({"conf": -0.1}, "conf"), ({"conf": float("nan")}, "conf"), ({"conf": "high"}, "conf"),
    ({"batch_size": -1}, "batch_size"), ({"batch_size": 0}, "batch_size"), ({"batch_size": "32"}, "batch_size"),
    ({"batch_size": 2.5}, "batch_size"), ({"batch_size": True}, "batch_size"),
    ({"device": "bogus"}, "device"), ({"device": "cuda:7"}, "device"), ({"dtype": "fp8"}, "dtype"),
    ({"dtype": 5}, "dtype"), ({"dtype": torch.int8}, "dtype"),
    ({"keypoints": "all"}, "keypoints"), ({"score_at": "there"}, "score_at"),
])
def test_pipeline_arguments_name_themselves(kw, field):
    with pytest.raises(ConfigError) as exc:
        HandVisibilityPipeline(tiny_net(), None, **kw)
    one_line(exc.value, field)
    assert exc.value.field == field


@pytest.mark.parametrize("args, kw, field", [
    ((5,), {}, "name_or_path"), ((None,), {}, "name_or_path"), ((["lite"],), {}, "name_or_path"),
    (("lite",), {"device": "gpu"}, "device"), (("lite",), {"dtype": "half-ish"}, "dtype"),
    (("lite",), {"trust_checkpoint": "yes"}, "trust_checkpoint"), (("lite",), {"head": 3}, "head"),
    (("lite",), {"backbone_kwargs": "small"}, "backbone_kwargs"),
])
def test_load_model_arguments_name_themselves(args, kw, field):
    with pytest.raises(ConfigError) as exc:
        handvis.load_model(*args, **kw)
    one_line(exc.value, field)
    assert exc.value.field == field


def test_thresholds_outside_zero_one_are_refused():
    from handvis.inference.pipeline import HandResult
    from handvis.integrations.mediapipe import MediaPipeVisibility

    h = HandResult(box=np.array(BOX), is_right=True, score=1.0, visibility=np.full(21, 0.7))
    for bad in (2, -1, "0.5", float("nan")):
        with pytest.raises(ArgumentError, match="threshold"):
            h.visible(bad)
        with pytest.raises(ArgumentError, match="threshold"):
            MediaPipeVisibility(tiny_net(), threshold=bad)
    for kw in ({"box_margin": -1}, {"num_threads": 0}, {"mirrored": "no"}):
        with pytest.raises(ArgumentError, match=next(iter(kw))):
            MediaPipeVisibility(tiny_net(), **kw)
    assert h.visible(0.5).all()


def test_video_tracker_and_metric_arguments_name_themselves(tmp_path):
    from handvis.inference.tracking import HandTracker
    from handvis.inference.video import process_video, read_frames
    from handvis.metrics import visibility_metrics

    for kw in ({"smoothing": "0.5"}, {"smoothing": 1.0}, {"max_age": -1}, {"hands_per_side": 0},
               {"iou_threshold": 2}):
        with pytest.raises(ArgumentError, match=next(iter(kw))):
            HandTracker(**kw)
    pipe = HandVisibilityPipeline(tiny_net(), None)
    for kw in ({"frame_skip": 0}, {"frame_skip": "2"}, {"max_frames": "10"}, {"max_frames": 0},
               {"smoothing": -0.1}, {"threshold": 2}, {"batch_frames": 0}, {"resume": "no"}):
        with pytest.raises(ArgumentError, match=next(iter(kw))):
            process_video(pipe, tmp_path / "none.mp4", tmp_path / "out", **kw)  # before the file is opened
        assert not (tmp_path / "out").exists()
    with pytest.raises(ArgumentError, match="frame_skip"):
        next(read_frames(tmp_path / "none.mp4", frame_skip=True))
    p = np.full((4, 21), 0.6)
    with pytest.raises(ArgumentError, match="threshold"):
        visibility_metrics(p, p > 0.5, threshold=2)


@pytest.mark.parametrize("call, field", [
    (lambda pipe: crop_module.crop_hand(IMG, BOX, True, size="256"), "size"),
    (lambda pipe: crop_module.crop_hand(IMG, BOX, True, size=0), "size"),
    (lambda pipe: crop_module.crop_hand(IMG, BOX, True, expand=-1), "expand"),
    (lambda pipe: crop_module.crop_hand(IMG, "1 2 3 4", True), "box"),
    (lambda pipe: handvis.visibility_metrics("a", "b"), "probs"),
    (lambda pipe: pipe.predict_crops("crops"), "crops"),
    (lambda pipe: pipe.predict_crops(np.zeros((1, 256, 256, 3), np.float32)), "crops"),  # 0..1 crops: black
    (lambda pipe: pipe.predict_batch("abc"), "image"),
    (lambda pipe: pipe.predict_batch(IMG), "images"),
    (lambda pipe: pipe.predict_batch([IMG], names=["a.png", "b.png"]), "names"),
    (lambda pipe: HandVisibilityPipeline(tiny_net(), lambda im, name=None: "hands")(IMG), "detector"),
    (lambda pipe: HandVisibilityPipeline(tiny_net(), "whole", keypoints=lambda im, d: 5)(IMG), "keypoints"),
    (lambda pipe: HandVisibilityPipeline(tiny_net(), "whole", keypoints=lambda im, d: [np.zeros(5)])(IMG),
     "keypoints"),
    (lambda pipe: pipeline_module.image_record("a.png", IMG, [], model="m", threshold=2), "threshold"),
])
def test_more_api_inputs_name_the_argument(call, field):
    pipe = HandVisibilityPipeline(tiny_net(), "whole")
    with pytest.raises(HandvisError) as exc:
        call(pipe)
    one_line(exc.value, field)
    assert exc.value.field == field or exc.value.field.startswith(field)
