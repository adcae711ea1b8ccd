#!/usr/bin/env bash
# Remake the small pretrained runs that `gatetrace run --budget quick` starts from:
# the three variants, cpu preset, built-in city, seed 0, trained with the project's own command
# and its `sharp` recipe (gatetrace.train.run.RECIPES; docs/training.md, "The sharpened
# recipe"): 1,000 scripted-pilot episodes cloned for 24,000 steps at a decaying learning rate,
# the action logits tripled and the demonstrations relabelled with the clone's own most likely
# actions, then PPO at a learning rate of 3e-4 (the clone's: 1e-3) with a cloning weight of 2,
# no entropy bonus, a detached critic, a hidden layer in each head and input gains for the goal
# and position groups, a greedy evaluation of 32 episodes at every metrics row, for the whole
# STEPS (the learning rate decays to zero over them; a run stopped at its first 95 % rolling
# window flies far worse than one that finishes: docs/training.md). RECIPE=cloning makes the
# previous runs.
# Resumable: rerun it after an interruption and each run continues from its newest checkpoint
# (to STEPS; STEPS at most a run's step count finishes it at that checkpoint).
# Then the run folders' small products are copied into the package data.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${STEPS:-4000000}
# One run at a time on all cores (THREADS torch and numba threads), so that each run's wall
# clock is its own (docs/training.md). VARIANTS picks the runs (e.g. one per process, side by
# side, with THREADS=1); only those are copied.
THREADS=${THREADS:-2}
VARIANTS=${VARIANTS:-ungated constrained unconstrained}
RECIPE=${RECIPE:-sharp}
work=build/pretrained
dest=src/gatetrace/data/pretrained
mkdir -p "$work"
for v in $VARIANTS; do
  if [ -f "$work/$v/model.safetensors" ]; then
    echo "$v: finished"
  elif [ -f "$work/$v/config.json" ]; then
    echo "$v: resuming"
    .venv/bin/gatetrace train --resume "$work/$v" --total-steps "$STEPS" --threads "$THREADS" \
      --no-progress >> "$work/$v.log" 2>&1
  else
    echo "$v: training"
    .venv/bin/gatetrace train --variant "$v" --preset cpu --seed 0 --env-preset default \
      --recipe "$RECIPE" --total-steps "$STEPS" --summary-freq 102400 \
      --checkpoint-interval 1024000 --threads "$THREADS" --no-progress --out "$work/$v" \
      > "$work/$v.log" 2>&1
  fi
done
for v in $VARIANTS; do
  mkdir -p "$dest/$v"
  for f in config.json metrics.csv summary.json model.safetensors model.onnx; do
    cp "$work/$v/$f" "$dest/$v/$f"
  done
done
echo "pretrained runs copied to $dest"
