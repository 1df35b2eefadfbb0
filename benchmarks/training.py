"""Training throughput: on-the-fly (crop + frozen backbone + head) vs cached features (head only).

    python benchmarks/training.py [--threads 1] [--quick] [--train-crops 256] [--batch 32]

With a frozen backbone every epoch recomputes the same features, so handvis
extracts them once (`handvis extract`) and trains the head on the cache. This
script measures both paths in the same run on the same data (generated HInt-layout
JPEGs, 640x480, one hand box each), through the trainer's own code
(`Trainer.train_epoch`, `extract_features`, `cached_batches`):

(a) on the fly: DataLoader (read JPEG, crop, 'hint' augmentation) + backbone forward
    (no grad) + head forward/backward + AdamW step, per batch;
(b) cached: a one-off extraction pass (its cost reported separately), then head
    epochs on the in-memory features.

for the shipped MediaPipe lite backbone (`mediapipe_hand`) and the random test CNN
(`tiny_cnn`), each with the paper's GAU head (hidden 256). Then an extrapolation to
the paper's setting (100 epochs of ~25k HInt crops, frozen WiLoR ViT-H, 4 augmented
copies as in configs/hint.yaml) from three MEASURED per-crop costs: the ViT-H forward
(full size, random weights, bf16 on this CPU, built on the meta device then
materialised so memory is not doubled), the head step on random (N, 1280, 16, 12)
features, and the crop/augment cost measured in (a). Extrapolated rows are marked.

CPU only, one process; `torch.set_num_threads` is set explicitly (default 1: on a
loaded shared machine, OpenMP threads that spin-wait slow these small ops down).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HANDVIS_OFFLINE", "1")

import cv2
import numpy as np
import torch

from handvis.training.config import load_config
from handvis.training.feature_cache import ExtractSettings, extract_features
from handvis.models.net import ModelConfig, build_model
from handvis.training.trainer import Batch, Trainer, _collate, cached_batches

PAPER_CROPS = 25_000      # ~ HInt TRAIN_* pairs (reference section 4: 48,196 files / 2) + merged VAL_*
PAPER_EPOCHS = 100
PAPER_COPIES = 4          # configs/hint.yaml data.augment_copies


def write_hint(root: Path, subset: str, n: int, seed: int = 0) -> None:
    """n JPEG + JSON pairs in the HInt layout: textured 640x480 images, one random box each."""
    rng = np.random.default_rng(seed)
    folder = root / subset
    folder.mkdir(parents=True)
    base_img = cv2.resize(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8), (640, 480))
    for i in range(n):
        img = np.clip(base_img.astype(np.int16) + rng.integers(-40, 40, (480, 640, 3)), 0, 255).astype(np.uint8)
        side = float(rng.uniform(80, 220))
        cx, cy = rng.uniform(side / 2, 640 - side / 2), rng.uniform(side / 2, 480 - side / 2)
        box = [cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2]
        name = f"{i:05d}_{'r' if i % 2 == 0 else 'l'}"
        cv2.imwrite(str(folder / f"{name}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        (folder / f"{name}.json").write_text(json.dumps({
            "keypoints": [[cx, cy]] * 21, "bbox": box, "existence": [1] * 21,
            "occlusion": rng.integers(0, 2, 21).tolist()}))


def experiment(root: Path, out: Path, backbone: str, batch: int, kwargs: dict):
    return load_config(None, [
        f"data.root={root}", "data.train_subsets=[TRAIN_bench_img]", "data.val_subsets=[]",
        "data.num_workers=0", "data.augment=hint", f"model.backbone={backbone}",
        f"model.backbone_kwargs={json.dumps(kwargs)}", "model.hidden_dim=256", f"train.batch_size={batch}",
        "train.cache_dtype=float16", "train.epochs=100", f"out={out}"])


def loader_batches(ds, batch: int, epoch: int):
    ds.set_epoch(epoch)
    gen = torch.Generator().manual_seed(epoch)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch, shuffle=True, generator=gen, drop_last=True,
                                         num_workers=0, collate_fn=_collate)
    return (Batch(*b) for b in loader)


def timed_epochs(trainer: Trainer, make_batches, num_batches: int, epochs: int, crops_per_epoch: int):
    """Crops/s of trainer.train_epoch: median over ``epochs`` timed epochs, after one warm-up epoch."""
    trainer.train_epoch(0, make_batches(0), num_batches)
    times = []
    for e in range(1, epochs + 1):
        t0 = time.perf_counter()
        trainer.train_epoch(e, make_batches(e), num_batches)
        times.append(time.perf_counter() - t0)
    return crops_per_epoch / statistics.median(times)


def bench_backbone(name: str, kwargs: dict, root: Path, work: Path, args) -> dict:
    from handvis.data import build_dataset

    cfg = experiment(root, work / name, name, args.batch, kwargs)
    torch.manual_seed(0)
    net = build_model(ModelConfig(backbone=name, hidden_dim=256, backbone_kwargs=kwargs))
    n_used = (args.train_crops // args.batch) * args.batch
    aug = build_dataset("hint", root, subsets=["TRAIN_bench_img"], augment="hint", seed=0)
    clean = build_dataset("hint", root, subsets=["TRAIN_bench_img"], augment="none")
    row = {"backbone": name, "feat": None}

    # The pieces of one on-the-fly step, for the breakdown (ms per crop).
    items = [aug[i] for i in range(args.batch)]
    t0 = time.perf_counter()
    items = [aug[i] for i in range(args.batch)]
    x = _collate(items)[0]
    row["crop_ms"] = 1e3 * (time.perf_counter() - t0) / args.batch
    net.features(x)
    t0 = time.perf_counter()
    feat = net.features(x)
    row["backbone_ms"] = 1e3 * (time.perf_counter() - t0) / args.batch
    row["feat"] = tuple(feat.shape[1:])

    # (a) on the fly: the trainer's step on crops (forward_outputs runs the frozen backbone without grad).
    tr = Trainer(net, cfg, work / name / "a", forward=net.forward_outputs, device=torch.device("cpu"), progress=False)
    row["onthefly_cps"] = timed_epochs(tr, lambda e: loader_batches(aug, args.batch, e), n_used // args.batch,
                                       args.epochs_a, n_used)

    # One-off extraction (the real cache writer), then (b) head epochs on the cached features.
    settings = ExtractSettings(backbone=name, weights_fingerprint="bench", dataset="bench", sample_ids_sha="bench",
                               crop={"size": 256, "expand": 1.25}, augment="none", copies=0, seed=0, dtype="float16")
    t0 = time.perf_counter()
    cache = extract_features(lambda b: net.features(b), lambda k: clean, work / name / "features", settings,
                             sample_ids=clean.sample_ids(), batch_size=args.batch, progress=False)
    row["extract_cps"] = len(clean) / (time.perf_counter() - t0)
    feats = cache.load_all()
    torch.manual_seed(0)
    net_b = build_model(ModelConfig(backbone=name, hidden_dim=256, backbone_kwargs=kwargs))
    tr_b = Trainer(net_b, cfg, work / name / "b", forward=net_b.head_outputs, device=torch.device("cpu"),
                   progress=False)
    make = lambda e: cached_batches(cache, args.batch, epoch=e, seed=0, shuffle=True, drop_last=True,  # noqa: E731
                                    features=feats)
    row["cached_cps"] = timed_epochs(tr_b, make, n_used // args.batch, args.epochs_b, n_used)
    row["head_ms"] = 1e3 / row["cached_cps"]
    return row


def vit_h_costs(args) -> dict:
    """Measured per-crop seconds of the frozen ViT-H forward (bf16) and of the paper's head step on its features."""
    from handvis.models.backbones import build_backbone

    t0 = time.perf_counter()
    with torch.device("meta"):
        vit = build_backbone("wilor", pretrained=False)
    vit = vit.to(dtype=torch.bfloat16).to_empty(device="cpu")   # one bf16 copy, never a float32 one
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for t in list(vit.parameters()) + [b for b in vit.buffers() if b.is_floating_point()]:
            t.normal_(0.0, 0.02, generator=gen)   # random weights: finite, not denormal
    vit.eval()
    build_s = time.perf_counter() - t0
    params = sum(p.numel() for p in vit.parameters())
    x = torch.randn(args.vit_batch, 3, 256, 256, generator=gen).to(torch.bfloat16)
    times = []
    with torch.inference_mode():
        vit(x)  # warm-up
        for _ in range(args.vit_runs):
            t0 = time.perf_counter()
            f = vit(x)
            times.append(time.perf_counter() - t0)
    feat_shape = tuple(f.shape[1:])
    del vit, f

    # The paper's head (GAU, hidden 256) on random ViT-H-shaped features, through the trainer (fp32 on CPU).
    from handvis.models.heads import build_head

    class HeadOnly(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.head = build_head("gau", in_channels=feat_shape[0], hidden_dim=256)
            self.dropout = torch.nn.Dropout2d(0.1)

        def forward_outputs(self, feat):
            return self.head.forward_outputs(self.dropout(feat))

    cfg = load_config(None, [f"train.batch_size={args.vit_head_batch}"])
    torch.manual_seed(0)
    head = HeadOnly()
    tr = Trainer(head, cfg, Path(tempfile.gettempdir()), forward=head.forward_outputs, device=torch.device("cpu"),
                 progress=False)
    n = args.vit_head_crops
    feats = torch.randn((n,) + feat_shape, generator=gen)
    target = (torch.rand(n, 21, generator=gen) > 0.5).float()
    ones = torch.ones(n, 21)

    def batches(e):
        order = torch.randperm(n, generator=torch.Generator().manual_seed(e))
        for i in range(0, n - args.vit_head_batch + 1, args.vit_head_batch):
            idx = order[i:i + args.vit_head_batch]
            yield Batch(feats[idx], target[idx], ones[idx], ones[idx])

    cps = timed_epochs(tr, batches, n // args.vit_head_batch, 1, (n // args.vit_head_batch) * args.vit_head_batch)
    return {"vit_s": statistics.median(times) / args.vit_batch, "vit_build_s": build_s, "vit_params": params,
            "feat": feat_shape, "head_s": 1.0 / cps}


def hours(seconds: float) -> str:
    return f"{seconds / 3600:,.1f} h"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="smaller sizes (< 1 minute)")
    p.add_argument("--train-crops", type=int, default=256)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--backbones", default="mediapipe_hand,tiny_cnn")
    args = p.parse_args(argv)
    args.epochs_a, args.epochs_b = 1, 3
    args.vit_batch, args.vit_runs, args.vit_head_batch, args.vit_head_crops = 2, 2, 64, 256
    if args.quick:
        args.train_crops, args.batch, args.epochs_b = min(args.train_crops, 64), min(args.batch, 16), 2
        args.vit_runs, args.vit_head_crops = 1, 128
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    print(f"torch {torch.__version__}, torch.get_num_threads() = {torch.get_num_threads()}, "
          f"{os.cpu_count()} CPUs visible; batch {args.batch}, {args.train_crops} training crops "
          f"(640x480 JPEGs), GAU head hidden 256, fp32 head")
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="handvis-bench-") as tmp:
        root = Path(tmp) / "hint"
        write_hint(root, "TRAIN_bench_img", args.train_crops)
        rows = []
        for name in [b for b in args.backbones.split(",") if b]:
            kwargs = {"feat_dim": 32} if name == "tiny_cnn" else {}
            rows.append(bench_backbone(name, kwargs, root, Path(tmp), args))
    print("\nMEASURED on this machine (crops/s; higher is better)")
    print("| backbone | features | crop+augment ms/crop | backbone fwd ms/crop | (a) on-the-fly step crops/s "
          "| one-off extraction crops/s | (b) cached head step crops/s | (b)/(a) per epoch |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['backbone']} | {'x'.join(map(str, r['feat']))} | {r['crop_ms']:.2f} | {r['backbone_ms']:.2f} "
              f"| {r['onthefly_cps']:,.0f} | {r['extract_cps']:,.0f} | {r['cached_cps']:,.0f} "
              f"| {r['cached_cps'] / r['onthefly_cps']:.1f}x |")
    print("\nMEASURED, full-size WiLoR ViT-H (random weights, bf16, meta -> to_empty) and the paper's head")
    v = vit_h_costs(args)
    crop_s = statistics.median([r["crop_ms"] for r in rows]) / 1e3 if rows else 0.0
    print(f"| quantity | value |\n|---|---|\n| ViT-H parameters | {v['vit_params'] / 1e6:.1f} M |"
          f"\n| ViT-H build + random init | {v['vit_build_s']:.1f} s |"
          f"\n| ViT-H forward, batch {args.vit_batch} | {v['vit_s'] * 1e3:,.0f} ms/crop |"
          f"\n| head step on {'x'.join(map(str, v['feat']))} features (batch {args.vit_head_batch}) "
          f"| {v['head_s'] * 1e3:.2f} ms/crop |"
          f"\n| crop + augment (from the table above) | {crop_s * 1e3:.2f} ms/crop |")
    n, e = PAPER_CROPS, PAPER_EPOCHS
    onthefly = n * e * (crop_s + v["vit_s"] + v["head_s"])
    print(f"\nEXTRAPOLATED to the paper's setting ({e} epochs x {n:,} crops, frozen ViT-H) from the measured "
          f"per-crop costs above, on this CPU with {torch.get_num_threads()} thread(s)")
    print("| schedule | backbone passes | total | vs on the fly |\n|---|---|---|---|")
    print(f"| on the fly: crop + ViT-H + head every epoch | {e * n:,} | {hours(onthefly)} | 1.0x |")
    for copies in (0, PAPER_COPIES):
        extract = n * (1 + copies) * (crop_s + v["vit_s"])
        total = extract + n * e * v["head_s"]
        print(f"| extract once ({1 + copies} pass{'es' if copies else ''}: clean"
              f"{f' + {copies} augmented' if copies else ''}) + {e} cached head epochs "
              f"| {n * (1 + copies):,} | {hours(total)} (extraction {hours(extract)}) | {onthefly / total:.0f}x faster |")
    print(f"\nThe ratio carries over to a GPU only roughly: there the ViT-H forward and the head step both shrink, "
          f"by different factors. Wall time of this benchmark: {time.perf_counter() - t_start:.0f} s.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
