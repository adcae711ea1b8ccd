"""A real learning test: recurrent PPO must solve a good part of the reach task in minutes of CPU.

A random policy succeeds in about 7 % of the toy reach episodes (``gatetrace.train.toy``, target
radius 0.25); after 160k steps the trained policy must succeed in at least 35 % of its last 500
episodes (5× the untrained rate; this seed reaches about 50 %). Deterministic under its seed.
"""

from __future__ import annotations

import numpy as np
import torch

from gatetrace.policy import policy_preset
from gatetrace.train.config import PPOConfig, RunConfig, TrainConfig
from gatetrace.train.toy import TOY_GROUPS, ReachVectorEnv
from gatetrace.train.trainer import Trainer

torch.set_num_threads(1)


def test_recurrent_ppo_learns_the_reach_task(tmp_path) -> None:
    ppo = PPOConfig(
        buffer_size=2048, batch_size=256, time_horizon=32, sequence_length=16,
        learning_rate=3e-3, beta=1e-3, value_clip=False,
    )  # fmt: skip
    train = TrainConfig(
        total_steps=160_000, seed=0, summary_freq=8192, checkpoint_interval=10**9,
        stop_at_rolling=0.6, export_onnx=False,
    )  # fmt: skip
    config = RunConfig(policy_preset("cpu", groups=TOY_GROUPS), ppo, train)
    env = ReachVectorEnv(ppo.num_envs, radius=0.25)
    # the untrained policy's success rate, for comparison
    baseline = Trainer(env, config, tmp_path / "untrained")
    baseline._start_segment()
    for _ in range(4):
        baseline.collect()
    untrained = baseline.tracker.cumulative_rate()
    trainer = Trainer(env, config, tmp_path / "run")
    summary = trainer.train()
    recent = float(np.mean(trainer.tracker.outcomes[-500:]))
    assert untrained < 0.15
    assert recent >= 0.35, (recent, summary)
    assert recent > 3 * untrained
