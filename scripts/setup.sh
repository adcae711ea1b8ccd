#!/usr/bin/env bash
# Create .venv if missing and install gatetrace with its test extras.
# Safe to re-run: it reinstalls only when pyproject.toml changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.gatetrace-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  .venv/bin/python -m pip install --quiet --upgrade pip
  # torch first, pinned. Where pip's own indexes hold the CPU wheel (as on this project's
  # machines) that is what it installs; elsewhere PyPI's Linux wheel is the CUDA build, and
  # GATETRACE_TORCH_INDEX=https://download.pytorch.org/whl/cpu takes the CPU one instead.
  .venv/bin/python -m pip install --quiet ${GATETRACE_TORCH_INDEX:+--index-url "$GATETRACE_TORCH_INDEX"} \
    "torch==2.13.0"
  .venv/bin/python -m pip install --quiet -e ".[test]"
  echo "$want" > "$stamp"
fi
