"""What ``--dtype auto`` picks on this machine, and why: crops/s of the embedded ``lite`` model in fp32
and bf16 (fp16 on request) on the CPU, at batch 1 and 16, with one torch thread.

On a CPU without native bf16 (no AVX512-BF16, no AMX: e.g. an AMD EPYC reporting "AVX2") bf16 is
emulated and runs several times slower than fp32, so ``auto`` picks fp32 there; with them it picks
bf16. The fp32 rows are the baseline of the same run. The load average is printed, since other
processes on the machine change every number.

    python benchmarks/dtype_auto.py [--seconds 3] [--threads 1] [--dtypes fp32,bf16]
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch


def crops_per_second(net, dtype: torch.dtype, batch: int, seconds: float) -> float:
    """Forward passes of ``batch`` random 256x256 crops for about ``seconds`` (after a warm-up)."""
    net.to_dtype(dtype)
    x = torch.as_tensor(np.random.default_rng(0).integers(0, 256, (batch, 3, 256, 256), dtype=np.uint8))
    x = x.to(net.backbone_dtype)  # as the pipeline feeds it
    with torch.inference_mode():
        for _ in range(2):
            net(x)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds or n < 3:
            net(x)
            n += 1
        elapsed = time.perf_counter() - t0
    return n * batch / elapsed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="time per row (default 3)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    ap.add_argument("--dtypes", default="fp32,bf16",
                    help="precisions to time (default fp32,bf16; with fp16: fp32,bf16,fp16)")
    ap.add_argument("--batches", default="1,16", help="batch sizes (default 1,16)")
    args = ap.parse_args()

    import handvis
    from handvis.io.devices import DTYPES, auto_dtype, cpu_capability, dtype_name

    torch.set_num_threads(args.threads)
    net = handvis.load_model("lite")
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"torch {torch.__version__}; CPU capability: {cpu_capability()}; "
          f"--dtype auto picks: {dtype_name(auto_dtype('cpu'))}")
    print(f"threads {args.threads}; {os.cpu_count()} cores; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} "
          "(1, 5, 15 min) at the start")
    print()
    print("| dtype | batch | crops/s | vs fp32 |")
    print("|---|---:|---:|---:|")
    base: dict[int, float] = {}
    names = [d.strip() for d in args.dtypes.split(",") if d.strip()]
    for name in ["fp32"] + [n for n in names if n != "fp32"]:  # the fp32 baseline first, in the same run
        for batch in [int(b) for b in args.batches.split(",")]:
            rate = crops_per_second(net, DTYPES[name], batch, args.seconds)
            if name == "fp32":
                base[batch] = rate
            print(f"| {name} | {batch} | {rate:.1f} | {rate / base[batch]:.2f}x |", flush=True)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at the end")


if __name__ == "__main__":
    main()
