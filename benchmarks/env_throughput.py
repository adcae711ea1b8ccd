"""Env throughput: the single env through the Gymnasium API and the batched vector env.

Usage::

    python benchmarks/env_throughput.py [--config default|small] [--seconds 3]
        [--sizes 1,64,1024,4096,16384] [--threads 1] [--policies random,hold]

One row per (policy, N): env-steps per second, episode ends per second and the ratio to the
single env (``gymnasium.make``, stepped in a Python loop: the baseline) under the same policy.
Only ``step`` calls are timed (the policy's own cost is excluded). Every step includes the wind
lookup, the collision check along the path, the clearance lookup, rewards, observations, the
info arrays and autoresets (SameStep, as the trainer uses it).

Policies: ``random`` (uniform actions: most episodes end in a collision within a few steps, so
it is reset-heavy, the worst case) and ``hold`` (station keeping at the start with wind
compensation: episodes run to the time limit, the step cost without resets). ``--threads`` is
the vector env's ``num_threads`` (0: all numba threads).
"""

from __future__ import annotations

import os
import platform
import time

import gymnasium as gym
import numpy as np

import gatetrace.env  # noqa: F401  (registers the ids)
from _args import counts, name, names, parser_of, seconds
from gatetrace.env import UrbanDroneVectorEnv
from gatetrace.env.config import ENV_PRESETS

_CHOICES = np.array([-1.0, 0.0, 1.0])


class _Hold:
    """Station keeping: per axis the action whose next position is closest to the start."""

    def __init__(self, env_config, max_wind: float, size: float, ceiling: float) -> None:
        self.scale = np.array([size, size, ceiling])
        self.v = env_config.v_max_mps
        self.dt = env_config.dt_s
        self.w = max_wind
        self.home: np.ndarray | None = None

    def __call__(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        obs = np.atleast_2d(obs)
        pos = obs[:, 9:12] * self.scale
        if self.home is None:
            self.home = pos.copy()
        wind = obs[:, 6:9] * self.w
        nxt = pos[:, :, None] + (_CHOICES * self.v + wind[:, :, None]) * self.dt
        return np.argmin(np.abs(nxt - self.home[:, :, None]), axis=2)


def _policy(name: str, env_config, max_wind, size, ceiling):
    if name == "random":
        return lambda obs, rng: rng.integers(0, 3, (np.atleast_2d(obs).shape[0], 3))
    if name == "hold":
        return _Hold(env_config, max_wind, size, ceiling)
    raise SystemExit(f"unknown policy {name!r}")


def _time_single(config: str, policy: str, seconds: float) -> tuple[float, float]:
    env = gym.make("gatetrace/UrbanDrone-v1", config=config)
    b = env.unwrapped.batch
    pol = _policy(policy, env.unwrapped.config, b.max_wind, b.city.size_m, b.city.ceiling_m)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    for _ in range(3):  # untimed, as the batched env's first steps (compile or cache load)
        obs, _, te, tr, _ = env.step(pol(obs, rng)[0])
        if te or tr:
            obs, _ = env.reset()
    steps, ends, timed = 0, 0, 0.0
    while timed < seconds or steps < 200:
        a = pol(obs, rng)[0]
        t0 = time.perf_counter()
        obs, _, te, tr, _ = env.step(a)
        if te or tr:
            obs, _ = env.reset()
        timed += time.perf_counter() - t0
        ends += int(te or tr)
        steps += 1
    return steps / timed, ends / timed


def _time_batched(config: str, policy: str, n: int, seconds: float, threads: int):
    env = UrbanDroneVectorEnv(
        n, config=config, autoreset_mode="SameStep", seed=0, num_threads=threads
    )
    b = env.batch
    pol = _policy(policy, env.config, b.max_wind, b.city.size_m, b.city.ceiling_m)
    rng = np.random.default_rng(0)
    obs, _ = env.reset()
    for _ in range(3):
        obs, *_ = env.step(pol(obs, rng))
    calls, ends, timed = 0, 0, 0.0
    while timed < seconds or calls < 5:
        a = pol(obs, rng)
        t0 = time.perf_counter()
        obs, _, te, tr, _ = env.step(a)
        timed += time.perf_counter() - t0
        ends += int(np.count_nonzero(te | tr))
        calls += 1
    return n * calls / timed, ends / timed


def main() -> None:
    ap = parser_of(__doc__)
    ap.add_argument(
        "--config", type=name(ENV_PRESETS), default="default", help="env preset (default, small)"
    )
    ap.add_argument("--seconds", type=seconds, default=3.0, help="timed seconds per row")
    ap.add_argument("--sizes", type=counts, default="1,64,1024,4096,16384", help="batch sizes N")
    ap.add_argument("--threads", type=int, default=1, help="vector env num_threads (0: all)")
    ap.add_argument(
        "--policies", type=names(("random", "hold")), default="random,hold", help="random, hold"
    )
    args = ap.parse_args()
    if not 0 <= args.threads <= 1024:  # as UrbanDroneVectorEnv's num_threads
        ap.error(f"argument --threads: must be in [0, 1024] (0: all), got {args.threads}")
    sizes = args.sizes
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"gatetrace env throughput: preset {args.config!r}, {platform.machine()}, "
        f"{os.cpu_count()} CPUs, load average {load:.1f} at start, vector env threads "
        f"{args.threads or 'all'}, numpy {np.__version__}, gymnasium {gym.__version__}"
    )
    print(f"{'policy':<8}{'env':<30}{'N':>7}{'env-steps/s':>14}{'ends/s':>10}{'× single':>10}")
    for policy in args.policies:
        single, s_ends = _time_single(args.config, policy, args.seconds)
        print(
            f"{policy:<8}{'single, gymnasium.make':<30}{1:>7}{single:>14,.0f}{s_ends:>10,.0f}"
            f"{1.0:>10.1f}"
        )
        for n in sizes:
            rate, ends = _time_batched(args.config, policy, n, args.seconds, args.threads)
            print(
                f"{policy:<8}{'batched UrbanDroneVectorEnv':<30}{n:>7}{rate:>14,.0f}"
                f"{ends:>10,.0f}{rate / single:>10.1f}"
            )


if __name__ == "__main__":
    main()
