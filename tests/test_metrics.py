"""Metrics against scikit-learn (a test-only dependency) on random data with ties, masks and one-class joints."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sklearn import metrics as sk  # a test requirement (requirements/test.txt): missing is a failure

from handvis import metrics as M  # noqa: E402


def _data(seed, n=200, j=21, levels=None, p_mask=0.2):
    rng = np.random.default_rng(seed)
    probs = rng.random((n, j))
    if levels:  # quantise to force many ties
        probs = np.round(probs * levels) / levels
    targets = (rng.random((n, j)) < np.clip(probs + rng.normal(0, 0.3, (n, j)), 0.05, 0.95)).astype(np.float32)
    mask = (rng.random((n, j)) > p_mask).astype(np.float32)
    # joint 3: one class only among valid entries; joint 7: a single valid entry; joint 9: none valid
    targets[:, 3] = 1
    mask[:, 7] = 0
    mask[5, 7] = 1
    mask[:, 9] = 0
    return probs, targets, mask


def _sk_reference(probs, targets, mask, threshold=0.5):
    valid = mask > 0.5
    aps = []
    for j in range(probs.shape[1]):
        pj, tj = probs[valid[:, j], j], targets[valid[:, j], j]
        if len(pj) < 2 or len(np.unique(tj)) < 2:
            continue
        aps.append(sk.average_precision_score(tj, pj))
    pv, tv = probs[valid], targets[valid]
    pred = (pv >= threshold).astype(int)
    tp = int(((pred == 1) & (tv == 1)).sum())
    fp = int(((pred == 1) & (tv == 0)).sum())
    fn = int(((pred == 0) & (tv == 1)).sum())
    P = tp / max(tp + fp, 1)
    R = tp / max(tp + fn, 1)
    within = [sk.roc_auc_score(targets[i, valid[i]], probs[i, valid[i]]) for i in range(len(probs))
              if len(np.unique(targets[i, valid[i]])) == 2]
    return {
        "within_hand_auc": float(np.mean(within)) if within else math.nan,
        "mAP": float(np.mean(aps)) if aps else math.nan,
        "precision": P, "recall": R, "f1": 2 * P * R / max(P + R, 1e-9),
        "accuracy": float((pred == tv).mean()),
        "roc_auc": sk.roc_auc_score(tv, pv), "pr_auc": sk.average_precision_score(tv, pv),
        "sk_f1": sk.f1_score(tv, pred, zero_division=0),
        "ap_occluded": sk.average_precision_score(1 - tv, 1 - pv),
        "f1_all_visible": sk.f1_score(tv, np.ones_like(tv)),
        "ece": _ece_loop(pv.astype(np.float64), tv.astype(np.float64), 10),
    }


def _ece_loop(p, t, n_bins):
    """ECE the slow way: one bin at a time, [k/n, (k+1)/n), the last bin closed."""
    total = 0.0
    for k in range(n_bins):
        lo, hi = k / n_bins, (k + 1) / n_bins
        inb = (p >= lo) & ((p < hi) if k < n_bins - 1 else (p <= hi))
        if inb.any():
            total += inb.sum() / p.size * abs(p[inb].mean() - t[inb].mean())
    return total


@pytest.mark.parametrize("seed,levels", [(0, None), (1, 10), (2, 4), (3, 1)])
def test_binary_scores_match_sklearn(seed, levels):
    rng = np.random.default_rng(seed)
    n = 500
    scores = rng.random(n)
    if levels:
        scores = np.round(scores * levels) / levels
    labels = (rng.random(n) < 0.4).astype(int)
    assert abs(M.average_precision(scores, labels) - sk.average_precision_score(labels, scores)) < 1e-12
    assert abs(M.roc_auc(scores, labels) - sk.roc_auc_score(labels, scores)) < 1e-12
    p, r, t = M.precision_recall_curve(scores, labels)
    ps, rs, ts = sk.precision_recall_curve(labels, scores)
    np.testing.assert_allclose(p, ps, atol=1e-12)
    np.testing.assert_allclose(r, rs, atol=1e-12)
    np.testing.assert_allclose(t, ts, atol=1e-12)
    fpr, tpr, thr = M.roc_curve(scores, labels)
    fs, ts_, _ = sk.roc_curve(labels, scores, drop_intermediate=False)
    np.testing.assert_allclose(fpr, fs, atol=1e-12)
    np.testing.assert_allclose(tpr, ts_, atol=1e-12)
    assert thr[0] == np.inf and np.all(np.diff(thr[1:]) < 0)


@pytest.mark.parametrize("seed,levels", [(0, None), (1, 20), (2, 5)])
@pytest.mark.parametrize("threshold", [0.5, 0.3])
def test_visibility_metrics_match_sklearn(seed, levels, threshold):
    probs, targets, mask = _data(seed, levels=levels)
    got = M.visibility_metrics(probs, targets, mask, threshold=threshold)
    ref = _sk_reference(probs, targets, mask, threshold)
    for key in M.METRIC_KEYS:
        assert abs(got[key] - ref[key]) < 1e-12, key
    assert abs(got["f1"] - ref["sk_f1"]) < 1e-9
    assert got["n"] == probs.shape[0]
    assert 0 < got["n_within_hand"] <= probs.shape[0]
    ap = got["per_joint_ap"]
    assert ap.shape == (21,)
    assert np.isnan(ap[[3, 7, 9]]).all()          # one class, one entry, no entry
    assert np.isfinite(np.delete(ap, [3, 7, 9])).all()
    assert abs(np.nanmean(ap) - got["mAP"]) < 1e-12


def test_mask_excludes_entries():
    probs, targets, mask = _data(4)
    # Flipping labels where mask is 0 must change nothing.
    flipped = np.where(mask > 0.5, targets, 1 - targets)
    a = M.visibility_metrics(probs, targets, mask)
    b = M.visibility_metrics(probs, flipped, mask)
    for key in M.METRIC_KEYS:
        assert a[key] == b[key] or (math.isnan(a[key]) and math.isnan(b[key]))
    c = M.visibility_metrics(probs, flipped)  # unmasked: differs
    assert c["accuracy"] != a["accuracy"]


def test_within_hand_auc_ignores_which_hand_scores_lower():
    """Two hands, each ranked perfectly inside itself but hand 1 scores lower everywhere:
    pooled ROC-AUC is poor, the within-hand one is 1; a hand with one class does not count."""
    probs = np.array([[0.9, 0.8, 0.7, 0.6], [0.4, 0.3, 0.2, 0.1], [0.5, 0.5, 0.5, 0.5]])
    targets = np.array([[1, 1, 0, 0], [1, 1, 0, 0], [1, 1, 1, 1]])
    assert M.within_hand_auc(probs, targets) == (1.0, 2)
    assert M.roc_auc(probs[:2].ravel(), targets[:2].ravel()) < 0.8
    mask = np.ones_like(probs)
    mask[0, 2:] = 0                               # hand 0 now has one class among its valid joints
    assert M.within_hand_auc(probs, targets, mask) == (1.0, 1)
    auc, n = M.within_hand_auc(probs[2:], targets[2:])
    assert math.isnan(auc) and n == 0


def test_undefined_cases_are_nan():
    probs = np.random.default_rng(0).random((10, 21))
    got = M.visibility_metrics(probs, np.ones((10, 21)))
    assert math.isnan(got["mAP"]) and math.isnan(got["roc_auc"]) and math.isnan(got["pr_auc"])
    assert got["recall"] == pytest.approx(np.mean(probs >= 0.5))
    assert math.isnan(M.average_precision([0.1, 0.2], [0, 0]))
    assert math.isnan(M.roc_auc([0.1, 0.2], [1, 1]))
    empty = M.visibility_metrics(probs, np.ones((10, 21)), np.zeros((10, 21)))
    assert math.isnan(empty["accuracy"]) and math.isnan(empty["mAP"])


def test_threshold_sweep_matches_pointwise():
    probs, targets, mask = _data(5)
    sweep = M.threshold_sweep(probs, targets, mask)
    assert len(sweep["threshold"]) == 17
    np.testing.assert_allclose(sweep["threshold"][[0, -1]], [0.1, 0.9])
    for k, thr in enumerate(sweep["threshold"]):
        ref = M.visibility_metrics(probs, targets, mask, threshold=thr)
        for key in ("f1", "precision", "recall", "accuracy"):
            assert sweep[key][k] == pytest.approx(ref[key], abs=1e-12)
    assert np.all(np.diff(sweep["recall"]) <= 0)  # raising the threshold never gains recall


def test_expected_calibration_error():
    rng = np.random.default_rng(6)
    p = rng.random((4000, 21))
    calibrated = (rng.random(p.shape) < p).astype(float)
    assert M.expected_calibration_error(p, calibrated) < 0.02
    # Always-confident wrong model: ECE equals mean |p - t|.
    p2 = np.full((10, 21), 0.95)
    t2 = np.zeros((10, 21))
    assert M.expected_calibration_error(p2, t2) == pytest.approx(0.95)
    # Hand-computed two-bin case (n_bins=2): bin0 {0.2, 0.4 | t 0, 1}, bin1 {0.9 | t 1}.
    ece = M.expected_calibration_error(np.array([[0.2], [0.4], [0.9]]), np.array([[0], [1], [1]]), n_bins=2)
    assert ece == pytest.approx(2 / 3 * abs(0.3 - 0.5) + 1 / 3 * abs(0.9 - 1.0))
    bins = M.calibration_bins(np.array([[1.0], [0.0]]), np.array([[1], [0]]), n_bins=15)
    assert bins["count"][0] == 1 and bins["count"][-1] == 1 and bins["count"].sum() == 2


def test_ece_ten_bins_constructed_case():
    """The default is 10 equal-width bins. Hand-built: 100 joints at 0.15 of which 5 visible (bin 1,
    gap 0.10), 300 at 0.85 of which 240 visible (bin 8, gap 0.05), 100 at 0.55, all visible (bin 5,
    gap 0.45); masked joints, whatever their label, count nowhere.
    ECE = (100 * 0.10 + 300 * 0.05 + 100 * 0.45) / 500 = 0.14."""
    p = np.r_[np.full(100, 0.15), np.full(300, 0.85), np.full(100, 0.55), np.full(50, 0.05)]
    t = np.r_[np.arange(100) < 5, np.arange(300) < 240, np.ones(100), np.ones(50)].astype(float)
    mask = np.r_[np.ones(500), np.zeros(50)]
    assert M.CALIBRATION_BINS == 10
    assert M.expected_calibration_error(p[:, None], t[:, None], mask[:, None]) == pytest.approx(0.14)
    bins = M.calibration_bins(p[:, None], t[:, None], mask[:, None])
    assert bins["count"].tolist() == [0, 100, 0, 0, 0, 100, 0, 0, 300, 0]
    np.testing.assert_allclose(bins["frequency"][[1, 5, 8]], [0.05, 1.0, 0.8])
    got = M.visibility_metrics(p[:, None], t[:, None], mask[:, None])
    assert got["ece"] == pytest.approx(0.14)
    assert got["n_labelled"] == 500 and got["n_occluded"] == 95 + 60
    # a model that knows every label exactly is perfectly calibrated; one at the base rate too
    assert M.expected_calibration_error(t[:500, None], t[:500, None]) == 0.0
    rate = t[:500].mean()
    assert M.expected_calibration_error(np.full((500, 1), rate), t[:500, None]) == pytest.approx(0.0, abs=1e-12)


def test_occluded_ap_and_all_visible_baseline():
    """AP of the occluded class ranks by 1 - p; the all-visible F1 is 2V / (n + V)."""
    p = np.array([[0.9, 0.8, 0.3, 0.6, 0.1]])
    t = np.array([[1, 1, 0, 1, 0]])
    got = M.visibility_metrics(p, t)
    # occluded ranked by 1 - p: joints 4 (0.9), 2 (0.7) first: both occluded -> AP 1
    assert got["ap_occluded"] == pytest.approx(1.0)
    swapped = M.visibility_metrics(np.array([[0.9, 0.8, 0.3, 0.1, 0.6]]), t)
    # now 1 - p ranks joint 3 (visible) first, then joint 2 and joint 4: AP = (1/2 + 2/3) / 2
    assert swapped["ap_occluded"] == pytest.approx((1 / 2 + 2 / 3) / 2)
    assert got["f1_all_visible"] == pytest.approx(2 * 3 / (5 + 3))
    assert M.f1_all_visible(t, np.array([[1, 1, 0, 1, 0]])) == pytest.approx(1.0)
    assert math.isnan(M.visibility_metrics(p, np.ones_like(t))["ap_occluded"])


def test_aggregate_seeds():
    runs = [{"mAP": 0.9, "f1": 0.8, "per_joint_ap": np.array([0.5, np.nan]), "name": "x"},
            {"mAP": 0.92, "f1": 0.82, "per_joint_ap": np.array([0.7, np.nan]), "name": "y"},
            {"mAP": 0.94, "f1": float("nan"), "per_joint_ap": np.array([0.6, np.nan]), "name": "z"}]
    agg = M.aggregate_seeds(runs)
    assert agg["mAP"][0] == pytest.approx(0.92)
    assert agg["mAP"][1] == pytest.approx(np.std([0.9, 0.92, 0.94]))
    assert agg["f1"][0] == pytest.approx(0.81)  # NaN ignored
    np.testing.assert_allclose(agg["per_joint_ap"][0][0], 0.6)
    assert np.isnan(agg["per_joint_ap"][0][1])
    assert "name" not in agg
    assert M.aggregate_seeds(runs, ddof=1)["mAP"][1] == pytest.approx(0.02)


def test_package_does_not_import_sklearn():
    import ast
    import inspect
    tree = ast.parse(inspect.getsource(M))
    names = [a.name for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)) for a in n.names]
    mods = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module]
    assert not any("sklearn" in x for x in names + mods)


def test_shape_errors():
    from handvis.errors import ShapeError
    with pytest.raises(ShapeError):
        M.visibility_metrics(np.zeros((3, 21)), np.zeros((3, 20)))
    with pytest.raises(ShapeError):
        M.visibility_metrics(np.zeros((3, 21)), np.zeros((3, 21)), np.zeros((2, 21)))


# ---------------------------------------------------------------- plots
def test_plots_write_files(tmp_path):
    pytest.importorskip("matplotlib")
    from handvis.evaluation import plots

    probs, targets, mask = _data(7, n=120)
    curves = {"a": (probs[:60], targets[:60], mask[:60]), "b": (probs[60:], targets[60:], mask[60:]),
              "overall": (probs, targets, mask)}
    sweep = M.threshold_sweep(probs, targets, mask)
    ap = M.visibility_metrics(probs, targets, mask)["per_joint_ap"]
    written = [
        plots.plot_pr_curves(curves, tmp_path / "pr.png"),
        plots.plot_roc_curves(curves, tmp_path / "roc.jpg"),
        plots.plot_threshold_sweep(sweep, tmp_path / "f1.png"),
        plots.plot_threshold_sweep({"m1": sweep, "m2": sweep}, tmp_path / "f1_two.png"),
        plots.plot_per_joint_ap(np.stack([ap, ap]), tmp_path / "ap.png", labels=["x", "y"]),
        plots.plot_calibration(probs, targets, mask, tmp_path / "cal.png"),
    ]
    for p in written:
        assert p.exists() and p.stat().st_size > 1000
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary files left behind
    import cv2
    assert cv2.imread(str(tmp_path / "roc.jpg")) is not None


def test_thin_curves():
    from handvis.evaluation.plots import thin
    x = np.arange(5000.0)
    (a, b) = thin(x, -x)
    assert len(a) <= 300 and a[0] == 0 and a[-1] == 4999 and np.array_equal(b, -a)


def test_example_panels(tmp_path):
    from handvis.evaluation import plots

    crops = np.full((3, 64, 64, 3), 30, np.uint8)
    targets = np.zeros((3, 21))
    targets[:, :10] = 1
    probs = np.linspace(0, 1, 21)[None].repeat(3, 0)
    panel = plots.draw_gt_pred(crops[0], targets[0], probs[0])
    assert panel.shape == (64, 128, 3)
    band = panel[-2]  # the strip of joint cells at the bottom
    from handvis.inference.overlays import OCCLUDED_COLOR, VISIBLE_COLOR

    assert tuple(band[1]) == VISIBLE_COLOR             # GT joint 0 visible
    assert tuple(band[63]) == OCCLUDED_COLOR           # GT joint 20 occluded
    assert tuple(band[64 + 1]) == OCCLUDED_COLOR and tuple(band[127]) == VISIBLE_COLOR  # Pred 0 -> 1
    kp = np.stack([np.linspace(5, 58, 21), np.full(21, 32.0)], axis=1)
    with_kp = plots.draw_gt_pred(crops[0], targets[0], probs[0], keypoints=kp)
    assert tuple(with_kp[32, int(round(kp[0, 0]))]) == VISIBLE_COLOR
    out = plots.plot_examples(crops, targets, probs, tmp_path / "ex.png", keypoints=np.stack([kp] * 3))
    import cv2
    img = cv2.imread(str(out))
    assert img.shape == (2 * 64 + 4, 2 * 128 + 4, 3)
