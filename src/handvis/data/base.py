"""The common sample type of all hand datasets, their load report, a factory and a collate function.

Every dataset parses its annotations once, at construction, into a list of
``HandRecord`` (one hand: image path, box, side, labels). ``__getitem__`` reads
the image lazily, crops it with ``handvis.crop.crop_hand`` (optionally after
box jitter and followed by image augmentation) and returns a sample dict:

- ``image``: (3, 256, 256) uint8 crop (the network normalises it), or (256, 256, 3) uint8 with ``normalize=False``;
- ``target``: (21,) float32, 1 visible, 0 occluded or outside the image;
- ``mask``: (21,) float32, 1 = the label is valid;
- ``presence``: (21,) float32, 1 = inside the image (where unknown: the mask);
- ``keypoints``: (21, 2) float32 crop pixels (NaN where unknown);
- ``keypoints_given``: () bool, the keypoints are a detector's (JSONL ``keypoints_from``): the
  points ``handvis predict`` reads a hand at, which ``handvis evaluate`` reads it at too;
- ``meta``: dict with ``id`` (stable: sha1 of "subset/name"), ``subset``, ``index``,
  ``image`` and ``source`` paths, ``is_right`` and ``box`` (xyxy, before jitter).

Whatever a dataset skips it counts, per subset and reason, in its ``report``.
"""
from __future__ import annotations

import hashlib
import warnings
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from handvis.data.augment import AugmentConfig, augment_crop, jitter_box, resolve, rng_for
from handvis.crop import CROP_SIZE, EXPAND, crop_hand, image_to_crop, to_tensor
from handvis.errors import AnnotationError, BoxError, ImageReadError
from handvis.joints import NUM_JOINTS

MIN_BBOX_SIDE = 20.0
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG")


class DatasetWarning(UserWarning):
    """Some annotations were skipped or defaulted while building a dataset."""


def stable_id(subset: str, name: str) -> str:
    """A reproducible 16-hex-digit id for one sample (Python's ``hash`` is salted per process)."""
    return hashlib.sha1(f"{subset}/{name}".encode("utf-8")).hexdigest()[:16]


@dataclass
class HandRecord:
    """One annotated hand. Arrays: box (4,) xyxy, target/mask/presence (21,), keypoints (21, 2) or None,
    depth (21,) image pixels relative to the hand (larger = farther) or None."""

    image_path: str
    box: np.ndarray
    is_right: bool
    target: np.ndarray
    mask: np.ndarray
    presence: np.ndarray
    keypoints: np.ndarray | None
    subset: str
    name: str
    source: str
    id: str = ""
    depth: np.ndarray | None = None
    keypoints_given: bool = False   # the keypoints are a detector's, the points predict reads (JSONL keypoints_from)

    def __post_init__(self):
        if not self.id:
            self.id = stable_id(self.subset, self.name)


# Reasons under which an annotation is skipped (the others are kept with defaults).
SKIP_REASONS = ("missing_image", "malformed", "small_box", "bad_side", "no_labels", "bad_labels", "score_masked")


@dataclass
class DatasetReport:
    """Counts per subset and reason, plus the files behind each problem.

    ``counts[subset]["kept"]`` is the number of usable hands; the reasons in
    ``SKIP_REASONS`` count dropped ones; other reasons (e.g. ``existence_defaulted``)
    count kept hands whose labels were filled with defaults.
    """

    counts: dict[str, Counter] = field(default_factory=lambda: defaultdict(Counter))
    problems: list[tuple[str, str, str, str]] = field(default_factory=list)  # (subset, reason, path, detail)

    def add(self, subset: str, reason: str, path: str | Path | None = None, detail: str = "") -> None:
        self.counts[subset][reason] += 1
        if path is not None and reason != "kept":
            self.problems.append((subset, reason, str(path), detail))

    def total(self, reason: str) -> int:
        return sum(c[reason] for c in self.counts.values())

    def kept(self, subset: str | None = None) -> int:
        return self.total("kept") if subset is None else self.counts[subset]["kept"]

    def files(self, reason: str) -> list[str]:
        """Paths recorded for ``reason`` (e.g. every malformed JSON)."""
        return [p for _, r, p, _ in self.problems if r == reason]

    def merge(self, other: "DatasetReport") -> None:
        for subset, c in other.counts.items():
            self.counts[subset].update(c)
        self.problems.extend(other.problems)

    def summary(self) -> str:
        """A small table: one line per subset, ``reason=count`` pairs."""
        lines = []
        for subset in sorted(self.counts):
            c = self.counts[subset]
            rest = ", ".join(f"{k}={v}" for k, v in sorted(c.items()) if k != "kept" and v)
            lines.append(f"{subset}: kept={c['kept']}" + (f" ({rest})" if rest else ""))
        return "\n".join(lines)

    def one_line(self) -> str:
        """Everything that was not simply kept, in one line ('' if nothing), naming the first files of each."""
        totals: Counter = Counter()
        for c in self.counts.values():
            totals.update({k: v for k, v in c.items() if k != "kept"})
        if not +totals:
            return ""
        parts = []
        for reason, count in sorted(totals.items()):
            if not count:
                continue
            files = list(dict.fromkeys(self.files(reason)))
            named = ", ".join(Path(f).name if len(f) > 60 else f for f in files[:3])
            more = f", +{len(files) - 3} more" if len(files) > 3 else ""
            parts.append(f"{reason}={count}" + (f" ({named}{more})" if files else ""))
        return f"kept {self.total('kept')} hands; " + ", ".join(parts)

    def warn(self, what: str) -> None:
        """Emit the one-line summary as a ``DatasetWarning`` if anything was skipped or defaulted."""
        line = self.one_line()
        if line:
            warnings.warn(f"{what}: {line} (all files: .report.problems)", DatasetWarning, stacklevel=3)


def read_image_rgb(path: str | Path) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB, or raise ImageReadError naming it.

    An image whose header gives more pixels than $HANDVIS_MAX_PIXELS (default 64e6) is refused
    before decoding (a header this reader cannot parse is left to the decoder).
    """
    from handvis.io.imagesize import image_size, max_pixels_from, read_header

    if Path(path).is_file():
        size = image_size(read_header(path))
        limit = max_pixels_from(None)
        if size is not None and size[0] * size[1] > limit:
            raise ImageReadError(f"the image is {size[0]}x{size[1]} pixels, more than the limit of {limit} "
                                 "($HANDVIS_MAX_PIXELS)", path=path, field="image")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        reason = "no such file" if not Path(path).exists() else "cannot decode"
        raise ImageReadError(f"cannot read image ({reason})", path=path, field="image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def find_image(folder: Path, stem: str, names: set[str]) -> Path | None:
    """The image next to an annotation: ``stem`` + the first known extension present in ``names``."""
    for ext in IMAGE_EXTENSIONS:
        if stem + ext in names:
            return folder / (stem + ext)
    return None


class HandCropDataset(Dataset):
    """A torch Dataset over ``HandRecord``s that yields crop samples (see the module docstring).

    Args:
        records: the hands.
        report: what was kept and skipped while building ``records``.
        augment: an AugmentConfig or a preset name ('hint', 'coco', 'none'; None = 'none').
        seed: augmentation seed; combined with the epoch (``set_epoch``), the sample index and ``copy``.
        copy: which augmented copy (feature caches store several draws per sample).
        normalize: True (default) gives the (3, S, S) uint8 tensor the network takes; False the (S, S, 3) crop.
            (The name is historical: the network normalises its input itself.)
    """

    def __init__(self, records: Sequence[HandRecord], report: DatasetReport | None = None, *,
                 augment: AugmentConfig | str | None = None, seed: int = 0, copy: int = 0,
                 normalize: bool = True, size: int = CROP_SIZE, expand: float = EXPAND):
        self.records = list(records)
        self.report = report if report is not None else DatasetReport()
        self.augment = resolve(augment)
        self.seed = int(seed)
        self.copy = int(copy)
        self.epoch = 0
        self.normalize = normalize
        self.size = size
        self.expand = expand

    def __len__(self) -> int:
        return len(self.records)

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draws; call it before each epoch (workers copy it when they start)."""
        self.epoch = int(epoch)

    def summary(self) -> str:
        return self.report.summary()

    @property
    def subsets(self) -> list[str]:
        return sorted({r.subset for r in self.records})

    def sample_ids(self) -> list[str]:
        """The stable id of every sample, in order (without reading images)."""
        return [r.id for r in self.records]

    def labels(self) -> dict[str, Any]:
        """All labels without reading images: target/mask/presence (N, 21), is_right (N,), ids, subsets."""
        n = len(self.records)
        empty = np.zeros((0, NUM_JOINTS), np.float32)
        return {
            "target": np.stack([r.target for r in self.records]) if n else empty,
            "mask": np.stack([r.mask for r in self.records]) if n else empty,
            "presence": np.stack([r.presence for r in self.records]) if n else empty,
            "is_right": np.array([r.is_right for r in self.records], dtype=bool),
            "id": [r.id for r in self.records],
            "subset": [r.subset for r in self.records],
        }

    def __getitem__(self, index: int) -> dict[str, Any]:
        rec = self.records[index]
        image = read_image_rgb(rec.image_path)
        box = rec.box
        limit = 2 * max(image.shape[:2])  # a larger box is a labelling error, and its crop canvas would be huge
        if box[2] - box[0] > limit or box[3] - box[1] > limit:
            raise BoxError(f"box {rec.box.tolist()} is more than twice the size of its "
                           f"{image.shape[1]}x{image.shape[0]} image", path=rec.source, field="bbox")
        rng = rng_for(self.seed, self.epoch, index, self.copy) if self.augment.enabled else None
        if rng is not None:
            box = jitter_box(box, rng, self.augment.bbox_shift, self.augment.bbox_scale)
        try:
            crop, window = crop_hand(image, box, rec.is_right, size=self.size, expand=self.expand)
        except BoxError:
            if box is rec.box:
                raise BoxError(f"box {rec.box.tolist()} does not fit its image", path=rec.source, field="bbox")
            # The jitter pushed the box off the image: fall back to the annotated box.
            crop, window = crop_hand(image, rec.box, rec.is_right, size=self.size, expand=self.expand)
        if rec.keypoints is not None:
            kp = image_to_crop(rec.keypoints, window).astype(np.float32)
        else:
            kp = None
        depth = None
        if kp is not None and rec.depth is not None:
            depth = rec.depth * (window.size / window.side)  # image pixels -> crop pixels
        if rng is not None:
            before = kp
            crop, kp = augment_crop(crop, rng, self.augment, kp)
            if depth is not None:  # rotations and flips keep depth; a zoom scales it like x and y
                depth = depth * _spread(kp) / max(_spread(before), 1e-9)
        if kp is None:
            kp = np.full((NUM_JOINTS, 2), np.nan, np.float32)
        # (21, 3) crop pixels, z = depth relative to the hand (NaN where the source has none)
        kp3 = np.concatenate([kp, np.full((NUM_JOINTS, 1), np.nan) if depth is None else depth[:, None]], 1)
        img = to_tensor(crop)[0] if self.normalize else torch.from_numpy(np.ascontiguousarray(crop))
        return {
            "image": img,
            "target": torch.from_numpy(rec.target.astype(np.float32)),
            "mask": torch.from_numpy(rec.mask.astype(np.float32)),
            "presence": torch.from_numpy(rec.presence.astype(np.float32)),
            "keypoints": torch.from_numpy(np.asarray(kp, np.float32)),
            "keypoints_given": torch.tensor(bool(rec.keypoints_given and rec.keypoints is not None)),
            "keypoints_3d": torch.from_numpy(np.asarray(kp3, np.float32)),
            "meta": {
                "id": rec.id, "subset": rec.subset, "index": int(index), "name": rec.name,
                "image": rec.image_path, "source": rec.source, "is_right": bool(rec.is_right),
                "box": [float(v) for v in rec.box],
            },
        }


def _spread(points: np.ndarray) -> float:
    """RMS distance of (21, 2) points from their mean: what a zoom scales and a rotation keeps."""
    p = np.asarray(points, np.float64)
    return float(np.sqrt(((p - p.mean(0)) ** 2).sum(1).mean()))


class SkipUnreadable(Dataset):
    """A dataset whose samples that cannot be read (image undecodable, box off the image) become markers.

    ``dataset[i]`` raises ImageReadError (or BoxError) for such a sample, and inside a
    DataLoader that aborts the whole pass. Wrapped, the sample is
    ``{"unreadable": "<file>: <reason>", "index": i}``; the collate functions of
    extract, train and evaluate drop these and report them, as a missing image is.
    """

    def __init__(self, dataset: Dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, Any]:
        try:
            return self.dataset[index]
        except (ImageReadError, BoxError) as exc:
            return {"unreadable": str(exc), "index": int(index)}


def split_unreadable(items: Sequence[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[str]]:
    """(readable samples, messages of the unreadable ones) of a batch from a SkipUnreadable dataset."""
    good = [it for it in items if "unreadable" not in it]
    return good, [it["unreadable"] for it in items if "unreadable" in it]


def warn_unreadable(messages: Sequence[str], what: str) -> None:
    """One DatasetWarning naming the samples skipped because they could not be read."""
    if messages:
        shown = "; ".join(messages[:5]) + (f"; +{len(messages) - 5} more" if len(messages) > 5 else "")
        warnings.warn(f"{what}: skipped {len(messages)} unreadable sample(s): {shown}", DatasetWarning, stacklevel=3)


def collate(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One batch of samples (the ``collate_fn`` of every loader in handvis).

    Tensors and arrays are stacked as tensors (``image`` (B, 3, S, S) uint8, ``target``,
    ``mask``, ``presence`` (B, 21)); other values become lists (``meta``: the samples'
    dicts). ``presence`` defaults to ``mask``. Samples marked unreadable (SkipUnreadable)
    are left out: ``unreadable`` lists their messages and ``ids`` the ids of the others,
    so a batch with nothing readable is just ``{"ids": [], "unreadable": [...]}``.
    """
    good, unreadable = split_unreadable(samples)
    out: dict[str, Any] = {"ids": [str((s.get("meta") or {}).get("id")) for s in good], "unreadable": unreadable}
    if not good:
        return out
    for key in good[0]:
        values = [s[key] for s in good]
        stack = isinstance(values[0], (torch.Tensor, np.ndarray))
        out[key] = torch.stack([torch.as_tensor(v) for v in values]) if stack else list(values)
    if "presence" not in out and "mask" in out:
        out["presence"] = out["mask"]
    return out


def float_array(value: Any, shape: tuple[int, ...] | None, *, path: str, field_name: str) -> np.ndarray:
    """``value`` as a finite float64 array (reshaped to ``shape`` if given), or raise AnnotationError."""
    if isinstance(value, (str, bytes, dict)) or value is None:
        raise AnnotationError(f"expected numbers, got {type(value).__name__}", path=path, field=field_name)
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise AnnotationError("expected numbers", path=path, field=field_name) from None
    if arr.dtype == object or not np.all(np.isfinite(arr)):
        raise AnnotationError("expected finite numbers", path=path, field=field_name)
    if shape is not None:
        if arr.size != int(np.prod(shape)):
            raise AnnotationError(f"expected {int(np.prod(shape))} numbers, got {arr.size}", path=path,
                                  field=field_name)
        arr = arr.reshape(shape)
    return arr


def check_box_xyxy(box: np.ndarray, *, path: str, field_name: str = "bbox") -> np.ndarray:
    """Raise AnnotationError unless x1 > x0 and y1 > y0."""
    if not (box[2] > box[0] and box[3] > box[1]):
        raise AnnotationError(f"box {box.tolist()} needs x1 > x0 and y1 > y0", path=path, field=field_name)
    return box
