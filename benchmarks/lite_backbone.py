"""Crops/s and peak memory of the MediaPipe hand backbone in PyTorch vs the TFLite original.

    python benchmarks/lite_backbone.py [--threads 2] [--seconds 3] [--tflite PATH]

Each backend runs in its own child process, so its peak RSS is its own (it includes the
framework import: torch alone is a few hundred MB).  Baseline: the TFLite interpreter with
its default XNNPACK delegate (needs `ai-edge-litert` and hand_landmark_full.tflite, from
--tflite, $HANDVIS_MEDIAPIPE_TFLITE or an installed mediapipe==0.10.14); skipped if absent.
The torch rows time the backbone only (the 7x7 map), TFLite runs its whole graph (the
heads add < 0.1% of the work).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

BACKENDS = ("tflite-xnnpack", "torch-fp32", "torch-bf16", "torch-fp32-nchw")


def find_tflite(arg: str | None) -> Path | None:
    for cand in (arg, os.environ.get("HANDVIS_MEDIAPIPE_TFLITE")):
        if cand:
            return Path(cand)
    spec = importlib.util.find_spec("mediapipe")
    if spec and spec.submodule_search_locations:
        p = Path(list(spec.submodule_search_locations)[0]) / "modules/hand_landmark/hand_landmark_full.tflite"
        if p.is_file():
            return p
    return None


def timed(fn, seconds: float) -> tuple[float, int]:
    """Median seconds per call over ~`seconds` of calls, after 3 warm-up calls."""
    for _ in range(3):
        fn()
    times = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end or len(times) < 5:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2], len(times)


def bench_one(backend: str, batch: int, threads: int, seconds: float, tflite: str | None) -> dict:
    import numpy as np

    x = np.random.default_rng(0).random((batch, 224, 224, 3), dtype=np.float32)
    if backend == "tflite-xnnpack":
        from ai_edge_litert.interpreter import Interpreter

        interp = Interpreter(model_path=tflite, num_threads=threads)
        idx = interp.get_input_details()[0]["index"]
        interp.resize_tensor_input(idx, [batch, 224, 224, 3])
        interp.allocate_tensors()

        def fn():
            interp.set_tensor(idx, x)
            interp.invoke()
    else:
        import torch

        from handvis.models.mediapipe_hand import load_mediapipe_hand_backbone

        torch.set_num_threads(threads)
        dtype = torch.bfloat16 if backend == "torch-bf16" else torch.float32
        model = load_mediapipe_hand_backbone(dtype=dtype)
        xt = torch.from_numpy(x).permute(0, 3, 1, 2).contiguous().to(dtype)
        if backend.endswith("nchw"):  # the plain layout, to show what channels_last buys
            model.channels_last = False
            model = model.to(memory_format=torch.contiguous_format)

        def fn():
            with torch.inference_mode():
                model(xt)
    sec, n = timed(fn, seconds)
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"backend": backend, "batch": batch, "ms_per_call": sec * 1e3, "crops_per_s": batch / sec,
            "calls": n, "peak_rss_mb": rss_mb}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seconds", type=float, default=3.0, help="timing per (backend, batch)")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 16])
    p.add_argument("--rounds", type=int, default=2,
                   help="repeat every measurement, keep the fastest (the CPU may be shared)")
    p.add_argument("--tflite")
    p.add_argument("--child", nargs=2, metavar=("BACKEND", "BATCH"), help=argparse.SUPPRESS)
    args = p.parse_args()

    if args.child:
        row = bench_one(args.child[0], int(args.child[1]), args.threads, args.seconds, args.tflite)
        print(json.dumps(row))
        return 0

    tflite = find_tflite(args.tflite)
    have_tflite = tflite is not None and tflite.is_file() and importlib.util.find_spec("ai_edge_litert") is not None
    best: dict[tuple[str, int], dict] = {}
    load_before = os.getloadavg()[0]
    for _ in range(args.rounds):  # rounds interleave the backends, so a burst of load hits all alike
        for backend, batch in [(b, n) for b in BACKENDS for n in args.batches]:
            if backend.startswith("tflite") and not have_tflite:
                continue
            cmd = [sys.executable, __file__, "--child", backend, str(batch), "--threads", str(args.threads),
                   "--seconds", str(args.seconds)] + (["--tflite", str(tflite)] if have_tflite else [])
            out = subprocess.run(cmd, capture_output=True, text=True)
            if out.returncode != 0:
                print(f"# {backend} batch {batch} failed:\n{out.stderr[-2000:]}", file=sys.stderr)
                continue
            row = json.loads(out.stdout.strip().splitlines()[-1])
            key = (backend, batch)
            if key not in best or row["crops_per_s"] > best[key]["crops_per_s"]:
                best[key] = row
    if not have_tflite:
        print("# tflite-xnnpack baseline skipped (needs ai-edge-litert and hand_landmark_full.tflite)", file=sys.stderr)
    rows = [best[k] for k in sorted(best, key=lambda k: (BACKENDS.index(k[0]), k[1]))]

    base = {r["batch"]: r["crops_per_s"] for r in rows if r["backend"] == "tflite-xnnpack"}
    print(f"threads={args.threads}  cpu={os.cpu_count()} cores  load average {load_before:.1f} -> "
          f"{os.getloadavg()[0]:.1f}  best of {args.rounds} rounds  input 224x224, output (B,1152,7,7)")
    print(f"{'backend':26s} {'batch':>5s} {'ms/call':>9s} {'crops/s':>9s} {'vs tflite':>9s} {'peak RSS MB':>12s}")
    for r in rows:
        rel = f"{r['crops_per_s'] / base[r['batch']]:.2f}x" if r["batch"] in base else "-"
        print(f"{r['backend']:26s} {r['batch']:5d} {r['ms_per_call']:9.1f} {r['crops_per_s']:9.1f} {rel:>9s} "
              f"{r['peak_rss_mb']:12.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
