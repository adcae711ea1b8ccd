"""How well a trained policy flies: success rate over many fresh episodes, with its uncertainty.

The training log's rates describe the episodes flown *while learning*: the rolling rate over the
last 100 episodes moves by ±10 points between metric rows, and the greedy evaluation at each row
flies only a few dozen fixed episodes. :func:`evaluate_policy` flies ``episodes`` new episodes
(episode i from seed ``seed + i``, as :func:`gatetrace.trace.rollout.rollout` does; by
default from seed 1,000,000, away from the episodes a run's demonstrations flew) in batches of
drones side by side and counts their outcomes, with a Wilson score interval for the success
rate, so that two policies, or the same policy greedy and sampled, can be compared fairly.
:func:`evaluate_model` loads a model file, checkpoint or run folder first; it is what
``gatetrace evaluate`` calls. The flights themselves are :func:`fly_episodes`, which the
evaluation over the preference simplex (:mod:`gatetrace.trace.preferences`) flies too.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gatetrace._fields import check_seed, is_int, is_number
from gatetrace.errors import GatetraceError
from gatetrace.groups import URBAN_DRONE_GROUPS
from gatetrace.trace.rollout import (
    check_fits_urban_env,
    check_policy,
    check_urban_action_start,
    choose_actions,
    frozen_weights,
    model_name,
    plain,
    policy_device,
    run_env_config,
)

__all__ = ["EVAL_SEED", "evaluate_model", "evaluate_policy", "fly_episodes", "wilson_interval"]

#: Default seed of the first evaluation episode: far from the seeds a training run flies on
#: purpose (its scripted demonstrations fly episodes ``seed, seed + 1, …`` of the run's seed).
EVAL_SEED = 1_000_000
Progress = Callable[[int, int], None]


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a binomial rate (95 % for the default ``z``)."""
    if trials < 1 or not 0 <= successes <= trials:
        raise GatetraceError(f"a rate needs 0 ≤ successes ≤ trials and trials ≥ 1, got "
                             f"{successes} of {trials}")  # fmt: skip
    p = successes / trials
    z2 = z * z
    centre = (p + z2 / (2 * trials)) / (1 + z2 / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z2 / (4 * trials * trials)) / (1 + z2 / trials)
    # at 0 or all successes the bound is exactly 0 or 1 (the formula leaves a rounding error)
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return lo, hi


def check_flights(episodes: Any, batch: Any, deterministic: Any) -> None:
    """One error for an episode count outside [1, 10⁶], a batch below 1 or a ``deterministic``
    that is not a bool (Python numbers: :func:`~gatetrace.trace.rollout.plain` them first)."""
    if not is_int(episodes) or not 1 <= episodes <= 1_000_000:
        raise GatetraceError(f"episodes must be an integer in [1, 1000000], got {episodes!r}")
    if not is_int(batch) or batch < 1:
        raise GatetraceError(f"batch must be a positive integer, got {batch!r}")
    if not isinstance(deterministic, bool):
        raise GatetraceError(f"deterministic must be true or false, got {deterministic!r}")


def fly_episodes(
    policy: torch.nn.Module,
    env_config: Any,
    seeds: np.ndarray,
    preferences: np.ndarray | None,
    *,
    deterministic: bool,
    batch: int,
    progress: Progress | None = None,
    on_reset: Callable[[Any], None] | None = None,
    before_flying: Callable[[Any], None] | None = None,
) -> dict[str, Any]:
    """Fly episode i from seed ``seeds[i]`` (``[N]``) at the preference ω0 ``preferences[i]``
    (None: drawn from each episode's seed), ``batch`` drones side by side, actions as
    :func:`~gatetrace.trace.rollout.choose_actions` (settings unchecked). ``before_flying`` is
    called with the ``EnvConfig`` flown once the policy is checked and before the env is made
    (which may first build its wind field library: ``gatetrace evaluate`` says so there);
    ``on_reset`` with each batch's :class:`~gatetrace.env.core.DroneBatch` just after its
    reset, and ``progress(episodes finished, N)`` every 50 steps and at each batch's end.

    Returns each episode's own ``components`` ``[N, 6]`` (summed as paid, order
    ``REWARD_COMPONENTS``), ``unweighted`` ``[N, 2]`` (the time and coverage returns at weight
    1: −0.01 per step, per step out of coverage), ``outcomes`` and ``lengths`` (steps) ``[N]``,
    and the env's ``max_steps``."""
    from gatetrace.env import UrbanDroneVectorEnv
    from gatetrace.env.kernels import COVERAGE_PENALTY, TIME_PENALTY

    total = len(seeds)
    comps = np.zeros((total, 6))
    unweighted = np.zeros((total, 2))
    outcomes = np.zeros(total, dtype=np.int64)
    lengths = np.zeros(total, dtype=np.int64)
    finished, max_steps = 0, 0
    check_policy(policy)  # (a run folder's path was an AttributeError of policy.eval())
    policy.eval()
    check_urban_action_start(policy)  # (before the env is made)
    # (the urban env's observation, always: a policy of another env was refused once the
    # env was made, which may first build its wind field library)
    check_fits_urban_env(policy, URBAN_DRONE_GROUPS.obs_dim)
    if before_flying is not None:
        from gatetrace.env.urban_drone import make_config

        env_config = make_config(env_config, {})
        before_flying(env_config)
    device = policy_device(policy)  # (the inputs go there, the outputs come back to the CPU)
    venv = None
    for first in range(0, total, batch):
        n = min(batch, total - first)
        rows = slice(first, first + n)
        if venv is None or venv.num_envs != n:
            venv = UrbanDroneVectorEnv(n, config=env_config, autoreset_mode="NextStep")
        max_steps = venv.config.max_steps
        options = None if preferences is None else {"preference": preferences[rows]}
        obs, _ = venv.reset(seed=[int(s) for s in seeds[rows]], options=options)
        if on_reset is not None:
            on_reset(venv.batch)
        rng_seeds = np.asarray(seeds[rows]).astype(np.uint64)
        state, start = policy.initial_state(n), torch.ones(n, dtype=torch.bool)
        alive = np.ones(n, dtype=bool)
        c, u = comps[rows], unweighted[rows]  # (views)
        with torch.no_grad(), frozen_weights(policy):
            for step in range(max_steps + 1):
                o = torch.as_tensor(obs, dtype=torch.float32).to(device)
                out = policy(o, state, start.to(device))
                state, start = out.state, torch.zeros(n, dtype=torch.bool)
                act = choose_actions(out.logits.cpu(), deterministic, rng_seeds, step)
                obs, _, term, trunc, info = venv.step(act.numpy().astype(np.int64))
                c[alive] += np.asarray(info["reward_components"])[alive]
                u[alive, 0] -= TIME_PENALTY
                u[alive, 1] -= COVERAGE_PENALTY * (np.asarray(info["coverage"])[alive] == 0)
                ended = (np.asarray(term) | np.asarray(trunc)) & alive
                idx = np.flatnonzero(ended)
                outcomes[first + idx] = np.asarray(info["outcome"])[idx]
                lengths[first + idx] = step + 1
                alive &= ~ended
                if progress is not None and (step % 50 == 49 or not alive.any()):
                    progress(finished + n - int(alive.sum()), total)
                if not alive.any():
                    break
        if alive.any():  # cannot happen with the env's time limit; refuse rather than miscount
            raise GatetraceError("an evaluation episode outlived the env's time limit")
        finished += n
    return {
        "components": comps,
        "unweighted": unweighted,
        "outcomes": outcomes,
        "lengths": lengths,
        "max_steps": max_steps,
    }


def evaluate_policy(
    policy: torch.nn.Module,
    env_config: Any = None,
    episodes: int = 200,
    *,
    deterministic: bool = True,
    seed: int = EVAL_SEED,
    preference: float | None = None,
    batch: int = 256,
    progress: Progress | None = None,
    before_flying: Callable[[Any], None] | None = None,
) -> dict[str, Any]:
    """Fly ``episodes`` episodes with ``policy`` and count their outcomes.

    Args:
        policy: a :class:`gatetrace.policy.GroupGatedPolicy` (forward and ``initial_state``).
        env_config: an ``EnvConfig``, preset name or dict; None: the default.
        episodes: how many episodes (episode i starts from seed ``seed + i``).
        deterministic: the most likely action on each axis (True) or a sampled one (False).
        seed: seed of the first episode and of the action sampling.
        preference: a fixed ω0 in [0, 1] for every episode; None: drawn from each episode's seed.
        batch: drones flown side by side.
        progress: called as ``progress(episodes finished, episodes in all)`` while flying.
        before_flying: called with the ``EnvConfig`` flown once everything is checked and
            before the env is made (:func:`fly_episodes`).

    Returns:
        The counts per outcome, the success rate with its 95 % Wilson interval, the mean
        episode length in steps of the successful episodes, and the settings.
    """
    from gatetrace.env import OUTCOME_NAMES, OUTCOME_SUCCESS

    # NumPy numbers as the Python ones they hold (np.int64 seeds and counts were refused)
    episodes, batch, seed, preference, deterministic = (
        plain(v) for v in (episodes, batch, seed, preference, deterministic)
    )
    check_flights(episodes, batch, deterministic)
    if preference is not None and not (is_number(preference) and 0.0 <= preference <= 1.0):
        raise GatetraceError(f"the preference ω0 must be in [0, 1], got {preference!r}")
    check_seed(seed, episodes)
    seeds = seed + np.arange(episodes, dtype=np.int64)
    prefs = None if preference is None else np.full(episodes, float(preference))
    flown = fly_episodes(
        policy, env_config, seeds, prefs, deterministic=deterministic, batch=batch,
        progress=progress, before_flying=before_flying,
    )  # fmt: skip
    outcomes, lengths = flown["outcomes"], flown["lengths"]
    counts = {name: int(np.sum(outcomes == k)) for k, name in enumerate(OUTCOME_NAMES) if k}
    wins = counts[OUTCOME_NAMES[OUTCOME_SUCCESS]]
    lo, hi = wilson_interval(wins, episodes)
    ok = outcomes == OUTCOME_SUCCESS
    return {
        "episodes": episodes,
        "outcomes": counts,
        "success_rate": wins / episodes,
        "success_ci95": [lo, hi],
        "mean_steps_success": float(lengths[ok].mean()) if ok.any() else None,
        "actions": "most likely" if deterministic else "sampled",
        "seed": seed,
        "preference": preference,
    }


def evaluate_model(
    model: str | os.PathLike[str],
    episodes: int = 200,
    *,
    env_config: Any = None,
    **options: Any,
) -> dict[str, Any]:
    """Load ``model`` (a model file, checkpoint or run folder) and :func:`evaluate_policy` it;
    ``env_config`` None flies the env of the model's training run
    (:func:`~gatetrace.trace.rollout.run_env_config`: its config.json, else the env the model
    file records; a model whose recorded env differs from its config.json's is refused)."""
    from gatetrace.train.checkpoint import load_policy, model_file

    model = Path(model)
    file = model_file(model)  # (chosen once: the file read is the one whose env is checked)
    policy, _ = load_policy(file)
    check_urban_action_start(policy)  # (before the env is made)
    if env_config is None:
        env_config = run_env_config(model, file)
    result = evaluate_policy(policy, env_config, episodes, **options)
    result["model"] = model_name(model)
    return result
