#!/usr/bin/env bash
# Inference speed of WiLoR ViT-H + visibility head on a GPU: bf16 (and fp32 baseline at small batches).
# Usage: benchmarks/gpu.sh [extra args for benchmarks/inference.py]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
"$PY" benchmarks/inference.py --device cuda --dtypes bf16 --batches 1,2,4,8,16,32,64,128,256 --reps 5 --warmup 2 "$@"
