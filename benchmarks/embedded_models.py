"""Milliseconds per hand of the embedded models on the CPU, whole model (crop tensor -> probabilities).

    python benchmarks/embedded_models.py [--threads 1] [--seconds 3] [--batch 1 8] [--models NAME_OR_FOLDER ...]

Rows: ``lite`` (the default: joint tokens + geometry + joint head) and ``synth`` (the older
GAU head on the pooled 7x7 map) in the same run, so the ratio holds on a busy machine; the
baseline is MediaPipe's landmark network alone (what any use of it costs).  The crop itself
(numpy, about 0.2 ms) is not included.  The load average is printed: on a shared 2-core
machine absolute times move by 2-5x with it, ratios much less.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

import handvis
from handvis import crop as C
from handvis.models.mediapipe_hand import load_mediapipe_hand_backbone


def ms_per_hand(fn, x: torch.Tensor, seconds: float) -> float:
    with torch.inference_mode():
        fn(x)                                   # warm-up (lazy compilation of programmes, allocations)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            fn(x)
            n += 1
    return (time.perf_counter() - t0) / (n * x.shape[0]) * 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--models", nargs="*", default=[], help="more models (names or folders) as extra rows")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    mp = load_mediapipe_hand_backbone()
    lite, synth = handvis.load_model("lite"), handvis.load_model("synth")
    rows = {"MediaPipe network alone (baseline)": lambda x: mp(lite.backbone.network_input(x), return_landmarks=True),
            "lite (default)": lite.predict_proba, "synth": synth.predict_proba}
    rows.update({str(m)[-36:]: handvis.load_model(m).predict_proba for m in args.models})
    print(f"threads {args.threads}, load average {os.getloadavg()[0]:.1f}")
    print(f"{'model':>36}  " + "  ".join(f"{'ms/hand @' + str(b):>12}  {'x baseline':>10}" for b in args.batch))
    base = {}
    for name, fn in rows.items():
        cells = []
        for b in args.batch:
            x = C.to_tensor(rng.integers(0, 255, (b, 256, 256, 3), dtype=np.uint8))
            ms = ms_per_hand(fn, x, args.seconds)
            base.setdefault(b, ms)
            cells.append(f"{ms:12.1f}  {ms / base[b]:10.2f}")
        print(f"{name:>36}  " + "  ".join(cells))


if __name__ == "__main__":
    main()
