"""Priority traces of a group-gated policy on your own Gymnasium environment.

:func:`rollout_env` flies one episode in each sub-environment of a Gymnasium ``VectorEnv`` with
a flat Box observation and a MultiDiscrete action space (the policy's ``action_nvec``: equal
sizes on every axis; a ``start`` offset is added to the actions the env gets, and recorded as
the metadata's ``action_start``; a loaded run's policy is flown only on the start it trained
on), and records every step of each until its episode ends or
``max_steps`` is reached, into the same :class:`~gatetrace.trace.schema.Traces` that the urban
drone's rollouts give. The analysis
protocol and the report read only the observation, the gates, the shares, the policy's outputs
and the outcomes, so they apply unchanged (``gatetrace analyze``, ``gatetrace report T.parquet
-o REP``).

The position, the local and global wind, the coverage and the clearance are recorded where the
env's ``info`` holds them under the urban drone's keys (``position``, ``wind``, ``global_wind``
``[n, 3]``, or ``[n, 2]`` of a planar env, recorded with z = 0; ``coverage``, ``clearance``
``[n]``; so an SB3 model on the urban env gets the trajectory map), and left empty (NaN)
otherwise, as in the rows that a Gymnasium vector env's mask (``info["_position"]`` …) leaves
out (the sub-envs that gave none). The env's reward
components are recorded where its ``info`` holds them (``reward_components``: one ``[n, C]``
array, named by ``component_names``; a NaN or infinite one of a trajectory still recording is
one error, as such a reward is). Outcomes: ``success`` (ended with ``success_fn`` true,
terminated or truncated by the env, as the trainer counts it), ``failure`` (terminated
otherwise), ``timeout`` (truncated by the env otherwise) and ``truncated`` (stopped at
``max_steps``); an env that names its ends as the urban drone does (``outcome_names``, with
``info["outcome"]`` the code of each sub-env's, 0 still running) has an ending that is not a
success recorded under its own name (the urban drone's ``collision``, ``timeout``). Either
autoreset mode works (with Gymnasium's own SameStep vector
envs the ending step's info is read from ``final_info``, as the trainer reads it); Disabled is
refused, since a finished sub-env cannot be stepped on beside the others.
"""

from __future__ import annotations

import json
import math
import sys
import warnings
from collections.abc import Sequence
from typing import Any, NoReturn

import gymnasium as gym
import numpy as np
import torch

from gatetrace import __version__
from gatetrace._fields import check_seed, is_int, is_number
from gatetrace.errors import GatetraceError
from gatetrace.policy.config import flatten_hint, space_text
from gatetrace.trace.rollout import (
    check_action_start,
    check_model_sha256,
    check_own_keys,
    choose_actions,
    frozen_weights,
    json_object,
    plain,
    policy_device,
    record_step,
    start_recording,
    traces_from_records,
    whole_steps_per_second,
)
from gatetrace.trace.schema import TraceMeta, Traces, checked_extra
from gatetrace.train.env_stats import normalizing_wrappers, wrapper_chain
from gatetrace.train.trainer import (
    SuccessFn,
    action_space_hint,
    checked_ends,
    checked_mask,
    checked_observation,
    checked_success,
    default_success,
    ending_infos,
    reset_env,
    step_env,
    warn_if_success_unread,
)

__all__ = ["rollout_env"]

#: The urban env's info keys (:data:`~gatetrace.trace.rollout.URBAN_INFO`) recorded when an env
#: gives them: key → columns (0: ``[n]``).
_OPTIONAL = {"position": 3, "wind": 3, "global_wind": 3, "coverage": 0, "clearance": 0}


#: The largest float32 (the trace's reward columns are float32).
_FLOAT32_MAX = float(np.finfo(np.float32).max)


#: The key of ``extra`` that holds the torch thread count the policy ran on (as
#: :func:`gatetrace.trace.rollout.rollout` records it), on which ``gatetrace explain`` replays.
THREADS_KEY = "torch_threads"


def _checked_extra(extra: dict[str, Any] | None) -> dict[str, Any]:
    """``extra`` as JSON, with what the report draws from it checked
    (:func:`~gatetrace.trace.schema.checked_extra`), and a ``torch_threads`` of the caller's a
    whole number in [1, 1024] (what the replay of ``gatetrace explain`` accepts), so that a bad
    one fails here, before the flights, not in the report or the replay."""
    out = checked_extra(json_object(extra, "extra"))
    n = out.get(THREADS_KEY)
    if THREADS_KEY in out and (isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 1024):
        raise GatetraceError(
            f"extra['{THREADS_KEY}'] must be the torch thread count the policy ran on, a whole "
            f"number in [1, 1024], got {n!r}"
        )
    return out


def _optional(info: dict[str, Any], key: str, n: int, width: int) -> np.ndarray:
    """``info[key]`` as float64 ``[n, width]`` (``[n]`` for width 0), or NaN where the env does
    not give it in that shape. A planar env's ``[n, 2]`` position or wind is its plane z = 0:
    ``[n, 3]`` with z = 0 (before, it was left NaN, and the report drew no trajectory map).
    The rows that Gymnasium's mask ``info["_" + key]`` leaves out (the sub-envs whose info had
    no such key) are NaN too (before, the zeros Gymnasium fills them with were recorded)."""
    shape = (n, width) if width else (n,)
    got = info.get(key)
    if got is not None:
        try:
            arr = np.array(got, dtype=np.float64)  # (a copy: an env may reuse its buffer)
        except (TypeError, ValueError):
            arr = None
        if arr is not None and width == 3 and arr.shape == (n, 2):
            arr = np.concatenate([arr, np.zeros((n, 1))], axis=1)
        if arr is not None and arr.shape == shape:
            given = _given_rows(info, key, n)
            if given is not None:
                arr[~given] = np.nan
            return arr
    return np.full(shape, np.nan)


def _given_rows(info: dict[str, Any], key: str, n: int) -> np.ndarray | None:
    """The sub-envs that gave ``info[key]``, as Gymnasium's vector envs mark them in
    ``info["_" + key]`` (``[n]`` flags), or None where the env gives no such mask (then every
    row is the env's). A mask of another form is one error, since the rows it marks are not
    known."""
    if f"_{key}" not in info:
        return None
    return checked_mask(info[f"_{key}"], key, n)  # (as those inside final_info are checked)


def _sb3_kind(policy: Any) -> str | None:
    """What a Stable-Baselines3 (or sb3-contrib) object given as the policy is: "a
    Stable-Baselines3 model" (PPO, RecurrentPPO, …), "the policy of a Stable-Baselines3
    model" (``model.policy``), or None for anything else; read from its classes' modules, so that
    SB3, which gatetrace does not depend on, is not imported."""
    roots = {c.__module__.split(".")[0] for c in type(policy).__mro__}
    if not roots & {"stable_baselines3", "sb3_contrib"}:
        return None
    if hasattr(policy, "policy") and hasattr(policy, "learn"):
        return "a Stable-Baselines3 model"
    return "the policy of a Stable-Baselines3 model"


def _checked_reward(reward: Any, n: int, alive: np.ndarray, t: int) -> np.ndarray:
    """The env's reward of step ``t`` as float64 ``[n]``, or one error: another shape (a
    vector reward), or a NaN or infinite reward of a trajectory still recording."""
    try:
        r = np.array(reward, dtype=np.float64)  # (a copy, as the observation's)
    except (TypeError, ValueError):
        r = None
    if r is None or r.shape != (n,):
        got = "not numbers" if r is None else f"shape {r.shape}"
        raise GatetraceError(
            f"the env's reward must be one number per sub-env, [{n}], got {got} at step {t}"
        )
    # (the trace holds float32: a finite reward beyond its range was recorded as inf)
    bad = alive & ~(np.abs(r) <= _FLOAT32_MAX)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        _out_of_float32("reward", float(r[i]), t, i)
    return r


def _out_of_float32(what: str, value: float, t: int, i: int) -> NoReturn:
    """Raise the one error of a ``what`` (the reward, or a reward component named) of step
    ``t`` of trajectory ``i`` that the trace's float32 cannot hold: a NaN or infinite
    ``value``, or a finite one beyond float32's range (which was recorded as inf)."""
    got = (
        f"a {what} ({value:g}) beyond float32's range (±3.4e38), which the trace records in,"
        if math.isfinite(value)
        else f"a non-finite {what} ({value})"
    )
    raise GatetraceError(f"the env gave {got} at step {t} of trajectory {i}")


def _outcome_names(env: Any) -> tuple[str, ...] | None:
    """The names of the env's ``info["outcome"]`` codes, where it gives them as the urban
    drone does (``outcome_names``, code 0 an episode still running: on the vector env, its
    ``unwrapped`` or, the same in each, the sub-envs that a ``SyncVectorEnv`` holds), else
    None. (Not asked of an ``AsyncVectorEnv``'s workers: one that has none raises there, and
    Gymnasium closes the env on a worker's error.)"""
    got = getattr(env, "outcome_names", None)
    if got is None:
        got = getattr(getattr(env, "unwrapped", None), "outcome_names", None)
    subs = getattr(env, "envs", None)
    if got is None and isinstance(subs, list) and subs:
        each = [getattr(getattr(e, "unwrapped", e), "outcome_names", None) for e in subs]
        if all(e == each[0] for e in each):
            got = each[0]
    if (
        isinstance(got, tuple | list)
        and len(got) >= 2
        and all(isinstance(v, str) and v.isidentifier() for v in got)
    ):
        return tuple(got)
    return None


def _class_name(cls: type) -> str:
    """``module.Class`` (``Class`` alone for a class of a script run as ``__main__``)."""
    module = getattr(cls, "__module__", None)
    if module in (None, "__main__", "builtins"):
        return cls.__qualname__
    return f"{module}.{cls.__qualname__}"


def _env_description(env: Any) -> dict[str, Any]:
    """What the run configuration of the traces (Table 3 of the report) records of the vector
    env ``env``: ``type``, the vector env's class under its wrappers (``SyncVectorEnv``, or an
    env's own ``VectorEnv``); ``id``, the registered id (``gymnasium.make``'s) where there is
    one; ``class``, the env's own class (a ``SyncVectorEnv``'s first sub-env's under its
    wrappers, else the vector env's), where it can be told; ``wrappers``, the wrappers around
    the vector env, outermost first, where there are any. (Before, ``type`` alone, the
    outermost class: ``SyncVectorEnv`` for every env of one's own, or a wrapper's name.) An
    ``AsyncVectorEnv``'s workers are not asked: its id and class come from its own ``spec``
    (``make_vec``'s) or are not recorded (asking them pickled each worker's spec back, and one
    holding a lambda or an open file made the worker raise and Gymnasium close the env,
    losing the traces just flown)."""
    chain = wrapper_chain(env)
    inner = chain[-1]
    out: dict[str, Any] = {"type": type(inner).__name__}
    spec = getattr(inner, "spec", None)
    subs = getattr(inner, "envs", None)
    sub = subs[0] if isinstance(subs, list) and subs else None
    if spec is None and sub is not None:
        spec = getattr(sub, "spec", None)
    env_id = getattr(spec, "id", None)
    if isinstance(env_id, str) and env_id:
        out["id"] = env_id
    if sub is not None:
        out["class"] = _class_name(type(getattr(sub, "unwrapped", sub)))
    elif not isinstance(inner, gym.vector.SyncVectorEnv | gym.vector.AsyncVectorEnv):
        out["class"] = _class_name(type(inner))
    elif isinstance(getattr(spec, "entry_point", None), str):  # ("module:Class")
        out["class"] = spec.entry_point.replace(":", ".")
    elif isinstance(getattr(spec, "entry_point", None), type):
        out["class"] = _class_name(spec.entry_point)
    if len(chain) > 1:
        out["wrappers"] = [type(w).__name__ for w in chain[:-1]]
    return out


def _place_text(place: dict[str, Any]) -> str:
    """Where a wrapper of :func:`~gatetrace.train.env_stats.normalizing_wrappers` is, as the
    warnings say it: ``the vector env`` or ``sub-env i``."""
    return "the vector env" if place["at"] == "vector env" else place["at"]


def _warn_if_normalising(env: Any) -> None:
    """A warning (Python's) where the env normalises its observations with Gymnasium's
    ``NormalizeObservation`` (of the vector env, or of the sub-envs a ``SyncVectorEnv``
    holds) while its running statistics still update: a fresh env's start from none, so the
    traces record observations scaled otherwise than in the training, and by statistics that
    change as the episodes fly (before, nothing said so). Not asked of an ``AsyncVectorEnv``'s
    workers, as :func:`_outcome_names`."""
    observing = (gym.wrappers.NormalizeObservation, gym.wrappers.vector.NormalizeObservation)
    where = next(
        (
            _place_text(p)
            for p, w, _ in normalizing_wrappers(env)
            if isinstance(w, observing) and getattr(w, "update_running_mean", False)
        ),
        None,
    )
    if where is not None:
        warnings.warn(
            f"{where} normalises its observations with gymnasium.wrappers.NormalizeObservation, "
            "whose running mean and variance still update: the traces record observations "
            "scaled by statistics that change as the episodes fly (in a fresh env, from none), "
            "not those the policy trained with; give each such wrapper the training's "
            "statistics (its obs_rms) and set its update_running_mean = False, e.g. from the "
            "run's checkpoint with gatetrace.train.env_stats.load_env_statistics (docs/traces.md)",
            UserWarning,
            stacklevel=3,
        )


def _warn_if_rewards_normalised(env: Any) -> None:
    """A warning (Python's) where the env scales its rewards with Gymnasium's
    ``NormalizeReward`` (the vector env's, or a ``SyncVectorEnv``'s sub-envs'): the traces'
    ``reward`` column then holds the wrapper's scaled rewards, divided by a running standard
    deviation that changes as the episodes fly, not the env's (before, nothing said so)."""
    where = next(
        (
            _place_text(p)
            for p, w, _ in normalizing_wrappers(env)
            if isinstance(w, gym.wrappers.NormalizeReward | gym.wrappers.vector.NormalizeReward)
        ),
        None,
    )
    if where is not None:
        warnings.warn(
            f"{where} scales its rewards with "
            "gymnasium's NormalizeReward: the traces' reward column holds those scaled "
            "rewards (divided by a running deviation that changes as the episodes fly), not "
            "the env's; fly the traces on the env without it (docs/traces.md)",
            UserWarning,
            stacklevel=3,
        )


def _named_ends(
    otherwise: np.ndarray, info: dict[str, Any], names: tuple[str, ...] | None, n: int
) -> np.ndarray:
    """``otherwise`` (``failure`` / ``timeout`` per sub-env) with the env's own name of how an
    episode ended where its info gives one (``outcome`` codes of :func:`_outcome_names`): the
    urban drone's ``collision`` was recorded as ``failure`` (a code out of range, of a running
    episode or a non-integer one keeps ``otherwise``)."""
    if names is None or "outcome" not in info:
        return otherwise
    codes = np.asarray(info["outcome"])
    if codes.shape != (n,) or codes.dtype.kind not in "iu":
        return otherwise
    known = (codes >= 1) & (codes < len(names))
    named = np.asarray(names, dtype=object)[np.where(known, codes, 0)]
    return np.where(known, named, otherwise)


def rollout_env(
    policy: torch.nn.Module,
    env: Any,
    *,
    dt_s: float = 1.0,
    seed: int = 0,
    deterministic: bool = True,
    max_steps: int = 10_000,
    success_fn: SuccessFn = default_success,
    component_names: Sequence[str] = (),
    variant: str | None = None,
    extra_config: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
    model_sha256: str | None = None,
) -> Traces:
    """Fly one episode in each of ``env.num_envs`` sub-environments and return their traces.

    Args:
        policy: a :class:`gatetrace.policy.GroupGatedPolicy` whose ``config.groups`` partition
            the env's observation (it names the gates). One that carries the action start its
            run trained on (``policy.action_start``, as ``load_policy`` gives it) is refused,
            before the env is reset, on an env whose MultiDiscrete ``start`` differs; one
            without (None: built by hand) flies on any start.
        env: a Gymnasium ``VectorEnv``; it is reset with ``seed`` (sub-env i gets ``seed + i``
            by Gymnasium's convention), and each sub-env's first episode is recorded.
        dt_s: seconds per step; ``1 / dt_s`` must be a whole number, the steps in one second
            (the lag of the analysis's one-second delta).
        seed: the reset seed, and trajectory i's seed ``seed + i`` for sampled actions.
        deterministic: the most likely action on each axis (True) or one drawn from the policy.
        max_steps: stop a trajectory after this many steps (outcome ``truncated``).
        success_fn: ``(infos, terminated, truncated)`` → ``[n]`` booleans, whether an episode
            that ends this step (terminated, or truncated by the env) succeeded, as for
            :class:`~gatetrace.train.Trainer`; default ``infos["is_success"]`` (none: every
            termination is a failure, every truncation a timeout).
        component_names: names of the columns of ``info["reward_components"]`` to record.
        variant: the label stored in the metadata (default: the policy config's variant).
        extra_config: more settings to store in the metadata ``config`` (a dict of JSON:
            finite numbers, text, lists, objects; without the keys that the rollout records
            itself: ``env``, ``rollout`` and ``policy``, or for a wrapped model those of its
            ``trace_config()``; else refused before the flights).
        extra: the metadata's free-form ``extra`` (JSON); ``{"city": city.to_dict()}`` gives
            the report's map its buildings, ``"wind_map": {"x": [nx], "y": [ny], "speed":
            [ny][nx], "note": text}`` (m, m/s) its wind background (docs/traces.md). The torch
            thread count a policy on the CPU ran on is recorded as ``torch_threads`` (as
            ``gatetrace rollout`` records it, for the replay of ``gatetrace explain``) unless
            ``extra`` holds that key (a whole number in [1, 1024], else refused) or the count
            changed during the flight.
        model_sha256: the SHA-256 (64 hex digits) of the file the policy was loaded from, as
            ``gatetrace rollout`` records its model's (the report's Table 1 shows it; None:
            none recorded, shown as "–").
    """
    import gymnasium as gym

    n = int(getattr(env, "num_envs", 0))
    if n < 1 or not hasattr(env, "single_observation_space"):
        raise GatetraceError(
            "rollout_env needs a Gymnasium VectorEnv (num_envs ≥ 1; e.g. gymnasium.make_vec or "
            f"SyncVectorEnv; an SB3 VecEnv is not one), got {type(env).__name__}"
        )
    extra = _checked_extra(extra)  # before the flights, not after them
    check_model_sha256(model_sha256)
    # (a list was a ValueError of dict.update after the flights, a NaN the trace writer's
    # refusal, and a set or other object was stored as its str)
    extra_config = json_object(extra_config, "extra_config")
    obs_space, act_space = env.single_observation_space, env.single_action_space
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        hint = flatten_hint(obs_space)  # (of a Dict: each key's flat entries)
        if not isinstance(obs_space, gym.spaces.Dict):
            hint += ", and group the flat entries"
        raise GatetraceError(
            f"the env's observation must be a flat Box, got {space_text(obs_space)} ({hint})"
        )
    if not isinstance(act_space, gym.spaces.MultiDiscrete) or act_space.nvec.ndim != 1:
        sb3 = sys.modules.get("gatetrace.policy.sb3")  # (loaded where an Sb3Policy was made)
        own = sb3 is None or not isinstance(policy, sb3.Sb3Policy)  # (its sizes are SB3's)
        raise GatetraceError(
            f"the env's action space must be a flat MultiDiscrete, got {space_text(act_space)}"
            + action_space_hint(act_space, own_config=own)
        )
    sb3 = _sb3_kind(policy)
    if sb3 is not None:  # (it said the policy "has no config.groups", not what to do)
        raise GatetraceError(
            f"the policy is {sb3} ({type(policy).__name__}), not a gatetrace policy: pass "
            "gatetrace.policy.sb3.Sb3Policy(model), which presents a model with a "
            "GroupGatedExtractor as one (docs/policy.md)"
        )
    pcfg = getattr(policy, "config", None)
    groups = getattr(pcfg, "groups", None)
    if groups is None:
        raise GatetraceError("the policy has no config.groups to name its gates")
    described = getattr(policy, "trace_config", None)  # a wrapped model says what it is
    if callable(described):
        recorded = dict(described())
    else:
        recorded = {"policy": pcfg.to_dict()} if hasattr(pcfg, "to_dict") else {}
    check_own_keys(extra_config, ("env", "rollout", *recorded))
    if groups.obs_dim != obs_space.shape[0]:
        raise GatetraceError(
            f"the policy's groups cover {groups.obs_dim} observation entries, the env gives "
            f"{obs_space.shape[0]}"
        )
    mode = getattr(env, "metadata", {}).get("autoreset_mode")
    if mode is not None and str(getattr(mode, "value", mode)) == "Disabled":
        raise GatetraceError(
            "rollout_env needs a vector env that resets finished sub-envs (NextStep or SameStep "
            "autoreset), got Disabled"
        )
    nvec = tuple(int(c) for c in act_space.nvec)
    if len(set(nvec)) != 1 or min(nvec) < 2:  # (it said to train the policy on these sizes)
        raise GatetraceError(
            "the env's action space must be a MultiDiscrete of equal sizes of at least 2, got "
            f"{space_text(act_space)}{action_space_hint(act_space)}"
        )
    offset = np.asarray(getattr(act_space, "start", np.zeros(len(nvec))), dtype=np.int64)
    want = tuple(getattr(pcfg, "action_nvec", nvec))
    if want != nvec:
        raise GatetraceError(
            f"the policy's action_nvec is {list(want)}, the env's {list(nvec)} (train the policy "
            "on this env's action space)"
        )
    # (a loaded run's start: flown on an env of another, every action was shifted unsaid)
    check_action_start(policy, offset.tolist(), "the env")
    # NumPy numbers as the Python ones they hold (np.int64 seeds were refused)
    dt_s, seed, max_steps = (plain(v) for v in (dt_s, seed, max_steps))
    deterministic = plain(deterministic)
    if not (is_number(dt_s) and math.isfinite(dt_s) and dt_s > 0):  # (true is not 1 s)
        raise GatetraceError(f"dt_s must be a positive number of seconds, got {dt_s!r}")
    sps = whole_steps_per_second(dt_s)
    if not (is_int(max_steps) and max_steps >= 1):
        raise GatetraceError(f"max_steps must be an integer ≥ 1, got {max_steps!r}")
    if not isinstance(deterministic, bool):  # ('no' flew the most likely actions)
        raise GatetraceError(f"deterministic must be true or false, got {deterministic!r}")
    check_seed(seed, n)
    names = () if isinstance(component_names, str) else tuple(component_names)
    if isinstance(component_names, str) or not all(isinstance(c, str) and c for c in names):
        raise GatetraceError(
            f"component_names must be a sequence of names (non-empty text), got {component_names!r}"
        )
    if len(set(names)) != len(names):
        raise GatetraceError(f"component_names must be distinct, got {list(names)}")
    device = policy_device(policy)

    outcome_names = _outcome_names(env)
    _warn_if_normalising(env)
    _warn_if_rewards_normalised(env)
    obs = reset_env(env, seed, "at the reset", "the rollout")
    seeds, state, start, alive, outcome, rec = start_recording(policy, n, seed)
    # the torch thread count a policy on the CPU runs on (the products' rounding depends on it;
    # None if it changes during the flight, by the env or a hook of the caller's)
    threads: int | None = torch.get_num_threads() if device.type == "cpu" else None
    with torch.no_grad(), frozen_weights(policy):
        for t in range(max_steps):
            if threads is not None and torch.get_num_threads() != threads:
                threads = None
            # [n, D] float32, finite in the trajectories still recording (a wrong shape was
            # an IndexError; a NaN is named by its entry and group)
            o = checked_observation(obs, n, groups, f"at step {t}", alive, "trajectory")
            if isinstance(obs, np.ndarray) and np.may_share_memory(o, obs):
                # a copy: an env that writes each step into the array it returned (a float32
                # SyncVectorEnv(..., copy=False)) left every recorded step its last one
                o = o.copy()
            out = policy(torch.from_numpy(o).to(device), state, start.to(device))
            state, start = out.state, torch.zeros(n, dtype=torch.bool)
            logits = out.logits.cpu()
            a = choose_actions(logits, deterministic, seeds, t).numpy().astype(np.int64)
            nobs, rew, term, trunc, info = step_env(env, a + offset, f"at step {t}", "the rollout")
            # (a single flag was broadcast over the sub-envs: every trajectory ended at once)
            term, trunc = checked_ends(term, trunc, n, f"at step {t}", "the rollout")
            rew = _checked_reward(rew, n, alive, t)
            info = ending_infos(info, n)  # (a SameStep env's ending rows from final_info)
            comps = np.zeros((n, len(names)), dtype=np.float32)
            if names:
                # (read as float64: one beyond float32's range was named as the env's inf)
                got = np.array(info.get("reward_components", ()), dtype=np.float64)
                if got.shape != comps.shape:
                    raise GatetraceError(
                        f"info['reward_components'] must be [{n}, {len(names)}] (one column per "
                        f"component name), got shape {got.shape}"
                    )
                given = _given_rows(info, "reward_components", n)
                if given is not None and (alive & ~given).any():
                    # (a Gymnasium vector env fills the rows of the sub-envs that gave none
                    # with zeros, which were recorded as the env's components)
                    i = int(np.flatnonzero(alive & ~given)[0])
                    raise GatetraceError(
                        f"the env gave no info['reward_components'] for trajectory {i} at step "
                        f"{t} (info['_reward_components'] marks the sub-envs that gave it): "
                        "give the components at every step, zeros where there are none"
                    )
                bad = alive[:, None] & ~(np.abs(got) <= _FLOAT32_MAX)
                if bad.any():  # (as the reward's: it was recorded, and the report's sums NaN)
                    i, j = (int(v) for v in np.argwhere(bad)[0])
                    _out_of_float32(f"reward component {names[j]!r}", float(got[i, j]), t, i)
                with np.errstate(over="ignore", invalid="ignore"):  # (finished rows: unused)
                    comps = got.astype(np.float32)
            record_step(rec, o, out, a, rew, comps, alive)
            for key, width in _OPTIONAL.items():
                rec[key].append(_optional(info, key, n, width))
            ended = (term | trunc) & alive
            if ended.any():
                # success is read at every episode's end, whatever ended it (SB3's Monitor
                # reads is_success so, and the trainer counts it so): an is_success of a
                # time-limit step was recorded as a timeout, which the trainer counted a success
                if (term & alive).any():  # (a time limit's cut may say nothing of success)
                    warn_if_success_unread(success_fn, info, "the rollout")
                # (a single flag was an IndexError from numpy)
                ok = checked_success(success_fn(info, term, trunc), n, f"at step {t}")
                otherwise = _named_ends(
                    np.where(term, "failure", "timeout"), info, outcome_names, n
                )
                outcome[ended] = np.where(ok, "success", otherwise)[ended]
            alive &= ~(term | trunc)
            obs = nobs
            if not alive.any():
                break
    run_config: dict[str, Any] = {
        "env": {**_env_description(env), "num_envs": n},
        "rollout": {"seed": seed, "deterministic": deterministic, "max_steps": max_steps},
    }
    run_config.update(recorded)
    run_config.update(extra_config)
    if threads is not None and THREADS_KEY not in extra:  # (the caller's own count is kept)
        extra[THREADS_KEY] = threads  # (the replay of gatetrace explain runs on it again)
    meta = TraceMeta(
        groups=groups,
        steps_per_second=sps,
        dt_s=float(dt_s),
        reward_components=names,
        action_nvec=nvec,
        # (the env got a + offset: without it, action 0 of an env starting at −1 read as 0)
        action_start=tuple(int(v) for v in offset) if offset.any() else None,
        variant=str(variant or getattr(pcfg, "variant", "unknown")),
        seed=seed,
        model_sha256=model_sha256,
        package_version=__version__,
        config=json.loads(json.dumps(run_config, default=str)),
        extra=extra,
    )
    return traces_from_records(meta, rec, outcome)
