"""Trainer: the paper's recipe by default, on cached backbone features or on the fly; resumable.

Recipe (the published one): AdamW lr 1e-3, weight decay 0.05 on every
parameter, 3 linear warm-up epochs (factor 1e-3 -> 1) then cosine to 0, stepped
per epoch; 100 epochs of batch 256; masked BCE; Dropout2d 0.1 on the feature
map; gradient clipping at global norm 1.0; fp16 autocast + GradScaler on GPU.

Differences from the published code, on purpose: model selection uses the
validation subsets (never the test set), and every source of randomness of
epoch ``e`` is seeded from ``(seed, e)``, so a run resumed from ``last/`` ends
with the same weights as an uninterrupted one.

A run folder holds ``config.yaml``, ``metrics.jsonl`` (one line per epoch),
``last/`` and ``best/`` (our checkpoint format plus ``trainer_state.pt``) and,
for cached training, ``features/`` (shared by all seeds of the experiment).
"""
from __future__ import annotations

import contextlib
import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from handvis.training import distributed
from handvis.io.atomic import (atomic_path, ensure_writable_dir, exclusive, recover_dir, remove_stale_temps, replace_dir,
                     staging_dir, write_text)
from handvis.training.config import ExperimentConfig, save_config, to_dict
from handvis.data.base import SkipUnreadable, collate
from handvis.errors import CheckpointError, ConfigError, HandvisError
from handvis.training.experiment_data import build_datasets, check_data_root, init_seed, prepare_cache
from handvis.training.ddp import RankBatches, distributed_loss_scale, gather_predictions, wrap

TRAINER_STATE = "trainer_state.pt"


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} requested but CUDA is not available", field="train.device")
    return torch.device(name)


def masked_bce(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """sum(BCE * mask) / max(sum(mask), 1); all (B, J)."""
    loss = F.binary_cross_entropy_with_logits(logits.float(), target.float(), reduction="none")
    return (loss * mask).sum() / mask.sum().clamp_min(1.0)


def lr_factor(epoch: int, epochs: int, warmup: int) -> float:
    """The per-epoch LR multiplier of SequentialLR[LinearLR(1e-3 -> 1, warmup), Cosine(epochs - warmup)]."""
    if epoch < warmup:
        return 1e-3 + (1.0 - 1e-3) * epoch / warmup
    span = max(epochs - warmup, 1)
    return 0.5 * (1.0 + math.cos(math.pi * (epoch - warmup) / span))


def epoch_seed(seed: int, epoch: int) -> int:
    return (seed * 1_000_003 + epoch * 7919 + 12345) % (2**31 - 1)


@dataclass
class Batch:
    inputs: torch.Tensor       # (B, 3, 256, 256) crops or (B, C, h, w) features
    target: torch.Tensor       # (B, J)
    mask: torch.Tensor         # (B, J)
    presence: torch.Tensor     # (B, J)


def cached_batches(cache, batch_size: int, *, epoch: int, seed: int, shuffle: bool, drop_last: bool,
                   features: torch.Tensor | None = None, split: str | None = None) -> Iterator[Batch]:
    """Batches from a FeatureCache. With K augmented copies, each epoch picks one copy per sample.

    Under torchrun, ``split="batch"`` gives this rank its block of every global batch (training),
    ``split="block"`` its block of the whole order (evaluation; see distributed.shard).
    """
    num_copies = int(cache.copy.max()) + 1 if len(cache) else 1
    base = len(cache) // num_copies
    gen = torch.Generator().manual_seed(epoch_seed(seed, epoch))
    order = torch.randperm(base, generator=gen).numpy() if shuffle else np.arange(base)
    if num_copies > 1 and shuffle:
        order = order + base * torch.randint(0, num_copies, (base,), generator=gen).numpy()
    stop = (len(order) // batch_size) * batch_size if drop_last and len(order) >= batch_size else len(order)
    order = distributed.shard(order[:stop]) if split == "block" else order[:stop]
    for i in range(0, len(order), batch_size):
        idx = distributed.shard(order[i:i + batch_size]) if split == "batch" else order[i:i + batch_size]
        feats = features[torch.as_tensor(idx)] if features is not None else cache.features(idx)
        yield Batch(feats, torch.from_numpy(cache.target[idx]), torch.from_numpy(cache.mask[idx]),
                    torch.from_numpy(cache.presence[idx]))


class Trainer:
    """Trains ``net``'s trainable parameters; ``forward(inputs) -> {"visible": (B,J)[, "presence"]}``."""

    def __init__(self, net: torch.nn.Module, cfg: ExperimentConfig, out: Path, *,
                 forward: Callable[[torch.Tensor], dict[str, torch.Tensor]], device: torch.device,
                 progress: bool = True):
        self.net, self.cfg, self.out, self.forward, self.device = net, cfg, Path(out), forward, device
        self.progress = progress and distributed.is_main()
        self.train_forward = forward  # train_distributed.wrap() puts DistributedDataParallel here
        t = cfg.train
        self.params = [p for p in net.parameters() if p.requires_grad]
        if not self.params:
            raise ConfigError("the model has no trainable parameters", field="model.freeze_backbone")
        self.opt = torch.optim.AdamW(self.params, lr=t.lr, betas=(0.9, 0.999), eps=1e-8, weight_decay=t.weight_decay)
        self.use_amp = bool(t.amp) and device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp)
        self.start_epoch, self.best, self.history = 0, -math.inf, []

    # -- checkpoints -------------------------------------------------------------------------
    def save(self, folder: Path, epoch: int) -> None:
        """Write ``folder`` (weights, config.json, trainer_state.pt) as one unit.

        The whole checkpoint is written to ``.<name>.tmp`` and then swapped in
        (atomic.replace_dir): a kill at any moment leaves either the previous or
        the new checkpoint, never weights of one epoch with the state of another.
        """
        from handvis.models.backbones import BACKBONES, canonical_name
        from handvis.io.weights import save_pretrained

        spec = BACKBONES[canonical_name(self.cfg.model.backbone)]
        # A frozen backbone is stored by reference, unless nothing could resolve it again
        # (e.g. a randomly initialised test backbone): then it is stored with the head.
        resolvable = self.cfg.model.pretrained and (
            spec.bundled or spec.default_weights is not None or self.cfg.model.backbone_weights)
        include_backbone = not self.cfg.model.freeze_backbone or not resolvable
        provenance = {"experiment": to_dict(self.cfg), "epoch": epoch + 1, "world_size": distributed.world_size(),
                      "best_" + self.cfg.train.select_metric: self.best,
                      "last_metrics": self.history[-1] if self.history else {}}
        state = {"epoch": epoch, "best": self.best, "optimizer": self.opt.state_dict(),
                 "scaler": self.scaler.state_dict(), "history": json.dumps(self.history)}
        try:
            tmp = staging_dir(folder)
            save_pretrained(self.net, tmp, include_backbone=include_backbone, provenance=provenance)
            with atomic_path(tmp / TRAINER_STATE) as path:
                torch.save(state, path)
            replace_dir(tmp, folder)
        except OSError as exc:  # a full or read-only disk: the previous checkpoint is still whole
            raise CheckpointError(f"cannot write the checkpoint of epoch {epoch + 1} ({exc.strerror or exc}); the "
                                  "previous one is kept: make room and rerun the same command to resume",
                                  path=folder) from None

    def try_resume(self) -> bool:
        """Continue from ``last/`` if it holds a checkpoint; CheckpointError (with the way out) if it is broken."""
        from handvis.io.weights import read_pretrained

        last = self.out / "last"
        if not (last / TRAINER_STATE).exists():
            return False
        hint = "start over with --no-resume (or delete the folder)"
        try:
            state = torch.load(last / TRAINER_STATE, map_location="cpu", weights_only=True)
            _, weights = read_pretrained(last)
        except HandvisError as exc:
            raise CheckpointError(f"cannot resume ({exc}); {hint}", path=last) from None
        except Exception as exc:  # torch.load raises many types for a truncated or foreign file
            raise CheckpointError(f"cannot resume: {TRAINER_STATE} is truncated or corrupt "
                                  f"({type(exc).__name__}); {hint}", path=last / TRAINER_STATE) from None
        if not isinstance(state, dict) or not {"epoch", "best", "optimizer", "scaler", "history"} <= set(state):
            raise CheckpointError(f"cannot resume: {TRAINER_STATE} lacks the trainer's entries; {hint}",
                                  path=last / TRAINER_STATE)
        missing, unexpected = self.net.load_state_dict(weights, strict=False)
        if unexpected or any(k.startswith("head.") for k in missing):
            raise CheckpointError(f"cannot resume: checkpoint keys do not match the model "
                                  f"(missing {missing[:3]}, unexpected {unexpected[:3]}); {hint}", path=last)
        try:
            self.opt.load_state_dict(state["optimizer"])
            self.scaler.load_state_dict(state["scaler"])
        except (ValueError, KeyError, RuntimeError) as exc:
            raise CheckpointError(f"cannot resume: the optimizer state does not fit this model ({exc}); {hint}",
                                  path=last / TRAINER_STATE) from None
        self.start_epoch, self.best = int(state["epoch"]) + 1, float(state["best"])
        self.history = json.loads(state["history"])
        return True

    # -- loop --------------------------------------------------------------------------------
    def _set_lr(self, epoch: int) -> float:
        lr = self.cfg.train.lr * lr_factor(epoch, self.cfg.train.epochs, self.cfg.train.warmup_epochs)
        for group in self.opt.param_groups:
            group["lr"] = lr
        return lr

    def _loss(self, out: dict[str, torch.Tensor], b: Batch) -> torch.Tensor:
        loss = masked_bce(out["visible"], b.target, b.mask)
        if "presence" in out:
            loss = loss + self.cfg.train.presence_weight * masked_bce(out["presence"], b.presence, b.mask)
        return loss

    def train_epoch(self, epoch: int, batches: Iterator[Batch], num_batches: int) -> float:
        self.net.train()
        torch.manual_seed(epoch_seed(self.cfg.train.seed, epoch) + 1 + distributed.rank())  # dropout masks
        total, count = 0.0, 0
        bar = tqdm(batches, total=num_batches, desc=f"epoch {epoch + 1}/{self.cfg.train.epochs}",
                   leave=False, disable=not self.progress or None)
        for b in bar:
            b = Batch(*(x.to(self.device, non_blocking=True) for x in (b.inputs, b.target, b.mask, b.presence)))
            with torch.autocast("cuda", dtype=torch.float16, enabled=self.use_amp):
                out = self.train_forward(b.inputs)
            loss = self._loss(out, b)
            self.opt.zero_grad(set_to_none=True)
            # Under torchrun: scaled so that DDP's mean of the ranks' gradients is the global batch's.
            self.scaler.scale(loss * distributed_loss_scale(b.mask)).backward()
            self.scaler.unscale_(self.opt)
            if self.cfg.train.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(self.params, self.cfg.train.grad_clip)
            self.scaler.step(self.opt)
            self.scaler.update()
            total += float(loss.detach()) * len(b.target)
            count += len(b.target)
            bar.set_postfix(loss=f"{total / max(count, 1):.4f}")
        total, count = distributed.all_reduce_sum([total, count])
        return total / max(count, 1)

    @torch.no_grad()
    def predict(self, batches: Iterator[Batch]) -> dict[str, np.ndarray]:
        """Probabilities and labels over a whole split: arrays (N, J)."""
        self.net.eval()
        keys = ("visible", "presence", "target", "mask", "presence_target")
        acc: dict[str, list] = {k: [] for k in keys}
        for b in batches:
            with torch.autocast("cuda", dtype=torch.float16, enabled=self.use_amp):
                out = self.forward(b.inputs.to(self.device))
            acc["visible"].append(torch.sigmoid(out["visible"].float()).cpu().numpy())
            if "presence" in out:
                acc["presence"].append(torch.sigmoid(out["presence"].float()).cpu().numpy())
            acc["target"].append(b.target.numpy())
            acc["mask"].append(b.mask.numpy())
            acc["presence_target"].append(b.presence.numpy())
        return {k: np.concatenate(v) for k, v in acc.items() if v}

    def fit(self, train_batches: Callable[[int], Iterator[Batch]], num_batches: int,
            val_batches: Callable[[], Iterator[Batch]] | None) -> dict[str, Any]:
        from handvis.metrics import visibility_metrics

        t = self.cfg.train
        log_path = self.out / "metrics.jsonl"
        for epoch in range(self.start_epoch, t.epochs):
            lr = self._set_lr(epoch)
            start = time.perf_counter()
            loss = self.train_epoch(epoch, train_batches(epoch), num_batches)
            row: dict[str, Any] = {"epoch": epoch + 1, "lr": lr, "train_loss": loss,
                                   "world_size": distributed.world_size()}
            if val_batches is not None:
                pred = gather_predictions(self.predict(val_batches()))
                row["val_loss"] = float(F.binary_cross_entropy(
                    torch.from_numpy(pred["visible"]).clamp(1e-7, 1 - 1e-7), torch.from_numpy(pred["target"]),
                    weight=torch.from_numpy(pred["mask"]), reduction="sum") / max(pred["mask"].sum(), 1))
                m = visibility_metrics(pred["visible"], pred["target"], pred["mask"])
                row.update({f"val_{k}": float(v) for k, v in m.items() if np.isscalar(v)})
                if "presence" in pred:
                    pm = visibility_metrics(pred["presence"], pred["presence_target"], pred["mask"])
                    row["val_presence_mAP"] = float(pm["mAP"])
            row["seconds"] = time.perf_counter() - start
            score = row.get(f"val_{t.select_metric}", -row["train_loss"])
            score = -math.inf if score is None or (isinstance(score, float) and math.isnan(score)) else score
            improved = score > self.best
            if improved:
                self.best = score
            self.history.append(row)
            if distributed.is_main():  # the other ranks hold the same weights and history
                # The log line is appended first; on resume, lines of epochs after last/ are dropped.
                self._write_log(log_path)
                if improved:
                    self.save(self.out / "best", epoch)
                self.save(self.out / "last", epoch)
            if self.progress:
                # 4 significant digits: the learning rate of warm-up and the cosine's tail is 1e-5 and less
                shown = {k: (float(f"{v:.4g}") if isinstance(v, float) else v) for k, v in row.items()}
                tqdm.write(json.dumps(shown))
        distributed.barrier()  # no rank returns before rank 0 wrote the last checkpoint
        return {"best": self.best, "history": self.history}

    def _write_log(self, path: Path) -> None:
        try:
            write_text(path, "".join(json.dumps(r) + "\n" for r in self.history))
        except OSError as exc:
            raise HandvisError(f"cannot write the training log ({exc.strerror or exc}); make room and rerun the "
                               "same command to resume", path=path) from None


def build_net(cfg: ExperimentConfig):
    """The network of an experiment: pretrained backbone (from ``model.backbone_weights``) + a fresh head."""
    from handvis.models.net import build_model

    try:
        return build_model(replace(cfg.model, backbone_kwargs=dict(cfg.model.backbone_kwargs)))  # the net owns a copy
    except ValueError as exc:  # e.g. a backbone that cannot be built without its weights
        raise ConfigError(str(exc), field="model.backbone") from None


def fresh_head(net) -> None:
    """Replace ``net.head`` with a newly initialised one (drawn from torch's global RNG)."""
    from handvis.models.heads import build_head

    m, device = net.config, next(net.head.parameters()).device
    net.head = build_head(m.head, in_channels=net.feat_dim, hidden_dim=m.hidden_dim, presence=m.presence).to(device)


def run_training(cfg: ExperimentConfig, *, seed: int | None = None, progress: bool = True,
                 resume: bool = True) -> Path:
    """Train one seed of an experiment; return its run folder (``<out>/seed<k>``)."""
    seed = cfg.train.seed if seed is None else seed
    cfg.train.seed = seed
    check_data_root(cfg)  # before the backbone: a missing dataset is the first thing to fix
    distributed.init()  # a no-op outside torchrun (docs/distributed.md)
    device = distributed.local_device(resolve_device(cfg.train.device))
    root = Path(cfg.out)
    out = ensure_writable_dir(root / f"seed{seed}", field="out")
    # Only rank 0 writes the run folder, so only it holds the lock.
    with exclusive(out, "handvis train") if distributed.is_main() else contextlib.nullcontext():
        return _train_locked(cfg, seed, root, out, device, progress=progress, resume=resume)


def _train_locked(cfg: ExperimentConfig, seed: int, root: Path, out: Path, device, *, progress: bool,
                  resume: bool) -> Path:
    if distributed.is_main():
        # What a killed run left: a checkpoint caught between its two renames, temp files of atomic writes.
        for name in ("last", "best"):
            recover_dir(out / name)
            remove_stale_temps(out / name)
        remove_stale_temps(out)
        save_config(cfg, out / "config.yaml")
    distributed.barrier()  # last/ is whole again before any rank resumes from it
    # The backbone is built from the experiment's init seed, not this run's: all seeds share one
    # feature cache, so a randomly initialised backbone (the test CNN) must be the same in each.
    torch.manual_seed(init_seed(cfg))
    net = build_net(cfg).to(device)
    torch.manual_seed(seed)
    np.random.seed(seed)
    fresh_head(net)
    t = cfg.train
    cached = t.cache and cfg.model.freeze_backbone
    if cached:
        cache_root = Path(t.cache_dir) if t.cache_dir else root / "features"
        train_cache = prepare_cache(net, cfg, "train", cache_root / "train", device=device, progress=progress)
        val_cache = (prepare_cache(net, cfg, "val", cache_root / "val", device=device, progress=progress)
                     if cfg.data.val_subsets else None)
        # Small caches live in memory: the fastest path; large ones stay memory-mapped.
        tr_mem = train_cache.load_all() if _nbytes(train_cache) < 4e9 else None
        va_mem = val_cache.load_all() if val_cache is not None and _nbytes(val_cache) < 2e9 else None
        num_base = len(train_cache) // (int(train_cache.copy.max()) + 1)
        num_batches = max(num_base // t.batch_size, 1) if num_base >= t.batch_size else 1

        def train_batches(epoch):
            return cached_batches(train_cache, t.batch_size, epoch=epoch, seed=seed, shuffle=True,
                                  drop_last=True, features=tr_mem, split="batch")

        def val_batches():
            return cached_batches(val_cache, 512, epoch=0, seed=seed, shuffle=False, drop_last=False,
                                  features=va_mem, split="block")

        forward = net.head_outputs
    else:
        train_ds = build_datasets(cfg, "train", augment=cfg.data.augment != "none", seed=seed)
        val_ds = build_datasets(cfg, "val", augment=False) if cfg.data.val_subsets else None
        num_batches = max(len(train_ds) // t.batch_size, 1)
        unreadable: set[str] = set()  # samples skipped because they could not be read, warned once each

        def train_batches(epoch):
            if hasattr(train_ds, "set_epoch"):
                train_ds.set_epoch(epoch)
            gen = torch.Generator().manual_seed(epoch_seed(seed, epoch))
            batches = RankBatches(len(train_ds), t.batch_size, gen, drop_last=len(train_ds) >= t.batch_size)
            loader = torch.utils.data.DataLoader(SkipUnreadable(train_ds), batch_sampler=batches, generator=gen,
                                                 num_workers=cfg.data.num_workers, collate_fn=_collate,
                                                 pin_memory=device.type == "cuda")
            return _readable(loader, unreadable)

        def val_batches():
            mine = distributed.shard(range(len(val_ds)))  # this rank's block; gathered for the metrics
            loader = torch.utils.data.DataLoader(torch.utils.data.Subset(SkipUnreadable(val_ds), mine), batch_size=64,
                                                 num_workers=cfg.data.num_workers, collate_fn=_collate)
            return _readable(loader, unreadable)

        forward = net.forward_outputs
    trainer = Trainer(net, cfg, out, forward=forward, device=device, progress=progress)
    trainer.train_forward = wrap(net, forward)
    if resume and trainer.try_resume() and trainer.progress:
        done = trainer.start_epoch >= cfg.train.epochs
        tqdm.write(f"{out}: all {cfg.train.epochs} epochs are done (--no-resume trains again)" if done
                   else f"resuming {out} at epoch {trainer.start_epoch + 1} of {cfg.train.epochs}")
    trainer.fit(train_batches, num_batches, val_batches if cfg.data.val_subsets else None)
    return out


def _nbytes(cache) -> float:
    return float(len(cache)) * float(np.prod(cache.feature_shape)) * 4


def _collate(items):
    """(images, target, mask, presence) of the readable items, or None, and the unreadable ones' messages."""
    b = collate(items)
    if not b["ids"]:
        return None, b["unreadable"]
    return (b["image"], b["target"], b["mask"], b["presence"]), b["unreadable"]


def _readable(loader, seen: set[str]) -> Iterator[Batch]:
    """Batches of a loader over a SkipUnreadable dataset; each unreadable sample is warned about once."""
    from handvis.data.base import warn_unreadable

    for tensors, unreadable in loader:
        new = [m for m in unreadable if m not in seen]
        seen.update(new)
        warn_unreadable(new, "train")
        if tensors is not None:
            yield Batch(*tensors)
