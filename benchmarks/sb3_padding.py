"""How many rows sb3-contrib's RecurrentPPO runs per sample in its training passes, against the
mean episode length, for a preset's PPO sizes.

sb3-contrib takes each minibatch as one slice of the (env-major) buffer, cuts it into sequences
at every episode start and env boundary (``create_sequencers``) and pads them to the longest;
gatetrace masks the resets inside whole sequences and runs one row per sample. This script
draws episode starts with geometric lengths of each mean, slices the buffer as sb3-contrib's
``RecurrentRolloutBuffer.get`` does (a random split point, then consecutive minibatches) and
counts the padded rows with sb3-contrib's own sequencer. ``benchmarks/train_throughput.py``
counts the same on the real env ("sb3 rows").

Usage: ``python benchmarks/sb3_padding.py [--preset paper] [--lengths 6,12,25,50,100,300,1000]
[--draws 3] [--seed 0]``
"""

from __future__ import annotations

import argparse

import numpy as np

from _args import count, name, parser_of, require_baseline
from gatetrace.train.config import PPO_PRESETS, ppo_preset


def padded_rows_per_sample(
    mean_length: float, n_steps: int, n_envs: int, batch: int, rng: np.random.Generator
) -> float:
    from sb3_contrib.common.recurrent.buffers import create_sequencers

    size = n_steps * n_envs
    starts = (rng.random((n_steps, n_envs)) < 1.0 / mean_length).astype(np.float32)
    starts = starts.swapaxes(0, 1).reshape(-1)  # env-major, as sb3's swap_and_flatten
    env_change = np.zeros((n_steps, n_envs), np.float32)
    env_change[0, :] = 1.0
    env_change = env_change.swapaxes(0, 1).reshape(-1)
    split = int(rng.integers(size))
    env_change[split] = 1.0  # as RecurrentRolloutBuffer.get marks its split point
    order = np.concatenate((np.arange(split, size), np.arange(split)))
    rows = 0
    for first in range(0, size, batch):
        idx = order[first : first + batch]
        _, pad, _ = create_sequencers(starts[idx], env_change[idx], "cpu")
        padded = pad(np.zeros((idx.size, 1), np.float32))
        rows += padded.shape[0] * padded.shape[1]
    return rows / size


def _lengths(text: str) -> list[float]:
    """Comma-separated mean episode lengths, each ≥ 1 step."""
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not numbers: {text!r}") from None
    bad = [v for v in values if not 1 <= v < float("inf")]
    if bad:
        raise argparse.ArgumentTypeError(f"mean lengths must be at least 1 step, got {bad[0]}")
    return values


def main(argv: list[str] | None = None) -> None:
    ap = parser_of(__doc__)
    ap.add_argument("--preset", type=name(PPO_PRESETS), default="paper")
    ap.add_argument("--lengths", type=_lengths, default="6,12,25,50,100,300,1000")
    ap.add_argument("--draws", type=count, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    require_baseline(ap, "sb3_contrib", "sb3-contrib")
    ppo = ppo_preset(args.preset)
    rng = np.random.default_rng(args.seed)
    print(
        f"{args.preset}: {ppo.num_envs} envs × {ppo.time_horizon} steps, minibatch {ppo.batch_size}"
    )
    print(f"{'mean episode length':>20} {'sb3 rows per sample':>20}")
    for length in args.lengths:
        vals = [
            padded_rows_per_sample(length, ppo.time_horizon, ppo.num_envs, ppo.batch_size, rng)
            for _ in range(args.draws)
        ]
        print(f"{length:20.0f} {np.mean(vals):20.2f}")


if __name__ == "__main__":
    main()
