"""What can be checked from the videos' headers and the calibration before any frame is decoded.

Detection takes minutes; every mistake that the files themselves reveal is refused here first,
naming the file and the field: videos paired with the wrong cameras, sizes that differ from the
calibration's, frame rates that differ between cameras, offsets that leave no common frame. What
only decoding reveals (a video that stops early, a camera that sees nobody, a room with no hand)
is checked right after detection (:func:`check_detections`).

Pairing videos with cameras (:func:`match_cameras`): a video named after a camera (``cam01.mp4`` ->
camera ``cam01``; caliscope's ``cam_0.mp4`` -> ``cam_0``) is that camera's. When every video names
a camera, that is the pairing; else, when every video names exactly one camera once case,
separators and leading zeros are ignored (``cam1.mp4`` -> ``cam_01``), that is, and the log says so
(a shell's ``cam*.mp4`` lists cam10 before cam2: an order would swap them); when some do and some do
not, the named ones keep their cameras and the rest are refused (pairing them by order would silently
swap cameras); when none does and the counts agree, the order of the videos is the order of the
cameras, and the log says so.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from handvis.errors import CalibrationError, ConfigError, HandvisError

if TYPE_CHECKING:
    from handvis.capture.detect import ViewDetections
    from handvis.capture.timestamps import FrameTable

__all__ = ["VideoHeader", "read_headers", "match_cameras", "check_sizes", "check_frame_rates",
           "check_common_frames", "check_detections", "fit_to_videos", "NoHandsError", "MAX_CROP_PX", "FPS_TOLERANCE"]


class NoHandsError(HandvisError):
    """No view of the recording shows a hand: there is nothing to triangulate."""


# A video up to this many pixels smaller (or larger) than its calibrated image on a side is taken as a
# centred crop of it (pose2sim-demo: 1080-wide videos of 1088-wide calibrations); more is an error.
MAX_CROP_PX = 16
# Frame rates closer than this (relative) are the same rate (29.97 vs 30 is one rate, 30 vs 60 is not).
FPS_TOLERANCE = 0.01


@dataclass(frozen=True)
class VideoHeader:
    """A video's header: path, frame size (width, height) in px, frame rate, announced frame count."""

    path: Path
    width: int
    height: int
    fps: float
    frames: int


def read_headers(videos: Sequence[str | Path]) -> list[VideoHeader]:
    """Headers of every video (no frame decoded); ConfigError for a missing file."""
    from handvis.inference.video import video_info

    seen: dict[Path, str] = {}
    for video in videos:   # every missing file named before any is opened
        if not Path(video).is_file():
            raise ConfigError("video not found", field=str(video))
        real = Path(video).resolve()
        if real in seen:   # one camera's video twice would triangulate a view with itself
            raise ConfigError(f"given twice (also as {seen[real]}); give one video per camera", field=str(video))
        seen[real] = str(video)
    out = []
    for video in videos:
        path = Path(video)
        info = video_info(path)
        out.append(VideoHeader(path, int(info.width), int(info.height), float(info.fps), int(info.frame_count)))
    return out


def _name_key(name: str) -> str:
    """``Cam_01`` -> ``cam1``: lower case, letters and digits only, numbers without leading zeros."""
    plain = re.sub(r"[^a-z0-9]", "", name.lower())
    return re.sub(r"\d+", lambda m: str(int(m.group())), plain)


def _loose_match(stems: Sequence[str], names: Sequence[str]) -> list[int] | None:
    """Each video's camera where every video's loose name key (:func:`_name_key`) is the key of exactly one
    camera and no two videos share one (``cam1.mp4`` -> ``cam_1`` or ``cam01``); else None."""
    keys = [_name_key(n) for n in names]
    out = []
    for stem in stems:
        hits = [i for i, k in enumerate(keys) if k == _name_key(stem)]
        if len(hits) != 1:
            return None
        out.append(hits[0])
    return out if len(set(out)) == len(out) else None


def match_cameras(videos: Sequence[str | Path], names: Sequence[str], log=None,
                  calibration: str | Path | None = None) -> list[int]:
    """Camera index (into ``names``) of each video; see the module docstring for the rule.
    ``calibration``: the file the names come from, for the messages."""
    stems = [Path(v).stem for v in videos]
    named = [s in names for s in stems]
    repeated = sorted({s for s in stems if named[stems.index(s)] and stems.count(s) > 1})
    if repeated:
        raise CalibrationError(f"the videos {repeated} are given more than once for one camera", field="videos")
    if all(named):
        return [list(names).index(s) for s in stems]
    loose = _loose_match(stems, names)
    if loose is not None:
        if log is not None:
            log("cameras: videos matched to cameras by name, ignoring case, separators and leading zeros: "
                + ", ".join(f"{Path(v).name} -> {names[i]}" for v, i in zip(videos, loose)))
        return loose
    if any(named):
        unnamed = [str(v) for v, ok in zip(videos, named) if not ok]
        free = [n for n in names if n not in stems]
        where = f"the calibration{f' {calibration}' if calibration is not None else ''} ({', '.join(names)})"
        if not free:   # every camera has its video: the calibration lacks these videos' cameras
            raise CalibrationError(f"{', '.join(unnamed)} name(s) no camera of {where}, and every camera there has "
                                   "a video already: the calibration is missing their camera(s)", field="videos")
        raise CalibrationError(f"{', '.join(unnamed)} name(s) no camera of {where} while the other videos do; "
                               f"rename them after their cameras ({', '.join(free)}) so that no two cameras are "
                               "swapped", field="videos")
    if len(videos) != len(names):
        raise CalibrationError(f"{len(videos)} videos but {len(names)} cameras ({', '.join(names)}), and no video is "
                               "named after a camera", field="cameras")
    if log is not None:
        log("cameras: no video is named after a camera, so they are paired in order: "
            + ", ".join(f"{Path(v).name} -> {n}" for v, n in zip(videos, names)))
    return list(range(len(videos)))


def check_sizes(headers: Sequence[VideoHeader], cameras: Sequence, calibration: str | Path | None = None) -> None:
    """Refuse a camera whose calibrated image size differs from its video's by more than MAX_CROP_PX."""
    for h, cam in zip(headers, cameras):
        if cam.width is None or cam.height is None:
            continue
        dw, dh = int(cam.width) - h.width, int(cam.height) - h.height
        if abs(dw) > MAX_CROP_PX or abs(dh) > MAX_CROP_PX:
            raise CalibrationError(f"camera '{cam.name}' is calibrated for {int(cam.width)}x{int(cam.height)} px "
                                   f"but its video {h.path.name} is {h.width}x{h.height} px", path=calibration,
                                   field=f"{cam.name}.size")


def check_frame_rates(headers: Sequence[VideoHeader], have_timestamps: bool = False) -> float:
    """The common frame rate; ConfigError when the videos' rates differ (unless frame times are given).

    Without per-frame times, frame k of one video is taken with frame k (+ offset) of the others,
    which is only true at one frame rate: 30 fps beside 60 fps would pair instants 1/60 s apart
    after one frame and a second apart after two minutes.
    """
    rates = np.array([h.fps for h in headers])
    if np.all(np.abs(rates - rates[0]) <= FPS_TOLERANCE * rates[0]):
        return float(rates[0])
    listing = ", ".join(f"{h.path.name} {h.fps:g}" for h in headers)
    if have_timestamps:
        return float(rates.min())
    raise ConfigError(f"the videos have different frame rates ({listing} fps): frames cannot be paired by index; "
                      "give --timestamps FILE with each frame's time, or resample the videos to one rate",
                      field="videos")


def check_common_frames(headers: Sequence[VideoHeader], offsets: Sequence[int] | None,
                        max_frames: int | None = None) -> None:
    """Refuse offsets that leave no frame seen by every video (from the announced frame counts)."""
    if offsets is None:
        return
    counts = [h.frames for h in headers]
    if any(c <= 0 for c in counts):   # a header that announces no count: checked after decoding
        return
    if max_frames is not None:
        counts = [min(c, int(max_frames)) for c in counts]
    common = min(c - int(o) for c, o in zip(counts, np.asarray(offsets) - np.min(offsets)))
    if common <= 0:
        raise ConfigError(f"the offsets {list(map(int, offsets))} leave no common frame (the videos have "
                          f"{counts} frames)", field="--offsets")


def check_detections(dets: Sequence["ViewDetections"], headers, names: Sequence[str], max_frames: int | None,
                      table: "FrameTable | None", log) -> None:
    """What only decoding can tell: videos that stop early, cameras that see nobody, a room with no hand."""
    for d, h, name in zip(dets, headers, names):
        expected = h.frames if max_frames is None else min(h.frames, max_frames)
        if h.frames > 0 and d.num_frames < expected:
            log(f"warning: {h.path.name} ({name}) stopped decoding after {d.num_frames} of its {expected} frames; "
                f"the capture uses those {d.num_frames}")
        if table is not None and table.frames[:, names.index(name)].max() >= d.num_frames:
            need = int(table.frames[:, names.index(name)].max()) + 1
            raise ConfigError(f"{h.path.name} has {d.num_frames} decodable frames, but the timestamps need {need}",
                              field=str(table.source))
    people = [int(np.isfinite(d.body[:, 0, 0]).sum()) for d in dets]
    hands = [int((d.hand_score > 0).any(axis=1).sum()) for d in dets]
    if not any(hands):
        raise NoHandsError(f"no hand was found in any frame of the {len(dets)} videos ("
                           + ", ".join(f"{n}: a person in {p} frames" for n, p in zip(names, people))
                           + "); nothing to triangulate")
    for name, p, k, d in zip(names, people, hands, dets):
        if k == 0:
            log(f"warning: {name} sees no hand in any of its {d.num_frames} frames"
                + ("" if p else " (and no person)") + "; the other views are triangulated without it")


def fit_to_videos(rig, dets: Sequence["ViewDetections"], log):
    """Cameras whose video is a few pixels smaller than the calibrated image: a centred crop.

    pose2sim-demo's cam01/cam02 videos are 1080 wide for a 1088-wide calibration; shifting their
    principal points by the half difference (4 px) lowers the leave-one-view-out error of the
    hands (13.1 -> 12.7 px median), so that is what a small difference is taken to mean. A
    difference of more than 16 px is an error.
    """
    from handvis.triangulation.rig import Camera, CameraRig

    cams = []
    for cam, d in zip(rig, dets):
        if cam.width is None or (cam.width, cam.height) == (d.width, d.height):
            cams.append(cam)
            continue
        dw, dh = cam.width - d.width, cam.height - d.height
        if abs(dw) > MAX_CROP_PX or abs(dh) > MAX_CROP_PX:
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
