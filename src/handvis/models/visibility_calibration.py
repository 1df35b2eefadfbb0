"""Visibility calibration: an affine map of a model's visible logits, stored with the model.

A head trained only on renders gives probabilities calibrated on renders, whose joints are 43 %
hidden (random poses and views); in photos of hands far fewer are (15 % of the labelled joints of
``real-hands/readable.jsonl``).  Where the evidence in a crop is weak the head falls back on the
renders' prior, so on real photos it is too pessimistic (docs/calibration.md).  The correction for a
change of prior alone is a constant added to every logit (Bayes' rule: the log-odds of the new
prior minus those of the old); ``VisibilityCalibration`` holds that constant, and optionally a scale
(a temperature), for the ``visible`` output only (presence is not touched).

It is part of the model: ``config.json`` of a model folder holds it (``visibility_calibration``),
``load_folder`` attaches it to the net, and ``VisibilityNet.head_outputs`` applies it, so predict,
the JSON ``visible`` flags, overlays, video, the MediaPipe add-on, the web demo, capture, evaluate
and exported files all see the calibrated probabilities.  ``net.calibration = None`` gives the head's
own (render-calibrated) logits.  A monotone map changes no ranking: mAP, ROC-AUC and within-hand
ROC-AUC stay as they are; F1 at 0.5 and the expected calibration error move.

``fit_bias`` fits the constant by maximum likelihood; ``cross_validated`` gives leave-one-group-out
logits (one group = one hand), the figures to report when the constant is fitted on labelled hands.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from handvis.errors import CheckpointError

CONFIG_KEY = "visibility_calibration"


@dataclass(frozen=True)
class VisibilityCalibration:
    """``logit' = scale * logit + bias`` on the visible output; ``fitted`` records how it was fitted."""

    bias: float = 0.0
    scale: float = 1.0
    fitted: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        for name in ("bias", "scale"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if self.scale <= 0:
            raise ValueError(f"scale must be positive (a monotone map), got {self.scale!r}")

    def apply(self, logits: torch.Tensor) -> torch.Tensor:
        """Visible logits (..., 21) -> calibrated logits, same shape and dtype."""
        if self.scale == 1.0:
            return logits + self.bias
        return logits * self.scale + self.bias

    def to_dict(self) -> dict[str, Any]:
        return {"bias": float(self.bias), "scale": float(self.scale), "fitted": dict(self.fitted)}

    @classmethod
    def from_config(cls, config: dict, path=None) -> "VisibilityCalibration | None":
        """The calibration a model folder's config.json holds, or None without one."""
        raw = config.get(CONFIG_KEY)
        if raw is None:
            return None
        if not isinstance(raw, dict) or not set(raw) <= {"bias", "scale", "fitted"}:
            raise CheckpointError("must be an object with bias, scale (and fitted)", path=path, field=CONFIG_KEY)
        try:
            return cls(bias=raw.get("bias", 0.0), scale=raw.get("scale", 1.0), fitted=dict(raw.get("fitted") or {}))
        except (TypeError, ValueError) as exc:
            raise CheckpointError(str(exc), path=path, field=CONFIG_KEY) from None


def _valid(logits, targets, mask) -> tuple[np.ndarray, np.ndarray]:
    z = np.asarray(logits, np.float64)
    t = np.asarray(targets, np.float64)
    m = np.ones(z.shape, bool) if mask is None else np.asarray(mask, np.float64) > 0.5
    if z.shape != t.shape or z.shape != m.shape:
        raise ValueError(f"logits {z.shape}, targets {t.shape} and mask {m.shape} must have one shape")
    return z[m], t[m] > 0.5


def fit_bias(logits, targets, mask=None, iterations: int = 50) -> float:
    """The constant b maximising the likelihood of sigmoid(logit + b) on the valid joints (Newton's
    method on the concave log-likelihood); at the optimum the mean calibrated probability equals the
    visible rate.  Needs both classes."""
    z, t = _valid(logits, targets, mask)
    if not t.any() or t.all():
        raise ValueError("fitting a bias needs visible and occluded joints")
    b = 0.0
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-(z + b)))
        step = (t.sum() - p.sum()) / max(float((p * (1 - p)).sum()), 1e-12)
        b += float(np.clip(step, -5.0, 5.0))
        if abs(step) < 1e-10:
            break
    return b


def cross_validated(logits, targets, mask, fit: Callable[..., float] = fit_bias) -> tuple[np.ndarray, np.ndarray]:
    """Leave-one-hand-out: for each hand (row) the bias fitted on the other hands, and that hand's
    logits shifted by it.  logits, targets, mask (N, 21) -> (calibrated logits (N, 21), biases (N,))."""
    z = np.asarray(logits, np.float64)
    t, m = np.asarray(targets), np.asarray(mask)
    out, biases = np.empty_like(z), np.empty(len(z))
    for i in range(len(z)):
        rest = np.arange(len(z)) != i
        biases[i] = fit(z[rest], t[rest], m[rest])
        out[i] = z[i] + biases[i]
    return out, biases


__all__ = ["VisibilityCalibration", "fit_bias", "cross_validated", "CONFIG_KEY"]
