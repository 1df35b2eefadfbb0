"""The paper's training recipe on one GPU: extract frozen WiLoR ViT-H features (bf16), then 100 head epochs.

    benchmarks/gpu.sh                                     # the inference sweep, then this
    python benchmarks/gpu_recipe.py --device cuda         # 25,000 generated HInt-layout crops
    python benchmarks/gpu_recipe.py --device cpu --backbone tiny_cnn --crops 32 --epochs 2 --batch 8 --workers 0

Steps, each timed (wall clock, CUDA synchronised) with its peak memory:

1. generate a HInt-sized set in the HInt on-disk layout (``benchmarks/training.py``'s
   ``write_hint``: 640x480 JPEGs, one hand box each; written in parallel, reused when
   ``--work`` already holds it; not part of the recipe's time);
2. extraction: handvis's cache writer (``features.extract_features``: JPEG decode, crop,
   backbone forward at ``--dtype``, sharded bfloat16 cache on disk);
3. ``--epochs`` head epochs (``Trainer.train_epoch`` on ``cached_batches``, batch 256, AdamW,
   fp16 autocast on GPU) on the cache, its features held on the device.

Validation and checkpoints are left out (they add seconds, not minutes). Next to the measured
crops/s it prints the per-crop FLOP floor: the backbone's FLOPs per crop, counted by
``torch.utils.flop_counter`` on the meta device, and the crops/s they allow at the device's
dense bf16 peak (``--peak-tflops``; known for H100/H200/A100). Goals (issue 15): the whole recipe
in at most 3 minutes on one H100, inference at least 2,000 crops/s.

Without weight files (``--backbone-weights``) the ViT-H weights are random: speed does not
depend on their values. Needs a CUDA GPU unless ``--device cpu`` (a smoke run for the tests).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HANDVIS_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

# Dense bf16 tensor-core peaks (TFLOP/s, no sparsity) from the vendor's data sheets.
PEAK_BF16_TFLOPS = {"H100 PCIe": 756.0, "H100": 989.4, "H200": 989.4, "A100": 312.0}


def peak_tflops(device_name: str) -> float | None:
    for key, value in PEAK_BF16_TFLOPS.items():  # "H100 PCIe" before "H100"
        if all(part in device_name for part in key.split()):
            return value
    return None


def flops_per_crop(backbone: str, kwargs: dict) -> float:
    """Forward FLOPs of the backbone for one 256x256 crop (counted on the meta device: nothing is computed)."""
    from torch.utils.flop_counter import FlopCounterMode

    from handvis.models.net import ModelConfig, build_model

    with torch.device("meta"):
        net = build_model(ModelConfig(backbone, dropout=0.0, backbone_kwargs=kwargs), pretrained=False)
        with FlopCounterMode(display=False) as counter:
            net.features(torch.empty(1, 3, 256, 256))
    return float(counter.get_total_flops())


def _write_part(job: tuple[str, str, int, int]) -> None:
    from training import write_hint

    root, subset, n, seed = job
    write_hint(Path(root), subset, n, seed)


def generate(root: Path, crops: int, workers: int) -> list[str]:
    """``crops`` HInt-layout samples in ``workers`` subsets written in parallel; complete subsets are reused."""
    parts = max(1, min(workers, crops))
    sizes = [crops // parts + (k < crops % parts) for k in range(parts)]
    subsets = [f"TRAIN_bench{k:02d}_img" for k in range(parts)]
    jobs = []
    for k, (subset, n) in enumerate(zip(subsets, sizes)):
        if len(list((root / subset).glob("*.json"))) != n:
            shutil.rmtree(root / subset, ignore_errors=True)
            jobs.append((str(root), subset, n, k))
    if len(jobs) > 1:
        with multiprocessing.get_context("spawn").Pool(len(jobs)) as pool:
            pool.map(_write_part, jobs)
    else:
        for job in jobs:
            _write_part(job)
    return subsets


def build_net(args, kwargs: dict):
    from handvis.models.net import ModelConfig, build_model

    if args.backbone == "wilor":
        from inference import build_full_net  # meta-device build: the 630M parameters are never held twice

        net = build_full_net(args.device, args.backbone_weights, None)
    else:
        torch.manual_seed(0)
        net = build_model(ModelConfig(args.backbone, hidden_dim=256, backbone_kwargs=kwargs)).to(args.device)
    net.to_dtype({"bf16": torch.bfloat16, "fp32": None}[args.dtype])
    return net.eval()


class Phase:
    """Wall time (CUDA synchronised) and peak memory (GPU allocations, or host RSS) of a block."""

    def __init__(self, device: str):
        from inference import PeakRSS

        self.cuda = device.startswith("cuda")
        self.rss = PeakRSS()

    def __enter__(self):
        if self.cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        self.rss.__enter__()
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        if self.cuda:
            torch.cuda.synchronize()
        self.seconds = time.perf_counter() - self.t0
        self.rss.__exit__(*exc)
        self.peak_gib = (torch.cuda.max_memory_allocated() if self.cuda else self.rss.peak) / 2**30


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--backbone", default="wilor")
    ap.add_argument("--backbone-kwargs", default="{}", help="JSON, e.g. '{\"feat_dim\": 32}' for tiny_cnn")
    ap.add_argument("--backbone-weights", default=None, help="wilor_final.ckpt (optional; random weights otherwise)")
    ap.add_argument("--dtype", choices=("bf16", "fp32"), default="bf16", help="backbone precision")
    ap.add_argument("--crops", type=int, default=25_000, help="generated samples (HInt: about 25,000)")
    ap.add_argument("--copies", type=int, default=0, help="augmented copies in the cache (configs/hint.yaml: 4)")
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--batch", type=int, default=256, help="head training batch (the paper's)")
    ap.add_argument("--extract-batch", type=int, default=256)
    ap.add_argument("--workers", type=int, default=min(16, os.cpu_count() or 1), help="data-loading processes")
    ap.add_argument("--work", default=None, help="folder for the data and the cache (default: a temp folder)")
    ap.add_argument("--peak-tflops", type=float, default=None, help="dense bf16 peak (default: from the GPU's name)")
    args = ap.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"gpu_recipe: --device {args.device} needs a CUDA GPU, and torch.cuda.is_available() is False "
              f"here (torch {torch.__version__}); nothing was measured", file=sys.stderr)
        return 2
    kwargs = json.loads(args.backbone_kwargs)
    with tempfile.TemporaryDirectory() as tmp:
        return run(args, kwargs, Path(args.work) if args.work else Path(tmp))


def run(args, kwargs: dict, work: Path) -> int:
    from handvis.training.config import load_config
    from handvis.data import build_dataset
    from handvis.training.feature_cache import ExtractSettings, extract_features
    from handvis.training.trainer import Trainer, cached_batches

    cuda = args.device.startswith("cuda")
    device_name = torch.cuda.get_device_name() if cuda else f"CPU ({torch.get_num_threads()} threads)"
    peak = args.peak_tflops if args.peak_tflops is not None else (peak_tflops(device_name) if cuda else None)
    flops = flops_per_crop(args.backbone, kwargs)
    floor = peak * 1e12 / flops if peak else None
    print(f"{device_name}; torch {torch.__version__}; backbone {args.backbone} at {args.dtype}: "
          f"{flops / 1e9:.4g} GFLOP per crop -> FLOP floor "
          + (f"{floor:,.0f} crops/s at {peak:g} TFLOP/s" if floor else "n/a (no --peak-tflops)"))

    t0 = time.perf_counter()
    subsets = generate(work / "hint", args.crops, args.workers)
    generated_s = time.perf_counter() - t0
    net = build_net(args, kwargs)
    clean = build_dataset("hint", work / "hint", subsets=subsets, augment="none")

    def dataset_for_copy(k: int):
        return clean if k == 0 else build_dataset("hint", work / "hint", subsets=subsets, augment="hint", seed=0,
                                                  copy=k)

    settings = ExtractSettings(backbone=args.backbone, weights_fingerprint="bench", dataset=f"bench:{args.crops}",
                               sample_ids_sha="bench", crop={"size": 256, "expand": 1.25},
                               augment="hint" if args.copies else "none",
                               copies=args.copies, seed=0, dtype="bfloat16")
    cache_dir = work / f"cache_{time.time_ns()}"   # always a fresh extraction
    with Phase(args.device) as extract:
        cache = extract_features(lambda x: net.features(x), dataset_for_copy, cache_dir, settings,
                                 sample_ids=clean.sample_ids(), batch_size=args.extract_batch,
                                 num_workers=args.workers, device=args.device, progress=False)
    rows = len(cache)

    cfg = load_config(None, [f"model.backbone={args.backbone}", "model.hidden_dim=256",
                             f"train.batch_size={args.batch}", f"train.epochs={args.epochs}", f"out={work / 'run'}"])
    trainer = Trainer(net, cfg, work / "run", forward=net.head_outputs, device=torch.device(args.device),
                      progress=False)
    with Phase(args.device) as head:
        # The cache's features on the device (bf16), so head epochs do not wait for the host.
        feats = torch.empty((rows,) + cache.feature_shape, dtype=torch.bfloat16, device=args.device)
        for i in range(0, rows, 1024):  # 1 GB of float32 at a time for ViT-H features
            feats[i:i + 1024] = cache.features(np.arange(i, min(i + 1024, rows))).to(args.device, torch.bfloat16)
        num_batches = max(args.crops // args.batch, 1)
        for epoch in range(args.epochs):
            trainer._set_lr(epoch)
            loss = trainer.train_epoch(epoch, cached_batches(cache, args.batch, epoch=epoch, seed=0, shuffle=True,
                                                             drop_last=True, features=feats), num_batches)
    head_crops = num_batches * min(args.batch, args.crops) * args.epochs
    total = extract.seconds + head.seconds
    result = {"device": device_name, "backbone": args.backbone, "dtype": args.dtype, "crops": args.crops,
              "cache_rows": rows, "extract_s": extract.seconds, "extract_crops_per_s": rows / extract.seconds,
              "extract_peak_gib": extract.peak_gib, "head_epochs": args.epochs, "head_s": head.seconds,
              "head_crops_per_s": head_crops / head.seconds, "head_peak_gib": head.peak_gib,
              "recipe_s": total, "final_train_loss": loss, "gflop_per_crop": flops / 1e9,
              "flop_floor_crops_per_s": floor, "generate_s": generated_s}
    mem = "peak GPU alloc" if cuda else "peak RSS"
    print(f"\n| phase | wall s | crops/s | {mem} GiB | goal |")
    print("|---|---:|---:|---:|---|")
    print(f"| generate {args.crops} HInt-layout samples (not in the recipe) | {generated_s:.1f} | - | - | - |")
    print(f"| extract {rows} crops, {args.backbone} {args.dtype} | {extract.seconds:.1f} | "
          f"{rows / extract.seconds:,.0f} | {extract.peak_gib:.2f} | >= 2,000 crops/s"
          + (f" (floor {floor:,.0f})" if floor else "") + " |")
    print(f"| {args.epochs} head epochs, batch {args.batch} | {head.seconds:.1f} | {head_crops / head.seconds:,.0f} | "
          f"{head.peak_gib:.2f} | - |")
    print(f"| recipe (extract + head) | {total:.1f} | - | - | <= 180 s on one H100 |")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
