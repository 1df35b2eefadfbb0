"""Per-view detection: body pose, hand candidates in wrist-guided crops, visibility of every hand.

Hands in full-body footage are small (40-80 px in a 1080x1920 frame), too small for
MediaPipe's palm detector on the whole frame. So each frame of a view goes through:

1-2. :class:`handvis.detectors.BodyGuidedHandsDetector` in video mode: MediaPipe Pose -> 33 body
   landmarks, whose wrists, elbows and hand points say where the hands are and how big; a square
   crop around each body wrist, upscaled, through a MediaPipe Hands of its own that tracks the
   hand -> hand candidates with 21 keypoints. Every hand found in a crop is kept, whatever side
   the crop was for: which hand it is gets decided later across views, by geometry
   (:mod:`handvis.capture.associate`). MediaPipe Hands also reads the whole frame (``WHOLE_FRAME``):
   where there is no person (close-up footage of hands at a table) it finds the hands, whose size
   suits its palm detector; where there is one, its hands off that person or at one of their wrists
   are kept too (feet and knees are not), so that a hand the wrist crops miss is still found; the
   same hand found twice is kept once;
3. the visibility model (the pipeline's default model, so a new embedded default is picked up
   without a change here) -> P(visible) of the 21 joints of every candidate.

Results of one view are a :class:`ViewDetections`; :func:`detect_view` caches them as
``<cache>/<camera>.npz`` keyed by the video's size and time stamp and the settings, so a
second run (or a run after a crash) skips detection for the views already done.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np

from handvis.io.atomic import atomic_path
from handvis.errors import ImageReadError

from handvis.detectors.body_guided import BODY_ELBOW, BODY_HAND_POINTS, BODY_WRIST  # noqa: F401 (re-exported)

__all__ = ["ViewDetections", "detect_view", "detect_all", "BODY_WRIST", "BODY_ELBOW", "BODY_HAND_POINTS", "MAX_CANDIDATES"]

MAX_CANDIDATES = 4            # hand candidates kept per frame and view (storage width; at most 2 are found)
# MediaPipe Hands also reads the whole frame of every frame, not only where the body gives no wrist
# crop ("fallback"): on close-up footage with a person in view the wrist crops miss hands the
# whole frame finds (caliscope-charuco cam_3: fewer hands than a plain full-frame MediaPipe in 30 of
# 111 frames), so capture's hands are a superset of the plain route's. Measured with
# benchmarks/capture.py: both hands 88.3 -> 89.2 % on caliscope-charuco (the plain route: 88.3 %),
# leave-one-view-out 5.9 -> 6.0 px there and 12.5 -> 12.4 px on pose2sim-demo, 9-13 s more per run.
WHOLE_FRAME = "others"


@dataclass
class ViewDetections:
    """Everything detected in one view. F = frames of this video, K = MAX_CANDIDATES.

    body (F, 33, 2) px, NaN where no body; body_vis (F, 33) MediaPipe Pose visibility;
    hands (F, K, 21, 2) px candidates (NaN rows = no candidate); hand_vis (F, K, 21) visibility
    probabilities of the embedded model; hand_score (F, K) MediaPipe's handedness score (0 = no
    candidate); hand_looks_right (F, K) the hand's side: the body wrist's where it is at one, else
    MediaPipe's handedness (how the hand looks);
    width, height the frame size; fps.
    """

    body: np.ndarray
    body_vis: np.ndarray
    hands: np.ndarray
    hand_vis: np.ndarray
    hand_score: np.ndarray
    hand_looks_right: np.ndarray
    width: int
    height: int
    fps: float

    @property
    def num_frames(self) -> int:
        return len(self.body)

    @property
    def num_candidates(self) -> np.ndarray:
        """(F,) hand candidates per frame."""
        return (self.hand_score > 0).sum(1)

    def save(self, path: Path, key: str) -> None:
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, key=np.array(key), **{fl.name: np.asarray(getattr(self, fl.name)) for fl in fields(self)})

    @classmethod
    def load(cls, path: Path, key: str) -> "ViewDetections | None":
        """The cached detections if ``path`` exists and was made with ``key``, else None."""
        import zipfile

        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["key"]) != key:
                    return None
                values = {fl.name: z[fl.name] for fl in fields(cls)}
        except FileNotFoundError:
            return None
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            # a damaged cache file (a full disk, a copy cut short) is detected again, never fatal
            import warnings

            from handvis.errors import HandvisWarning

            warnings.warn(f"{path}: damaged detection cache ({type(exc).__name__}); detecting this view again",
                          HandvisWarning, stacklevel=2)
            return None
        values["width"], values["height"] = int(values["width"]), int(values["height"])
        values["fps"] = float(values["fps"])
        return cls(**values)


def _cache_key(video: Path, settings: dict) -> str:
    st = video.stat()
    blob = json.dumps({"video": str(video.resolve()), "size": st.st_size, "mtime": int(st.st_mtime),
                       "settings": settings}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()


def _model_key(pipeline: Any = None) -> str:
    """What the cached visibilities depend on: the default model's shipped config (its calibration
    included), or a given pipeline's model config. A new default model or calibration is a new cache."""
    if pipeline is None:
        from handvis.models.net import DEFAULT_MODEL, SHIPPED

        config = SHIPPED[DEFAULT_MODEL] / "config.json"
        return DEFAULT_MODEL + ":" + hashlib.sha1(config.read_bytes()).hexdigest()[:16]
    net = getattr(pipeline, "net", None)
    cfg = getattr(net, "config", None)
    described = json.dumps({"config": dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else repr(cfg),
                            "calibration": repr(getattr(net, "calibration", None)),
                            "score_at": getattr(pipeline, "score_at", None)}, sort_keys=True, default=str)
    return hashlib.sha1(described.encode()).hexdigest()[:16]


def _settings(crop_size: int = 256, min_crop: float = 96.0, pose_scale: float = 0.5, max_frames: int | None = None,
              min_detection: float = 0.2, min_tracking: float = 0.3, pipeline: Any = None) -> dict:
    """What the cached detections depend on (besides the video)."""
    return {"crop": crop_size, "min_crop": min_crop, "pose_scale": pose_scale, "max_frames": max_frames,
            "min_detection": min_detection, "min_tracking": min_tracking, "model": _model_key(pipeline), "whole_frame": WHOLE_FRAME, "version": 7}


def load_cached(video: str | Path, cache_dir: str | Path, max_frames: int | None = None) -> "ViewDetections | None":
    """The cached detections of ``video`` made with detect_view's default settings, or None."""
    video = Path(video)
    path = Path(cache_dir) / f"{video.stem}.npz"
    return ViewDetections.load(path, _cache_key(video, _settings(max_frames=max_frames))) if path.is_file() else None


def detect_view(video: str | Path, *, cache_dir: str | Path | None = None, crop_size: int = 256,
                min_crop: float = 96.0, pose_scale: float = 0.5, max_frames: int | None = None,
                min_detection: float = 0.2, min_tracking: float = 0.3,
                pipeline: Any = None, progress: bool = True, desc: str | None = None,
                on_frame: Callable[[int, np.ndarray], None] | None = None) -> ViewDetections:
    """Body pose, hand candidates and visibility for every frame of one video.

    pose_scale: the frame is downscaled by this factor for MediaPipe Pose (its network sees 256
    px anyway; the full frame only costs conversion time). crop_size: side of the upscaled
    wrist crops given to MediaPipe Hands. pipeline: a HandVisibilityPipeline (default: one with
    the pipeline's default model). max_frames: stop after this many frames (tests).
    """
    from handvis.crop import crop_hands, image_to_crop
    from handvis.detectors.body_guided import BodyGuidedHandsDetector
    from handvis.integrations.mediapipe import torch_threads
    from handvis.inference.video import read_frames, video_info

    video = Path(video)
    info = video_info(video)
    settings = _settings(crop_size, min_crop, pose_scale, max_frames, min_detection, min_tracking, pipeline)
    cache_path = None
    if cache_dir is not None:
        cache_path = Path(cache_dir) / f"{video.stem}.npz"
        cached = ViewDetections.load(cache_path, _cache_key(video, settings))
        if cached is not None:
            return cached
    if pipeline is None:
        from handvis.inference.pipeline import HandVisibilityPipeline
        pipeline = HandVisibilityPipeline()  # the pipeline's default (embedded) model
    try:
        # Video mode: each side's MediaPipe Hands follows its wrist and tracks the hand (no palm
        # detection: faster, and it keeps motion-blurred hands the palm detector misses). Low
        # thresholds: a false or wrong hand is rejected later by geometry, a missed one is lost.
        # At most 2 hands per frame and view.
        detector = BodyGuidedHandsDetector(video=True, whole_frame=WHOLE_FRAME, max_hands=2,
                                           min_detection=min_detection, min_tracking=min_tracking,
                                           crop_size=crop_size, min_crop=min_crop, pose_scale=pose_scale)
    except ImportError as exc:
        raise ImportError(f"handvis capture needs MediaPipe (mediapipe==0.10.14, see docs/mediapipe.md): {exc}") \
            from None
    from tqdm import tqdm

    total = info.frame_count if max_frames is None else min(info.frame_count or max_frames, max_frames)
    body, body_vis, hands, scores, rights = [], [], [], [], []
    crops, crop_kp, crop_index = [], [], []
    bar = tqdm(total=total or None, desc=desc or f"detect {video.name}", unit="frame", disable=None if progress else True)
    try:
        for k, frame in read_frames(video, max_frames=max_frames, strict=False):
            found = detector.hands(frame)
            b, bv = detector.body, detector.body_vis
            kp = np.full((MAX_CANDIDATES, 21, 2), np.nan)
            sc = np.zeros(MAX_CANDIDATES)
            rt = np.zeros(MAX_CANDIDATES, bool)
            if found:
                det_boxes = []
                for i, (pts, score, right) in enumerate(found):
                    kp[i], sc[i], rt[i] = pts, max(score, 1e-3), right
                    lo, hi = pts.min(0), pts.max(0)
                    pad = 0.12 * max(float((hi - lo).max()), 1.0)
                    det_boxes.append(np.concatenate([lo - pad, hi + pad]))
                c, windows = crop_hands(frame, np.stack(det_boxes), rt[:len(found)])
                crops.append(c)
                # the visibility is read at the very keypoints that are triangulated
                crop_kp += [image_to_crop(kp[i], w) for i, w in enumerate(windows)]
                crop_index.extend((len(body), i) for i in range(len(found)))
            body.append(b)
            body_vis.append(bv)
            hands.append(kp)
            scores.append(sc)
            rights.append(rt)
            if on_frame is not None:
                on_frame(k, frame)
            bar.update(1)
    finally:
        bar.close()
        detector.close()
    if not body:
        raise ImageReadError("no frames could be decoded", path=video)
    vis = np.zeros((len(body), MAX_CANDIDATES, 21))
    if crops:
        with torch_threads(1):
            v, _ = pipeline.predict_crops(np.concatenate(crops), keypoints=np.stack(crop_kp))
        for (f, i), row in zip(crop_index, v):
            vis[f, i] = row
    out = ViewDetections(body=np.stack(body), body_vis=np.stack(body_vis), hands=np.stack(hands), hand_vis=vis,
                         hand_score=np.stack(scores), hand_looks_right=np.stack(rights), width=info.width,
                         height=info.height, fps=info.fps)
    if cache_path is not None:
        out.save(cache_path, _cache_key(video, settings))
    return out


def _exit_with_parent() -> None:
    """Worker initializer: the worker ends when the process that started it is gone.

    A ``kill -9`` of ``handvis capture`` gives its pool no chance to stop the workers; each would
    finish its whole video (minutes, about 1 GB each) for nobody. A daemon thread notices the parent's
    death (the worker is handed to another parent) within half a second and ends the worker.
    """
    import os
    import threading
    import time

    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="handvis-exit-with-parent", daemon=True).start()


def _detect_one(video: Path, cache: Path | None, max_frames: int | None) -> ViewDetections:
    import os

    os.environ.setdefault("GLOG_minloglevel", "2")
    import torch

    torch.set_num_threads(1)
    return detect_view(video, cache_dir=cache, max_frames=max_frames, progress=False)


def detect_all(videos: list[Path], names: list[str], cache: Path | None, max_frames: int | None, pipeline: Any,
                progress: bool, workers: int | None) -> list[ViewDetections]:
    """Detections of every view, in parallel processes when ``workers`` > 1 (views are independent)."""
    import multiprocessing
    import os

    from handvis.io import spawned

    spawned.refuse_in_starting_worker("capture")   # a worker importing a script that captures at top level
    V = len(videos)
    if workers is None:
        workers = min(2, os.cpu_count() or 1, V)
    if workers <= 1 or pipeline is not None:
        return [detect_view(video, cache_dir=cache, max_frames=max_frames, pipeline=pipeline, progress=progress,
                            desc=f"detect {names[v]} ({v + 1}/{V})") for v, video in enumerate(videos)]
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    out: list[ViewDetections | None] = [load_cached(v, cache, max_frames) if cache is not None else None
                                        for v in videos]
    todo = [v for v in range(V) if out[v] is None]
    if not todo:
        return out  # type: ignore[return-value]
    if spawned.main_reimportable():
        from concurrent.futures.process import BrokenProcessPool

        ctx = multiprocessing.get_context("spawn")  # fresh interpreters: MediaPipe and torch do not like fork
        try:
            with spawned.marking_workers(), ProcessPoolExecutor(
                    max_workers=min(int(workers), len(todo)), mp_context=ctx, initializer=_exit_with_parent) as pool:
                futures = {pool.submit(_detect_one, videos[v], cache, max_frames): v for v in todo}
                from concurrent.futures import as_completed
                for fut in tqdm(as_completed(futures), total=len(todo),
                                desc=f"detect {len(todo)} views ({workers} processes)", unit="view",
                                disable=None if progress else True):
                    out[futures[fut]] = fut.result()
        except BrokenProcessPool:
            # A worker died before it could say why: most often a script that calls handvis at its top
            # level (spawned workers import the script again and start capture themselves). The views
            # already detected are kept; the others are detected here, one after another.
            import warnings

            from handvis.errors import HandvisWarning

            warnings.warn("capture: a detection worker process stopped, so the remaining views are detected in "
                          "this process (slower); if your script calls handvis at its top level, put that call "
                          "under `if __name__ == \"__main__\":` (worker processes import the script again)",
                          HandvisWarning, stacklevel=2)
    left = [v for v in range(V) if out[v] is None]
    for v in left:   # in this process: one worker, or what the pool could not do
        out[v] = detect_view(videos[v], cache_dir=cache, max_frames=max_frames, progress=progress,
                             desc=f"detect {names[v]} ({v + 1}/{V})")
    return out  # type: ignore[return-value]

