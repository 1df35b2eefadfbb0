"""Videos: frames in (RGB), hands tracked and smoothed, overlay video and JSON-lines out, resumable.

Outputs for ``clip.mp4``: ``<out>/clip.jsonl`` (one JSON object per processed frame,
appended and flushed as it goes) and ``<out>/clip.mp4`` (the overlays). The video is H.264
(yuv420p, +faststart: browsers and the web demo play it) when PyAV is installed
(``pip install av``; its wheels bundle FFmpeg with libx264), else OpenCV's MPEG-4 Part 2
(mp4v), which desktop players open but browsers do not; a warning says so.

Per batch of frames: detect, then track (ids, duplicates dropped, sides made consistent;
see tracking.py), then run the network on the tracked hands (so each crop is mirrored by its
track's side), then smooth.

Resuming (``resume=True``): frames already in the JSON-lines file are not predicted
again; their stored hands re-seed the tracker (ids and smoothed visibility) and
are drawn again, so the overlay video comes out whole. A last line cut off by a
kill is dropped. The run's settings (``settings``: model, detector, threshold,
frame step, ...) are kept beside the results (``.<stem>.settings.json``) and a resume
with other settings is refused, so one file never mixes two runs. MediaPipe's
detectors track from frame to frame, so before the first new frame the detector is
run again on up to ``WARM_UP_FRAMES`` stored frames, so the frames after the resume point
come out as an uninterrupted run's (pose2sim-demo cam01 resumed at frame 30: the same boxes,
visibility within 1e-4, from the batches' float sums). If decoding
stops early, everything up to there is kept and VideoDecodeError says so.
"""
from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from handvis._check import check_bool, check_int, check_number
from handvis.io.atomic import write_text
from handvis.errors import ConfigError, ImageReadError
from handvis.joints import VISIBLE_THRESHOLD
from handvis.inference.pipeline import HandResult, HandVisibilityPipeline
from handvis.inference.tracking import HandTracker
from handvis.inference.overlays import draw_hands

WARM_UP_FRAMES = 30  # stored frames the detector sees again before a resumed run's first new frame
VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")


class VideoDecodeError(ImageReadError):
    """A video stopped decoding before its announced end (partial results were kept)."""


def is_video(path: str | Path) -> bool:
    return Path(path).suffix.lower() in VIDEO_EXTS


@dataclass
class VideoInfo:
    fps: float
    width: int
    height: int
    frame_count: int  # as announced by the container (may be 0 or approximate)


@dataclass
class VideoSummary:
    jsonl: Path
    video: Path | None
    processed: int  # frames predicted in this run
    reused: int  # frames taken from an earlier run's JSON lines
    complete: bool
    codec: str | None = None  # of the overlay video: "h264" or "mp4v"


def pyav_available() -> bool:
    try:
        import av  # noqa: F401, PLC0415 (optional dependency)
    except ImportError:
        return False
    return True


NO_PYAV = ("PyAV is not installed, so {path} is MPEG-4 Part 2 (mp4v), which browsers do not play; "
           "for H.264 install it: pip install av (in a handvis checkout: pip install -e \".[video]\")")


class VideoWriter:
    """Writes RGB frames (H, W, 3) uint8 to an mp4: H.264 through PyAV, else mp4v through OpenCV.

    ``codec`` says which ("h264" / "mp4v"). H.264 in yuv420p needs even sizes: an odd last
    row or column is repeated.
    """

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int], *, prefer_h264: bool = True,
                 crf: int = 23):
        self.path = Path(path)
        self.width, self.height = int(size[0]), int(size[1])
        self._container = self._stream = self._cv = None
        if prefer_h264 and pyav_available():
            import av  # noqa: PLC0415

            self._container = av.open(str(self.path), mode="w", format="mp4", options={"movflags": "+faststart"})
            self._stream = self._container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
            self._stream.width, self._stream.height = self.width + self.width % 2, self.height + self.height % 2
            self._stream.pix_fmt = "yuv420p"
            self._stream.options = {"crf": str(crf), "preset": "veryfast"}
            self.codec = "h264"
        else:
            self._cv = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (self.width, self.height))
            if not self._cv.isOpened():
                raise ImageReadError("cannot create the output video (mp4v)", path=self.path)
            self.codec = "mp4v"

    def write(self, rgb: np.ndarray) -> None:
        if self._cv is not None:
            self._cv.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            return
        import av  # noqa: PLC0415

        if rgb.shape[0] % 2 or rgb.shape[1] % 2:
            rgb = np.pad(rgb, ((0, rgb.shape[0] % 2), (0, rgb.shape[1] % 2), (0, 0)), mode="edge")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)

    def close(self) -> None:
        if self._cv is not None:
            self._cv.release()
            self._cv = None
        elif self._container is not None:
            for packet in self._stream.encode():  # flush the encoder
                self._container.mux(packet)
            self._container.close()
            self._container = None


def _open(path: Path) -> cv2.VideoCapture:
    if not path.is_file():
        raise ImageReadError("video file not found", path=path)
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ImageReadError("cannot open this video (unknown format or corrupt file)", path=path)
    return cap


def video_info(path: str | Path) -> VideoInfo:
    """Frame rate, size and announced frame count; ImageReadError if it cannot be opened."""
    cap = _open(Path(path))
    try:
        fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
        return VideoInfo(fps if fps > 0 else 25.0, int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                         int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0))
    finally:
        cap.release()


def read_frames(path: str | Path, *, frame_skip: int = 1, max_frames: int | None = None,
                strict: bool = True) -> Iterator[tuple[int, np.ndarray]]:
    """Yield (frame index, (H, W, 3) uint8 RGB) for every ``frame_skip``-th frame (1 = all).

    At most ``max_frames`` frames are yielded. An empty or unreadable video raises
    ImageReadError; with ``strict``, a video that stops before its announced frame
    count raises VideoDecodeError after the frames it did decode.
    """
    path = Path(path)
    frame_skip = check_int(frame_skip, "frame_skip", minimum=1)
    max_frames = None if max_frames is None else check_int(max_frames, "max_frames", minimum=1)
    cap = _open(path)
    announced = max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0)
    index = yielded = 0
    try:
        while max_frames is None or yielded < max_frames:
            ok = cap.grab()
            if not ok:
                break
            if index % frame_skip == 0:
                ok, bgr = cap.retrieve()
                if not ok or bgr is None:
                    break
                yield index, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                yielded += 1
            index += 1
    finally:
        cap.release()
    if index == 0:
        raise ImageReadError("the video has no decodable frames", path=path)
    finished = max_frames is not None and yielded >= max_frames
    if strict and not finished and announced and index < announced - 1:
        raise VideoDecodeError(f"decoding stopped at frame {index} of {announced}", path=path)


def read_jsonl(path: str | Path) -> dict[int, dict]:
    """{frame index: line} from a results file; a final line cut off mid-write is ignored."""
    path = Path(path)
    done: dict[int, dict] = {}
    if not path.is_file():
        return done
    lines = path.read_text(encoding="utf-8").splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            done[int(rec["frame"])] = rec
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            if i == len(lines) - 1:
                break  # a kill during the last write: that frame is simply redone
            raise ConfigError(f"line {i + 1} is not a results line; remove the file or drop --resume",
                              path=path, field="frame") from None
    return done


def settings_file(out_dir: Path, stem: str) -> Path:
    """Where a video's run settings are kept beside its results."""
    return Path(out_dir) / f".{stem}.settings.json"


def check_same_settings(path: Path, settings: dict, results: Path) -> None:
    """Refuse to resume ``results`` with settings other than those stored in ``path`` (absent: a run
    from before settings were kept, accepted)."""
    if not path.is_file():
        return
    try:
        stored = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return  # unreadable: nothing to compare with (it is rewritten below)
    differ = [f"{k} {stored.get(k)!r} -> {settings.get(k)!r}" for k in sorted(set(stored) | set(settings))
              if stored.get(k) != settings.get(k)]
    if differ:
        raise ConfigError(f"--resume would mix two runs in one file ({'; '.join(differ)}); rerun without --resume "
                          "or with the stored settings", path=results, field="--resume")


def process_video(pipeline: HandVisibilityPipeline, path: str | Path, out_dir: str | Path, *,
                  frame_skip: int = 1, max_frames: int | None = None, smoothing: float = 0.0,
                  resume: bool = False, threshold: float = VISIBLE_THRESHOLD, write_video: bool = True,
                  batch_frames: int = 8, progress: bool = True, tracker: HandTracker | None = None,
                  settings: dict | None = None) -> VideoSummary:
    """Run ``pipeline`` over a video; write ``<out_dir>/<stem>.jsonl`` (+ ``<stem>.mp4``).

    ``settings``: what the results depend on (JSON values); with ``resume`` they must equal the
    stored run's (ConfigError naming the ones that differ).

    Frames are predicted ``batch_frames`` at a time (one forward pass for all their
    hands), then tracked in order. Raises VideoDecodeError after writing partial results
    when decoding fails midway.
    """
    from tqdm import tqdm  # noqa: PLC0415

    frame_skip = check_int(frame_skip, "frame_skip", minimum=1)
    max_frames = None if max_frames is None else check_int(max_frames, "max_frames", minimum=1)
    smoothing = check_number(smoothing, "smoothing", minimum=0.0, below=1.0)
    threshold = check_number(threshold, "threshold", minimum=0.0, maximum=1.0)
    batch_frames = check_int(batch_frames, "batch_frames", minimum=1)
    resume, write_video = check_bool(resume, "resume"), check_bool(write_video, "write_video")
    path, out_dir = Path(path), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    info = video_info(path)
    jsonl_path = out_dir / f"{path.stem}.jsonl"
    video_path = out_dir / f"{path.stem}.mp4"
    settings_path = settings_file(out_dir, path.stem)
    if settings is not None:
        settings = {**settings, "frame_skip": frame_skip, "smoothing": smoothing, "threshold": threshold}
    if resume and jsonl_path.is_file() and settings is not None:
        check_same_settings(settings_path, settings, jsonl_path)
    done = read_jsonl(jsonl_path) if resume else {}
    if resume and jsonl_path.is_file():  # rewrite without a cut-off last line, in frame order
        write_text(jsonl_path, "".join(json.dumps(done[k]) + "\n" for k in sorted(done)))
    if settings is not None:
        write_text(settings_path, json.dumps(settings, indent=1, sort_keys=True) + "\n")
    warm_up: list[tuple[int, np.ndarray]] = []  # the stored frames just before the next new one
    tracker = tracker or HandTracker(smoothing=smoothing)
    writer, tmp_video = None, None
    if write_video:
        tmp_video = out_dir / f".{path.stem}.partial.mp4"
        writer = VideoWriter(tmp_video, info.fps / frame_skip, (info.width, info.height))
        if writer.codec != "h264":
            warnings.warn(NO_PYAV.format(path=video_path), stacklevel=2)
    expected = info.frame_count // frame_skip if info.frame_count else None
    if max_frames is not None:
        expected = min(expected, max_frames) if expected is not None else max_frames
    bar = tqdm(total=expected, desc=path.name, unit="frame", disable=None if progress else True)
    counts = {"processed": 0, "reused": 0}
    pending: list[tuple[int, np.ndarray]] = []
    complete = False

    def emit(index: int, frame: np.ndarray, hands: list[HandResult]) -> None:
        if writer is not None:
            writer.write(draw_hands(frame, hands, threshold=threshold))
        bar.update(1)

    def flush(sink) -> None:
        if not pending:
            return
        frames = [f for _, f in pending]
        dets = [pipeline.detect(f, f"{path.name}#{i}") for i, f in pending]
        ids = [tracker.assign(d) for d in dets]  # in frame order, before the crops are mirrored by side
        results = pipeline.predict_detections(frames, dets)
        for (index, frame), hands, tids in zip(pending, results, ids):
            tracker.smooth(hands, tids)
            rec = {"frame": index, "time": round(index / info.fps, 4), "width": frame.shape[1],
                   "height": frame.shape[0], "hands": [h.to_dict(threshold) for h in hands]}
            sink.write(json.dumps(rec) + "\n")
            sink.flush()  # per frame: a killed run keeps every finished frame
            os.fsync(sink.fileno())
            counts["processed"] += 1
            emit(index, frame, hands)
        pending.clear()

    try:
        with open(jsonl_path, "a" if resume else "w", encoding="utf-8") as sink:
            try:
                for index, frame in read_frames(path, frame_skip=frame_skip, max_frames=max_frames):
                    if index in done:
                        flush(sink)
                        hands = [HandResult.from_dict(d) for d in done[index].get("hands", [])]
                        tracker.restore(hands)
                        counts["reused"] += 1
                        emit(index, frame, hands)
                        warm_up = (warm_up + [(index, frame)])[max(0, len(warm_up) + 1 - WARM_UP_FRAMES):]
                        continue
                    if pipeline.detector is not None:  # its own tracking picks up where the stored run was
                        for old_index, old in warm_up:  # (the detector alone: keypoint sources keep no state)
                            pipeline.detector(old, name=f"{path.name}#{old_index}")
                    warm_up = []
                    pending.append((index, frame))
                    if len(pending) >= batch_frames:
                        flush(sink)
            except VideoDecodeError as exc:
                flush(sink)  # keep the frames decoded before the failure
                raise VideoDecodeError(f"{exc}; results for the {counts['processed'] + counts['reused']} "
                                       f"frames before it are kept in {jsonl_path}") from None
            flush(sink)
            complete = True
    finally:
        bar.close()
        if writer is not None:
            writer.close()
            os.replace(tmp_video, video_path)  # partial or whole, it is what was processed
    return VideoSummary(jsonl_path, video_path if write_video else None, counts["processed"], counts["reused"],
                        complete, writer.codec if writer is not None else None)
