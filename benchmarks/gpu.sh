#!/usr/bin/env bash
# On one GPU: (1) inference speed of WiLoR ViT-H + visibility head, bf16, batch 1-256;
# (2) the paper's recipe: feature extraction + 100 head epochs on a generated HInt-sized set
#     (25k crops), with wall time, crops/s and peak memory next to the per-crop FLOP floor.
# Usage: benchmarks/gpu.sh [extra args for benchmarks/inference.py]
#        RECIPE_ARGS="--crops 5000 --epochs 20" benchmarks/gpu.sh     (args for benchmarks/gpu_recipe.py)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
# Refuse at once where there is no GPU, rather than after minutes of work on the CPU.
"$PY" - <<'PYEOF' || exit 2
import sys
import torch
if not torch.cuda.is_available():
    sys.exit(f"benchmarks/gpu.sh: needs a CUDA GPU, and torch.cuda.is_available() is False here "
             f"(torch {torch.__version__}); nothing was measured")
print(f"benchmarks/gpu.sh on {torch.cuda.get_device_name()}, torch {torch.__version__}, CUDA {torch.version.cuda}")
PYEOF
"$PY" benchmarks/inference.py --device cuda --dtypes bf16 --batches 1,2,4,8,16,32,64,128,256 --reps 5 --warmup 2 "$@"
# shellcheck disable=SC2086  # RECIPE_ARGS is a list of words
"$PY" benchmarks/gpu_recipe.py --device cuda ${RECIPE_ARGS:-}
