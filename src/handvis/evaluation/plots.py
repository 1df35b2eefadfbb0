"""Metric plots: PR and ROC curves, F1 vs threshold, per-joint AP, reliability diagram, example crops.

matplotlib is imported inside the functions (Agg backend, no display needed), so
the package works without it. Every function writes its figure atomically and
returns the path. Curve figures follow the published evaluation: micro curves,
one line per subset plus "overall", at most 300 points, 6 x 6 inches at 120 dpi.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np

from handvis import metrics as M
from handvis.io.atomic import atomic_path
from handvis.joints import BONES, JOINT_NAMES
from handvis.inference.overlays import vis_color  # the one colour map of overlays and plots (colour-blind safe)

MAX_CURVE_POINTS = 300
FIGSIZE = (6, 6)
DPI = 120

Curves = Mapping[str, tuple]  # name -> (probs (N, J), targets (N, J), mask (N, J) or None)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=fmt, dpi=DPI, bbox_inches="tight")
    _pyplot().close(fig)
    return path


def thin(*arrays: np.ndarray, max_points: int = MAX_CURVE_POINTS) -> list[np.ndarray]:
    """Keep at most ``max_points`` evenly spaced points of equal-length curves (first and last kept)."""
    n = len(arrays[0])
    if n <= max_points:
        return list(arrays)
    idx = np.unique(np.linspace(0, n - 1, max_points).round().astype(int))
    return [a[idx] for a in arrays]


def _two_class_pairs(curves: Curves):
    """(name, scores, labels) of the valid pairs of each entry that has both classes (a curve needs both)."""
    for name, (probs, targets, mask) in curves.items():
        p, t = M.valid_pairs(probs, targets, mask)
        if t.any() and not t.all():
            yield name, p, t


def _curve_axes(title: str, xlabel: str, ylabel: str):
    """A figure and axes with the shared look of the PR and ROC plots."""
    fig, ax = _pyplot().subplots(figsize=FIGSIZE)
    ax.set(xlabel=xlabel, ylabel=ylabel, xlim=(0, 1), ylim=(0, 1.02), title=title)
    ax.grid(alpha=0.3)
    return fig, ax


def plot_pr_curves(curves: Curves, path: str | Path, title: str = "Precision-recall (micro)") -> Path:
    """Micro precision-recall curve per entry of ``curves``; the legend gives each one's AP."""
    fig, ax = _curve_axes(title, "recall", "precision")
    for name, p, t in _two_class_pairs(curves):
        precision, recall = thin(*M.precision_recall_curve(p, t)[:2])
        ax.step(recall, precision, where="post", label=f"{name} (AP {M.average_precision(p, t):.3f})")
    ax.legend(loc="lower left", fontsize=8)
    return _save(fig, path)


def plot_roc_curves(curves: Curves, path: str | Path, title: str = "ROC (micro)") -> Path:
    """Micro ROC curve per entry of ``curves``; the legend gives each one's AUC."""
    fig, ax = _curve_axes(title, "false positive rate", "true positive rate")
    for name, p, t in _two_class_pairs(curves):
        fpr, tpr = thin(*M.roc_curve(p, t)[:2])
        ax.plot(fpr, tpr, label=f"{name} (AUC {M.roc_auc(p, t):.3f})")
    ax.plot([0, 1], [0, 1], color="0.7", lw=0.8, ls=":")
    ax.legend(loc="lower right", fontsize=8)
    return _save(fig, path)


def plot_threshold_sweep(sweeps: Mapping, path: str | Path, title: str = "F1 vs threshold") -> Path:
    """F1 (and, for a single sweep, precision and recall) against the binarisation threshold.

    ``sweeps`` is one ``metrics.threshold_sweep`` result, or ``{name: sweep}`` for several models.
    """
    if "threshold" in sweeps:
        sweeps = {"": sweeps}
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    single = len(sweeps) == 1
    for name, sw in sweeps.items():
        thr = np.asarray(sw["threshold"], dtype=float)
        label = f"{name} " if name else ""
        ax.plot(thr, np.asarray(sw["f1"]), marker="o", ms=3, label=f"{label}F1")
        if single:
            ax.plot(thr, np.asarray(sw["precision"]), ls="--", label=f"{label}precision")
            ax.plot(thr, np.asarray(sw["recall"]), ls="--", label=f"{label}recall")
    ax.set(xlabel="threshold", ylabel="score", xlim=(0.05, 0.95), title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_per_joint_ap(per_joint_ap, path: str | Path, labels: Sequence[str] | None = None,
                      title: str = "AP per joint") -> Path:
    """Bars of AP per joint: ``per_joint_ap`` (J,) or (M, J) for M models (``labels`` names them)."""
    ap = np.atleast_2d(np.asarray(per_joint_ap, dtype=float))
    n_models, n_joints = ap.shape
    labels = list(labels) if labels is not None else [f"model {k}" for k in range(n_models)]
    names = list(JOINT_NAMES) if n_joints == len(JOINT_NAMES) else [str(j) for j in range(n_joints)]
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4))
    width = 0.8 / n_models
    x = np.arange(n_joints)
    for k in range(n_models):
        ax.bar(x + (k - (n_models - 1) / 2) * width, np.nan_to_num(ap[k], nan=0.0), width,
               label=labels[k] if n_models > 1 else None)
    ax.set_xticks(x, names, rotation=60, ha="right", fontsize=8)
    ax.set(ylabel="AP", ylim=(0, 1), title=title)
    ax.grid(axis="y", alpha=0.3)
    if n_models > 1:
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_calibration(probs, targets, mask, path: str | Path, n_bins: int = M.CALIBRATION_BINS,
                     title: str = "Reliability diagram") -> Path:
    """Reliability diagram: the fraction visible against the mean predicted probability per
    equal-width bin (bars over the bins, dots at the bins' mean prediction), each bin's count of
    joints written above it and drawn as a histogram below, the ECE in the title."""
    bins = M.calibration_bins(probs, targets, mask, n_bins)
    ece = M.expected_calibration_error(probs, targets, mask, n_bins)
    plt = _pyplot()
    fig, (ax, hist) = plt.subplots(2, 1, figsize=(FIGSIZE[0], FIGSIZE[1] * 1.3), sharex=True,
                                   gridspec_kw={"height_ratios": [3, 1]})
    edges = bins["edges"]
    used = bins["count"] > 0
    ax.bar(edges[:-1][used], bins["frequency"][used], width=np.diff(edges)[used], align="edge",
           edgecolor="k", alpha=0.7, label="fraction visible")
    ax.plot([0, 1], [0, 1], color="0.5", ls="--", label="perfect calibration")
    ax.plot(bins["confidence"][used], bins["frequency"][used], "o-", color="C1", ms=3,
            label="at the bin's mean prediction")
    for lo, width, freq, n in zip(edges[:-1][used], np.diff(edges)[used], bins["frequency"][used],
                                  bins["count"][used]):
        ax.text(lo + width / 2, min(freq + 0.02, 0.97), str(int(n)), ha="center", va="bottom", fontsize=7)
    ax.set(ylabel="fraction visible", xlim=(0, 1), ylim=(0, 1.05),
           title=f"{title} (ECE {ece:.3f}, {int(bins['count'].sum())} joints)")
    ax.legend(loc="upper left", fontsize=8)
    hist.bar(edges[:-1], bins["count"], width=np.diff(edges), align="edge", edgecolor="k", color="0.6")
    hist.set(xlabel="predicted visible probability", ylabel="joints")
    return _save(fig, path)


def draw_gt_pred(crop: np.ndarray, target, prob, keypoints=None, mask=None) -> np.ndarray:
    """One GT | Pred panel: (S, 2S, 3) uint8 RGB.

    With ``keypoints`` (21, 2) crop pixels the joints are drawn on the crop (bones in grey);
    without them a strip of 21 coloured cells under each half shows the joints in order.
    Colours: ``viz.vis_color`` (blue visible, vermillion occluded); masked GT joints are grey.
    """
    crop = np.ascontiguousarray(crop, dtype=np.uint8)
    s = crop.shape[0]
    target = np.asarray(target, dtype=float).reshape(-1)
    prob = np.asarray(prob, dtype=float).reshape(-1)
    mask = np.ones_like(target) if mask is None else np.asarray(mask, dtype=float).reshape(-1)
    halves = []
    for values, name in ((target, "GT"), (prob, "Pred")):
        img = crop.copy()
        colors = [vis_color(v) if (name == "Pred" or m > 0.5) else (128, 128, 128) for v, m in zip(values, mask)]
        if keypoints is not None and np.isfinite(np.asarray(keypoints)).any():
            kp = np.asarray(keypoints, dtype=float)
            for a, b in BONES:
                if np.isfinite(kp[[a, b]]).all():
                    cv2.line(img, tuple(int(round(c)) for c in kp[a]), tuple(int(round(c)) for c in kp[b]),
                             (200, 200, 200), 1, cv2.LINE_AA)
            for j, c in enumerate(colors):
                if np.isfinite(kp[j]).all():
                    cv2.circle(img, tuple(int(round(v)) for v in kp[j]), max(s // 64, 2), c, -1, cv2.LINE_AA)
        else:
            cell = s / len(colors)
            band = max(s // 16, 4)
            for j, c in enumerate(colors):
                cv2.rectangle(img, (int(j * cell), s - band), (int((j + 1) * cell) - 1, s - 1), c, -1)
        cv2.putText(img, name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        halves.append(img)
    return np.concatenate(halves, axis=1)


def plot_examples(crops: np.ndarray, targets, probs, path: str | Path, keypoints=None, masks=None,
                  columns: int = 2) -> Path:
    """A grid of GT | Pred panels (``draw_gt_pred``) for N crops (N, S, S, 3) uint8, saved as an image."""
    crops = np.asarray(crops)
    n = len(crops)
    panels = [draw_gt_pred(crops[i], np.asarray(targets)[i], np.asarray(probs)[i],
                           None if keypoints is None else np.asarray(keypoints)[i],
                           None if masks is None else np.asarray(masks)[i]) for i in range(n)]
    columns = max(1, min(columns, n))
    rows = -(-n // columns)
    h, w = panels[0].shape[:2]
    grid = np.full((rows * h + (rows - 1) * 4, columns * w + (columns - 1) * 4, 3), 255, np.uint8)
    for i, panel in enumerate(panels):
        r, c = divmod(i, columns)
        grid[r * (h + 4): r * (h + 4) + h, c * (w + 4): c * (w + 4) + w] = panel
    return save_image(grid, path)


def save_image(rgb: np.ndarray, path: str | Path) -> Path:
    """Write an RGB uint8 image atomically (format from the suffix)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"cannot write image {path}")
    return path
