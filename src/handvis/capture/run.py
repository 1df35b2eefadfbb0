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

from handvis.errors import ConfigError
from handvis.triangulation.rig import CameraRig

from handvis.capture import metrics
from handvis.capture.associate import SIDES, associate
from handvis.capture.body import triangulate_body
from handvis.capture.detect import ViewDetections, detect_all
from handvis.capture.filters import choose_filter, smooth
from handvis.capture.outputs import UNIT_METRES
from handvis.capture.inputs import (NoHandsError, check_common_frames, check_detections, check_frame_rates, check_sizes,
                                    fit_to_videos, match_cameras, read_headers)
from handvis.capture.sync import (SyncResult, check_pair_shift, clearly_better, estimate_offsets,
                                  estimate_offsets_hands, refine_by_leaving_out)
from handvis.capture.timestamps import FrameTable, gather_frames, read_timestamps, table_from_offsets
from handvis.capture.weighting import CameraNoise, fit_frames, visibility_weight

CAPTURE_WEIGHTS = ("auto", "visibility", "uniform", "camera-noise")  # reconstruct(weights=...)

__all__ = ["CaptureResult", "run_capture", "reconstruct", "match_cameras", "NoHandsError"]


@dataclass
class CaptureResult:
    """Everything ``handvis capture`` computes. F frames, V views, H = 2 hands (left, right).

    points_3d (F, H, 21, 3) calibration units; valid (F, H, 21); views_used (F, V, H, 21);
    points_2d (F, V, H, 21, 2) the detections each hand was built from (distorted px, NaN where
    missing); visibility (F, V, H, 21); side (H,); fps; offsets (V,); frames (F, V) the video frame
    of each capture frame and view (-1: that camera dropped it; ``k + offsets`` without timestamps); camera_names (V,);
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
    frames: np.ndarray | None = None
    figures: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    units: str = ""


# The adult wrist-to-middle-knuckle length (joint 0 to 9), about 9-10 cm: the ruler every hand carries
HAND_WRIST_TO_MCP_M = 0.095


def guess_units(rig: CameraRig, points_3d: np.ndarray | None = None) -> tuple[str, str]:
    """(units, how) of a calibration that does not say: from the hands' own size where there are hands.

    points_3d (F, H, 21, 3) the triangulated hands, NaN where none: the median wrist-to-middle-knuckle
    length is read in each of mm, cm and m, and the unit that makes it nearest (in ratio) to 9.5 cm is
    taken; a unit off by 10x makes the hand 1 cm or 1 m long. Without hands, the rig's size decides
    between mm and m (camera centres more than 50 units apart -> mm), which cannot tell cm.
    """
    if points_3d is not None:
        with np.errstate(invalid="ignore"):
            bone = np.linalg.norm(points_3d[..., 9, :] - points_3d[..., 0, :], axis=-1)
        bone = bone[np.isfinite(bone) & (bone > 0)]
        if bone.size >= 5:
            length = float(np.median(bone))
            unit = min(UNIT_METRES, key=lambda u: abs(np.log(length * UNIT_METRES[u] / HAND_WRIST_TO_MCP_M)))
            return unit, (f"guessed from the hands' size (wrist to middle knuckle {length:.3g} units = "
                          f"{100 * length * UNIT_METRES[unit]:.1f} cm in {unit}); --units sets it")
    C = rig.centers()
    spread = float(np.linalg.norm(C - C.mean(0), axis=1).mean())
    unit = "mm" if spread > 50 else "m"
    return unit, f"guessed from the rig's size ({spread:.3g} units between cameras); --units sets it"


def check_inputs(videos: Sequence[str | Path], calibration: str | Path | CameraRig, *,
                 offsets: Sequence[int] | None = None, timestamps: str | Path | None = None,
                 filter: str = "butterworth", cutoff_hz: float | None = None, max_frames: int | None = None,
                 log=print) -> tuple[list, CameraRig, FrameTable | None]:
    """Everything the files' headers can tell, before any frame is decoded: (headers, the rig in the
    videos' order, the frame table of ``timestamps`` or None). Raises naming the file and field."""
    from handvis.triangulation.calibration import load_calibration

    headers = read_headers(videos)
    rig_all = calibration if isinstance(calibration, CameraRig) else load_calibration(calibration)
    source = getattr(rig_all[0], "source", None) if isinstance(calibration, CameraRig) else calibration
    rig = rig_all.subset(match_cameras(videos, rig_all.names, log, source))
    check_sizes(headers, list(rig), source)
    fps = check_frame_rates(headers, have_timestamps=timestamps is not None)
    choose_filter(filter, fps, cutoff_hz)
    table = None
    if timestamps is not None:
        table = read_timestamps(timestamps, rig.names, [h.frames for h in headers], calibrated=rig_all.names)
        if max_frames is not None:
            table = table.first_frames(int(max_frames))
    check_common_frames(headers, offsets, max_frames)
    return headers, rig, table


def _undistort(rig: CameraRig, v: int, pts: np.ndarray) -> np.ndarray:
    return rig[v].undistort_points(pts) if rig[v].has_distortion else pts


def run_capture(videos: Sequence[str | Path], calibration: str | Path | CameraRig, out_dir: str | Path | None = None,
                *, offsets: Sequence[int] | None = None, timestamps: str | Path | None = None, max_offset: int = 10,
                filter: str = "butterworth", cutoff_hz: float | None = None, ransac_px: float = 15.0,
                pair_px: float = 20.0, add_px: float = 25.0,
                max_frames: int | None = None, progress: bool = True, pipeline: Any = None,
                write: bool = True, overlays: bool = True, plot: bool = True, overlay_scale: float = 0.5,
                units: str | None = None, workers: int | None = None, weights: str = "auto",
                log=print) -> CaptureResult:
    """3D hands from synchronised videos. ``offsets`` None = estimate them (see :mod:`.sync`), unless
    ``timestamps`` (a caliscope ``timestamps.csv``) says which frames were taken together.
    ``cutoff_hz`` None = the filter that suits the frame rate (:func:`.filters.choose_filter`).
    ``weights``: see :func:`reconstruct` ("auto": visibility, uniform or camera-noise, whichever this
    recording's leave-one-view-out median prefers on the frames the camera noise was not fitted on).

    Everything the files' headers can tell (a camera missing, sizes, frame rates, offsets that leave
    no common frame, timestamps naming unknown cameras) is checked before detection starts.

    workers: processes detecting views in parallel (default: 2 where there are >= 2 CPUs; each
    view is independent until synchronisation). A given ``pipeline`` runs in this process.

    out_dir: where the outputs (and the per-view detection cache, ``cache/``) go; None with
    ``write=False`` runs in memory. The remaining options are those of ``handvis capture``.
    """
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    videos = [Path(v) for v in videos]
    if len(videos) < 2:
        raise ConfigError("give at least 2 videos", field="videos")
    if offsets is not None and timestamps is not None:
        raise ConfigError("give either --offsets or --timestamps, not both", field="--timestamps")
    out = Path(out_dir) if out_dir is not None else None
    cache = out / "cache" if (out is not None and write) else None
    if write and out is not None:   # what a killed run left (a hidden half overlay, a half cache file)
        from handvis.io.atomic import remove_stale_temps
        for folder in (out, out / "cache"):
            for stale in remove_stale_temps(folder):
                log(f"removed {stale}, left by an interrupted run")
    headers, rig, table = check_inputs(videos, calibration, offsets=offsets, timestamps=timestamps, filter=filter,
                                       cutoff_hz=cutoff_hz, max_frames=max_frames, log=log)

    t0 = time.perf_counter()
    dets = detect_all(videos, [c.name for c in rig], cache, max_frames, pipeline, progress, workers)
    timings["detection"] = time.perf_counter() - t0
    check_detections(dets, headers, rig.names, max_frames, table, log)
    rig = fit_to_videos(rig, dets, log)  # the overlays below need the same cameras as reconstruct
    result = reconstruct(dets, rig, offsets=offsets, frame_table=table, max_offset=max_offset, filter=filter,
                         cutoff_hz=cutoff_hz, ransac_px=ransac_px, pair_px=pair_px, add_px=add_px, units=units,
                         weights=weights, log=log)
    result.timings = {**timings, **result.timings}
    if write and out is not None:
        from handvis.capture import outputs
        t0 = time.perf_counter()
        outputs.write_all(result, out, videos=videos, rig=rig, overlays=overlays, plot=plot,
                          overlay_scale=overlay_scale, progress=progress, log=log)
        result.timings["outputs"] = time.perf_counter() - t0
    result.timings["total"] = time.perf_counter() - t_start
    return result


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
                frame_table: FrameTable | None = None, max_offset: int = 10, filter: str = "butterworth",
                cutoff_hz: float | None = None, ransac_px: float = 15.0, pair_px: float = 20.0, add_px: float = 25.0,
                units: str | None = None, weights: str = "visibility", log=print) -> CaptureResult:
    """Everything after detection: sync, body, association, robust triangulation, filter, figures.

    dets: one :class:`ViewDetections` per camera of ``rig`` (same order). weights: what weights
    each view's joint in association and triangulation: "visibility" (the model's, the paper's
    weighting), "uniform" (every detected joint alike), a function ``(points_2d (F, H, V, 21, 2),
    visibility (F, H, V, 21), rig) -> weights (F, H, V, 21)`` applied after a uniform association (for
    benchmarks: an oracle), "camera-noise" (visibility x each camera's noise at each joint, learned
    from this recording's leave-one-view-out residuals: :mod:`handvis.capture.weighting`), or "auto":
    all three, keeping the one with the lowest leave-one-view-out median on the frames the noise was
    not fitted on (caliscope-charuco: camera-noise; pose2sim-demo: camera-noise by 0.17 px; pose2sim
    resampled to 10 and 6 fps: uniform). The output ``visibility`` is the model's either way. frame_table: which frame of each
    view belongs to each capture frame (from timestamps); else ``offsets``, else estimated."""
    from handvis.triangulation.rig import triangulate_ransac  # takes the rig (undistorts)

    prior_fn = weights if callable(weights) else None   # benchmarks: weights from a function (an oracle)
    if prior_fn is not None:
        weights = getattr(prior_fn, "__name__", "custom")
    elif weights not in CAPTURE_WEIGHTS:
        raise ConfigError(f"weights must be one of {', '.join(CAPTURE_WEIGHTS)}, got {weights!r}", field="--weights")
    if weights in ("auto", "camera-noise"):
        opts = dict(max_offset=max_offset, filter=filter, cutoff_hz=cutoff_hz, ransac_px=ransac_px, pair_px=pair_px,
                    add_px=add_px, units=units, frame_table=frame_table)
        return _learned_weights(dets, rig, offsets, weights, opts, log)
    timings: dict[str, float] = {}
    V = len(dets)
    if V != len(rig):
        raise ConfigError(f"{V} views of detections for {len(rig)} cameras", field="cameras")
    rig = fit_to_videos(rig, dets, log)

    t0 = time.perf_counter()
    P = rig.projections()
    body_u = [_undistort(rig, v, d.body) for v, d in enumerate(dets)]
    sync = None
    lengths = [d.num_frames for d in dets]
    if frame_table is not None:
        table = frame_table
        off = table.offsets()
        log(table.describe(rig.names))
    elif offsets is None:
        # The body first: 33 landmarks in nearly every frame of every view give a smooth cost whose
        # minimum does not depend on the hand detector. Each view's shift is then the one that the other
        # views predict best (leaving it out), kept only where it clearly beats no shift: on pose2sim-demo
        # cam03 +4 (27.6 px against 35.7 at 0, lower in 75 of 96 frames), on caliscope-charuco none.
        # Hands where there is no body; their minimum is refined where it is unclear, and an estimate
        # that does not clearly beat no shift is dropped the same way.
        body_w = [np.where(d.body_vis >= 0.5, d.body_vis, 0.0) for d in dets]
        sync = estimate_offsets(body_u, body_w, P, max_offset=max_offset)
        if np.isfinite(sync.costs[np.arange(V) != sync.reference]).any(axis=1).all():
            log(sync.describe(rig.names) + " (from the body)")
            off = sync.offsets
            if V >= 3:   # leaving a view out needs two others to triangulate from
                off = refine_by_leaving_out(body_u, body_w, P, off, max_offset=max_offset, names=rig.names, log=log)
            else:
                off = check_pair_shift(body_u, body_w, P, off, names=rig.names, log=log)
        else:
            hands_u = [_undistort(rig, v, d.hands) for v, d in enumerate(dets)]
            sync = estimate_offsets_hands(hands_u, P, max_offset=max_offset) or sync
            off = sync.offsets
            log(sync.describe(rig.names))
            off = _refine_unclear(dets, rig, sync, off, pair_px=pair_px, add_px=add_px, ransac_px=ransac_px,
                                  log=log)
            off = _keep_zero_unless_clearly_better(dets, rig, np.asarray(off, int), log=log, pair_px=pair_px,
                                                   add_px=add_px, ransac_px=ransac_px, weights=weights)
        sync.offsets = off
        table = table_from_offsets(lengths, off)
    else:
        off = np.asarray(offsets, int)
        if len(off) != V:
            raise ConfigError(f"{len(off)} offsets for {V} videos", field="--offsets")
        off = off - off.min()
        table = table_from_offsets(lengths, off)
    timings["sync"] = time.perf_counter() - t0

    hands_u = [_undistort(rig, v, d.hands) for v, d in enumerate(dets)]

    def align_and_associate(table: FrameTable):
        body2d = gather_frames(body_u, table)                                      # (F, V, 33, 2)
        F = len(body2d)
        body_vis = np.nan_to_num(gather_frames([d.body_vis for d in dets], table))
        cands_u = gather_frames(hands_u, table)                                    # (F, V, K, 21, 2)
        cand_vis = np.nan_to_num(gather_frames([d.hand_vis for d in dets], table))
        looks_right = gather_frames([d.hand_looks_right for d in dets], table)
        body = triangulate_body(body2d, body_vis, P)
        body_wrists = np.stack([body.wrist(s) for s in SIDES], axis=1)             # (F, 2, 3)
        assoc = associate(cands_u, visibility_weight(cand_vis) if weights == "visibility" else np.ones_like(cand_vis),
                          looks_right,
                          P, body_wrists=body_wrists, scale=body.forearm, pair_px=pair_px, add_px=add_px)
        return F, body, body_wrists, cands_u, cand_vis, assoc

    t0 = time.perf_counter()
    F, body, body_wrists, cands_u, cand_vis, assoc = align_and_associate(table)
    timings["association"] = time.perf_counter() - t0
    cands = gather_frames([d.hands for d in dets], table)                          # distorted, as detected
    t0 = time.perf_counter()
    m = assoc.members                                                              # (F, H, V)
    f_idx = np.arange(F)[:, None, None]
    v_idx = np.arange(V)[None, None, :]
    mk = np.maximum(m, 0)
    pts2d = np.where((m >= 0)[..., None, None], cands[f_idx, v_idx, mk], np.nan)   # (F, H, V, 21, 2)
    vis = np.where((m >= 0)[..., None], cand_vis[f_idx, v_idx, mk], np.nan)       # (F, H, V, 21)
    if prior_fn is not None:
        prior = np.where(np.isfinite(vis), prior_fn(pts2d, vis, rig), 0.0)
    else:
        prior = np.where(np.isfinite(vis), visibility_weight(vis) if weights == "visibility" else 1.0, 0.0)
    res, inliers = triangulate_ransac(pts2d, rig, prior, threshold_px=ransac_px, min_views=2)
    valid = res.valid
    views_used = inliers & valid[:, :, None, :]
    raw = np.where(valid[..., None], res.points_3d, np.nan)
    timings["triangulation"] = time.perf_counter() - t0
    fps = float(dets[0].fps)
    method, cutoff, filter_why = choose_filter(filter, fps, cutoff_hz)
    log(f"filter: {filter_why}")
    smoothed = smooth(raw, fps, method, cutoff)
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
    units_how = "given (--units)"
    if not units:
        units, units_how = guess_units(rig, raw)
        log(f"units: {units}, {units_how}")
    figures = {
        "frames": F, "views": V, "offsets": off.tolist(),
        "reprojection_mean_px": float(np.nanmean(reproj)), "reprojection_median_px": float(np.nanmedian(reproj)),
        "leave_one_out_median_px": float(np.nanmedian(loo)) if np.isfinite(loo).any() else float("nan"),
        "leave_one_out_mean_px": float(np.nanmean(loo)) if np.isfinite(loo).any() else float("nan"),
        "both_hands_fraction": cov["both_fraction"], "both_hands_frames_seen": cov["both_frames_seen"],
        "left_fraction": cov["hand0_fraction"], "right_fraction": cov["hand1_fraction"],
        "wrist_to_body_median": float(np.nanmedian(wrist_d)) if np.isfinite(wrist_d).any() else float("nan"),
        "units": units, "units_how": units_how, "joints_output": int(valid.sum()),
        "views_per_joint": float(used.sum(1)[valid].mean()) if valid.any() else float("nan"),
        "sides_from_body": float((assoc.how == 1).mean()), "weights": weights, "filter": filter_why,
        "sync": ("timestamps " + str(frame_table.source.name if frame_table.source else "")) if frame_table is not None
        else ("estimated" if offsets is None else "given"),
    }
    timings["metrics"] = time.perf_counter() - t0
    result = CaptureResult(points_3d=points_3d, valid=valid, views_used=used, points_2d=points_2d,
                           visibility=visibility, side=np.array(SIDES), fps=fps, offsets=off,
                           camera_names=np.array(rig.names), points_3d_raw=raw, body_wrists=body_wrists,
                           seen_views=seen_views, reprojection=reproj, leave_one_out=loo, sync=sync,
                           frames=table.frames, figures=figures, timings=timings, units=units)
    return result


def _learned_weights(dets, rig: CameraRig, offsets, mode: str, opts: dict, log) -> CaptureResult:
    """``--weights auto`` / ``camera-noise``: reconstructions weighted by visibility, uniformly, and by
    visibility x each camera's noise (:class:`handvis.capture.weighting.CameraNoise`, fitted on every
    other frame of the uniform one); ``auto`` keeps the one with the lowest leave-one-view-out median on
    the frames the noise was not fitted on (visibility first on a tie), ``camera-noise`` the last."""
    by_vis = reconstruct(dets, rig, offsets=offsets, weights="visibility", log=log, **opts)
    same_sync = None if opts.get("frame_table") is not None else by_vis.offsets
    quiet = lambda *_: None  # noqa: E731 (the first run already said what sync, filter and units did)
    later = {**opts, "units": by_vis.units}   # the units are decided once, by the run that logged how
    uniform = reconstruct(dets, rig, offsets=same_sync, weights="uniform", log=quiet, **later)
    fitted = fit_frames(len(uniform.leave_one_out))
    noise = CameraNoise(uniform.leave_one_out, fitted)
    learned = reconstruct(dets, rig, offsets=same_sync, weights=noise, log=quiet, **later)
    learned.figures["weights"] = "camera-noise"
    runs = {"visibility": by_vis, "uniform": uniform, "camera-noise": learned}
    held_out = {k: r.leave_one_out[~fitted] for k, r in runs.items()}
    medians = {k: float(np.nanmedian(e)) if np.isfinite(e).any() else float("nan") for k, e in held_out.items()}
    log(noise.describe(rig.names))
    if mode == "camera-noise":
        best = learned
    elif not any(np.isfinite(m) for m in medians.values()):   # leaving a view out needs >= 3 views
        best = by_vis
        log("weights: visibility (no joint of the held-out frames is seen by 3 or more views, so the weightings "
            "cannot be compared by leaving a view out)")
    else:
        name = min((k for k in runs if np.isfinite(medians[k])), key=lambda k: medians[k])
        best = runs[name]
        log(f"weights: {name} (leave-one-view-out median on the frames the camera noise was not fitted on: "
            + ", ".join(f"{k} {m:.2f} px" for k, m in medians.items()) + ")")
    best.figures["weights_compared"] = medians
    if noise.learned:
        best.figures["camera_noise_px"] = dict(zip(rig.names, np.median(noise.sigma, axis=1).round(2).tolist()))
    best.figures["units_how"] = by_vis.figures["units_how"]
    best.sync = by_vis.sync
    best.timings = {k: sum(r.timings.get(k, 0.0) for r in runs.values()) for k in by_vis.timings}
    return best


def _keep_zero_unless_clearly_better(dets, rig, off: np.ndarray, *, log=print, **kw) -> np.ndarray:
    """Each view's estimated offset, or 0 where the estimate does not clearly beat 0 for that view.

    For a view v whose estimate is not 0, the hands are triangulated from the other views alone (their
    offsets are the same either way) and projected into v; in each frame, the error is that of v's
    nearest hand candidate at the estimated offset, against the same at offset 0, and the two are
    compared frame by frame (:func:`.sync.clearly_better`). Using all of v's candidates, not only the
    joints that the reconstruction kept, matters: a wrong offset makes the robust triangulation drop
    v's joints, and what it keeps then agrees well.
    """
    if not off.any():
        return off
    try:
        estimated = reconstruct(dets, rig, offsets=off, filter="none", log=lambda *_: None, **kw)
    except ConfigError:
        return np.zeros_like(off)
    out = off.copy()
    for v in np.flatnonzero(off):
        predicted = _predict_view(estimated, rig, v)                               # (F, H, 21, 2) distorted px
        F = len(predicted)
        a = _nearest_candidate_error(predicted, dets[v].hands, np.arange(F) + int(off[v]))
        b = _nearest_candidate_error(predicted, dets[v].hands, np.arange(F))
        better, why = clearly_better(a, b)
        if better:
            log(f"sync: {rig[v].name} offset {off[v]} kept: it beats 0 clearly ({why})")
        else:
            out[v] = 0
            log(f"sync: {rig[v].name} offset {off[v]} estimated, 0 kept: the estimate is not clearly better ({why})")
    return out - out.min()


def _predict_view(result: CaptureResult, rig: CameraRig, v: int) -> np.ndarray:
    """(F, H, 21, 2) the hands triangulated from every used view but v, projected into v (NaN: too few)."""
    from handvis.triangulation.rig import triangulate

    pts = np.moveaxis(result.points_2d, 1, 2)                                      # (F, H, V, 21, 2)
    w = np.moveaxis(result.views_used, 1, 2).astype(float)
    w[:, :, v] = 0.0
    X = triangulate(pts, rig, w, min_views=2)
    return rig[v].project(np.where(X.valid[..., None], X.points_3d, np.nan))


def _nearest_candidate_error(predicted: np.ndarray, cands: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """(F,) per capture frame, the mean over hands of the median joint distance (px) from the predicted
    hand to the nearest candidate of the view's video frame ``frames[k]``; NaN where none can be measured.
    predicted (F, H, 21, 2); cands (F_v, K, 21, 2) the view's candidates."""
    import warnings

    F = len(predicted)
    out = np.full(F, np.nan)
    ok = (frames >= 0) & (frames < len(cands))
    c = cands[frames[ok]]                                                          # (n, K, 21, 2)
    d = np.linalg.norm(predicted[ok][:, :, None] - c[:, None], axis=-1)            # (n, H, K, 21)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        per = np.nanmin(np.nanmedian(d, axis=-1), axis=-1)                         # (n, H)
        out[ok] = np.nanmean(per, axis=-1)
    return out
