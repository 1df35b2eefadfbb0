"""Visibility-weighted multi-view triangulation of 21-joint hands.

``triangulate(points_2d, cameras, weights)`` is a plain function on arrays; ``CameraRig``
owns calibration (aniposelib TOML, handvis-multiview scene.json, dataset files);
``compare_schemes`` runs the paper's comparison of weighting schemes.
"""
from __future__ import annotations

from handvis.triangulation.cameras import Camera, CameraRig
from handvis.triangulation.dlt import TriangulationResult, triangulate
from handvis.triangulation.errors_stats import mpjpe, reprojection_error, summarize
from handvis.triangulation.robust import triangulate_irls, triangulate_ransac
from handvis.triangulation.schemes import SchemeComparison, compare_schemes

__all__ = ["triangulate", "Camera", "CameraRig", "compare_schemes", "reprojection_error", "TriangulationResult",
           "SchemeComparison", "triangulate_ransac", "triangulate_irls", "mpjpe", "summarize"]
