#!/usr/bin/env bash
# The prepared GPU check of issue 4: paper-preset training throughput on a CUDA device, against
# sb3-contrib's RecurrentPPO on the same device and the device's own matmul floor, float32 and
# bfloat16. Needs a CUDA build of PyTorch (the CPU wheel that setup.sh pins has no CUDA).
# Usage: bash scripts/gpu_check.sh [OUT_JSON]    (prints the table; a few minutes)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
"$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else \
'no CUDA device visible to this PyTorch (torch.cuda.is_available() is False)')"
"$PY" -c "import torch; print('device:', torch.cuda.get_device_name(0), '| torch', torch.__version__)"
"$PY" benchmarks/train_throughput.py --device cuda --presets paper --precision float32,bfloat16 \
    --updates 3 --threads "${THREADS:-4}" ${1:+--json "$1"}
