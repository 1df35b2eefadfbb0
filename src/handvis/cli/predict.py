"""`handvis predict`: per-joint visibility for images, folders and videos, with overlays and JSON."""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np

from handvis.io.atomic import atomic_path, ensure_writable_dir, write_json
from handvis.errors import ConfigError, HandvisWarning, ImageReadError
from handvis.joints import VISIBLE_THRESHOLD

HELP = "predict per-joint visibility for images, folders and videos (overlays + JSON)"
EXAMPLES = """  handvis predict photos/ --out results          # boxes from MediaPipe when installed
  handvis predict hand.jpg --detector whole      # the image is one hand crop
  handvis predict clip.mp4 --smoothing 0.5 --resume
  handvis predict imgs/ --boxes boxes.json --model wilor --device cuda --dtype bf16"""

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("paths", nargs="+", metavar="PATH", help="images, folders of images, or videos")
    p.add_argument("--out", default="handvis_out", help="output folder (default: handvis_out)")
    p.add_argument("--model", default="lite",
                   help="'lite' (the embedded offline default), 'synth' (the older embedded model), a model name "
                        "(wilor, hamer, ...) or a model folder")
    from handvis.detectors import DETECTORS  # noqa: PLC0415 (choices from the registry)

    p.add_argument("--detector", choices=DETECTORS, default=None,
                   help="hand detector (default: boxes if --boxes is given, else body if MediaPipe is installed): "
                        "'body' finds hands around MediaPipe Pose's wrists (small hands in full-body footage) and on "
                        "the whole image where there is no person; 'mediapipe' runs MediaPipe Hands on the whole "
                        "image only; 'whole' treats each image as one hand crop")
    p.add_argument("--boxes", default=None, help="JSON file of hand boxes per image (docs/json_schema.md)")
    p.add_argument("--detector-weights", default=None, help="path to the YOLO detector.pt (default: cache)")
    p.add_argument("--keypoints", choices=("auto", "detector", "model", "wilor", "none"), default="auto",
                   help="2D keypoints for the overlay and JSON: 'auto' (default) the detector's, else the model's "
                        "own landmarks (the points the embedded models score); 'detector' or 'model' only; "
                        "from WiLoR (needs MANO_RIGHT.pkl); or none (per-joint bars instead)")
    p.add_argument("--score-at", choices=("keypoints", "model"), default="keypoints",
                   help="where the embedded models read each joint: at the keypoints (default: the visibility "
                        "belongs to the points drawn and written) or always at their own landmarks")
    p.add_argument("--mano", default=None, help="path to the licensed MANO_RIGHT.pkl (for --keypoints wilor)")
    p.add_argument("--conf", type=float, default=0.5, help="minimum detector score (default 0.5)")
    p.add_argument("--threshold", type=float, default=VISIBLE_THRESHOLD,
                   help="visibility threshold for the 'visible' flags in the JSON (default 0.5)")
    p.add_argument("--save-crops", action="store_true", help="also write each hand's 256x256 crop")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    p.add_argument("--dtype", choices=("auto", "fp32", "bf16", "fp16"), default="auto",
                   help="backbone precision: auto (default) is bf16 where the device runs it natively (a CUDA GPU "
                        "with bf16, a CPU with AVX512-BF16 or AMX), else fp32; bf16 on other CPUs is emulated, "
                        "several times slower")
    p.add_argument("--batch-size", type=int, default=32, help="most hand crops per forward pass")
    p.add_argument("--frame-skip", type=int, default=1, help="videos: process every K-th frame (default 1 = all)")
    p.add_argument("--max-frames", type=int, default=None, help="videos: most frames to process")
    p.add_argument("--smoothing", type=float, default=0.0,
                   help="videos: EMA factor alpha in [0,1) on each track's visibility logits (0 = off)")
    p.add_argument("--resume", action="store_true",
                   help="videos: keep frames already in <name>.jsonl and continue after them")
    p.add_argument("--no-video", action="store_true", help="videos: write only the JSON lines, no overlay video")
    p.add_argument("--max-pixels", type=float, default=None,
                   help="refuse images with more pixels, read from the header before decoding "
                        "(default: $HANDVIS_MAX_PIXELS or 64e6)")


def collect_inputs(paths: list[str]) -> tuple[list[Path], list[Path], list[str]]:
    """(images, videos, problems): folders are expanded (non-recursively, sorted)."""
    from handvis.inference.video import is_video  # noqa: PLC0415

    images, videos, problems = [], [], []
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.is_file())
            found = [f for f in files if f.suffix.lower() in IMAGE_EXTS or is_video(f)]
            subfolders = sum(1 for f in p.iterdir() if f.is_dir() and not f.name.startswith("."))
            if not found:
                problems.append(f"{p}: no images or videos in this folder"
                                + (f" ({subfolders} subfolder(s) are not searched: give them as paths)"
                                   if subfolders else ""))
            elif subfolders:
                print(f"handvis predict: note: {p}: {subfolders} subfolder(s) not searched (give them as paths)",
                      file=sys.stderr)
            for f in found:
                (videos if is_video(f) else images).append(f)
        elif p.is_file():
            (videos if is_video(p) else images).append(p)
        else:
            problems.append(f"{p}: no such file or folder")
    return images, videos, problems


def read_image(path: str | Path, max_pixels: int | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an image file; ImageReadError when it cannot be decoded.

    The pixel count is read from the header first and refused above ``max_pixels``
    (default: $HANDVIS_MAX_PIXELS or 64e6), so a small file cannot decode to gigabytes.
    """
    from handvis.io.imagesize import check_pixels, max_pixels_from  # noqa: PLC0415

    path = Path(path)
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as exc:
        raise ImageReadError(f"cannot read the file ({exc.strerror})", path=path) from None
    if data.size:
        check_pixels(data.tobytes(), max_pixels_from(max_pixels) if max_pixels is None else int(max_pixels),
                     name=path)
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise ImageReadError("not a readable image (empty, truncated or unknown format)", path=path)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_image(path: str | Path, image_rgb: np.ndarray) -> None:
    """Atomically write an RGB image (format from the suffix)."""
    path = Path(path)
    ok, buf = cv2.imencode(path.suffix or ".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ImageReadError("cannot encode the image", path=path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())


def _unique(paths: list[Path]) -> list[Path]:
    seen, out = set(), []
    for p in paths:
        if p.resolve() not in seen:
            seen.add(p.resolve())
            out.append(p)
    return out


def with_ext(name: Path, ext: str) -> Path:
    """``name`` + ``ext``: an output base name keeps every dot of its input's stem
    (``ex2_2.flv_000040_l`` -> ``ex2_2.flv_000040_l.png``, where ``with_suffix`` would cut it to ``ex2_2.png``)."""
    return name.parent / f"{name.name}{ext}"


def output_names(paths: list[Path]) -> dict[Path, Path]:
    """Input path -> output base name (relative to --out, no suffix); every input gets its own.

    The stem by default (``photo.jpg`` -> ``photo``). Inputs whose stems collide
    (case-insensitively, as on macOS and Windows) keep their folders relative to
    their common parent (``a/x``, ``b/x``), and the extension where they share a
    folder too (``a/x_jpg``, ``a/x_png``). A name that still repeats (``x.JPG`` -> ``x_jpg``
    beside ``x_jpg.jpg``) gets ``_2``, ``_3``, ... in input order.
    """
    groups: dict[str, list[Path]] = {}
    for p in paths:
        groups.setdefault(p.stem.lower(), []).append(p)
    names: dict[Path, Path] = {}
    for members in groups.values():
        if len(members) == 1:
            names[members[0]] = Path(members[0].stem)
            continue
        resolved = [m.resolve() for m in members]
        try:
            root = Path(os.path.commonpath([r.parent for r in resolved]))
            folders = [r.parent.relative_to(root) for r in resolved]
        except ValueError:  # no common parent (Windows drives): keep the drive as the first folder
            folders = [Path(r.drive.rstrip(":\\/") or "root") / r.parent.relative_to(r.anchor) for r in resolved]
        for m, folder in zip(members, folders):
            same_folder = sum(1 for f in folders if str(f).lower() == str(folder).lower()) > 1
            stem = f"{m.stem}_{m.suffix.lstrip('.').lower()}" if same_folder else m.stem
            names[m] = folder / stem
    taken: set[str] = set()
    for p in paths:  # input order, so the first keeps its name
        if p not in names:
            continue
        name, k = names[p], 1
        while (name.as_posix().lower()) in taken:
            k += 1
            name = names[p].with_name(f"{names[p].name}_{k}")
        names[p] = name
        taken.add(name.as_posix().lower())
    return names


def check_no_input_overwritten(inputs: list[Path], outputs: list[Path]) -> None:
    """ConfigError when a planned output is one of the inputs (e.g. --out is the input folder)."""
    given = {p.resolve(): p for p in inputs}
    for out in outputs:
        if out.resolve() in given:
            raise ConfigError(f"the output {out} would overwrite the input {given[out.resolve()]}; "
                              "choose another --out folder", field="--out")


class SizeGuard:
    """Wraps a detector and drops boxes more than twice the image's larger side (with a warning).

    Such a box is a mistake (e.g. 1e12 in a boxes file), and its crop canvas would not fit in memory.
    """

    def __init__(self, detector, factor: float = 2.0):
        self.detector = detector
        self.factor = float(factor)

    def __call__(self, image_rgb: np.ndarray, name: str | None = None):
        limit = self.factor * max(image_rgb.shape[:2])
        keep = []
        for d in self.detector(image_rgb, name=name):
            w, h = d.box[2] - d.box[0], d.box[3] - d.box[1]
            if np.isfinite(d.box).all() and w <= limit and h <= limit:
                keep.append(d)
            else:
                warnings.warn(f"{name or 'image'}: dropped a hand box: {np.round(d.box, 1).tolist()} is more than "
                              f"{self.factor:g} times the {image_rgb.shape[1]}x{image_rgb.shape[0]} image",
                              HandvisWarning, stacklevel=2)
        return keep

    def __getattr__(self, item):  # lookup(), entries, close(), ... of the wrapped detector
        if item == "detector":  # not set yet (e.g. while unpickling): no recursion
            raise AttributeError(item)
        return getattr(self.detector, item)


def build_pipeline(args: argparse.Namespace, *, video: bool = False):
    """The pipeline for these arguments (detector, keypoint source, model)."""
    from handvis.detectors import make_detector  # noqa: PLC0415
    from handvis.inference.pipeline import HandVisibilityPipeline  # noqa: PLC0415

    detector = make_detector(args.detector, boxes=args.boxes, weights=args.detector_weights, device=args.device,
                             video=video)
    keypoints = args.keypoints if args.keypoints != "wilor" else None
    if args.keypoints == "wilor":
        from handvis.detectors.wilor_keypoints import WiLoRKeypoints  # noqa: PLC0415

        try:
            keypoints = WiLoRKeypoints(args.mano, device=args.device)
        except ImportError as exc:
            raise ConfigError(str(exc), field="keypoints") from None
    return HandVisibilityPipeline(args.model, SizeGuard(detector), keypoints=keypoints,
                                  score_at=getattr(args, "score_at", "keypoints"), device=args.device,
                                  dtype=args.dtype, conf=args.conf, batch_size=args.batch_size)


@contextlib.contextmanager
def warnings_to_stderr(verb: str = "predict"):
    """The warnings raised inside the block, each as one line on stderr as it comes
    ("handvis predict: warning: ..."), whatever filters or hooks were set around it."""
    with warnings.catch_warnings():
        warnings.simplefilter("default")

        def show(message, category, filename, lineno, file=None, line=None):
            print(f"handvis {verb}: warning: {message}", file=sys.stderr)
        warnings.showwarning = show
        yield


def run_settings(args: argparse.Namespace) -> dict:
    """What a video's results depend on besides the frame step, smoothing and threshold (which
    process_video adds): a resumed run must have the same."""
    return {"model": str(args.model), "detector": args.detector, "boxes": args.boxes, "keypoints": args.keypoints,
            "score_at": getattr(args, "score_at", "keypoints"), "dtype": _settings_dtype(args), "conf": args.conf}


def _settings_dtype(args: argparse.Namespace) -> str | None:
    """The dtype a run's settings record: as given, and for auto what it picked, None for fp32 (what
    runs from before --dtype auto recorded for the default), so their resume still matches."""
    if args.dtype not in (None, "auto"):
        return args.dtype
    from handvis.io.devices import auto_dtype, dtype_name, resolve_device  # noqa: PLC0415

    picked = dtype_name(auto_dtype(resolve_device(args.device)))
    return None if picked == "fp32" else picked


def _say(line: str) -> None:
    from tqdm import tqdm  # noqa: PLC0415

    tqdm.write(line, file=sys.stdout)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm  # noqa: PLC0415

    from handvis.training import distributed  # noqa: PLC0415
    from handvis.crop import crop_hands  # noqa: PLC0415
    from handvis.io.devices import resolve_device, resolve_dtype  # noqa: PLC0415
    from handvis.inference.pipeline import image_record  # noqa: PLC0415
    from handvis.io.imagesize import max_pixels_from  # noqa: PLC0415
    from handvis.inference.video import process_video, settings_file, video_info  # noqa: PLC0415
    from handvis.inference.overlays import draw_hands  # noqa: PLC0415

    if not 0.0 <= args.smoothing < 1.0:
        raise ConfigError(f"must be in [0, 1), got {args.smoothing}", field="--smoothing")
    if args.frame_skip < 1:
        raise ConfigError(f"must be at least 1, got {args.frame_skip}", field="--frame-skip")
    for flag, value in (("--threshold", args.threshold), ("--conf", args.conf)):
        if not 0.0 <= value <= 1.0:  # also refuses NaN
            raise ConfigError(f"must be in [0, 1], got {value}", field=flag)
    for flag, value in (("--batch-size", args.batch_size), ("--max-frames", args.max_frames)):
        if value is not None and value < 1:
            raise ConfigError(f"must be at least 1, got {value}", field=flag)
    max_pixels = max_pixels_from(getattr(args, "max_pixels", None))
    distributed.init()  # under torchrun each rank predicts its block of the inputs (docs/distributed.md)
    args.device = distributed.local_device(args.device)
    resolve_dtype(args.dtype, resolve_device(args.device))  # before any output folder is made
    images, videos, problems = collect_inputs(args.paths)
    images, videos = _unique(images), _unique(videos)  # the same file given twice is predicted once
    for msg in problems:
        if distributed.is_main():
            print(f"handvis predict: {msg}", file=sys.stderr)
    if not images and not videos:
        return 1
    out = Path(args.out)
    image_names = output_names(images)
    video_names = output_names(videos)
    for v, name in video_names.items():
        if name.name != v.stem:
            raise ConfigError(f"videos {v} and another with the stem '{v.stem}' in the same folder would write "
                              "the same outputs; rename one of them", field="PATH")
    planned = [out / with_ext(name, ext) for name in image_names.values() for ext in (".png", ".json")]
    planned += [out / with_ext(name, ext) for name in video_names.values() for ext in (".jsonl", ".mp4")]
    planned += [out / name.parent / f".{name.name}.partial.mp4" for name in video_names.values()]
    planned += [settings_file(out / name.parent, name.name) for name in video_names.values()]
    check_no_input_overwritten(images + videos, planned)
    input_dirs = {Path(p).resolve() for p in args.paths if Path(p).is_dir()}
    if out.resolve() in input_dirs:  # a second run would read the first run's overlays as inputs
        raise ConfigError(f"--out {out} is an input folder: its overlays would be read as images on the next run; "
                          "choose another folder", field="--out")
    crop_dirs = {(out / f"{n.as_posix()}_crops").resolve() for n in image_names.values()}
    if args.save_crops and videos and distributed.is_main():
        print("handvis predict: note: --save-crops writes the crops of images only, not of video frames",
              file=sys.stderr)
    if args.save_crops and any(p.resolve().parent in crop_dirs for p in images + videos):
        raise ConfigError("--save-crops would overwrite an input in a *_crops folder; choose another --out",
                          field="--out")
    ensure_writable_dir(out, field="--out")
    # Output names were given above over all the inputs; now this rank's block of them.
    given = {"images": bool(images), "videos": bool(videos)}
    images, videos = list(distributed.shard(images)), list(distributed.shard(videos))
    failed = len(problems) if distributed.is_main() else 0
    totals = {"images": 0, "hands": 0, "empty": 0, "videos": 0}
    pipe = build_pipeline(args) if images else None
    chunk = 8  # images per predict_batch: one forward pass for all their hands, bounded memory
    for start in tqdm(range(0, len(images), chunk), desc="images", unit="batch", disable=None):
        batch, names = [], []
        for path in images[start:start + chunk]:
            try:
                batch.append(read_image(path, max_pixels))
                names.append(path)
            except ImageReadError as exc:
                print(f"handvis predict: {exc}", file=sys.stderr)
                failed += 1
        if not batch:
            continue
        # (a boxes file without an entry for an image says so itself: one of the warnings printed here)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            results = pipe.predict_batch(batch, names=[p.name for p in names])
        for w in caught:
            print(f"handvis predict: warning: {w.message}", file=sys.stderr)
        for path, img, hands in zip(names, batch, results):
            base = out / image_names[path]
            try:
                write_image(with_ext(base, ".png"), draw_hands(img, hands, threshold=args.threshold))
                write_json(with_ext(base, ".json"),
                           image_record(path.name, img, hands, model=str(args.model), threshold=args.threshold))
                if args.save_crops and hands:
                    crops, _ = crop_hands(img, np.stack([h.box for h in hands]),
                                          np.array([h.is_right for h in hands]))
                    for i, (c, h) in enumerate(zip(crops, hands)):
                        write_image(base.parent / f"{base.name}_crops" / f"hand{i}_{'R' if h.is_right else 'L'}.png",
                                    c)
            except OSError as exc:
                print(f"handvis predict: {path}: cannot write the results to {base.parent} "
                      f"({exc.strerror or exc})", file=sys.stderr)
                failed += 1
                continue
            totals["images"] += 1
            totals["hands"] += len(hands)
            totals["empty"] += not hands
            found = f"{len(hands)} hand{'s' if len(hands) != 1 else ''}" if hands else "no hands found"
            _say(f"{path}: {found} -> {with_ext(base, '.png')}, {with_ext(base, '.json')}")
    for path in videos:
        try:
            info = video_info(path)
            if info.width * info.height > max_pixels:
                raise ImageReadError(f"frames of {info.width}x{info.height} pixels are over the limit of "
                                     f"{max_pixels / 1e6:.3g} megapixels (--max-pixels or $HANDVIS_MAX_PIXELS)",
                                     path=path)
            vpipe = build_pipeline(args, video=True)  # a fresh detector: MediaPipe tracks within one video
            # (a boxes file that lists no frame of the video warns, once, from its first frame)
            with warnings_to_stderr():
                summary = process_video(vpipe, path, out / video_names[path].parent, frame_skip=args.frame_skip,
                                        max_frames=args.max_frames, smoothing=args.smoothing, resume=args.resume,
                                        threshold=args.threshold, write_video=not args.no_video,
                                        settings=run_settings(args))
            totals["videos"] += 1
            wrote = f"{summary.jsonl}" + (f", {summary.video}" if summary.video else "")
            _say(f"{path}: {summary.processed} frames predicted, {summary.reused} reused -> {wrote}")
        except ImageReadError as exc:
            print(f"handvis predict: {exc}", file=sys.stderr)
            failed += 1
        except ConfigError as exc:  # this video's stored results cannot be resumed: the other inputs go on
            if exc.field not in ("frame", "--resume"):
                raise
            print(f"handvis predict: {exc}", file=sys.stderr)
            failed += 1
    # The merged summary: every rank's counts, reported once.
    *counts, failed = distributed.all_reduce_sum([*totals.values(), failed])
    totals, failed = dict(zip(totals, map(int, counts))), int(failed)
    if not distributed.is_main():
        return 1 if failed else 0
    parts = []
    if given["images"]:
        parts.append(f"{totals['images']} image{'s' if totals['images'] != 1 else ''}, {totals['hands']} "
                     f"hand{'s' if totals['hands'] != 1 else ''}"
                     + (f" ({totals['empty']} with no hands found)" if totals["empty"] else ""))
    if given["videos"]:
        parts.append(f"{totals['videos']} video{'s' if totals['videos'] != 1 else ''}")
    wrote = totals["images"] or totals["videos"]
    _say(f"handvis predict: {'; '.join(parts)}; " + (f"results in {out}" if wrote else "no results written")
         + (f"; {failed} input(s) failed" if failed else ""))
    return 1 if failed else 0
