"""Compare weighting schemes for triangulation on the same detections (the paper's experiment).

Schemes: ``unweighted``; ``view_conf`` (detector confidence, one weight per view, as
Contact4D); ``visibility`` (predicted per-joint visibility); ``oracle`` (ground-truth
visibility mapped to {1, occluded_weight}) when GT visibility exists. Every scheme is
scored with the same unweighted errors (see :mod:`handvis.triangulation.errors_stats`).
"""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from handvis._check import check_array
from handvis.joints import JOINT_NAMES
from handvis.triangulation.rig import project_points, reprojection_error, triangulate
from handvis.triangulation.errors_stats import mpjpe, split_by_visibility, summarize, summarize_per_joint

__all__ = ["SchemeComparison", "compare_schemes", "COLUMNS"]

COLUMNS = ("dataset", "scheme", "points", "valid_frac",
           "det_median", "det_mean", "det_iqr",
           "gt_median", "gt_mean", "gt_iqr",
           "gt_visible_median", "gt_visible_mean", "gt_occluded_median", "gt_occluded_mean",
           "mpjpe_median_mm", "mpjpe_mean_mm", "gt_mean_change_pct", "det_mean_change_pct")


@dataclass
class SchemeComparison:
    """Result of :func:`compare_schemes`: ``rows`` (one dict per scheme, keys = COLUMNS), per-joint
    summaries, the raw error arrays (for plots) and the triangulated points per scheme."""

    rows: list[dict[str, Any]]
    per_joint: dict[str, dict[str, list[dict[str, float]]]] = field(default_factory=dict)
    errors: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    points_3d: dict[str, np.ndarray] = field(default_factory=dict)

    def to_csv(self) -> str:
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=list(COLUMNS), extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        for row in self.rows:
            writer.writerow({k: _fmt(row.get(k)) for k in COLUMNS})
        return buf.getvalue()

    def to_markdown(self) -> str:
        cols = [c for c in COLUMNS if any(_present(r.get(c)) for r in self.rows)]
        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for r in self.rows:
            lines.append("| " + " | ".join(_fmt(r.get(c)) for c in cols) + " |")
        return "\n".join(lines) + "\n"

    def to_json(self) -> dict:
        return {"rows": self.rows, "per_joint": self.per_joint, "joint_names": list(JOINT_NAMES)}

    def __str__(self) -> str:
        return self.to_markdown()


def _present(v: Any) -> bool:
    return v is not None and not (isinstance(v, float) and not np.isfinite(v))


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if not np.isfinite(v) else f"{v:.3f}"
    return str(v)


def _check(name: str, arr: Any, shape: tuple[int, ...]) -> np.ndarray | None:
    """None, or ``arr`` checked to have ``shape`` (the one that matches points_2d)."""
    return None if arr is None else check_array(arr, shape, field=name)


def compare_schemes(points_2d: Any, cameras: Any, *, visibility: Any = None, view_conf: Any = None,
                    gt_visibility: Any = None, gt_points_2d: Any = None, gt_joints_3d: Any = None,
                    occluded_weight: float = 0.02, dataset: str = "", min_views: int = 2,
                    method: str = "fast", depth_reweight: bool = False, mm_per_unit: float = 1000.0,
                    extra_schemes: dict[str, Any] | None = None) -> SchemeComparison:
    """Triangulate points_2d (F, V, J, 2) with every available scheme and score each.

    cameras: CameraRig, (V,3,4) or per-frame (F,V,3,4) projections. visibility (F,V,J)
    predicted; view_conf (F,V); gt_visibility (F,V,J); gt_points_2d (F,V,J,2);
    gt_joints_3d (F,J,3) in the cameras' units (MPJPE is reported in mm via mm_per_unit).
    extra_schemes maps a name to weights of your own. Errors vs GT 2D use gt_points_2d, or
    the projection of gt_joints_3d when only 3D exists. Rows report the change of the
    mean errors relative to ``unweighted`` in percent.
    """
    pts = check_array(points_2d, ("F", "V", "J", 2), field="points_2d")
    F, V, J, _ = pts.shape
    visibility = _check("visibility", visibility, (F, V, J))
    view_conf = _check("view_conf", view_conf, (F, V))
    gt_visibility = _check("gt_visibility", gt_visibility, (F, V, J))
    gt_points_2d = _check("gt_points_2d", gt_points_2d, (F, V, J, 2))
    gt_joints_3d = _check("gt_joints_3d", gt_joints_3d, (F, J, 3))
    if gt_points_2d is None and gt_joints_3d is not None:
        gt_points_2d = project_points(gt_joints_3d, cameras)

    schemes: dict[str, Any] = {"unweighted": None}
    if view_conf is not None:
        schemes["view_conf"] = view_conf
    if visibility is not None:
        schemes["visibility"] = visibility
    if gt_visibility is not None:
        schemes["oracle"] = np.where(gt_visibility >= 0.5, 1.0, float(occluded_weight))
    for name, w in (extra_schemes or {}).items():
        schemes[name] = w

    out = SchemeComparison(rows=[])
    base: dict[str, float] = {}
    for name, w in schemes.items():
        res = triangulate(pts, cameras, w, min_views=min_views, method=method, depth_reweight=depth_reweight)
        X = res.points_3d
        errs: dict[str, np.ndarray] = {"det": reprojection_error(X, pts, cameras)}
        if gt_points_2d is not None:
            errs["gt"] = reprojection_error(X, gt_points_2d, cameras)
            if gt_visibility is not None:
                errs["gt_visible"], errs["gt_occluded"] = split_by_visibility(errs["gt"], gt_visibility)
        if gt_joints_3d is not None:
            errs["mpjpe_mm"] = mpjpe(X, gt_joints_3d, scale=mm_per_unit)
        row: dict[str, Any] = {"dataset": dataset, "scheme": name, "points": int(F * J),
                               "valid_frac": float(res.valid.mean()) if res.valid.size else float("nan")}
        for key, e in errs.items():
            s = summarize(e)
            prefix = key.replace("_mm", "")
            if key == "mpjpe_mm":
                row["mpjpe_median_mm"], row["mpjpe_mean_mm"] = s["median"], s["mean"]
            else:
                row[f"{prefix}_median"], row[f"{prefix}_mean"] = s["median"], s["mean"]
                if key in ("det", "gt"):
                    row[f"{prefix}_iqr"] = s["iqr"]
        for key in ("gt", "det"):
            mean = row.get(f"{key}_mean")
            if name == "unweighted":
                base[key] = mean if mean is not None else float("nan")
            if mean is not None and base.get(key) and np.isfinite(base[key]):
                row[f"{key}_mean_change_pct"] = 100.0 * (mean / base[key] - 1.0)
        out.rows.append(row)
        out.per_joint[name] = {k: summarize_per_joint(e, joint_axis=-1) for k, e in errs.items()}
        out.errors[name] = errs
        out.points_3d[name] = X
    return out
