"""benchmarks/real_hands.py's labelled-hands table: where each hand is read, and its calibration columns."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
READABLE = Path("/work/shared/data/real-hands/readable.jsonl")


def _bench():
    spec = importlib.util.spec_from_file_location("real_hands_bench", REPO / "benchmarks" / "real_hands.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _write(tmp_path: Path, records: list[dict]) -> Path:
    cv2.imwrite(str(tmp_path / "img.png"), np.full((120, 160, 3), 128, np.uint8))
    f = tmp_path / "hands.jsonl"
    f.write_text("".join(json.dumps({"image": "img.png", "box_xyxy": [20, 20, 100, 100], "side": "right", **r}) + "\n"
                         for r in records))
    return f


def test_labelled_hands_are_read_at_the_files_keypoints_when_it_says_where_they_come_from(tmp_path):
    bench = _bench()
    kp = np.linspace(30, 90, 42).reshape(21, 2)
    visible = [1] * 15 + [0] * 5 + [None]
    f = _write(tmp_path, [
        {"keypoints": kp.tolist(), "keypoints_from": "handvis predict", "visible": visible},
        {"keypoints": kp.tolist(), "visible": visible},                   # annotators' points: not read there
        {"keypoints": [None] + kp[1:].tolist(), "keypoints_from": "x", "visible": visible},   # incomplete
        {"visible": None}])                                               # no labels: left out
    seen = []

    def scorer(img, boxes, right, keypoints=None):
        seen.append(keypoints)
        return np.tile(np.r_[np.full(15, 0.9), np.full(6, 0.2)], (len(boxes), 1))

    (row,) = bench.real_hands_table(f, {"probe": scorer}, plots=tmp_path / "plots")
    assert len(seen) == 3
    np.testing.assert_array_equal(seen[0], kp[None])
    assert seen[1] is None and seen[2] is None
    assert row["hands"] == 3 and row["joints"] == 60 and row["occluded"] == 15
    assert row["ap_occluded"] == pytest.approx(1.0) and row["within_hand_auc"] == pytest.approx(1.0)
    # bins: 45 visible at 0.9 (gap 0.1), 15 occluded at 0.2 (gap 0.2)
    assert row["ece"] == pytest.approx((45 * 0.1 + 15 * 0.2) / 60)
    assert row["f1_all_visible"] == pytest.approx(2 * 45 / (60 + 45))
    if "reliability" in row:                                               # with matplotlib
        assert Path(row["reliability"]).stat().st_size > 1000


@pytest.mark.skipif(not READABLE.is_file(), reason="real-hands/readable.jsonl not in /work/shared/data")
def test_readable_hands_read_at_their_keypoints_match_predict_there(tmp_path):
    """On three real readable hands the benchmark gives what ``net.predict(..., keypoints=)`` gives at
    the file's keypoints, which differs from the model's own landmarks."""
    import handvis

    bench = _bench()
    rows = [json.loads(x) for x in READABLE.read_text().splitlines()[:3]]
    net = handvis.load_model("lite")
    got = []

    def scorer(img, boxes, right, keypoints=None):
        got.append(net.predict(img, boxes, right, keypoints=keypoints))
        return got[-1]

    f = tmp_path / "three.jsonl"   # the same records, their images by absolute path
    f.write_text("".join(json.dumps({**r, "image": str(READABLE.parent / r["image"])}) + "\n" for r in rows))
    bench.real_hands_table(f, {"lite": scorer})
    for r, p in zip(rows, got):
        img = cv2.cvtColor(cv2.imread(str(READABLE.parent / r["image"])), cv2.COLOR_BGR2RGB)
        box, right = np.array([r["box_xyxy"]]), np.array([r["side"] != "left"])
        np.testing.assert_allclose(p, net.predict(img, box, right, keypoints=np.array([r["keypoints"]])), atol=1e-6)
        assert np.abs(p - net.predict(img, box, right)).max() > 0.01
