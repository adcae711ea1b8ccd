"""The running statistics of an env's normalising wrappers, kept with the trainer's checkpoints.

Gymnasium's ``NormalizeObservation`` and ``NormalizeReward`` (the per-env wrappers of
``gymnasium.wrappers`` and the vector ones of ``gymnasium.wrappers.vector``) learn a running
mean and variance while the env is flown. They live in the env, not in the policy: an env made
again for a resume starts them anew, and the resumed run would see observations (and rewards)
scaled otherwise than the uninterrupted run from its first step on. The trainer's checkpoints
hold them (:func:`env_statistics`) and a resume puts them back (:func:`restore_env_statistics`),
for every such wrapper it can reach: around the vector env, and around each sub-env of a
``SyncVectorEnv`` (the eval env's too, under their own prefix). The sub-envs of an
``AsyncVectorEnv`` live in worker processes, out of reach (:func:`unreachable_sub_envs`).
:func:`load_env_statistics` gives a fresh env (for the traces) the statistics of a checkpoint
(or of a run folder's newest), frozen.
(Gymnasium's vector ``NormalizeObservation`` refuses a SameStep env, so a training env never
has one; it is handled all the same.)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from gatetrace.errors import GatetraceError

__all__ = [
    "EVAL_PREFIX",
    "checked_statistics",
    "env_statistics",
    "load_env_statistics",
    "normalizing_wrappers",
    "restore_env_statistics",
    "unreachable_sub_envs",
    "wrapper_chain",
]

# the state each wrapper class carries across the trainer's reset of the env (attribute paths):
# right after each checkpoint, and first thing on a resume, the trainer resets the vector env
# (Trainer._start_segment). The vector NormalizeReward's reset zeroes its accumulated_reward
# and _prev_dones (Gymnasium 1.4), so restoring them changed nothing: its running statistics
# alone are kept. The per-env NormalizeReward's reset is its env's, which leaves its
# discounted_reward as it was: the uninterrupted run carries it on, so a resume restores it.
_RMS = ("mean", "var", "count")
_FIELDS: tuple[tuple[type, str, tuple[str, ...]], ...] = (
    (gym.wrappers.vector.NormalizeObservation, "vector", tuple(f"obs_rms.{f}" for f in _RMS)),
    (gym.wrappers.vector.NormalizeReward, "vector", tuple(f"return_rms.{f}" for f in _RMS)),
    (gym.wrappers.NormalizeObservation, "env", tuple(f"obs_rms.{f}" for f in _RMS)),
    (
        gym.wrappers.NormalizeReward,
        "env",
        (*(f"return_rms.{f}" for f in _RMS), "discounted_reward"),
    ),
)
PREFIX = "env_stats."  # (the training env's; the eval env's: EVAL_PREFIX)
EVAL_PREFIX = "eval_env_stats."


def wrapper_chain(env: Any) -> list[Any]:
    """``env`` and every env it wraps, outermost first: through each Gymnasium ``Wrapper`` or
    ``VectorWrapper`` (``.env``) down to the env under them all (``chain[-1]``; ``[env]`` for
    an env without wrappers)."""
    chain = [env]
    while isinstance(chain[-1], gym.Wrapper | gym.vector.VectorWrapper):
        chain.append(chain[-1].env)
    return chain


def _fields_of(w: Any, where: str) -> tuple[str, ...] | None:
    """The fields of ``w``'s state (those its Gymnasium version has), None for another wrapper."""
    for cls, kind, fields in _FIELDS:
        if kind == where and isinstance(w, cls):
            return tuple(f for f in fields if _has(w, f))
    return None


def _has(w: Any, path: str) -> bool:
    try:
        _get(w, path)
    except AttributeError:
        return False
    return True


def normalizing_wrappers(env: Any) -> list[tuple[dict[str, Any], Any, tuple[str, ...]]]:
    """The normalising wrappers the trainer can reach in the vector env ``env``: ``(place,
    wrapper, fields)`` with ``place`` ``{"at": "vector env" or "sub-env i", "depth": d,
    "wrapper": class name}`` (``depth`` counted from the outermost wrapper there)."""
    found = []
    chain = wrapper_chain(env)
    for depth, w in enumerate(chain):
        fields = _fields_of(w, "vector")
        if fields is not None:
            place = {"at": "vector env", "depth": depth, "wrapper": type(w).__name__}
            found.append((place, w, fields))
    for i, sub in enumerate(getattr(chain[-1], "envs", None) or ()):
        for depth, w in enumerate(wrapper_chain(sub)):
            fields = _fields_of(w, "env")
            if fields is not None:
                place = {"at": f"sub-env {i}", "depth": depth, "wrapper": type(w).__name__}
                found.append((place, w, fields))
    return found


def unreachable_sub_envs(env: Any) -> bool:
    """Whether ``env``'s sub-envs run in worker processes (an ``AsyncVectorEnv``), whose
    wrappers' statistics no checkpoint can hold."""
    return isinstance(wrapper_chain(env)[-1], gym.vector.AsyncVectorEnv)


def _get(w: Any, path: str) -> Any:
    obj = w
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _set(w: Any, path: str, value: Any) -> None:
    *head, last = path.split(".")
    obj = w
    for part in head:
        obj = getattr(obj, part)
    setattr(obj, last, value)


def env_statistics(
    env: Any, prefix: str = PREFIX
) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
    """The tensors (``<prefix><k>.<field>``) and the places of ``env``'s normalising
    wrappers' statistics, as a checkpoint holds them."""
    tensors: dict[str, torch.Tensor] = {}
    places = []
    for k, (place, w, fields) in enumerate(normalizing_wrappers(env)):
        places.append(place)
        for f in fields:
            tensors[f"{prefix}{k}.{f}"] = torch.from_numpy(np.array(_get(w, f)))
    return tensors, places


def _text(places: list[dict[str, Any]]) -> str:
    """The places in a few words: those of the sub-envs counted, not listed one by one."""
    if not places:
        return "no NormalizeObservation or NormalizeReward"
    subs: dict[tuple[str, int], list[int]] = {}
    parts = []
    for p in places:
        if not isinstance(p, dict):  # (a checkpoint's malformed entry, named as it is)
            parts.append(repr(p))
            continue
        at, depth, name = str(p.get("at")), p.get("depth"), p.get("wrapper")
        if at.startswith("sub-env ") and at[8:].isdigit():
            key = (name, depth)
            if key not in subs:
                subs[key] = []
                parts.append(key)
            subs[key].append(int(at[8:]))
        else:
            parts.append(f"{name} ({at}, wrapper {depth})")
    out = []
    for part in parts:
        if isinstance(part, str):
            out.append(part)
            continue
        name, depth = part
        idx = subs[part]
        which = (
            f"each of {len(idx)} sub-envs"
            if idx == list(range(len(idx)))
            else "sub-envs " + ", ".join(map(str, idx))
        )
        out.append(f"{name} ({which}, wrapper {depth})")
    return ", ".join(out)


def checked_statistics(
    env: Any, tensors: dict[str, torch.Tensor], places: Any, where: str, prefix: str = PREFIX
) -> list[tuple[Any, str, Any]]:
    """What :func:`restore_env_statistics` would set (wrapper, field, value), after checking
    that the stored ``places`` and ``tensors`` fit ``env``'s wrappers (one error naming what
    differs; nothing is changed)."""
    mine = normalizing_wrappers(env)
    if not isinstance(places, list) or places != [p for p, _, _ in mine]:
        theirs = places if isinstance(places, list) else []
        what = "eval env" if prefix == EVAL_PREFIX else "env"
        raise GatetraceError(
            f"{where} holds the running statistics of {_text(theirs)}, this {what} has "
            f"{_text([p for p, _, _ in mine])}: resume on the {what} the run trained with, "
            "wrapped the same way (observations normalised otherwise would be another run's)"
        )
    todo = []
    for k, (place, w, fields) in enumerate(mine):
        for f in fields:
            name = f"{prefix}{k}.{f}"
            todo.append((w, f, _stored_value(tensors, name, _get(w, f), where, place, f)))
    return todo


def _stored_value(
    tensors: dict[str, torch.Tensor],
    name: str,
    now: Any,
    where: str,
    place: dict[str, Any],
    field: str,
) -> Any:
    """The stored tensor ``tensors[name]`` as a value of the type and shape of the wrapper's
    current ``now``: an ndarray (a copy, of the tensor's dtype), a float (a RunningMeanStd
    count) or a NumPy scalar (a 0-d mean or variance that an update made one); a missing
    tensor or another shape is one error naming ``where``, the tensor and the wrapper's
    ``place`` and ``field``."""
    got = tensors.get(name)
    if got is None or tuple(got.shape) != np.shape(now):
        raise GatetraceError(
            f"{where}: its {name!r} tensor (the {field} of {place['wrapper']}, {place['at']}) "
            f"must have shape {np.shape(now)}, got {None if got is None else tuple(got.shape)}"
        )
    value = got.numpy().copy()
    if isinstance(now, np.ndarray):
        return value
    if isinstance(now, np.generic):  # (first: np.float64 is a float too, and was made one)
        return value[()]
    return float(value)


def restore_env_statistics(todo: list[tuple[Any, str, Any]]) -> None:
    """Set what :func:`checked_statistics` returned."""
    for w, f, value in todo:
        _set(w, f, value)


def load_env_statistics(path: str | os.PathLike[str], env: Any, freeze: bool = True) -> None:
    """Give the normalising wrappers of ``env`` (wrapped as the training env was, with as many
    sub-envs or fewer) the running statistics that a trainer's checkpoint holds: sub-env i's
    wrappers those of the training's sub-env i, the vector env's its; the mean, variance and
    count only (a reward's discounted sum belongs to the episodes in flight). ``path`` is the
    checkpoint file, or a run folder (``gatetrace train``'s, or a ``Trainer``'s ``run_dir``),
    whose newest checkpoint is read (:func:`~gatetrace.train.checkpoint.latest_checkpoint`;
    the last is written at the end of the training). ``freeze`` (default) sets
    ``update_running_mean = False`` on each, so that the statistics stay those of the
    training: e.g. a fresh env for :func:`~gatetrace.trace.env_rollout.rollout_env`. A folder
    without a checkpoint, a checkpoint without statistics, or an env wrapped otherwise, is one
    error naming what is wrong."""
    from gatetrace.train import checkpoint as ckpt

    if not isinstance(path, str | os.PathLike):  # (an int or None was a TypeError of Path)
        raise GatetraceError(
            f"load_env_statistics takes a checkpoint file or a run folder, got {path!r}"
        )
    if Path(path).is_dir():
        newest = ckpt.latest_checkpoint(path)
        if newest is None:
            raise GatetraceError(
                f"{path} holds no checkpoint (checkpoints/ckpt_*.safetensors) to take the env "
                "statistics from: train the run first, or give a checkpoint file"
            )
        path = newest
    tensors, meta = ckpt.read_file(path, ckpt.CHECKPOINT_FORMAT)
    stored = meta.get("env_stats")
    if not isinstance(stored, list):
        raise GatetraceError(
            f"{path} holds no env statistics (it was written by a gatetrace that did not keep them)"
        )
    mine = normalizing_wrappers(env)
    where = {
        (p.get("at"), p.get("depth"), p.get("wrapper")): k
        for k, p in enumerate(stored)
        if isinstance(p, dict)
    }
    missing = [p for p, _, _ in mine if (p["at"], p["depth"], p["wrapper"]) not in where]
    if missing or not mine:
        raise GatetraceError(
            f"{path} holds the running statistics of {_text(stored)}, this env has "
            f"{_text([p for p, _, _ in mine])}: wrap it as the training env was (with as many "
            "sub-envs or fewer)"
        )
    todo = []
    for place, w, fields in mine:
        k = where[(place["at"], place["depth"], place["wrapper"])]
        for f in fields:
            if not f.startswith(("obs_rms.", "return_rms.")):  # (the episodes' own sums)
                continue
            value = _stored_value(tensors, f"{PREFIX}{k}.{f}", _get(w, f), str(path), place, f)
            todo.append((w, f, value))
    restore_env_statistics(todo)
    if freeze:
        for _, w, _ in mine:
            w.update_running_mean = False
