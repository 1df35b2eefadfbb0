"""Visibility-weighted multi-view triangulation of 21-joint hands.

``triangulate(points_2d, cameras, weights)`` takes a CameraRig, a list of Cameras or (V, 3, 4)
projections; the array layer under it (``dlt``, ``robust``, ``errors_stats``) takes arrays only,
and ``cameras`` (``CameraRig``, like aniposelib's CameraGroup) is the one place that turns
cameras into arrays. Calibration files: ``calibration`` (formats in ``calibration_formats``);
dataset readers: ``readers``; ``compare_schemes`` runs the paper's comparison of weighting schemes.
"""
from __future__ import annotations

from handvis.triangulation.rig import (Camera, CameraRig, reprojection_error, triangulate, triangulate_irls,
                                          triangulate_ransac)
from handvis.triangulation.dlt import TriangulationResult
from handvis.triangulation.errors_stats import mpjpe, summarize
from handvis.triangulation.schemes import SchemeComparison, compare_schemes

__all__ = ["triangulate", "Camera", "CameraRig", "compare_schemes", "reprojection_error", "TriangulationResult",
           "SchemeComparison", "triangulate_ransac", "triangulate_irls", "mpjpe", "summarize"]
