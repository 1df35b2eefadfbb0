"""The hands a person sees on the shared readable photos (tests/data/hands_seen.json) and the
found / seen / false count against them."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from handvis.evaluation.hands_found import count_found, load_hands_seen

FIXTURE = Path(__file__).parent / "data" / "hands_seen.json"
READABLE = Path("/work/shared/data/real-hands/images/readable")


def test_the_fixture_loads_and_says_how_it_was_made():
    raw = json.loads(FIXTURE.read_text())
    assert "by eye" in raw["how_made"]
    seen = load_hands_seen(FIXTURE)
    assert len(seen) == 24
    assert sum(len(b) for b, _ in seen.values()) == 34
    for name, (boxes, unsure) in seen.items():
        assert len(boxes) >= 1, name                          # every photo shows at least one hand
        for b in np.concatenate([boxes, unsure]):
            assert b[2] > b[0] and b[3] > b[1], name
    assert len(seen["hamer_test1.jpg"][0]) == 4              # the hands readable.jsonl's labellers skipped


@pytest.mark.skipif(not READABLE.is_dir(), reason="shared real-hands/images/readable not in /work/shared/data")
def test_the_fixture_names_exactly_the_shared_readable_images():
    import cv2

    seen = load_hands_seen(FIXTURE)
    assert sorted(seen) == sorted(p.name for p in READABLE.iterdir() if p.suffix in (".jpg", ".png"))
    for name, (boxes, unsure) in seen.items():
        h, w = cv2.imread(str(READABLE / name)).shape[:2]
        for b in np.concatenate([boxes, unsure]):
            assert b[0] >= 0 and b[1] >= 0 and b[2] <= w and b[3] <= h, name


def test_count_found_matches_one_to_one_and_counts_second_detections_as_false():
    seen = [[0, 0, 40, 40], [100, 0, 140, 40]]
    c = count_found([[2, 2, 42, 42], [0, 0, 38, 41], [300, 300, 340, 340]], seen)
    assert (c.found, c.seen, c.false) == (1, 2, 2)            # a hand found twice: the second is false
    assert c.matched == [(1, 0)] and c.false_idx == [0, 2]    # best IoU first (detection 1 fits hand 0 best)
    c = count_found([[105, 5, 150, 45], [0, 0, 40, 40]], seen)
    assert (c.found, c.false) == (2, 0)
    assert count_found([[20, 20, 60, 60]], seen).found == 0   # IoU 0.14: not that hand
    assert count_found(np.zeros((0, 4)), seen).found == 0


def test_a_detection_on_an_unsure_place_is_neither_found_nor_false():
    c = count_found([[0, 0, 40, 40], [200, 200, 230, 240]], [[0, 0, 40, 40]], unsure=[[198, 195, 232, 238]])
    assert (c.found, c.false, c.unsure) == (1, 0, 1)
    c = count_found([[0, 0, 40, 40], [300, 200, 330, 240]], [[0, 0, 40, 40]], unsure=[[198, 195, 232, 238]])
    assert (c.found, c.false, c.unsure) == (1, 1, 0)
    total = count_found([[0, 0, 40, 40]], [[0, 0, 40, 40]]) + count_found([], [[0, 0, 9, 9]])
    assert (total.found, total.seen, total.false) == (1, 2, 0)


@pytest.mark.skipif(not READABLE.is_dir(), reason="shared real-hands/images/readable not in /work/shared/data")
def test_the_default_detector_finds_the_hands_on_hard_contact_photos_and_no_false_hand():
    """HaMeR's and WiLoR-mini's demo photos: hands on hands, on the grass, on a knee."""
    import cv2

    from handvis.detectors import make_detector, mediapipe_available

    if not mediapipe_available():
        pytest.skip("mediapipe (handvis[mediapipe]) not installed")
    seen = load_hands_seen(FIXTURE)
    det = make_detector("body")
    for name, least in (("mini_img.png", 2), ("hamer_test5.jpg", 2), ("hamer_test1.jpg", 3)):
        image = cv2.cvtColor(cv2.imread(str(READABLE / name)), cv2.COLOR_BGR2RGB)
        hands = det(image)
        c = count_found([h.box for h in hands], *seen[name])
        assert c.found >= least and c.false == 0, (name, c)
        if name == "hamer_test1.jpg":
            # the hand resting on the knee: MediaPipe's palm detector drops it next to the raised hands;
            # the second look (found hands painted out) finds it
            on_knee = {j: i for i, j in c.matched}.get(3)
            assert on_knee is not None and hands[on_knee].extra["second_look"], c
