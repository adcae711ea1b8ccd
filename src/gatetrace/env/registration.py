"""Gymnasium registration, done when :mod:`gatetrace.env` is imported."""

from __future__ import annotations

import gymnasium as gym

__all__ = ["ENV_ID", "MO_ENV_ID", "register_envs"]

ENV_ID = "gatetrace/UrbanDrone-v1"
MO_ENV_ID = "gatetrace/UrbanDroneMO-v1"


def register_envs() -> None:
    """Register ``gatetrace/UrbanDrone-v1`` (scalar reward) and ``gatetrace/UrbanDroneMO-v1``
    (6-vector reward, MO-Gymnasium convention), each with the batched vector entry point."""
    registry = gym.envs.registration.registry
    if ENV_ID not in registry:
        gym.register(
            id=ENV_ID,
            entry_point="gatetrace.env.urban_drone:UrbanDroneEnv",
            vector_entry_point="gatetrace.env.vector:UrbanDroneVectorEnv",
        )
    if MO_ENV_ID not in registry:
        gym.register(
            id=MO_ENV_ID,
            entry_point="gatetrace.env.urban_drone:UrbanDroneEnv",
            vector_entry_point="gatetrace.env.vector:UrbanDroneVectorEnv",
            kwargs={"reward_mode": "vector"},
        )
