"""Box -> square hand crop (uint8), and the inverse map back to image pixels.

One crop function serves inference, training and evaluation, so that a model
sees at test time exactly what it saw in training. It follows the published
Hand Visibility Detector preprocessing on its integer grid:

1. the box (xyxy) becomes a square of side ``expand * max(w, h)`` around its centre;
2. the square is cut out on an integer pixel grid and pasted into a zero
   (black) canvas, so parts outside the image are zero padding;
3. the canvas is resized to ``size x size`` (bilinear, no anti-alias blur);
4. left hands are mirrored so that the model always sees a right hand
   (labels keep their joint order; only the picture is flipped);
5. ``to_tensor`` only changes the layout to the (N, 3, S, S) uint8 batch the network takes.

The network normalises the crop itself (each backbone applies its own mean/std, see
``handvis.models.backbones``); ViT backbones keep the central 192 columns
(``vit_slice``), as WiLoR does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from handvis._check import as_side, as_sides, check_array, check_int, check_number
from handvis.errors import BoxError, ConfigError, ShapeError

CROP_SIZE = 256
EXPAND = 1.25
VIT_MARGIN = 32  # 256 -> 192 columns: x[..., 32:-32]


@dataclass(frozen=True)
class CropWindow:
    """Where a crop came from: canvas pixel i covers image pixel ``origin + i``.

    ``side`` is the integer canvas side before resizing to ``size``.
    """

    origin_x: int
    origin_y: int
    side: int
    size: int
    is_right: bool


MAX_BOX_RATIO = 4.0  # a box side this many times the image's larger side is a mistake (its crop canvas is huge)


def check_image(image_rgb) -> None:
    """ConfigError (field ``image``) unless ``image_rgb`` is an (H, W, 3) uint8 RGB array: a float
    image in 0..1 would silently crop to black."""
    if not isinstance(image_rgb, np.ndarray):
        raise ConfigError(f"images must be (H, W, 3) uint8 RGB numpy arrays, got {type(image_rgb).__name__}",
                          field="image")
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ConfigError(f"images must be (H, W, 3) uint8 RGB arrays, got shape {image_rgb.shape} (grayscale: "
                          "np.repeat(img[..., None], 3, -1); RGBA: img[..., :3])", field="image")
    if image_rgb.dtype != np.uint8:
        raise ConfigError(f"images must be (H, W, 3) uint8 RGB arrays in 0..255, got {image_rgb.dtype} (a float image in 0..1: "
                          "(img * 255).round().astype(np.uint8))", field="image")


def boxes_and_sides(boxes, is_right) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (N, 4) xyxy float64 and sides (N,) bool from what a caller passes (one box, a list of
    boxes; one side for all or one per box, each True/False, 0/1 or "right"/"left"/"r"/"l", see
    ``handvis._check.as_side``); ShapeError / ArgumentError naming ``boxes`` / ``is_right`` otherwise."""
    b = check_array(boxes, None, field="boxes")  # a string ("0 0 10 10") or a dict is named, not parsed
    if b.size % 4 or (b.ndim > 1 and b.shape[-1] != 4):
        raise ShapeError(f"boxes must be (N, 4) x0 y0 x1 y1, got shape {b.shape}", field="boxes")
    b = b.reshape(-1, 4)
    return b, as_sides(is_right, len(b), field="is_right")


def validate_box(box, image_shape: tuple[int, ...] | None = None, *, min_side: float = 1.0) -> np.ndarray:
    """Return ``box`` as float64 (4,) xyxy, or raise BoxError if it is unusable.

    A box is unusable when it is not 4 finite numbers, has x1 <= x0 or y1 <= y0
    (or a side below ``min_side``), or lies entirely outside an image of ``image_shape``, or is
    more than ``MAX_BOX_RATIO`` times the image's larger side.
    """
    b = check_array(box, None, field="box", error=BoxError).reshape(-1)
    if b.size != 4 or not np.all(np.isfinite(b)):
        raise BoxError(f"a box must be 4 finite numbers x0 y0 x1 y1, got {np.asarray(box).tolist()}", field="box")
    x0, y0, x1, y1 = b
    if x1 - x0 < min_side or y1 - y0 < min_side:
        raise BoxError(f"degenerate box {b.tolist()}: width and height must be at least {min_side} px", field="box")
    if image_shape is not None:
        h, w = image_shape[:2]
        if x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h:
            raise BoxError(f"box {b.tolist()} lies entirely outside the {w}x{h} image", field="box")
        if max(x1 - x0, y1 - y0) > MAX_BOX_RATIO * max(h, w, 1):
            raise BoxError(f"box {b.tolist()} is more than {MAX_BOX_RATIO:g} times the {w}x{h} image", field="box")
    return b


def crop_window(box, image_shape: tuple[int, ...], *, is_right: bool = True,
                size: int = CROP_SIZE, expand: float = EXPAND) -> CropWindow:
    """The integer crop window for ``box`` (xyxy pixels) in an image of ``image_shape``."""
    size = check_int(size, "size", minimum=1)
    expand = check_number(expand, "expand", above=0.0, maximum=4.0)  # 1.25 by default; more is a mistake
    x0, y0, x1, y1 = validate_box(box, image_shape)
    w, h = x1 - x0, y1 - y0
    cx, cy = x0 + w / 2.0, y0 + h / 2.0
    side = max(expand * max(w, h), 1.0)
    left, top = cx - side / 2.0, cy - side / 2.0
    # Python's round (half to even) on purpose: it is what the published crop uses.
    return CropWindow(math.floor(left), math.floor(top), max(round(side), 1), size, as_side(is_right))


def crop_hand(image_rgb: np.ndarray, box, is_right: bool = True, *, size: int = CROP_SIZE,
              expand: float = EXPAND) -> tuple[np.ndarray, CropWindow]:
    """Cut one hand out of an image.

    Args:
        image_rgb: (H, W, 3) uint8 RGB image.
        box: (4,) xyxy box in pixels.
        is_right: False (or 0, "left", "l") mirrors the crop so that a left hand looks like a right hand.
    Returns:
        crop (size, size, 3) uint8 and the CropWindow to map points back.
    """
    check_image(image_rgb)
    is_right = as_side(is_right)
    height, width = image_rgb.shape[:2]
    win = crop_window(box, image_rgb.shape, is_right=is_right, size=size, expand=expand)
    x0, y0, x1, y1 = validate_box(box)
    w, h = x1 - x0, y1 - y0
    side = max(expand * max(w, h), 1.0)
    left, top = x0 + w / 2.0 - side / 2.0, y0 + h / 2.0 - side / 2.0
    # Source rectangle on the integer grid, clipped to the image.
    sx0, sx1 = math.floor(max(0.0, left)), math.ceil(min(float(width), left + side))
    sy0, sy1 = math.floor(max(0.0, top)), math.ceil(min(float(height), top + side))
    canvas = np.zeros((win.side, win.side, 3), dtype=np.uint8)
    dx0, dy0 = sx0 - win.origin_x, sy0 - win.origin_y
    nx = min(sx1 - sx0, win.side - dx0)
    ny = min(sy1 - sy0, win.side - dy0)
    if nx > 0 and ny > 0:
        canvas[dy0:dy0 + ny, dx0:dx0 + nx] = image_rgb[sy0:sy0 + ny, sx0:sx0 + nx]
    crop = cv2.resize(canvas, (size, size), interpolation=cv2.INTER_LINEAR)
    if not is_right:
        crop = np.ascontiguousarray(crop[:, ::-1])
    return crop, win


def crop_hands(image_rgb: np.ndarray, boxes, is_right, *, size: int = CROP_SIZE,
               expand: float = EXPAND) -> tuple[np.ndarray, list[CropWindow]]:
    """Crop several hands of one image: boxes (N, 4) xyxy, is_right (N,) or one for all -> (N, size, size, 3) uint8."""
    boxes, sides = boxes_and_sides(boxes, is_right)
    crops, windows = [], []
    for box, right in zip(boxes, sides):
        crop, win = crop_hand(image_rgb, box, bool(right), size=size, expand=expand)
        crops.append(crop)
        windows.append(win)
    out = np.stack(crops) if crops else np.zeros((0, size, size, 3), np.uint8)
    return out, windows


def to_tensor(crops_rgb: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(N, S, S, 3) or (S, S, 3) uint8 RGB crops -> (N, 3, S, S) uint8 tensor, the network's input.

    No normalisation here: the model applies its backbone's mean/std (see VisibilityNet.forward).
    """
    x = torch.as_tensor(np.asarray(crops_rgb) if not isinstance(crops_rgb, torch.Tensor) else crops_rgb)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != 3:
        raise BoxError(f"expected (N, S, S, 3) RGB crops, got shape {tuple(x.shape)}", field="crops")
    return x.permute(0, 3, 1, 2).contiguous()


def to_uint8(x: torch.Tensor) -> np.ndarray:
    """Inverse of ``to_tensor`` (for drawing): (N, 3, S, S) crops in 0..255 -> (N, S, S, 3) uint8."""
    img = x.detach().cpu()
    if img.dtype != torch.uint8:
        img = img.float().clamp(0, 255).round().to(torch.uint8)
    return img.permute(0, 2, 3, 1).numpy()


def vit_slice(x: torch.Tensor) -> torch.Tensor:
    """(B, 3, 256, 256) -> (B, 3, 256, 192): the central columns that WiLoR/HaMeR ViTs take."""
    if x.shape[-1] == 192:
        return x
    return x[..., VIT_MARGIN:-VIT_MARGIN]


def image_to_crop(points: np.ndarray, win: CropWindow) -> np.ndarray:
    """Map image pixels (..., 2) into crop pixels of the ``size x size`` crop (mirrored for left hands).

    Pixel centres are integers, as in OpenCV; the bilinear resize maps canvas
    pixel ``c`` to crop pixel ``(c + 0.5) * size / side - 0.5``.
    """
    p = np.asarray(points, dtype=np.float64)
    scale = win.size / win.side
    u = (p[..., 0] - win.origin_x + 0.5) * scale - 0.5
    v = (p[..., 1] - win.origin_y + 0.5) * scale - 0.5
    if not win.is_right:
        u = (win.size - 1) - u
    return np.stack([u, v], axis=-1)


def crop_to_image(points: np.ndarray, win: CropWindow) -> np.ndarray:
    """Inverse of ``image_to_crop``: crop pixels (..., 2) -> image pixels (..., 2)."""
    p = np.asarray(points, dtype=np.float64)
    u, v = p[..., 0], p[..., 1]
    if not win.is_right:
        u = (win.size - 1) - u
    scale = win.side / win.size
    x = (u + 0.5) * scale - 0.5 + win.origin_x
    y = (v + 0.5) * scale - 0.5 + win.origin_y
    return np.stack([x, y], axis=-1)
