"""Feature cache: run the frozen backbone once, store its feature maps, read them back memory-mapped.

Because the backbone is frozen, every training epoch would recompute the same
features; caching them turns a 100-epoch run into one backbone pass plus cheap
head epochs. Layout of a cache folder::

    manifest.json            what made the cache (backbone, weights fingerprint, crop, augmentation, dtype)
    shard_00000.npy          (n, C, h, w) features, float16 / float32 (bfloat16 stored as uint16 bits)
    shard_00000.labels.npz   target (n, J), mask (n, J), presence (n, J), ids (n,), copy (n,)
    ...

Shards are written to a temporary name and renamed, so a shard that exists is
complete: an interrupted extraction resumes at the first missing shard. A cache
is refused (CacheMismatchError) if its manifest differs from the requested
settings, so features from different backbones or crops are never mixed.

Shard ``s`` always holds rows ``[s * shard_size, (s + 1) * shard_size)``; under
torchrun the ranks only take different shards (docs/distributed.md), so the
cache does not depend on the world size (the manifest records it).

A split made of several data subsets gets one cache per subset (``<split>/<subset>/``,
joined by :class:`CacheUnion`), so adding a subset extracts only that subset.
"""
from __future__ import annotations

import hashlib
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from handvis.training import distributed
from handvis.io.atomic import atomic_path, write_json
from handvis.data.base import SkipUnreadable, collate, warn_unreadable
from handvis.errors import CacheMismatchError, HandvisError

MANIFEST = "manifest.json"
FORMAT_VERSION = 1
_DTYPES = {"float16": np.float16, "float32": np.float32, "bfloat16": np.uint16}


def module_fingerprint(module: torch.nn.Module) -> str:
    """sha256 over a module's parameter and buffer bytes (names included), hex, first 16 chars."""
    h = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(str(tuple(tensor.shape)).encode() + str(tensor.dtype).encode())
        # A plain copy: channels_last (or otherwise strided) weights hash like their dense values.
        flat = tensor.detach().cpu().clone(memory_format=torch.contiguous_format).reshape(-1)
        h.update(flat.view(torch.uint8).numpy().tobytes() if flat.numel() else b"")
    return h.hexdigest()[:16]


def _to_storage(feat: torch.Tensor, dtype: str) -> np.ndarray:
    if dtype == "bfloat16":
        return feat.to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
    return feat.to(torch.float32).numpy().astype(_DTYPES[dtype])


def _from_storage(arr: np.ndarray, dtype: str) -> torch.Tensor:
    if dtype == "bfloat16":
        return torch.from_numpy(np.ascontiguousarray(arr).view(np.int16)).view(torch.bfloat16).float()
    return torch.from_numpy(np.ascontiguousarray(arr)).float()


@dataclass
class ExtractSettings:
    """What identifies a cache. Two caches are interchangeable iff these are equal."""

    backbone: str
    weights_fingerprint: str
    dataset: str                 # a description of the dataset and its subsets
    sample_ids_sha: str          # sha of the ordered sample ids
    crop: dict[str, Any]
    augment: str
    copies: int                  # augmented copies per sample (0 = clean features only)
    seed: int
    dtype: str
    landmarks: dict[str, Any] | None = None  # true-landmark features (data.landmarks); None: the backbone's own

    def to_dict(self) -> dict[str, Any]:
        out = dict(self.__dict__)
        if out["landmarks"] is None:  # (so the manifests of caches built before this field still match)
            del out["landmarks"]
        return out


def ids_sha(ids: Sequence[str]) -> str:
    return hashlib.sha256("\n".join(map(str, ids)).encode()).hexdigest()[:16]


def _check_manifest(folder: Path, settings: ExtractSettings, num_samples: int, shard_size: int) -> None:
    path = folder / MANIFEST
    wanted = {"version": FORMAT_VERSION, "settings": settings.to_dict(), "num_samples": num_samples,
              "shard_size": shard_size}
    if not path.exists():
        folder.mkdir(parents=True, exist_ok=True)
        write_json(path, {**wanted, "complete": False})
        return
    try:
        have = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CacheMismatchError(f"unreadable cache manifest ({exc}); delete the folder to rebuild", path=path) from None
    for key in ("version", "num_samples", "shard_size"):
        if have.get(key) != wanted[key]:
            raise CacheMismatchError(f"cache has {key}={have.get(key)!r}, requested {wanted[key]!r}; "
                                     "use another cache folder or delete this one", path=path, field=key)
    diffs = [k for k, v in wanted["settings"].items() if have.get("settings", {}).get(k) != v]
    if diffs:
        k = diffs[0]
        raise CacheMismatchError(
            f"cache was made with {k}={have['settings'].get(k)!r} but {settings.to_dict()[k]!r} was requested "
            "(refusing to mix features); use another cache folder or delete this one", path=path,
            field=f"settings.{k}")


def extract_features(
    backbone_fn: Callable[[torch.Tensor], torch.Tensor],
    dataset_for_copy: Callable[[int], torch.utils.data.Dataset],
    folder: str | Path,
    settings: ExtractSettings,
    *,
    sample_ids: Sequence[str],
    shard_size: int = 1024,
    batch_size: int = 64,
    num_workers: int = 0,
    device: str | torch.device = "cpu",
    progress: bool = True,
    batch_fn: Callable[[dict[str, Any], int], torch.Tensor] | None = None,
) -> "FeatureCache":
    """Compute and store features for ``1 + settings.copies`` passes over a dataset; resumable.

    Args:
        backbone_fn: (B, 3, 256, 256) crops in 0..255 -> (B, C, h, w) features (no grad).
        dataset_for_copy: copy index -> dataset; copy 0 is un-augmented, copy k > 0 is augmented
            with a seed derived from (settings.seed, k) so a resumed run reproduces the same copies.
        sample_ids: the stable ids of the dataset's samples, in order.
        batch_fn: instead of ``backbone_fn``, ``(collated batch, copy index) -> features`` (for
            features that need more than the crops, e.g. the true landmarks).
    """
    folder = Path(folder)
    n = len(sample_ids)
    if n == 0:
        raise HandvisError("cannot build a feature cache of an empty dataset", path=folder)
    total = n * (1 + settings.copies)
    # Under torchrun: rank 0 writes the manifest, every rank lists the missing shards before any
    # is written (so all agree on the list), then each computes its block of that list.
    if distributed.is_main():
        _check_manifest(folder, settings, total, shard_size)
    distributed.barrier()
    _check_manifest(folder, settings, total, shard_size)
    num_shards = math.ceil(total / shard_size)
    todo = [s for s in range(num_shards) if not (folder / f"shard_{s:05d}.labels.npz").exists()]
    distributed.barrier()
    mine = distributed.shard(todo)
    done = total - sum(_shard_len(s, total, shard_size) for s in todo)
    bar = tqdm(total=done + sum(_shard_len(s, total, shard_size) for s in mine), desc=f"extract {folder.name}",
               unit="crop", disable=not progress or not distributed.is_main() or None)
    bar.update(done)
    skipped_now: list[str] = []
    for count, s in enumerate(mine, 1):
        start, stop = s * shard_size, min((s + 1) * shard_size, total)
        feats, labels = [], {"target": [], "mask": [], "presence": [], "ids": [], "copy": []}
        skipped: list[str] = []
        # A shard may span two copies: group its global indices by copy.
        for copy in sorted({g // n for g in range(start, stop)}):
            lo, hi = max(start, copy * n) - copy * n, min(stop, (copy + 1) * n) - copy * n
            # Unreadable samples (an undecodable image) are skipped and named, not fatal.
            subset = torch.utils.data.Subset(SkipUnreadable(dataset_for_copy(copy)), range(lo, hi))
            loader = torch.utils.data.DataLoader(subset, batch_size=batch_size, num_workers=num_workers,
                                                 collate_fn=collate)
            for batch in loader:
                if copy == 0:
                    skipped.extend(batch["unreadable"])
                bar.update(len(batch["ids"]) + len(batch["unreadable"]))
                if not batch["ids"]:
                    continue
                with torch.inference_mode():
                    f = batch_fn(batch, copy) if batch_fn is not None else backbone_fn(batch["image"].to(device))
                feats.append(_to_storage(f.float().cpu(), settings.dtype))
                for key in ("target", "mask", "presence"):
                    labels[key].append(batch[key].numpy().astype(np.float32))
                labels["ids"].extend(batch["ids"])
                labels["copy"].extend([copy] * len(batch["ids"]))
        if not feats:
            raise HandvisError(f"no sample of shard {s} could be read ({'; '.join(skipped[:3])})", path=folder)
        skipped_now.extend(skipped)
        with atomic_path(folder / f"shard_{s:05d}.npy") as tmp:
            with open(tmp, "wb") as fh:
                np.save(fh, np.concatenate(feats))
        # The labels file is written last: its presence marks the shard as complete.
        with atomic_path(folder / f"shard_{s:05d}.labels.npz") as tmp:
            _save_npz(tmp, target=np.concatenate(labels["target"]), mask=np.concatenate(labels["mask"]),
                      presence=np.concatenate(labels["presence"]), ids=np.array(labels["ids"], dtype=str),
                      copy=np.array(labels["copy"], dtype=np.int32), skipped=np.array(skipped, dtype=str))
        distributed.fault_point("extract", count)
    bar.close()
    warn_unreadable(skipped_now, f"extract {folder}")
    distributed.barrier()  # every shard is written
    if distributed.is_main():
        manifest = json.loads((folder / MANIFEST).read_text())
        manifest.update(complete=True, num_shards=num_shards, world_size=distributed.world_size())
        write_json(folder / MANIFEST, manifest)
    distributed.barrier()  # the manifest says complete before any rank reads the cache
    return FeatureCache(folder)


def _save_npz(path: Path, **arrays: np.ndarray) -> None:
    """``np.savez`` with a fixed time stamp in the zip entries, so the same labels give the same bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)


def _shard_len(s: int, total: int, shard_size: int) -> int:
    return min((s + 1) * shard_size, total) - s * shard_size


class FeatureCache:
    """A finished cache, read back memory-mapped. ``features(idx) -> (n, C, h, w)`` float32 tensor."""

    def __init__(self, folder: str | Path, *, expect: ExtractSettings | None = None):
        self.folder = Path(folder)
        path = self.folder / MANIFEST
        if not path.exists():
            raise CacheMismatchError("not a feature cache (no manifest.json); run `handvis extract` first", path=path)
        try:
            self.manifest = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CacheMismatchError(f"unreadable cache manifest ({exc}); delete the folder to rebuild",
                                     path=path) from None
        if not isinstance(self.manifest, dict):
            raise CacheMismatchError("cache manifest is not an object; delete the folder to rebuild", path=path)
        if not self.manifest.get("complete"):
            raise CacheMismatchError("feature cache is incomplete (an extraction was interrupted); "
                                     "rerun the same command to resume it", path=path)
        if "dtype" not in (self.manifest.get("settings") or {}) or "num_shards" not in self.manifest:
            raise CacheMismatchError("cache manifest lacks its settings; delete the folder to rebuild", path=path)
        if expect is not None and self.manifest["settings"] != expect.to_dict():
            _check_manifest(self.folder, expect, self.manifest["num_samples"], self.manifest["shard_size"])
        self.dtype = self.manifest["settings"]["dtype"]
        shards = range(self.manifest["num_shards"])
        try:
            self._feats = [np.load(self.folder / f"shard_{s:05d}.npy", mmap_mode="r") for s in shards]
            labels = [dict(np.load(self.folder / f"shard_{s:05d}.labels.npz")) for s in shards]
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise CacheMismatchError(f"a shard cannot be read ({type(exc).__name__}: {str(exc)[:120]}); delete the "
                                     "folder to rebuild it", path=self.folder) from None
        self.target = np.concatenate([lab["target"] for lab in labels])
        self.mask = np.concatenate([lab["mask"] for lab in labels])
        self.presence = np.concatenate([lab["presence"] for lab in labels])
        self.ids = np.concatenate([lab["ids"] for lab in labels])
        self.copy = np.concatenate([lab["copy"] for lab in labels])
        # Samples that could not be read when the cache was built (named; empty for older caches).
        self.skipped = [str(x) for lab in labels for x in lab.get("skipped", [])]
        sizes = [len(f) for f in self._feats]
        if sum(sizes) != len(self.target):
            raise CacheMismatchError("feature and label counts differ; delete the cache to rebuild", path=self.folder)
        self._offsets = np.concatenate([[0], np.cumsum(sizes)])
        self.feature_shape = tuple(self._feats[0].shape[1:])

    def __len__(self) -> int:
        return len(self.target)

    def features(self, index: np.ndarray) -> torch.Tensor:
        """Rows ``index`` (sorted or not) as a float32 tensor (n, C, h, w)."""
        index = np.asarray(index)
        shard = np.searchsorted(self._offsets, index, side="right") - 1
        out = np.empty((len(index),) + self.feature_shape, dtype=self._feats[0].dtype)
        for s in np.unique(shard):
            sel = shard == s
            local = index[sel] - self._offsets[s]
            order = np.argsort(local)
            rows = np.asarray(self._feats[s][local[order]])
            out_idx = np.flatnonzero(sel)[order]
            out[out_idx] = rows
        return _from_storage(out, self.dtype)

    def load_all(self) -> torch.Tensor:
        """Every feature row in memory (for small caches: fastest training)."""
        return _from_storage(np.concatenate([np.asarray(f) for f in self._feats]), self.dtype)


class CacheUnion:
    """Several caches of one split (one per data subset) read as one cache.

    Each part is laid out copy-major (row ``k * n + i`` is copy k of its sample i), and so is
    the union: row ``k * N + i`` is copy k of sample i of the subsets taken in order (N samples
    in all), the order one cache of all the subsets would have. Adding a subset to a config
    then extracts only that subset.
    """

    def __init__(self, folder: str | Path, parts: Sequence[FeatureCache]):
        self.folder, self.parts = Path(folder), list(parts)
        if not self.parts:
            raise HandvisError("no feature caches to join", path=self.folder)
        first = self.parts[0]
        copies = [int(p.copy.max()) + 1 if len(p) else 1 for p in self.parts]
        for p, k in zip(self.parts, copies):
            for what, mine, theirs in (("copies per sample", k, copies[0]), ("feature shape", p.feature_shape,
                                       first.feature_shape), ("dtype", p.dtype, first.dtype)):
                if mine != theirs:
                    raise CacheMismatchError(f"cache has {what} {mine!r}, {first.folder} has {theirs!r}; "
                                             "cannot join them", path=p.folder)
        self.dtype, self.feature_shape = first.dtype, first.feature_shape
        # Row r of the union is row _row[r] of part _part[r].
        part, row = [], []
        for k in range(copies[0]):
            for s, p in enumerate(self.parts):
                n = len(p) // copies[0]
                part.append(np.full(n, s))
                row.append(k * n + np.arange(n))
        self._part, self._row = np.concatenate(part), np.concatenate(row)
        # The union's rows among the parts' rows stacked one part after another.
        start = np.cumsum([0] + [len(p) for p in self.parts[:-1]])
        stacked = start[self._part] + self._row
        for key in ("target", "mask", "presence", "ids", "copy"):
            setattr(self, key, np.concatenate([getattr(p, key) for p in self.parts])[stacked])
        self.skipped = [x for p in self.parts for x in p.skipped]

    def __len__(self) -> int:
        return len(self._part)

    def features(self, index: np.ndarray) -> torch.Tensor:
        """Rows ``index`` as a float32 tensor (n, C, h, w)."""
        index = np.asarray(index)
        out = torch.empty((len(index),) + self.feature_shape)
        for s, p in enumerate(self.parts):
            sel = np.flatnonzero(self._part[index] == s)
            if len(sel):
                out[torch.as_tensor(sel)] = p.features(self._row[index[sel]])
        return out

    def load_all(self) -> torch.Tensor:
        return self.features(np.arange(len(self)))
