"""Per-frame synchronisation from a recorder's frame times: which frame of each video was taken together.

A frame table is an int array ``(F, V)``: row k lists, for each view, the index of the video frame
that belongs to capture frame k, or -1 where that camera dropped the frame. Constant offsets are the
special case ``table[k, v] = k + offsets[v]`` (:func:`table_from_offsets`).

caliscope's ``timestamps.csv`` (``sync_index, cam_id, frame_index, frame_time``; github mprib/caliscope)
says it directly: the frames that share a ``sync_index`` were taken together, one row per camera and
frame, and a camera missing from a sync_index dropped that frame. Its ``frame_index`` counts the frames
of the camera's recording; a video that holds fewer frames than that count holds the listed frames in
their order (the recording trimmed to its synchronised part), which :func:`read_timestamps` checks
against the video's frame count.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from handvis.errors import AnnotationError, ConfigError

__all__ = ["FrameTable", "read_timestamps", "table_from_offsets", "gather_frames", "TIMESTAMP_COLUMNS"]

TIMESTAMP_COLUMNS = ("sync_index", "cam_id", "frame_index", "frame_time")


@dataclass
class FrameTable:
    """frames (F, V) video frame index per capture frame and view (-1 = dropped); times (F, V) seconds
    (NaN where unknown); source the file it came from (None for offsets); spread_s (F,) the largest
    difference of frame times within a row (how simultaneous the row's frames were)."""

    frames: np.ndarray
    times: np.ndarray
    source: Path | None = None

    @property
    def spread_s(self) -> np.ndarray:
        t = np.where(self.frames >= 0, self.times, np.nan)
        known = np.isfinite(t).any(axis=1)
        out = np.full(len(t), np.nan)
        out[known] = np.nanmax(t[known], axis=1) - np.nanmin(t[known], axis=1)
        return out

    def offsets(self) -> np.ndarray:
        """(V,) the typical offset of each view: its median of video frame - capture frame, min 0."""
        k = np.arange(len(self.frames))[:, None]
        d = np.where(self.frames >= 0, self.frames - k, np.nan)
        known = np.isfinite(d).any(axis=0)
        off = np.zeros(d.shape[1], int)
        off[known] = np.round(np.nanmedian(d[:, known], axis=0)).astype(int)
        return off - off.min()

    def first_frames(self, n: int) -> "FrameTable":
        """The table of the videos' first ``n`` frames (later ones dropped; rows left empty removed)."""
        frames = np.where(self.frames < n, self.frames, -1)
        keep = (frames >= 0).any(axis=1)
        return FrameTable(frames=frames[keep], times=self.times[keep], source=self.source)

    def describe(self, names: Sequence[str]) -> str:
        F = len(self.frames)
        dropped = {n: int((self.frames[:, v] < 0).sum()) for v, n in enumerate(names)}
        spread = self.spread_s
        finite = spread[np.isfinite(spread)]
        parts = [f"sync: {F} frames from {self.source.name if self.source else 'offsets'}"]
        if any(dropped.values()):
            parts.append("dropped " + ", ".join(f"{n} {d}" for n, d in dropped.items() if d))
        if finite.size:
            parts.append(f"frame times within a row: median spread {1000 * np.median(finite):.1f} ms, "
                         f"max {1000 * finite.max():.1f} ms")
        return "; ".join(parts)


def table_from_offsets(lengths: Sequence[int], offsets: Sequence[int]) -> FrameTable:
    """The table of constant offsets: frame k of the capture is frame k + offsets[v] of view v."""
    off = np.asarray(offsets, int) - int(np.min(offsets))
    F = min(int(n) - int(o) for n, o in zip(lengths, off))
    if F <= 0:
        raise ConfigError(f"the offsets {off.tolist()} leave no common frame (lengths {list(map(int, lengths))})",
                          field="--offsets")
    frames = np.arange(F)[:, None] + off[None, :]
    return FrameTable(frames=frames, times=np.full(frames.shape, np.nan))


def gather_frames(arrays: Sequence[np.ndarray], table: FrameTable | np.ndarray) -> np.ndarray:
    """Stack per-view arrays (F_v, ...) into (F, V, ...) by the table; dropped frames are NaN (False for bools)."""
    frames = table.frames if isinstance(table, FrameTable) else np.asarray(table)
    F, V = frames.shape
    first = np.asarray(arrays[0])
    fill = False if first.dtype == bool else np.nan
    dtype = bool if first.dtype == bool else np.result_type(first.dtype, np.float64)
    out = np.full((F, V) + first.shape[1:], fill, dtype=dtype)
    for v, a in enumerate(arrays):
        idx = frames[:, v]
        ok = (idx >= 0) & (idx < len(a))
        out[ok, v] = np.asarray(a)[idx[ok]]
    return out


def _int(row: dict, key: str, path: Path, line: int) -> int:
    value = row.get(key)
    try:
        return int(str(value).strip())
    except (TypeError, ValueError):
        raise AnnotationError(f"line {line}: '{key}' must be a whole number, got {value!r}", path=path,
                              field=key) from None


def read_timestamps(path: str | Path, camera_names: Sequence[str], frame_counts: Sequence[int],
                    calibrated: Sequence[str] = ()) -> FrameTable:
    """The frame table of a caliscope ``timestamps.csv`` for the cameras ``camera_names`` (video order).

    A ``cam_id`` c matches the camera named ``cam_<c>`` (caliscope's naming) or ``<c>``. Rows of a
    camera that is ``calibrated`` but has no video here (a capture from some of the cameras) are skipped.
    ``frame_counts`` are the videos' frame counts (from their headers; 0 = unknown). Refused, naming
    the file and field: a missing or unreadable file, missing columns, values that are not numbers,
    a camera the file names that is not among the videos, a video the file has no frame of, one
    camera twice in a sync_index, and a video shorter than the frames the file lists for it.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError("timestamps file not found", field=str(path))
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise AnnotationError(f"cannot read ({exc})", path=path) from None
    reader = csv.DictReader(text.splitlines())
    header = [h.strip() for h in (reader.fieldnames or [])]
    missing = [c for c in TIMESTAMP_COLUMNS[:3] if c not in header]
    if missing:
        raise AnnotationError(f"no column {', '.join(repr(m) for m in missing)} (expected a header "
                              f"{','.join(TIMESTAMP_COLUMNS)})", path=path, field=missing[0])
    lookup: dict[str, int | None] = {}
    for v, name in [(None, n) for n in calibrated] + list(enumerate(camera_names)):
        lookup[str(name)] = v
        if str(name).startswith("cam_"):
            lookup[str(name)[4:]] = v
    rows: dict[int, dict[int, tuple[int, float]]] = {}
    per_cam: dict[int, list[int]] = {v: [] for v in range(len(camera_names))}
    for line, raw in enumerate(reader, start=2):
        row = {(k or "").strip(): v for k, v in raw.items()}
        sync, frame = _int(row, "sync_index", path, line), _int(row, "frame_index", path, line)
        cam = str(row.get("cam_id", "")).strip()
        if cam not in lookup:
            known = ", ".join(str(n) for n in dict.fromkeys([*camera_names, *calibrated]))
            raise AnnotationError(f"line {line}: cam_id {cam!r} is none of the videos' cameras ({known})", path=path,
                                  field="cam_id")
        v = lookup[cam]
        if v is None:   # a calibrated camera without a video in this capture
            continue
        try:
            t = float(row.get("frame_time") or "nan")
        except ValueError:
            raise AnnotationError(f"line {line}: 'frame_time' must be a number of seconds, got "
                                  f"{row.get('frame_time')!r}", path=path, field="frame_time") from None
        if v in rows.setdefault(sync, {}):
            raise AnnotationError(f"line {line}: camera {camera_names[v]} appears twice in sync_index {sync}",
                                  path=path, field="sync_index")
        rows[sync][v] = (frame, t)
        per_cam[v].append(frame)
    empty = [camera_names[v] for v, f in per_cam.items() if not f]
    if empty:
        raise AnnotationError(f"no frame of camera(s) {', '.join(map(str, empty))}", path=path, field="cam_id")
    # frame_index -> the video's own frame number (see the module docstring)
    to_video: list[dict[int, int]] = []
    for v, listed in per_cam.items():
        listed = sorted(set(listed))
        n = int(frame_counts[v]) if v < len(frame_counts) else 0
        if n <= 0 or listed[-1] < n:
            to_video.append({f: f for f in listed})
        elif len(listed) <= n:
            to_video.append({f: i for i, f in enumerate(listed)})
        else:
            raise AnnotationError(f"lists {len(listed)} frames of camera {camera_names[v]} (frame_index "
                                  f"{listed[0]}..{listed[-1]}), but its video has only {n}", path=path,
                                  field="frame_index")
    syncs = sorted(rows)
    frames = np.full((len(syncs), len(camera_names)), -1, int)
    times = np.full(frames.shape, np.nan)
    for k, s in enumerate(syncs):
        for v, (f, t) in rows[s].items():
            frames[k, v], times[k, v] = to_video[v][f], t
    return FrameTable(frames=frames, times=times, source=path)
