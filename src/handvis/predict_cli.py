"""`handvis predict`: per-joint visibility for images, folders and videos, with overlays and JSON."""
from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np

from .atomic import atomic_path, write_json
from .errors import ConfigError, ImageReadError

HELP = "predict per-joint visibility for images, folders and videos (overlays + JSON)"

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("paths", nargs="+", metavar="PATH", help="images, folders of images, or videos")
    p.add_argument("--out", default="handvis_out", help="output folder (default: handvis_out)")
    p.add_argument("--model", default="synth",
                   help="'synth' (embedded offline model), a model name (wilor, hamer, ...) or a model folder")
    p.add_argument("--detector", choices=("boxes", "yolo", "mediapipe", "whole"), default=None,
                   help="hand detector (default: boxes if --boxes is given, else mediapipe if installed); "
                        "'whole' treats each image as one hand crop")
    p.add_argument("--boxes", default=None, help="JSON file of hand boxes per image (docs/json_schema.md)")
    p.add_argument("--detector-weights", default=None, help="path to the YOLO detector.pt (default: cache)")
    p.add_argument("--keypoints", choices=("none", "detector", "wilor"), default="detector",
                   help="2D keypoints for the overlay: from the detector, from WiLoR (needs MANO_RIGHT.pkl), "
                        "or none (per-joint bars instead)")
    p.add_argument("--mano", default=None, help="path to the licensed MANO_RIGHT.pkl (for --keypoints wilor)")
    p.add_argument("--conf", type=float, default=0.5, help="minimum detector score (default 0.5)")
    p.add_argument("--threshold", type=float, default=0.5,
                   help="visibility threshold for the 'visible' flags in the JSON (default 0.5)")
    p.add_argument("--save-crops", action="store_true", help="also write each hand's 256x256 crop")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    p.add_argument("--dtype", choices=("fp32", "bf16", "fp16"), default=None, help="backbone precision")
    p.add_argument("--batch-size", type=int, default=32, help="most hand crops per forward pass")
    p.add_argument("--frame-skip", type=int, default=1, help="videos: process every K-th frame (default 1 = all)")
    p.add_argument("--max-frames", type=int, default=None, help="videos: most frames to process")
    p.add_argument("--smoothing", type=float, default=0.0,
                   help="videos: EMA factor alpha in [0,1) on each track's visibility logits (0 = off)")
    p.add_argument("--resume", action="store_true",
                   help="videos: keep frames already in <name>.jsonl and continue after them")
    p.add_argument("--no-video", action="store_true", help="videos: write only the JSON lines, no overlay video")


def collect_inputs(paths: list[str]) -> tuple[list[Path], list[Path], list[str]]:
    """(images, videos, problems): folders are expanded (non-recursively, sorted)."""
    from .video import is_video  # noqa: PLC0415

    images, videos, problems = [], [], []
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.is_file())
            found = [f for f in files if f.suffix.lower() in IMAGE_EXTS or is_video(f)]
            if not found:
                problems.append(f"{p}: no images or videos in this folder")
            for f in found:
                (videos if is_video(f) else images).append(f)
        elif p.is_file():
            (videos if is_video(p) else images).append(p)
        else:
            problems.append(f"{p}: no such file or folder")
    return images, videos, problems


def read_image(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an image file; ImageReadError when it cannot be decoded."""
    path = Path(path)
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as exc:
        raise ImageReadError(f"cannot read the file ({exc.strerror})", path=path) from None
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


def image_record(name: str, image_rgb: np.ndarray, hands, *, model: str, threshold: float) -> dict:
    """The per-image JSON object (docs/json_schema.md)."""
    return {"file": name, "width": int(image_rgb.shape[1]), "height": int(image_rgb.shape[0]),
            "model": model, "threshold": threshold, "hands": [h.to_dict(threshold) for h in hands]}


def build_pipeline(args: argparse.Namespace, *, video: bool = False):
    """The pipeline for these arguments (detector, keypoint source, model)."""
    from .detectors import make_detector  # noqa: PLC0415
    from .pipeline import HandVisibilityPipeline  # noqa: PLC0415

    detector = make_detector(args.detector, boxes=args.boxes, weights=args.detector_weights, device=args.device,
                             video=video)
    keypoints = {"none": "none", "detector": "detector"}.get(args.keypoints)
    if args.keypoints == "wilor":
        from .detectors.wilor_keypoints import WiLoRKeypoints  # noqa: PLC0415

        try:
            keypoints = WiLoRKeypoints(args.mano, device=args.device)
        except ImportError as exc:
            raise ConfigError(str(exc), field="keypoints") from None
    return HandVisibilityPipeline(args.model, detector, keypoints=keypoints, device=args.device, dtype=args.dtype,
                                  conf=args.conf, batch_size=args.batch_size)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm  # noqa: PLC0415

    from .crop import crop_hands  # noqa: PLC0415
    from .video import process_video  # noqa: PLC0415
    from .viz import draw_hands  # noqa: PLC0415

    if not 0.0 <= args.smoothing < 1.0:
        raise ConfigError(f"must be in [0, 1), got {args.smoothing}", field="--smoothing")
    if args.frame_skip < 1:
        raise ConfigError(f"must be at least 1, got {args.frame_skip}", field="--frame-skip")
    images, videos, problems = collect_inputs(args.paths)
    for msg in problems:
        print(f"handvis predict: {msg}", file=sys.stderr)
    if not images and not videos:
        return 1
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    failed = len(problems)
    pipe = build_pipeline(args) if images else None
    chunk = 8  # images per predict_batch: one forward pass for all their hands, bounded memory
    for start in tqdm(range(0, len(images), chunk), desc="images", unit="batch", disable=None):
        batch, names = [], []
        for path in images[start:start + chunk]:
            try:
                batch.append(read_image(path))
                names.append(path)
            except ImageReadError as exc:
                print(f"handvis predict: {exc}", file=sys.stderr)
                failed += 1
        if not batch:
            continue
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            results = pipe.predict_batch(batch, names=[p.name for p in names])
        for w in caught:
            print(f"handvis predict: warning: {w.message}", file=sys.stderr)
        for path, img, hands in zip(names, batch, results):
            write_image(out / f"{path.stem}.png", draw_hands(img, hands, threshold=args.threshold))
            write_json(out / f"{path.stem}.json",
                       image_record(path.name, img, hands, model=str(args.model), threshold=args.threshold))
            if args.save_crops and hands:
                crops, _ = crop_hands(img, np.stack([h.box for h in hands]), np.array([h.is_right for h in hands]))
                for i, (c, h) in enumerate(zip(crops, hands)):
                    write_image(out / f"{path.stem}_crops" / f"hand{i}_{'R' if h.is_right else 'L'}.png", c)
    for path in videos:
        try:
            vpipe = build_pipeline(args, video=True)  # a fresh detector: MediaPipe tracks within one video
            summary = process_video(vpipe, path, out, frame_skip=args.frame_skip, max_frames=args.max_frames,
                                    smoothing=args.smoothing, resume=args.resume, threshold=args.threshold,
                                    write_video=not args.no_video)
            print(f"{path.name}: {summary.processed} frames predicted, {summary.reused} reused -> {summary.jsonl}",
                  file=sys.stderr)
        except ImageReadError as exc:
            print(f"handvis predict: {exc}", file=sys.stderr)
            failed += 1
    if failed:
        print(f"handvis predict: {failed} input(s) failed", file=sys.stderr)
    return 1 if failed else 0
