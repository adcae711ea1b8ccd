"""The batched simulation core shared by the single env and the vector env.

``DroneBatch`` holds the state of N drones as arrays and advances them with the kernels of
:mod:`gatetrace.env.kernels`. The single env is a ``DroneBatch`` with N = 1, so the two agree
exactly whenever the per-drone streams agree.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from typing import Any

import numpy as np

from gatetrace._threads import launch_numba_pool, refuse_forked_pool
from gatetrace.city.grid import CityGrid, build_grid
from gatetrace.city.model import CORNERS, City
from gatetrace.env import kernels as K
from gatetrace.env.config import EnvConfig
from gatetrace.errors import GatetraceError, counted, noun
from gatetrace.wind.base import WindModel
from gatetrace.wind.factory import make_wind_model

__all__ = [
    "OUTCOME_NAMES",
    "REWARD_COMPONENTS",
    "DroneBatch",
    "as_array",
    "load_city",
    "option_array",
    "preference_option",
    "reset_options",
    "scene_for",
]

#: Names of the reward components, in column order of ``info["reward_components"]``.
REWARD_COMPONENTS = ("distance", "time", "coverage", "success", "collision", "detour")
#: Outcome codes of ``info["outcome"]``: index → name.
OUTCOME_NAMES = ("running", "success", "collision", "timeout")

_CORNER_ORDER = ("sw", "se", "ne", "nw")
_ROUTE_MARGIN_M = 8.0  # metres: least clearance of the start curriculum's route
_VALIDATED: set[tuple] = set()


def load_city(config: EnvConfig) -> City:
    """The city that ``config.city`` names (built-in name or GeoJSON path)."""
    from gatetrace.city.manhattan import builtin_city

    if config.city in ("manhattan", "small"):
        return builtin_city(config.city, seed=config.city_seed)
    from gatetrace.city.geojson import load_geojson

    return load_geojson(
        config.city,
        height_unit=config.geojson_height_unit,
        fit=config.geojson_fit,
        default_height_m=config.geojson_default_height_m,
        crs=config.geojson_crs,
        repair=config.geojson_repair,
    )


def scene_for(config: EnvConfig) -> tuple[City, CityGrid, np.ndarray]:
    """City, grid and the ``[4, 3]`` corner points (sw, se, ne, nw) of ``config``, validated.

    Raises:
        GatetraceError: if a start or target is inside a building, outside the volume, or no
            free route joins a start and a target that the config can draw.
    """
    city = load_city(config)
    if config.altitude_m >= city.ceiling_m:
        raise GatetraceError(
            f"env altitude_m ({config.altitude_m} m) must be below the ceiling ({city.ceiling_m} m)"
        )
    if 2 * config.corner_margin_m >= city.size_m:
        raise GatetraceError(
            f"env corner_margin_m ({config.corner_margin_m} m) must be under half the square"
        )
    grid = build_grid(city, config.resolution_m)
    corners = np.array(
        [city.corner_point(c, config.corner_margin_m, config.altitude_m) for c in _CORNER_ORDER]
    )
    if config.random_corners:
        pairs = [(a, b) for a in _CORNER_ORDER for b in _CORNER_ORDER if a != b]
    else:
        pairs = [(config.start_corner, config.target_corner)]
    for a, b in pairs:
        key = (grid.key, a, b, config.corner_margin_m, config.altitude_m)
        if key in _VALIDATED:
            continue
        pa = tuple(corners[_CORNER_ORDER.index(a)])
        pb = tuple(corners[_CORNER_ORDER.index(b)])
        try:
            grid.check_route(pa, pb, f"start {a} / target {b} of city {city.name!r}")
        except GatetraceError as exc:  # say which settings move the points
            # (and how a GeoJSON site was read: a unit mistaken shows in the fitting's note)
            read = f"; the city's notes: {'; '.join(city.notes)}" if city.notes else ""
            raise GatetraceError(
                f"{exc}; move the corner points inwards with corner_margin_m (now "
                f"{config.corner_margin_m:g} m), change altitude_m (now {config.altitude_m:g} m) "
                "or the corners (start_corner, target_corner, random_corners): env settings, "
                "e.g. --env-set corner_margin_m=40 (`gatetrace city show|info`: --corner-margin, "
                f"--altitude){read}"
            ) from None
        _VALIDATED.add(key)
    return city, grid, corners


class DroneBatch:
    """State and dynamics of N drones (arrays, one row per drone).

    One drone (the single env) runs the kernels' serial twins: the same row code without a
    parallel launch, which a process forked from one whose numba pool runs (Gymnasium's
    ``AsyncVectorEnv``) could not make.

    Args:
        num_envs: N.
        config: task settings.
    """

    def __init__(self, num_envs: int, config: EnvConfig) -> None:
        # (a string was Python's ValueError, 2.5 and True were taken as 2 and 1 drones, and a
        # preset name for the config an AttributeError)
        whole = isinstance(num_envs, numbers.Integral) and not isinstance(num_envs, bool)
        if not whole or not 1 <= num_envs <= 10_000_000:
            raise GatetraceError(
                f"num_envs must be a whole number in [1, 10000000], got {num_envs!r}"
            )
        if not isinstance(config, EnvConfig):
            raise GatetraceError(
                f"a DroneBatch's config must be an EnvConfig (env_preset(name) gives a preset's), "
                f"got {type(config).__name__}"
            )
        n = int(num_envs)
        self.n = n
        self.config = config
        if n > 1:  # (one drone runs serially: below)
            refuse_forked_pool(f"a batch of {n} drones (UrbanDroneVectorEnv)")
        # numba's pool now, not at the first step's kernel, which reset torch's thread count
        launch_numba_pool()
        self.city, self.grid, self.corners = scene_for(config)
        wind_options = dict(config.wind_options)
        if config.wind != "uniform":
            # the wind's own building mask (zero wind, no zone inside) on the collision grid
            wind_options.setdefault("grid_res", config.resolution_m)
        self.wind: WindModel = make_wind_model(
            config.wind,
            city=self.city,
            num_envs=n,
            schedule=config.wind_schedule,
            horizon_s=config.time_limit_s + config.dt_s,
            options=wind_options,
        )
        self.max_wind = float(self.wind.max_speed)
        if not (math.isfinite(self.max_wind) and self.max_wind >= 0.0):
            # (a NaN in a field library or a surrogate's prediction: every wind observation
            # would be NaN, divided by it)
            raise GatetraceError(
                f"the {config.wind!r} wind model's max_speed is {self.max_wind} m/s, not a "
                "finite bound on the local wind (its fields hold NaN or infinite values?)"
            )
        if getattr(self.wind, "max_zones", 64) > 64:
            raise GatetraceError("a wind model may expose at most 64 strong-wind zones")
        # the drones' velocities go to a model that reads them (the field wind's gusts, whose
        # time scales follow the airspeed); any other is called as before, without them
        self._wind_vel = getattr(self.wind, "uses_velocity", False) is True
        self.v_norm = config.v_max_mps + self.max_wind
        # d_0, the distance term's scale, is at least the longest step (each axis at most v_max
        # plus the wind): no step changes the distance by more than it, so the term lies in
        # [−100, 100] (reward_space) whatever the config; a start within a step of the target
        # (a low start-curriculum reach, adjacent corners near the middle) made it ±1,000
        self.min_d0 = max(math.sqrt(3.0) * self.v_norm * config.dt_s, 1e-6)
        self.max_steps = config.max_steps  # (read once: an exact decimal quotient, ~0.1 ms)
        self.w_norm = max(self.max_wind, 1e-6)
        self.towers = np.array(self.city.towers, dtype=np.float64).reshape(-1, 2)
        self.start_idx = _CORNER_ORDER.index(config.start_corner)
        self.target_idx = _CORNER_ORDER.index(config.target_corner)
        f64 = np.float64
        self.keys = np.zeros(n, dtype=np.uint64)
        self.episode = np.zeros(n, dtype=np.uint64)
        self.pos = np.zeros((n, 3), f64)
        self.vel = np.zeros((n, 3), f64)
        self.target = np.zeros((n, 3), f64)
        self.pref = np.zeros((n, 2), f64)
        self.wind_local = np.zeros((n, 3), f64)
        self.wind_global = np.zeros((n, 3), f64)
        self.zone = np.full(n, -1, np.int64)
        self.close = np.zeros(n, f64)
        self.near = np.full(n, -1, np.int64)
        self.prev_near = np.full(n, -1, np.int64)
        self.near_d = np.zeros(n, f64)
        self.m_entered = np.zeros(n, np.uint64)
        self.m_rewarded = np.zeros(n, np.uint64)
        self.collided = np.zeros(n, np.bool_)
        self.t_step = np.zeros(n, np.int64)
        self.hold = np.zeros(n, np.int64)
        self.d0 = np.ones(n, f64)
        self.dprev = np.zeros(n, f64)
        self.coverage = np.zeros(n, f64)
        self.clearance = np.zeros(n, f64)
        self.comps = np.zeros((n, K.NUM_COMPONENTS), f64)
        self.reward = np.zeros(n, f64)
        self.term = np.zeros(n, np.bool_)
        self.trunc = np.zeros(n, np.bool_)
        self.outcome = np.zeros(n, np.int8)
        self.obs = np.zeros((n, 16), np.float32)
        self.mode = np.zeros(n, np.int8)
        self._all = np.arange(n, dtype=np.int64)
        self._t = np.zeros(n, f64)
        self._fixed_pref = -1.0 if config.preference is None else float(config.preference)
        self.start_reach = 1.0
        self._route: tuple[np.ndarray, np.ndarray] | None = None
        if config.start_reach < 1.0:
            self.set_start_reach(config.start_reach)

    # -- start curriculum ----------------------------------------------------------------
    def set_start_reach(self, reach: float) -> None:
        """Start later episodes on the route, up to ``reach`` × its length from the target
        (1: at the start corner). See ``EnvConfig.start_reach``."""
        if isinstance(reach, bool | np.bool_) or not isinstance(reach, numbers.Real):
            # (None or a list was a TypeError, "abc" a ValueError; "0.5" and True were taken)
            raise GatetraceError(f"start_reach must be a number in (0, 1], got {reach!r}")
        reach = float(reach)
        if not (0.0 < reach <= 1.0):
            raise GatetraceError(f"start_reach must be in (0, 1], got {reach}")
        if reach < 1.0 and self.config.random_corners:
            raise GatetraceError("start_reach below 1 needs fixed corners (random_corners off)")
        if reach < 1.0 and self._route is None:
            from gatetrace.env.pilot import ScriptedPilot, altitude_note

            c = self.config
            pilot = ScriptedPilot(self.grid, c.v_max_mps, c.dt_s, margin_m=_ROUTE_MARGIN_M)
            try:
                route = pilot.plan(self.corners[self.start_idx], self.corners[self.target_idx])
            except GatetraceError:  # (it spoke of a scripted pilot that nobody had asked for)
                near = altitude_note(c.altitude_m, _ROUTE_MARGIN_M, self.city.ceiling_m)
                raise GatetraceError(
                    f"start_reach below 1 starts episodes on a street route from the start "
                    f"corner {c.start_corner} to the target corner {c.target_corner}, but city "
                    f"{self.city.name!r} has no route with {_ROUTE_MARGIN_M:g} m clearance at "
                    f"altitude_m {c.altitude_m:g} m{f' ({near})' if near else ''}; keep "
                    "start_reach at 1 (no start "
                    "curriculum: the trainer's curriculum off), or change altitude_m or the "
                    "corners"
                ) from None
            steps = np.linalg.norm(np.diff(route, axis=0), axis=1)
            to_go = np.concatenate([np.cumsum(steps[::-1])[::-1], [0.0]])
            self._route = (np.ascontiguousarray(route), to_go)
        self.start_reach = reach

    @property
    def route_length_m(self) -> float:
        """Length of the start-curriculum route in m (0 before one is planned)."""
        return 0.0 if self._route is None else float(self._route[1][0])

    # -- seeding -------------------------------------------------------------------------
    def set_keys(self, ids: np.ndarray, keys: np.ndarray) -> None:
        """Give drones ``ids`` new stream keys (uint64) and restart their episode counters."""
        self.keys[ids] = keys
        self.episode[ids] = 0

    # -- episode starts ------------------------------------------------------------------
    def reset_rows(
        self, ids: np.ndarray, pref: np.ndarray | None = None, sample_wind: bool = True
    ) -> None:
        """Start new episodes for rows ``ids`` (``[M]`` int64).

        ``pref``: ``[M]`` fixed ω0 per row (negative: draw); None uses the config. With
        ``sample_wind`` the rows' first observation is computed now (else by the next
        :meth:`finish` call, which must then cover them in ``MODE_RESET``).
        """
        m = ids.shape[0]
        if pref is None:
            pref = np.full(m, self._fixed_pref)
        seeds = np.empty(m, dtype=np.uint64)
        (K.reset_kernel_serial if self.n == 1 else K.reset_kernel)(
            ids,
            self.keys,
            self.episode,
            pref,
            bool(self.config.random_corners),
            self.start_idx,
            self.target_idx,
            self.corners,
            self.pos,
            self.vel,
            self.target,
            self.pref,
            self.hold,
            self.t_step,
            self.prev_near,
            self.m_entered,
            self.m_rewarded,
            self.outcome,
            seeds,
        )
        if self.start_reach < 1.0 and self._route is not None:
            route, to_go = self._route
            hi = self.start_reach * to_go[0]
            K.route_start_kernel(ids, seeds, route, to_go, min(50.0, hi), hi, self.pos)
        self.wind.reset(ids, seeds)
        if not sample_wind:
            return
        if m == self.n:
            self.sample_wind()
        else:
            w = np.empty((m, 3))
            g = np.empty((m, 3))
            zo = np.empty(m, np.int64)
            cl = np.empty(m)
            ne = np.empty(m, np.int64)
            vel = {"vel": self.vel[ids]} if self._wind_vel else {}  # (zero: just reset)
            self.wind.sample(self.pos[ids], np.zeros(m), w, g, zo, cl, ne, env_ids=ids, **vel)
            self.wind_local[ids] = w
            self.wind_global[ids] = g
            self.zone[ids] = zo
            self.close[ids] = cl
            self.near[ids] = ne
        self.mode[ids] = K.MODE_RESET
        self.finish(ids)

    # -- steps ---------------------------------------------------------------------------
    def move(self, actions: np.ndarray) -> None:
        """Integrate rows in ``MODE_STEP`` with ``actions`` ``[N, 3]`` in {0, 1, 2}."""
        c = self.config
        (K.move_kernel_serial if self.n == 1 else K.move_kernel)(
            self.mode,
            actions,
            self.pos,
            self.vel,
            self.wind_local,
            self.t_step,
            c.v_max_mps,
            c.dt_s,
            self.grid.height,
            self.grid.res,
            self.city.size_m,
            self.city.ceiling_m,
            self.collided,
        )

    def sample_wind(self) -> None:
        """Local and global wind and zones for all rows at their position and episode time (and,
        to a wind model that reads them, with the velocity of the step that brought them there)."""
        np.multiply(self.t_step, self.config.dt_s, out=self._t)
        vel = {"vel": self.vel} if self._wind_vel else {}
        self.wind.sample(
            self.pos, self._t, self.wind_local, self.wind_global, self.zone, self.close, self.near,
            **vel,
        )  # fmt: skip

    def finish(self, ids: np.ndarray | None = None) -> None:
        """Rewards, episode ends and observations for rows ``ids`` (None: all) by their mode."""
        c = self.config
        (K.finish_kernel_serial if self.n == 1 else K.finish_kernel)(
            self._all if ids is None else ids,
            self.mode,
            self.pos,
            self.vel,
            self.target,
            self.pref,
            self.wind_local,
            self.zone,
            self.close,
            self.near,
            self.collided,
            self.t_step,
            self.hold,
            self.d0,
            self.dprev,
            self.prev_near,
            self.near_d,
            self.m_entered,
            self.m_rewarded,
            self.towers,
            self.city.coverage_radius_m,
            self.grid.clearance,
            self.grid.res,
            self.city.size_m,
            self.city.ceiling_m,
            c.target_radius_m,
            int(c.hold_steps),
            self.max_steps,
            c.sensor_range_m,
            self.v_norm,
            self.w_norm,
            self.min_d0,
            self.coverage,
            self.clearance,
            self.comps,
            self.reward,
            self.term,
            self.trunc,
            self.outcome,
            self.obs,
        )

    def step_all(self, actions: np.ndarray) -> None:
        """One transition for every row (no autoreset)."""
        self.mode[:] = K.MODE_STEP
        self.move(actions)
        self.sample_wind()
        self.finish()

    def info(self, rows: slice | int = slice(None)) -> dict[str, Any]:
        """Copies of the per-drone diagnostics (see docs/env.md for keys and units)."""
        return {
            "reward_components": self.comps[rows].copy(),
            "outcome": self.outcome[rows].copy(),
            # (the Gymnasium/SB3 convention: what rollout_env, the trainer's default and SB3's
            # evaluation read success from; without it they counted every episode a failure)
            "is_success": self.outcome[rows] == K.OUTCOME_SUCCESS,
            "position": self.pos[rows].copy(),
            "velocity": self.vel[rows].copy(),
            "wind": self.wind_local[rows].copy(),
            "global_wind": self.wind_global[rows].copy(),
            "coverage": self.coverage[rows].copy(),
            "clearance": self.clearance[rows].copy(),
            "preference": self.pref[rows].copy(),
            "target": self.target[rows].copy(),
            "zone": self.zone[rows].copy(),
            "hold": self.hold[rows].copy(),
            "elapsed_steps": self.t_step[rows].copy(),
        }

    def check_actions(self, actions: Any) -> np.ndarray:
        """``actions`` as a contiguous ``[N, 3]`` int64 array with entries in {0, 1, 2}; else
        one error naming the first entry at fault (its drone and axis) and how many there are."""
        a = as_array(actions, f"actions must have shape ({self.n}, 3)")
        if a.shape != (self.n, 3):
            raise GatetraceError(f"actions must have shape ({self.n}, 3), got {a.shape}")
        if a.dtype.kind not in "iub":
            if a.dtype.kind != "f":
                raise GatetraceError(
                    f"actions must be whole numbers in {{0, 1, 2}}, got dtype {a.dtype} (the "
                    f"first entry {_shown(a[0, 0])})"
                )
            if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
                # (it said "non-integer entries" for a NaN or an infinity, and named none)
                bad = ~np.isfinite(a) | (a != np.round(a))
                raise GatetraceError(
                    f"actions must be whole numbers in {{0, 1, 2}}, got "
                    f"{_first_entry(a, bad, self.n)}"
                )
            if a.min() < 0 or a.max() > 2:  # (before the cast, which wraps a huge float)
                _out_of_range(a, self.n)
        elif a.min() < 0 or a.max() > 2:  # (before the cast, which wraps a huge uint64)
            _out_of_range(a, self.n)
        return np.ascontiguousarray(a, dtype=np.int64)


def _first_entry(a: np.ndarray, bad: np.ndarray, n: int) -> str:
    """The first entry of ``a`` ``[n, 3]`` where ``bad``, with its place, and the count of
    the others (``-1 on axis 0``, ``nan on drone 4, axis 2 (and 3 more entries)``)."""
    r, k = (int(i) for i in np.argwhere(bad)[0])
    where = f"axis {k}" if n == 1 else f"drone {r}, axis {k}"
    more = int(np.count_nonzero(bad)) - 1
    others = f" (and {counted(more, 'more entry', 'more entries')})" if more else ""
    return f"{_shown(a[r, k])} on {where}{others}"


def _shown(value: Any) -> str:
    """An action entry as a message shows it: the Python value's repr, cut at 40 characters."""
    value = value.item() if isinstance(value, np.generic) else value
    shown = repr(value)
    return shown if len(shown) <= 40 else shown[:40] + "…"


def _out_of_range(a: np.ndarray, n: int) -> None:
    """Refuse actions outside {0, 1, 2}, naming the first and the indices' meaning (the paper
    writes the actions −1, 0, +1, which are the indices 0, 1, 2 here)."""
    bad = (a < 0) | (a > 2)
    raise GatetraceError(
        "actions must be in {0, 1, 2} (MultiDiscrete([3, 3, 3]): on each axis 0 → −v_max, "
        "1 → 0, 2 → +v_max; the paper's −1, 0, +1 are 0, 1, 2 here), got "
        f"{_first_entry(a, bad, n)}"
    )


def as_array(value: Any, shape_error: str) -> np.ndarray:
    """``np.asarray(value)``; a nested sequence that is no array (rows of different lengths)
    is one error starting with ``shape_error``, not numpy's ValueError, and a value that
    refuses to become an array (a torch tensor on a GPU or one that requires grad) one error
    saying why, in its own words."""
    try:
        return np.asarray(value)
    except ValueError:
        shown = _start(value)
        raise GatetraceError(f"{shape_error}, got a ragged sequence {shown}") from None
    except (TypeError, RuntimeError) as exc:
        # (a CUDA tensor was called a ragged sequence, one that requires grad was torch's
        # RuntimeError)
        raise GatetraceError(
            f"{shape_error}, got {_start(value)}, which does not convert to a NumPy array: {exc}"
        ) from None


def option_array(value: Any) -> np.ndarray | None:
    """``np.asarray(value)`` of a reset option, or None for text and for a value that is no
    array (a ragged list, ``[0.1, [0.2]]``: numpy's ValueError), which the option's own error
    then refuses."""
    if isinstance(value, str | bytes):
        return None
    try:
        return np.asarray(value)
    except (ValueError, TypeError, RuntimeError):
        return None


def _start(value: Any) -> str:
    """``repr(value)`` on one line, cut at 80 characters (a batch of thousands of rows: its
    start)."""
    shown = " ".join(repr(value).split())
    return shown if len(shown) <= 80 else shown[:80] + "…"


def reset_options(options: Any, known: tuple[str, ...]) -> Mapping[str, Any]:
    """The ``options`` of a reset (None: none), checked: a mapping of the ``known`` keys only,
    so that a misspelt one (``"prefrence"``) is one error instead of being ignored."""
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise GatetraceError(f"reset options must be a dict, got {type(options).__name__}")
    unknown = [k for k in options if k not in known]
    if unknown:
        raise GatetraceError(
            f"unknown {noun(len(unknown), 'reset option')} {', '.join(map(repr, unknown))}; the "
            f"options are {', '.join(known)}"
        )
    return options


def preference_option(value: Any, n: int) -> np.ndarray:
    """``options["preference"]`` of a reset of ``n`` drones as ``[n]`` float64 ω0 values: one
    number for all, or ``n`` numbers, each in [0, 1]; anything else is one error."""
    a = option_array(value)
    if (
        a is None
        or a.dtype.kind not in "iuf"
        or a.shape not in ((), (1,), (n,))
        or not np.all(np.isfinite(a))
        or np.any(a < 0.0)
        or np.any(a > 1.0)
    ):
        many = "" if n == 1 else f" or a list of {n} of them"
        raise GatetraceError(
            f"options['preference'] (ω0) must be in [0, 1]: a number{many}, got {value!r}"
        )
    return np.ascontiguousarray(np.broadcast_to(a.astype(np.float64), (n,)))


def corner_names() -> tuple[str, ...]:
    """Corner order of :func:`scene_for`'s points."""
    assert set(_CORNER_ORDER) == set(CORNERS)
    return _CORNER_ORDER
