"""`handvis evaluate` on renders: how often each kind of hidden joint is called visible."""
import json

import numpy as np
import pytest

from handvis.data import build_dataset
from handvis.evaluation.evaluate import (SubsetPredictions, called_visible_by_label, metrics_table, renderer_labels,
                              write_tables)
from handvis.synth.writer import write_hint_dataset
from tests.colour_task import write_task


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    root = tmp_path_factory.mktemp("renders")
    write_hint_dataset(root, 8, seed=3, size=128, val_frac=0.0, test_frac=0.0, quality=80)
    return root


def _dataset(root, subset="TRAIN_synth_img"):
    return build_dataset("hint", root, subsets=[subset], augment="none", min_bbox_side=1)


def test_renderer_labels_are_read_from_the_annotations(renders):
    ds = _dataset(renders)
    labels = renderer_labels(ds)
    assert labels is not None and set(labels) == set(ds.sample_ids())
    for rec in ds.records:
        written = json.loads(open(rec.source).read())["labels"]
        assert labels[rec.id].tolist() == written
        # The coarse target the trainer uses agrees with the finer labels.
        assert np.array_equal(rec.target.astype(bool), labels[rec.id] == "visible")


def test_datasets_without_renderer_labels_give_none(tmp_path, renders):
    write_task(tmp_path, "TEST_gen_img", 4, seed=0)
    assert renderer_labels(_dataset(tmp_path, "TEST_gen_img")) is None
    # A labels field that is not the renderer's (an unknown name) is not read either.
    ds = _dataset(renders)
    rec = ds.records[0]
    obj = json.loads(open(rec.source).read())
    obj["labels"][0] = "hidden"
    (tmp_path / "bad.json").write_text(json.dumps(obj))
    rec.source = str(tmp_path / "bad.json")
    assert renderer_labels(ds) is None


def test_called_visible_by_label_counts_each_kind():
    probs = np.array([[0.9, 0.2, 0.7, 0.4], [0.6, 0.6, 0.1, 0.5]])
    kinds = np.array([["visible", "self_occluded", "object_occluded", "visible"],
                      ["visible", "self_occluded", "self_occluded", "outside"]])
    got = called_visible_by_label(probs, kinds, 0.5)
    assert got == {"visible": {"called_visible": pytest.approx(2 / 3), "n": 3},
                   "self_occluded": {"called_visible": pytest.approx(1 / 3), "n": 3},
                   "object_occluded": {"called_visible": 1.0, "n": 1},
                   "outside": {"called_visible": 1.0, "n": 1}}


def _predictions(ds, rng):
    lab = ds.labels()
    n = len(lab["id"])
    return SubsetPredictions(rng.random((n, 21)), lab["target"], lab["mask"], np.array(lab["id"]))


def test_tables_report_the_rates_per_subset_and_overall(renders, tmp_path):
    ds = _dataset(renders)
    rng = np.random.default_rng(0)
    result = {"a": {"X": _predictions(ds, rng)}, "b": {"X": _predictions(ds, rng)}}
    kinds = renderer_labels(ds)
    table = metrics_table(result, labels={"X": kinds})
    for model, preds in result.items():
        row = table["per_model"][model]["X"]["called_visible_by_label"]
        stacked = np.stack([kinds[i] for i in preds["X"].ids])
        for k, v in row.items():
            assert v["n"] == int((stacked == k).sum())
            assert v["called_visible"] == pytest.approx(float((preds["X"].probs[stacked == k] >= 0.5).mean()))
        assert table["per_model"][model]["overall"]["called_visible_by_label"] == row
    write_tables(table, tmp_path)
    md = (tmp_path / "metrics.md").read_text()
    assert "by the renderer's label" in md
    visible = [table["per_model"][m]["X"]["called_visible_by_label"]["visible"]["called_visible"] for m in "ab"]
    assert f"{100 * np.mean(visible):.1f} %" in md
    for model in "ab":  # two models: each one's own row, not only their mean
        assert f"| {model} | X | " in md and f"{table['per_model'][model]['X']['mAP']:.3f}" in md
    # Without labels (real data) the section is left out, not filled with zeros.
    plain = metrics_table(result)
    assert "called_visible_by_label" not in plain["per_model"]["a"]["X"]
    write_tables(plain, tmp_path / "plain")
    assert "renderer" not in (tmp_path / "plain" / "metrics.md").read_text()


def test_models_of_the_same_folder_name_are_told_apart_by_their_parents(tmp_path):
    from handvis.cli.evaluate import model_labels

    for run in ("run2", "run3"):
        (tmp_path / run / "seed0").mkdir(parents=True)
    a, b = str(tmp_path / "run2" / "seed0"), str(tmp_path / "run3" / "seed0")
    assert model_labels([a, b, "lite"]) == ["run2/seed0", "run3/seed0", "lite"]
    assert model_labels(["lite", "lite"]) == ["lite", "lite_"]


def test_tables_have_calibration_columns_and_the_all_visible_baseline(tmp_path):
    """ECE and AP of the occluded class are columns of every table; the baseline row scores p = 1
    (its F1 is 2V / (n + V), its ECE the occluded share); the reliability diagram is written."""
    t = np.zeros((4, 21), np.float32)
    t[:, :15] = 1                                                      # 60 visible, 24 occluded
    m = np.ones_like(t)
    m[0, :] = 0                                                        # one hand unlabelled
    probs = np.where(t > 0, 0.75, 0.35)                                # bins 7 and 3, gaps 0.25 / 0.35
    result = {"a": {"X": SubsetPredictions(probs, t, m, np.array(["h0", "h1", "h2", "h3"]))}}
    table = metrics_table(result)
    row = table["per_model"]["a"]["X"]
    assert row["ece"] == pytest.approx((45 * 0.25 + 18 * 0.35) / 63)
    assert row["ap_occluded"] == pytest.approx(1.0) and row["n_labelled"] == 63 and row["n_occluded"] == 18
    base = table["baseline"]["X"]
    assert base["f1_all_visible"] == pytest.approx(2 * 45 / (63 + 45)) == base["f1"]
    assert base["ece"] == pytest.approx(18 / 63)
    write_tables(table, tmp_path)
    md = (tmp_path / "metrics.md").read_text()
    assert "Baseline: every labelled joint called visible" in md and "ap_occluded" in md and "| ece |" in md
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"ece", "ap_occluded", "f1_all_visible"} <= set(header)
    pytest.importorskip("matplotlib")
    from handvis.evaluation.evaluate import write_plots

    paths = write_plots(result, table, tmp_path / "plots", num_examples=0)
    cal = tmp_path / "plots" / "calibration.png"
    assert cal in paths and cal.stat().st_size > 1000
