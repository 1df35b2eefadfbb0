"""The second look for missed hands: MediaPipe's hand crop from landmarks, painting hands out, and
which new hands are kept (detectors/second_look.py)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from handvis.detectors.body_guided import _same_hand
from handvis.detectors.second_look import hand_roi, paint_out, roi_crop, roi_to_image, second_look

READABLE = Path("/work/shared/data/real-hands/readable.jsonl")


def _upright_hand(wrist=(100.0, 200.0), size=80.0) -> np.ndarray:
    """(21, 2) px: a hand pointing up (fingers to smaller y), wrist at ``wrist``, ``size`` px long."""
    x = np.array([0, -.30, -.40, -.45, -.50, -.20, -.20, -.20, -.20, 0, 0, 0, 0, .20, .20, .20, .20, .35, .35, .35, .35])
    y = np.array([0, .15, .30, .45, .55, .45, .65, .80, .95, .45, .65, .85, 1.0, .45, .65, .80, .95, .40, .55, .65, .75])
    return np.asarray(wrist) + size * np.column_stack([x, -y])


def _turn(kp: np.ndarray, angle: float, about) -> np.ndarray:
    """Rotate points clockwise on screen (image y down) by ``angle`` about ``about``."""
    c, s = np.cos(angle), np.sin(angle)
    return (kp - about) @ np.array([[c, -s], [s, c]]).T + about


def test_the_hand_crop_of_an_upright_hand_is_unturned_twice_its_palm_and_shifted_to_the_fingers():
    kp = _upright_hand()
    centre, side, angle = hand_roi(kp)
    assert angle == pytest.approx(0.0, abs=1e-9)
    palm = kp[[0, 1, 2, 3, 5, 6, 9, 10, 13, 14, 17, 18]]
    extent = np.ptp(palm, axis=0)
    assert side == pytest.approx(2 * extent.max())
    mid = (palm.min(0) + palm.max(0)) / 2
    assert centre[0] == pytest.approx(mid[0])
    assert centre[1] == pytest.approx(mid[1] - 0.1 * extent[1])   # 0.1 of the height towards the fingertips


@pytest.mark.parametrize("turn", [np.pi / 2, -np.pi / 2, 2.5, np.pi / 7])
def test_the_hand_crop_turns_with_the_hand(turn):
    kp = _upright_hand()
    c0, side0, _ = hand_roi(kp)
    centre, side, angle = hand_roi(_turn(kp, turn, kp[0]))
    assert np.cos(angle - turn) == pytest.approx(1.0)             # the crop's rotation is the hand's
    assert side == pytest.approx(side0)                          # measured in the hand's own frame
    assert np.allclose(centre, _turn(c0[None], turn, kp[0])[0])


def test_the_crop_puts_the_fingers_up():
    image = np.zeros((200, 300, 3), np.uint8)
    image[95:106, 245:256] = 255                                  # a bright square right of the centre
    centre, side, angle = np.array([150.0, 100.0]), 220.0, np.pi / 2    # a hand pointing right
    crop = roi_crop(image, centre, side, angle, size=110)
    ys, xs = np.nonzero(crop[..., 0] > 128)
    assert 50 <= xs.mean() <= 60 and ys.mean() < 15               # in the crop it is above the centre
    m = roi_to_image(centre, side, angle, size=110)
    back = m[:, :2] @ np.array([xs.mean(), ys.mean()]) + m[:, 2]
    assert np.allclose(back, [250, 100], atol=2.5)               # and the map back lands on it


def test_paint_out_greys_the_hands_hull_and_nothing_else():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (240, 240, 3), dtype=np.uint8)
    kp = _upright_hand(wrist=(100, 200))
    before = image.copy()
    out = paint_out(image, [kp])
    inside = tuple(np.round(kp[[0, 9, 12]].mean(0)).astype(int))[::-1]
    assert (out[inside] == 128).all()
    changed = (out != image).any(-1)
    assert changed.sum() > 0.5 * 0.8 * 80 * 60                    # about the hand's area (0.8 x 0.95 of 80 px)
    assert not changed[:, 150:].any() and not changed[:100].any()  # nothing right of or above the hand
    assert np.array_equal(image, before)                          # a copy: the input is kept


def test_second_look_keeps_new_hands_with_presence_and_drops_the_rest():
    found_kp = _upright_hand(wrist=(60, 200), size=60)
    new_kp = _upright_hand(wrist=(170, 200), size=60)
    face_kp = _upright_hand(wrist=(120, 90), size=50)
    image = np.full((240, 240, 3), 200, np.uint8)
    seen_images = []

    def look(img):
        seen_images.append(img)
        grey = (img[int(found_kp[9, 1]), int(found_kp[9, 0])] == 128).all()
        out = [] if grey else [(found_kp + 2.0, 0.9, True)]          # the found hand, until it is painted
        painted_new = (img[int(new_kp[9, 1]), int(new_kp[9, 0])] == 128).all()
        return out + ([] if painted_new else [(new_kp, 0.8, False), (face_kp, 0.95, True)])

    def presence(img, hands):
        assert (img == 200).all()                                  # read on the unpainted image
        return np.array([0.3 if np.allclose(h, face_kp) else 0.97 for h in hands])

    new = second_look(image, [(found_kp, 0.9, True)], look, presence, same_hand=_same_hand, looks=("masked",))
    assert len(new) == 1 and np.allclose(new[0][0], new_kp) and new[0][2] is False
    assert len(seen_images) == 2                                  # round 2 paints the new hand out as well
    assert (seen_images[1][int(new_kp[9, 1]), int(new_kp[9, 0])] == 128).all()
    strict = second_look(image, [(found_kp, 0.9, True)], look, lambda img, h: np.full(len(h), 0.5),
                         same_hand=_same_hand, looks=("masked",))
    assert strict == []                                            # presence under 0.9: nothing new
    elsewhere = second_look(image, [(found_kp, 0.9, True)], look, presence, same_hand=_same_hand,
                            looks=("masked",), where=lambda kp: kp[0, 0] < 100)
    assert elsewhere == []                                         # the caller's place rule: not there


def test_the_flipped_look_maps_hands_back_and_swaps_their_side():
    image = np.zeros((100, 300, 3), np.uint8)
    image[:, :10] = 255                                           # marks the left edge
    mirrored_kp = _upright_hand(wrist=(50, 90), size=40)

    def look(img):
        assert (img[:, -10:] == 255).all()                        # the frame it reads is mirrored
        return [(mirrored_kp.copy(), 0.9, True)]

    new = second_look(image, [], look, lambda img, h: np.ones(len(h)), same_hand=_same_hand, looks=("flipped",))
    assert len(new) == 1 and new[0][2] is False
    assert np.allclose(new[0][0][:, 0], 300 - mirrored_kp[:, 0]) and np.allclose(new[0][0][:, 1], mirrored_kp[:, 1])
    with pytest.raises(ValueError, match="unknown second look"):
        second_look(image, [], look, lambda img, h: np.ones(len(h)), same_hand=_same_hand, looks=("tiles",))


@pytest.mark.skipif(not READABLE.is_file(), reason="shared real-hands/readable.jsonl not in /work/shared/data")
def test_on_real_hands_the_crop_is_mediapipes_and_presence_tells_hands_from_wall():
    """MediaPipe's landmark network re-reads MediaPipe's own keypoints on hand_roi's crop (so the
    crop is the one MediaPipe takes), and its hand flag is high there and low on a bare wall."""
    import cv2
    import torch

    from handvis.detectors.second_look import HandPresence
    from handvis.models.mediapipe_hand import load_mediapipe_hand_backbone

    rows = {d["id"]: d for d in map(json.loads, READABLE.read_text().splitlines())}
    net, presence = load_mediapipe_hand_backbone(), HandPresence()
    for hand_id, off_hand in (("hamer_test1_1", (-230, 0)), ("four_06aa70cc_0", (0, 150))):
        d = rows[hand_id]
        image = cv2.cvtColor(cv2.imread(str(READABLE.parent / d["image"])), cv2.COLOR_BGR2RGB)
        kp = np.asarray(d["keypoints"], float)
        roi = hand_roi(kp)
        x = torch.as_tensor(roi_crop(image, *roi)[None]).permute(0, 3, 1, 2).float() / 255
        with torch.inference_mode():
            lm = net(x, return_landmarks=True)[1]["landmarks"][0, :, :2].numpy()
        m = roi_to_image(*roi)
        err = np.linalg.norm(lm @ m[:, :2].T + m[:, 2] - kp, axis=1).mean() / np.ptp(kp, axis=0).max()
        assert err < 0.03, hand_id
        on, off = presence(image, [kp, kp + np.asarray(off_hand)])
        assert on > 0.95 and off < 0.2, hand_id


FOOTAGE = Path("/work/shared/data/pose2sim-demo/cam04.mp4")


@pytest.mark.skipif(not FOOTAGE.is_file(), reason="pose2sim-demo footage not in /work/shared/data")
def test_no_second_look_hand_on_the_feet_of_full_body_footage():
    """cam04 frames 5-6 as still images: painted out, the frame offers a foot (hand flag 0.91) and
    the person's back; `body` keeps a new hand only off the person or at a wrist."""
    from handvis.detectors import make_detector, mediapipe_available
    from handvis.inference.video import read_frames

    if not mediapipe_available():
        pytest.skip("mediapipe (handvis[mediapipe]) not installed")
    det = make_detector("body")
    frames = [f for i, f in read_frames(FOOTAGE, max_frames=7) if i >= 5]
    for frame in frames:
        hands = det(frame)
        assert hands and not any(h.extra["second_look"] for h in hands)
