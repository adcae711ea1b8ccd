"""The natively batched urban-drone vector env (Gymnasium 1.x ``VectorEnv``)."""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any, ClassVar

import numba
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from gatetrace.env import kernels as K
from gatetrace.env.config import EnvConfig
from gatetrace.env.core import (
    OUTCOME_NAMES,
    REWARD_COMPONENTS,
    DroneBatch,
    option_array,
    preference_option,
    reset_options,
)
from gatetrace.env.urban_drone import (
    make_config,
    no_render_modes,
    observation_space,
    reward_space,
)
from gatetrace.errors import GatetraceError, counted, noun
from gatetrace.groups import URBAN_DRONE_GROUPS

__all__ = ["UrbanDroneVectorEnv"]


class UrbanDroneVectorEnv(VectorEnv):
    """N urban drones stepped together with array kernels (no Python loop over drones).

    Same task, spaces and units as :class:`gatetrace.env.UrbanDroneEnv` (see its docstring);
    this class only batches it.

    Args:
        num_envs: N drones.
        config: an :class:`EnvConfig`, a preset name or a dict; keyword ``overrides`` replace
            fields.
        seed: if given, the first :meth:`reset` without a seed uses it (checked here, as a
            reset's seed is).
        autoreset_mode: ``NextStep`` (Gymnasium's default: the step after an episode end
            resets that drone, returning its first observation with reward 0) or ``SameStep``
            (the step that ends an episode returns the next episode's first observation; the
            final observation is in ``info["final_obs"]`` where ``info["_final_obs"]``).
        reward_mode: ``scalar`` (rewards ``[N]``) or ``vector`` (``[N, 6]``).
        copy: return a copy of the observation buffer (else a view overwritten next step);
            True or False.
        num_threads: numba threads for the kernels (0: all of ``numba.get_num_threads()``).
            Default 1: on a shared or busy machine a parallel kernel waits for its slowest
            thread, which costs far more than it gains; use 0 or 2+ on a dedicated machine with
            N in the thousands. Results do not depend on it.

    Seeding: ``reset(seed=s)`` gives drone i the stream of a single env reset with seed
    ``s + i`` (as Gymnasium's ``SyncVectorEnv`` does), so this env equals
    ``SyncVectorEnv([UrbanDroneEnv] * N)`` step for step. A list of N seeds is accepted too;
    a None in it leaves that drone's stream going on, as there.

    Info (arrays, row i = drone i; see docs/env.md): ``reward_components`` ``[N, 6]``,
    ``outcome`` ``[N]`` int8, ``is_success`` ``[N]`` bool, ``position``, ``velocity``, ``wind``,
    ``global_wind``, ``target`` ``[N, 3]``, ``coverage``, ``clearance`` ``[N]``, ``preference``
    ``[N, 2]``, ``zone``, ``hold``, ``elapsed_steps`` ``[N]``, each with its Gymnasium ``_key``
    mask. In SameStep mode they describe the transition just taken (the final step for drones
    whose episode ended).
    """

    metadata: ClassVar[dict[str, Any]] = {
        "autoreset_mode": AutoresetMode.NEXT_STEP,
        "render_modes": [],
    }

    def __init__(
        self,
        num_envs: int,
        config: EnvConfig | str | dict | None = None,
        seed: int | None = None,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        reward_mode: str = "scalar",
        copy: bool = True,
        num_threads: int = 1,
        **overrides: Any,
    ) -> None:
        # gymnasium.make_vec passes what gymnasium.make would turn into a TimeLimit wrapper:
        # the same limit here (it was ignored, so the vector env ran longer episodes than the
        # single envs of the same call)
        max_episode_steps = overrides.pop("max_episode_steps", None)
        render_mode = overrides.pop("render_mode", None)
        if render_mode is not None:
            raise no_render_modes("UrbanDroneVectorEnv", render_mode)
        self.config = make_config(config, overrides)
        if max_episode_steps is not None and max_episode_steps != -1:  # (-1: no TimeLimit)
            if not _whole(max_episode_steps) or max_episode_steps < 1:
                raise GatetraceError(
                    f"max_episode_steps must be a whole number ≥ 1, got {max_episode_steps!r}"
                )
            if max_episode_steps < self.config.max_steps:
                limit = int(max_episode_steps) * self.config.dt_s
                self.config = self.config.replace(time_limit_s=limit)
        try:
            self.autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise GatetraceError(
                f"autoreset_mode must be NextStep or SameStep, got {autoreset_mode!r}"
            ) from None
        if self.autoreset_mode == AutoresetMode.DISABLED:
            raise GatetraceError(
                "autoreset_mode Disabled is not supported; use NextStep or SameStep"
            )
        if reward_mode not in ("scalar", "vector"):
            raise GatetraceError(f"reward_mode must be 'scalar' or 'vector', got {reward_mode!r}")
        if not _whole(num_envs) or not 1 <= num_envs <= 10_000_000:
            raise GatetraceError(
                f"num_envs must be a whole number in [1, 10000000], got {num_envs!r}"
            )
        self.num_envs = int(num_envs)
        if not _whole(num_threads) or not 0 <= num_threads <= 1024:
            raise GatetraceError(
                f"num_threads must be a whole number in [0, 1024], got {num_threads!r}"
            )
        if not isinstance(copy, bool | np.bool_):  # ("no" copied, None returned the buffer)
            raise GatetraceError(f"copy must be True or False, got {copy!r}")
        if seed is not None:  # (refused here, not at the first reset, which names its own seed;
            # and before the scene and its wind are built, which on a GeoJSON site can take
            # minutes)
            _seeds(seed, self.num_envs, "UrbanDroneVectorEnv")
        self._threads = int(num_threads) or numba.config.NUMBA_NUM_THREADS
        self._threads = min(self._threads, numba.config.NUMBA_NUM_THREADS)
        self._b = DroneBatch(self.num_envs, self.config)
        self.reward_mode = reward_mode
        self.copy = bool(copy)
        self.single_observation_space = observation_space()
        self.single_action_space = spaces.MultiDiscrete([3, 3, 3])
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_reward_space = reward_space()
        self.reward_space = batch_space(self.single_reward_space, self.num_envs)
        self.reward_dim = len(REWARD_COMPONENTS)
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        self.groups = URBAN_DRONE_GROUPS
        self.reward_components = REWARD_COMPONENTS
        self.outcome_names = OUTCOME_NAMES
        self.render_mode = None
        self._pending = np.zeros(self.num_envs, np.bool_)
        self._unreset = np.ones(self.num_envs, np.bool_)  # never reset: no episode to step
        self._any_unreset = True
        self._mask = np.ones(self.num_envs, np.bool_)
        self._mask.flags.writeable = False
        self._init_seed = seed
        self._keyed = False

    @property
    def batch(self) -> DroneBatch:
        """The underlying :class:`DroneBatch` (city, grid, wind model, state arrays)."""
        return self._b

    def set_start_reach(self, reach: float) -> None:
        """Start-curriculum level of the episodes that start from now on (see
        ``EnvConfig.start_reach``)."""
        self._b.set_start_reach(reach)

    @property
    def start_reach(self) -> float:
        """The current start-curriculum level (1: the task's own start corner)."""
        return self._b.start_reach

    # -- seeding -------------------------------------------------------------------------

    def _seed_keys(
        self, seed: int | Sequence[int | None] | None, ids: np.ndarray | None = None
    ) -> None:
        """New stream keys from ``seed`` (drone i: ``seed + i``, or ``seed[i]``) for drones
        ``ids`` (None: all); the others keep theirs, as Gymnasium's vector envs reseed only the
        sub-envs they reset. A drone whose ``seed[i]`` is None keeps its stream too (as a
        sub-env reset with seed None continues its generator), or before its first reset gets
        a random one."""
        n = self.num_envs
        seeds = [None] * n if seed is None else _seeds(seed, n)
        keys = np.zeros(n, dtype=np.int64)
        if None in seeds:
            keys[:] = np.random.default_rng().integers(0, 2**63, size=n, dtype=np.int64)
        for i, s in enumerate(seeds):  # one generator per drone, as UrbanDroneEnv.reset(seed=s)
            if s is not None:
                keys[i] = seeding.np_random(s)[0].integers(0, 2**63, dtype=np.int64)
        if ids is None or not self._keyed:
            ids = np.arange(n, dtype=np.int64)
        elif seed is not None:
            ids = ids[[seeds[i] is not None for i in ids]]
        self._b.set_keys(ids, keys.astype(np.uint64)[ids])
        self._keyed = True

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset all drones (or those in ``options["reset_mask"]``).

        ``options["preference"]``: a fixed ω0, scalar or ``[N]``, for these episodes.
        """
        prev = numba.get_num_threads()
        numba.set_num_threads(self._threads)
        try:
            return self._reset(seed, options)
        finally:
            numba.set_num_threads(prev)

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        prev = numba.get_num_threads()
        numba.set_num_threads(self._threads)
        try:
            return self._step(actions)
        finally:
            numba.set_num_threads(prev)

    def render(self) -> None:
        """Nothing, as :meth:`gatetrace.env.UrbanDroneEnv.render` (``render_mode`` None)."""
        return None

    def _reset(
        self, seed: int | Sequence[int | None] | None, options: dict[str, Any] | None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None and not self._keyed and self._init_seed is not None:
            seed = self._init_seed
        b = self._b
        opts = reset_options(options, ("preference", "reset_mask"))
        mask = self._mask
        if "reset_mask" in opts:
            mask = _reset_mask(opts["reset_mask"], self.num_envs).copy()
            mask.flags.writeable = False
            ids = np.flatnonzero(mask).astype(np.int64)
        else:
            ids = np.arange(self.num_envs, dtype=np.int64)
        pref = None  # (checked before the seed is applied: a refused reset changes nothing)
        if "preference" in opts:
            pref = preference_option(opts["preference"], self.num_envs)[ids]
        if seed is not None or not self._keyed:
            self._seed_keys(seed, ids)
        if _whole(seed):  # (VectorEnv's own seeding, as Gymnasium's vector envs call it: its
            # np_random_seed is the seed, where it was a random one)
            super().reset(seed=int(seed))
        if ids.size:
            b.reset_rows(ids, pref=pref)
        self._pending[ids] = False
        if self._any_unreset:
            self._unreset[ids] = False
            self._any_unreset = bool(self._unreset.any())
        obs = b.obs.copy() if self.copy else b.obs
        return obs, self._info(mask)

    def _step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        b = self._b
        if self._any_unreset:  # (it flew the zero state: a collision at the origin)
            never = np.flatnonzero(self._unreset)
            shown = ", ".join(map(str, never[:10])) + (", …" if never.size > 10 else "")
            raise GatetraceError(
                f"step() called before {noun(never.size, 'drone')} [{shown}] "
                f"{'was' if never.size == 1 else 'were'} ever reset; call reset() first"
            )
        a = b.check_actions(actions)
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            if self._pending.any():
                ids = np.flatnonzero(self._pending).astype(np.int64)
                b.reset_rows(ids, sample_wind=False)
                b.mode[:] = K.MODE_STEP
                b.mode[ids] = K.MODE_RESET
            else:
                b.mode[:] = K.MODE_STEP
            b.move(a)
            b.sample_wind()
            b.finish()
            np.logical_or(b.term, b.trunc, out=self._pending)
            info = self._info()
            rew = b.comps.copy() if self.reward_mode == "vector" else b.reward.copy()
            term, trunc = b.term.copy(), b.trunc.copy()
        else:
            b.step_all(a)
            rew = b.comps.copy() if self.reward_mode == "vector" else b.reward.copy()
            term, trunc = b.term.copy(), b.trunc.copy()
            info = self._info()
            done = term | trunc
            if done.any():
                ids = np.flatnonzero(done).astype(np.int64)
                info["final_obs"] = b.obs.copy()
                info["_final_obs"] = done
                b.reset_rows(ids)
        obs = b.obs.copy() if self.copy else b.obs
        return obs, rew, term, trunc, info

    def _info(self, mask: np.ndarray | None = None) -> dict[str, Any]:
        """The info arrays, each with its ``_key`` mask: ``mask`` (the drones just reset by a
        masked reset, as Gymnasium's vector envs mark them), else every drone."""
        info = self._b.info()
        for k in list(info):
            info["_" + k] = self._mask if mask is None else mask
        return info


def _reset_mask(value: Any, n: int) -> np.ndarray:
    """``options["reset_mask"]`` as ``[n]`` bool: n booleans, at least one True (as Gymnasium's
    vector envs take it); anything else is one error (indices [0, 2] or numbers were read as a
    mask before, and a mask without a True reset nothing)."""
    a = option_array(value)
    if a is None or a.dtype != np.bool_ or a.shape != (n,):
        shown = repr(value) if a is None or a.size <= 8 else f"shape {a.shape}, dtype {a.dtype}"
        raise GatetraceError(
            f"options['reset_mask'] must be {n} boolean{'s' if n > 1 else ''} (True: reset "
            f"that drone), got {shown}"
        )
    if not a.any():  # (as Gymnasium's vector envs refuse it, instead of resetting nothing)
        raise GatetraceError(
            "options['reset_mask'] resets no drone: it needs at least one True (as Gymnasium's "
            "vector envs ask); leave the reset out where no drone is to be reset"
        )
    return a


def _whole(v: Any) -> bool:
    """An integer (Python or NumPy), not a bool."""
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _seeds(seed: Any, n: int, what: str = "reset") -> list[int | None]:
    """The N drone seeds of ``reset(seed=...)``: ``seed + i`` for a whole number, else the N
    given, each a whole number or None (that drone unseeded, as Gymnasium's vector envs take
    a list of ``int | None``); anything else is one error (not numpy's or Python's
    TypeError) whose message starts with ``what`` (the constructor's seed names the class)."""
    if _whole(seed):
        seeds: list[int | None] = [int(seed) + i for i in range(n)]
    elif (isinstance(seed, Sequence) and not isinstance(seed, str | bytes)) or (
        isinstance(seed, np.ndarray) and seed.ndim == 1  # (a 0-d one was a TypeError)
    ):
        seeds = list(seed)
        if len(seeds) != n:
            raise GatetraceError(
                f"{what} got {counted(len(seeds), 'seed')} for {counted(n, 'drone')}"
            )
        if not all(s is None or _whole(s) for s in seeds):
            raise GatetraceError(f"{what} seeds must be whole numbers or None, got {seed!r}")
        seeds = [None if s is None else int(s) for s in seeds]
    else:
        raise GatetraceError(
            f"{what} seed must be None, a whole number ≥ 0 or a list of {n} of them (or None), "
            f"got {seed!r}"
        )
    low = min((s for s in seeds if s is not None), default=0)
    if low < 0:
        raise GatetraceError(f"{what} seeds must be ≥ 0, got {low}")
    return seeds
