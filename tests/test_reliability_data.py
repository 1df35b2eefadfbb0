"""Bad samples are skipped, counted and named instead of aborting a pass or being read silently
(issue 13 points 13, 14, 16; issue 14 point 8: evaluate's default subsets)."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from tests.colour_task import write_task
from tests.helpers import edit_hint_annotation
from handvis import cli
from handvis.data import build_dataset
from handvis.data.base import DatasetWarning
from handvis.data.coco_wholebody import CocoWholeBodyHands
from handvis.errors import AnnotationError, ConfigError
from handvis.cli.evaluate import default_subsets


@pytest.fixture
def hint_root(tmp_path):
    root = tmp_path / "data"
    write_task(root, "TRAIN_x_img", 12, seed=0)
    write_task(root, "TEST_x_img", 8, seed=1)
    # One image in each subset that exists but cannot be decoded (a cut download, a renamed file).
    for subset in ("TRAIN_x_img", "TEST_x_img"):
        (root / subset / "0003_l.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not really a jpeg")
    return root


def config(tmp_path, root, **train):
    path = tmp_path / "exp.yaml"
    import yaml

    path.write_text(yaml.safe_dump({
        "out": str(tmp_path / "run"), "seeds": [0],
        "model": {"backbone": "tiny_cnn", "pretrained": False, "backbone_kwargs": {"feat_dim": 8}, "hidden_dim": 8},
        "data": {"kind": "hint", "root": str(root), "train_subsets": ["TRAIN_x_img"], "val_subsets": ["TEST_x_img"],
                 "test_subsets": ["TEST_x_img"], "augment": "none", "num_workers": 0},
        "train": {"epochs": 1, "batch_size": 4, "cache_dtype": "float32", "device": "cpu", **train}}))
    return path


def test_an_undecodable_image_is_skipped_and_named_by_extract(tmp_path, hint_root, capsys):
    with pytest.warns(DatasetWarning, match=r"skipped 1 unreadable sample.*TRAIN_x_img/0003_l.jpg"):
        code = cli.main(["extract", str(config(tmp_path, hint_root)), "--splits", "train", "--quiet"])
    out = capsys.readouterr().out
    assert code == 0 and "train: 11 rows" in out and "0003_l.jpg" in out


def test_an_undecodable_image_is_skipped_by_training_on_the_fly(tmp_path, hint_root):
    with pytest.warns(DatasetWarning, match="0003_l.jpg"):
        assert cli.main(["train", str(config(tmp_path, hint_root, cache=False)), "--quiet"]) == 0
    assert (tmp_path / "run" / "seed0" / "last" / "trainer_state.pt").is_file()


def test_an_undecodable_image_is_skipped_and_named_by_evaluate(tmp_path, hint_root, model_dir, capsys):
    with pytest.warns(DatasetWarning, match="0003_l.jpg"):
        code = cli.main(["evaluate", str(model_dir), "--root", str(hint_root), "--subsets", "TEST_x_img",
                         "--out", str(tmp_path / "eval"), "--workers", "0", "--examples", "4", "--quiet"])
    err = capsys.readouterr().err
    assert code == 0 and "skipped 1 unreadable" in err and "0003_l.jpg" in err
    with np.load(tmp_path / "eval" / "predictions" / "model" / "TEST_x_img.npz") as z:
        assert len(z["ids"]) == 7


def test_a_missing_image_warning_names_the_file(tmp_path):
    root = tmp_path / "data"
    write_task(root, "TEST_x_img", 4, seed=0)
    (root / "TEST_x_img" / "0002_r.jpg").unlink()
    with pytest.warns(DatasetWarning, match=r"missing_image=1 \(.*0002_r.json\)"):
        build_dataset("hint", root)


@pytest.mark.parametrize("key, value", [("occlusion", 7), ("existence", -1)])
def test_hint_labels_out_of_range_are_counted_and_named(tmp_path, key, value):
    root = tmp_path / "data"
    write_task(root, "TEST_x_img", 4, seed=0)
    edit_hint_annotation(root / "TEST_x_img" / "0001_l.json", key, value, index=5)
    with pytest.warns(DatasetWarning, match=r"bad_labels=1 \(.*0001_l.json\)"):
        ds = build_dataset("hint", root)
    assert len(ds) == 3 and ds.report.counts["TEST_x_img"]["bad_labels"] == 1
    assert f"{key} has {value}" in ds.report.problems[0][3]
    with pytest.raises(AnnotationError, match=key):
        build_dataset("hint", root, strict=True)


def test_evaluate_defaults_to_the_test_subsets_that_exist(tmp_path, model_dir, capsys):
    root = tmp_path / "synth"
    write_task(root, "TRAIN_synth_img", 4, seed=0)
    write_task(root, "TEST_synth_img", 6, seed=1)
    assert default_subsets("hint", root) == ["TEST_synth_img"]
    code = cli.main(["evaluate", str(model_dir), "--root", str(root), "--out", str(tmp_path / "eval"),
                     "--workers", "0", "--examples", "0", "--quiet"])
    assert code == 0 and "| TEST_synth_img | 6 |" in capsys.readouterr().out
    for name in ("TEST_ego4d_img", "TEST_epick_img", "TEST_newdays_img"):
        write_task(root, name, 2, seed=2)
    assert default_subsets("hint", root) == ["TEST_ego4d_img", "TEST_epick_img", "TEST_newdays_img"]
    code = cli.main(["evaluate", str(model_dir), "--root", str(root), "--subsets", "TEST_synth_img", "--out",
                     str(tmp_path / "eval70"), "--workers", "0", "--examples", "0", "--quiet", "--min-box", "70"])
    assert code == 2 and "small_box=6" in capsys.readouterr().err  # the 60 px wide boxes are left out
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="holds no subset") as exc:
        default_subsets("hint", tmp_path / "empty")
    assert exc.value.field == "--root"


# ------------------------------------------------------------------------- COCO-WholeBody, per hand

def coco_mixed(tmp_path: Path) -> tuple[Path, Path]:
    """Three hands as in jin-s13/COCO-WholeBody's val file: integer flags, float scores, both in one person."""
    import cv2

    img_dir = tmp_path / "val2017"
    img_dir.mkdir()
    cv2.imwrite(str(img_dir / "1.jpg"), np.full((120, 160, 3), 90, np.uint8))
    flags = [2, 1, 0] * 7                              # JSON integers
    scores = [0.0, 0.4, 0.9] * 7                       # JSON floats: confidences
    assert sum(scores) > 0

    def kpts(v):
        return [c for k, vis in enumerate(v) for c in (20.0 + k, 30.0 + k, vis)]
    anns = [
        {"id": 1, "image_id": 1, "righthand_valid": True, "righthand_box": [10, 10, 50, 60],
         "righthand_kpts": kpts(flags), "lefthand_valid": True, "lefthand_box": [80, 20, 40, 40],
         "lefthand_kpts": kpts(scores)},
        {"id": 2, "image_id": 1, "righthand_valid": True, "righthand_box": [60, 40, 40, 40],
         "righthand_kpts": kpts([2] * 21), "lefthand_valid": False},
    ]
    path = tmp_path / "wholebody_val.json"
    path.write_text(json.dumps({"images": [{"id": 1, "file_name": "1.jpg"}], "annotations": anns}))
    return path, img_dir


def test_coco_mixed_file_is_read_per_hand_with_scores_masked(tmp_path):
    path, img_dir = coco_mixed(tmp_path)
    with pytest.warns(DatasetWarning, match="2 hands with integer flags 0/1/2 and 1 with float scores.*masked out"):
        ds = CocoWholeBodyHands(path, img_dir)  # the old code raised "flags ... fit neither"
    assert len(ds) == 2 and ds.hand_kinds["val2017"] == {"flags": 2, "scores": 1}
    assert ds.report.counts["val2017"]["score_masked"] == 1 and ds.flag_convention == "mixed"
    first = ds[0]
    np.testing.assert_array_equal(first["target"].numpy(), np.array([2, 1, 0] * 7) == 2)
    np.testing.assert_array_equal(first["mask"].numpy(), np.array([2, 1, 0] * 7) > 0)
    # Opting in reads the scores with the threshold; forcing 'coco' refuses to round them.
    assert len(CocoWholeBodyHands(path, img_dir, score_hands="threshold", warn=False)) == 3
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        forced = CocoWholeBodyHands(path, img_dir, flag_convention="coco")
    assert len(forced) == 2 and forced.report.counts["val2017"]["malformed"] == 1
    assert "not rounded" in next(p[3] for p in forced.report.problems if p[1] == "malformed")
    with pytest.raises(AnnotationError, match="not rounded"):
        CocoWholeBodyHands(path, img_dir, flag_convention="coco", strict=True)
