"""Visibility calibration: a map of a model's visible logits, stored with the model.

A head trained only on renders gives probabilities calibrated on renders, whose joints are 43 %
hidden (random poses and views); in photos of hands far fewer are (15 % of the labelled joints of
``real-hands/readable.jsonl``).  Where the evidence in a crop is weak the head falls back on the
renders' prior, so on real photos it is too pessimistic (docs/calibration.md).  The correction for a
change of prior alone is a constant added to every logit (Bayes' rule: the log-odds of the new
prior minus those of the old); ``VisibilityCalibration.bias`` is that constant (with an optional
``scale``, a temperature), for the ``visible`` output only (presence is not touched).

For hands whose joints are read at given keypoints (a detector's, predict's default path) a joint-token
model also gets ``geometry_weight`` x the ray cast's own vote (``joint_tokens.geometry_vote``) plus
``geometry_bias``: on renders MediaPipe's depth is poor, so the head learned to give the geometry
little weight; on real hands read at a detector's keypoints it is worth more (measured with
leave-one-hand-out figures in docs/calibration.md), while on renders read at the network's own
landmarks adding it costs ranking.  Unlike the bias this term changes the ranking of joints.

It is part of the model: ``config.json`` of a model folder holds it (``visibility_calibration``),
``load_folder`` attaches it to the net, ``VisibilityNet.head_outputs`` applies the bias and
``VisibilityNet.outputs_and_landmarks`` the keypoint term, so predict, the JSON ``visible`` flags,
overlays, video, the MediaPipe add-on, the web demo, capture, evaluate and exported files all see the
calibrated probabilities.  ``net.calibration = None`` gives the head's own (render-calibrated) logits.

``fit_bias`` fits the constant by maximum likelihood; ``cross_validated`` gives leave-one-group-out
logits (one group = one hand), the figures to report when the constant is fitted on labelled hands
(``tools/fit_visibility_calibration.py`` fits and cross-validates all the numbers).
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
    """``logit' = scale * logit + bias`` on the visible output of every hand; for a hand whose joints
    are read at given keypoints (a detector's: predict's default path) by a joint-token model, plus
    ``geometry_weight * vote + geometry_bias``, with vote the ray cast's own (joint_tokens.geometry_vote).

    Why the second term, and only there: the head was trained on renders, where MediaPipe's depth is
    poor and the geometry built on it says little, so it learned to lean on the local features.  On
    real hands read at a detector's keypoints the geometry is worth more than the head gives it
    (docs/calibration.md); on renders read at the network's own landmarks adding it costs ranking.
    ``fitted`` records how the numbers were fitted."""

    bias: float = 0.0
    scale: float = 1.0
    geometry_weight: float = 0.0
    geometry_bias: float = 0.0
    fitted: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        for name in ("bias", "scale", "geometry_weight", "geometry_bias"):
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

    def at_keypoints(self, logits: torch.Tensor, vote: torch.Tensor, given: torch.Tensor) -> torch.Tensor:
        """Calibrated logits (B, 21) -> plus the geometry term on the rows read at given keypoints
        (``given`` (B,) bool); vote (B, 21) from ``geometry_vote``."""
        if self.geometry_weight == 0.0 and self.geometry_bias == 0.0:
            return logits
        term = self.geometry_weight * vote.to(logits.dtype) + self.geometry_bias
        return logits + torch.where(given.to(logits.device)[:, None], term, torch.zeros_like(term))

    def to_dict(self) -> dict[str, Any]:
        return {"bias": float(self.bias), "scale": float(self.scale), "geometry_weight": float(self.geometry_weight),
                "geometry_bias": float(self.geometry_bias), "fitted": dict(self.fitted)}

    @classmethod
    def from_config(cls, config: dict, path=None) -> "VisibilityCalibration | None":
        """The calibration a model folder's config.json holds, or None without one."""
        raw = config.get(CONFIG_KEY)
        if raw is None:
            return None
        keys = {"bias", "scale", "geometry_weight", "geometry_bias"}
        if not isinstance(raw, dict) or not set(raw) <= keys | {"fitted"}:
            raise CheckpointError(f"must be an object with {', '.join(sorted(keys))} (and fitted)", path=path,
                                  field=CONFIG_KEY)
        try:
            return cls(**{k: raw[k] for k in keys if k in raw}, fitted=dict(raw.get("fitted") or {}))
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
