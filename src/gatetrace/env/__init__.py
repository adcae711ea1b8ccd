"""The urban-drone task: kinematics, observation, reward components, Gymnasium env, vector env.

Importing this package registers ``gatetrace/UrbanDrone-v1`` and ``gatetrace/UrbanDroneMO-v1``.
"""

from gatetrace.env.config import ENV_PRESETS, EnvConfig, env_preset
from gatetrace.env.core import OUTCOME_NAMES, REWARD_COMPONENTS, DroneBatch
from gatetrace.env.kernels import (
    OUTCOME_COLLISION,
    OUTCOME_RUNNING,
    OUTCOME_SUCCESS,
    OUTCOME_TIMEOUT,
)
from gatetrace.env.registration import ENV_ID, MO_ENV_ID, register_envs
from gatetrace.env.urban_drone import UrbanDroneEnv
from gatetrace.env.vector import UrbanDroneVectorEnv
from gatetrace.groups import URBAN_DRONE_GROUPS

register_envs()

__all__ = [
    "ENV_ID",
    "ENV_PRESETS",
    "MO_ENV_ID",
    "OUTCOME_COLLISION",
    "OUTCOME_NAMES",
    "OUTCOME_RUNNING",
    "OUTCOME_SUCCESS",
    "OUTCOME_TIMEOUT",
    "REWARD_COMPONENTS",
    "URBAN_DRONE_GROUPS",
    "DroneBatch",
    "EnvConfig",
    "UrbanDroneEnv",
    "UrbanDroneVectorEnv",
    "env_preset",
    "register_envs",
]
