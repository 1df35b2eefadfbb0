"""Visibility metrics: AP, mAP, F1, precision/recall, ROC-AUC, calibration error, threshold sweeps.

The definitions follow the published Hand Visibility Detector evaluation
(positive class = visible, ``valid = mask > 0.5``, ``pred = prob >= threshold``):

- accuracy: micro mean of ``pred == target`` over valid (sample, joint) pairs;
- precision / recall / f1: micro over valid pairs, ``P = tp / max(tp + fp, 1)``,
  ``R = tp / max(tp + fn, 1)``, ``F1 = 2PR / max(P + R, 1e-9)``;
- mAP: per joint, the average precision of its valid entries; a joint with fewer
  than 2 valid entries or a single class is skipped; the mean of the rest, NaN if none;
- roc_auc / pr_auc: ROC-AUC and average precision of the flattened valid pairs,
  NaN when only one class is present;
- within_hand_auc: the ROC-AUC of each hand's own valid joints, averaged over the
  hands that have both classes (NaN if none). mAP and the pooled ROC-AUC mostly
  reward telling hands apart (a hard hand scores lower everywhere); this one asks
  whether the model knows *which* joints of a hand are hidden.
- ap_occluded: the average precision of the *occluded* class over the flattened valid
  pairs (score ``1 - prob``, positive = occluded). Where most joints are visible (real
  photos) the visible class's AP is near 1 whatever the model does; this one is not.
- ece: expected calibration error, ``sum_b (n_b / n) |mean prob_b - fraction visible_b|``
  over ``CALIBRATION_BINS`` (10) equal-width bins of the predicted visible probability,
  over the valid pairs. Ranking metrics cannot see a model that is right about the order
  and wrong about the probabilities (a threshold of 0.5 then calls the wrong joints).
- f1_all_visible: the F1 of calling every valid joint visible, ``2 V / (n + V)`` with V
  the visible count: the baseline a model's ``f1`` has to beat (it is high where few
  joints are hidden).

Average precision and ROC-AUC are computed exactly as scikit-learn's
``average_precision_score`` (step-wise sum ``sum_k (R_k - R_{k-1}) P_k`` over
distinct score thresholds, no interpolation) and ``roc_auc_score`` (trapezoid
over distinct thresholds, so tied scores form one diagonal step). scikit-learn
itself is not needed; the tests compare against it.
"""
from __future__ import annotations

import warnings
from typing import Iterable, Mapping

import numpy as np

from handvis._check import check_array, check_number
from handvis.errors import ShapeError
from handvis.joints import VISIBLE_THRESHOLD

DEFAULT_THRESHOLDS = np.arange(0.1, 0.91, 0.05)
CALIBRATION_BINS = 10
METRIC_KEYS = ("mAP", "f1", "precision", "recall", "accuracy", "roc_auc", "pr_auc", "within_hand_auc",
               "ap_occluded", "ece", "f1_all_visible")


# ---------------------------------------------------------------- binary curves
def _binary_counts(scores, labels) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cumulative true/false positives at each distinct score, highest score first.

    Returns (tps, fps, thresholds), each (T,), with T the number of distinct scores.
    """
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    y = np.asarray(labels).reshape(-1)
    if s.shape != y.shape:
        raise ShapeError(f"scores {s.shape} and labels {y.shape} differ in size", field="labels")
    y = (y > 0.5).astype(np.int64)
    # Stable descending sort, as scikit-learn: ties keep one group whichever way they are ordered.
    order = np.argsort(s, kind="mergesort")[::-1]
    s, y = s[order], y[order]
    last_of_group = np.r_[np.flatnonzero(np.diff(s)), s.size - 1] if s.size else np.zeros(0, np.int64)
    tps = np.cumsum(y)[last_of_group]
    fps = (last_of_group + 1) - tps
    return tps, fps, s[last_of_group]


def precision_recall_curve(scores, labels) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Precision and recall at each distinct threshold (scikit-learn's convention).

    Args:
        scores: (N,) scores, higher = more likely visible.
        labels: (N,) 0/1 targets.
    Returns:
        precision (T+1,), recall (T+1,) with recall decreasing and a final (P=1, R=0)
        point, and thresholds (T,) increasing.
    """
    tps, fps, thr = _binary_counts(scores, labels)
    if tps.size == 0:
        return np.ones(1), np.zeros(1), np.zeros(0)
    precision = tps / np.maximum(tps + fps, 1)
    recall = tps / tps[-1] if tps[-1] > 0 else np.full(tps.shape, np.nan)
    return np.r_[precision[::-1], 1.0], np.r_[recall[::-1], 0.0], thr[::-1]


def average_precision(scores, labels) -> float:
    """Step-wise average precision (scikit-learn ``average_precision_score``); NaN without positives."""
    tps, fps, _ = _binary_counts(scores, labels)
    if tps.size == 0 or tps[-1] == 0:
        return float("nan")
    precision = tps / (tps + fps)
    recall = tps / tps[-1]
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def roc_curve(scores, labels) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """False and true positive rates at each distinct threshold, starting at (0, 0).

    Returns fpr (T+1,), tpr (T+1,), thresholds (T+1,) decreasing, the first being +inf.
    Rates are NaN where a class is absent.
    """
    tps, fps, thr = _binary_counts(scores, labels)
    tps, fps = np.r_[0, tps], np.r_[0, fps]
    with np.errstate(invalid="ignore", divide="ignore"):
        fpr = fps / fps[-1] if fps[-1] > 0 else np.full(fps.shape, np.nan)
        tpr = tps / tps[-1] if tps[-1] > 0 else np.full(tps.shape, np.nan)
    return fpr, tpr, np.r_[np.inf, thr]


def roc_auc(scores, labels) -> float:
    """Area under the ROC curve (trapezoid, scikit-learn ``roc_auc_score``); NaN with one class."""
    fpr, tpr, _ = roc_curve(scores, labels)
    if fpr.size < 2 or np.isnan(fpr[-1]) or np.isnan(tpr[-1]):
        return float("nan")
    return float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2.0))


# ---------------------------------------------------------------- (N, J) metrics
def _prepare(probs, targets, mask) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """-> probs (N, J) float64, targets (N, J) bool, valid (N, J) bool."""
    p = check_array(probs, None, field="probs")  # a string or a dict is named, not parsed
    t = check_array(targets, None, field="targets")
    if p.ndim == 1:
        p = p[:, None]
    if t.ndim == 1:
        t = t[:, None]
    if p.shape != t.shape:
        raise ShapeError(f"probs {p.shape} and targets {t.shape} must have the same (N, J) shape", field="targets")
    if mask is None:
        valid = np.ones(p.shape, dtype=bool)
    else:
        m = check_array(mask, None, field="mask")
        if m.ndim == 1:
            m = m[:, None]
        if m.shape != p.shape:
            raise ShapeError(f"mask {m.shape} must have the shape of probs {p.shape}", field="mask")
        valid = m > 0.5
    return p, t > 0.5, valid


def valid_pairs(probs, targets, mask=None) -> tuple[np.ndarray, np.ndarray]:
    """The flattened valid (sample, joint) pairs: probs (K,) float64, targets (K,) bool."""
    p, t, valid = _prepare(probs, targets, mask)
    return p[valid], t[valid]


def _counts_at(p: np.ndarray, t: np.ndarray, thresholds: np.ndarray) -> tuple[np.ndarray, ...]:
    """tp, fp, fn, tn (K,) for 1-D valid probs/targets at each of K thresholds."""
    pred = p[None, :] >= thresholds[:, None]
    tp = np.sum(pred & t[None], axis=1)
    fp = np.sum(pred & ~t[None], axis=1)
    fn = np.sum(~pred & t[None], axis=1)
    tn = np.sum(~pred & ~t[None], axis=1)
    return tp, fp, fn, tn


def _prf(tp, fp, fn, tn) -> dict[str, np.ndarray]:
    tp, fp, fn, tn = (np.asarray(x, dtype=np.float64) for x in (tp, fp, fn, tn))
    precision = tp / np.maximum(tp + fp, 1)
    recall = tp / np.maximum(tp + fn, 1)
    f1 = 2 * precision * recall / np.maximum(precision + recall, 1e-9)
    total = tp + fp + fn + tn
    with np.errstate(invalid="ignore", divide="ignore"):
        accuracy = np.where(total > 0, (tp + tn) / np.maximum(total, 1), np.nan)
    return {"f1": f1, "precision": precision, "recall": recall, "accuracy": accuracy}


def per_joint_ap(probs, targets, mask=None) -> np.ndarray:
    """(J,) average precision per joint over its valid entries; NaN where it is undefined
    (fewer than 2 valid entries or a single class)."""
    p, t, valid = _prepare(probs, targets, mask)
    out = np.full(p.shape[1], np.nan)
    for j in range(p.shape[1]):
        pj, tj = p[valid[:, j], j], t[valid[:, j], j]
        if pj.size < 2 or tj.all() or not tj.any():
            continue
        out[j] = average_precision(pj, tj)
    return out


def within_hand_auc(probs, targets, mask=None) -> tuple[float, int]:
    """(mean ROC-AUC over hands with both classes among their valid joints, number of such hands).

    probs, targets, mask: (N, J). NaN and 0 when no hand has both classes.
    """
    p, t, valid = _prepare(probs, targets, mask)
    aucs = []
    for i in range(p.shape[0]):
        ti = t[i, valid[i]]
        if ti.any() and not ti.all():
            aucs.append(roc_auc(p[i, valid[i]], ti))
    return (float(np.mean(aucs)) if aucs else float("nan")), len(aucs)


def visibility_metrics(probs, targets, mask=None, threshold: float = VISIBLE_THRESHOLD) -> dict:
    """All headline metrics of the paper for one set of predictions.

    Args:
        probs: (N, J) visibility probabilities.
        targets: (N, J) 1 = visible, 0 = occluded or outside.
        mask: (N, J) 1 = label valid (None: all valid).
        threshold: binarisation threshold for accuracy / precision / recall / f1.
    Returns:
        dict with floats ``mAP, f1, precision, recall, accuracy, roc_auc, pr_auc,
        within_hand_auc, ap_occluded, ece, f1_all_visible`` (module doc), ``n_within_hand``
        (hands with both classes), ``per_joint_ap`` (J,), ``n`` (the number of samples N)
        and ``n_labelled`` / ``n_occluded`` (valid pairs, and the occluded ones among them).
    """
    threshold = check_number(threshold, "threshold", minimum=0.0, maximum=1.0)
    p, t, valid = _prepare(probs, targets, mask)
    pv, tv = p[valid], t[valid]
    counts = _counts_at(pv, tv, np.asarray([threshold], dtype=np.float64))
    prf = {k: float(v[0]) for k, v in _prf(*counts).items()}
    ap = per_joint_ap(p, t, valid)
    finite = ap[np.isfinite(ap)]
    two_classes = tv.any() and not tv.all()
    within, n_within = within_hand_auc(p, t, valid)
    return {
        "mAP": float(finite.mean()) if finite.size else float("nan"),
        **prf,
        "roc_auc": roc_auc(pv, tv) if two_classes else float("nan"),
        "pr_auc": average_precision(pv, tv) if two_classes else float("nan"),
        "within_hand_auc": within,
        "ap_occluded": average_precision(1.0 - pv, ~tv) if two_classes else float("nan"),
        "ece": expected_calibration_error(pv, tv),
        "f1_all_visible": f1_all_visible(tv),
        "n_within_hand": n_within,
        "per_joint_ap": ap,
        "n": int(p.shape[0]),
        "n_labelled": int(tv.size),
        "n_occluded": int((~tv).sum()),
    }


def f1_all_visible(targets, mask=None) -> float:
    """F1 of calling every valid joint visible: 2 V / (n + V) (V visible of n); NaN without joints."""
    t = np.asarray(targets, dtype=np.float64).reshape(-1) > 0.5
    if mask is not None:
        t = t[np.asarray(mask, dtype=np.float64).reshape(-1) > 0.5]
    return float(2 * t.sum() / (t.size + t.sum())) if t.size else float("nan")


def threshold_sweep(probs, targets, mask=None, thresholds=DEFAULT_THRESHOLDS) -> dict[str, np.ndarray]:
    """Micro f1, precision, recall and accuracy at each threshold (the paper's F1-vs-threshold figure).

    Returns a dict of (K,) arrays: ``threshold, f1, precision, recall, accuracy``.
    """
    p, t, valid = _prepare(probs, targets, mask)
    thr = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    out = _prf(*_counts_at(p[valid], t[valid], thr))
    return {"threshold": thr, **out}


def calibration_bins(probs, targets, mask=None, n_bins: int = CALIBRATION_BINS) -> dict[str, np.ndarray]:
    """Reliability-diagram data: equal-width probability bins on [0, 1].

    Returns ``edges`` (n_bins+1,), and per bin (n_bins,) ``confidence`` (mean prob),
    ``frequency`` (fraction visible) and ``count``; empty bins hold NaN and count 0.
    A probability of exactly 1 falls in the last bin.
    """
    p, t, valid = _prepare(probs, targets, mask)
    pv, tv = p[valid], t[valid].astype(np.float64)
    idx = np.clip(np.floor(pv * n_bins).astype(np.int64), 0, n_bins - 1)
    count = np.bincount(idx, minlength=n_bins).astype(np.float64)
    sum_p = np.bincount(idx, weights=pv, minlength=n_bins)
    sum_t = np.bincount(idx, weights=tv, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        conf = np.where(count > 0, sum_p / np.maximum(count, 1), np.nan)
        freq = np.where(count > 0, sum_t / np.maximum(count, 1), np.nan)
    return {"edges": np.linspace(0.0, 1.0, n_bins + 1), "confidence": conf, "frequency": freq,
            "count": count.astype(np.int64)}


def expected_calibration_error(probs, targets, mask=None, n_bins: int = CALIBRATION_BINS) -> float:
    """ECE = sum_b (n_b / n) |mean prob_b - fraction visible_b| over equal-width bins; NaN if empty."""
    bins = calibration_bins(probs, targets, mask, n_bins)
    n = bins["count"].sum()
    if n == 0:
        return float("nan")
    used = bins["count"] > 0
    gap = np.abs(bins["confidence"][used] - bins["frequency"][used])
    return float(np.sum(bins["count"][used] / n * gap))


def aggregate_seeds(results: Iterable[Mapping], ddof: int = 0) -> dict[str, tuple]:
    """Mean and standard deviation over runs with different seeds.

    Every key whose values are numbers (or equal-shaped arrays) in all runs is
    aggregated; NaNs are ignored (``nanmean``/``nanstd``). ``ddof=0`` is numpy's
    population std; pass ``ddof=1`` for the sample std.
    Returns {key: (mean, std)} with floats, or arrays for array-valued keys.
    """
    results = list(results)
    if not results:
        return {}
    out: dict[str, tuple] = {}
    for key in results[0]:
        try:
            values = np.stack([np.asarray(r[key], dtype=np.float64) for r in results])
        except (KeyError, TypeError, ValueError):
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices: mean NaN is the answer
            mean = np.nanmean(values, axis=0)
            std = np.nanstd(values, axis=0, ddof=ddof) if len(results) > ddof else np.full(mean.shape, np.nan)
        if mean.ndim == 0:
            out[key] = (float(mean), float(std))
        else:
            out[key] = (mean, std)
    return out

