"""The README's before/after picture: real hands coloured by two models' visibility, side by side.

    python tools/draw_real_overlays.py [--models lite,synth] [--labels ...] [--shared ../shared/data]
                                       [--images panoptic/005880453_01_l.jpg,...] [--out docs/images/real_before_after.jpg]

Each hand of ``real-hands/hands.jsonl`` whose image is named is drawn once per model, with the
model's visibility at the joints MediaPipe's landmark network predicts in the crop (the keypoints
the embedded models themselves read), in handvis's overlay colours. The images are research-use
data read from ``--shared``; only the picture is written.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import torch

from handvis.inference.overlays import draw_hands

HERE = Path(__file__).resolve().parent
DEFAULT_SHARED = HERE.parent.parent / "shared" / "data"
DEFAULT_IMAGES = ("panoptic/005880453_01_l.jpg", "panoptic/ex2_2.flv_000040_r.jpg",
                  "freihand/00017620.jpg", "freihand/00000355.jpg")
TILE = 240


def tile(image: np.ndarray, hand, label: str):
    """The hand drawn on a square TILE x TILE view of it (its box grown by half), with a label.

    The view is cut and scaled first and the hand drawn on it, so markers have the tile's size.
    """
    box = np.asarray(hand.box, float)
    cx, cy = (box[:2] + box[2:]) / 2
    half = 0.75 * max(box[2] - box[0], box[3] - box[1])
    x0, y0 = int(max(cx - half, 0)), int(max(cy - half, 0))
    x1, y1 = int(min(cx + half, image.shape[1])), int(min(cy + half, image.shape[0]))
    sx, sy = TILE / (x1 - x0), TILE / (y1 - y0)
    view = cv2.resize(np.ascontiguousarray(image[y0:y1, x0:x1]), (TILE, TILE), interpolation=cv2.INTER_CUBIC)
    to_view = lambda p: (np.asarray(p, float).reshape(-1, 2) - [x0, y0]) * [sx, sy]  # noqa: E731
    hand.box = to_view(box).reshape(4)
    hand.keypoints = to_view(hand.keypoints)
    out = draw_hands(view, [hand], legend=False)
    # White text on a dark band: an outline alone smears small text over light backgrounds.
    (w, h), base = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
    band = out[TILE - 14 - h:TILE - 2, 2:10 + w]
    band[:] = (band * 0.35).astype(out.dtype)
    cv2.putText(out, label, (6, TILE - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", default="lite,synth", help="two (or more) model names or folders, left to right")
    ap.add_argument("--shared", type=Path, default=DEFAULT_SHARED, help="folder holding real-hands/")
    ap.add_argument("--images", default=",".join(DEFAULT_IMAGES), help="images (relative to real-hands/images)")
    ap.add_argument("--labels", default=None, help="what to write under each model's tiles (default: --models)")
    ap.add_argument("--out", type=Path, default=HERE.parent / "docs" / "images" / "real_before_after.jpg")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    from handvis.io.atomic import atomic_path
    from handvis.inference.pipeline import HandVisibilityPipeline
    root = args.shared / "real-hands"
    rows = {json.loads(line)["image"]: json.loads(line)
            for line in (root / "hands.jsonl").read_text().splitlines() if line.strip()}
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    labels = [x.strip() for x in args.labels.split(",")] if args.labels else models
    if len(labels) != len(models):
        raise SystemExit(f"--labels names {len(labels)} models, --models {len(models)}")
    # Each model's own landmarks: the points it scores (the embedded models share MediaPipe's network and crop,
    # so their panels show the same skeleton).
    pipes = {m: HandVisibilityPipeline(model=m, detector=None, keypoints="model") for m in models}
    pairs = []
    for name in [s.strip() for s in args.images.split(",") if s.strip()]:
        row = rows.get(f"images/{name}")
        if row is None:
            raise SystemExit(f"{root / 'hands.jsonl'}: no hand with image images/{name}")
        image = cv2.cvtColor(cv2.imread(str(root / row["image"])), cv2.COLOR_BGR2RGB)
        box, right = np.asarray(row["box_xyxy"], float), row.get("side") != "left"
        views = []
        for (m, pipe), label in zip(pipes.items(), labels):
            (hand,) = pipe.predict_boxes(image, box[None], [right])
            views.append(tile(image, hand, label))
        pairs.append(np.concatenate(views, axis=1))
    rows_of_two = [np.concatenate(pairs[i:i + 2], axis=1) for i in range(0, len(pairs) - 1, 2)]
    picture = np.concatenate(rows_of_two or pairs, axis=0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out) as tmp:
        cv2.imwrite(str(tmp), picture[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 88])
    print(f"wrote {args.out} ({picture.shape[1]}x{picture.shape[0]}; models {', '.join(models)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
