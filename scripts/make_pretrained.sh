#!/usr/bin/env bash
# Remake the small pretrained runs that `gatetrace run --budget quick` starts from:
# the three variants, cpu preset, built-in city, seed 0, trained with the project's own command:
# cloning of 100 scripted-pilot episodes first (8,000 steps), then PPO with a constant cloning
# term, no entropy bonus, a detached critic and input gains for the goal and position groups
# (docs/training.md, "Behavioural cloning"), until 95 % rolling success or STEPS; a greedy
# evaluation of 32 episodes at every metrics row.
# Resumable: rerun it after an interruption and each run continues from its newest checkpoint.
# Then the run folders' small products are copied into the package data.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${STEPS:-12000000}
# Three runs share the cores: one thread each (the trainer keeps torch and numba at --threads;
# the variables below also cover anything that runs before it).
export NUMBA_NUM_THREADS=${NUMBA_NUM_THREADS:-1} OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
work=build/pretrained
dest=src/gatetrace/data/pretrained
mkdir -p "$work"
for v in ungated constrained unconstrained; do
  if [ -f "$work/$v/model.safetensors" ]; then
    echo "$v: finished"
  elif [ -f "$work/$v/config.json" ]; then
    .venv/bin/gatetrace train --resume "$work/$v" --no-progress > "$work/$v.log" 2>&1 &
  else
    .venv/bin/gatetrace train --variant "$v" --preset cpu --seed 0 --env-preset default \
      --demos scripted --bc-pretrain-steps 8000 --ppo-set beta=0.0 --eval-episodes 32 \
      --policy-set 'input_gain={"goal": 20, "position": 10}' --policy-set detach_critic=true \
      --total-steps "$STEPS" --stop-at-rolling 0.95 --summary-freq 102400 \
      --checkpoint-interval 1024000 --no-progress --out "$work/$v" > "$work/$v.log" 2>&1 &
  fi
done
wait
for v in ungated constrained unconstrained; do
  mkdir -p "$dest/$v"
  for f in config.json metrics.csv summary.json model.safetensors model.onnx; do
    cp "$work/$v/$f" "$dest/$v/$f"
  done
done
echo "pretrained runs copied to $dest"
