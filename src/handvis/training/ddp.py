"""What the trainer needs under torchrun: per-rank batches, DDP around the forward, gathered predictions.

The aim is that ``W`` ranks with global batch ``B`` train like one process with
batch ``B``: every rank draws the same global order of samples (seeded from the
epoch, as in one process) and takes its contiguous block of each global batch
(``distributed.shard``, about ``B / W`` samples); the loss of each rank is scaled
so that DistributedDataParallel's mean of the ranks' gradients equals the
gradient of the global batch's masked mean (:func:`distributed_loss_scale`).
Validation is split the same way and the predictions gathered in rank order, so
every rank computes the metrics of the whole split in its original order.

What remains different from one process: dropout masks (each rank draws its
own) and BatchNorm statistics, which are per rank (the default heads and ViT
backbones have none).
"""
from __future__ import annotations

from typing import Callable, Iterator

import numpy as np
import torch

from handvis.training import distributed


class _Method(torch.nn.Module):
    """A module whose forward is one method of ``net`` (DDP wraps modules, the trainer calls methods)."""

    def __init__(self, net: torch.nn.Module, method: str):
        super().__init__()
        self.net, self.method = net, method

    def forward(self, x: torch.Tensor):
        return getattr(self.net, self.method)(x)


def wrap(net: torch.nn.Module, forward: Callable) -> Callable:
    """``forward`` (a bound method of ``net``) under DistributedDataParallel; ``forward`` itself in one process.

    Frozen parameters are left out of DDP (nothing to average, and the backbone need not be
    broadcast: every rank built it from the same seed or weights).
    """
    if not distributed.active():
        return forward
    if getattr(forward, "__self__", None) is not net:
        raise TypeError("wrap() needs a method of the network it wraps")
    from torch.nn.parallel import DistributedDataParallel as DDP

    module = _Method(net, forward.__name__)
    frozen = [f"net.{name}" for name, p in net.named_parameters() if not p.requires_grad]
    DDP._set_params_and_buffers_to_ignore_for_model(module, frozen)
    device = next(p for p in net.parameters() if p.requires_grad).device
    return DDP(module, device_ids=[device.index] if device.type == "cuda" else None, **_no_buffer_sync(DDP))


def _no_buffer_sync(ddp_class) -> dict:
    """DDP keyword that keeps each rank's BatchNorm statistics its own during training.

    torch 2.13 deprecates ``broadcast_buffers`` for ``forward_sync_buffers`` (which, unlike it, still
    syncs buffers once at construction: harmless, every rank built the same network); older torch
    only has the first."""
    import inspect

    params = inspect.signature(ddp_class.__init__).parameters
    return {"forward_sync_buffers": False} if "forward_sync_buffers" in params else {"broadcast_buffers": False}


class RankBatches(torch.utils.data.Sampler):
    """A DataLoader ``batch_sampler``: this rank's indices of each global batch of a shuffled pass.

    The global order is ``torch.randperm(n, generator)`` drawn when iterated, cut into batches
    of ``batch_size``: what ``DataLoader(shuffle=True, generator=generator)`` draws. Give the
    DataLoader the same ``generator`` (it takes its workers' base seed from it first), and one
    process gets exactly the batches it got without this class.
    """

    def __init__(self, n: int, batch_size: int, generator: torch.Generator, *, drop_last: bool):
        self.n, self.batch_size, self.generator, self.drop_last = n, batch_size, generator, drop_last

    def __len__(self) -> int:
        return self.n // self.batch_size if self.drop_last else -(-self.n // self.batch_size)

    def __iter__(self) -> Iterator[list[int]]:
        order = torch.randperm(self.n, generator=self.generator).tolist()
        for i in range(0, len(self) * self.batch_size, self.batch_size):
            yield list(distributed.shard(order[i:i + self.batch_size]))


def distributed_loss_scale(mask: torch.Tensor) -> float:
    """Factor turning this rank's masked mean into its share of the global batch's masked mean.

    The trainer's loss is ``S_r / max(m_r, 1)`` (``S_r``: this rank's masked sum, ``m_r``: its
    mask count); times ``W * max(m_r, 1) / max(sum_r m_r, 1)`` it is ``W * S_r / M``, whose mean
    over the ``W`` ranks (what DDP averages) is the global ``sum_r S_r / M``. 1.0 in one process.
    """
    if not distributed.active():
        return 1.0
    local = float(mask.sum())
    (total,) = distributed.all_reduce_sum([local])
    return distributed.world_size() * max(local, 1.0) / max(total, 1.0)


def gather_predictions(pred: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Every rank's prediction arrays (N_r, J), concatenated in rank order, on every rank."""
    if not distributed.active():
        return pred
    parts = distributed.all_gather_objects(pred)
    keys = [k for part in parts for k in part]
    return {k: np.concatenate([part[k] for part in parts if k in part]) for k in dict.fromkeys(keys)}
