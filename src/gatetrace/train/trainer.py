"""Recurrent PPO on a batched Gymnasium ``VectorEnv``, read top to bottom like the algorithm:

    loop:  collect time_horizon steps from all envs (one batched forward per step)
           bootstrap the last value, compute GAE
           num_epoch passes over minibatches of whole sequences (truncated BPTT)
           log a summary row, checkpoint

Sequences: the rollout ``[T, N]`` is cut into ``T / L`` pieces of length L per environment; each
piece starts from the LSTM state stored during the rollout and zeroes it wherever an episode
starts inside it (``state *= 1 − start``). Minibatches hold whole sequences.

Exact resume: a checkpoint is written at an update boundary, and right after it the environments
are reset with a seed derived from (seed, update); a resumed run does the same reset, so it
continues exactly as the uninterrupted run would (episodes in flight at a checkpoint are cut, like a
time limit, and not counted).
"""

from __future__ import annotations

import copy
import math
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch

from gatetrace import __version__, _device
from gatetrace._device import resolve_device
from gatetrace._fields import is_int, is_number
from gatetrace._io import atomic_write_json, check_writable_dir
from gatetrace._progress import stderr_console
from gatetrace._stop import Terminated
from gatetrace._threads import set_compute_threads
from gatetrace.errors import GatetraceError, counted
from gatetrace.groups import GroupSpec
from gatetrace.policy import distributions as dist
from gatetrace.policy.config import (
    PolicyConfig,
    action_space_hint,
    flatten_hint,
    space_text,
)
from gatetrace.policy.network import GroupGatedPolicy
from gatetrace.train import checkpoint as ckpt
from gatetrace.train.config import PPOConfig, RunConfig, TrainConfig
from gatetrace.train.demos import Demos, demo_sequences, discounted_returns, time_first
from gatetrace.train.env_stats import (
    EVAL_PREFIX,
    checked_statistics,
    env_statistics,
    normalizing_wrappers,
    restore_env_statistics,
    unreachable_sub_envs,
    wrapper_chain,
)
from gatetrace.train.metrics import (
    EpisodeTracker,
    MetricsWriter,
    cumulative_convergence_episode,
    reward_tags,
    rolling_convergence_episode,
)
from gatetrace.train.ppo import LossTerms, compute_gae, ppo_loss, standardize_advantages

__all__ = [
    "EndBeforeCheckpoint",
    "SuccessFn",
    "Trainer",
    "UpdateStats",
    "action_space_hint",
    "check_compute",
    "checked_components",
    "checked_ends",
    "checked_mask",
    "checked_observation",
    "checked_success",
    "default_success",
    "ending_infos",
    "fitting_sizes",
    "linear_schedule",
    "reset_env",
    "reward_component_names",
    "step_env",
    "warn_if_success_unread",
]

#: ``(infos, terminated [N], truncated [N]) -> success [N]`` for the environments that just ended.
SuccessFn = Callable[[dict[str, Any], np.ndarray, np.ndarray], np.ndarray]


def default_success(
    infos: dict[str, Any], terminated: np.ndarray, truncated: np.ndarray
) -> np.ndarray:
    """Success flags from the step infos: ``is_success`` if present, else ``outcome == "success"``
    style codes via ``outcome`` and ``outcome_success`` (the code of success), else never; one
    error where the key read does not hold one flag per sub-env (before, it was refused as the
    caller's success_fn, which was not given)."""
    n = len(np.atleast_1d(terminated))
    try:  # (shapes that do not broadcast, values that are not flags: no flags)
        if "is_success" in infos:
            key = "info['is_success']"
            _refuse_text(infos["is_success"], f"the env's {key}")
            flags = np.asarray(infos["is_success"], dtype=bool)
        elif "outcome" in infos and "outcome_success" in infos:
            key = "info['outcome'] (compared with info['outcome_success'])"
            flags = np.asarray(np.asarray(infos["outcome"]) == np.asarray(infos["outcome_success"]))
        else:
            return np.zeros_like(terminated, dtype=bool)
    except (TypeError, ValueError):
        flags = None
    if flags is None or flags.shape != (n,):
        got = "no flags" if flags is None else f"shape {flags.shape}"
        raise GatetraceError(
            f"the env's {key} must hold one success flag per sub-env, [{n}], got {got}: a "
            "vector env stacks its sub-envs' infos (or pass success_fn)"
        )
    return flags


def _refuse_text(
    flags: Any, what: str, kind: str = "success flags", reads: str = "a success"
) -> None:
    """One error where success flags (or another ``kind`` of flags) hold text or NaN: NumPy
    reads any non-empty text and NaN as true, so an env whose infos said ``"no"`` or
    ``"False"`` (or NaN, a flag it did not know) counted every such episode a success."""
    arr = np.asarray(flags)
    values = arr.ravel().tolist() if arr.dtype == object or arr.dtype.kind in "SUf" else []
    bad = [v for v in values if isinstance(v, str | bytes)]
    if bad:
        raise GatetraceError(
            f"{what} must hold {kind} (true or false, or 1 or 0), got text such as "
            f"{bad[0]!r}: any non-empty text, 'no' and 'False' too, would read as {reads}"
        )
    if any(isinstance(v, float) and v != v for v in values):
        raise GatetraceError(
            f"{what} must hold {kind} (true or false, or 1 or 0), got NaN, which would "
            f"read as {reads}"
        )


def warn_if_success_unread(success_fn: Any, infos: dict[str, Any], where: str) -> None:
    """A warning (Python's, shown once per place) where episodes terminate and
    :func:`default_success` finds none of the infos it reads success from: every episode then
    counts as a failure (training's success rates 0, the traces' outcomes ``failure`` or
    ``timeout``) without a word. ``where`` names what reads them. (Not where a time limit cuts
    episodes: an env may say is_success only where one ends of itself; before, the trainer
    warned at the first cut that it would count no success.)"""
    if success_fn is not default_success or "is_success" in infos:
        return
    if "outcome" in infos and "outcome_success" in infos:
        return
    warnings.warn(
        f"the env's infos hold neither 'is_success' nor 'outcome' with 'outcome_success', so "
        f"{where} counts no episode as a success; give the env's step infos one of them, or "
        "pass success_fn (docs/policy.md)",
        UserWarning,
        stacklevel=3,
    )


def ending_infos(infos: dict[str, Any], num_envs: int) -> dict[str, Any]:
    """The step infos as the steps that ended reported them.

    Gymnasium's own vector envs in SameStep mode (``SyncVectorEnv``, ``AsyncVectorEnv``) return
    the reset's info for a sub-env whose episode ended, and move the ending step's info into
    ``infos["final_info"]`` (a batched info, rows marked by ``infos["_final_info"]``); envs that
    report the ending step at the top level (gatetrace's own) have no ``final_info``. Here each
    entry of ``final_info`` replaces the top-level one in the rows it marks, so a success flag
    or a reward component is read from the step that ended either way.
    """
    final, mask = infos.get("final_info"), infos.get("_final_info")
    if final is None:
        return infos
    try:
        rows = None if mask is None else np.asarray(mask, dtype=bool)
    except (TypeError, ValueError):
        rows = None
    if not isinstance(final, dict) or rows is None or rows.shape != (num_envs,):
        # (before, such an info was passed over, and the ending steps' success read from the
        # next episodes' reset infos: every outcome a failure, without a word where they held
        # an is_success of their own)
        got = (
            f"a {type(final).__name__}, not a dict (Gymnasium 0.29 gave one dict per sub-env)"
            if not isinstance(final, dict)
            else "no info['_final_info']"
            if mask is None
            else f"an info['_final_info'] that is not [{num_envs}] flags"
        )
        raise GatetraceError(
            "the env's info['final_info'] must be Gymnasium's dict of per-sub-env arrays, its "
            f"rows marked by info['_final_info'] ([{num_envs}] flags, the sub-envs that ended), "
            f"got {got}: the ending steps' success is read from it"
        )
    out = dict(infos)
    for key, value in final.items():
        if key.startswith("_"):
            continue
        arr = np.asarray(value)
        if arr.shape[:1] != (num_envs,):
            continue
        # (a mask of another form was taken as flags: one of the wrong length, or of 0/1 or
        # text, marked rows that were not the key's)
        given = rows
        if f"_{key}" in final:
            given = checked_mask(final[f"_{key}"], key, num_envs, "info['final_info']")
        mark = rows & given
        base = np.asarray(infos[key]) if key in infos else None
        kept = base is not None and base.shape == arr.shape  # (the other rows' own values)
        merged = np.array(base, copy=True) if kept else np.zeros_like(arr)
        merged[mark] = arr[mark]
        out[key] = merged
        # Gymnasium's mask of the rows that hold the key: the ending step's in the rows that
        # ended (before, the top-level mask, the reset's, was left beside the merged rows)
        top = _mask(infos, key, num_envs)
        if top is not None:  # (one of another form is left for its reader to refuse)
            out[f"_{key}"] = np.where(rows, given, top & kept)
    for key in infos:
        if key in final or key in ("final_obs", "final_info") or key.startswith("_"):
            continue
        if f"_{key}" in infos:  # (a key of the reset infos alone: the ending steps gave none)
            top = _mask(infos, key, num_envs)
            if top is not None:
                out[f"_{key}"] = top & ~rows
    return out


def checked_mask(mask: Any, key: str, num_envs: int, within: str = "info") -> np.ndarray:
    """Gymnasium's mask ``{within}["_" + key]`` of the sub-envs whose info held ``key`` (the
    ``within`` of the step's ``info``, or of its ``info['final_info']``), as ``[num_envs]``
    flags, or one error naming it: a mask of another form (another length, not boolean) does
    not say which rows hold the key."""
    try:
        flags = np.asarray(mask)
    except (TypeError, ValueError):
        flags = None
    if flags is None or flags.shape != (num_envs,) or flags.dtype != np.bool_:
        got = "no flags" if flags is None else f"shape {flags.shape} of {flags.dtype}"
        raise GatetraceError(
            f"the env's {within}['_{key}'] must be Gymnasium's mask of the sub-envs that gave "
            f"{within}['{key}'], [{num_envs}] flags, got {got}"
        )
    return flags


def _mask(infos: dict[str, Any], key: str, num_envs: int) -> np.ndarray | None:
    """Gymnasium's mask ``infos["_" + key]`` of the sub-envs whose info held ``key``, as
    ``[num_envs]`` flags (all where the env gives no mask), or None for a mask of another
    form."""
    if f"_{key}" not in infos:
        return np.ones(num_envs, dtype=bool)
    mask = infos[f"_{key}"]
    if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (num_envs,):
        return None
    return mask


#: How to make a SameStep vector env of one's own ``gym.Env`` (the trainer's messages say it).
SAME_STEP_HOW = (
    "gymnasium.vector.SyncVectorEnv([make_env] * n, autoreset_mode="
    "gymnasium.vector.AutoresetMode.SAME_STEP), or gymnasium.make_vec(env_id, n, "
    'vectorization_mode="sync", vector_kwargs={"autoreset_mode": '
    "gymnasium.vector.AutoresetMode.SAME_STEP})"
)


def checked_observation(
    obs: Any,
    num_envs: int,
    groups: GroupSpec,
    when: str,
    rows: np.ndarray | None = None,
    row: str = "sub-env",
) -> np.ndarray:
    """The env's batched observation as float32 ``[num_envs, obs_dim]``, or one error naming
    what is wrong: not numbers, another shape (a single env's observation, one that disagrees
    with the observation space), or a NaN or infinite entry (its sub-env, its index and its
    group) among ``rows`` (default all; the other rows' non-finite entries are returned as 0,
    since the policy, whose outputs for them are not used, refuses them). ``when`` says where
    (``"at the reset"``, ``"at env step 1,024"``), followed by ``of {row} {i}`` for a bad
    entry. (Before, a wrong shape was a RuntimeError of a tensor copy inside the trainer's
    step loop, and a NaN the policy's error, which did not say that it came from the env.)
    """
    d = groups.obs_dim
    try:
        # (an entry beyond float32's range becomes inf and is named below: without the
        # errstate NumPy's overflow RuntimeWarning came first, or alone for a finished row)
        with np.errstate(over="ignore"):
            o = np.asarray(obs, dtype=np.float32)
    except (TypeError, ValueError):
        raise GatetraceError(
            f"the env returned an observation {when} that is not an array of numbers "
            f"({type(obs).__name__}); the policy takes [{num_envs}, {d}] (one flat Box "
            "observation per sub-env)"
        ) from None
    if o.shape != (num_envs, d):
        single = " (one env's observation: a vector env returns one row per sub-env)"
        raise GatetraceError(
            f"the env returned observations of shape {o.shape} {when}; the policy takes "
            f"[{num_envs}, {d}], one flat observation of {d} entries per sub-env (the env's "
            f"observation space says so too: check what its reset and step return)"
            + (single if o.shape == (d,) else "")
        )
    finite = np.isfinite(o)
    if finite.all():  # (the per-step case: one pass over the batch)
        return o
    bad = ~finite
    if rows is not None:
        bad &= np.asarray(rows, dtype=bool)[:, None]
    if bad.any():
        i, j = (int(v) for v in np.argwhere(bad)[0])
        g = groups.group_of(j)
        given = float(np.asarray(obs, dtype=np.float64)[i, j])
        what = (  # (a float64 entry beyond float32's range was named as the env's inf)
            f"an observation entry ({given:g}) beyond float32's range (±3.4e38), which the "
            "policy computes in,"
            if np.isfinite(given)
            else f"a non-finite observation ({o[i, j]})"
        )
        raise GatetraceError(
            f"the env returned {what} {when} of {row} {i}, in entry {j} (group {g.name!r}, "
            f"entries [{g.start}, {g.stop})); the policy needs finite observations"
        )
    # the rows not looked at (finished, their outputs unused) go to the policy with 0 where
    # not finite: its own check refused them (a NextStep env's last observation of a crash)
    return np.where(finite, o, np.float32(0))


def _checked_final_obs(
    final_obs: Any, idx: np.ndarray, num_envs: int, groups: GroupSpec, step: int
) -> np.ndarray:
    """The rows ``idx`` (the sub-envs whose episodes a time limit cut at env step ``step``) of
    the env's ``info['final_obs']`` as float32 ``[len(idx), obs_dim]``, or one error naming the
    first of them whose row is wrong, the step, and what was expected and given: a
    ``[num_envs, obs_dim]`` array of another shape or not of numbers, or in a sequence of rows
    (Gymnasium's SameStep vector envs: an object array, None where no episode ended) a row that
    is missing, None, of another shape or not of numbers; or a NaN, infinite or beyond float32
    entry (its index and group). Only these rows are looked at, the others are not used.
    (Before, a wrong shape was the network's shape error of a one-row batch, a missing row an
    IndexError or KeyError, and a None row or an entry beyond float32 a "non-finite" one.)
    """
    d = groups.obs_dim

    def refused(i: int, problem: str) -> GatetraceError:
        return GatetraceError(
            f"the env cut environment {i}'s episode by a time limit (truncated) at env step "
            f"{step:,} but its info['final_obs'] {problem}: the trainer bootstraps the value of "
            f"the episode's last observation from it, {d} finite numbers as the observation "
            "space says, one row per sub-env (the run's newest checkpoint is as it was)"
        )

    if isinstance(final_obs, np.ndarray) and final_obs.dtype != object:
        if final_obs.shape != (num_envs, d):
            raise refused(int(idx[0]), f"has shape {final_obs.shape}, not ({num_envs}, {d})")
        if final_obs.dtype.kind not in "biuf":
            raise refused(int(idx[0]), f"holds {final_obs.dtype} values, not numbers")
        given = final_obs[idx]
    else:
        picked = []
        for i in (int(v) for v in idx):
            try:
                row = final_obs[i]
            except (IndexError, KeyError, TypeError):
                raise refused(i, f"({type(final_obs).__name__}) has no row {i}") from None
            if row is None:
                raise refused(i, f"row {i} is None")
            try:
                row = np.asarray(row)
            except ValueError:  # (ragged nested lists)
                raise refused(i, f"row {i} is not an array of numbers") from None
            if row.shape != (d,):
                raise refused(i, f"row {i} has shape {row.shape}, not ({d},)")
            if row.dtype.kind not in "biuf":
                raise refused(i, f"row {i} holds {row.dtype} values, not numbers")
            picked.append(row)
        given = np.stack(picked)
    with np.errstate(over="ignore"):  # (beyond float32's range: named below)
        rows = np.asarray(given, dtype=np.float32)
    finite = np.isfinite(rows)
    if not finite.all():
        k, j = (int(v) for v in np.argwhere(~finite)[0])
        g = groups.group_of(j)
        value = float(np.asarray(given[k, j], dtype=np.float64))
        what = (
            f"{value:g}, beyond float32's range (±3.4e38), which the policy computes in"
            if math.isfinite(value)
            else f"not finite ({rows[k, j]})"
        )
        raise refused(
            int(idx[k]),
            f"row {int(idx[k])}, entry {j} (group {g.name!r}, entries [{g.start}, {g.stop})), "
            f"is {what}",
        )
    return rows


def checked_success(flags: Any, num_envs: int, when: str) -> np.ndarray:
    """What a ``success_fn`` returned as ``[num_envs]`` booleans, or one error: another shape
    (a single flag was an IndexError deep in the trainer's episode count)."""
    ok = np.asarray(flags)
    if ok.shape != (num_envs,):
        raise GatetraceError(
            f"success_fn must return [{num_envs}] booleans, one per sub-env, got shape "
            f"{ok.shape} {when}"
        )
    _refuse_text(ok, f"what success_fn returned {when}")
    return ok.astype(bool)


def reward_component_names(env: Any) -> tuple[str, ...]:
    """The names of the columns of the vector env's ``info["reward_components"]``: its
    ``reward_components`` attribute (``UrbanDroneVectorEnv``'s :data:`REWARD_COMPONENTS`), that
    of the env its vector wrappers wrap, or, for a ``SyncVectorEnv``, its first sub-env's
    (through the sub-env's wrappers); ``()`` where none names them (an ``AsyncVectorEnv``'s
    sub-envs live in worker processes, which an attribute's absence there would shut down).

    Names that are not distinct texts (:func:`~gatetrace.train.metrics.reward_tags`) are one
    error naming the env's attribute.
    """
    base = getattr(env, "unwrapped", env)
    names = getattr(env, "reward_components", None)
    if names is None:
        names = getattr(base, "reward_components", None)
    if names is None and isinstance(base, gym.vector.SyncVectorEnv) and base.envs:
        try:
            names = base.envs[0].get_wrapper_attr("reward_components")
        except AttributeError:
            names = None
    if names is None:
        return ()
    try:
        names = tuple(names) if not isinstance(names, str | bytes) else names
        reward_tags(names)
    except (TypeError, GatetraceError) as exc:
        raise GatetraceError(
            f"the env's reward_components must name the columns of its "
            f"info['reward_components'], distinct texts, got {names!r}"
            + (f" ({exc})" if isinstance(exc, GatetraceError) else "")
        ) from None
    return names


def checked_components(
    infos: dict[str, Any], names: tuple[str, ...], num_envs: int, when: str
) -> np.ndarray:
    """``infos["reward_components"]`` as ``[num_envs, len(names)]`` float64, one row per
    sub-env and one column per name, or one error naming the shape given (a row of another
    length was summed into another component's return, or broadcast over all of them) or the
    sub-env that gave none (Gymnasium's ``_reward_components`` mask: its return would lack
    that step)."""
    raw = infos["reward_components"]
    try:
        arr = np.asarray(raw)
    except (TypeError, ValueError):  # (rows of unequal lengths)
        arr = None
    want = f"[{num_envs}, {len(names)}]"
    if arr is None or arr.dtype.kind not in "iuf" or arr.shape != (num_envs, len(names)):
        got = "rows of unequal lengths" if arr is None else f"shape {arr.shape} of {arr.dtype}"
        raise GatetraceError(
            f"the env's info['reward_components'] {when} must be {want} numbers (one row per "
            f"sub-env, one column per name of its reward_components: {', '.join(names)}), "
            f"got {got}"
        )
    if "_reward_components" in infos:
        given = checked_mask(infos["_reward_components"], "reward_components", num_envs)
        if not given.all():
            raise GatetraceError(
                f"sub-env {int(np.flatnonzero(~given)[0])} gave no info['reward_components'] "
                f"{when} (info['_reward_components']): the trainer sums them into each "
                "component's episode return, so every sub-env must give them at every step"
            )
    return arr.astype(np.float64, copy=False)


def checked_ends(
    terminated: Any, truncated: Any, num_envs: int, when: str, who: str = "the trainer"
) -> tuple[np.ndarray, np.ndarray]:
    """The env's ``terminated`` and ``truncated`` flags as ``[num_envs]`` booleans each, or one
    error naming the shapes given and ``who`` needs them. (A single flag, or one of shape
    ``(1,)``, was broadcast over all sub-envs by ``terminated | truncated`` and the buffer's
    copy: every episode taken for ended, its recurrent state reset, while the env flew on;
    another length an error of numpy or torch. Flags of text or NaN, which NumPy reads as
    true, ended every episode at once: one error too.)"""
    for name, flags in (("terminated", terminated), ("truncated", truncated)):
        _refuse_text(flags, f"the env's {name} {when}", "episode-end flags", "an episode's end")
    term, trunc = np.asarray(terminated, dtype=bool), np.asarray(truncated, dtype=bool)
    if term.shape != (num_envs,) or trunc.shape != (num_envs,):
        raise GatetraceError(
            f"the env returned terminated and truncated flags of shapes {term.shape} and "
            f"{trunc.shape} {when}; {who} needs one of each per sub-env, shape "
            f"({num_envs},)"
        )
    return term, trunc


#: Gymnasium's results of ``step`` and ``reset``, and how an env of the old Gym API (before
#: Gymnasium's 0.26 one) returns them instead of its own.
_OLD_API = {
    "step": (
        "5, (obs, reward, terminated, truncated, info)",
        "an env of the old Gym API's 4, (obs, reward, done, info), returns done as terminated "
        "(the episode ended) and truncated (a time limit cut it)",
    ),
    "reset": (
        "2, (obs, info)",
        "an env of the old Gym API, whose reset returned the observation alone, returns it "
        "with an info dict",
    ),
}


def _old_api(call: str, who: str, when: str, got: str) -> GatetraceError:
    want, how = _OLD_API[call]
    return GatetraceError(
        f"the env's {call} returned {got} {when}; {who} takes Gymnasium's {want}: {how}"
    )


def _gymnasium_unpack(exc: ValueError, want: int) -> str | None:
    """What a sub-env's step or reset returned where a Gymnasium vector env (its own code, the
    innermost frame of ``exc``) could not unpack it into the ``want`` values it takes, as
    Python's message says it ("4 values"); None for any other ``ValueError``."""
    text = str(exc)
    few = f"not enough values to unpack (expected {want}, got "
    if text.startswith(few) and text.endswith(")"):
        got = f"{text[len(few) : -1]} values"
    elif text.startswith(f"too many values to unpack (expected {want}"):
        got = f"more than {want} values"
    else:
        return None
    tb = exc.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    parts = Path(tb.tb_frame.f_code.co_filename).parts if tb is not None else ()
    return got if "gymnasium" in parts and "vector" in parts else None


def reset_env(env: Any, seed: int, when: str = "at the reset", who: str = "the trainer") -> Any:
    """``env.reset(seed=seed)``'s observation, or one error where the env (or a sub-env of a
    Gymnasium vector env) returns something else than Gymnasium's ``(obs, info)``: the old Gym
    API's observation alone (before, a ValueError of unpacking, or for 2 sub-envs the first
    row taken for the batch)."""
    try:
        result = env.reset(seed=seed)
    except ValueError as exc:
        got = _gymnasium_unpack(exc, 2)
        if got is None:
            raise
        raise _old_api("reset", who, when, f"{got} in a sub-env") from None
    _of_length(result, 2, "reset", who, when)
    return result[0]


def _of_length(result: Any, k: int, call: str, who: str, when: str) -> None:
    """One error of the old API where ``result`` of the env's ``call`` is no tuple of ``k``."""
    if not isinstance(result, tuple | list) or len(result) != k:
        got = (
            f"{len(result)} values"
            if isinstance(result, tuple | list)
            else f"an object of type {type(result).__name__}"
        )
        raise _old_api(call, who, when, got)


def step_env(
    env: Any, actions: np.ndarray, when: str, who: str = "the trainer"
) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
    """``env.step(actions)`` as Gymnasium's ``(obs, reward, terminated, truncated, info)``, or
    one error naming what the env (or a sub-env of a Gymnasium vector env) returned instead: the
    old Gym API's 4 values, or infos that are not one dict (the old vector API's list of one
    dict per sub-env). (Before, a ValueError of unpacking, or an AttributeError on the list.)"""
    try:
        result = env.step(actions)
    except ValueError as exc:
        got = _gymnasium_unpack(exc, 5)
        if got is None:
            raise
        raise _old_api("step", who, when, f"{got} in a sub-env") from None
    _of_length(result, 5, "step", who, when)
    info = result[4]
    if not isinstance(info, dict):
        raise GatetraceError(
            f"the env's step returned infos of type {type(info).__name__} {when}; {who} reads "
            "one dict of per-sub-env arrays, as Gymnasium's vector envs return (not the old "
            "vector API's list of one dict per sub-env)"
        )
    return tuple(result)  # type: ignore[return-value]


def fitting_sizes(ppo: PPOConfig, num_envs: int) -> tuple[int, int]:
    """The ``buffer_size`` and ``batch_size`` of ``ppo`` for ``num_envs`` sub-envs: ``num_envs ×
    time_horizon``, and the largest whole number of sequences up to ``ppo.batch_size`` that
    divides it (what the refusal of another number of sub-envs names; a batch_size that did
    not divide the buffer was the next refusal)."""
    fits, step = num_envs * ppo.time_horizon, ppo.sequence_length
    batch = max(b for b in range(step, min(ppo.batch_size, fits) + 1, step) if fits % b == 0)
    return fits, batch


def _check_vector(env: Any, want: str) -> None:
    """Refuse what is not a Gymnasium vector env (``want`` says what the trainer needs), saying
    how to make one of a single ``gym.Env`` (a gym.Env was an AttributeError on ``num_envs``,
    an SB3 VecEnv one later)."""
    if not (hasattr(env, "num_envs") and hasattr(env, "single_observation_space")):
        single = "a single gym.Env, " if isinstance(env, gym.Env) else ""
        raise GatetraceError(
            f"the trainer needs {want}, got {single}{type(env).__name__}; make one of your env "
            f"with {SAME_STEP_HOW}"
        )


def _check_eval_autoreset(env: Any) -> None:
    """Refuse an eval env that does not reset its finished sub-envs (Disabled autoreset) or
    names an autoreset mode Gymnasium does not know. The greedy evaluation steps all sub-envs
    until each has ended one episode and reads only that one, so NextStep and SameStep both
    work (and an env that names no mode); a Disabled Gymnasium vector env fails its own
    assertion when a finished sub-env is stepped again, at the first metrics row."""
    mode = getattr(env, "metadata", {}).get("autoreset_mode")
    if mode is None:
        return
    try:
        disabled = gym.vector.AutoresetMode(mode) == gym.vector.AutoresetMode.DISABLED
    except ValueError:
        disabled = True
    if disabled:
        raise GatetraceError(
            "the greedy evaluation needs an eval env that resets its finished sub-envs "
            "(NextStep or SameStep autoreset, its metadata['autoreset_mode']), got "
            f"{getattr(mode, 'value', mode)!r}; e.g. {SAME_STEP_HOW}"
        )


def check_compute(train: TrainConfig) -> torch.device:
    """The device a run of ``train`` trains on, after refusing one that is not there and
    bfloat16 on a CPU without its instructions: what ``gatetrace train`` checks before it
    records demonstrations or builds an env (minutes, both)."""
    device = resolve_device("train", train.device)
    if train.precision == "bfloat16" and device.type == "cpu":
        if not _device.cpu_has_bfloat16():
            raise GatetraceError(
                "train precision 'bfloat16' needs a CPU with AVX-512 BF16 or AMX "
                "instructions; this one has neither, use 'float32'"
            )
    return device


def _action_start(env: gym.vector.VectorEnv) -> np.ndarray:
    """``[A]`` int64: the first action of each axis of the env's MultiDiscrete space (its
    ``start``, 0 unless the space says otherwise), added to the policy's choice indices."""
    space = env.single_action_space
    return np.asarray(getattr(space, "start", 0), dtype=np.int64).reshape(-1)


def linear_schedule(initial: float, minimum: float, step: int, total: int) -> float:
    """ML-Agents' linear decay: ``initial`` at step 0 down to ``minimum`` at ``total`` (the
    trainer reads it at the step count that includes the buffer an update trains on)."""
    frac = min(max(step / total, 0.0), 1.0)
    return (initial - minimum) * (1.0 - frac) + minimum


class EndBeforeCheckpoint(GatetraceError):
    """:meth:`Trainer.load_checkpoint` of a checkpoint past the run's ``total_steps``."""

    def __init__(self, message: str, env_steps: int) -> None:
        super().__init__(message)
        self.env_steps = env_steps


class UpdateStats(NamedTuple):
    """Means over the minibatches of one update."""

    policy_loss: float
    value_loss: float
    entropy: float
    approx_kl: float
    clip_fraction: float
    learning_rate: float
    epsilon: float
    beta: float
    bc_loss: float = math.nan
    """Mean cloning loss −log π(a_demo | o_demo) (NaN without demonstrations)."""
    bc_strength: float = 0.0


class _Buffer:
    """Rollout storage ``[T, N, ...]``, allocated once and reused by every update."""

    def __init__(
        self, steps: int, n: int, obs_dim: int, n_axes: int, seq: int, state_shape, device
    ) -> None:
        z = {"device": device}
        self.obs = torch.zeros(steps, n, obs_dim, **z)
        self.starts = torch.zeros(steps, n, dtype=torch.bool, **z)  # (bools: see next_start)
        self.actions = torch.zeros(steps, n, n_axes, dtype=torch.long, **z)
        self.log_probs = torch.zeros(steps, n, **z)
        self.values = torch.zeros(steps, n, **z)
        self.rewards = torch.zeros(steps, n, **z)
        self.dones = torch.zeros(steps, n, **z)
        chunks = steps // seq
        self.h0 = torch.zeros(chunks, *state_shape, **z)
        self.c0 = torch.zeros(chunks, *state_shape, **z)


class _Sequences(NamedTuple):
    """A buffer cut into whole sequences (``Trainer.sequences``)."""

    obs: torch.Tensor
    starts: torch.Tensor
    actions: torch.Tensor
    old_logp: torch.Tensor
    old_v: torch.Tensor
    adv: torch.Tensor
    ret: torch.Tensor
    h0: torch.Tensor
    c0: torch.Tensor


def _to_sequences(x: torch.Tensor, seq: int) -> torch.Tensor:
    """``[T, N, ...]`` → ``[L, (T/L)·N, ...]``: sequence s = chunk · N + env."""
    steps, n = x.shape[:2]
    chunks = steps // seq
    y = x.reshape(chunks, seq, n, *x.shape[2:]).transpose(0, 1)
    return y.reshape(seq, chunks * n, *x.shape[2:])


class Trainer:
    """Recurrent PPO for a :class:`GroupGatedPolicy` on a batched ``VectorEnv``.

    Args:
        env: vector env with ``num_envs == ppo.num_envs``, a flat Box observation of
            ``policy.obs_dim`` entries and a MultiDiscrete action space matching
            ``policy.action_nvec``; SAME_STEP autoreset (the observation returned with a final
            step is the next episode's first). An env that names its reward components
            (:func:`reward_component_names`) and gives them as ``info["reward_components"]``
            ``[N, C]`` has each one's mean episode return logged as ``Reward/<Component>``.
        config: the run's configuration.
        run_dir: the run folder (config.json, metrics.csv, tb/, checkpoints/, model files).
        success_fn: how to read success of a finished episode from the infos.
        progress: show a rich progress bar.
    """

    def __init__(
        self,
        env: gym.vector.VectorEnv,
        config: RunConfig,
        run_dir: str | os.PathLike[str],
        success_fn: SuccessFn = default_success,
        progress: bool = False,
        demos: Demos | None = None,
        eval_env: gym.vector.VectorEnv | None = None,
    ) -> None:
        if not isinstance(config, RunConfig):  # (an AttributeError of config.policy)
            raise GatetraceError(
                "the trainer's config must be a RunConfig(policy, ppo, train) "
                f"(gatetrace.train.config), got {type(config).__name__}"
            )
        if not isinstance(run_dir, str | os.PathLike) or str(run_dir) == "":
            raise GatetraceError(  # (None was a TypeError of pathlib; "" the current folder)
                f"the trainer's run_dir must be a folder path, got {run_dir!r}"
            )
        self.env, self.config, self.run_dir = env, config, Path(run_dir)
        self.success_fn, self.show_progress = success_fn, progress
        p, o, r = config.policy, config.ppo, config.train
        self._check_env(env)
        self._start = _action_start(env)
        set_compute_threads(r.threads)
        self.device = check_compute(r)
        self._bf16 = r.precision == "bfloat16"
        torch.manual_seed(r.seed)
        self.policy = GroupGatedPolicy(p).to(self.device)
        # (the start its envs add to each choice: rollout_env refuses another env's, as for a
        # policy loaded from the run's files)
        self.policy.action_start = tuple(int(v) for v in self._start_per_axis())
        # fused: one kernel per step for all parameters (PyTorch >= 2.4 on the CPU too)
        self.optimizer = torch.optim.Adam(
            self.policy.parameters(), lr=o.learning_rate, eps=1e-8, fused=True
        )
        self.gen = torch.Generator(device=self.device).manual_seed(r.seed)
        n = o.num_envs
        state_shape = (p.lstm_layers, n, p.lstm_hidden)
        self.buf = _Buffer(
            o.time_horizon, n, p.obs_dim, len(p.action_nvec), o.sequence_length, state_shape,
            self.device,
        )  # fmt: skip
        if eval_env is not None and not r.eval_episodes:  # (before what it is: none is needed)
            raise GatetraceError("an eval_env was given but train eval_episodes is 0")
        if eval_env is not None:  # (a gym.Env was an AttributeError on num_envs)
            _check_vector(eval_env, f"an eval env of train eval_episodes = {r.eval_episodes}")
            if getattr(eval_env, "unwrapped", eval_env) is getattr(env, "unwrapped", env):
                # (its resets moved the training episodes on under the rollout's observations)
                raise GatetraceError(
                    "the eval_env is the training env itself (or wraps it): the evaluation "
                    "would reset the episodes the rollouts are flying; give it an env of its own"
                )
        if r.eval_episodes and (eval_env is None or eval_env.num_envs != r.eval_episodes):
            raise GatetraceError(
                f"train eval_episodes is {r.eval_episodes}: give an eval_env with that many "
                "environments"
            )
        if eval_env is not None:  # now, not at the first metrics row
            self._check_spaces(eval_env, "eval env")
            _check_eval_autoreset(eval_env)
        self.eval_env = eval_env if r.eval_episodes else None
        self._eval_rate = math.nan  # the latest greedy evaluation's success rate
        self._eval_now = False  # it was made at this update's metrics row
        self._eval_reached: dict[str, Any] | None = None  # the first at the threshold
        self._demo, self._demo_returns, self._demo_known = self._demo_sequences(demos)
        self._pretrained = False  # the cloning-only steps before the first rollout are done
        self._pretrain_loss: tuple[float, float] | None = None
        self._relabelled: float | None = None  # share of demonstration steps bc_relabel changed
        # the env's reward components (each logged as Reward/<Component>; none where the env
        # names none, or its first step's info holds none)
        self._reward_names = reward_component_names(env)
        self._reward_tags = reward_tags(self._reward_names)
        self._components_given: bool | None = None  # (decided at the first step)
        self.tracker = EpisodeTracker(n, r.rolling_window, len(self._reward_names))
        self.update_count = 0
        self.env_steps = 0
        self.wall_time = 0.0  # seconds of training, summed over resumed pieces
        self._period_stats: list[UpdateStats] = []
        self._period_gates: list[torch.Tensor] = []
        self._next_summary = r.summary_freq
        self._next_checkpoint = r.checkpoint_interval
        # start curriculum: the current reach and the episode count when it began
        self.reach = r.curriculum_start if r.curriculum else 1.0
        self._level_start = 0
        # whether each env's episode in flight began at the current reach (one begun before a
        # level-up ends at the reach it started at: its ending is not one of the new level's)
        self._at_reach = np.ones(n, dtype=bool)
        self._stopped_early = False  # stop_at_rolling or stop_at_eval ended the run
        self._resumed = False  # load_checkpoint has restored a checkpoint
        self._saved = False  # this trainer has written a checkpoint of its own
        self.stop_requested = False  # Ctrl-C or SIGTERM came during the last train()
        self.stop_signal: int | None = None  # which of them came first (signal.SIGINT, …)
        if r.curriculum and not callable(getattr(env, "set_start_reach", None)):
            raise GatetraceError(
                "the start curriculum needs an env with set_start_reach (e.g. UrbanDroneVectorEnv)"
            )
        if r.curriculum:  # now: an env that cannot start there says so before the pretraining
            self._set_env_reach()

    # ----------------------------------------------------------------- set-up
    def _check_env(self, env: gym.vector.VectorEnv) -> None:
        o = self.config.ppo
        _check_vector(
            env, f"a Gymnasium VectorEnv of ppo buffer_size / time_horizon = {o.num_envs} sub-envs"
            " with SameStep autoreset",
        )  # fmt: skip
        if env.num_envs != o.num_envs:
            fits, batch = fitting_sizes(o, env.num_envs)
            also = (
                "" if batch == o.batch_size else f" and batch_size to {batch:,}, which divides it"
            )
            raise GatetraceError(
                f"the vector env has {env.num_envs} environments but ppo buffer_size / "
                f"time_horizon = {o.num_envs}: make it with {o.num_envs} sub-envs, or set ppo "
                f"buffer_size to {env.num_envs} × time_horizon = {fits:,}{also}"
            )
        mode = getattr(env, "metadata", {}).get("autoreset_mode")
        try:
            same_step = gym.vector.AutoresetMode(mode) == gym.vector.AutoresetMode.SAME_STEP
        except ValueError:
            same_step = False
        if not same_step:
            # NextStep would put a fake transition (final obs → reset, reward 0) in the buffer
            # and give no final_obs to bootstrap time limits from
            wrapper = next(  # (the innermost one)
                (
                    type(w).__name__
                    for w in reversed(wrapper_chain(env))
                    if isinstance(w, gym.vector.VectorObservationWrapper)
                ),
                None,
            )
            also = (  # (Gymnasium refuses those on a SameStep env: a way out of the circle)
                f"; the vector env's {wrapper}, an observation wrapper of the vector env, takes "
                "no SameStep env (Gymnasium leaves its final_obs unchanged): wrap each sub-env "
                f"instead (gymnasium.wrappers.{wrapper}, where there is one)"
                if wrapper is not None
                else ""
            )
            raise GatetraceError(
                "the trainer needs a vector env with SameStep autoreset (its "
                f"metadata['autoreset_mode']), got {mode!r}; e.g. "
                "UrbanDroneVectorEnv(..., autoreset_mode='SameStep'), and for an env of your "
                f"own {SAME_STEP_HOW} (Gymnasium's default is NextStep){also}"
            )
        self._check_spaces(env, "env")

    def _check_spaces(self, env: gym.vector.VectorEnv, what: str) -> None:
        """Refuse an env (``what``: ``env``, ``eval env``) whose spaces the policy does not fit,
        saying which setting to change."""
        p = self.config.policy
        obs_space = env.single_observation_space
        if not isinstance(obs_space, gym.spaces.Box) or obs_space.shape != (p.obs_dim,):
            hint = (
                f"; the grouping covers {p.obs_dim}: give PolicyConfig.groups a GroupSpec of "
                "your observation (policy_preset(name, groups=...)), every entry in one group"
                if isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1
                else f" ({flatten_hint(obs_space)})"
            )
            raise GatetraceError(
                f"the {what}'s observation space must be a flat Box of {p.obs_dim} entries to "
                f"match the grouping, got {space_text(obs_space)}{hint}"
            )
        act_space = env.single_action_space
        if not isinstance(act_space, gym.spaces.MultiDiscrete) or tuple(
            act_space.nvec.tolist()  # (nested lists for a 2-D space, unequal too)
        ) != tuple(p.action_nvec):
            raise GatetraceError(
                f"the {what}'s action space must be MultiDiscrete({list(p.action_nvec)}), "
                f"got {space_text(act_space)}{action_space_hint(act_space)}"
            )

    def _checked_obs(self, obs: Any, when: str) -> np.ndarray:
        """The env's observation ``[N, obs_dim]`` float32 (:func:`checked_observation`)."""
        return checked_observation(obs, self.config.ppo.num_envs, self.config.policy.groups, when)

    def _demo_sequences(
        self, demos: Demos | None
    ) -> tuple[tuple[torch.Tensor, ...] | None, torch.Tensor | None, torch.Tensor | None]:
        """The demonstration stream cut into ``[L, S, ...]`` sequences (obs, actions, starts),
        their discounted returns ``[L, S]`` (None without rewards, or when a time limit cut
        every episode) and 1 where the return is whole, 0 on the steps of an episode cut by a
        time limit (None when all are whole); all None when cloning is off. Each sequence
        begins from a zero recurrent state."""
        r, p = self.config.train, self.config.policy
        if r.demos is None:
            if demos is not None:
                raise GatetraceError("demonstrations were given but train demos is not set")
            return None, None, None
        if demos is None:
            raise GatetraceError(f"train demos is {r.demos!r} but no demonstrations were given")
        demos.check_for(p.obs_dim, tuple(p.action_nvec))
        L = self.config.ppo.sequence_length
        arrays = demo_sequences(demos, L)
        tensors = tuple(torch.from_numpy(x).to(self.device) for x in arrays)
        tensors = (*tensors[:2], tensors[2].bool())  # (the starts as bools: see next_start)
        if demos.rewards is None:
            return tensors, None, None
        returns = time_first(discounted_returns(demos, self.config.ppo.gamma), L)
        known = time_first(demos.returns_known.astype(np.float32), L)
        if not known.any():  # (no episode's return is whole: nothing to fit the value to)
            return tensors, None, None
        weights = None if known.all() else torch.from_numpy(known).to(self.device)
        return tensors, torch.from_numpy(returns).to(self.device), weights

    def _bc_strength(self) -> float:
        """The cloning weight of the update on the buffer just collected, decayed at the step
        count with this buffer, as the learning rate, ε and β are (:meth:`_schedules`): the
        update on the k-th buffer at k · ``buffer_size`` steps, 0 from ``bc_steps`` on."""
        r = self.config.train
        if self._demo is None:
            return 0.0
        if r.bc_steps == 0:
            return r.bc_strength
        step = self.env_steps + self.config.ppo.buffer_size
        return linear_schedule(r.bc_strength, 0.0, step, r.bc_steps)

    def _bc_loss(self, count: int, with_value: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """``(cloning, value)`` losses over ``count`` demonstration sequences drawn at random:
        the mean −log π(a | o), and with ``with_value`` (and rewards in the demonstrations) the
        mean squared error of V against the demonstrated episodes' discounted returns, over the
        steps whose return is whole (not those of an episode cut by a time limit; else 0)."""
        obs, act, starts = self._demo
        idx = torch.randint(obs.shape[1], (count,), generator=self.gen, device=self.device)
        with self._autocast():
            out = self.policy(obs[:, idx], self.policy.initial_state(count), starts[:, idx])
        nll = -dist.log_prob(out.logits, act[:, idx]).mean()
        value = torch.zeros((), device=self.device)
        if with_value and self._demo_returns is not None:
            err = out.value - self._demo_returns[:, idx]
            if self._demo_known is None:
                value = (err * err).mean()
            else:
                w = self._demo_known[:, idx]
                value = (w * err * err).sum() / w.sum().clamp(min=1.0)
        return nll, value

    def pretrain(self) -> tuple[float, float]:
        """``bc_pretrain_steps`` gradient steps on the cloning loss alone; then, when the
        demonstrations hold rewards, half as many on the value head alone (the rest of the
        network frozen), fitting it to the demonstrated episodes' discounted returns (those
        that ended in a terminal state: a time limit's cut leaves the return unknown), so that
        the first PPO updates do not follow a random critic's advantages, and its large errors
        do not reshape the shared layers. Returns the cloning loss's mean over the first and the
        last 100 steps."""
        r, o = self.config.train, self.config.ppo
        if self._demo is None:
            raise GatetraceError("cloning pretraining needs demonstrations (train demos)")
        base_lr = o.learning_rate if r.bc_pretrain_lr is None else r.bc_pretrain_lr
        for group in self.optimizer.param_groups:
            group["lr"] = base_lr
        count = o.batch_size // o.sequence_length
        n_value = r.bc_pretrain_steps // 2 if self._demo_returns is not None else 0
        losses = torch.zeros(r.bc_pretrain_steps, device=self.device)
        steps: Any = range(r.bc_pretrain_steps + n_value)
        if self.show_progress:
            from rich.progress import track

            steps = track(steps, description="cloning the demonstrations", console=stderr_console())
        head = set(self.policy.value_head.parameters())
        frozen = [q for q in self.policy.parameters() if q not in head]
        self.policy.train()
        try:
            for k in steps:
                value_phase = k >= r.bc_pretrain_steps
                if r.bc_pretrain_decay and not value_phase:
                    cosine = 0.5 * (1.0 + math.cos(math.pi * k / r.bc_pretrain_steps))
                    for group in self.optimizer.param_groups:
                        group["lr"] = base_lr * cosine
                if k == r.bc_pretrain_steps:
                    for group in self.optimizer.param_groups:
                        group["lr"] = base_lr
                    for q in frozen:
                        q.requires_grad_(False)
                nll, value = self._bc_loss(count, with_value=value_phase)
                self.optimizer.zero_grad(set_to_none=True)
                (value if value_phase else nll).backward()
                if o.max_grad_norm is not None:
                    torch.nn.utils.clip_grad_norm_(self.policy.parameters(), o.max_grad_norm)
                self.optimizer.step()
                if not value_phase:
                    losses[k] = nll.detach()
        finally:
            for q in frozen:
                q.requires_grad_(True)
            self.policy.eval()
        if r.bc_sharpen != 1.0:
            self.policy.scale_action_logits(r.bc_sharpen)
        if r.bc_relabel:
            self._relabel_demos()
        first = min(100, r.bc_pretrain_steps)
        self._pretrained = True
        self._pretrain_loss = (float(losses[:first].mean()), float(losses[-first:].mean()))
        return self._pretrain_loss

    @torch.no_grad()
    def _relabel_demos(self) -> None:
        """Replace the demonstration sequences' actions by the policy's most likely actions on
        them (train ``bc_relabel``); records the share of steps whose action changed."""
        obs, act, starts = self._demo
        new = torch.empty_like(act)
        with self._autocast():
            for s in range(0, obs.shape[1], 256):
                part = slice(s, s + 256)
                n = obs[:, part].shape[1]
                out = self.policy(obs[:, part], self.policy.initial_state(n), starts[:, part])
                new[:, part] = dist.mode(out.logits)
        self._relabelled = float((new != act).any(dim=-1).float().mean())
        self._demo = (obs, new, starts)

    @torch.no_grad()
    def evaluate(self, max_steps: int = 100_000) -> float:
        """Greedy success rate over one episode per eval environment (the same episode seeds
        each call); an episode still running after ``max_steps`` counts as a failure."""
        env = self.eval_env
        if env is None:
            raise GatetraceError("evaluation needs an eval_env (train eval_episodes > 0)")
        n = env.num_envs
        seed = int(np.random.SeedSequence([self.config.train.seed, 0xE7A1]).generate_state(1)[0])
        obs = reset_env(env, seed, "at the reset of the greedy evaluation")
        state = self.policy.initial_state(n)
        start = torch.ones(n, device=self.device)
        finished = np.zeros(n, dtype=bool)
        success = np.zeros(n, dtype=bool)
        first = _action_start(env)  # (the eval env's own MultiDiscrete start)
        with self.policy.frozen_weights(), self._autocast():  # one block, as in collect()
            for k in range(max_steps):
                when = f"at step {k} of the greedy evaluation"
                # (the rows of finished episodes are not looked at: their outputs are unused)
                o = checked_observation(
                    obs, n, self.config.policy.groups, when, ~finished, "eval sub-env"
                )
                x = torch.as_tensor(o, device=self.device)
                out = self.policy(x, state, start)
                state = out.state
                greedy = dist.mode(out.logits).cpu().numpy() + first
                obs, _, terminated, truncated, infos = step_env(env, greedy, when)
                terminated, truncated = checked_ends(terminated, truncated, n, when)
                done = terminated | truncated
                if done.any():
                    ends = ending_infos(infos, n)
                    if terminated.any():  # (a time limit's cut reads no success)
                        warn_if_success_unread(self.success_fn, ends, "the greedy evaluation")
                    ok = checked_success(
                        self.success_fn(ends, terminated, truncated), n,
                        "in the greedy evaluation",
                    )  # fmt: skip
                    new = done & ~finished
                    success[new] = ok[new]
                    finished |= done
                    if finished.all():
                        break
                start = torch.as_tensor(done.astype(np.float32), device=self.device)
        return float(success.mean())

    def _start_segment(self) -> None:
        """Reset all environments (seeded by seed and update count) and the recurrent state."""
        seed = int(
            np.random.SeedSequence([self.config.train.seed, self.update_count]).generate_state(1)[0]
        )
        if self.config.train.curriculum:
            self._set_env_reach()
        obs = reset_env(self.env, seed)
        obs = self._checked_obs(obs, "at the reset")
        n = self.config.ppo.num_envs
        # a copy (torch.tensor always copies): later steps write into it in place, and on the
        # CPU a plain as_tensor would share the env's own observation array
        self.next_obs = torch.tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        # bools, which the policy takes without checking their values (0 or 1) every forward
        self.next_start = torch.ones(n, dtype=torch.bool, device=self.device)
        self.state = self.policy.initial_state(n)
        self.tracker.reset_running()
        self._at_reach[:] = True  # (every episode begins now, at the current reach)

    def _autocast(self) -> torch.autocast:
        """bfloat16 matrix products for ``precision='bfloat16'``, else a no-op context."""
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self._bf16)

    # ----------------------------------------------------------------- rollout
    @torch.no_grad()
    def collect(self) -> None:
        """Fill the buffer with ``time_horizon`` steps of every environment."""
        # one autocast block around all steps (with bfloat16): autocast keeps its bfloat16
        # copies of the parameters until the outermost block ends, instead of casting every
        # weight again at every step
        with self.policy.frozen_weights(), self._autocast():
            self._collect()

    def _collect(self) -> None:
        """The steps of :meth:`collect`, inside its frozen-weights and autocast block."""
        o, b = self.config.ppo, self.buf
        gamma = o.gamma
        gate_sum = torch.zeros(self.config.policy.num_groups, device=self.device)
        for t in range(o.time_horizon):
            if t % o.sequence_length == 0:
                b.h0[t // o.sequence_length].copy_(self.state[0])
                b.c0[t // o.sequence_length].copy_(self.state[1])
            b.obs[t].copy_(self.next_obs)
            b.starts[t].copy_(self.next_start)
            out = self.policy(self.next_obs, self.state, self.next_start)
            action = dist.sample(out.logits, self.gen)
            b.actions[t].copy_(action)
            b.log_probs[t].copy_(dist.log_prob(out.logits, action))
            b.values[t].copy_(out.value)
            gate_sum += out.gates.sum(dim=0)
            self.state = out.state
            # the policy's choices are indices 0 … n−1; a MultiDiscrete start shifts them
            taken = action.cpu().numpy() + self._start
            when = f"at env step {self.env_steps + t * o.num_envs:,}"
            obs, reward, terminated, truncated, infos = step_env(self.env, taken, when)
            terminated, truncated = checked_ends(terminated, truncated, o.num_envs, when)
            done = terminated | truncated
            given = reward
            with np.errstate(over="ignore"):  # (beyond float32's range: named below)
                reward = np.asarray(reward, dtype=np.float32)
            if reward.shape != (o.num_envs,):
                # (a vector reward failed in a tensor copy with a size mismatch)
                raise GatetraceError(
                    f"the env returned rewards of shape {reward.shape}; the trainer needs one "
                    f"scalar reward per environment, shape ({o.num_envs},): scalarise a vector "
                    "reward first (UrbanDroneVectorEnv: reward_mode='scalar', the default)"
                )
            if not np.isfinite(reward).all():
                # one NaN would spread through GAE into every weight, and the run go on with it
                i = int(np.flatnonzero(~np.isfinite(reward))[0])
                raw = float(np.asarray(given, dtype=np.float64).reshape(-1)[i])
                what = (  # (a float64 reward beyond float32's range was named as the env's inf)
                    f"a reward ({raw:g}) beyond float32's range (±3.4e38), which the trainer "
                    "computes in,"
                    if np.isfinite(raw)
                    else f"a non-finite reward ({reward[i]})"
                )
                raise GatetraceError(
                    f"the env returned {what} for environment {i} at env step "
                    f"{self.env_steps + t * o.num_envs:,}; the trainer needs finite rewards "
                    "(the run's newest checkpoint is as it was)"
                )
            b.rewards[t].copy_(torch.from_numpy(reward))
            if done.any():
                ends = ending_infos(infos, len(done))
                if terminated.any():  # (as the rollout: a time limit's cut reads no success)
                    warn_if_success_unread(self.success_fn, ends, "the trainer")
                success = checked_success(
                    self.success_fn(ends, terminated, truncated), len(done), when
                )
                cut = truncated & ~terminated
                if cut.any():
                    step = self.env_steps + t * o.num_envs
                    if "final_obs" not in infos:
                        # (without it the time limit was taken for a terminal state, unsaid)
                        raise GatetraceError(
                            f"the env cut environment {int(np.flatnonzero(cut)[0])}'s episode "
                            f"by a time limit (truncated) at env step {step:,} but gave no "
                            "info['final_obs']: the trainer bootstraps the value of its last "
                            "observation from it, since a SameStep env returns the next "
                            "episode's first in its place; give it, as Gymnasium's SameStep "
                            "vector envs do (the run's newest checkpoint is as it was)"
                        )
                    b.rewards[t] += gamma * self._final_values(infos["final_obs"], cut, step)
            else:
                success = np.zeros_like(done)
            # (an ending step's components are the ending step's, as its success is)
            comps = self._step_components(ends if done.any() else infos, when)
            self.tracker.step(reward, done, success, self._at_reach, comps)
            self._at_reach[done] = True  # (the next episodes begin at the env's current reach)
            b.dones[t].copy_(torch.from_numpy(done.astype(np.float32)))
            obs = self._checked_obs(obs, when)
            self.next_obs.copy_(torch.from_numpy(obs))
            self.next_start.copy_(b.dones[t])
        self.last_value = self.policy(self.next_obs, self.state, self.next_start).value
        self._period_gates.append(gate_sum / (o.time_horizon * o.num_envs))

    def _step_components(self, infos: dict[str, Any], when: str) -> np.ndarray | None:
        """The step's reward components ``[N, C]`` (:func:`checked_components`), None where the
        env names none or gives none: whether it gives them is taken from the first step, and
        an env that then leaves them out (or starts giving them) is one error, since its
        component returns would cover only part of the episodes."""
        if not self._reward_names:
            return None
        given = "reward_components" in infos
        if self._components_given is None:
            self._components_given = given
        elif given != self._components_given:
            had = "no" if given else "an"
            now = "one" if given else "none"
            raise GatetraceError(
                f"the env gave {had} info['reward_components'] at its first step but {now} "
                f"{when}: give them at every step (the Reward/<Component> metrics sum them "
                "over each episode) or at none"
            )
        if not given:
            return None
        return checked_components(infos, self._reward_names, self.config.ppo.num_envs, when)

    def _final_values(self, final_obs: Any, cut: np.ndarray, step: int) -> torch.Tensor:
        """V of the last observation of time-limited episodes, to bootstrap their final reward
        (called inside :meth:`collect`'s autocast block at env step ``step``).

        Returns ``[N]``, zero where ``cut`` is false.
        """
        idx = np.nonzero(cut)[0]
        rows = _checked_final_obs(
            final_obs, idx, self.config.ppo.num_envs, self.config.policy.groups, step
        )
        tidx = torch.from_numpy(idx).to(self.device)
        h, c = self.state
        out = self.policy(torch.from_numpy(rows).to(self.device), (h[:, tidx], c[:, tidx]))
        values = torch.zeros(self.config.ppo.num_envs, device=self.device)
        values[tidx] = out.value
        return values

    # ----------------------------------------------------------------- update
    def _schedules(self) -> tuple[float, float, float]:
        """The learning rate, ε and β of the update on the buffer just collected. As in
        ML-Agents, whose trainer counts a buffer's steps before its optimizer reads the step
        count for the decay, the step is the count with this buffer: the first update decays
        at ``buffer_size``, the last at ``total_steps`` (to the schedules' minimum)."""
        o, total = self.config.ppo, self.config.train.total_steps
        step = self.env_steps + o.buffer_size
        lr = o.learning_rate
        if o.learning_rate_schedule == "linear":
            lr = linear_schedule(o.learning_rate, 1e-10, step, total)
        eps = o.epsilon
        if o.epsilon_schedule == "linear":
            eps = linear_schedule(o.epsilon, 0.1, step, total)
        beta = o.beta
        if o.beta_schedule == "linear":
            beta = linear_schedule(o.beta, 1e-5, step, total)
        return lr, eps, beta

    def sequences(self) -> _Sequences:
        """The buffer as whole sequences for the updates: GAE advantages (normalised when the
        config says so) and returns, each ``[L, sequences, ...]``, with the stored states."""
        o, b = self.config.ppo, self.buf
        advantages, returns = compute_gae(
            b.rewards, b.values, b.dones, self.last_value, o.gamma, o.lambd
        )
        if o.normalize_advantages:
            advantages = standardize_advantages(advantages)
        L = o.sequence_length
        obs, starts, actions = (_to_sequences(x, L) for x in (b.obs, b.starts, b.actions))
        old_logp, old_v = _to_sequences(b.log_probs, L), _to_sequences(b.values, L)
        adv, ret = _to_sequences(advantages, L), _to_sequences(returns, L)
        # stored states [chunks, layers, N, H] → [layers, chunks·N, H], matching sequence order
        h0 = b.h0.transpose(0, 1).reshape(b.h0.shape[1], -1, b.h0.shape[-1])
        c0 = b.c0.transpose(0, 1).reshape(b.c0.shape[1], -1, b.c0.shape[-1])
        return _Sequences(obs, starts, actions, old_logp, old_v, adv, ret, h0, c0)

    def minibatch_loss(
        self, seqs: _Sequences, mb: torch.Tensor, eps: float, beta: float
    ) -> LossTerms:
        """The PPO loss terms of the sequences ``mb`` of ``seqs`` (under the run's precision)."""
        o = self.config.ppo
        with self._autocast():
            out = self.policy(seqs.obs[:, mb], (seqs.h0[:, mb], seqs.c0[:, mb]), seqs.starts[:, mb])
        logp = dist.log_prob(out.logits, seqs.actions[:, mb])
        ent = dist.entropy(out.logits)
        return ppo_loss(
            logp, seqs.old_logp[:, mb], seqs.adv[:, mb], out.value, seqs.old_v[:, mb],
            seqs.ret[:, mb], ent, clip_eps=eps, entropy_coef=beta, value_coef=o.value_coef,
            value_clip=o.value_clip,
        )  # fmt: skip

    def update(self) -> UpdateStats:
        """GAE, then ``num_epoch`` passes over minibatches of whole sequences."""
        o = self.config.ppo
        lr, eps, beta = self._schedules()
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        seqs = self.sequences()
        n_seq = seqs.obs.shape[1]
        per_batch = o.batch_size // o.sequence_length
        sums = torch.zeros(6, device=self.device)
        count = 0
        bc = self._bc_strength()
        warmup = self.env_steps < o.critic_warmup_steps
        self.policy.train()
        for _ in range(o.num_epoch):
            order = torch.randperm(n_seq, generator=self.gen, device=self.device)
            for mb in order.split(per_batch):
                terms = self.minibatch_loss(seqs, mb, eps, beta)
                total = o.value_coef * terms.value if warmup else terms.total
                bc_loss = torch.zeros((), device=self.device)
                if bc > 0.0:
                    bc_loss = self._bc_loss(per_batch)[0]
                    total = total + bc * bc_loss
                self.optimizer.zero_grad(set_to_none=True)
                total.backward()
                if o.max_grad_norm is not None:
                    torch.nn.utils.clip_grad_norm_(self.policy.parameters(), o.max_grad_norm)
                self.optimizer.step()
                sums += torch.stack(
                    [
                        terms.policy, terms.value, terms.entropy, terms.approx_kl,
                        terms.clip_fraction, bc_loss,
                    ]
                ).detach()  # fmt: skip
                count += 1
        self.policy.eval()
        m = (sums / count).tolist()
        bc_mean = m[5] if bc > 0.0 else math.nan
        return UpdateStats(m[0], m[1], m[2], m[3], m[4], lr, eps, beta, bc_mean, bc)

    # ----------------------------------------------------------------- loop
    def train(self) -> dict[str, Any]:
        """Run until ``total_steps`` (or the early-stop rate); returns the run summary.

        Ctrl-C or SIGTERM stops the run after the current update (``summary["interrupted"]``,
        no model); a stop that comes during the last update finds the run finished, which then
        writes its model as any finished run. ``stop_requested`` says whether a stop came,
        ``stop_signal`` which signal asked first (``signal.SIGINT`` or ``signal.SIGTERM``; None
        without a stop), so that a caller ends as that signal asks (exit status 130 or 143)."""
        # (a file there, or below one, was an OSError of the folder's mkdir, a traceback)
        check_writable_dir(self.run_dir)
        theirs = ckpt.checkpoint_files(self.run_dir)
        if theirs and not (self._resumed or self._saved):
            # (a fresh trainer wrote its checkpoints beside them, and a resume took the newest
            # by update number, the other run's, or this one's of the same number over it)
            raise GatetraceError(
                f"{self.run_dir} holds a run's checkpoints (the newest {theirs[-1].name}): a "
                "new run there would write its own beside them, and a resume take the newest "
                "of all; continue that run (load_checkpoint(latest_checkpoint(run_dir)) first) "
                "or train into another folder"
            )
        made = ckpt.make_run_folder(self.run_dir)  # (folders made here: a failure removes)
        updates_before = self.update_count
        try:
            # (a resume from the pretraining checkpoint too: the lost piece's rows must go; and
            # a trainer trained again after a stop, whose metrics.csv rows up to it were dropped)
            resumed = self._resumed or self._saved
            # (before config.json: a metrics.csv that does not read left a config.json that
            # recorded the new end of a resume that had not begun)
            self.metrics = MetricsWriter(
                self.run_dir, resume_step=self.env_steps if resumed else None
            )
            try:  # (an error too closes the TensorBoard writer, whose files stay open otherwise)
                # (rewritten on resume too: it records the settings a resumed piece changed)
                atomic_write_json(self.run_dir / "config.json", self._config_record())
                return self._train_logged()
            finally:
                self.metrics.close()
        except Exception:  # (not Ctrl-C: a stop before the first checkpoint is resumable)
            if self.update_count == updates_before:  # (updates made: their logs tell of it)
                ckpt.discard_unstarted(self.run_dir, made)
            raise

    def _train_logged(self) -> dict[str, Any]:
        """The body of :meth:`train`, once its metrics writer is open."""
        r = self.config.train
        if self._demo is not None and r.bc_pretrain_steps > 0 and not self._pretrained:
            t0 = time.perf_counter()
            self.pretrain()
            self.wall_time += time.perf_counter() - t0
            self.save_checkpoint()
        self._start_segment()
        progress = _Progress(self.show_progress, r.total_steps, self.env_steps)
        t_start, steps_start = time.perf_counter(), self.env_steps
        self._piece_eval_s = 0.0  # seconds of this piece's greedy evaluations (at its rows)
        last_t, last_steps = t_start, self.env_steps
        # a run that stopped early stays stopped: resumed from its final checkpoint it trains
        # no further (and rewrites the same model), as it did not train on uninterrupted
        stopped_early = self._stopped_early
        stop = _StopRequest()
        try:
            while self.env_steps < r.total_steps and not stop.requested and not stopped_early:
                self._eval_now = False
                self.collect()
                self._period_stats.append(self.update())
                self.update_count += 1
                self.env_steps += self.config.ppo.buffer_size
                if r.curriculum and self.reach < 1.0:
                    self._advance_curriculum()
                if r.curriculum:  # the rate the level-up and (at reach 1) the stop compare
                    progress.advance(self.env_steps, self._reach_rolling_rate(), self.reach)
                else:
                    progress.advance(self.env_steps, self.tracker.rolling_rate())
                if self.env_steps >= self._next_summary or self.env_steps >= r.total_steps:
                    now = time.perf_counter()
                    self.wall_time += now - last_t
                    self._summarise((self.env_steps - last_steps) / max(now - last_t, 1e-9))
                    last_t, last_steps = self._after_row(now), self.env_steps
                    while self._next_summary <= self.env_steps:
                        self._next_summary += r.summary_freq
                if self._stop_rule_met():
                    stopped_early = self._stopped_early = True
                    break
                if self.env_steps >= self._next_checkpoint and self.env_steps < r.total_steps:
                    while self._next_checkpoint <= self.env_steps:
                        self._next_checkpoint += r.checkpoint_interval
                    if self._period_stats:  # close the period so a resumed run logs the same rows
                        now = time.perf_counter()
                        self.wall_time += now - last_t
                        self._summarise((self.env_steps - last_steps) / max(now - last_t, 1e-9))
                        last_t, last_steps = self._after_row(now), self.env_steps
                        if self._stop_rule_met():  # (its row's evaluation, as at any other row)
                            stopped_early = self._stopped_early = True
                            break
                    self.save_checkpoint()
                    self._start_segment()
        finally:
            progress.close()
            stop.restore()
        now = time.perf_counter()
        self.wall_time += now - last_t
        if self._period_stats:
            self._summarise((self.env_steps - last_steps) / max(now - last_t, 1e-9))
            self._after_row(now)
        self.save_checkpoint()
        # a piece that trained no step (a finished run resumed) has no rate: it wrote 0.0
        piece = self.env_steps - steps_start
        trained_s = now - t_start - self._piece_eval_s  # (the evaluations' time left out)
        summary = self.summary(stopped_early, piece / max(trained_s, 1e-9) if piece else math.nan)
        # a stop request that came during the last update (or the one that stopped early) finds
        # the run finished: it writes its model as any finished run; stop_requested tells the
        # caller that a stop was asked for all the same
        self.stop_requested = stop.requested
        self.stop_signal = stop.signum
        interrupted = stop.requested and not (stopped_early or self.env_steps >= r.total_steps)
        summary["interrupted"] = interrupted
        atomic_write_json(self.run_dir / "summary.json", summary)
        if interrupted:
            # An interrupted run has only its checkpoint: model.safetensors marks a finished run.
            return summary
        if r.export_onnx:  # first: model.safetensors, the mark of a finished run, comes last
            from gatetrace.policy.export import export_onnx

            export_onnx(
                copy.deepcopy(self.policy).cpu(),
                self.run_dir / "model.onnx",
                action_start=self._start_per_axis().tolist(),
            )
        ckpt.save_model(
            self.run_dir / "model.safetensors", self.policy, {"run": self._config_record()}
        )
        return summary

    def _after_row(self, written: float) -> float:
        """The clock after a metrics row begun at ``written``: the row's greedy evaluation
        (``eval_episodes``) ran in between. Its time counts in ``wall_time`` (the next row's),
        not in the next period's ``Performance/Steps Per Second``, nor in the piece's rate,
        which are of the rollouts and updates (before, each period's rate held the previous
        row's evaluation, the first none)."""
        now = time.perf_counter()
        if self.eval_env is not None:
            self.wall_time += now - written
            self._piece_eval_s += now - written
            return now
        return written

    def _stop_rule_met(self) -> bool:
        """Whether ``stop_at_eval`` or ``stop_at_rolling`` asks the run to stop now: the former
        at an update whose metrics row evaluated at reach 1 (before, the reach's rise to 1 at an
        update without a row stopped the run on an evaluation made at a lower reach, of the
        policy of updates before)."""
        r = self.config.train
        if (
            r.stop_at_eval is not None
            and self._eval_now
            and self._at_task(0)
            and self._eval_rate >= r.stop_at_eval
        ):
            return True
        return (
            r.stop_at_rolling is not None
            and self.reach >= 1.0
            and self._reach_rolling_rate() >= r.stop_at_rolling  # (NaN before a whole window)
        )

    def _set_env_reach(self) -> None:
        """Give the env the curriculum's current reach; its refusal is one error saying that
        the curriculum asked for it (the env's own named only its start_reach, which a user of
        --curriculum had not set)."""
        try:
            self.env.set_start_reach(self.reach)
        except GatetraceError as exc:
            raise GatetraceError(
                f"the start curriculum (train curriculum, --curriculum) starts episodes at reach "
                f"{self.reach:g}, which the env refuses: {exc}"
            ) from None

    def _level_outcomes(self) -> np.ndarray:
        """The outcomes of the finished episodes that began at the current reach, in the order
        they ended (an episode begun before the last level-up is not among them, however late
        it ended)."""
        return self.tracker.outcomes[self.tracker.at_level]

    def _at_task(self, episodes: int) -> bool:
        """Whether the reach is 1 and at least ``episodes`` episodes begun at it have ended."""
        return self.reach >= 1.0 and int(self.tracker.at_level.sum()) >= episodes

    def _reach_rolling_rate(self) -> float:
        """The success rate of the last ``rolling_window`` episodes begun at the current reach,
        NaN until that many have ended: what the level-up compares with
        ``curriculum_threshold`` and, at reach 1, ``stop_at_rolling`` compares with its value
        (logged as ``Curriculum/Rolling Rate At Reach``, shown by the progress bar)."""
        window = self.config.train.rolling_window
        outcomes = self._level_outcomes()
        return float(np.mean(outcomes[-window:])) if outcomes.size >= window else math.nan

    def _advance_curriculum(self) -> None:
        """Raise the start reach once the episodes at the current reach succeed often enough."""
        r = self.config.train
        if self._reach_rolling_rate() >= r.curriculum_threshold:  # (NaN before a whole window)
            self.reach = min(1.0, round(self.reach + r.curriculum_step, 9))
            self._set_env_reach()
            self._level_start = self.tracker.count
            self.tracker.new_level()
            self._at_reach[:] = False  # (the episodes in flight began at the reach before)

    def _config_record(self) -> dict[str, Any]:
        # the env's MultiDiscrete start: the env got the policy's choices + action_start (a
        # resume on an env of another start, or an ONNX user, could not tell it before)
        return {
            **self.config.to_dict(),
            "action_start": [int(v) for v in self._start_per_axis()],
            "gatetrace_version": __version__,
        }

    def _start_per_axis(self) -> np.ndarray:
        """The env's MultiDiscrete ``start``, one whole number per action axis."""
        return np.broadcast_to(self._start, (len(self.config.policy.action_nvec),))

    def _summarise(self, steps_per_s: float) -> None:
        stats = self._period_stats
        mean = {f: float(np.mean([getattr(s, f) for s in stats])) for f in UpdateStats._fields}
        reward, length = self.tracker.take_period()
        row: dict[str, Any] = {
            "step": self.env_steps,
            "episodes": self.tracker.count,
            "wall_time_s": round(self.wall_time, 3),
            "Environment/Cumulative Reward": reward,
            "Environment/Episode Length": length,
            "Losses/Value Loss": mean["value_loss"],
            "Losses/Policy Loss": mean["policy_loss"],
            "Policy/Entropy": mean["entropy"],
            "Policy/Learning Rate": stats[-1].learning_rate,
            "Success/Cumulative Rate": self.tracker.cumulative_rate(),
            "Success/Rolling Rate": self.tracker.rolling_rate(),
            "Performance/Steps Per Second": steps_per_s,
            "Policy/Epsilon": stats[-1].epsilon,
            "Policy/Beta": stats[-1].beta,
            "Policy/Approx KL": mean["approx_kl"],
            "Policy/Clip Fraction": mean["clip_fraction"],
        }
        if self.config.train.curriculum:
            row["Curriculum/Start Reach"] = self.reach
            # (Success/Rolling Rate counts every episode, those begun at lower reaches too)
            row["Curriculum/Rolling Rate At Reach"] = self._reach_rolling_rate()
        if self.eval_env is not None:
            self._eval_rate = self.evaluate()
            self._eval_now = True
            row["Eval/Success Rate"] = self._eval_rate
            threshold = self.config.train.success_threshold
            if self._eval_reached is None and self._eval_rate >= threshold:
                self._eval_reached = {
                    "env_steps": self.env_steps,
                    "episodes": self.tracker.count,
                    "wall_time_s": round(self.wall_time, 3),
                }
        if self._demo is not None:  # ML-Agents' tag for the behavioural-cloning loss
            row["Losses/Pretraining Loss"] = mean["bc_loss"]
            row["Policy/BC Strength"] = stats[-1].bc_strength
        gates = torch.stack(self._period_gates).mean(dim=0).tolist()
        for name, g in zip(self.config.policy.groups.names, gates, strict=True):
            row[f"Gates/{name}"] = g
        components = self.tracker.take_period_components()
        if self._components_given:
            for tag, value in zip(self._reward_tags, components.tolist(), strict=True):
                row[tag] = value
        self.metrics.write(row)
        self._period_stats.clear()
        self._period_gates.clear()

    def summary(self, stopped_early: bool = False, steps_per_s: float = math.nan) -> dict[str, Any]:
        """Counters, success rates and the episode counts at convergence."""
        r, outcomes = self.config.train, self.tracker.outcomes
        # with a curriculum, convergence counts only the episodes flown at reach 1, those begun
        # at it (numbered from the start of training all the same: the n-th of them is the
        # episode count at its ending, by its place among all endings)
        ended = np.flatnonzero(self.tracker.at_level) if self.reach >= 1.0 else np.zeros(0, int)
        at_task = outcomes[ended]
        cumulative = cumulative_convergence_episode(at_task, r.success_threshold)
        rolling = rolling_convergence_episode(at_task, r.rolling_window, r.success_threshold)
        extra: dict[str, Any] = {}
        if r.curriculum:
            extra = {
                "start_reach": self.reach,
                "full_reach_episode": self._level_start if self.reach >= 1.0 else None,
            }
        if self._pretrain_loss is not None:
            extra["bc_pretrain_loss_first_last"] = list(self._pretrain_loss)
        if self._relabelled is not None:
            extra["bc_relabelled_fraction"] = self._relabelled
        if self.eval_env is not None:
            extra["eval_success_rate"] = _finite_or_none(self._eval_rate)
            extra["eval_reached_threshold"] = self._eval_reached
        return {
            "env_steps": self.env_steps,
            "updates": self.update_count,
            "episodes": self.tracker.count,
            "wall_time_s": round(self.wall_time, 3),
            "steps_per_second_last_piece": _finite_or_none(steps_per_s),
            # null before any episode ended: json would write NaN, which strict readers refuse
            "success_cumulative_rate": _finite_or_none(self.tracker.cumulative_rate()),
            "success_rolling_rate": _finite_or_none(self.tracker.rolling_rate()),
            "converged_episode_cumulative": (
                None if cumulative is None else int(ended[cumulative - 1]) + 1
            ),
            "converged_episode_rolling": None if rolling is None else int(ended[rolling - 1]) + 1,
            "stopped_early": stopped_early,
            "variant": self.config.policy.variant,
            "preset": self.config.preset,
            "seed": r.seed,
            **extra,
        }

    # ----------------------------------------------------------------- checkpoints
    def save_checkpoint(self) -> Path:
        """Write ``checkpoints/ckpt_<update>.safetensors`` atomically; keep the newest few."""
        tensors: dict[str, torch.Tensor] = {
            f"model.{k}": v.detach().cpu() for k, v in self.policy.state_dict().items()
        }
        opt = self.optimizer.state_dict()
        for pid, st in opt["state"].items():
            for key, value in st.items():
                tensors[f"optim.{pid}.{key}"] = torch.as_tensor(value).detach().cpu()
        tensors["rng.torch"] = torch.get_rng_state()
        tensors["rng.sampler"] = self.gen.get_state()
        tensors["episodes.outcomes"] = torch.from_numpy(self.tracker.outcomes.astype(np.uint8))
        # which of them began at the current reach (the curriculum's count of its level)
        tensors["episodes.at_reach"] = torch.from_numpy(self.tracker.at_level.astype(np.uint8))
        if self._relabelled is not None:  # the relabelled demonstrations cannot be remade later
            tensors["demos.actions"] = self._demo[1].detach().cpu()
        # the running statistics of the env's NormalizeObservation / NormalizeReward wrappers:
        # an env made again for a resume starts them anew (gatetrace.train.env_stats)
        stats, places = env_statistics(self.env)
        tensors.update(stats)
        if self.eval_env is not None:  # (its own, from the evaluation episodes)
            eval_stats, eval_places = env_statistics(self.eval_env, EVAL_PREFIX)
            tensors.update(eval_stats)
        meta = {
            "config": self.config.to_dict(),
            "action_start": [int(v) for v in self._start_per_axis()],
            "env_stats": places,
            **({"eval_env_stats": eval_places} if self.eval_env is not None else {}),
            "gatetrace_version": __version__,
            "optimizer_param_groups": opt["param_groups"],
            "counters": {
                "update_count": self.update_count,
                "env_steps": self.env_steps,
                "wall_time": self.wall_time,
                "next_summary": self._next_summary,
                "next_checkpoint": self._next_checkpoint,
                "start_reach": self.reach,
                "level_start": self._level_start,
                "bc_pretrained": self._pretrained,
                "bc_pretrain_loss": self._pretrain_loss,
                "bc_relabelled": self._relabelled,
                "eval_rate": None if math.isnan(self._eval_rate) else self._eval_rate,
                "eval_reached": self._eval_reached,
                "stopped_early": self._stopped_early,
                "sampler_device": self.gen.device.type,
            },
        }
        path = self.run_dir / "checkpoints" / f"ckpt_{self.update_count:07d}.safetensors"
        ckpt.write_file(path, tensors, ckpt.CHECKPOINT_FORMAT, meta)
        self._saved = True
        # the run's own checkpoints only, by update number (by name, a hand-kept
        # ckpt_backup.safetensors took a place among the newest, and a hand copy was deleted)
        files = ckpt.checkpoint_files(self.run_dir)
        # those of later updates are of the run a resume from an older checkpoint left, as its
        # metrics rows after it, which the resume drops (kept, they were the newest: the pruning
        # deleted this run's own, and a later resume went on from the left run)
        later = [f for f in files if ckpt.checkpoint_update(f) > self.update_count]
        old = [f for f in files if f not in later][: -self.config.train.keep_checkpoints]
        old += later
        for f in old:
            f.unlink(missing_ok=True)
        return path

    def load_checkpoint(self, path: str | os.PathLike[str]) -> None:
        """Restore weights, optimizer, RNGs, counters, episode outcomes and the env's
        normalising wrappers' statistics (:mod:`gatetrace.train.env_stats`) from a checkpoint.

        Every field is checked before any state changes: a malformed checkpoint is one
        :class:`GatetraceError` naming the file and the field, and leaves the trainer as it was.
        """
        tensors, meta = ckpt.read_file(path, ckpt.CHECKPOINT_FORMAT)
        c = _checked_counters(meta, tensors, path, len(self.optimizer.param_groups))
        try:
            stored = RunConfig.from_dict(meta["config"])
        except GatetraceError as exc:
            raise GatetraceError(f"checkpoint {path}: its run config: {exc}") from None
        # the whole run must be the same, but for what a resume may change; the run settings
        # by their names, the network's, PPO's and the env's with their section
        free = ("threads", "device", "total_steps")
        mine, theirs = self.config.train.to_dict(), stored.train.to_dict()
        diff = sorted(
            k for k in mine.keys() | theirs.keys() if k not in free and mine.get(k) != theirs.get(k)
        )
        for section, a, b in (
            ("policy", _compared(self.config.policy), _compared(stored.policy)),
            ("ppo", self.config.ppo.to_dict(), stored.ppo.to_dict()),
            ("env", self.config.env, stored.env),
        ):
            diff += _differing(section, a, b)
        if diff:
            raise GatetraceError(
                f"{path} was written by a run with other settings ({', '.join(diff)}) than "
                "this one's config.json"
            )
        # the env's action start (absent from checkpoints of versions that did not record it,
        # which may have trained on any start: not checked then)
        mine_start = [int(v) for v in self._start_per_axis()]
        theirs_start = meta.get("action_start", mine_start)
        if theirs_start != mine_start:
            raise GatetraceError(
                f"{path} was written by a run on an env whose MultiDiscrete actions start at "
                f"{theirs_start}, this env's start at {mine_start}: the policy's choices would "
                "be other actions; resume it on an env of the same action space"
            )
        done, end = int(c["env_steps"]), self.config.train.total_steps
        if end < done:  # (it trained no further, and config.json recorded an end passed)
            raise EndBeforeCheckpoint(
                f"train total_steps {end:,} is below the {done:,} environment steps {path} has "
                f"done: it is the run's end, not the steps to add (give {done:,} or more)",
                done,
            )
        relabelled = c.get("bc_relabelled")
        if relabelled is not None:
            act = self._demo[1] if self._demo is not None else None
            stored_act = tensors.get("demos.actions")
            if act is None or stored_act is None or stored_act.shape != act.shape:
                raise GatetraceError(
                    f"{path} holds relabelled demonstrations that do not fit this run's "
                    "demonstrations: resume it with the demos.npz of the run folder it came from"
                )
        if "env_stats" in meta:  # (checked now: the restore comes with the rest, at the end)
            env_stats = checked_statistics(self.env, tensors, meta["env_stats"], str(path))
            if self.eval_env is not None and "eval_env_stats" in meta:
                env_stats += checked_statistics(
                    self.eval_env, tensors, meta["eval_env_stats"], str(path), EVAL_PREFIX
                )
        else:  # (written before the checkpoints held them)
            env_stats = []
            if normalizing_wrappers(self.env) or (
                self.eval_env is not None and normalizing_wrappers(self.eval_env)
            ):
                warnings.warn(
                    f"{path} was written by a gatetrace that kept no env statistics: the "
                    "env's NormalizeObservation / NormalizeReward statistics start anew, so "
                    "the resumed run is not the one the uninterrupted run would have been",
                    UserWarning,
                    stacklevel=2,
                )
        for which, env in (("env", self.env), ("eval env", self.eval_env)):
            if env is None or not unreachable_sub_envs(env):
                continue
            warnings.warn(
                f"the {which} is an AsyncVectorEnv, whose sub-envs run in worker processes "
                "out of the trainer's reach: a NormalizeObservation or NormalizeReward wrapped "
                "around them starts its running statistics anew on this resume (the checkpoints "
                "hold those of a SyncVectorEnv's sub-envs, and of a "
                "gymnasium.wrappers.vector.NormalizeReward around the vector env)",
                UserWarning,
                stacklevel=2,
            )
        # a CPU generator's state does not fit a CUDA one's (nor the other way round): a run
        # resumed on another kind of device (--device) starts a new sampler stream there
        same_kind = c.get("sampler_device", self.gen.device.type) == self.gen.device.type
        for name, now in (
            ("rng.torch", torch.get_rng_state()),
            ("rng.sampler", self.gen.get_state() if same_kind else None),
        ):
            if now is not None and tensors[name].numel() != now.numel():
                raise GatetraceError(f"{path}: its {name!r} state has the wrong size")
        model = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
        reason = ckpt.state_mismatch(self.policy.state_dict(), model)
        if reason is not None:  # (another version's layout: torch's first line named nothing)
            raise GatetraceError(f"{path} does not fit the network: it {reason}")
        state: dict[int, dict[str, torch.Tensor]] = {}
        for key, value in tensors.items():
            if key.startswith("optim."):
                _, pid, name = key.split(".", 2)
                if not pid.isdigit():
                    raise GatetraceError(f"{path}: tensor {key!r} is not an optimizer state")
                state.setdefault(int(pid), {})[name] = value
        # both loads may fail half-way (torch copies what fits, then raises): undo them then
        before = (
            copy.deepcopy(self.policy.state_dict()),
            copy.deepcopy(self.optimizer.state_dict()),
        )
        try:
            try:
                self.policy.load_state_dict(model, strict=True)
            except RuntimeError as exc:
                raise GatetraceError(
                    f"{path} does not fit the network ({' '.join(str(exc).split())})"
                ) from None
            try:
                self.optimizer.load_state_dict(
                    {"state": state, "param_groups": meta["optimizer_param_groups"]}
                )
            except (KeyError, TypeError, ValueError, RuntimeError) as exc:
                raise GatetraceError(
                    f"{path}: its optimizer state does not fit this run ({exc})"
                ) from None
        except GatetraceError:
            self.policy.load_state_dict(before[0])
            self.optimizer.load_state_dict(before[1])
            raise
        torch.set_rng_state(tensors["rng.torch"])
        if same_kind:
            self.gen.set_state(tensors["rng.sampler"])
        else:
            entropy = [self.config.train.seed, int(c["update_count"]), 0x5A3F]
            self.gen.manual_seed(int(np.random.SeedSequence(entropy).generate_state(1)[0]))
        outcomes = tensors["episodes.outcomes"].numpy().astype(bool)
        marks = tensors.get("episodes.at_reach")
        if marks is not None:
            at_reach = marks.numpy().astype(bool)
        else:  # (an earlier version's: it counted from num_envs endings after the level-up)
            at_reach = np.ones(outcomes.size, dtype=bool)
            if self.config.train.curriculum and int(c.get("level_start", 0)) > 0:
                at_reach[: int(c["level_start"]) + self.config.ppo.num_envs] = False
        self.tracker.load_outcomes(outcomes, at_reach)
        restore_env_statistics(env_stats)
        self.update_count, self.env_steps = int(c["update_count"]), int(c["env_steps"])
        self.wall_time = float(c["wall_time"])
        self._next_summary, self._next_checkpoint = (
            int(c["next_summary"]),
            int(c["next_checkpoint"]),
        )
        self.reach = float(c.get("start_reach", self.reach))
        self._level_start = int(c.get("level_start", 0))
        self._pretrained = bool(c.get("bc_pretrained", False))
        self._stopped_early = bool(c.get("stopped_early", False))
        self._resumed = True
        rate = c.get("eval_rate")
        self._eval_rate = math.nan if rate is None else float(rate)
        self._eval_reached = c.get("eval_reached")
        loss = c.get("bc_pretrain_loss")
        self._pretrain_loss = None if loss is None else (float(loss[0]), float(loss[1]))
        if relabelled is not None and self._demo is not None:
            obs, act, starts = self._demo
            self._demo = (obs, tensors["demos.actions"].to(act.device, act.dtype), starts)
            self._relabelled = float(relabelled)


def _finite_or_none(value: float) -> float | None:
    """``value``, or None for NaN (a rate of no episodes), so that summary.json is strict JSON."""
    return None if math.isnan(value) else value


def _differing(prefix: str, a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The dotted names of the entries in which ``a`` and ``b`` differ, sorted; inside objects
    of the same keys on both sides, their entries (``env.resolved.time_limit_s``,
    ``policy.groups.wind``), else the object itself (``policy.groups`` of other names)."""
    out: list[str] = []
    for k in sorted(a.keys() | b.keys(), key=str):
        x, y = a.get(k), b.get(k)
        if x == y:
            continue
        if isinstance(x, dict) and isinstance(y, dict) and x.keys() == y.keys():
            out += _differing(f"{prefix}.{k}", x, y)
        else:
            out.append(f"{prefix}.{k}")
    return out


def _compared(policy: PolicyConfig) -> dict[str, Any]:
    """The fields of ``policy`` that its equality compares (not its free-form ``extra``)."""
    out = policy.to_dict()
    out.pop("extra", None)
    return out


def _checked_counters(
    meta: dict[str, Any], tensors: dict[str, torch.Tensor], path: Any, n_groups: int
) -> dict[str, Any]:
    """The checkpoint's counters, after checking every field that :meth:`Trainer.load_checkpoint`
    reads (one error naming the file and the field)."""
    where = f"checkpoint {path}"
    if not isinstance(meta.get("config"), dict):
        raise GatetraceError(f"{where}: its metadata has no run config object")
    groups = meta.get("optimizer_param_groups")
    if not isinstance(groups, list) or len(groups) != n_groups:
        raise GatetraceError(
            f"{where}: its optimizer_param_groups must be a list of {counted(n_groups, 'object')}"
        )
    for name, dtype in (
        ("rng.torch", torch.uint8), ("rng.sampler", torch.uint8), ("episodes.outcomes", None)
    ):  # fmt: skip
        t = tensors.get(name)
        if t is None or t.dim() != 1 or (dtype is not None and t.dtype != dtype):
            raise GatetraceError(f"{where} lacks a well-formed {name!r} tensor")
    c = meta.get("counters")
    if not isinstance(c, dict):
        raise GatetraceError(f"{where}: its metadata has no counters object")

    def bad(name: str, want: str) -> GatetraceError:
        return GatetraceError(f"{where}: counter {name!r} must be {want}, got {c.get(name)!r}")

    def is_count(v: Any) -> bool:
        return is_int(v) and v >= 0

    def is_finite(v: Any) -> bool:
        return is_number(v) and math.isfinite(v)

    for name in ("update_count", "env_steps", "next_summary", "next_checkpoint"):
        if not is_count(c.get(name)):
            raise bad(name, "a whole number ≥ 0")
    if not (is_finite(c.get("wall_time")) and c["wall_time"] >= 0):
        raise bad("wall_time", "a number of seconds ≥ 0")
    if "start_reach" in c and not (is_finite(c["start_reach"]) and 0 < c["start_reach"] <= 1):
        raise bad("start_reach", "a number in (0, 1]")
    if "level_start" in c and not is_count(c["level_start"]):
        raise bad("level_start", "a whole number ≥ 0")
    marks = tensors.get("episodes.at_reach")  # (absent from earlier versions' checkpoints)
    if marks is not None and not (
        marks.dim() == 1
        and marks.numel() == tensors["episodes.outcomes"].numel()
        and bool(((marks == 0) | (marks == 1)).all())
    ):
        raise GatetraceError(
            f"{where}: its 'episodes.at_reach' tensor must hold a 0 or 1 for each of its "
            f"{tensors['episodes.outcomes'].numel():,} episode outcomes"
        )
    for name in ("bc_pretrained", "stopped_early"):
        if name in c and not isinstance(c[name], bool):
            raise bad(name, "true or false")
    rate = c.get("eval_rate")
    if rate is not None and not (is_finite(rate) and 0 <= rate <= 1):
        raise bad("eval_rate", "null or a rate in [0, 1]")
    reached = c.get("eval_reached")
    if reached is not None and not isinstance(reached, dict):
        raise bad("eval_reached", "null or an object")
    loss = c.get("bc_pretrain_loss")
    if loss is not None and not (
        isinstance(loss, list) and len(loss) == 2 and all(is_finite(v) for v in loss)
    ):
        raise bad("bc_pretrain_loss", "null or a pair of numbers")
    relabelled = c.get("bc_relabelled")
    if relabelled is not None and not (is_finite(relabelled) and 0 <= relabelled <= 1):
        raise bad("bc_relabelled", "null or a share in [0, 1]")
    if "sampler_device" in c and not isinstance(c["sampler_device"], str):
        raise bad("sampler_device", "a device type such as 'cpu' or 'cuda'")
    return c


class _StopRequest:
    """While training, SIGINT (Ctrl-C) or SIGTERM asks the loop to stop after the current update;
    the run then writes its checkpoint and summary (and, when that update was its last, its
    model, as a finished run). A second Ctrl-C stops at once. Only in the main thread (where
    handlers are set), and not for a signal that is ignored (SIG_IGN: a background job of a
    script, whose SIGINT the shell ignores, or a caller's ignored SIGTERM, which stopped the
    run all the same) or has a handler not set from Python, as the wind solver's hold.
    ``signum`` is the signal that asked first; a second SIGTERM stops at once as
    :class:`gatetrace._stop.Terminated`, a second Ctrl-C as KeyboardInterrupt."""

    def __init__(self) -> None:
        import signal
        import threading

        self.requested = False
        self.signum: int | None = None
        self.previous: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous = signal.getsignal(sig)
                if previous is None or previous == signal.SIG_IGN:
                    continue
                self.previous[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum: int, frame: Any) -> None:
        import signal

        if self.requested:
            if signum == signal.SIGTERM:
                raise Terminated
            raise KeyboardInterrupt
        self.requested = True
        self.signum = signum

    def restore(self) -> None:
        import signal

        for sig, handler in self.previous.items():
            signal.signal(sig, handler)


class _Progress:
    """A rich progress bar over environment steps (or nothing)."""

    def __init__(self, enabled: bool, total: int, done: int) -> None:
        self.bar = None
        if enabled:
            from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(
                TextColumn("[bold]train"),
                BarColumn(),
                TextColumn("{task.completed:,}/{task.total:,} steps"),
                TextColumn("success {task.fields[rate]}"),
                TimeRemainingColumn(),
                console=stderr_console(),
            )
            self.task = self.bar.add_task("train", total=total, completed=done, rate="–")
            self.bar.start()

    def advance(self, done: int, rate: float, reach: float | None = None) -> None:
        """Show ``done`` steps and the success ``rate`` (with a start curriculum, of the
        episodes begun at ``reach``, which the bar names)."""
        if self.bar is not None:
            shown = "–" if math.isnan(rate) else f"{rate:.0%}"
            if reach is not None:
                shown += f" at reach {reach:g}"
            self.bar.update(self.task, completed=done, rate=shown)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
