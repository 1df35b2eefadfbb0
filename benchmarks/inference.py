"""Inference speed and memory of the full-size WiLoR ViT-H + visibility head.

Prints crops/s and peak memory for handvis's forward (SDPA attention, fp32
and bf16) against the plain reference-style computation (explicit softmax
attention, fp32, as in the published WiLoR/HaMeR code), measured in the same
run on the same weights.

The model is built on the ``meta`` device and materialised once with
``to_empty`` (or loaded with ``assign=True`` from ``--backbone-weights``), so
the 630M parameters are never held twice. Without weight files the weights
are random: speed does not depend on their values.

    python benchmarks/inference.py                 # CPU, batch 1 and 8
    python benchmarks/inference.py --quick
    python benchmarks/inference.py --device cuda --dtypes bf16 --batches 1,8,32,128,256 --no-baseline
"""
from __future__ import annotations

import argparse
import os
import threading
import time

import torch

from handvis.models.net import ModelConfig, build_model


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class PeakRSS:
    """Samples the resident set size in a thread; ``peak`` after the block."""

    def __init__(self, every: float = 0.005):
        self.every, self.peak, self._stop = every, 0, threading.Event()

    def __enter__(self):
        self.peak = _rss_bytes()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(self.every)

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, _rss_bytes())


def build_full_net(device: str, backbone_weights: str | None, head: str | None):
    cfg = ModelConfig("wilor", dropout=0.0)
    with torch.device("meta"):
        net = build_model(cfg, pretrained=False)
    if backbone_weights:
        from handvis.models.backbones.hand_vit import load_wilor_vit

        net.backbone.to_empty(device="cpu")   # buffers/params are replaced by assign=True below
        load_wilor_vit(net.backbone.encoder, backbone_weights, assign=True)
        net.head.to_empty(device="cpu")
        net.head.apply(_reset)
    else:
        net.to_empty(device="cpu")
        with torch.no_grad():
            for name, p in net.named_parameters():
                if name.endswith(("norm1.weight", "norm2.weight", "last_norm.weight", "norm.weight")):
                    p.fill_(1.0)
                elif p.ndim == 1:
                    p.zero_()
                else:
                    p.normal_(0, 0.02)
            for b in net.buffers():
                b.normal_()
    if head:
        from handvis.io.weights import load_strict, read_hvd_checkpoint

        load_strict(net.head, read_hvd_checkpoint(head).head_state, path=head, what="the head")
    return net.to(device).eval()


def _reset(m):
    if hasattr(m, "reset_parameters"):
        m.reset_parameters()


def _sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_round_robin(net, x, impls: list[str], reps: int, warmup: int, device: str):
    """Per attention path: (best, median) seconds per batch and the peak memory.

    The paths take turns, one batch each, so that load from other processes on
    a shared machine hits them alike.
    """
    enc = net.backbone.encoder
    times: dict[str, list[float]] = {i: [] for i in impls}
    peaks: dict[str, int] = {i: 0 for i in impls}
    with torch.inference_mode():
        for r in range(warmup + reps):
            for impl in impls:
                enc.set_attention(impl)
                if device.startswith("cuda"):
                    torch.cuda.reset_peak_memory_stats()
                with PeakRSS() as mem:
                    _sync(device)
                    t0 = time.perf_counter()
                    net(x)
                    _sync(device)
                    dt = time.perf_counter() - t0
                peak = torch.cuda.max_memory_allocated() if device.startswith("cuda") else mem.peak
                peaks[impl] = max(peaks[impl], peak)
                if r >= warmup:
                    times[impl].append(dt)
    out = {}
    for impl, t in times.items():
        t.sort()
        out[impl] = (t[0], t[len(t) // 2], peaks[impl])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--batches", default="1,8", help="comma-separated batch sizes")
    ap.add_argument("--dtypes", default="fp32,bf16", help="comma-separated: fp32, bf16")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="one timed rep after one warm-up")
    ap.add_argument("--no-baseline", action="store_true", help="skip the explicit-softmax fp32 baseline")
    ap.add_argument("--backbone-weights", default=None, help="wilor_final.ckpt (optional; random otherwise)")
    ap.add_argument("--head", default=None, help="best.pt (optional)")
    args = ap.parse_args(argv)
    if args.quick:
        args.reps, args.warmup = 1, 1
    batches = [int(b) for b in args.batches.split(",")]
    dtypes = [d.strip() for d in args.dtypes.split(",")]

    rss0 = _rss_bytes()
    with PeakRSS() as build_mem:
        net = build_full_net(args.device, args.backbone_weights, args.head)
    n_params = sum(p.numel() for p in net.parameters())
    where = torch.cuda.get_device_name() if args.device.startswith("cuda") else \
        f"CPU, {torch.get_num_threads()} threads"
    print(f"WiLoR ViT-H + GAU head, {n_params:,} parameters; {where}; torch {torch.__version__}")
    print(f"build: peak RSS {build_mem.peak / 2**30:.2f} GiB (process before build {rss0 / 2**30:.2f} GiB; "
          f"fp32 weights are {n_params * 4 / 2**30:.2f} GiB)")

    rows = []
    base = {}
    for dt in dtypes:
        if dt == "bf16":
            net.to_dtype(torch.bfloat16)   # in place: no second copy (fp32 rows run first)
        elif dt != "fp32":
            raise SystemExit(f"unknown dtype {dt!r}")
        impls = (["math"] if (dt == "fp32" and not args.no_baseline) else []) + ["sdpa"]
        for b in batches:
            x = torch.randn(b, 3, 256, 256, device=args.device)
            res = time_round_robin(net, x, impls, args.reps, args.warmup, args.device)
            for impl in impls:
                best, med, peak = res[impl]
                label = "reference-style (explicit softmax)" if impl == "math" else "handvis (SDPA)"
                if impl == "math":
                    base[b] = b / best
                rows.append((label, dt, b, best, med, b / best, peak))
                print(f"  .. {label} {dt} batch {b}: {b / best:.2f} crops/s", flush=True)

    mem_name = "peak GPU alloc" if args.device.startswith("cuda") else "peak RSS"
    print()
    print(f"| path | dtype | batch | best s/batch | median s/batch | crops/s (best) | vs baseline | {mem_name} GiB |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for label, dt, b, best, med, cps, peak in rows:
        rel = f"{cps / base[b]:.2f}x" if b in base else "-"
        print(f"| {label} | {dt} | {b} | {best:.3f} | {med:.3f} | {cps:.2f} | {rel} | {peak / 2**30:.2f} |")
    print(f"\n{args.reps} timed rep(s) after {args.warmup} warm-up; fp32 paths take turns batch by batch; "
          "baseline = explicit softmax, fp32, same run")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
