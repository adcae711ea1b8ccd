"""The wind interface the environment talks to.

The environment owns N drones, each in its own episode with its own clock. A wind model keeps,
per drone, the state of that episode's global-wind schedule (and gusts, if any), and answers
batched queries: the local wind at N positions and episode times, and the strong-wind zone
each position is in or near. Every array is batched over drones; nothing loops in Python over
drones. Outputs are written into caller-owned arrays so that the hot path allocates nothing.

Implementations: :class:`gatetrace.wind.uniform.UniformWind` (a global wind with a schedule,
no buildings) and the building-shaped field wind of :mod:`gatetrace.wind` (issue: 3-D flow
field library), both behind this same interface.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

__all__ = ["WindModel"]


class WindModel(ABC):
    """Batched local wind for N drones.

    Attributes:
        max_speed: an upper bound on |local wind| in m/s, used to normalise the observation.
        num_envs: N, the number of drones whose schedules this model holds.
        max_zones: upper bound on the number of distinct strong-wind zone ids (≤ 64, so that
            the environment can keep per-drone zone memories as 64-bit masks).
    """

    max_speed: float
    num_envs: int
    max_zones: int = 64

    @abstractmethod
    def reset(self, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        """Start new episodes for the drones ``env_ids`` (int array): draw their schedules.

        All randomness comes from ``rng``, so the same seed gives the same wind.
        """

    @abstractmethod
    def sample(
        self,
        pos: np.ndarray,
        t: np.ndarray,
        out_wind: np.ndarray,
        out_global: np.ndarray,
        out_zone: np.ndarray,
        out_closeness: np.ndarray,
        out_near: np.ndarray,
    ) -> None:
        """Fill the outputs for drone i at position ``pos[i]`` and episode time ``t[i]``.

        Args:
            pos: ``[N, 3]`` float64 positions in metres (x east, y north, z up).
            t: ``[N]`` float64 seconds since each drone's episode start.
            out_wind: ``[N, 3]`` float64, local wind velocity in m/s (zero inside buildings).
            out_global: ``[N, 3]`` float64, the global (free-stream reference) wind in m/s.
            out_zone: ``[N]`` int64, id of the strong-wind zone the drone is inside, −1 if none.
            out_closeness: ``[N]`` float64 in [0, 1]: how deep inside that zone (1 at its
                centre, 0 at its edge or outside); the detour penalty scales with it.
            out_near: ``[N]`` int64, id of a strong-wind zone whose edge is within the
                approach margin of the drone (inside counts as near), −1 if none.
        """
