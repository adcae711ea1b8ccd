"""Recurrent PPO for the group-gated policy: GAE and losses, the trainer loop, checkpoints, logging.

Public API:

- :func:`gatetrace.train.checkpoint.load_policy` ``(path) -> (policy, config)``: rebuild a trained
  policy from ``model.safetensors``, a checkpoint or a run folder.
- :class:`gatetrace.train.trainer.Trainer`: the loop, on any batched ``VectorEnv``.
- :func:`gatetrace.train.ppo.compute_gae`, :func:`gatetrace.train.ppo.ppo_loss`: pure math.
- :class:`~gatetrace.train.config.PPOConfig`, :class:`~gatetrace.train.config.TrainConfig`,
  :class:`~gatetrace.train.config.RunConfig` and the presets.
"""

from gatetrace.train.checkpoint import load_policy, save_model
from gatetrace.train.config import PPO_PRESETS, PPOConfig, RunConfig, TrainConfig, ppo_preset
from gatetrace.train.ppo import LossTerms, compute_gae, ppo_loss
from gatetrace.train.trainer import Trainer, UpdateStats

__all__ = [
    "PPO_PRESETS",
    "LossTerms",
    "PPOConfig",
    "RunConfig",
    "TrainConfig",
    "Trainer",
    "UpdateStats",
    "compute_gae",
    "load_policy",
    "ppo_loss",
    "ppo_preset",
    "save_model",
]
