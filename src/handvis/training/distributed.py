"""The process group of a ``torchrun`` launch: who am I, how many are we, and the few collectives handvis needs.

``torchrun --nproc_per_node N -m handvis VERB ...`` starts N processes and gives
each one its place in the environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``MASTER_ADDR``, ``MASTER_PORT``). :func:`init` joins the group those describe
(NCCL for CUDA tensors where CUDA is available, gloo for the rest). A process not started
by torchrun (no ``RANK`` / ``WORLD_SIZE``) is a world of one: every function
here is then a no-op (``rank() == 0``, ``world_size() == 1``, ``shard(x) == x``),
so the verbs run one code path with or without torchrun.

Work is divided by :func:`shard`: rank ``r`` of ``W`` takes the ``r``-th of ``W``
contiguous, nearly equal blocks of a sequence (the first ``len % W`` blocks one
item longer), so concatenating the ranks' blocks in rank order gives the
sequence back in its order.

``$HANDVIS_DIST_TIMEOUT`` (seconds, default 3600) bounds how long a rank waits
for the others at a collective (a rank that finished its shards early waits for
the slowest one at the final barrier).
"""
from __future__ import annotations

import atexit
import contextlib
import datetime
import os
from typing import Any, Iterator, Sequence, TypeVar

import torch
import torch.distributed as dist

T = TypeVar("T")
TIMEOUT_ENV = "HANDVIS_DIST_TIMEOUT"
FAULT_ENV = "HANDVIS_DIST_FAULT"


def launched() -> bool:
    """True when torchrun (or another launcher using its variables) started this process."""
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ


def active() -> bool:
    """True when a process group of more than one process is up."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def init() -> bool:
    """Join torchrun's process group; True if this call created it (then :func:`cleanup` ends it).

    A no-op returning False outside torchrun, for a world of one, or when a group already exists.
    """
    from handvis.errors import ConfigError

    if not launched() or (dist.is_available() and dist.is_initialized()):
        return False
    try:
        world = int(os.environ["WORLD_SIZE"])
        int(os.environ["RANK"])
    except ValueError:
        raise ConfigError(f"RANK={os.environ['RANK']!r} and WORLD_SIZE={os.environ['WORLD_SIZE']!r} must be "
                          "whole numbers (they are set by torchrun)", field="WORLD_SIZE") from None
    if world <= 1:
        return False
    if not dist.is_available():
        raise ConfigError("this torch build has no torch.distributed; run without torchrun", field="WORLD_SIZE")
    missing = [k for k in ("MASTER_ADDR", "MASTER_PORT") if not os.environ.get(k)]
    if missing:
        raise ConfigError(f"{' and '.join(missing)} not set: start the job with torchrun (docs/distributed.md)",
                          field=missing[0])
    try:
        timeout = float(os.environ.get(TIMEOUT_ENV) or 3600)
    except ValueError:
        raise ConfigError(f"must be a number of seconds, got {os.environ[TIMEOUT_ENV]!r}", field=TIMEOUT_ENV) from None
    use_nccl = torch.cuda.is_available() and dist.is_nccl_available()
    if use_nccl:
        # One GPU per process: collectives and `--device cuda` of rank r go to cuda:LOCAL_RANK.
        torch.cuda.set_device(local_rank())
    # NCCL for CUDA tensors (DDP's gradients), gloo for CPU ones (counts, a run on train.device=cpu).
    dist.init_process_group("cpu:gloo,cuda:nccl" if use_nccl else "gloo", init_method="env://",
                            timeout=datetime.timedelta(seconds=timeout))
    atexit.register(cleanup)  # the verbs call init() once and leave the group when the process ends
    return True


def cleanup() -> None:
    """Leave the process group (if one is up)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


@contextlib.contextmanager
def session() -> Iterator[None]:
    """``with session():`` joins torchrun's group for the block and leaves it after (no-op outside torchrun)."""
    created = init()
    try:
        yield
    finally:
        if created:
            cleanup()


def rank() -> int:
    return dist.get_rank() if active() else 0


def world_size() -> int:
    return dist.get_world_size() if active() else 1


def local_rank() -> int:
    """This process's index on its node (``LOCAL_RANK``; 0 outside torchrun)."""
    return int(os.environ.get("LOCAL_RANK", "0") or 0)


def is_main() -> bool:
    """True on the rank that writes shared files (checkpoints, logs, manifests, summaries)."""
    return rank() == 0


def barrier() -> None:
    """Wait until every rank got here."""
    if active():
        dist.barrier()


def local_device(name: str | torch.device) -> str | torch.device:
    """``cuda`` (no index) means this rank's GPU, ``cuda:LOCAL_RANK``, when several processes run.

    Anything else (and everything in one process) comes back as given, string or device.
    """
    if not active() or torch.device(name).type != "cuda" or torch.device(name).index is not None:
        return name
    return torch.device("cuda", local_rank()) if isinstance(name, torch.device) else f"cuda:{local_rank()}"


def all_reduce_sum(values: Sequence[float]) -> list[float]:
    """Element-wise sum of ``values`` over the ranks (float64), on every rank."""
    if not active():
        return [float(v) for v in values]
    t = torch.tensor([float(v) for v in values], dtype=torch.float64)  # gloo: a few numbers, no GPU sync
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t.tolist()


def all_reduce_mean(values: Sequence[float]) -> list[float]:
    """Element-wise mean of ``values`` over the ranks, on every rank."""
    return [v / world_size() for v in all_reduce_sum(values)]


def all_gather_objects(obj: Any) -> list[Any]:
    """Every rank's (picklable) ``obj``, in rank order, on every rank."""
    if not active():
        return [obj]
    out: list[Any] = [None] * world_size()
    dist.all_gather_object(out, obj)
    return out


def shard(items: Sequence[T], *, rank_: int | None = None, world: int | None = None) -> Sequence[T]:
    """Rank ``rank_``'s contiguous block of ``items`` (this process's by default); see the module docstring.

    ``shard(range(10), rank_=1, world=3) == range(4, 7)``; slices keep the type (list, range, array).
    """
    r = rank() if rank_ is None else rank_
    w = world_size() if world is None else world
    if w == 1:
        return items
    n = len(items)
    base, extra = divmod(n, w)
    start = r * base + min(r, extra)
    return items[start:start + base + (r < extra)]


def fault_point(where: str, count: int) -> None:
    """Fault injection for the tests: exit at once (as if killed) when ``$HANDVIS_DIST_FAULT`` is
    ``WHERE:RANK:COUNT`` and this rank reached ``count`` there. Never set outside tests."""
    spec = os.environ.get(FAULT_ENV, "")
    if spec and spec == f"{where}:{rank()}:{count}":
        os._exit(75)
