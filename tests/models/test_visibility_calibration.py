"""The visibility calibration: fitted as documented, stored with a model, applied on every path to a probability."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import handvis
from handvis.errors import CheckpointError
from handvis.inference.pipeline import HandVisibilityPipeline
from handvis.models.net import load_folder
from handvis.models.visibility_calibration import (CONFIG_KEY, VisibilityCalibration, cross_validated, fit_bias)
from tests.helpers import tiny_net

logit = lambda p: np.log(p / (1 - p))  # noqa: E731


def test_fit_bias_matches_the_rate_and_the_prior_correction():
    """Logits all 0 (p = 0.5) on joints 80 % visible: the maximum-likelihood bias makes every p 0.8,
    log(0.8 / 0.2); masked joints count nowhere."""
    t = np.zeros((10, 21))
    t[:8] = 1
    mask = np.ones_like(t)
    mask[0] = 0                      # one visible hand masked out: 7 of 9 visible
    assert fit_bias(np.zeros_like(t), t, mask) == pytest.approx(np.log(7 / 2), abs=1e-9)
    # With informative logits the optimum puts the mean probability on the visible rate.
    rng = np.random.default_rng(0)
    z = rng.normal(0, 2, (50, 21))
    y = (rng.random(z.shape) < 1 / (1 + np.exp(-(z + 1.3)))).astype(float)
    b = fit_bias(z, y, None)
    assert np.mean(1 / (1 + np.exp(-(z + b)))) == pytest.approx(y.mean(), abs=1e-9)
    assert b == pytest.approx(1.3, abs=0.2)
    with pytest.raises(ValueError):
        fit_bias(z, np.ones_like(z))


def test_leave_one_hand_out_scores_each_hand_with_the_others_bias():
    rng = np.random.default_rng(1)
    z, t, m = rng.normal(0, 1, (6, 21)), (rng.random((6, 21)) < 0.7).astype(float), np.ones((6, 21))
    out, biases = cross_validated(z, t, m)
    for i in range(6):
        rest = np.arange(6) != i
        assert biases[i] == pytest.approx(fit_bias(z[rest], t[rest], m[rest]))
        np.testing.assert_allclose(out[i], z[i] + biases[i])


def test_calibration_values_are_checked():
    with pytest.raises(ValueError):
        VisibilityCalibration(bias=float("nan"))
    with pytest.raises(ValueError):
        VisibilityCalibration(scale=0.0)
    assert VisibilityCalibration.from_config({}) is None
    with pytest.raises(CheckpointError, match=CONFIG_KEY):
        VisibilityCalibration.from_config({CONFIG_KEY: {"bias": "high"}})
    with pytest.raises(CheckpointError, match=CONFIG_KEY):
        VisibilityCalibration.from_config({CONFIG_KEY: {"offset": 1.0}})
    cal = VisibilityCalibration(bias=0.5, scale=2.0)
    np.testing.assert_allclose(cal.apply(torch.tensor([[0.0, 1.0]])).numpy(), [[0.5, 2.5]])


def test_a_saved_model_keeps_its_calibration_and_applies_it_to_visible_only(tmp_path):
    net = tiny_net(presence=True)
    x = torch.randint(0, 255, (2, 3, 256, 256), dtype=torch.uint8)
    raw = net.forward_outputs(x)
    net.calibration = VisibilityCalibration(bias=1.25, fitted={"data": "x"})
    net.save_pretrained(tmp_path / "m", include_backbone=True)
    assert json.loads((tmp_path / "m" / "config.json").read_text())[CONFIG_KEY]["bias"] == 1.25
    back = load_folder(tmp_path / "m").eval()
    assert back.calibration == net.calibration and back.calibration.fitted == {"data": "x"}
    out = back.forward_outputs(x)
    torch.testing.assert_close(out["visible"], raw["visible"] + 1.25)
    torch.testing.assert_close(out["presence"], raw["presence"])


@pytest.fixture(scope="module")
def lite_pair():
    cal = handvis.load_model("lite")
    raw = handvis.load_model("lite")
    raw.calibration = None
    return cal, raw


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """A rendered hand (handvis synth, seed 0, image 2) as an image and a box on it."""
    from handvis.synth.writer import write_hint_sample

    root = tmp_path_factory.mktemp("render")
    write_hint_sample(root, 0, 2, val_frac=0.0, test_frac=0.0)
    (jpg,) = list(root.rglob("*.jpg"))
    import cv2

    img = cv2.cvtColor(cv2.imread(str(jpg)), cv2.COLOR_BGR2RGB)
    c, s = img.shape[1] / 2, img.shape[1] / 2.5
    return img, np.array([[c - s, c - s, c + s, c + s]])


def _raw_and_vote(raw, img, box, kp):
    """The head's own logits and the ray cast's vote of one hand read at keypoints kp (1, 21, 2) image px."""
    from handvis import crop as C

    crops, (win,) = C.crop_hands(img, box, np.array([True]))
    at = torch.as_tensor(C.image_to_crop(kp[0], win)[None], dtype=torch.float32)
    with torch.no_grad():
        feats, _ = raw.backbone.features_and_landmarks(C.to_tensor(crops), landmarks=at)
        return raw.head_outputs(feats)["visible"][0].double().numpy(), raw.backbone.geometry_vote(feats)[0].double().numpy()


def test_lite_ships_its_calibration_and_predict_applies_it(lite_pair, rendered):
    """lite's calibration is one bias: every logit moves by it, at its own landmarks and at given
    keypoints alike (the same points read either way give the same answer)."""
    cal, raw = lite_pair
    c = cal.calibration
    assert c is not None and c.bias > 0 and c.scale == 1.0 and c.geometry_weight == 0.0 == c.geometry_bias
    img, box = rendered
    kp = np.linspace(box[0, :2] + 20, box[0, 2:] - 20, 21)[None]
    for keypoints in (None, kp):
        p_cal = cal.predict(img, box, [True], keypoints=keypoints).astype(np.float64)
        p_raw = raw.predict(img, box, [True], keypoints=keypoints).astype(np.float64)
        ok = (p_raw > 1e-4) & (p_raw < 1 - 1e-4) & (p_cal < 1 - 1e-4)
        assert ok.sum() > 5
        np.testing.assert_allclose(logit(p_cal[ok]) - logit(p_raw[ok]), c.bias, atol=2e-3)


def test_the_keypoint_term_applies_to_hands_read_at_given_keypoints_only(rendered):
    """A calibration with the ray cast's vote (tools/fit_visibility_calibration.py --geometry): at given
    keypoints the logit gets bias + weight * vote + second bias; at the network's own landmarks, and for
    a hand whose keypoints have a NaN, the bias alone."""
    net = handvis.load_model("lite")
    net.calibration = None
    img, box = rendered
    kp = np.linspace(box[0, :2] + 20, box[0, 2:] - 20, 21)[None]
    z, vote = _raw_and_vote(net, img, box, kp)
    own = net.predict(img, box, [True]).astype(np.float64)
    c = VisibilityCalibration(bias=1.5, geometry_weight=0.2, geometry_bias=-0.8)
    net.calibration = c
    assert np.ptp(vote) > 1                                                # the vote differs between joints
    want = 1 / (1 + np.exp(-(z + c.bias + c.geometry_weight * vote + c.geometry_bias)))
    np.testing.assert_allclose(net.predict(img, box, [True], keypoints=kp)[0], want, atol=1e-5)
    shifted = 1 / (1 + np.exp(-(logit(np.clip(own, 1e-7, 1 - 1e-7)) + c.bias)))
    np.testing.assert_allclose(net.predict(img, box, [True]), shifted, atol=1e-4)
    nan_kp = kp.copy()
    nan_kp[0, 3] = np.nan
    np.testing.assert_allclose(net.predict(img, box, [True], keypoints=nan_kp), net.predict(img, box, [True]),
                               atol=1e-6)


def test_the_pipeline_and_its_visible_flags_use_the_calibrated_probabilities(lite_pair, rendered):
    from handvis.detectors.base import Detection

    cal, raw = lite_pair
    img, box = rendered
    hand = HandVisibilityPipeline(model=cal).predict_boxes(img, box, [True])[0]
    np.testing.assert_allclose(hand.visibility, cal.predict(img, box, [True])[0], atol=1e-6)
    raw_hand = HandVisibilityPipeline(model=raw).predict_boxes(img, box, [True])[0]
    assert (hand.visibility > raw_hand.visibility).all()
    assert hand.to_dict()["visible"] == [bool(v >= 0.5) for v in hand.visibility]
    assert hand.visible().sum() > raw_hand.visible().sum()        # some joints cross 0.5 on the way up
    # A detector's keypoints: the pipeline reads the joints there, with the keypoint term.
    kp = np.linspace(box[0, :2] + 20, box[0, 2:] - 20, 21)
    det = Detection(box[0].copy(), True, 1.0, kp)
    at = HandVisibilityPipeline(model=cal).predict_detections([img], [[det]])[0][0]
    np.testing.assert_allclose(at.visibility, cal.predict(img, box, [True], keypoints=kp[None])[0], atol=1e-6)
    assert np.abs(at.visibility - hand.visibility).max() > 0.01


def test_geometry_vote_reads_the_margins_and_applies_where_keypoints_were_given():
    from handvis.models.joint_tokens import TAP_CHANNELS, geometry_vote, token_channels

    tokens = torch.zeros(2, token_channels(), 21, 1)
    tokens[:, TAP_CHANNELS] = -1.0                 # capsule margin: nothing covers the joint
    tokens[:, TAP_CHANNELS + 2] = -3.0             # palm margin
    tokens[0, TAP_CHANNELS, 4] = 0.25              # joint 4 of hand 0 lies 0.25 hand scales behind a finger
    vote = geometry_vote(tokens)
    assert vote[0, 4] == pytest.approx(-2.0) and vote[0, 0] == pytest.approx(8.0) and vote[1, 4] == pytest.approx(8.0)
    cal = VisibilityCalibration(bias=1.0, geometry_weight=0.5, geometry_bias=-2.0)
    out = cal.at_keypoints(torch.zeros(2, 21), vote, torch.tensor([True, False]))
    assert out[0, 4] == pytest.approx(-3.0) and out[0, 0] == pytest.approx(2.0) and (out[1] == 0).all()
    assert VisibilityCalibration.from_config({CONFIG_KEY: cal.to_dict()}) == cal
