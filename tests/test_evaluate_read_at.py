"""`handvis evaluate` reads a JSONL hand at its keypoints where they are a detector's, as predict does."""
import json

import cv2
import numpy as np
import pytest

from handvis.data import build_dataset
from handvis.errors import ConfigError
from handvis.evaluation.evaluate import predict_subsets
from handvis.models import load_model
from handvis.synth.writer import write_hint_dataset


@pytest.fixture(scope="module")
def hands(tmp_path_factory):
    """A JSONL of three hands on two renders: keypoints from a detector, keypoints without saying
    where from (an annotator's), none."""
    root = tmp_path_factory.mktemp("renders")
    write_hint_dataset(root, 2, seed=5, size=256, val_frac=0.0, test_frac=0.0, quality=90)
    anns = sorted((root / "TRAIN_synth_img").glob("*.json"))
    lines = []
    for k, (ann, kind) in enumerate(zip([anns[0], anns[0], anns[1]], ["detector", "annotator", "none"])):
        a = json.loads(ann.read_text())
        kp = np.asarray(a["keypoints"], float)[:, :2]
        kp = kp + np.random.default_rng(k).normal(0, 4, kp.shape)        # not the model's own landmarks
        rec = {"image": str(ann.with_suffix(".jpg")), "box": a["bbox"], "is_right": a["is_right"],
               "visibility": [1] * 21, "id": kind}
        if kind != "none":
            rec["keypoints"] = kp.tolist()
        if kind == "detector":
            rec["keypoints_from"] = "handvis predict"
        lines.append(json.dumps(rec))
    path = root / "hands.jsonl"
    path.write_text("\n".join(lines) + "\n")
    return path, [json.loads(line) for line in lines]


def test_evaluate_reads_detector_keypoints_like_predict_and_the_rest_at_its_own_landmarks(hands):
    path, recs = hands
    net = load_model("lite")
    ds = build_dataset("jsonl", path, augment="none", min_bbox_side=1)
    by_id = {r.name: r.id for r in ds.records}
    probs = {}
    for read_at in ("auto", "landmarks", "keypoints"):
        res = predict_subsets({"lite": net}, {"all": ds}, progress=False, read_at=read_at)["lite"]["all"]
        probs[read_at] = {name: res.probs[list(res.ids).index(i)] for name, i in by_id.items()}

    def predicted(rec, keypoints):
        image = cv2.cvtColor(cv2.imread(rec["image"]), cv2.COLOR_BGR2RGB)
        kp = None if keypoints is None else np.asarray(keypoints, np.float32)[None]
        return net.predict(image, np.asarray([rec["box"]], float), [rec["is_right"]], keypoints=kp)[0]

    detector, annotator, none = recs
    at_kp, own = predicted(detector, detector["keypoints"]), predicted(detector, None)
    assert np.abs(at_kp - own).max() > 0.01                  # the two paths differ on this hand
    np.testing.assert_allclose(probs["auto"]["detector"], at_kp, atol=2e-4)
    np.testing.assert_allclose(probs["landmarks"]["detector"], own, atol=2e-4)
    # an annotator's keypoints are not where predict would read: auto reads at the model's own landmarks
    np.testing.assert_allclose(probs["auto"]["annotator"], predicted(annotator, None), atol=2e-4)
    np.testing.assert_allclose(probs["keypoints"]["annotator"], predicted(annotator, annotator["keypoints"]), atol=2e-4)
    np.testing.assert_allclose(probs["keypoints"]["none"], predicted(none, None), atol=2e-4)
    with pytest.raises(ConfigError, match="read_at"):
        predict_subsets({"lite": net}, {"all": ds}, progress=False, read_at="joints")


def test_labelled_hand_files_spelling_is_read(tmp_path, hands):
    """box_xyxy / side / visible (with nulls), as the real-hands files write them."""
    from handvis.data.jsonl import scan_jsonl
    from handvis.errors import AnnotationError

    _, recs = hands
    image = recs[0]["image"]
    visible = [1, 0, None] + [1] * 18
    lines = [{"image": image, "box_xyxy": recs[0]["box"], "side": "left", "visible": visible, "keypoints_from": "x",
              "keypoints": recs[0]["keypoints"]},
             {"image": image, "box_xyxy": recs[0]["box"], "side": "right", "visible": None},    # no labels
             {"image": image, "box_xyxy": recs[0]["box"], "side": None, "visible": [1] * 21}]   # side unknown
    path = tmp_path / "labelled.jsonl"
    path.write_text("\n".join(json.dumps(line) for line in lines) + "\n")
    records, report = scan_jsonl(path)
    assert len(records) == 2 and report.total("no_labels") == 1 and report.total("side_defaulted") == 1
    first, third = records
    assert first.is_right is False and first.keypoints_given and third.is_right is True
    assert first.target.tolist()[:3] == [1, 0, 0] and first.mask.tolist()[:3] == [1, 1, 0]   # null: masked out
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps({"image": image, "side": "left", "visible": [1] * 21}) + "\n")
    with pytest.raises(AnnotationError, match=r"bad.jsonl:1.*box.*box_xyxy"):
        scan_jsonl(bad)
    for visible in ([1] * 20, [2] + [1] * 20, [True] * 21):
        bad.write_text(json.dumps({"image": image, "box": recs[0]["box"], "side": "left", "visible": visible}) + "\n")
        with pytest.raises(AnnotationError, match="visible"):
            scan_jsonl(bad)
