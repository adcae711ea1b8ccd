"""A real learning test: recurrent PPO must learn the small city's task in minutes of CPU.

The ``small`` env preset is the urban-drone task itself (SPEC §4: 3-D flight between two
corners of a city with buildings, wind, the full reward and the hold at the target) on an easy
256 m city. The untrained policy hardly ever succeeds there (its first 200 episodes); the trained
one must reach a 90 % success rate over 100 consecutive episodes within 2.5M env steps. This seed
gets there after about 0.86M steps: about 2 minutes of CPU time on one core (4 minutes of wall
clock on a loaded 2-core machine).
Deterministic under its seed on one thread.
"""

from __future__ import annotations

import numpy as np

from gatetrace.train.envs import make_vector_env, urban_success
from gatetrace.train.run import build_run_config
from gatetrace.train.trainer import Trainer


def test_recurrent_ppo_learns_the_small_city(tmp_path) -> None:
    config = build_run_config(
        variant="unconstrained",
        preset="cpu",
        seed=0,
        total_steps=2_500_000,
        env_preset="small",
        stop_at_rolling=0.9,
        summary_freq=204_800,
        checkpoint_interval=10**9,
        threads=1,
        export_onnx=False,
    )
    env = make_vector_env(config.env, config.ppo.num_envs)
    trainer = Trainer(env, config, tmp_path / "run", success_fn=urban_success)
    summary = trainer.train()
    outcomes = np.asarray(trainer.tracker.outcomes, dtype=float)
    assert outcomes[:200].mean() < 0.05, "the untrained policy should hardly ever succeed"
    assert summary["stopped_early"], summary
    assert summary["success_rolling_rate"] >= 0.9, summary
    assert outcomes[-100:].mean() >= 0.9
