"""``run_capture``: N synchronised videos + a calibration in, 3D hands per frame out.

Steps (one module each): per-view detection (:mod:`.detect`), synchronisation (:mod:`.sync`),
the body in 3D (:mod:`.body`), association across views (:mod:`.associate`), robust
triangulation with visibility as the RANSAC prior (``handvis.triangulation.robust``), temporal
filtering (:mod:`.filters`), quality figures (:mod:`.metrics`) and the files (:mod:`.outputs`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from handvis.errors import CalibrationError, ConfigError
from handvis.triangulation.rig import CameraRig

from handvis.capture import metrics
from handvis.capture.associate import SIDES, associate
from handvis.capture.body import triangulate_body
from handvis.capture.detect import ViewDetections, detect_view
from handvis.capture.filters import smooth
from handvis.capture.sync import SyncResult, apply_offsets, estimate_offsets, estimate_offsets_hands

CAPTURE_WEIGHTS = ("auto", "visibility", "uniform")  # reconstruct(weights=...)

__all__ = ["CaptureResult", "run_capture", "match_cameras"]


@dataclass
class CaptureResult:
    """Everything ``handvis capture`` computes. F frames, V views, H = 2 hands (left, right).

    points_3d (F, H, 21, 3) calibration units; valid (F, H, 21); views_used (F, V, H, 21);
    points_2d (F, V, H, 21, 2) the detections each hand was built from (distorted px, NaN where
    missing); visibility (F, V, H, 21); side (H,); fps; offsets (V,); camera_names (V,);
    points_3d_raw the unfiltered triangulation; body_wrists (F, H, 3); seen_views (F, H) views
    whose body wrist is visible; sync (None when offsets were given); figures a dict of the
    summary figures; timings seconds per step.
    """

    points_3d: np.ndarray
    valid: np.ndarray
    views_used: np.ndarray
    points_2d: np.ndarray
    visibility: np.ndarray
    side: np.ndarray
    fps: float
    offsets: np.ndarray
    camera_names: np.ndarray
    points_3d_raw: np.ndarray
    body_wrists: np.ndarray
    seen_views: np.ndarray
    reprojection: np.ndarray
    leave_one_out: np.ndarray
    sync: SyncResult | None = None
    figures: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    units: str = ""


def match_cameras(videos: Sequence[Path], rig: CameraRig) -> list[int]:
    """Camera index of each video: by name when every video's stem names a camera (``cam01.mp4``
    <-> camera ``cam01``), else in order."""
    names = [c.name for c in rig]
    stems = [Path(v).stem for v in videos]
    if all(s in names for s in stems) and len(set(stems)) == len(stems):
        return [names.index(s) for s in stems]
    if len(videos) != len(rig):
        unnamed = [s for s in stems if s not in names]
        which = (f"the video(s) {unnamed} name no camera of {names}" if unnamed
                 else f"the video names {stems} repeat a camera of {names}")
        raise CalibrationError(f"{len(videos)} videos but {len(rig)} cameras, and {which}", field="cameras")
    return list(range(len(videos)))


def guess_units(rig: CameraRig) -> str:
    """'mm' or 'm' from the size of the rig (camera centres further apart than 50 units -> mm)."""
    C = rig.centers()
    spread = float(np.linalg.norm(C - C.mean(0), axis=1).mean())
    return "mm" if spread > 50 else "m"


def _undistort(rig: CameraRig, v: int, pts: np.ndarray) -> np.ndarray:
    return rig[v].undistort_points(pts) if rig[v].has_distortion else pts


def run_capture(videos: Sequence[str | Path], calibration: str | Path | CameraRig, out_dir: str | Path | None = None,
                *, offsets: Sequence[int] | None = None, max_offset: int = 10, filter: str = "butterworth",
                cutoff_hz: float = 8.0, ransac_px: float = 15.0, pair_px: float = 20.0, add_px: float = 25.0,
                max_frames: int | None = None, progress: bool = True, pipeline: Any = None,
                write: bool = True, overlays: bool = True, plot: bool = True, overlay_scale: float = 0.5,
                units: str | None = None, workers: int | None = None, weights: str = "auto",
                log=print) -> CaptureResult:
    """3D hands from synchronised videos. ``offsets`` None = estimate them (see :mod:`.sync`).
    ``weights``: see :func:`reconstruct` ("auto": visibility or uniform, whichever this
    recording's leave-one-view-out median prefers).

    workers: processes detecting views in parallel (default: 2 where there are >= 2 CPUs; each
    view is independent until synchronisation). A given ``pipeline`` runs in this process.

    out_dir: where the outputs (and the per-view detection cache, ``cache/``) go; None with
    ``write=False`` runs in memory. The remaining options are those of ``handvis capture``.
    """
    from handvis.triangulation.calibration import load_calibration

    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    videos = [Path(v) for v in videos]
    if len(videos) < 2:
        raise ConfigError("give at least 2 videos", field="videos")
    for v in videos:
        if not v.is_file():
            raise ConfigError("video not found", field=str(v))
    rig_all = calibration if isinstance(calibration, CameraRig) else load_calibration(calibration)
    order = match_cameras(videos, rig_all)
    rig = rig_all.subset(order)
    out = Path(out_dir) if out_dir is not None else None
    cache = out / "cache" if (out is not None and write) else None

    t0 = time.perf_counter()
    dets = _detect_all(videos, [c.name for c in rig], cache, max_frames, pipeline, progress, workers)
    timings["detection"] = time.perf_counter() - t0
    rig = _fit_to_videos(rig, dets, log)  # the overlays below need the same cameras as reconstruct
    result = reconstruct(dets, rig, offsets=offsets, max_offset=max_offset, filter=filter, cutoff_hz=cutoff_hz,
                         ransac_px=ransac_px, pair_px=pair_px, add_px=add_px, units=units, weights=weights, log=log)
    result.timings = {**timings, **result.timings}
    if write and out is not None:
        from handvis.capture import outputs
        t0 = time.perf_counter()
        outputs.write_all(result, out, videos=videos, rig=rig, overlays=overlays, plot=plot,
                          overlay_scale=overlay_scale, progress=progress, log=log)
        result.timings["outputs"] = time.perf_counter() - t0
    result.timings["total"] = time.perf_counter() - t_start
    return result


def _fit_to_videos(rig: CameraRig, dets: Sequence[ViewDetections], log) -> CameraRig:
    """Cameras whose video is a few pixels smaller than the calibrated image: a centred crop.

    pose2sim-demo's cam01/cam02 videos are 1080 wide for a 1088-wide calibration; shifting their
    principal points by the half difference (4 px) lowers the leave-one-view-out error of the
    hands (13.1 -> 12.7 px median), so that is what a small difference is taken to mean. A
    difference of more than 16 px is an error.
    """
    from handvis.triangulation.rig import Camera

    cams = []
    for cam, d in zip(rig, dets):
        if cam.width is None or (cam.width, cam.height) == (d.width, d.height):
            cams.append(cam)
            continue
        dw, dh = cam.width - d.width, cam.height - d.height
        if abs(dw) > 16 or abs(dh) > 16:
            raise CalibrationError(f"camera '{cam.name}' is calibrated for {cam.width}x{cam.height} but "
                                   f"its video is {d.width}x{d.height}", field="size")
        K = cam.K.copy()
        K[0, 2] -= dw / 2.0
        K[1, 2] -= dh / 2.0
        log(f"camera {cam.name}: video {d.width}x{d.height}, calibrated {cam.width}x{cam.height}: taken as a "
            f"centred crop (principal point moved by {-dw / 2:+g}, {-dh / 2:+g} px)")
        cams.append(Camera(K, cam.R, cam.t, cam.dist, width=d.width, height=d.height, name=cam.name,
                           source=cam.source))
    return CameraRig(cams)


def _detect_one(video: Path, cache: Path | None, max_frames: int | None) -> ViewDetections:
    import os

    os.environ.setdefault("GLOG_minloglevel", "2")
    import torch

    torch.set_num_threads(1)
    return detect_view(video, cache_dir=cache, max_frames=max_frames, progress=False)


def _detect_all(videos: list[Path], names: list[str], cache: Path | None, max_frames: int | None, pipeline: Any,
                progress: bool, workers: int | None) -> list[ViewDetections]:
    """Detections of every view, in parallel processes when ``workers`` > 1 (views are independent)."""
    import os

    V = len(videos)
    if workers is None:
        workers = min(2, os.cpu_count() or 1, V)
    if workers <= 1 or pipeline is not None:
        return [detect_view(video, cache_dir=cache, max_frames=max_frames, pipeline=pipeline, progress=progress,
                            desc=f"detect {names[v]} ({v + 1}/{V})") for v, video in enumerate(videos)]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    from handvis.capture.detect import load_cached

    out: list[ViewDetections | None] = [load_cached(v, cache, max_frames) if cache is not None else None
                                        for v in videos]
    todo = [v for v in range(V) if out[v] is None]
    if not todo:
        return out  # type: ignore[return-value]
    ctx = multiprocessing.get_context("spawn")  # fresh interpreters: MediaPipe and torch do not like fork
    with ProcessPoolExecutor(max_workers=min(int(workers), len(todo)), mp_context=ctx) as pool:
        futures = {pool.submit(_detect_one, videos[v], cache, max_frames): v for v in todo}
        from concurrent.futures import as_completed
        for fut in tqdm(as_completed(futures), total=len(todo), desc=f"detect {len(todo)} views ({workers} processes)",
                        unit="view",
                        disable=None if progress else True):
            out[futures[fut]] = fut.result()
    return out  # type: ignore[return-value]


def _refine_unclear(dets, rig, sync: SyncResult, off: np.ndarray, *, radius: int = 3, min_clarity: float = 1.5,
                    log=print, **kw) -> np.ndarray:
    """For views whose sync minimum is unclear, the offset (within ``radius``) that minimises the
    leave-one-view-out median of the whole reconstruction (association, robust triangulation):
    how well the other views predict each view is what goes wrong when a view is out of step."""
    off = np.asarray(off, int).copy()
    for v in range(len(off)):
        if v == sync.reference or not sync.clarity[v] < min_clarity:
            continue
        scores = {}
        for d in range(-radius, radius + 1):
            trial = off.copy()
            trial[v] += d
            trial -= trial.min()
            try:
                r = reconstruct(dets, rig, offsets=trial, filter="none", log=lambda *_: None, **kw)
            except ConfigError:  # no common frame left
                continue
            scores[d] = r.figures["leave_one_out_median_px"]
        finite = {d: e for d, e in scores.items() if np.isfinite(e)}
        if finite:
            best = min(finite, key=finite.get)
            off[v] += best
            off -= off.min()
            log(f"{rig[v].name}: unclear minimum, offset {off[v]} gives the lowest leave-one-view-out median "
                f"({finite[best]:.2f} px; " + ", ".join(f"{d:+d}: {e:.2f}" for d, e in sorted(finite.items())) + ")")
    return off


def reconstruct(dets: Sequence[ViewDetections], rig: CameraRig, *, offsets: Sequence[int] | None = None,
                max_offset: int = 10, filter: str = "butterworth", cutoff_hz: float = 8.0, ransac_px: float = 15.0,
                pair_px: float = 20.0, add_px: float = 25.0, units: str | None = None, weights: str = "visibility",
                log=print) -> CaptureResult:
    """Everything after detection: sync, body, association, robust triangulation, filter, figures.

    dets: one :class:`ViewDetections` per camera of ``rig`` (same order). weights: what weights
    each view's joint in association and triangulation: "visibility" (the model's, the paper's
    weighting), "uniform" (every detected joint alike), or "auto": both, keeping the one with the
    lower leave-one-view-out median on this recording (on pose2sim-demo uniform: 12.5 against
    13.2 px). The output ``visibility`` is the model's either way."""
    from handvis.triangulation.rig import triangulate_ransac  # takes the rig (undistorts)

    if weights not in CAPTURE_WEIGHTS:
        raise ConfigError(f"weights must be one of {', '.join(CAPTURE_WEIGHTS)}, got {weights!r}", field="--weights")
    if weights == "auto":
        opts = dict(max_offset=max_offset, filter=filter, cutoff_hz=cutoff_hz, ransac_px=ransac_px, pair_px=pair_px,
                    add_px=add_px, units=units)
        by_vis = reconstruct(dets, rig, offsets=offsets, weights="visibility", log=log, **opts)
        uniform = reconstruct(dets, rig, offsets=by_vis.offsets, weights="uniform", log=lambda *_: None, **opts)
        key = "leave_one_out_median_px"
        a, b = by_vis.figures[key], uniform.figures[key]
        best = uniform if (np.isfinite(b) and not a <= b) else by_vis
        if np.isfinite(a) or np.isfinite(b):
            log(f"weights: {best.figures['weights']} (leave-one-view-out median {a:.2f} px weighted by visibility, "
                f"{b:.2f} px uniform)")
        else:  # leaving a view out needs a joint seen by 3 or more views
            log("weights: visibility (no joint is seen by 3 or more views, so the two cannot be compared by "
                "leaving a view out)")
        best.figures["weights_compared"] = {"visibility": a, "uniform": b}
        best.sync = by_vis.sync
        best.timings = {k: by_vis.timings.get(k, 0.0) + uniform.timings.get(k, 0.0) for k in by_vis.timings}
        return best

    timings: dict[str, float] = {}
    V = len(dets)
    if V != len(rig):
        raise ConfigError(f"{V} views of detections for {len(rig)} cameras", field="cameras")
    rig = _fit_to_videos(rig, dets, log)

    t0 = time.perf_counter()
    P = rig.projections()
    body_u = [_undistort(rig, v, d.body) for v, d in enumerate(dets)]
    sync = None
    if offsets is None:
        # The body first: 33 landmarks in nearly every frame of every view give a smooth cost whose
        # minimum does not depend on the hand detector (on pose2sim-demo it finds the offsets that the
        # body's reprojection error defines, where the hands' minimum for cam03 is 2 frames off).
        # Hands where there is no body; their minimum is refined where it is unclear.
        sync = estimate_offsets(body_u, [np.where(d.body_vis >= 0.5, d.body_vis, 0.0) for d in dets], P,
                                max_offset=max_offset)
        if np.isfinite(sync.costs[np.arange(V) != sync.reference]).any(axis=1).all():
            off = sync.offsets
            log(sync.describe(rig.names) + " (from the body)")
        else:
            hands_u = [_undistort(rig, v, d.hands) for v, d in enumerate(dets)]
            sync = estimate_offsets_hands(hands_u, P, max_offset=max_offset) or sync
            off = sync.offsets
            log(sync.describe(rig.names))
            off = _refine_unclear(dets, rig, sync, off, pair_px=pair_px, add_px=add_px, ransac_px=ransac_px,
                                  log=log)
        sync.offsets = off
    else:
        off = np.asarray(offsets, int)
        if len(off) != V:
            raise ConfigError(f"{len(off)} offsets for {V} videos", field="--offsets")
        off = off - off.min()
    timings["sync"] = time.perf_counter() - t0

    hands_u = [_undistort(rig, v, d.hands) for v, d in enumerate(dets)]

    def align_and_associate(off: np.ndarray):
        body2d, F = apply_offsets(body_u, off)                                     # (F, V, 33, 2)
        body_vis, _ = apply_offsets([d.body_vis for d in dets], off)
        cands_u, _ = apply_offsets(hands_u, off)                                   # (F, V, K, 21, 2)
        cand_vis, _ = apply_offsets([d.hand_vis for d in dets], off)
        looks_right, _ = apply_offsets([d.hand_looks_right for d in dets], off)
        body = triangulate_body(body2d, body_vis, P)
        body_wrists = np.stack([body.wrist(s) for s in SIDES], axis=1)             # (F, 2, 3)
        assoc = associate(cands_u, cand_vis if weights == "visibility" else np.ones_like(cand_vis), looks_right,
                          P, body_wrists=body_wrists, scale=body.forearm, pair_px=pair_px, add_px=add_px)
        return F, body, body_wrists, cands_u, cand_vis, assoc

    t0 = time.perf_counter()
    F, body, body_wrists, cands_u, cand_vis, assoc = align_and_associate(off)
    timings["association"] = time.perf_counter() - t0
    cands, _ = apply_offsets([d.hands for d in dets], off)                         # distorted, as detected
    t0 = time.perf_counter()
    m = assoc.members                                                              # (F, H, V)
    f_idx = np.arange(F)[:, None, None]
    v_idx = np.arange(V)[None, None, :]
    mk = np.maximum(m, 0)
    pts2d = np.where((m >= 0)[..., None, None], cands[f_idx, v_idx, mk], np.nan)   # (F, H, V, 21, 2)
    vis = np.where((m >= 0)[..., None], cand_vis[f_idx, v_idx, mk], np.nan)       # (F, H, V, 21)
    prior = np.where(np.isfinite(vis), np.clip(vis, 0.05, 1.0) if weights == "visibility" else 1.0, 0.0)
    res, inliers = triangulate_ransac(pts2d, rig, prior, threshold_px=ransac_px, min_views=2)
    valid = res.valid
    views_used = inliers & valid[:, :, None, :]
    raw = np.where(valid[..., None], res.points_3d, np.nan)
    timings["triangulation"] = time.perf_counter() - t0
    fps = float(dets[0].fps)
    smoothed = smooth(raw, fps, filter, cutoff_hz)
    points_3d = np.where(valid[..., None], smoothed, np.nan)

    # to the output layout (F, V, H, ...)
    points_2d = np.moveaxis(pts2d, 2, 1)
    visibility = np.moveaxis(vis, 2, 1)
    used = np.moveaxis(views_used, 2, 1)
    t0 = time.perf_counter()
    reproj = metrics.reprojection_errors(points_3d, points_2d, used, rig)
    loo = metrics.leave_one_out_errors(points_2d, np.nan_to_num(np.moveaxis(prior, 2, 1)), used, rig)
    # a view sees a hand when the body's wrist there is visible and inside the frame
    wr = body.points_2d[:, :, [15, 16]]                                            # (F, V, 2, 2) undistorted
    inside = np.stack([(wr[:, v, :, 0] >= 0) & (wr[:, v, :, 0] < dets[v].width) & (wr[:, v, :, 1] >= 0)
                       & (wr[:, v, :, 1] < dets[v].height) for v in range(V)], axis=1)
    seen_views = ((body.weights[:, :, [15, 16]] >= 0.5) & inside).sum(1)             # (F, 2)
    wrist_d = metrics.wrist_distance(points_3d, valid, body_wrists)
    cov = metrics.coverage(valid, seen_views)
    units = units or guess_units(rig)
    figures = {
        "frames": F, "views": V, "offsets": off.tolist(),
        "reprojection_mean_px": float(np.nanmean(reproj)), "reprojection_median_px": float(np.nanmedian(reproj)),
        "leave_one_out_median_px": float(np.nanmedian(loo)) if np.isfinite(loo).any() else float("nan"),
        "leave_one_out_mean_px": float(np.nanmean(loo)) if np.isfinite(loo).any() else float("nan"),
        "both_hands_fraction": cov["both_fraction"], "both_hands_frames_seen": cov["both_frames_seen"],
        "left_fraction": cov["hand0_fraction"], "right_fraction": cov["hand1_fraction"],
        "wrist_to_body_median": float(np.nanmedian(wrist_d)) if np.isfinite(wrist_d).any() else float("nan"),
        "units": units, "joints_output": int(valid.sum()),
        "views_per_joint": float(used.sum(1)[valid].mean()) if valid.any() else float("nan"),
        "sides_from_body": float((assoc.how == 1).mean()), "weights": weights,
    }
    timings["metrics"] = time.perf_counter() - t0
    result = CaptureResult(points_3d=points_3d, valid=valid, views_used=used, points_2d=points_2d,
                           visibility=visibility, side=np.array(SIDES), fps=fps, offsets=off,
                           camera_names=np.array(rig.names), points_3d_raw=raw, body_wrists=body_wrists,
                           seen_views=seen_views, reprojection=reproj, leave_one_out=loo, sync=sync,
                           figures=figures, timings=timings, units=units)
    return result
