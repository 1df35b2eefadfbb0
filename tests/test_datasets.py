"""Datasets on small files written in the real on-disk formats (HInt, COCO-WholeBody, JSON lines)."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from handvis.data.augment import AugmentConfig
from handvis.crop import crop_hand, to_tensor
from handvis.data import build_dataset
from handvis.data.base import DatasetWarning, collate, stable_id
from handvis.data.coco_wholebody import CocoWholeBodyHands, flags_to_labels, hand_flag_kind
from handvis.data.hint import HIntDataset
from handvis.data.jsonl import JsonlHands
from handvis.errors import AnnotationError, ImageReadError

H, W = 120, 160


def _image(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    img[:, : W // 2, 0] = 255  # left half red: lets us see the left-hand mirror
    return img


def _write_image(path: Path, rgb: np.ndarray) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])


def _hint_ann(box=(30, 20, 90, 100), occ=None, ex=None, as_list=False, nested=False):
    occ = [0] * 21 if occ is None else occ
    ex = [1] * 21 if ex is None else ex
    ann = {"keypoints": [[40 + j, 30 + 2 * j] for j in range(21)],
           "bbox": [list(box)] if nested else list(box), "occlusion": occ, "existence": ex}
    return [ann] if as_list else ann


@pytest.fixture(scope="module")
def hint_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("hint")
    train = root / "TRAIN_synth_img"
    test = root / "TEST_synth_img"
    empty = root / "VAL_ego4d_img"  # annotations but no frames, as for Ego4D
    for d in (train, test, empty):
        d.mkdir()
    occ = [0] * 21
    occ[4] = occ[8] = 1
    ex = [1] * 21
    ex[20] = 0
    ex[8] = 0
    good = {
        "0001_r": _hint_ann(occ=occ, ex=ex),
        "0002_l": _hint_ann(as_list=True, nested=True),
        "0003_r": _hint_ann(occ=[0] * 20, ex=[1] * 22),    # wrong lengths -> defaults, counted
        "0004_l": _hint_ann(box=(0, 0, 60, 50)),
    }
    for i, (base, ann) in enumerate(good.items()):
        (train / f"{base}.json").write_text(json.dumps(ann))
        _write_image(train / f"{base}.jpg", _image(i))
    bad = {
        "0100_r": "{not json",                                           # malformed
        "0101_r": json.dumps(_hint_ann(box=(10, 10, 20))),               # bbox not 4 numbers
        "0102_r": json.dumps(_hint_ann(box=(50, 10, 40, 60))),           # x1 <= x0
        "0103_r": json.dumps({**_hint_ann(), "occlusion": ["a"] * 21}),  # non-numeric
        "0104_r": json.dumps(_hint_ann(box=(10, 10, 25, 90))),           # tiny box (w 15)
        "0105_x": json.dumps(_hint_ann()),                               # bad suffix
    }
    for i, (base, text) in enumerate(bad.items()):
        (train / f"{base}.json").write_text(text)
        _write_image(train / f"{base}.jpg", _image(100 + i))
    (train / "0200_r.json").write_text(json.dumps(_hint_ann()))      # image missing
    (test / "0001_r.json").write_text(json.dumps(_hint_ann()))
    _write_image(test / "0001_r.jpg", _image(50))
    (test / "0002_r.json").write_text(json.dumps(_hint_ann()))
    (test / "0002_r.jpg").write_bytes(b"not a jpeg")                  # unreadable image
    for k in range(3):
        (empty / f"{k:04d}_r.json").write_text(json.dumps(_hint_ann()))
    return root


def test_hint_counts_labels_and_report(hint_root):
    with pytest.warns(DatasetWarning, match="missing_image=1.*"):
        ds = HIntDataset(hint_root, ["TRAIN_synth_img"])
    assert len(ds) == 4
    c = ds.report.counts["TRAIN_synth_img"]
    assert c["kept"] == 4 and c["malformed"] == 4 and c["small_box"] == 1 and c["bad_side"] == 1
    assert c["missing_image"] == 1
    assert c["occlusion_defaulted"] == 1 and c["existence_defaulted"] == 1
    malformed = ds.report.files("malformed")
    assert sorted(Path(p).name for p in malformed) == ["0100_r.json", "0101_r.json", "0102_r.json", "0103_r.json"]
    assert Path(ds.report.files("missing_image")[0]).name == "0200_r.json"
    assert "TRAIN_synth_img: kept=4" in ds.summary() and "malformed=4" in ds.summary()

    s = ds[0]
    assert s["image"].shape == (3, 256, 256) and s["image"].dtype == torch.uint8  # the network normalises it
    expected = np.ones(21, np.float32)
    expected[[4, 8, 20]] = 0  # occluded 4, 8; outside 8, 20
    np.testing.assert_array_equal(s["target"].numpy(), expected)
    presence = np.ones(21, np.float32)
    presence[[8, 20]] = 0
    np.testing.assert_array_equal(s["presence"].numpy(), presence)
    np.testing.assert_array_equal(s["mask"].numpy(), np.ones(21))
    meta = s["meta"]
    assert meta["is_right"] is True and meta["subset"] == "TRAIN_synth_img" and meta["index"] == 0
    assert meta["id"] == stable_id("TRAIN_synth_img", "0001_r") and len(meta["id"]) == 16
    assert meta["box"] == [30.0, 20.0, 90.0, 100.0]
    # The crop is exactly the one crop function applied to the (decoded) image.
    rgb = cv2.cvtColor(cv2.imread(meta["image"]), cv2.COLOR_BGR2RGB)
    ref, _ = crop_hand(rgb, np.array(meta["box"]), True)
    torch.testing.assert_close(s["image"], to_tensor(ref)[0])
    # Keypoints mapped into crop pixels: inside the crop.
    assert np.all(np.isfinite(s["keypoints"].numpy())) and s["keypoints"].shape == (21, 2)

    left = ds[1]  # list JSON with nested bbox, a left hand: mirrored crop
    assert left["meta"]["is_right"] is False and left["meta"]["box"] == [30.0, 20.0, 90.0, 100.0]
    rgb = cv2.cvtColor(cv2.imread(left["meta"]["image"]), cv2.COLOR_BGR2RGB)
    ref, _ = crop_hand(rgb, np.array(left["meta"]["box"]), False)
    torch.testing.assert_close(left["image"], to_tensor(ref)[0])
    np.testing.assert_array_equal(ds[2]["target"].numpy(), np.ones(21))  # defaults
    raw = HIntDataset(hint_root, ["TRAIN_synth_img"], normalize=False, warn=False)[0]["image"]
    assert raw.dtype == torch.uint8 and raw.shape == (256, 256, 3)


def test_hint_strict_names_file_and_field(hint_root):
    with pytest.raises(AnnotationError, match=r"0100_r\.json"):
        HIntDataset(hint_root, ["TRAIN_synth_img"], strict=True)
    with pytest.raises(AnnotationError, match=r"field 'bbox'"):
        from handvis.data.hint import parse_hint_annotation
        parse_hint_annotation(json.dumps(_hint_ann(box=(50, 10, 40, 60))), "x.json")
    with pytest.raises(AnnotationError, match=r"field 'occlusion'"):
        parse_hint_annotation(json.dumps({**_hint_ann(), "occlusion": ["a"] * 21}), "x.json")


def test_hint_empty_and_missing_subsets(hint_root):
    with pytest.raises(AnnotationError, match="NOPE_img"):
        HIntDataset(hint_root, ["NOPE_img"])
    with pytest.raises(AnnotationError, match="no usable hands in any"):
        HIntDataset(hint_root, ["VAL_ego4d_img"])
    with pytest.raises(AnnotationError, match="VAL_ego4d_img"):
        HIntDataset(hint_root, ["TEST_synth_img", "VAL_ego4d_img"], strict=True)
    with pytest.warns(DatasetWarning, match="empty subsets: VAL_ego4d_img"):
        ds = HIntDataset(hint_root, ["TEST_synth_img", "VAL_ego4d_img"])
    assert ds.report.kept("VAL_ego4d_img") == 0 and ds.report.counts["VAL_ego4d_img"]["missing_image"] == 3
    assert "VAL_ego4d_img: kept=0" in ds.summary()
    # None = every sub-folder with JSONs.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        everything = HIntDataset(hint_root)
    assert set(everything.report.counts) == {"TEST_synth_img", "TRAIN_synth_img", "VAL_ego4d_img"}
    assert len(everything) == 4 + 2


def test_hint_unreadable_image_raises(hint_root):
    ds = HIntDataset(hint_root, ["TEST_synth_img"], warn=False)
    assert len(ds) == 2
    with pytest.raises(ImageReadError, match=r"0002_r\.jpg"):
        ds[1]


def test_augmentation_in_dataset_is_seeded(hint_root):
    aug = AugmentConfig.hint()
    a = HIntDataset(hint_root, ["TRAIN_synth_img"], augment=aug, seed=3, warn=False)
    b = HIntDataset(hint_root, ["TRAIN_synth_img"], augment=aug, seed=3, warn=False)
    plain = HIntDataset(hint_root, ["TRAIN_synth_img"], warn=False)
    torch.testing.assert_close(a[0]["image"], b[0]["image"])
    assert not torch.equal(a[0]["image"], plain[0]["image"])
    e0 = a[0]["image"].clone()
    a.set_epoch(1)
    assert not torch.equal(a[0]["image"], e0)
    np.testing.assert_array_equal(a[0]["target"], plain[0]["target"])  # labels untouched
    # Same result through a 2-worker loader as read directly (worker count does not matter).
    loader = torch.utils.data.DataLoader(b, batch_size=2, num_workers=2, collate_fn=collate)
    batches = list(loader)
    torch.testing.assert_close(batches[0]["image"][1], b[1]["image"])


def test_collate(hint_root):
    ds = HIntDataset(hint_root, ["TRAIN_synth_img"], warn=False)
    batch = collate([ds[0], ds[1], ds[3]])
    assert batch["image"].shape == (3, 3, 256, 256)
    assert batch["target"].shape == (3, 21) and batch["mask"].shape == (3, 21) and batch["presence"].shape == (3, 21)
    assert [m["index"] for m in batch["meta"]] == [0, 1, 3]
    labels = ds.labels()
    assert labels["target"].shape == (4, 21) and labels["id"][0] == batch["meta"][0]["id"]


# ---------------------------------------------------------------- COCO-WholeBody
def _kpts(flags, rng):
    xy = rng.uniform(40, 80, (21, 2))
    out = np.concatenate([xy, np.asarray(flags, float)[:, None]], axis=1)
    out[np.asarray(flags) == 0, :2] = 0
    return out.reshape(-1).tolist()


def _coco_file(tmp_path, name, flag_sets, n_images=2):
    rng = np.random.default_rng(0)
    img_dir = tmp_path / "val2017"
    img_dir.mkdir(exist_ok=True)
    images = []
    for i in range(n_images):
        fn = f"{i:012d}.jpg"
        images.append({"id": i + 1, "file_name": fn, "width": W, "height": H})
        _write_image(img_dir / fn, _image(i))
    images.append({"id": 99, "file_name": "missing.jpg", "width": W, "height": H})
    anns = []
    for k, (flags_r, flags_l) in enumerate(flag_sets):
        anns.append({
            "id": 1000 + k, "image_id": 1 + k % n_images,
            "righthand_valid": flags_r is not None, "lefthand_valid": flags_l is not None,
            "righthand_box": [20, 20, 50, 60], "lefthand_box": [70, 30, 40, 40],
            "righthand_kpts": _kpts(flags_r, rng) if flags_r is not None else [0.0] * 63,
            "lefthand_kpts": _kpts(flags_l, rng) if flags_l is not None else [0.0] * 63,
        })
    # tiny box, missing image, no labels, malformed kpts
    anns.append({"id": 2000, "image_id": 1, "righthand_valid": True, "righthand_box": [10, 10, 15, 40],
                 "righthand_kpts": _kpts(flag_sets[0][0], rng), "lefthand_valid": False})
    anns.append({"id": 2001, "image_id": 99, "righthand_valid": True, "righthand_box": [10, 10, 40, 40],
                 "righthand_kpts": _kpts(flag_sets[0][0], rng), "lefthand_valid": False})
    anns.append({"id": 2002, "image_id": 1, "righthand_valid": True, "righthand_box": [10, 10, 40, 40],
                 "righthand_kpts": [0.0] * 63, "lefthand_valid": False})
    anns.append({"id": 2003, "image_id": 1, "righthand_valid": True, "righthand_box": [10, 10, 40, 40],
                 "righthand_kpts": [1.0] * 60, "lefthand_valid": False})
    (tmp_path / "annotations").mkdir(exist_ok=True)
    path = tmp_path / "annotations" / name
    path.write_text(json.dumps({"images": images, "annotations": anns, "categories": []}))
    return path, img_dir


def test_coco_float_scores(tmp_path):
    scores_r = np.linspace(0.0, 1.0, 21)            # 0 -> unlabelled, >= .5 visible
    scores_l = np.r_[np.full(10, 0.3), np.full(11, 0.8)]
    path, img_dir = _coco_file(tmp_path, "coco_wholebody_val_v1.0.json", [(scores_r, scores_l), (scores_r, None)])
    with pytest.warns(DatasetWarning, match="0 hands with integer flags 0/1/2 and 5 with float scores"):
        ds = CocoWholeBodyHands(path, img_dir, score_hands="threshold")  # the scores read as visibility: opt-in
    assert ds.flag_convention == "score"
    c = ds.report.counts["val2017"]
    assert c["kept"] == 3 and c["small_box"] == 1 and c["missing_image"] == 1 and c["no_labels"] == 1
    assert c["malformed"] == 1 and "righthand_kpts" in next(p[3] for p in ds.report.problems if p[1] == "malformed")
    s = ds[0]
    assert s["image"].shape == (3, 256, 256) and s["meta"]["is_right"] is True
    np.testing.assert_array_equal(s["mask"].numpy(), (scores_r > 0).astype(np.float32))
    np.testing.assert_array_equal(s["target"].numpy(), (scores_r >= 0.5).astype(np.float32))
    np.testing.assert_array_equal(s["presence"].numpy(), s["mask"].numpy())
    assert s["meta"]["box"] == [20.0, 20.0, 70.0, 80.0]  # xywh -> xyxy
    left = ds[1]
    assert left["meta"]["is_right"] is False
    np.testing.assert_array_equal(left["target"].numpy(), np.r_[np.zeros(10), np.ones(11)])
    np.testing.assert_array_equal(left["mask"].numpy(), np.ones(21))
    strict = CocoWholeBodyHands(path, img_dir, score_threshold=0.85, score_hands="threshold", warn=False)
    assert strict[1]["target"].sum() == 0
    # The same folder through the factory.
    built = build_dataset("coco", tmp_path, ["val2017"], score_hands="threshold", warn=False)
    assert len(built) == 3 and built.flag_convention == "score"


def test_coco_integer_flags(tmp_path):
    flags = np.array([2, 1, 0] * 7)
    path, img_dir = _coco_file(tmp_path, "coco_wholebody_val_v1.0.json", [(flags, flags)])
    ds = CocoWholeBodyHands(path, img_dir, warn=False)
    assert ds.flag_convention == "coco"
    s = ds[0]
    np.testing.assert_array_equal(s["target"].numpy(), (flags == 2).astype(np.float32))
    np.testing.assert_array_equal(s["mask"].numpy(), (flags > 0).astype(np.float32))
    # Forcing the score reading changes the labels: 1 becomes a confident "visible".
    forced = CocoWholeBodyHands(path, img_dir, flag_convention="score", warn=False)
    assert forced[0]["target"].sum() > s["target"].sum()
    with pytest.raises(AnnotationError, match=r"annotation 4, id 2003\): field .righthand_kpts."):
        CocoWholeBodyHands(path, img_dir, strict=True)


def test_coco_flag_rules():
    assert hand_flag_kind(np.array([0, 1, 2, 2])) == "flags"
    assert hand_flag_kind(np.array([0, 1, 1])) == "flags"  # integers: COCO's 1 = labelled, occluded
    assert hand_flag_kind(np.array([0, 0.3, 1.0])) == "scores"
    for bad in ([0.5, 1.5], [-1, 0], [3, 0]):
        with pytest.raises(AnnotationError):
            hand_flag_kind(np.array(bad))
    t, m = flags_to_labels(np.array([0, 0.2, 0.5, 1.0]), "score")
    np.testing.assert_array_equal(t, [0, 0, 1, 1])
    np.testing.assert_array_equal(m, [0, 1, 1, 1])


# ---------------------------------------------------------------- JSON lines
def test_jsonl(tmp_path):
    (tmp_path / "imgs").mkdir()
    _write_image(tmp_path / "imgs" / "a.jpg", _image(7))
    vis = [1, 0] * 10 + [1]
    lines = [
        json.dumps({"image": "imgs/a.jpg", "box": [30, 20, 90, 100], "is_right": True, "visibility": vis}),
        "",
        json.dumps({"image": "imgs/a.jpg", "box": [30, 20, 90, 100], "is_right": False, "visibility": vis,
                    "mask": [1] * 20 + [0], "presence": [1] * 19 + [0, 0], "id": "second"}),
        json.dumps({"image": "imgs/a.jpg", "box": [30, 20, 90], "is_right": True, "visibility": vis}),
        json.dumps({"image": "imgs/a.jpg", "box": [30, 20, 90, 100], "is_right": True, "visibility": vis[:20]}),
        json.dumps({"image": "imgs/nope.jpg", "box": [30, 20, 90, 100], "is_right": True, "visibility": vis}),
    ]
    path = tmp_path / "mine.jsonl"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(AnnotationError, match=r"mine\.jsonl:4: field 'box'"):
        JsonlHands(path)
    ds = JsonlHands(path, strict=False, warn=False)
    assert len(ds) == 2
    c = ds.report.counts["mine"]
    assert c["malformed"] == 2 and c["missing_image"] == 1
    assert any(p.endswith("mine.jsonl:5") for p in ds.report.files("malformed"))
    s0, s1 = ds[0], ds[1]
    np.testing.assert_array_equal(s0["target"].numpy(), vis)
    np.testing.assert_array_equal(s0["presence"].numpy(), np.ones(21))
    np.testing.assert_array_equal(s1["mask"].numpy(), [1] * 20 + [0])
    np.testing.assert_array_equal(s1["presence"].numpy(), [1] * 19 + [0, 0])
    assert s1["meta"]["id"] == stable_id("mine", "second") and s1["meta"]["is_right"] is False
    assert s0["image"].shape == (3, 256, 256)
    built = build_dataset("jsonl", tmp_path, ["mine"], strict=False, warn=False)
    assert len(built) == 2


def test_build_dataset_unknown_kind(tmp_path):
    from handvis.errors import ConfigError
    with pytest.raises(ConfigError, match="kind"):
        build_dataset("nope", tmp_path)


def test_hint_depth_from_joints_3d(tmp_path):
    """joints_3d + K (what `handvis synth` writes) become keypoints_3d: crop pixels, depth relative to the hand."""
    sub = tmp_path / "TRAIN_synth_img"
    sub.mkdir()
    K = [[500.0, 0, 64], [0, 500.0, 64], [0, 0, 1]]
    X = np.array([[0.01 * j, 0.0, 0.5 + 0.002 * j] for j in range(21)])   # farther towards the pinky
    uv = X[:, :2] / X[:, 2:] * 500 + 64
    ann = {"keypoints": uv.tolist(), "bbox": [40, 40, 110, 110], "occlusion": [0] * 21, "existence": [1] * 21}
    for name, extra in (("a_r", {"joints_3d": X.tolist(), "K": K}), ("b_r", {}),
                        ("c_r", {"joints_3d": X[:20].tolist(), "K": K}), ("d_r", {"joints_3d": "broken", "K": K})):
        (sub / f"{name}.json").write_text(json.dumps({**ann, **extra}))
        cv2.imwrite(str(sub / f"{name}.jpg"), np.full((128, 128, 3), 90, np.uint8))
    ds = HIntDataset(tmp_path, ["TRAIN_synth_img"], warn=False)
    counts = ds.report.counts["TRAIN_synth_img"]
    assert counts.get("joints_3d_ignored") == 2 and counts["kept"] == 4   # 20 joints, or not numbers: depth dropped
    items = {it["meta"]["name"]: it for it in (ds[i] for i in range(len(ds)))}
    kp3 = items["a_r"]["keypoints_3d"].numpy()
    assert np.allclose(kp3[:, :2], items["a_r"]["keypoints"].numpy())
    rel = X[:, 2] - X[:, 2].mean()
    scale = kp3[20, 0] - kp3[0, 0]                                    # crop px per image px, times the 0.2 m x-span
    image_span = uv[20, 0] - uv[0, 0]
    assert np.allclose(kp3[:, 2], rel * 500 / X[:, 2].mean() * scale / image_span, rtol=1e-3, atol=1e-3)
    assert np.all(np.diff(kp3[:, 2]) > 0)                             # larger = farther, as MediaPipe's z
    for name in ("b_r", "c_r", "d_r"):
        assert torch.isnan(items[name]["keypoints_3d"][:, 2]).all() and items[name]["target"].sum() == 21
