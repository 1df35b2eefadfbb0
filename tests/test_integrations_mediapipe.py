"""handvis.integrations.mediapipe: filling MediaPipe Hands' landmark visibility/presence."""
from __future__ import annotations

import warnings
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from handvis.errors import ConfigError, ShapeError
from handvis.integrations import mediapipe as mpi
from handvis.models.net import ModelConfig, build_model
from handvis.inference.pipeline import HandVisibilityPipeline
from tests.helpers import tiny_net

pytestmark = pytest.mark.filterwarnings("ignore:SymbolDatabase.GetPrototype")  # protobuf 4.25 + mediapipe

W, H = 320, 240
MARGIN = 0.12


@pytest.fixture(scope="module")
def net():
    return tiny_net(presence=True)


@pytest.fixture(scope="module")
def image():
    rng = np.random.default_rng(0)
    img = cv2.resize(rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), (W, H), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(img)


def hand_points(cx: float, cy: float, size: float, rng_seed: int = 1) -> np.ndarray:
    """(21, 2) pixel landmarks spread over a size x size square around (cx, cy)."""
    rng = np.random.default_rng(rng_seed)
    pts = rng.uniform(-0.5, 0.5, (21, 2)) * size
    pts[0], pts[12] = (-size / 2, -size / 2), (size / 2, size / 2)  # fixes the extent
    return pts + (cx, cy)


# --- plain stand-ins with the two APIs' attributes -------------------------------------------

def lm(x, y, z=0.0):
    return SimpleNamespace(x=x, y=y, z=z, visibility=0.0, presence=0.0)


def legacy_results(hands: list[tuple[np.ndarray, str]]):
    """mp.solutions.hands.Hands().process() shape: multi_hand_landmarks / multi_handedness."""
    if not hands:
        return SimpleNamespace(multi_hand_landmarks=None, multi_handedness=None)
    return SimpleNamespace(
        multi_hand_landmarks=[SimpleNamespace(landmark=[lm(px / W, py / H) for px, py in pts]) for pts, _ in hands],
        multi_handedness=[SimpleNamespace(classification=[SimpleNamespace(label=lab, score=0.9, index=0)])
                          for _, lab in hands])


def tasks_results(hands: list[tuple[np.ndarray, str]]):
    """Tasks HandLandmarkerResult shape: hand_landmarks / handedness (lists of lists)."""
    return SimpleNamespace(hand_landmarks=[[lm(px / W, py / H) for px, py in pts] for pts, _ in hands],
                           handedness=[[SimpleNamespace(category_name=lab, score=0.9, index=0)] for _, lab in hands],
                           hand_world_landmarks=[])


def landmark_box(pts: np.ndarray) -> np.ndarray:
    lo, hi = pts.min(0), pts.max(0)
    pad = MARGIN * (hi - lo).max()
    return np.concatenate([lo - pad, hi + pad])


def filled(results_hand_landmarks):
    return (np.array([p.visibility for p in results_hand_landmarks]),
            np.array([p.presence for p in results_hand_landmarks]))


# --- the add-on logic ---------------------------------------------------------------------

def test_legacy_fill_equals_pipeline_for_the_landmark_box(net, image):
    pts = hand_points(150, 120, 90)
    res = legacy_results([(pts, "Left")])  # selfie labels: "Left" looks like a right hand
    out, hands = mpi.MediaPipeVisibility(net)(image, res, return_hands=True)
    assert out is res
    vis, pres = filled(res.multi_hand_landmarks[0].landmark)
    assert vis.shape == (21,) and np.all((vis >= 0) & (vis <= 1)) and np.all((pres >= 0) & (pres <= 1))
    np.testing.assert_allclose(hands[0].box, landmark_box(pts), atol=1e-4)  # px from normalised coords
    assert hands[0].is_right is True
    ref = HandVisibilityPipeline(net).predict_boxes(image, landmark_box(pts)[None], [True])[0]
    np.testing.assert_allclose(vis, ref.visibility, atol=1e-6)   # float32 field
    np.testing.assert_allclose(pres, ref.presence, atol=1e-6)
    np.testing.assert_allclose(vis, net.predict(image, landmark_box(pts)[None], [True])[0], atol=1e-6)
    # the side matters, so the equality above is not vacuous
    other = net.predict(image, landmark_box(pts)[None], [False])[0]
    assert np.abs(other - vis).max() > 1e-4
    np.testing.assert_allclose(hands[0].keypoints, pts, atol=1e-4)
    assert hands[0].extra["visible"].tolist() == (hands[0].visibility >= 0.5).tolist()


def test_tasks_form_reads_labels_as_seen_in_the_image(net, image):
    pts = hand_points(150, 120, 90)
    legacy = legacy_results([(pts, "Left")])
    tasks = tasks_results([(pts, "Right")])  # the Tasks API names the same frame's hand the other way
    addon = mpi.MediaPipeVisibility(net)
    _, lh = addon(image, legacy, return_hands=True)
    _, th = addon(image, tasks, return_hands=True)
    assert lh[0].is_right is th[0].is_right is True
    np.testing.assert_allclose(filled(tasks.hand_landmarks[0])[0], filled(legacy.multi_hand_landmarks[0].landmark)[0])
    # overriding the convention flips the side and so the crop
    _, flipped = mpi.MediaPipeVisibility(net, labels="selfie")(image, tasks_results([(pts, "Right")]),
                                                                return_hands=True)
    assert flipped[0].is_right is False
    np.testing.assert_allclose(flipped[0].visibility, net.predict(image, landmark_box(pts)[None], [False])[0],
                               atol=1e-6)


def test_box_follows_landmarks(net, image):
    addon = mpi.MediaPipeVisibility(net)
    a, b = hand_points(100, 100, 60), hand_points(220, 140, 110)
    _, ha = addon(image, legacy_results([(a, "Right")]), return_hands=True)
    _, hb = addon(image, legacy_results([(b, "Right")]), return_hands=True)
    np.testing.assert_allclose(ha[0].box, landmark_box(a), atol=1e-4)
    np.testing.assert_allclose(hb[0].box, landmark_box(b), atol=1e-4)
    np.testing.assert_allclose(hb[0].visibility, net.predict(image, landmark_box(b)[None], [False])[0], atol=1e-6)


def test_mirrored_changes_only_the_person_side(net, image):
    pts = hand_points(150, 120, 90)
    _, plain = mpi.MediaPipeVisibility(net)(image, legacy_results([(pts, "Right")]), return_hands=True)
    _, selfie = mpi.MediaPipeVisibility(net, mirrored=True)(image, legacy_results([(pts, "Right")]),
                                                            return_hands=True)
    assert plain[0].is_right is selfie[0].is_right is False  # looks like a left hand in the image given
    assert plain[0].extra["person_is_right"] is False and selfie[0].extra["person_is_right"] is True
    np.testing.assert_array_equal(plain[0].visibility, selfie[0].visibility)


def test_two_hands_one_forward_equal_two_calls(net, image, monkeypatch):
    a, b = hand_points(90, 110, 70, 2), hand_points(230, 120, 80, 3)
    addon = mpi.MediaPipeVisibility(net)
    calls = []
    orig = addon.net.forward_outputs
    monkeypatch.setattr(addon.net, "forward_outputs", lambda x: calls.append(len(x)) or orig(x))
    both = legacy_results([(a, "Left"), (b, "Right")])
    _, hands = addon(image, both, return_hands=True)
    assert calls == [2]  # one batched forward for the frame
    for k, (pts, lab) in enumerate([(a, "Left"), (b, "Right")]):
        single = legacy_results([(pts, lab)])
        addon(image, single)
        np.testing.assert_allclose(filled(both.multi_hand_landmarks[k].landmark)[0],
                                   filled(single.multi_hand_landmarks[0].landmark)[0], atol=1e-5)
    assert [h.is_right for h in hands] == [True, False]


def test_no_hands_leaves_results_unchanged(net, image):
    res = legacy_results([])
    out, hands = mpi.MediaPipeVisibility(net)(image, res, return_hands=True)
    assert out is res and hands == [] and res.multi_hand_landmarks is None
    empty_tasks = tasks_results([])
    assert mpi.MediaPipeVisibility(net)(image, empty_tasks).hand_landmarks == []


def test_malformed_results_raise_clear_errors(net, image):
    addon = mpi.MediaPipeVisibility(net)
    pts = hand_points(150, 120, 90)
    with pytest.raises(ConfigError, match="results.*MediaPipe hand results"):
        addon(image, {"landmarks": []})
    short = legacy_results([(pts[:20], "Left")])
    with pytest.raises(ShapeError, match=r"multi_hand_landmarks\[0\].*21 landmarks"):
        addon(image, short)
    missing = legacy_results([(pts, "Left")])
    missing.multi_handedness = []
    with pytest.raises(ConfigError, match="multi_handedness"):
        addon(image, missing)
    with pytest.raises(ConfigError, match="'Left' or 'Right'"):
        addon(image, tasks_results([(pts, "Up")]))
    nan = legacy_results([(pts, "Left")])
    nan.multi_hand_landmarks[0].landmark[3].x = float("nan")
    with pytest.raises(ConfigError, match="finite"):
        addon(image, nan)
    with pytest.raises(ConfigError, match="uint8"):
        addon(image.astype(np.float32), legacy_results([(pts, "Left")]))
    with pytest.raises(ConfigError, match="labels"):
        mpi.MediaPipeVisibility(net, labels="mirror")


def test_hand_outside_the_frame_gets_zeros(net, image):
    res = legacy_results([(hand_points(-400, -300, 50), "Left"), (hand_points(150, 120, 90), "Left")])
    with pytest.warns(UserWarning, match="outside the image"):
        _, hands = mpi.MediaPipeVisibility(net)(image, res, return_hands=True)
    vis0, pres0 = filled(res.multi_hand_landmarks[0].landmark)
    assert not vis0.any() and not pres0.any()
    assert filled(res.multi_hand_landmarks[1].landmark)[0].min() > 0 and len(hands) == 2


def test_model_without_presence_leaves_presence(image):
    res = legacy_results([(hand_points(150, 120, 90), "Left")])
    for p in res.multi_hand_landmarks[0].landmark:
        p.presence = 0.25
    addon = mpi.MediaPipeVisibility(tiny_net(presence=False))
    _, hands = addon(image, res, return_hands=True)
    assert addon.has_presence is False and hands[0].presence is None
    vis, pres = filled(res.multi_hand_landmarks[0].landmark)
    assert np.all(pres == 0.25) and vis.min() > 0


def test_add_visibility_loads_a_named_model_once(net, image, tmp_path):
    folder = net.save_pretrained(tmp_path / "m", include_backbone=True)
    res = legacy_results([(hand_points(150, 120, 90), "Left")])
    mpi._default_instance.cache_clear()
    mpi.add_visibility(image, res, model=str(folder))
    out, hands = mpi.add_visibility(image, res, model=str(folder), threshold=0.9, return_hands=True)
    assert mpi._default_instance.cache_info().misses == 1 and out is res
    ref = net.predict(image, hands[0].box[None], [True])[0]
    np.testing.assert_allclose(filled(res.multi_hand_landmarks[0].landmark)[0], ref, atol=1e-6)
    assert hands[0].extra["visible"].tolist() == (ref >= 0.9).tolist()
    with pytest.raises(ConfigError, match="model"):
        mpi.add_visibility(image, res, model=3)


# --- the real MediaPipe classes -----------------------------------------------------------

def test_real_protobuf_and_tasks_containers(net, image):
    pytest.importorskip("mediapipe")
    from mediapipe.framework.formats import classification_pb2, landmark_pb2
    from mediapipe.tasks.python.components.containers import category, landmark
    from mediapipe.tasks.python.vision.hand_landmarker import HandLandmarkerResult

    pts = hand_points(150, 120, 90)
    nll = landmark_pb2.NormalizedLandmarkList()
    for px, py in pts:
        nll.landmark.add(x=px / W, y=py / H, z=0.0)
    cl = classification_pb2.ClassificationList()
    cl.classification.add(index=0, score=0.95, label="Left")
    legacy = SimpleNamespace(multi_hand_landmarks=[nll], multi_handedness=[cl])
    tasks = HandLandmarkerResult(
        handedness=[[category.Category(index=1, score=0.95, display_name="Right", category_name="Right")]],
        hand_landmarks=[[landmark.NormalizedLandmark(x=px / W, y=py / H, z=0.0) for px, py in pts]],
        hand_world_landmarks=[[]])
    addon = mpi.MediaPipeVisibility(net)
    addon(image, legacy)
    addon(image, tasks)
    ref = HandVisibilityPipeline(net).predict_boxes(image, landmark_box(pts)[None], [True])[0]
    for lms in (nll.landmark, tasks.hand_landmarks[0]):
        vis, pres = filled(lms)
        np.testing.assert_allclose(vis, ref.visibility, atol=1e-6)
        np.testing.assert_allclose(pres, ref.presence, atol=1e-6)


def cartoon_hand(width: int = 640, height: int = 480) -> np.ndarray:
    """A palm ellipse and five thick finger strokes: MediaPipe (complexity 1) finds it as a hand."""
    img = np.full((height, width, 3), 200, np.uint8)
    cx, cy, skin = width // 2, int(height * 0.62), (200, 160, 130)
    cv2.ellipse(img, (cx, cy), (60, 70), 0, 0, 360, skin, -1)
    for (bx, by), (tx, ty) in zip([(-45, 10), (-35, -50), (-5, -60), (25, -55), (50, -40)],
                                  [(-110, -40), (-50, -150), (0, -170), (45, -150), (85, -110)]):
        cv2.line(img, (cx + bx, cy + by), (cx + tx, cy + ty), skin, 24)
    return img


@pytest.fixture(scope="module")
def mp_hands():
    from handvis.detectors import mediapipe_hands as hands_mod  # our own module: an ImportError is a failure

    if not hands_mod.mediapipe_available():
        pytest.skip("mediapipe.solutions is not installed")
    import mediapipe as mp

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        hands = mp.solutions.hands.Hands(static_image_mode=True, max_num_hands=2, model_complexity=1,
                                         min_detection_confidence=0.3)
    yield hands
    hands.close()


def test_real_mediapipe_end_to_end(mp_hands, net):
    frame = cartoon_hand()
    res = mp_hands.process(frame)
    assert res.multi_hand_landmarks, "MediaPipe should find the cartoon hand"
    assert all(p.visibility == 0.0 for p in res.multi_hand_landmarks[0].landmark)  # what MediaPipe gives
    _, hands = mpi.add_visibility(frame, res, model=net, return_hands=True)
    vis, pres = filled(res.multi_hand_landmarks[0].landmark)
    assert np.all((vis > 0) & (vis < 1)) and np.all((pres > 0) & (pres < 1))
    label = res.multi_handedness[0].classification[0].label
    assert hands[0].is_right is (label == "Left")
    ref = net.predict(frame, hands[0].box[None], [hands[0].is_right])[0]
    np.testing.assert_allclose(vis, ref, atol=1e-6)


# --- one pass: landmarks and visibility from the ported network ------------------------------

@pytest.fixture(scope="module")
def mp_net():
    torch.manual_seed(0)
    return build_model(ModelConfig(backbone="mediapipe_hand", presence=True)).eval()


def test_one_pass_tracker_needs_the_mediapipe_backbone(net):
    with pytest.raises(ConfigError, match="mediapipe_hand"):
        mpi.OnePassTracker(net)


def test_one_pass_visibility_equals_the_two_pass_model(mp_net):
    frame = cartoon_hand(320, 240)
    box = np.array([100.0, 40.0, 220.0, 200.0])
    tracker = mpi.OnePassTracker(mp_net)
    h = tracker.predict(frame, box[None], [False])[0]
    np.testing.assert_allclose(h.visibility, mp_net.predict(frame, box[None], [False])[0], atol=1e-5)
    assert h.keypoints.shape == (21, 2) and 0 <= h.extra["hand_flag"] <= 1


def test_one_pass_tracks_mediapipe_landmarks(mp_hands, mp_net):
    frame = cartoon_hand()
    calls = []

    def detect(img):
        calls.append(1)
        return mp_hands.process(img)

    tracker = mpi.OnePassTracker(mp_net, detect=detect)
    first = tracker(frame)
    second = tracker(frame)
    assert len(calls) == 1 and len(first) == len(second) == 1  # MediaPipe only to start the track
    ref = mp_hands.process(frame).multi_hand_landmarks[0].landmark
    mp_px = np.array([[p.x * 640, p.y * 480] for p in ref])
    size = (mp_px.max(0) - mp_px.min(0)).max()
    err = np.linalg.norm(second[0].keypoints - mp_px, axis=1).mean()
    assert err < 0.1 * size, f"one-pass landmarks {err:.1f} px from MediaPipe's (hand {size:.0f} px)"


def test_forward_thread_count_is_restored(net, image):
    before = torch.get_num_threads()
    seen = []
    addon = mpi.MediaPipeVisibility(net, num_threads=1)
    orig = addon.net.forward_outputs
    addon.net.forward_outputs = lambda x: seen.append(torch.get_num_threads()) or orig(x)
    try:
        addon(image, legacy_results([(hand_points(150, 120, 90), "Left")]))
    finally:
        del addon.net.forward_outputs
    assert seen == [1] and torch.get_num_threads() == before


def test_hand_partly_outside_and_results_from_another_image_size(net, image):
    """Landmarks past the border still get a box and values; normalised landmarks from a frame of
    another size are placed by the size of the image given, and a non-image is a clear error."""
    pts = hand_points(W - 10, H / 2, 90)                      # about half the hand is off the right edge
    res = legacy_results([(pts, "Left")])
    _, hands = mpi.MediaPipeVisibility(net)(image, res, return_hands=True)
    vis, pres = filled(res.multi_hand_landmarks[0].landmark)
    assert hands[0].box[2] > W and np.all((vis > 0) & (vis < 1)) and np.all((pres > 0) & (pres < 1))
    small = np.ascontiguousarray(image[: H // 2, : W // 2])   # the same normalised results on a smaller image
    _, hands_small = mpi.MediaPipeVisibility(net)(small, legacy_results([(hand_points(150, 120, 90), "Left")]),
                                                  return_hands=True)
    np.testing.assert_allclose(hands_small[0].box, landmark_box(hand_points(150, 120, 90)) / 2, atol=1e-3)
    with pytest.raises((ConfigError, ShapeError)):
        mpi.MediaPipeVisibility(net)(image[..., 0], res)
