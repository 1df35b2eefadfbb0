"""The body-guided hand detector: hands around MediaPipe Pose's wrists, on real footage and photos."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handvis.detectors import BodyGuidedHandsDetector, default_detector_kind, mediapipe_available, make_detector
from handvis.detectors.body_guided import (BODY_ELBOW, BODY_HAND_POINTS, BODY_WRIST, body_side, dedupe_hands,
                                          wrist_crop)

DEMO = Path("/work/shared/data/pose2sim-demo")
FREIHAND = Path("/work/shared/data/real-hands/images/freihand")
needs_mediapipe = pytest.mark.skipif(not mediapipe_available(), reason="mediapipe (handvis[mediapipe]) not installed")


def _body(wrists=((300.0, 500.0), (700.0, 500.0))) -> np.ndarray:
    """A standing person's 33 body points: head at y 100, feet at y 1800, the given wrists."""
    body = np.column_stack([np.full(33, 500.0), np.linspace(100, 1800, 33)])
    for side, xy in zip(("left", "right"), wrists):
        body[BODY_WRIST[side]] = xy
    return body


def _hand_at(x: float, y: float, size: float = 50.0) -> np.ndarray:
    """(21, 2) keypoints of a hand of ``size`` px whose wrist is at (x, y)."""
    return np.array([x, y]) + np.random.default_rng(0).uniform(0, size, (21, 2)) * [1, -1]


def test_whole_frame_hands_next_to_the_wrist_crops_only_off_the_person_or_at_a_wrist():
    det = object.__new__(BodyGuidedHandsDetector)  # the rule alone, without MediaPipe
    det.body = _body()
    assert not det._off_person_or_at_wrist(_hand_at(520, 1750))   # a foot of this person: dropped
    assert not det._off_person_or_at_wrist(_hand_at(480, 1000))   # a knee: dropped
    assert det._off_person_or_at_wrist(_hand_at(310, 520))        # at the left wrist: kept
    assert det._off_person_or_at_wrist(_hand_at(2000, 900))       # another person's hand: kept
    det.body = _body(wrists=((np.nan, np.nan), (np.nan, np.nan)))
    assert not det._off_person_or_at_wrist(_hand_at(480, 1000))   # no wrists, on the body: dropped


def test_wrist_crop_and_dedupe():
    body = _body()
    box = wrist_crop(body, "left", (1920, 1080), min_side=96)
    assert box is not None and box[0] < 300 < box[2] and box[1] < 500 < box[3]
    assert box[2] - box[0] == pytest.approx(box[3] - box[1])
    away = _body()
    away[[BODY_WRIST["left"], BODY_ELBOW["left"], *BODY_HAND_POINTS["left"]]] = [[-900, 500], [-700, 500], [-950, 500],
                                                                                 [-960, 510], [-940, 490]]
    assert wrist_crop(away, "left", (1920, 1080), 96) is None       # an arm off the frame: no crop
    a = _hand_at(100, 100)
    kept = dedupe_hands([(a, 0.5, True), (a + 1.0, 0.9, False), (a + 300.0, 0.2, True)])
    assert [s for _, s, _ in kept] == [0.9, 0.2]                   # the same hand found twice: the better one


def test_the_same_hand_read_with_the_other_chirality_is_one_hand():
    from handvis.synth import samples as synthetic

    kp = synthetic.render_hand_sample(np.random.default_rng(2), size=224).keypoints_2d
    swapped = kp[[0, 17, 18, 19, 20, 13, 14, 15, 16, 9, 10, 11, 12, 5, 6, 7, 8, 1, 2, 3, 4]]  # thumb <-> pinky
    size = float(np.ptp(kp, axis=0).max())
    assert np.median(np.linalg.norm(swapped - kp, axis=1)) > 0.25 * size  # joint for joint it is another hand
    assert [s for _, s, _ in dedupe_hands([(kp, 0.9, True), (swapped + 2.0, 0.7, False)])] == [0.9]
    beside = kp + [0.9 * size, 0.0]                                # another hand next to it
    assert len(dedupe_hands([(kp, 0.9, True), (beside, 0.8, False)])) == 2


@needs_mediapipe
def test_body_is_the_default_detector_when_mediapipe_is_installed():
    assert default_detector_kind() == "body" and default_detector_kind("b.json") == "boxes"


@needs_mediapipe
@pytest.mark.skipif(not (DEMO / "cam02.mp4").is_file(), reason="pose2sim-demo footage not in /work/shared/data")
def test_small_hands_of_full_body_footage_are_found_at_the_wrists():
    """Real 1080x1920 footage: the whole-frame detector finds a foot there, the body-guided one the hands."""
    from handvis.inference.video import read_frames

    frames = [f for _, f in read_frames(DEMO / "cam02.mp4", max_frames=21)]
    body_det, whole_det = make_detector("body"), make_detector("mediapipe")
    for frame in (frames[0], frames[20]):                              # both hands in view
        hands = body_det(frame)
        wrists = body_det.body[[BODY_WRIST["left"], BODY_WRIST["right"]]]
        assert np.isfinite(wrists).all() and len(hands) == 2
        for h in hands:
            assert h.keypoints.shape == (21, 2) and h.extra["source"] == "mediapipe_body"
            assert np.linalg.norm(wrists - h.keypoints[0], axis=1).min() < 60     # a hand at a body wrist
        # the premise: MediaPipe Hands on the whole frame finds no hand here, only something far from both wrists
        whole = [np.linalg.norm(wrists - d.keypoints[0], axis=1).min() for d in whole_det(frame)]
        assert whole and min(whole) > 150
    body_det.close()


@needs_mediapipe
@pytest.mark.skipif(not FREIHAND.is_dir(), reason="real-hands images not in /work/shared/data")
def test_a_close_up_hand_without_a_person_is_found_on_the_whole_image():
    import cv2

    image = cv2.cvtColor(cv2.imread(str(sorted(FREIHAND.glob("*.jpg"))[1])), cv2.COLOR_BGR2RGB)
    image = cv2.resize(image, (448, 448), interpolation=cv2.INTER_CUBIC)
    det = BodyGuidedHandsDetector()
    hands = det(image)
    assert not np.isfinite(det.body).any() and len(hands) >= 1
    assert (hands[0].keypoints >= 0).all() and (hands[0].keypoints <= 448).all()


@needs_mediapipe
def test_tiny_and_empty_images_give_no_hands_not_an_error():
    det = BodyGuidedHandsDetector()
    for shape in [(1, 1, 3), (2, 3, 3), (64, 2000, 3)]:
        assert det(np.zeros(shape, np.uint8)) == []


def test_a_hand_at_a_body_wrist_takes_that_wrists_side():
    def hand(x, y):  # a 50 px hand whose wrist keypoint is at (x, y)
        kp = _hand_at(x, y)
        kp[0] = (x, y)
        return kp

    body = _body()                                        # left wrist (300, 500), right (700, 500)
    assert body_side(hand(305, 498), body) is False
    assert body_side(hand(696, 503), body) is True
    assert body_side(hand(340, 500), body) is None         # 40 px off: at neither wrist, its look decides
    together = _body(((490.0, 500.0), (510.0, 500.0)))
    assert body_side(hand(500, 500), together) is None    # both wrists as near: ambiguous
    assert body_side(hand(305, 498), np.full((33, 2), np.nan)) is None


@needs_mediapipe
@pytest.mark.skipif(not (DEMO / "cam01.mp4").is_file(), reason="pose2sim-demo footage not in /work/shared/data")
def test_sides_of_real_hands_seen_from_the_back_come_from_the_body():
    """cam01 of pose2sim-demo sees the person's hands from the back, where MediaPipe Hands'
    handedness flips; the detector's side is the body wrist's the hand is at."""
    from handvis.inference.video import read_frames

    det = make_detector("body", video=True)
    flipped = at_wrist = 0
    for k, frame in read_frames(DEMO / "cam01.mp4", max_frames=28):
        hands = det(frame)  # (every frame: video mode tracks)
        if k < 16:
            continue
        for h in hands:
            side = body_side(h.keypoints, det.body)
            if side is None:
                assert h.extra["side_from"] == "mediapipe"
                continue
            at_wrist += 1
            assert h.extra["side_from"] == "body" and h.is_right == side
            flipped += h.extra["looks_right"] != side
    det.close()
    assert at_wrist >= 8 and flipped >= 3  # the premise: the look alone gets some of these wrong
