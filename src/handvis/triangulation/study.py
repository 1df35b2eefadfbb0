"""The triangulation study: compare weighting schemes and write tables and a box plot.

Inputs are a predictions NPZ (handvis-multiview format), optionally with cameras and GT
taken from a dataset reader, or the synthetic benchmark. Outputs in the chosen folder,
all written atomically: ``triangulation.csv``, ``triangulation.json``, ``triangulation.md``
and ``triangulation.png`` (box plot of reprojection errors per scheme and dataset).
"""
from __future__ import annotations

import zipfile

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from handvis.io.atomic import atomic_path, write_json, write_text
from handvis.errors import AnnotationError, HandvisError
from handvis.triangulation.rig import CameraRig
from handvis.triangulation.readers import read_dataset, stack_frames
from handvis.triangulation.schemes import COLUMNS, SchemeComparison, compare_schemes
from handvis.triangulation.simulate import simulate

__all__ = ["load_predictions", "run_predictions", "run_dataset", "run_simulation", "write_outputs", "box_plot"]

_SCHEME_LABELS = {"unweighted": "Baseline", "view_conf": "Detection conf. weighted",
                  "visibility": "Visibility weighted", "oracle": "Oracle visibility"}


def load_predictions(path: str | Path, *, need_cameras: bool = True) -> dict[str, Any]:
    """Read and check a predictions NPZ; returns arrays and ``cameras`` (CameraRig or projections)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
        if not magic.startswith(b"PK"):  # an NPZ is a zip archive
            raise AnnotationError("not an NPZ file (it is not a zip archive; see docs/multiview_format.md)", path=path)
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except OSError as exc:
        raise AnnotationError(f"cannot read predictions ({exc})", path=path) from None
    except (ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise AnnotationError(f"malformed or pickled NPZ ({exc})", path=path) from None
    if "points_2d" not in data:
        raise AnnotationError("missing", path=path, field="points_2d")
    pts = np.asarray(data["points_2d"], dtype=np.float64)
    if pts.ndim == 5 and "points_3d" in data and "views_used" in data:
        raise AnnotationError("this is `handvis capture`'s output (points_2d (F, V, hands, 21, 2)); its 3D hands are "
                              "already in points_3d. `handvis triangulate` takes predictions (F, V, J, 2): "
                              "docs/multiview_format.md", path=path, field="points_2d")
    if pts.ndim != 4 or pts.shape[-1] != 2:
        raise AnnotationError(f"expected (F, V, J, 2), got {pts.shape}", path=path, field="points_2d")
    F, V, J, _ = pts.shape
    shapes = {"visibility": (F, V, J), "view_conf": (F, V), "gt_points_2d": (F, V, J, 2),
              "gt_visibility": (F, V, J), "gt_joints_3d": (F, J, 3)}
    out: dict[str, Any] = {"points_2d": pts}
    for key, shape in shapes.items():
        if key in data:
            a = np.asarray(data[key], dtype=np.float64)
            if a.shape != shape:
                raise AnnotationError(f"expected shape {shape} to match points_2d, got {a.shape}", path=path,
                                      field=key)
            if key in ("visibility", "view_conf") and not np.all(np.isnan(a) | ((a >= 0) & (a <= 1))):
                raise AnnotationError("must be probabilities in [0, 1] (NaN where missing)", path=path, field=key)
            out[key] = a
    cams: Any = None
    if "P" in data:
        P = np.asarray(data["P"], dtype=np.float64)
        if P.shape not in ((V, 3, 4), (F, V, 3, 4)):
            raise AnnotationError(f"expected (V, 3, 4) or (F, V, 3, 4) with F={F}, V={V}, got {P.shape}",
                                  path=path, field="P")
        if not np.all(np.isfinite(P)):
            raise AnnotationError("contains NaN or inf", path=path, field="P")
        cams = P
    elif all(k in data for k in ("K", "R", "t")):
        cams = CameraRig.from_matrices(data["K"], data["R"], data["t"], data.get("dist"), source=str(path))
        if len(cams) != V:
            raise AnnotationError(f"{len(cams)} cameras but points_2d has V={V}", path=path, field="K")
    elif need_cameras:
        raise AnnotationError("needs cameras: 'K', 'R', 't' (and optional 'dist') or 'P'", path=path, field="P")
    out["cameras"] = cams
    return out


def _comparison_kwargs(d: dict[str, Any]) -> dict[str, Any]:
    return {k: d.get(k) for k in ("visibility", "view_conf", "gt_visibility", "gt_points_2d", "gt_joints_3d")}


def run_predictions(path: str | Path, *, dataset: str = "", **kwargs: Any) -> SchemeComparison:
    """Compare schemes on a predictions NPZ that carries its own cameras."""
    d = load_predictions(path)
    return compare_schemes(d["points_2d"], d["cameras"], dataset=dataset or Path(path).stem,
                           **_comparison_kwargs(d), **kwargs)


def run_dataset(name: str, root: str | Path, predictions: str | Path, *, reader_kwargs: dict | None = None,
                **kwargs: Any) -> SchemeComparison:
    """Compare schemes with cameras and ground truth read from a dataset; predictions must list
    the reader's frames (one per (frame, hand)) in the reader's order."""
    from tqdm import tqdm

    frames = list(tqdm(read_dataset(name, root, **(reader_kwargs or {})), desc=f"reading {name}", unit="frame",
                       disable=None))
    if not frames:
        raise AnnotationError(f"no frames found for dataset '{name}'", path=root)
    st = stack_frames(frames)
    d = load_predictions(predictions, need_cameras=False)
    F, V, J = d["points_2d"].shape[:3]
    joints = st["gt_points_2d"].shape[2] if st["gt_points_2d"] is not None else J
    if F != len(frames) or V != st["P"].shape[1] or J != joints:
        raise AnnotationError(f"points_2d is (F={F}, V={V}, J={J}) but the dataset has {len(frames)} frames, "
                              f"{st['P'].shape[1]} views and {joints} joints", path=predictions, field="points_2d")
    gt = {k: st[k] for k in ("gt_points_2d", "gt_joints_3d", "gt_visibility") if st[k] is not None}
    for k in gt:
        d.setdefault(k, gt[k])
    rigs = {id(f.rig) for f in frames}
    cameras = frames[0].rig if len(rigs) == 1 else st["P"]  # a shared rig keeps its distortion
    return compare_schemes(d["points_2d"], cameras, dataset=name, **_comparison_kwargs(d), **kwargs)


def run_simulation(num_frames: int, *, num_views: int = 8, seed: int = 0,
                   aucs: Sequence[float] = (0.67, 0.8, 0.94, 1.0), **kwargs: Any) -> list[SchemeComparison]:
    """The synthetic study: one comparison per visibility AUC (see :mod:`handvis.triangulation.simulate`)."""
    from tqdm import tqdm

    out = []
    for auc in tqdm(list(aucs), desc="simulating", unit="setting", disable=None):
        b = simulate(num_frames, num_views, seed=seed, auc=auc)
        out.append(compare_schemes(b.points_2d, b.projections, visibility=b.visibility, view_conf=b.view_conf,
                                   gt_visibility=b.gt_visibility, gt_points_2d=b.gt_points_2d,
                                   gt_joints_3d=b.joints_3d, dataset=f"sim V={num_views} AUC={b.visibility_auc:.2f}",
                                   **kwargs))
    return out


def box_plot(comparisons: Sequence[SchemeComparison], path: str | Path) -> bool:
    """Box plot of reprojection error (vs GT 2D when present, else vs detections) per dataset and
    scheme, whiskers 1.5 IQR, no fliers, mean marked. Returns False (with a message) without matplotlib."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: skipping the box plot (pip install matplotlib)")
        return False
    n = len(comparisons)
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 3.4), squeeze=False)
    for ax, comp in zip(axes[0], comparisons):
        names = list(comp.errors)
        key = "gt" if "gt" in comp.errors[names[0]] else "det"
        data = [comp.errors[s][key][np.isfinite(comp.errors[s][key])] for s in names]
        ax.boxplot(data, showfliers=False, showmeans=True, widths=0.6)
        ax.set_xticks(range(1, len(names) + 1))
        ax.set_xticklabels([_SCHEME_LABELS.get(s, s) for s in names], rotation=25, ha="right", fontsize=8)
        ax.set_title(comp.rows[0]["dataset"] or "predictions", fontsize=9)
        ax.set_ylabel(f"reprojection error vs {'GT 2D' if key == 'gt' else 'detections'} (px)", fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png", dpi=130)
    plt.close(fig)
    return True


def write_outputs(comparisons: Sequence[SchemeComparison], out_dir: str | Path, *, plot: bool = True,
                  params: dict | None = None) -> dict[str, Path]:
    """Write triangulation.{csv,json,md,png} for one or more comparisons into out_dir."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HandvisError(f"cannot create output folder ({exc.strerror})", path=out) from None
    rows = [r for c in comparisons for r in c.rows]
    merged = SchemeComparison(rows=rows)
    paths = {"csv": out / "triangulation.csv", "json": out / "triangulation.json", "md": out / "triangulation.md"}
    write_text(paths["csv"], merged.to_csv())
    md = ["# Visibility-weighted triangulation", "",
          "Reprojection errors in px (det = vs input detections over all views with a detection; gt = vs "
          "ground-truth 2D over all views, split by GT visibility), MPJPE in mm; change = mean vs unweighted.", "",
          merged.to_markdown()]
    write_text(paths["md"], "\n".join(md))
    write_json(paths["json"], {"columns": list(COLUMNS), "rows": rows, "params": params or {},
                               "per_joint": {c.rows[0]["dataset"] or str(i): c.per_joint
                                             for i, c in enumerate(comparisons)}})
    if plot and box_plot(comparisons, out / "triangulation.png"):
        paths["png"] = out / "triangulation.png"
    return paths
