"""The group-gated encoder as a Stable-Baselines3 features extractor.

Features: group encoders and gate (eq. 3–13), the gated-embedding branch and the raw branch
(eq. 15–17) and their fusion (eq. 18–19): ``obs [B, D]`` → ``[B, fusion_width]``. SB3's own
policy and value MLPs (``net_arch``) follow; the LSTM and the deep stack are left to the SB3
algorithm (e.g. sb3-contrib's RecurrentPPO adds its LSTM after this extractor).
"""

from __future__ import annotations

import gymnasium as gym
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from gatetrace.errors import GatetraceError
from gatetrace.policy.config import PolicyConfig, policy_preset
from gatetrace.policy.network import _FrontMixin, check_observation

__all__ = ["GroupGatedExtractor"]


class GroupGatedExtractor(_FrontMixin, BaseFeaturesExtractor):
    """SB3 ``BaseFeaturesExtractor`` with one encoder and one gate per observation group.

    Args:
        observation_space: a flat Box whose length equals the grouping's ``obs_dim``.
        config: widths, grouping and gate variant (default: the ``cpu`` preset).

    After each forward, ``last_gates``, ``last_shares`` and ``last_weights`` (``[B, K]``) hold
    the gates of that batch (detached), for recording priority traces with SB3 models.
    """

    def __init__(self, observation_space: gym.spaces.Box, config: PolicyConfig | None = None):
        config = config or policy_preset("cpu")
        if observation_space.shape != (config.obs_dim,):
            raise GatetraceError(
                f"observation space {observation_space.shape} does not match the grouping's "
                f"{config.obs_dim} entries"
            )
        super().__init__(observation_space, features_dim=config.fusion_width)
        self.config = config
        self._init_front(config)  # the same front as GroupGatedPolicy's, input gain included
        self.last_gates: torch.Tensor | None = None
        self.last_shares: torch.Tensor | None = None
        self.last_weights: torch.Tensor | None = None

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        check_observation(observations, self.config.obs_dim)
        fused, gates, shares, weights = self._front(observations.float())
        self.last_gates, self.last_shares, self.last_weights = (
            gates.detach(),
            shares.detach(),
            weights.detach(),
        )
        return fused
