"""Write synthetic hands to disk: the HInt layout and handvis-multiview scenes, in parallel.

Every sample is drawn from its own generator seeded by (seed, index, stream), so a sample
does not depend on which worker made it or on how many were asked for: parallel output is
byte-identical to serial output, and a run can be resumed (samples whose files already
exist are skipped). Every file is written atomically.

HInt layout: ``<out>/{TRAIN,VAL,TEST}_synth_img/<index:07d>_{r,l}.{jpg,json}`` with the HInt
fields (keypoints 21x2, bbox xyxy, occlusion, existence) plus ``labels`` and ``is_right``.
Multi-view: ``<out>/multiview/scene_<index:05d>/scene.json`` + ``images/`` (handvis-multiview v1).
"""
from __future__ import annotations

import collections
import functools
import itertools
import multiprocessing as mp
import os
import signal
import threading
from pathlib import Path
from typing import Callable, Iterable, Iterator

import cv2
import numpy as np
from tqdm import tqdm

from handvis.errors import ConfigError
from handvis.io import atomic, spawned
from handvis.synth.samples import MultiviewSample, Sample, render_hand_sample, sample_multiview

SPLITS: tuple[str, ...] = ("TRAIN", "VAL", "TEST")
SUBSET_SUFFIX = "_synth_img"
MULTIVIEW_DIR = "multiview"
_STREAM_HINT, _STREAM_MULTIVIEW, _STREAM_SPEC = 0, 1, 2
# Sides of the rendered images, in pixels. Under 32 a hand is a few pixels wide; over 2048 a render
# takes about 0.5 GB per worker (100 bytes a pixel) and several seconds, and no hand crop needs more.
SIZE_RANGE = (32, 2048)


def sample_rng(seed: int, index: int, stream: int = _STREAM_HINT) -> np.random.Generator:
    """The generator of sample ``index``: independent of every other sample and of the worker."""
    return np.random.default_rng([int(seed), int(index), int(stream)])


def sample_spec(seed: int, index: int, val_frac: float = 0.1, test_frac: float = 0.1) -> tuple[str, bool]:
    """(split, is_right) of sample ``index``, drawn without rendering (so resuming can find files)."""
    rng = sample_rng(seed, index, _STREAM_SPEC)
    r, side = rng.random(2)
    split = "TEST" if r < test_frac else ("VAL" if r < test_frac + val_frac else "TRAIN")
    return split, bool(side < 0.5)


def hint_paths(out: str | Path, seed: int, index: int, val_frac: float = 0.1,
               test_frac: float = 0.1, name: str = "synth") -> tuple[Path, Path]:
    """(jpg, json) paths of sample ``index`` in the HInt layout, in ``<SPLIT>_<name>_img``."""
    split, is_right = sample_spec(seed, index, val_frac, test_frac)
    base = Path(out) / f"{split}_{name}_img" / f"{index:07d}_{'r' if is_right else 'l'}"
    return base.with_suffix(".jpg"), base.with_suffix(".json")


def _round(a: np.ndarray, nd: int) -> list:
    return np.round(np.asarray(a, float), nd).tolist()


def hint_record(sample: Sample) -> dict:
    """The HInt JSON of a sample: keypoints, bbox, occlusion (1 = occluded), existence (0 = out of frame).

    Joints outside the image get occlusion 0 and existence 0, so the HInt target
    (existence > .5) & (occlusion < .5) equals ``sample.visibility``.  Beyond HInt's fields:
    ``joints_3d`` (21, 3), the camera-frame joints in metres, and ``K``, the intrinsics, so that
    a model can be trained on the true 3D hand (handvis reads them as the hand's depth).
    """
    labels = [str(x) for x in sample.labels]
    return {
        "keypoints": _round(sample.keypoints_2d, 3),
        "bbox": _round(sample.box, 2),
        "occlusion": [int(lab in ("self_occluded", "object_occluded")) for lab in labels],
        "existence": [int(lab != "outside") for lab in labels],
        "labels": labels,
        "is_right": bool(sample.is_right),
        "joints_3d": _round(sample.joints_3d, 5),
        "K": _round(sample.K, 3),
    }


def encode_jpeg(rgb: np.ndarray, quality: int = 92) -> bytes:
    """RGB uint8 (H, W, 3) -> JPEG bytes (BGR on disk, as cv2 writes it)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("cv2.imencode failed")
    return buf.tobytes()


def write_hint_sample(out: str | Path, seed: int, index: int, size: int = 256, val_frac: float = 0.1,
                      test_frac: float = 0.1, quality: int = 92, name: str = "synth", look: str = "plain",
                      occluders: bool | None = None) -> bool:
    """Render and write sample ``index``; False (and no work) if its jpg and json both exist.

    occluders: None puts objects in front of the hand in about half the images; True in all, False in none.
    """
    jpg, js = hint_paths(out, seed, index, val_frac, test_frac, name)
    if jpg.exists() and js.exists():
        return False
    _, is_right = sample_spec(seed, index, val_frac, test_frac)
    sample = render_hand_sample(sample_rng(seed, index, _STREAM_HINT), size=size, is_right=is_right, look=look,
                                occluders=occluders)
    atomic.write_bytes(jpg, encode_jpeg(sample.image, quality))
    atomic.write_json(js, hint_record(sample))
    return True


def multiview_record(mv: MultiviewSample, image_names: list[str], frame_index: int = 0) -> dict:
    """scene.json content (handvis-multiview v1) for one frame with one hand."""
    views = []
    for v, name in zip(mv.views, image_names):
        views.append({
            "image": name,
            "keypoints_2d": _round(v["keypoints_2d"], 3),
            "visibility": [int(x) for x in v["visibility"]],
            "label": [str(x) for x in v["labels"]],
            "box": None if v["box"] is None else _round(v["box"], 2),
        })
    return {
        "format": "handvis-multiview", "version": 1, "units": "m",
        "cameras": [{**c.to_dict(), "name": f"cam{i}"} for i, c in enumerate(mv.cameras)],
        "frames": [{"index": frame_index, "hands": [
            {"is_right": bool(mv.is_right), "joints_3d": _round(mv.joints_3d, 6), "views": views}]}],
    }


def write_multiview_scene(out: str | Path, seed: int, index: int, n_views: int = 4, width: int = 320,
                          height: int = 240, quality: int = 92, look: str = "plain") -> bool:
    """Render and write multi-view scene ``index``; False if its scene.json exists already."""
    folder = Path(out) / MULTIVIEW_DIR / f"scene_{index:05d}"
    if (folder / "scene.json").exists():
        return False
    for part in (folder, folder / "images"):  # what a killed run of this scene left
        atomic.remove_stale_temps(part)
    mv = sample_multiview(sample_rng(seed, index, _STREAM_MULTIVIEW), n_views, width, height, look=look)
    names = [f"images/000000_cam{i}.jpg" for i in range(n_views)]
    for name, view in zip(names, mv.views):
        atomic.write_bytes(folder / name, encode_jpeg(view["image"], quality))
    # scene.json last: its presence marks the scene complete.
    atomic.write_json(folder / "scene.json", multiview_record(mv, names))
    return True


def _init_worker() -> None:
    cv2.setNumThreads(1)  # one process per core; cv2's own threads would oversubscribe
    # Ctrl-C reaches the whole process group: the main process stops the pool and prints one line,
    # the workers (terminated by it) would each print a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _start_pool(ctx, workers: int):
    """A pool whose workers ignore Ctrl-C from their first instruction. ``_init_worker`` alone leaves a
    window: a worker still importing when Ctrl-C comes (slow on a loaded machine) printed a traceback.
    An ignored SIGINT is inherited through spawn's exec, and Python keeps an ignored SIGINT ignored at
    start-up, so the parent ignores it while it starts them."""
    if threading.current_thread() is not threading.main_thread():  # only the main thread may set handlers
        return ctx.Pool(workers, initializer=_init_worker)
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        return ctx.Pool(workers, initializer=_init_worker)
    finally:  # (None: a handler installed outside Python, which cannot be put back; the default is)
        signal.signal(signal.SIGINT, previous if previous is not None else signal.SIG_DFL)


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask, else the machine's count)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def capped_workers(requested: int, work: int, cores: int | None = None) -> int:
    """Processes to start for ``work`` samples: ``requested`` (0 = all cores), never more than the
    cores (more only compete for them) nor than the samples (an idle process still costs its start)."""
    cores = usable_cores() if cores is None else cores
    wanted = cores if requested <= 0 else requested
    return max(1, min(wanted, cores, work))


# At most this many chunks per worker are queued at once: enough that no worker waits for the next
# chunk, few enough that memory does not grow with the number of samples.
IN_FLIGHT_PER_WORKER = 2
MAX_CHUNK = 16


def _call_many(fn: Callable[[int], bool], indices: list[int]) -> int:
    return sum(bool(fn(i)) for i in indices)


def _chunks(indices: Iterable[int], size: int) -> Iterator[list[int]]:
    it = iter(indices)
    while True:
        chunk = list(itertools.islice(it, size))
        if not chunk:
            return
        yield chunk


def run_parallel(fn: Callable[[int], bool], indices: Iterable[int], workers: int = 1, desc: str = "synth",
                 total: int | None = None) -> int:
    """Apply ``fn`` (picklable, e.g. a functools.partial of a module function) to every index.

    The indices are consumed lazily, in chunks of at most 16, and at most ``2 * workers`` chunks are
    queued at a time: memory does not grow with their number (``range(10**9)`` is fine) and the first
    samples are written at once. Uses spawn-started processes when workers > 1. ``total`` (default:
    ``len(indices)`` where it has one) only sizes the progress bar. Returns how many calls returned True.
    """
    if total is None and hasattr(indices, "__len__"):
        total = len(indices)
    done = 0
    if workers > 1 and not spawned.main_reimportable():   # code piped on stdin: workers cannot start
        _warn_in_process("the calling code was read from stdin, which worker processes cannot import")
        workers = 1
    with tqdm(total=total, desc=desc, disable=None, unit="img") as bar:
        if workers <= 1:
            for i in indices:
                done += bool(fn(i))
                bar.update()
            return done
        chunk = max(1, min(MAX_CHUNK, (total or 0) // (workers * 8)))
        ctx = mp.get_context("spawn")
        batches = _chunks(indices, chunk)
        pending: collections.deque = collections.deque()  # (AsyncResult, batch), oldest first
        with spawned.marking_workers() as note, _start_pool(ctx, workers) as pool:

            def collect_oldest() -> int:
                result, batch = pending[0]
                # a pool replaces a worker that dies while it starts, forever: watch for the note of one
                # that found the caller's script starting synth at its top level
                while not result.ready():
                    if spawned.workers_refused(note):
                        raise _WorkersRefused
                    result.wait(0.5)
                written = result.get()  # re-raises a worker's exception here
                pending.popleft()
                bar.update(len(batch))
                return written

            unsent = None   # a batch taken from ``batches`` and not yet in ``pending``
            try:
                for unsent in batches:
                    if len(pending) >= IN_FLIGHT_PER_WORKER * workers:
                        done += collect_oldest()
                    pending.append((pool.apply_async(_call_many, (fn, unsent)), unsent))
                    unsent = None
                while pending:
                    done += collect_oldest()
            except _WorkersRefused:
                pool.terminate()
        left = [batch for _, batch in pending] + ([unsent] if unsent is not None else [])
        if left:   # the pool could not start: what it did not finish is done here
            _warn_in_process("the calling script starts synth at its top level, and worker processes import it "
                             "again; put that call under `if __name__ == \"__main__\":`")
            for batch in itertools.chain(left, batches):   # a sample a worker did write is skipped (resume)
                done += _call_many(fn, batch)
                bar.update(len(batch))
    return done


class _WorkersRefused(Exception):
    """A worker found the caller's script starting synth at its top level (see handvis.io.spawned)."""


def _warn_in_process(why: str) -> None:
    import warnings

    from handvis.errors import HandvisWarning

    warnings.warn(f"synth: rendering in this process, not in worker processes (slower): {why}", HandvisWarning,
                  stacklevel=3)


def _check_common(seed: int, sizes: Iterable[int], field: str) -> None:
    """Refuse a seed numpy cannot take and image sides the renderer should not be asked for."""
    if seed < 0:
        raise ConfigError(f"must be >= 0 (numpy's SeedSequence takes no negative seeds), got {seed}", field="seed")
    lo, hi = SIZE_RANGE
    if any(not lo <= s <= hi for s in sizes):
        raise ConfigError(f"image sides must be {lo}-{hi} px, got {tuple(sizes)}", field=field)


def write_hint_dataset(out: str | Path, n: int, seed: int = 0, size: int = 256, workers: int = 1,
                       val_frac: float = 0.1, test_frac: float = 0.1, quality: int = 92, name: str = "synth",
                       look: str = "plain", occluders: bool | None = None) -> int:
    """Write ``n`` single-hand images in the HInt layout (subsets ``<SPLIT>_<name>_img``); returns how many
    were newly written. The name changes only the folders, never the renders; ``look`` is
    "plain", "photo" or "small" (``handvis.synth.photo``); ``occluders`` as in :func:`write_hint_sample`.

    The samples are rendered and written as they are drawn (memory does not grow with ``n``); a
    second writer on the same ``out`` is refused, and temporary files that a killed run left in the
    subset folders are removed first.
    """
    spawned.refuse_in_starting_worker("synth")   # a worker importing a script that renders at top level
    _check_common(seed, (size,), "size")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fn = functools.partial(write_hint_sample, str(out), seed, size=size, val_frac=val_frac,
                           test_frac=test_frac, quality=quality, name=name, look=look, occluders=occluders)
    with atomic.exclusive(out, "handvis synth", lock_file=None):
        for split in SPLITS:
            atomic.remove_stale_temps(out / f"{split}_{name}_img")
        return run_parallel(fn, range(n), workers, "synth images")


def write_multiview_dataset(out: str | Path, n_scenes: int, n_views: int = 4, seed: int = 0, width: int = 320,
                            height: int = 240, workers: int = 1, quality: int = 92, look: str = "plain") -> int:
    """Write ``n_scenes`` multi-view scenes, streamed as :func:`write_hint_dataset` does; returns how many
    were newly written."""
    spawned.refuse_in_starting_worker("synth")
    _check_common(seed, (width, height), "width/height")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fn = functools.partial(write_multiview_scene, str(out), seed, n_views=n_views, width=width,
                           height=height, quality=quality, look=look)
    with atomic.exclusive(out, "handvis synth", lock_file=None):
        return run_parallel(fn, range(n_scenes), workers, "synth scenes")
