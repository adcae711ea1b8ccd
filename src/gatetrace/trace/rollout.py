"""Inference rollouts that record priority traces (SPEC §7).

:func:`rollout` flies ``trajectories`` drones at once in one batched environment, one episode
each, and records every step of each until its episode ends (success, collision, timeout) or
``max_steps`` is reached (outcome ``truncated``). Drone i of a rollout with seed s flies the
episode that ``UrbanDroneEnv().reset(seed=s + i)`` starts, so its wind schedule and (unless
fixed) its preference come from that seed and a rerun gives the same trace; sampled actions
(``deterministic=False``) are drawn from that seed and the step too, so trajectory i is the same
however many trajectories are flown beside it.

With ``faults`` (:mod:`gatetrace.trace.faults`) the policy sees a faulty observation while the
env flies on the true one; the traces keep both (``obs`` and ``obs_true``).

Row t of trajectory i holds the observation o_t the policy saw, the policy's outputs on it
(gates g_t, shares p_t, action probabilities, value), the action a_t, and what the environment
reported for the transition it caused: reward and reward components, and the position, local and
global wind, coverage and clearance *after* the step (docs/env.md, info keys).

:func:`record_traces` loads a model (a model file, a checkpoint or a run folder), runs the
rollout and writes the Parquet trace file; it is what ``gatetrace rollout`` calls.
"""

from __future__ import annotations

import contextlib
import json
import numbers
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numba as nb
import numpy as np
import torch

from gatetrace import __version__
from gatetrace._fields import check_seed, is_int, is_number, json_object
from gatetrace._io import check_writable_file, sha256_file
from gatetrace._memory import physical_memory
from gatetrace.errors import GatetraceError, check_kind
from gatetrace.groups import URBAN_DRONE_GROUPS
from gatetrace.trace.faults import Fault, FaultInjector, as_faults, check_faults_act
from gatetrace.trace.schema import TraceMeta, Traces, write_traces
from gatetrace.wind.base import STREAM_POLICY, hash_uniform, stream_seed

# numba's cache knows this file's text only: the digest of the gatetrace modules its
# cached kernels take code or values from (scripts/numba_stamps.py --write renews it)
_NUMBA_DEPENDS = "gatetrace.wind.base 8f28e35716133728"

__all__ = [
    "RolloutConfig",
    "check_fault_targets",
    "check_model_sha256",
    "check_not_an_input",
    "check_own_keys",
    "check_rollout_fits",
    "choose_actions",
    "frozen_weights",
    "json_object",
    "plain",
    "policy_device",
    "record_traces",
    "rollout",
    "run_env_config",
    "stem_hint",
]


def plain(value: Any) -> Any:
    """A NumPy bool, integer or float as the Python one it holds (``np.int64(3)`` → 3), so
    that the settings' checks take it and the metadata stores a JSON number; anything else
    as it is."""
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, bool | int | float) or not isinstance(value, numbers.Real):
        return value
    return int(value) if isinstance(value, numbers.Integral) else float(value)


@dataclass(frozen=True)
class RolloutConfig:
    """Settings of an inference rollout."""

    trajectories: int = 10
    """Number of trajectories (episodes), flown in parallel, one per drone."""
    deterministic: bool = True
    """Take the most likely action on each axis (True) or sample from the policy (False)."""
    preference: float | None = None
    """Fixed ω0 in [0, 1] for every trajectory; None: drawn per episode from its seed."""
    seed: int = 0
    """Trajectory i uses episode seed ``seed + i`` (wind schedule, preference, sampling)."""
    max_steps: int | None = None
    """Stop a trajectory after this many steps (outcome ``truncated``); None: the env's limit."""
    wind_map: bool = True
    """Store a wind-speed map at flight altitude (trajectory 0's wind at t = 0) for the figures."""
    faults: tuple[Fault, ...] | None = None
    """Sensor faults in what the policy sees (gatetrace.trace.faults: ``Fault``s, or their
    compact text ``wind:stuck@20``); the trace keeps the true observation beside it. None (and
    an empty list, stored as None): none."""

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:  # (np.int64 seeds and counts were refused)
            object.__setattr__(self, name, plain(getattr(self, name)))
        object.__setattr__(self, "faults", as_faults(self.faults) or None)
        n = self.trajectories
        if not (is_int(n) and 1 <= n <= 100_000):
            raise GatetraceError(f"trajectories must be an integer in [1, 100000], got {n!r}")
        w = self.preference
        if w is not None and not (is_number(w) and 0.0 <= w <= 1.0):
            raise GatetraceError(f"the preference ω0 must be in [0, 1], got {w!r}")
        if self.max_steps is not None and not (is_int(self.max_steps) and self.max_steps >= 1):
            raise GatetraceError(f"max_steps must be an integer ≥ 1, got {self.max_steps!r}")
        for name in ("deterministic", "wind_map"):
            if not isinstance(getattr(self, name), bool):
                raise GatetraceError(f"{name} must be true or false, got {getattr(self, name)!r}")
        check_seed(self.seed, self.trajectories)

    def to_dict(self) -> dict[str, Any]:
        """The settings as the trace metadata stores them (``config.rollout``); ``faults``
        only where there are any, so that a rollout without them writes what it wrote before
        faults existed."""
        d = asdict(self)
        del d["faults"]
        if self.faults:
            d["faults"] = [f.to_dict() for f in self.faults]
        return d


def _wind_map(venv: Any, altitude: float, n: int = 64) -> dict[str, Any] | None:
    """Local wind speed of trajectory 0's wind at t = 0 on an n × n grid at ``altitude``, or
    None. (After the flights: drone 0's wind is drawn again for its first episode, since an
    early end started it on the next one; nothing is flown after this.)"""
    from gatetrace.env.kernels import episode_seed

    b = venv.batch
    first = episode_seed(np.uint64(b.keys[0]), np.uint64(0))  # of venv.reset(seed=…)
    b.wind.reset(np.zeros(1, dtype=np.int64), np.array([first], dtype=np.uint64))
    size = float(b.city.size_m)
    xs = (np.arange(n) + 0.5) * size / n
    gx, gy = np.meshgrid(xs, xs)
    m = n * n
    pos = np.stack([gx.ravel(), gy.ravel(), np.full(m, altitude)], axis=1)
    out = [
        np.zeros((m, 3)),
        np.zeros((m, 3)),
        np.zeros(m, np.int64),
        np.zeros(m),
        np.zeros(m, np.int64),
    ]
    try:
        b.wind.sample(pos, np.zeros(m), *out, env_ids=np.zeros(m, dtype=np.int64))
    except (TypeError, ValueError, IndexError):
        return None  # a wind model that cannot answer arbitrary points: no background
    speed = np.linalg.norm(out[0], axis=1).reshape(n, n)
    if not np.all(np.isfinite(speed)):
        return None  # (no background of holes: the trace writer refuses one)
    return {
        "x": xs.round(3).tolist(),
        "y": xs.round(3).tolist(),
        "speed": speed.round(3).tolist(),
        "z_m": altitude,
        "note": f"local wind speed at z = {altitude:g} m, t = 0 s, wind of trajectory 0",
    }


#: The urban drone env's action space: three axes (x, y, z) of three choices (−1, 0, +1).
URBAN_ACTION_NVEC = (3, 3, 3)


def whole_steps_per_second(dt_s: float) -> int:
    """The steps in one second for a step of ``dt_s`` s (the one-second delta's lag), or one
    error if that is not a whole number ≥ 1."""
    sps = 1.0 / float(dt_s)
    if abs(sps - round(sps)) > 1e-9 * max(1.0, sps) or round(sps) < 1:
        raise GatetraceError(
            f"the one-second delta needs a whole number of steps per second; dt_s = {dt_s} s "
            f"gives {sps:g}"
        )
    return round(sps)


def check_fits_urban_env(policy: Any, obs_dim: int) -> None:
    """Refuse a policy whose grouping does not cover the urban drone env's ``obs_dim``
    observation entries, or whose action heads are not its three axes of three choices (a
    policy trained on another env), saying what records its traces. (Its callers check the
    action start first, before the env is made: :func:`check_urban_action_start`.)"""
    pcfg = getattr(policy, "config", None)
    want = getattr(pcfg, "obs_dim", obs_dim)
    heads = [int(c) for c in getattr(pcfg, "action_nvec", URBAN_ACTION_NVEC)]
    if want != obs_dim or heads != list(URBAN_ACTION_NVEC):
        got = (
            f"expects {want} observation entries, the urban drone's env gives {obs_dim}"
            if want != obs_dim
            else f"has the action heads {heads}, the urban drone's env takes "
            f"{list(URBAN_ACTION_NVEC)}"
        )
        raise GatetraceError(
            f"the policy {got}; a policy of another env is flown in that env: "
            "gatetrace.trace.env_rollout.rollout_env records its traces (docs/traces.md)"
        )


def check_policy(policy: Any) -> None:
    """Refuse (one :class:`GatetraceError`) a ``policy`` that cannot be called or has no
    ``initial_state`` (a run folder's path, None): it was an ``AttributeError`` from the first
    step."""
    if not callable(policy) or not callable(getattr(policy, "initial_state", None)):
        raise GatetraceError(
            "the policy must be a GroupGatedPolicy (a run's: gatetrace.train.checkpoint."
            f"load_policy(path)[0]) or a module with its forward and initial_state, got "
            f"{type(policy).__name__}"
        )


def check_urban_action_start(policy: Any) -> None:
    """Refuse a policy of the urban drone's action heads whose run trained on an env of
    another MultiDiscrete start than the urban drone's (0 on every axis; see
    :func:`check_action_start`), before an env is made; a policy of other heads is left to
    :func:`check_fits_urban_env`, which names them."""
    heads = [int(c) for c in getattr(getattr(policy, "config", None), "action_nvec", ())]
    if heads == list(URBAN_ACTION_NVEC):
        check_action_start(policy, [0] * len(heads), "the urban drone's env")


def check_action_start(policy: Any, env_start: Sequence[int], env_name: str) -> None:
    """Refuse (one :class:`GatetraceError`, naming both starts and the run) a policy whose run
    trained on an env of another MultiDiscrete ``start`` than ``env_start`` (one whole number
    per axis; ``env_name`` names the env): flown there, every action would be shifted by the
    difference. Its run's start is the ``action_start`` the loaders give it
    (:func:`gatetrace.train.checkpoint.load_policy`); a policy without one (None, as one built
    by hand) is not refused."""
    run = getattr(policy, "action_start", None)
    if run is None:
        return
    run, env = [int(v) for v in run], [int(v) for v in env_start]
    if run == env:
        return
    source = getattr(policy, "loaded_from", None)
    who = f"the run of {source}" if source else "the policy"
    shift = [e - r for r, e in zip(run, env, strict=False)]
    raise GatetraceError(
        f"{who} was trained on an env whose MultiDiscrete actions start at {run}; {env_name} "
        f"starts them at {env}: flown there, every action would be shifted by {shift}; fly it "
        "on an env of the action space it was trained on"
    )


def policy_device(policy: Any) -> torch.device:
    """The device of the policy's parameters (the CPU for a policy without any), where its
    inputs go; its outputs are brought back to the CPU for the env and the records."""
    params = getattr(policy, "parameters", None)
    first = next(iter(params()), None) if callable(params) else None
    return first.device if isinstance(first, torch.Tensor) else torch.device("cpu")


def frozen_weights(policy: torch.nn.Module) -> contextlib.AbstractContextManager[Any]:
    """``policy.frozen_weights()`` (faster single steps, docs/policy.md) where it has one."""
    method = getattr(policy, "frozen_weights", None)
    return method() if callable(method) else contextlib.nullcontext()


@nb.njit(cache=True)
def _action_uniforms(seeds: np.ndarray, step: int, out: np.ndarray) -> None:
    """``out[i, a, j]``: uniform draw (a, j) of step ``step`` of the episode with seed
    ``seeds[i]`` (counter-based, so a draw depends on nothing but these three)."""
    n, axes, choices = out.shape
    per_step = axes * choices
    for i in range(n):
        s = stream_seed(np.uint64(seeds[i]), STREAM_POLICY)
        for a in range(axes):
            for j in range(choices):
                out[i, a, j] = hash_uniform(s, step * per_step + a * choices + j)


def choose_actions(
    logits: torch.Tensor, deterministic: bool, seeds: np.ndarray | None = None, step: int = 0
) -> torch.Tensor:
    """Actions ``[n, axes]`` from logits ``[n, axes, choices]``: the most likely on each axis,
    or one drawn from the policy (the Gumbel-max trick) with uniforms that depend only on
    episode i's seed ``seeds[i]`` and the ``step`` within it, so that an episode's sampled
    actions do not depend on how many episodes are flown, or batched, beside it."""
    if deterministic:
        return torch.argmax(logits, dim=-1)
    if seeds is None or len(seeds) != logits.shape[0]:
        raise ValueError("sampled actions need one episode seed per row of logits")
    u = np.empty(tuple(logits.shape), dtype=np.float64)
    _action_uniforms(np.asarray(seeds, dtype=np.uint64), int(step), u)
    g = torch.from_numpy(np.clip(u, 1e-20, 1.0 - 1e-7)).to(logits.dtype)
    return torch.argmax(logits - torch.log(-torch.log(g)), dim=-1)


def check_fault_targets(policy: Any, env_config: Any, faults: Sequence[Fault]) -> None:
    """Refuse (one :class:`GatetraceError`) a fault of ``faults`` whose target is neither a
    group of ``policy``'s grouping nor a column, or whose delay is not whole steps of the env
    ``env_config`` (an ``EnvConfig``); before the env is made, which may first build its wind
    field library (minutes: it was refused after that)."""
    groups = getattr(getattr(policy, "config", None), "groups", None) or URBAN_DRONE_GROUPS
    FaultInjector(faults, groups, float(env_config.dt_s), np.zeros(1, dtype=np.uint64))


def check_before_env(
    policy: Any, env_config: Any, config: RolloutConfig, *, faults_act: bool = False
) -> None:
    """What an urban rollout checks before its env is made (which may first build its wind
    field library, minutes): a policy of the env's observation and actions
    (:func:`check_fits_urban_env`) and a step ``dt_s`` of whole steps per second (the
    one-second delta's lag, :func:`whole_steps_per_second`; each was refused once the env was
    made), the faults' targets and delays (:func:`check_fault_targets`) and that its records
    fit in memory (:func:`check_rollout_fits`); ``env_config`` an ``EnvConfig``.
    ``faults_act``: also refuse a fault that starts after the flight's end
    (:func:`~gatetrace.trace.faults.check_faults_act`, naming ``--max-steps`` where the
    config's ``max_steps`` sets that end), as ``gatetrace rollout`` does; :func:`rollout`
    itself flies such a fault, which changes nothing."""
    check_fits_urban_env(policy, URBAN_DRONE_GROUPS.obs_dim)  # (the urban env's, always)
    whole_steps_per_second(env_config.dt_s)
    if config.faults:
        check_fault_targets(policy, env_config, config.faults)
    limit = int(env_config.max_steps)
    steps = limit if config.max_steps is None else min(config.max_steps, limit)
    groups = getattr(getattr(policy, "config", None), "groups", None) or URBAN_DRONE_GROUPS
    check_rollout_fits(config.trajectories, steps, groups, bool(config.faults))
    if faults_act and config.faults:
        cap = ", --max-steps" if steps < limit else ""
        check_faults_act(config.faults, env_config.dt_s, steps, cap)


def record_bytes_per_step(groups: Any, faults: bool) -> int:
    """The bytes an urban rollout's records take per drone and step, as
    :func:`check_rollout_fits` counts them: each step's observation (and with ``faults`` the
    true one too, of the grouping ``groups``), the policy's outputs, the action, reward,
    components and the env's info, twice over for the trace made of them. An upper bound:
    ``python scripts/rollout_memory.py`` measured 366–409 bytes per drone-step at the peak
    (NumPy's allocations, traced) of rollouts of 256 and 1,024 drones on the small env, where
    this gives 658."""
    d, k = int(groups.obs_dim), len(groups)
    axes, choices = len(URBAN_ACTION_NVEC), max(URBAN_ACTION_NVEC)
    # obs (and obs_true), gates and shares, action, probabilities, value, reward, six
    # components, the alive flag, position and the two winds, coverage and clearance
    per = 4 * d * (2 if faults else 1) + 8 * k + 8 * axes + 4 * axes * choices + 12 + 48 + 1
    per += 8 * (3 * 3 + 2)
    return 2 * per


def check_rollout_fits(
    trajectories: int, steps: int, groups: Any, faults: bool, have: int | None = None
) -> None:
    """Refuse (one :class:`GatetraceError`) an urban rollout of ``trajectories`` drones of up
    to ``steps`` steps whose records could not fit in ``have`` bytes (default: this machine's
    memory), before the env is made: each step of each drone is recorded until every one has
    ended (:func:`record_bytes_per_step` a drone-step). Such a rollout flew until the machine
    ran out of memory, whose kill says nothing (by this estimate ``--trajectories 100000`` of
    the default env's 600 steps needs about 37 GiB)."""
    have = physical_memory() if have is None else have
    need = record_bytes_per_step(groups, faults) * int(trajectories) * int(steps)
    if have is not None and need > have:
        raise GatetraceError(
            f"{trajectories:,} trajectories of up to {steps:,} steps record up to about "
            f"{need / 2**30:.1f} GiB (every step of every drone until all have ended, and the "
            f"trace made of them), more than the {have / 2**30:.1f} GiB of memory here: fly "
            "fewer at once (trajectory i of seed s is the episode of seed s + i, so rollouts of "
            "seeds s, s + n, … fly the same ones in parts), or cap their steps (--max-steps)"
        )


def check_model_sha256(model_sha256: Any) -> None:
    """Refuse (one :class:`GatetraceError`) a ``model_sha256`` that is neither None nor a
    SHA-256 as 64 lowercase hex digits (what ``gatetrace rollout`` records of its model file,
    and the report's Table 1 shows), before the flights."""
    if model_sha256 is not None and not (
        isinstance(model_sha256, str)
        and len(model_sha256) == 64
        and all(c in "0123456789abcdef" for c in model_sha256)
    ):
        raise GatetraceError(
            "model_sha256 must be None or the model file's SHA-256 as 64 lowercase hex digits, "
            f"got {model_sha256!r}"
        )


def check_own_keys(extra_config: dict[str, Any], own: Any) -> None:
    """Refuse (one :class:`GatetraceError`) a key of ``extra_config`` that is one of ``own``,
    the entries of the metadata ``config`` that the rollout records itself: ``{"policy": …}``
    replaced the policy's recorded settings without a word."""
    taken = [k for k in extra_config if k in own]
    if taken:
        raise GatetraceError(
            f"extra_config may not hold {taken[0]!r}: the traces record their own "
            f"{taken[0]} settings under it (give the setting another name)"
        )


def rollout(
    policy: torch.nn.Module,
    env_config: Any = None,
    config: RolloutConfig | None = None,
    *,
    model_sha256: str | None = None,
    extra_config: dict[str, Any] | None = None,
    progress: Callable[[int, int, int], None] | None = None,
) -> Traces:
    """Fly ``config.trajectories`` episodes with ``policy`` and return their traces.

    Args:
        policy: a :class:`gatetrace.policy.GroupGatedPolicy` (any module with its forward and
            ``initial_state``, returning :class:`gatetrace.policy.outputs.PolicyOutput`).
        env_config: an ``EnvConfig``, preset name or dict (see docs/env.md); None: the default.
        config: rollout settings.
        model_sha256: the SHA-256 of the model file (64 lowercase hex digits, or None),
            stored in the metadata; anything else is refused before the flights.
        extra_config: more settings to store in the metadata ``config`` (e.g. the run's; a
            dict of JSON without the keys that the rollout records itself, ``env``,
            ``rollout`` and ``policy``; else refused before the flights).
        progress: called after each step as ``progress(steps flown, step limit, trajectories
            ended)``; it sees the flights and changes nothing in the traces.
    """
    from gatetrace.env import OUTCOME_NAMES, REWARD_COMPONENTS, UrbanDroneVectorEnv

    check_policy(policy)
    check_kind(config, (RolloutConfig, type(None)), "the rollout config")
    cfg = config or RolloutConfig()
    extra_config = json_object(extra_config, "extra_config")  # (before the flights)
    check_model_sha256(model_sha256)  # (any text was stored, and shown as the model's)
    check_urban_action_start(policy)  # (before the env is made)
    pcfg = getattr(policy, "config", None)
    described = hasattr(pcfg, "to_dict")
    check_own_keys(extra_config, ("env", "rollout", *(["policy"] if described else [])))
    n = cfg.trajectories
    from gatetrace.env.urban_drone import make_config

    env_config = make_config(env_config, {})
    check_before_env(policy, env_config, cfg)  # (it may first build its wind field library)
    venv = UrbanDroneVectorEnv(n, config=env_config, seed=cfg.seed, autoreset_mode="NextStep")
    env_cfg = venv.config
    sps = whole_steps_per_second(env_cfg.dt_s)
    groups = venv.groups
    # the gates are the policy's: its grouping (any partition of the observation) names them
    groups = getattr(pcfg, "groups", None) or groups
    limit = env_cfg.max_steps if cfg.max_steps is None else min(cfg.max_steps, env_cfg.max_steps)
    options = {"preference": cfg.preference} if cfg.preference is not None else None
    obs, _ = venv.reset(seed=cfg.seed, options=options)
    seeds, state, start, alive, outcome, rec = start_recording(policy, n, cfg.seed)
    # (the faults' targets checked before the flights; the env's state is never touched)
    faults = FaultInjector(cfg.faults, groups, env_cfg.dt_s, seeds) if cfg.faults else None
    if faults is not None:
        rec["obs_true"] = []
    # the inputs go to the policy's device, its outputs come back to the CPU (a policy on a
    # GPU was torch's error of tensors on two devices)
    device = policy_device(policy)
    # the torch thread count a policy on the CPU runs on (the products' rounding depends on
    # it; None if it changes during the flight, e.g. by a hook of the caller's)
    threads: int | None = torch.get_num_threads() if device.type == "cpu" else None
    with torch.no_grad(), frozen_weights(policy):
        for t in range(limit):
            if threads is not None and torch.get_num_threads() != threads:
                threads = None
            seen = obs if faults is None else faults.apply(obs, t)
            o = torch.as_tensor(seen, dtype=torch.float32).to(device)
            out = policy(o, state, start.to(device))
            state, start = out.state, torch.zeros(n, dtype=torch.bool)
            logits = out.logits.cpu()
            a = choose_actions(logits, cfg.deterministic, seeds, t).numpy().astype(np.int64)
            nobs, rew, term, trunc, info = venv.step(a)
            record_step(rec, seen, out, a, rew, info["reward_components"], alive)
            if faults is not None:
                rec["obs_true"].append(np.asarray(obs, dtype=np.float32))
            for key in URBAN_INFO:
                rec[key].append(info[key])
            done = (term | trunc) & alive
            for i in np.flatnonzero(done):
                code = int(info["outcome"][i])
                outcome[i] = OUTCOME_NAMES[code] if 0 < code < len(OUTCOME_NAMES) else "truncated"
            alive &= ~done
            obs = nobs
            if progress is not None:
                progress(t + 1, limit, n - int(alive.sum()))
            if not alive.any():
                break
    city = venv.batch.city
    extra: dict[str, Any] = {"city": city.to_dict(), "city_digest": city.digest()}
    if threads is not None:  # (the replay of gatetrace explain runs on it again)
        extra["torch_threads"] = threads
    if cfg.wind_map:
        wm = _wind_map(venv, float(env_cfg.altitude_m))
        if wm is not None:
            extra["wind_map"] = wm
    run_config = {"env": env_cfg.to_dict(), "rollout": cfg.to_dict()}
    if described:
        run_config["policy"] = pcfg.to_dict()
    run_config.update(extra_config)
    meta = TraceMeta(
        groups=groups,
        steps_per_second=sps,
        dt_s=float(env_cfg.dt_s),
        reward_components=tuple(REWARD_COMPONENTS),
        action_nvec=URBAN_ACTION_NVEC,
        variant=str(getattr(pcfg, "variant", "unknown")),
        seed=cfg.seed,
        model_sha256=model_sha256,
        package_version=__version__,
        config=json.loads(json.dumps(run_config, default=str)),
        extra=extra,
    )
    return traces_from_records(meta, rec, outcome)


#: What a rollout records at each step (lists of ``[n, ...]`` arrays): the policy's inputs and
#: outputs, the env's reward, its components and, under the urban env's info keys
#: (:data:`URBAN_INFO`), the position, winds, coverage and clearance after the step.
URBAN_INFO = ("position", "wind", "global_wind", "coverage", "clearance")
RECORDS = ("obs", "gates", "shares", "action", "probs", "value", "reward", "comps", "alive",
           *URBAN_INFO)  # fmt: skip


def start_recording(policy: Any, n: int, seed: int) -> tuple[
    np.ndarray, Any, torch.Tensor, np.ndarray, np.ndarray, dict[str, list[np.ndarray]]
]:  # fmt: skip
    """What a rollout of ``n`` trajectories of seeds ``seed`` … ``seed + n − 1`` starts from:
    their seeds (for sampled actions), the policy's initial state, the episode-start flags,
    the mask of the trajectories still recording, their outcomes (``truncated`` until they
    end) and the empty per-step records (:data:`RECORDS`); puts the policy in eval mode."""
    policy.eval()
    return (
        seed + np.arange(n, dtype=np.uint64),
        policy.initial_state(n),
        torch.ones(n, dtype=torch.bool),
        np.ones(n, dtype=bool),
        np.array(["truncated"] * n, dtype=object),
        {k: [] for k in RECORDS},
    )


def record_step(
    rec: dict[str, list[np.ndarray]], obs: np.ndarray, out: Any, action: np.ndarray,
    reward: Any, comps: np.ndarray, alive: np.ndarray,
) -> None:  # fmt: skip
    """Append one step's observation, policy outputs (on the CPU), action, reward and reward
    components, and the mask of the trajectories still recording, to ``rec``."""
    rec["obs"].append(np.asarray(obs, dtype=np.float32))
    rec["gates"].append(out.gates.cpu().numpy())
    rec["shares"].append(out.shares.cpu().numpy())
    rec["action"].append(action)
    rec["probs"].append(torch.softmax(out.logits, dim=-1).cpu().numpy())
    rec["value"].append(out.value.cpu().numpy())
    rec["reward"].append(np.asarray(reward, dtype=np.float64))
    rec["comps"].append(comps)
    rec["alive"].append(alive.copy())


def traces_from_records(
    meta: TraceMeta, rec: dict[str, list[np.ndarray]], outcome: np.ndarray
) -> Traces:
    """The :class:`Traces` of per-step records ``rec`` (:data:`RECORDS`) and each trajectory's
    ``outcome``, in trajectory-major rows."""
    flat, traj, step = trajectory_rows(rec)
    comps = flat("comps")
    f32 = {k: flat(k).astype(np.float32) for k in ("gates", "shares", "probs", "value", "reward")}
    return Traces(
        meta=meta,
        trajectory=traj.astype(np.int32),
        step=step.astype(np.int32),
        time_s=step * float(meta.dt_s),
        obs=flat("obs"),
        gates=f32["gates"],
        shares=f32["shares"],
        action=flat("action").astype(np.int16),
        action_probs=f32["probs"],
        value=f32["value"],
        reward=f32["reward"],
        reward_components={
            c: comps[:, j].astype(np.float32) for j, c in enumerate(meta.reward_components)
        },
        position=flat("position"),
        wind_local=flat("wind").astype(np.float32),
        wind_global=flat("global_wind").astype(np.float32),
        coverage=flat("coverage").astype(np.float32),
        clearance_m=flat("clearance").astype(np.float32),
        outcome=flat_outcomes(outcome, step),
        obs_true=flat("obs_true") if rec.get("obs_true") else None,
    )


def trajectory_rows(
    rec: dict[str, list[np.ndarray]],
) -> tuple[Any, np.ndarray, np.ndarray]:
    """From per-step records ``rec[key]`` (lists of ``[n, ...]`` arrays, with ``rec["alive"]``
    the ``[n]`` masks of the trajectories still recording at each step): a function
    ``flat(key)`` giving the trajectory-major rows of one record (trajectory 0's steps, then
    trajectory 1's, …), and the rows' trajectory and step numbers."""
    steps_taken = np.stack(rec["alive"]).sum(axis=0)  # [n] steps recorded per trajectory
    n = steps_taken.size

    def flat(key: str) -> np.ndarray:
        x = np.stack(rec[key])  # [T, n, ...]
        return np.concatenate([x[: steps_taken[i], i] for i in range(n)])

    traj = np.concatenate([np.full(steps_taken[i], i) for i in range(n)])
    step = np.concatenate([np.arange(steps_taken[i]) for i in range(n)])
    return flat, traj, step


def flat_outcomes(outcome: np.ndarray, step: np.ndarray) -> np.ndarray:
    """Each trajectory's outcome on each of its rows (``step``: the rows' step numbers)."""
    starts = np.flatnonzero(step == 0)
    counts = np.diff(np.append(starts, step.size))
    return np.repeat(np.asarray(outcome, dtype=object), counts)


def run_env_config(model: Path, file: Path | None = None) -> Any:
    """The env of the model's training run, if there is one: the ``env`` section of its
    config.json (the one beside the model, or for a checkpoint in a run's ``checkpoints``
    folder the run folder's), else, without a config.json, the one the model file records
    (``run``, as a training run writes it; a checkpoint's ``config``); None where neither
    says (the env defaults).

    The section is ``{"preset", "overrides", "resolved"}`` (gatetrace.train.envs): the resolved
    settings are used when present, else the preset with its overrides. Settings that are not
    an env's are refused with one :class:`GatetraceError` naming the file, and so is a model
    file that records a training env other than the one its config.json names (a model copied
    into another run's folder, an edited config.json), naming both files and the settings that
    differ. ``file``: the file the policy is read from (default: the one ``load_policy`` reads
    for ``model``).
    """
    from gatetrace.train.checkpoint import model_file, recorded_run

    model = Path(model)
    if file is None:
        with contextlib.suppress(GatetraceError):  # (a missing model gets its own error later)
            file = model_file(model)
    record = recorded_run(file) if file is not None else None
    recorded = record.get("env") if record else None
    folder = model if model.is_dir() else model.parent
    configs = [folder / "config.json"]
    if folder.name == "checkpoints":  # (a checkpoint's run folder; above a model file lies
        configs.append(folder.parent / "config.json")  # a folder of other things)
    cand = next((c for c in configs if c.is_file()), None)
    if cand is None:
        if record and not recorded:
            raise _env_not_known(file)
        return _section_env(recorded, f"{file} (the training env it records)")
    try:
        data = json.loads(cand.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        raise GatetraceError(f"{cand} is not a readable run config") from None
    if not isinstance(data, dict):
        raise GatetraceError(f"{cand} is not a readable run config (not a JSON object)")
    section = data.get("env")
    if not section and not recorded:
        raise _env_not_known(cand)
    flown = _section_env(section, cand)
    if recorded and recorded != section:
        mine = _section_env(recorded, f"{file} (the training env it records)")
        _check_same_env(mine, flown, file, cand)
    return flown


def _env_not_known(where: Path) -> GatetraceError:
    """The error for a run whose record holds no env: a ``Trainer`` of the Python API trained
    it on an env it was handed (one's own, or the urban drone's with settings it did not
    record); flown on the env defaults, an own env's policy of 16 entries and three axes of
    three choices was flown in the urban drone's env without a word."""
    return GatetraceError(
        f"{where} records no env: the run was trained through the Python API on an env handed "
        "to its Trainer, which is not known here; record its traces on that env with "
        "gatetrace.trace.env_rollout.rollout_env (docs/traces.md), or name the urban drone's "
        "env to fly it there (--env PRESET; env_config= in Python)"
    )


def _section_env(env: Any, where: Any) -> Any:
    """The env a run config's ``env`` section describes (its resolved settings as a dict, else
    the ``EnvConfig`` of its preset and overrides; None for a section that names neither),
    its site checked; an error names ``where``."""
    from gatetrace.env import EnvConfig, env_preset
    from gatetrace.train.envs import check_site

    if not env:
        return None
    if not isinstance(env, dict):
        raise GatetraceError(
            f"{where}: env must be an object with preset, overrides and resolved, got {env!r}"
        )
    try:
        if env.get("resolved"):
            check_site(env, EnvConfig.from_dict(env["resolved"]))  # here, to name the file
            return dict(env["resolved"])
        if env.get("preset"):
            overrides = env.get("overrides") or {}
            if not isinstance(overrides, dict):
                raise GatetraceError(f"env overrides must be an object, got {overrides!r}")
            return env_preset(str(env["preset"]), **overrides)
    except GatetraceError as exc:
        raise GatetraceError(f"{where}: {exc}") from None
    return None


def _check_same_env(recorded: Any, flown: Any, file: Any, config: Path) -> None:
    """Refuse (one :class:`GatetraceError`) a model file ``file`` whose ``recorded`` training
    env is not the env ``flown`` that its run's ``config`` names, naming the settings that
    differ (as ``train --resume`` names them) with their first values."""
    from gatetrace.env.urban_drone import make_config
    from gatetrace.train.trainer import _differing

    a, b = make_config(recorded, {}).to_dict(), make_config(flown, {}).to_dict()
    diff = _differing("env", a, b)
    if not diff:
        return

    def value(d: dict[str, Any], name: str) -> str:
        for key in name.split(".")[1:]:
            d = d.get(key) if isinstance(d, dict) else None
        text = json.dumps(d, default=str)
        return text if len(text) <= 40 else text[:37] + "..."

    shown = ", ".join(
        f"{name} ({value(a, name)} in the model file, {value(b, name)} in {config.name})"
        for name in diff[:3]
    )
    more = f" and {len(diff) - 3} more" if len(diff) > 3 else ""
    raise GatetraceError(
        f"{file} was trained in another env than the one {config} names; they differ in "
        f"{shown}{more}: fly it from its own run's folder, or name the env to fly (--env)"
    )


def model_name(model: str | os.PathLike[str]) -> str:
    """The name a result or a trace gives the model it flew: the last part of the path given
    (a run folder's name, a model file's), or the folder's own name for a path that ends in
    none (``.``, ``..``: it was the empty name, and ``gatetrace evaluate .`` printed
    ": success …")."""
    path = Path(model)
    if path.name in ("", ".", ".."):
        path = path.resolve()
    return path.name or str(path)


def check_not_an_input(out: str | os.PathLike[str], model: str | os.PathLike[str]) -> None:
    """Refuse (one :class:`GatetraceError`) an output file that is one of the files a command
    flying ``model`` reads: the model file (a run folder's model or newest checkpoint) or the
    run's ``config.json``; writing there would destroy the run. Creates nothing."""
    from gatetrace.train.checkpoint import model_file

    out, model = Path(out), Path(model)
    if not out.is_file():
        return  # (a file that is not there is read by no one)
    folder = model if model.is_dir() else model.parent
    configs = [c for c in (folder / "config.json", folder.parent / "config.json") if c.is_file()]
    reads = {"the run config": configs[:1]}  # (the one run_env_config reads)
    with contextlib.suppress(GatetraceError):  # (a missing model gets its own error later)
        reads["the model file"] = [model_file(model)]
    for what, files in reads.items():
        for f in files:
            if f.is_file() and os.path.samefile(out, f):
                raise GatetraceError(f"cannot write {out}: it is {what} that is read ({f})")


def record_traces(
    model: str | os.PathLike[str],
    out: str | os.PathLike[str],
    config: RolloutConfig | None = None,
    env_config: Any = None,
    *,
    before_flying: Callable[[Any], None] | None = None,
    progress: Callable[[int, int, int], None] | None = None,
) -> Path:
    """Load ``model``, fly the rollout and write the trace file ``out`` (a ``.parquet`` file,
    atomically).

    ``env_config`` None takes the env settings of the model's training run when there are any
    (:func:`run_env_config`: its config.json, else the env the model file records; a model
    file whose recorded env differs from its config.json's is refused before anything is
    flown), else the env defaults. ``before_flying`` is called with the
    ``EnvConfig`` to be flown once everything is checked and before the env is made (``gatetrace
    rollout`` says there that the env first builds its wind field library). ``progress``: as
    :func:`rollout`'s.
    """
    from gatetrace.train.checkpoint import load_policy, model_file

    check_kind(config, (RolloutConfig, type(None)), "the rollout config")
    check_writable_file(out)  # before the rollout, not after it
    check_not_an_input(out, model)
    if Path(out).suffix.lower() != ".parquet":  # (-o x.txt wrote a Parquet file named .txt)
        raise GatetraceError(
            f"a trace file must end in .parquet, got {Path(out).name}{stem_hint(out, '.parquet')}"
        )
    model = Path(model)
    # the file the policy is read from, chosen once: hashed after loading, a run folder's
    # checkpoint written meanwhile was taken for it, and a model file replaced meanwhile was
    # named as the traces' model
    file = model_file(model)
    before = sha256_file(file) if file.is_file() else None
    policy, _ = load_policy(file)
    sha = sha256_file(file)
    if sha != before:
        raise GatetraceError(
            f"{file} changed while the policy was read from it (a training run writing it?); "
            "record the traces again once it is written"
        )
    check_urban_action_start(policy)  # (before the env is made or a word said of it)
    if env_config is None:
        env_config = run_env_config(model, file)
    from gatetrace.env.urban_drone import make_config

    cfg = config or RolloutConfig()
    flown = make_config(env_config, {})
    # (it may first build its wind field library; a fault that would never act is refused)
    check_before_env(policy, flown, cfg, faults_act=True)
    if before_flying is not None:
        before_flying(flown)
    traces = rollout(
        policy, flown, config, model_sha256=sha, extra_config={"model": model_name(model)},
        progress=progress,
    )  # fmt: skip
    check_finite_values(traces)
    return write_traces(out, traces)


def stem_hint(path: str | os.PathLike[str], suffix: str) -> str:
    """What an error adds for a file named ``suffix`` alone (``.parquet``), which has no
    suffix but a hidden name (the error said "must end in .parquet, got .parquet")."""
    name = Path(path).name
    return f" (a name before the {suffix}, e.g. traces{suffix})" if name.lower() == suffix else ""


def check_finite_values(traces: Traces) -> None:
    """Refuse (one :class:`GatetraceError`) traces with a non-finite value on any step,
    naming the first one's trajectory and step; where a fault changed that step's
    observation, saying that the faults' values were too large for the network's float32
    (it said that the model file may be damaged, of a good model under noise of σ = 1e38)."""
    bad = ~np.isfinite(traces.value)
    if not bad.any():
        return
    r = int(np.flatnonzero(bad)[0])
    at = f" (trajectory {int(traces.trajectory[r])}, step {int(traces.step[r])})"
    seen, true = traces.obs[r], traces.obs_true[r] if traces.obs_true is not None else None
    if true is not None and not np.array_equal(seen, true):
        raise GatetraceError(
            f"the policy produced non-finite values{at} on an observation that a fault changed "
            f"(entries up to {float(np.max(np.abs(seen))):.3g}): the faults' values are too "
            "large for the network's float32; give a smaller std or bias"
        )
    raise GatetraceError(
        f"the policy produced non-finite values{at}; the model file may be damaged"
    )
