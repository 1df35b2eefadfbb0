"""handvis: which of a hand's 21 joints are visible in an image.

    >>> import handvis
    >>> net = handvis.load_model()                             # the embedded offline default, "lite"
    >>> probs = net.predict(image_rgb, boxes, is_right)         # (N, 21) visibility probabilities
    >>> hands = handvis.HandVisibilityPipeline(detector=...)(image_rgb)   # [HandResult]
    >>> result = handvis.triangulate(points_2d, projections, weights)     # weighted DLT

Public names are imported lazily so that ``import handvis`` stays cheap.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "load_model": "handvis.models.net",
    "build_model": "handvis.models.net",
    "ModelConfig": "handvis.models.net",
    "VisibilityNet": "handvis.models.net",
    "HandVisibilityPipeline": "handvis.inference.pipeline",
    "HandResult": "handvis.inference.pipeline",
    "triangulate": "handvis.triangulation",
    "Camera": "handvis.triangulation",
    "CameraRig": "handvis.triangulation",
    "compare_schemes": "handvis.triangulation",
    "visibility_metrics": "handvis.metrics",
    "crop_hand": "handvis.crop",
    "JOINT_NAMES": "handvis.joints",
}

__all__ = sorted(_EXPORTS) + ["__version__"]

# `handvis.<name>` without an import statement, for the groups and the ground floor's modules
_SUBMODULES = ("metrics", "crop", "joints", "geometry", "errors", "io", "models", "detectors", "inference", "data",
               "synth", "training", "evaluation", "triangulation", "capture", "integrations")


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f"handvis.{name}")
    raise AttributeError(f"module 'handvis' has no attribute {name!r}")


def __dir__():
    return __all__
