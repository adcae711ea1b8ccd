"""A tiny batched reach task for testing the trainer on any machine, with no city or wind field.

Each of N point drones starts in the cube [−0.8, 0.8]³ and must reach a random target within
``radius`` while a constant per-episode drift pushes it. Actions are MultiDiscrete([3, 3, 3])
(−1, 0, +1 per axis) like the urban drone. It is a real (if easy) control task: a random policy
succeeds in about 3 % of episodes (2.7 % and 2.6 % of 10,000 first episodes under two seeds;
tests/test_trace_env_rollout.py checks it), a good one in nearly all.

Observation (10-D), grouped as ``goal`` (3), ``kinematics`` (3), ``wind`` (3), ``clock`` (1):
target − position (/2), last displacement (/ max step), drift (/ max drift), time fraction.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from gatetrace.groups import GroupSpec

__all__ = ["TOY_GROUPS", "ReachVectorEnv"]

TOY_GROUPS = GroupSpec.from_sizes(("goal", "kinematics", "wind", "clock"), (3, 3, 3, 1))


class ReachVectorEnv(gym.vector.VectorEnv):
    """N independent reach tasks stepped together with array operations (SAME_STEP autoreset).

    Infos: ``is_success [N]`` and ``final_obs [N, 10]`` (the last observation of episodes that
    ended this step, zeros elsewhere).
    """

    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
    groups = TOY_GROUPS

    def __init__(
        self,
        num_envs: int,
        max_steps: int = 40,
        speed: float = 0.1,
        max_drift: float = 0.03,
        radius: float = 0.15,
    ) -> None:
        self.num_envs = num_envs
        self.max_steps, self.speed, self.max_drift, self.radius = (
            max_steps,
            speed,
            max_drift,
            radius,
        )
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (10,), np.float32)
        self.single_action_space = gym.spaces.MultiDiscrete([3, 3, 3])
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self.pos = np.zeros((num_envs, 3))
        self.target = np.zeros((num_envs, 3))
        self.drift = np.zeros((num_envs, 3))
        self.vel = np.zeros((num_envs, 3))
        self.t = np.zeros(num_envs, dtype=np.int64)
        self.rng = np.random.default_rng()

    def _spawn(self, idx: np.ndarray) -> None:
        n = idx.size
        self.pos[idx] = self.rng.uniform(-0.8, 0.8, (n, 3))
        self.target[idx] = self.rng.uniform(-0.8, 0.8, (n, 3))
        self.drift[idx] = self.rng.uniform(-self.max_drift, self.max_drift, (n, 3))
        self.vel[idx] = 0.0
        self.t[idx] = 0

    def _obs(self) -> np.ndarray:
        out = np.empty((self.num_envs, 10), dtype=np.float32)
        out[:, 0:3] = (self.target - self.pos) / 2.0
        out[:, 3:6] = self.vel / (self.speed + self.max_drift)
        out[:, 6:9] = self.drift / self.max_drift
        out[:, 9] = self.t / self.max_steps
        return out

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._spawn(np.arange(self.num_envs))
        return self._obs(), {}

    def step(self, actions: np.ndarray):
        a = np.asarray(actions, dtype=np.float64) - 1.0
        before = np.linalg.norm(self.target - self.pos, axis=1)
        self.vel = self.speed * a + self.drift
        self.pos = self.pos + self.vel
        self.t += 1
        dist = np.linalg.norm(self.target - self.pos, axis=1)
        success = dist < self.radius
        crash = np.abs(self.pos).max(axis=1) > 1.0
        terminated = success | crash
        truncated = (self.t >= self.max_steps) & ~terminated
        reward = 10.0 * (before - dist) - 0.01 + 5.0 * success - 5.0 * crash
        done = terminated | truncated
        final_obs = np.zeros((self.num_envs, 10), dtype=np.float32)
        if done.any():
            idx = np.nonzero(done)[0]
            final_obs[idx] = self._obs()[idx]
            self._spawn(idx)
        infos = {"is_success": success, "final_obs": final_obs}
        return self._obs(), reward.astype(np.float32), terminated, truncated, infos
