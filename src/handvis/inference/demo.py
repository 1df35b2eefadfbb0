"""The demo behind `handvis demo`: the whole method end to end, offline, on rendered multi-view scenes.

1. Render ``--scenes`` synthetic hands, each seen by a calibrated ring of ``--views`` cameras
   (exact per-joint visibility labels from the renderer's z-buffer).
2. Run the real pipeline with the embedded model on every view (ground-truth boxes: the
   scene has no detector to run), write an overlay per view and a JSON of results.
3. Triangulate 2D keypoints from all views, unweighted and weighted by the predicted
   visibility (and by ground-truth visibility, the oracle), and compare against ground truth.

The 2D keypoints are a *simulated* detector: ground truth plus noise that is small for visible
joints and large, with gross errors, for occluded ones (the usual synthetic occlusion benchmark
of weighted triangulation). No keypoint model of ours is accurate on these renders, and the
point of the demo is the visibility weighting, which uses the real model's output.

``--image PATH`` runs the model on your own image instead (boxes from ``--boxes`` or a detector).
"""
from __future__ import annotations

import time

from pathlib import Path

import numpy as np

from handvis.joints import VISIBLE_THRESHOLD

# Simulated 2D detector noise in pixels: N(0, 2) for visible joints, N(0, 12) for occluded ones, plus gross
# errors of 25-70 px with probability 2 % (visible) and 30 % (occluded).
VISIBLE_SIGMA, OCCLUDED_SIGMA = 2.0, 12.0
VISIBLE_GROSS, OCCLUDED_GROSS, GROSS_RANGE = 0.02, 0.30, (25.0, 70.0)

# The most scenes one demo renders: about 1.4 s, 45 KB of results.json and 1 MB of overlays a scene at 8 views,
# so some 25 minutes and 1 GB at this bound, with every scene's record held until results.json is written.
# More scenes: `handvis synth --multiview-scenes N`, which streams them to disk.
MAX_SCENES = 1000


def simulate_detections(gt_2d: np.ndarray, gt_vis: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Noisy 2D keypoints (..., J, 2) from ground truth, worse where the joint is occluded."""
    occluded = gt_vis < 0.5
    sigma = np.where(occluded, OCCLUDED_SIGMA, VISIBLE_SIGMA)[..., None]
    pts = gt_2d + rng.normal(size=gt_2d.shape) * sigma
    gross = rng.random(gt_vis.shape) < np.where(occluded, OCCLUDED_GROSS, VISIBLE_GROSS)
    angle = rng.uniform(0, 2 * np.pi, gt_vis.shape)
    radius = rng.uniform(*GROSS_RANGE, gt_vis.shape)
    pts[gross] += np.stack([np.cos(angle), np.sin(angle)], -1)[gross] * radius[gross, None]
    return pts


def write_png(path: Path, rgb: np.ndarray) -> None:
    """Atomically write an RGB overlay as PNG; a full disk raises OSError (cv2.imwrite would only return
    False and leave an empty file under the final name)."""
    import cv2

    from handvis.io.atomic import write_bytes

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError(f"cv2.imencode failed for {path}")
    write_bytes(path, buf.tobytes())


def render_demo(out: str | Path = "handvis-demo", scenes: int = 24, views: int = 6, seed: int = 0,
                model: str = "lite", device: str = "cpu", threshold: float = VISIBLE_THRESHOLD) -> dict:
    """Render ``scenes`` multi-view scenes, predict, triangulate; write everything under ``out``.

    Returns the visibility metrics and the triangulation rows (what ``results.json`` holds).
    """
    from handvis.errors import ConfigError

    if not 1 <= scenes <= MAX_SCENES:
        raise ConfigError(f"must be 1-{MAX_SCENES}, got {scenes}", field="scenes")
    if not 2 <= views <= 8:
        raise ConfigError(f"must be 2-8, got {views}", field="views")
    if seed < 0:
        raise ConfigError(f"must be >= 0 (numpy's SeedSequence takes no negative seeds), got {seed}", field="seed")
    from handvis.io.atomic import atomic_path, write_json
    from handvis.joints import JOINT_NAMES
    from handvis.metrics import visibility_metrics
    from handvis.inference.pipeline import HandVisibilityPipeline
    from handvis.synth.samples import sample_multiview
    from handvis.triangulation import compare_schemes
    from handvis.triangulation.study import write_outputs
    from handvis.inference.overlays import draw_hands

    start = time.perf_counter()
    out = Path(out)
    (out / "overlays").mkdir(parents=True, exist_ok=True)
    pipe = HandVisibilityPipeline(model=model, detector=None, keypoints="none", device=device)
    F, V, J = scenes, views, len(JOINT_NAMES)
    gt_2d = np.full((F, V, J, 2), np.nan)
    gt_vis = np.zeros((F, V, J))
    pred_vis = np.full((F, V, J), np.nan)
    pred_presence = np.full((F, V, J), np.nan)
    in_view = np.zeros((F, V), bool)
    projections = np.zeros((F, V, 3, 4))
    joints_3d = np.zeros((F, J, 3))
    records = []
    for f in range(F):
        scene = sample_multiview(np.random.default_rng([seed, f]), n_views=V)
        joints_3d[f] = scene.joints_3d
        scene_rec = {"scene": f, "is_right": bool(scene.is_right), "pose": scene.pose_name, "views": []}
        for v, (cam, view) in enumerate(zip(scene.cameras, scene.views)):
            projections[f, v] = cam.K @ np.hstack([cam.R, np.asarray(cam.t).reshape(3, 1)])
            gt_2d[f, v] = view["keypoints_2d"]
            gt_vis[f, v] = view["visibility"]
            hands = []
            if view["box"] is not None:
                hands = pipe.predict_boxes(view["image"], [view["box"]], [scene.is_right])
            if hands:
                hand = hands[0]
                hand.keypoints = np.asarray(view["keypoints_2d"], np.float64)  # ground truth, for drawing only
                in_view[f, v] = True
                pred_vis[f, v] = hand.visibility
                if hand.presence is not None:
                    pred_presence[f, v] = hand.presence
            name = f"scene{f:02d}_cam{v}.png"
            write_png(out / "overlays" / name, draw_hands(view["image"], hands, threshold=threshold))
            scene_rec["views"].append({
                "overlay": f"overlays/{name}", "box": None if view["box"] is None else np.asarray(view["box"]).tolist(),
                "hands": [h.to_dict(threshold) for h in hands],
                "gt_visibility": np.asarray(view["visibility"]).astype(int).tolist(),
                "gt_labels": list(view["labels"])})
        records.append(scene_rec)

    # 2D keypoints from the simulated detector; views without the hand are missing (NaN).
    detections = simulate_detections(gt_2d, gt_vis, np.random.default_rng([seed, 10_000]))
    detections[~in_view] = np.nan
    weights = np.where(in_view[..., None], pred_vis, 0.0)
    comparison = compare_schemes(detections, projections, visibility=weights, gt_visibility=gt_vis,
                                 gt_points_2d=gt_2d, gt_joints_3d=joints_3d, dataset="synthetic demo")
    mask = np.broadcast_to(in_view[..., None], gt_vis.shape)
    vm = visibility_metrics(np.nan_to_num(pred_vis[mask].reshape(-1, J)), gt_vis[mask].reshape(-1, J),
                            threshold=threshold)
    write_outputs([comparison], out, params={"scenes": F, "views": V, "seed": seed, "model": model})
    write_json(out / "results.json", {
        "model": model, "seed": seed, "threshold": threshold,
        "keypoints_2d_source": "simulated detector: ground truth + N(0, 2 px) visible / N(0, 12 px) and "
                               "30% gross errors occluded", "scenes": records,
        "visibility_metrics": {k: float(v) for k, v in vm.items() if np.isscalar(v)},
        "triangulation": comparison.rows})
    with atomic_path(out / "detections.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, points_2d=detections, visibility=weights, gt_points_2d=gt_2d, gt_visibility=gt_vis,
                     gt_joints_3d=joints_3d, P=projections)
    _print_summary(comparison, vm, F, V, in_view, out, time.perf_counter() - start)
    return {"visibility_metrics": vm, "triangulation": comparison.rows}


def _print_summary(comparison, vm, F, V, in_view, out: Path, seconds: float) -> None:
    print(f"handvis demo: {F} rendered scenes x {V} cameras, {int(in_view.sum())} hand views, "
          f"{seconds:.1f} s")
    print(f"visibility of the embedded model on these views: mAP {vm['mAP']:.3f}, F1 {vm['f1']:.3f}, "
          f"accuracy {vm['accuracy']:.3f}")
    print("triangulation of simulated 2D detections (errors against ground truth):")
    cols = [("scheme", "scheme", "{}"), ("gt_mean", "reproj px (mean)", "{:.2f}"),
            ("gt_median", "median", "{:.2f}"), ("gt_visible_mean", "visible", "{:.2f}"),
            ("gt_occluded_mean", "occluded", "{:.2f}"), ("mpjpe_mean_mm", "MPJPE mm", "{:.1f}"),
            ("gt_mean_change_pct", "vs unweighted", "{:+.1f}%")]
    rows = comparison.rows
    present = [c for c in cols if rows and c[0] in rows[0]]
    table = [[c[1] for c in present]]
    for r in rows:
        table.append([c[2].format(r[c[0]]) if r.get(c[0]) is not None else "-" for c in present])
    widths = [max(len(row[i]) for row in table) for i in range(len(present))]
    for row in table:
        print("  " + "  ".join(cell.rjust(w) for cell, w in zip(row, widths)))
    tables = "md,csv,json,png" if (out / "triangulation.png").exists() else "md,csv,json"
    print(f"wrote {out}/overlays/*.png, {out}/results.json, {out}/detections.npz (2D detections, weights, "
          f"cameras: `handvis triangulate {out}/detections.npz --out ...`), {out}/triangulation.{{{tables}}}")


def demo_image(image_path: str | Path, out: str | Path, boxes: str | Path | None = None, model: str = "lite",
               device: str = "cpu", threshold: float = VISIBLE_THRESHOLD) -> list:
    """Run the pipeline on one image file; write ``<stem>.png`` (overlay) and ``<stem>.json`` under ``out``.

    The JSON is the one ``handvis predict`` writes for an image (docs/json_schema.md).
    """
    from handvis.io.atomic import write_json
    from handvis.data.base import read_image_rgb
    from handvis.detectors import default_detector_kind, make_detector
    from handvis.inference.pipeline import HandVisibilityPipeline, image_record
    from handvis.inference.overlays import draw_hands

    image = read_image_rgb(image_path)
    kind = "boxes" if boxes else default_detector_kind()
    detector = make_detector(kind, boxes=boxes)
    pipe = HandVisibilityPipeline(model=model, detector=detector, device=device)
    hands = pipe(image, name=Path(image_path).name)
    out = Path(out)
    stem = Path(image_path).stem
    write_png(out / f"{stem}.png", draw_hands(image, hands, threshold=threshold))
    write_json(out / f"{stem}.json", image_record(Path(image_path).name, image, hands, model=str(model),
                                                  threshold=threshold))
    print(f"{len(hands)} hand(s) in {image_path} (detector: {kind}); wrote {out / (stem + '.png')}")
    for i, h in enumerate(hands):
        print(f"  hand {i}: {'right' if h.is_right else 'left'}, visible joints "
              f"{int((h.visibility >= threshold).sum())}/21")
    return hands
