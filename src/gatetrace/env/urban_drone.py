"""The urban-drone Gymnasium environment (one drone)."""

from __future__ import annotations

import numbers
from typing import Any, ClassVar

import gymnasium as gym
import numba
import numpy as np
from gymnasium import spaces

from gatetrace.env.config import EnvConfig, env_preset
from gatetrace.env.core import (
    OUTCOME_NAMES,
    REWARD_COMPONENTS,
    DroneBatch,
    as_array,
    preference_option,
    reset_options,
)
from gatetrace.errors import GatetraceError
from gatetrace.groups import URBAN_DRONE_GROUPS

__all__ = [
    "OBS_HIGH",
    "OBS_LOW",
    "UrbanDroneEnv",
    "make_config",
    "observation_space",
    "reward_space",
]

#: Bounds of the 16-D observation (SPEC §4): goal, kinematics, wind in [−1, 1]; the rest in [0, 1].
OBS_LOW = np.array([-1.0] * 9 + [0.0] * 7, dtype=np.float32)
OBS_HIGH = np.ones(16, dtype=np.float32)


def observation_space() -> spaces.Box:
    """The 16-D float32 observation space."""
    return spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)


def reward_space() -> spaces.Box:
    """Bounds of the 6 reward components (MO-Gymnasium ``reward_space``), float64 as the vector
    rewards are (a float32 space contains no float64 array: ``contains`` was always False)."""
    low = np.array([-100.0, -0.01, -0.01, 0.0, -10.0, -0.1])
    high = np.array([100.0, 0.0, 0.0, 10.0, 0.0, 10.0])
    return spaces.Box(low, high, dtype=np.float64)


def make_config(config: EnvConfig | str | dict | None, overrides: dict[str, Any]) -> EnvConfig:
    """An :class:`EnvConfig` from a config, a preset name or a dict, plus keyword overrides.

    None means the ``default`` preset: the paper's scene with the building-shaped field wind.
    """
    if config is None:
        base = env_preset("default")
    elif isinstance(config, str):
        base = env_preset(config)
    elif isinstance(config, dict):
        base = EnvConfig.from_dict(config)
    elif isinstance(config, EnvConfig):
        base = config
    else:
        raise GatetraceError(
            f"env config must be an EnvConfig, a preset name or a dict, got {type(config).__name__}"
        )
    return base.replace(**overrides) if overrides else base


def no_render_modes(env: str, render_mode: Any) -> GatetraceError:
    """The refusal of a ``render_mode``: the envs have none. Stable-Baselines3's
    ``make_vec_env(env_id)`` asks for ``"rgb_array"`` unless its ``env_kwargs`` say otherwise, so
    the message says how to build that (it said only that there are none)."""
    return GatetraceError(
        f"{env} has no render modes, got render_mode={render_mode!r} (for a picture of the "
        "city: `gatetrace city show`); Stable-Baselines3's make_vec_env(env_id) asks for "
        "'rgb_array' by default: give it env_kwargs={'render_mode': None, ...}, or "
        "lambda: gym.make(env_id, ...) in place of the id"
    )


class UrbanDroneEnv(gym.Env):
    """A drone flies between two corners of a Manhattan-like city in a time-varying wind.

    ## Description

    The drone starts at one corner of a square city (default: 914.4 m, ceiling 60.96 m) and must
    reach the opposite corner and hold there, trading off flight time (weight ω0) against staying
    in radio coverage of two signal towers (weight ω1 = 1 − ω0), while avoiding buildings and
    strong-wind zones. This is the task of Sun et al. (2026), §3.3, as fixed by SPEC §4.

    ## Action Space

    ``MultiDiscrete([3, 3, 3])``: per axis (x east, y north, z up) 0 → −1, 1 → 0, 2 → +1. The
    commanded velocity is ``(a − 1) · v_max`` and the drone moves with ``v_actual = v_intended +
    w_t`` for ``dt_s`` seconds.

    ## Observation Space

    ``Box(16,)`` float32, in the order and grouping of :data:`gatetrace.groups.URBAN_DRONE_GROUPS`:

    | index | group | content | unit before scaling | scaling |
    |---|---|---|---|---|
    | 0–2 | goal | target − position | m | ÷ (size, size, ceiling), clipped to [−1, 1] |
    | 3–5 | kinematics | actual velocity | m/s | ÷ (v_max + max wind), in [−1, 1] |
    | 6–8 | wind | local wind at the drone | m/s | ÷ max wind, clipped to [−1, 1] |
    | 9–11 | position | absolute position | m | ÷ (size, size, ceiling), in [0, 1] |
    | 12 | signal | coverage indicator C_t | – | 0 or 1 |
    | 13–14 | penalty | preference weights ω0, ω1 | – | in [0, 1], sum 1 |
    | 15 | distance | clearance to buildings / boundary | m | min(·, sensor range) ÷ sensor range |

    ## Rewards

    The scalar reward is the sum of six components (paper eq. 24–31), each in
    ``info["reward_components"]`` (order :data:`REWARD_COMPONENTS`): distance progress
    ``(d_{t−1} − d_t)/d_0 · 100`` (``d_0``: the start's distance, at least the longest step, so
    the term lies in [−100, 100]); time ``−0.01·ω0``; coverage ``−0.01·ω1`` when out of coverage;
    success ``+10``; collision ``−10``; detour ``−0.1 · closeness`` per step inside a strong-wind
    zone and ``+10`` once per zone approached and left nearer the target without entering
    (not for a zone the drone starts in or beside). With
    ``reward_mode="vector"`` the step returns the 6-vector (MO-Gymnasium convention) and
    ``reward_space`` bounds it.

    ## Starting State

    Position: ``corner_margin_m`` inside the start corner at ``altitude_m`` (with
    ``start_reach`` below 1: a point of the street route to the target, ``EnvConfig.start_reach``);
    velocity zero;
    ω0 ~ U(0, 1) unless ``preference`` is set (config or ``options={"preference": ω0}``); wind
    schedule drawn per episode. ``random_corners`` draws the corner pair per episode.

    ## Episode End

    Terminated on success (within ``target_radius_m`` of the target for ``hold_steps``
    consecutive steps) or collision (inside a building, outside the square, at or below the
    ground, at or above the ceiling; the path of each step is checked). Truncated after
    ``time_limit_s`` (``max_steps`` steps), unless that last step collided or succeeded (then
    it is terminated only). ``info["outcome"]``: 0 running, 1 success, 2 collision, 3 timeout.

    ## Arguments

    ``gymnasium.make("gatetrace/UrbanDrone-v1", config="small", dt_s=0.5, ...)``: ``config`` is
    an :class:`EnvConfig`, a preset name (``default``, ``small``) or a dict; further keywords
    override its fields. ``reward_mode``: ``scalar`` (default) or ``vector``.

    ## Version History

    * v1: a step's path is checked against every grid cell it crosses, and a colliding drone
      stops just past the first point of contact (v0 checked samples one cell apart, so a step
      that cut a building cell's corner flew through it). In the same unreleased version 0.1.0,
      before any release: the distance term's scale d_0 is at least the longest step, so that
      the term stays in [−100, 100] (a start within a step of the target gave ±1,000; the
      presets' full routes are unchanged), and ``max_steps`` rounds ``time_limit_s / dt_s``
      as written in decimal, halves up (1.25 s of 0.5 s steps are 3 steps, not 2).
    * v0: initial version.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "render_fps": 2}

    def __init__(
        self,
        config: EnvConfig | str | dict | None = None,
        reward_mode: str = "scalar",
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        if reward_mode not in ("scalar", "vector"):
            raise GatetraceError(f"reward_mode must be 'scalar' or 'vector', got {reward_mode!r}")
        if render_mode is not None:
            raise no_render_modes("UrbanDroneEnv", render_mode)
        self.config = make_config(config, overrides)
        self.reward_mode = reward_mode
        self.render_mode = None
        self._batch = DroneBatch(1, self.config)
        self.observation_space = observation_space()
        self.action_space = spaces.MultiDiscrete([3, 3, 3])
        self.reward_space = reward_space()
        self.reward_dim = len(REWARD_COMPONENTS)
        self.groups = URBAN_DRONE_GROUPS
        self.reward_components = REWARD_COMPONENTS
        self.outcome_names = OUTCOME_NAMES
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.config.dt_s)}
        self._keyed = False
        self._done = True

    @property
    def batch(self) -> DroneBatch:
        """The underlying one-row :class:`DroneBatch` (city, grid, wind model, state)."""
        return self._batch

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        opts = reset_options(options, ("preference",))
        # every option is checked before the seed is applied: a refused reset changes nothing
        pref = preference_option(opts["preference"], 1) if "preference" in opts else None
        if seed is not None:  # (NumPy integers too, as the vector env takes them)
            if not isinstance(seed, numbers.Integral) or isinstance(seed, bool) or seed < 0:
                raise GatetraceError(f"reset seed must be None or a whole number ≥ 0, got {seed!r}")
            seed = int(seed)
        super().reset(seed=seed)
        b = self._batch
        if seed is not None or not self._keyed:
            key = self.np_random.integers(0, 2**63, dtype=np.int64)
            b.set_keys(np.zeros(1, np.int64), np.array([key]).astype(np.uint64))
            self._keyed = True
        prev = numba.get_num_threads()
        numba.set_num_threads(1)  # one drone: a parallel launch only costs
        try:
            b.reset_rows(np.zeros(1, np.int64), pref=pref)
        finally:
            numba.set_num_threads(prev)
        self._done = False
        return b.obs[0].copy(), b.info(0)

    def render(self) -> None:
        """Nothing: ``render_mode`` None, the only one, computes no render (Gymnasium's
        convention; it raised a bare NotImplementedError). Pictures of the city and flown paths:
        ``gatetrace city show`` and the trace report."""
        return None

    def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        if self._done:
            raise GatetraceError("step() called on a finished episode; call reset() first")
        b = self._batch
        shape_error = "action must have shape (3,) (MultiDiscrete([3, 3, 3]))"
        a = as_array(action, shape_error)
        if a.size != 3:  # ([1, 3] and [3, 1] are taken as the one action they hold)
            raise GatetraceError(f"{shape_error}, got {a.shape}")
        a = b.check_actions(a.reshape(1, 3))
        prev = numba.get_num_threads()
        numba.set_num_threads(1)
        try:
            b.step_all(a)
        finally:
            numba.set_num_threads(prev)
        term = bool(b.term[0])
        trunc = bool(b.trunc[0])
        self._done = term or trunc
        reward = b.comps[0].copy() if self.reward_mode == "vector" else float(b.reward[0])
        return b.obs[0].copy(), reward, term, trunc, b.info(0)
