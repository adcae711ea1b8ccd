"""Building the training env from the run config, and reading success from its infos.

The run config's ``env`` section is ``{"preset": name, "overrides": {field: value}, "resolved":
EnvConfig.to_dict()}``. The env is built from ``resolved``, the settings the run started with,
as rollouts and evaluations build it, so that a later change of a preset does not change the env
of a resumed run; a section without it (written before it was stored) is built from the preset
and its overrides.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["env_config", "env_section", "make_vector_env", "urban_success"]


def env_section(preset: str = "default", **overrides: Any) -> dict[str, Any]:
    """The JSON-ready ``env`` section of a run config (validated by building the EnvConfig)."""
    from gatetrace.env import env_preset

    config = env_preset(preset, **overrides)
    return {"preset": preset, "overrides": dict(overrides), "resolved": config.to_dict()}


def env_config(section: dict[str, Any]):
    """The ``EnvConfig`` that a run config's ``env`` section describes (see the module note)."""
    from gatetrace.env import EnvConfig, env_preset

    if section.get("resolved"):
        return EnvConfig.from_dict(section["resolved"])
    return env_preset(section.get("preset", "default"), **section.get("overrides", {}))


def make_vector_env(section: dict[str, Any], num_envs: int):
    """``UrbanDroneVectorEnv`` of ``num_envs`` drones with SameStep autoreset (seeded by reset)."""
    from gatetrace.env import UrbanDroneVectorEnv

    return UrbanDroneVectorEnv(num_envs, config=env_config(section), autoreset_mode="SameStep")


def urban_success(
    infos: dict[str, Any], terminated: np.ndarray, truncated: np.ndarray
) -> np.ndarray:
    """Success of the urban-drone episodes that ended: ``outcome == OUTCOME_SUCCESS``."""
    from gatetrace.env import OUTCOME_SUCCESS

    return np.asarray(infos["outcome"]) == OUTCOME_SUCCESS
