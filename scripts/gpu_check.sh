#!/usr/bin/env bash
# The prepared GPU check. Issue 4: paper-preset training throughput on a CUDA device, against
# sb3-contrib's RecurrentPPO on the same device and the device's own matmul floor, float32 and
# bfloat16. Issue 3 (with SURROGATE=1): the wind surrogate trained on the GPU, a wider and
# wider U-Net for more optimiser steps than a CPU affords (10800, six times the default), and
# its held-out error (each sample turned into the 0-45 degree sector, as by default;
# SURROGATE_CANONICAL=--no-canonical for the plain network).
# Needs a CUDA build of PyTorch (the CPU wheel that setup.sh pins has no CUDA).
# Usage: [SURROGATE=1] bash scripts/gpu_check.sh [OUT_DIR]    (prints the tables; minutes)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${1:-gpu_check}
mkdir -p "$OUT"
"$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else \
'no CUDA device visible to this PyTorch (torch.cuda.is_available() is False)')"
"$PY" -c "import torch; print('device:', torch.cuda.get_device_name(0), '| torch', torch.__version__)"
"$PY" benchmarks/train_throughput.py --device cuda --presets paper --precision float32,bfloat16 \
    --updates 3 --threads "${THREADS:-4}" --json "$OUT/train_throughput.json"
if [ "${SURROGATE:-0}" = 1 ]; then
    timeout "${SURROGATE_TIMEOUT_S:-300}" "$PY" -m gatetrace wind train-surrogate \
        --library src/gatetrace/data/wind_manhattan-seed0.npz --device cuda \
        --precision bfloat16 --width "${SURROGATE_WIDTH:-32}" --depth 4 --norm \
        "${SURROGATE_CANONICAL:---canonical}" --steps "${SURROGATE_STEPS:-10800}" \
        --out "$OUT/surrogate.pt" \
        --report "$OUT/surrogate.json"
fi
