"""Configuration of the urban-drone task (SPEC §4) and its named presets."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np

from gatetrace._fields import check_fields
from gatetrace.city.model import CORNERS, GEOJSON_FITS, HEIGHT_UNITS, MAX_BUILDING_HEIGHT_M
from gatetrace.errors import GatetraceError, either
from gatetrace.wind.schedule import WindScheduleConfig

__all__ = ["ENV_PRESETS", "EnvConfig", "env_preset"]


@dataclass(frozen=True)
class EnvConfig:
    """Every setting of the urban-drone task. Units: metres, seconds, m/s."""

    city: str = "manhattan"
    """Built-in city (``manhattan``, ``small``) or a path to a GeoJSON file of buildings."""
    city_seed: int = 0
    """Seed of the Manhattan generator, ≥ 0 (0 for the other cities, which it would not
    change)."""
    geojson_height_unit: str = "m"
    """Unit of GeoJSON height properties without an explicit unit: ``m`` or ``ft`` (not of
    those whose unit is fixed: NYC's ``heightroof`` in feet, ``height_m`` and Overture Maps'
    heights in metres; docs/city.md)."""
    geojson_fit: str = "clip"
    """How GeoJSON buildings are fitted to the square: ``clip`` (centred square) or ``scale``."""
    geojson_default_height_m: float | None = None
    """Height for GeoJSON buildings without height or levels, in m; None makes them an error."""
    geojson_crs: str | None = None
    """Coordinate reference system of the GeoJSON (e.g. ``EPSG:2263``; ``local``: metres as they
    are); None takes the file's legacy ``crs`` member, else detects lon/lat (docs/city.md)."""
    geojson_repair: bool = False
    """Repair invalid GeoJSON footprints (self-intersecting rings) with shapely's ``make_valid``
    instead of refusing them; the city's notes list the repaired features."""
    resolution_m: float = 2.0
    """Cell size of the height map and clearance grid, in m."""
    dt_s: float = 0.5
    """Decision interval Δt in s (0.5 s: the one-second delta is 2 steps)."""
    time_limit_s: float = 300.0
    """Episode time limit in s (truncation) of ``max_steps`` steps: ``time_limit_s / dt_s``
    rounded to a whole number, halves up (see :attr:`max_steps`)."""
    v_max_mps: float = 15.0
    """Maximum commanded speed per axis, m/s (paper eq. 35)."""
    target_radius_m: float = 10.0
    """The target counts as reached within this distance, in m."""
    hold_steps: int = 20
    """Consecutive steps within the target radius needed for success (τ_hold)."""
    altitude_m: float = 30.0
    """Altitude of the start and the target, in m."""
    corner_margin_m: float = 15.0
    """Inset of the start and the target from their corners along x and y, in m."""
    start_corner: str = "sw"
    """Start corner (sw, se, ne, nw) when ``random_corners`` is off."""
    target_corner: str = "ne"
    """Target corner when ``random_corners`` is off."""
    random_corners: bool = False
    """Draw a random start corner and a random other target corner per episode."""
    start_reach: float = 1.0
    """Start-curriculum level in (0, 1]. 1: start at the start corner (the task). Below 1: each
    episode starts at a point of the planned street route from the start corner to the target,
    drawn uniformly between 50 m and ``start_reach`` × the route length from the target (a
    trainer raises it as the policy succeeds; see docs/training.md). Needs fixed corners."""
    sensor_range_m: float = 50.0
    """Clearance observation saturates at this range, in m."""
    preference: float | None = None
    """Fixed goal-reaching weight ω0 in [0, 1] (ω1 = 1 − ω0); None draws ω0 ~ U(0, 1)."""
    wind: str = "uniform"
    """Wind model kind for :func:`gatetrace.wind.factory.make_wind_model` (``uniform``, ...)."""
    wind_schedule: WindScheduleConfig = field(default_factory=WindScheduleConfig)
    """Global-wind schedule (speed, direction, changes at intervals, blended)."""
    wind_options: Mapping[str, Any] = field(default_factory=dict)
    """Options of the chosen wind model (e.g. ``zones`` discs for ``uniform``)."""

    def __post_init__(self) -> None:
        def bad(name: str, allowed: str) -> GatetraceError:
            return GatetraceError(f"env {name} must be {allowed}, got {getattr(self, name)!r}")

        # NumPy numbers as the Python ones they hold (np.int64(5), np.float32(0.5), np.True_):
        # kept as they were, the settings went into run and trace metadata as the strings "5"
        # and "0.5", which from_dict then refused, and np.True_ was refused as no bool
        for f in _FIELDS:
            value = getattr(self, f.name)
            python = _python_number(value)
            if python is not value:
                object.__setattr__(self, f.name, python)
        if isinstance(self.wind_options, Mapping):  # (an array of zone discs was stored as its
            # text in a trace's recorded env, and the uniform wind refused np.float32 numbers)
            object.__setattr__(self, "wind_options", _python_values(self.wind_options))
        ws = self.wind_schedule
        if isinstance(ws, WindScheduleConfig):  # (one made in Python with NumPy numbers)
            changed = {
                f.name: _python_values(getattr(ws, f.name))
                for f in dataclasses.fields(ws)
                if _holds_numpy(getattr(ws, f.name))
            }
            if changed:
                object.__setattr__(self, "wind_schedule", dataclasses.replace(ws, **changed))
        # the types first (as from_dict checks them): a string, None or a list for a number
        # was a TypeError from a comparison below, and random_corners="false" was true
        check_fields(EnvConfig, {f.name: getattr(self, f.name) for f in _FIELDS}, "env")
        if not isinstance(self.city, str) or not self.city:
            raise bad("city", "'manhattan', 'small' or a GeoJSON path")
        if self.city_seed != 0 and self.city != "manhattan":  # (the same city, silently)
            raise GatetraceError(
                f"env city_seed applies to the manhattan city only (its generator), not to "
                f"{self.city!r}; leave it 0, got {self.city_seed!r}"
            )
        if self.geojson_height_unit not in HEIGHT_UNITS:
            raise bad("geojson_height_unit", either(HEIGHT_UNITS))
        if self.geojson_fit not in GEOJSON_FITS:
            raise bad("geojson_fit", either(GEOJSON_FITS))
        if self.geojson_default_height_m is not None and not (
            0 < self.geojson_default_height_m <= MAX_BUILDING_HEIGHT_M
        ):
            raise bad("geojson_default_height_m", f"None or in (0, {MAX_BUILDING_HEIGHT_M:g}] m")
        if self.geojson_crs is not None and not (
            isinstance(self.geojson_crs, str) and self.geojson_crs.strip()
        ):
            raise bad("geojson_crs", "None or a CRS name such as 'EPSG:2263' or 'local'")
        if not isinstance(self.geojson_repair, bool):
            raise bad("geojson_repair", "true or false")
        if not (0.25 <= self.resolution_m <= 50.0):
            raise bad("resolution_m", "in [0.25, 50] m")
        if not (0.01 <= self.dt_s <= 10.0):
            raise bad("dt_s", "in [0.01, 10] s")
        if not (self.dt_s <= self.time_limit_s <= 1e6) or not math.isfinite(self.time_limit_s):
            raise bad("time_limit_s", f"in [dt_s = {self.dt_s}, 1e6] s")
        if not (0.1 <= self.v_max_mps <= 200.0):
            raise bad("v_max_mps", "in [0.1, 200] m/s")
        if not (0.1 <= self.target_radius_m <= 1000.0):
            raise bad("target_radius_m", "in [0.1, 1000] m")
        if not (1 <= int(self.hold_steps) <= 100_000) or int(self.hold_steps) != self.hold_steps:
            raise bad("hold_steps", "an integer in [1, 100000]")
        if not (0.0 < self.altitude_m < 10_000.0):
            raise bad("altitude_m", "in (0, 10000) m and below the city ceiling")
        if not (0.5 <= self.corner_margin_m <= 10_000.0):
            raise bad("corner_margin_m", "in [0.5, 10000] m")
        if self.start_corner not in CORNERS:
            raise bad("start_corner", f"one of {', '.join(CORNERS)}")
        if self.target_corner not in CORNERS:
            raise bad("target_corner", f"one of {', '.join(CORNERS)}")
        if self.start_corner == self.target_corner and not self.random_corners:
            raise GatetraceError("env start_corner and target_corner must differ")
        if not (0.0 < self.start_reach <= 1.0):
            raise bad("start_reach", "in (0, 1]")
        if self.start_reach < 1.0 and self.random_corners:
            raise GatetraceError("env start_reach below 1 needs fixed corners (random_corners off)")
        if not (1.0 <= self.sensor_range_m <= 10_000.0):
            raise bad("sensor_range_m", "in [1, 10000] m")
        if self.preference is not None and not (0.0 <= self.preference <= 1.0):
            raise bad("preference", "None or in [0, 1]")
        if not isinstance(self.wind_schedule, WindScheduleConfig):
            raise bad("wind_schedule", "a WindScheduleConfig")
        if self.city in ("manhattan", "small"):  # (they were ignored there, silently)
            given = [
                f.name
                for f in _FIELDS
                if f.name.startswith("geojson_") and getattr(self, f.name) != f.default
            ]
            if given:
                raise GatetraceError(
                    f"env {', '.join(given)} appl{'ies' if len(given) == 1 else 'y'} to a "
                    f"GeoJSON city only, not to the built-in {self.city!r}; leave "
                    f"{'it' if len(given) == 1 else 'them'} at the default"
                )

    @property
    def max_steps(self) -> int:
        """Episode length limit in steps: ``time_limit_s / dt_s`` to the nearest whole number,
        a half rounded up, of the two values as written in decimal (1.25 s of 0.5 s steps are
        3 steps, 0.35 s of 0.1 s steps 4, 0.3 s of 0.1 s steps 3), at least 1."""
        # (round() of the float quotient rounded halves to even, 2.5 to 2, and met halves that
        # the binary quotient had moved: 0.35 / 0.1 is 3.4999999999999996)
        ratio = Fraction(repr(float(self.time_limit_s))) / Fraction(repr(float(self.dt_s)))
        return max(1, math.floor(ratio + Fraction(1, 2)))

    @property
    def steps_per_second(self) -> float:
        """Decisions per second (1 / dt_s); the one-second delta uses this many steps."""
        return 1.0 / self.dt_s

    def replace(self, **changes: Any) -> EnvConfig:
        """A copy with ``changes`` applied (validated; an unknown field is an error naming the
        fields, a ``wind_schedule`` mapping changes fields of this config's schedule)."""
        changes = {k: _python_number(v) for k, v in changes.items()}  # (as __post_init__)
        check_fields(EnvConfig, changes, "env", "setting")  # (a TypeError from __init__ before)
        ws = changes.get("wind_schedule")
        if isinstance(ws, Mapping):
            fields = _schedule_fields(ws)
            changes = {
                **changes,
                "wind_schedule": dataclasses.replace(self.wind_schedule, **fields),
            }
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready settings."""
        d = dataclasses.asdict(self)
        d["wind_options"] = dict(self.wind_options)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EnvConfig:
        """Inverse of :meth:`to_dict`; unknown keys and values of the wrong type are an error."""
        if isinstance(data, Mapping):  # (NumPy numbers of a dict made in Python: as __init__)
            data = {k: _python_number(v) for k, v in data.items()}
        kw = dict(check_fields(cls, data, "env", "setting"))
        if isinstance(kw.get("wind_schedule"), Mapping):
            kw["wind_schedule"] = WindScheduleConfig(**_schedule_fields(kw["wind_schedule"]))
        return cls(**kw)


_FIELDS = dataclasses.fields(EnvConfig)


def _holds_numpy(value: Any) -> bool:
    """Whether ``value`` is or holds (in lists, tuples, mappings) a NumPy number or array."""
    if isinstance(value, np.generic | np.ndarray):
        return True
    if isinstance(value, list | tuple):
        return any(_holds_numpy(v) for v in value)
    return isinstance(value, Mapping) and any(_holds_numpy(v) for v in value.values())


def _python_values(value: Any) -> Any:
    """:func:`_python_number` of ``value``, of each item of a list or tuple, of each value
    of a mapping (nested); a NumPy array as the nested list it holds."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, list):
        return [_python_values(v) for v in value]
    if isinstance(value, tuple):  # (a named tuple too: as a plain one)
        return tuple(_python_values(v) for v in value)
    if isinstance(value, Mapping):
        return {k: _python_values(v) for k, v in value.items()}
    return _python_number(value)


def _python_number(value: Any) -> Any:
    """A NumPy bool, integer or float as the Python one it holds; anything else as it is."""
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    return float(value) if isinstance(value, np.floating) else value


def _schedule_fields(data: Mapping[str, Any]) -> dict[str, Any]:
    """Schedule settings as JSON gives them (lists for tuples), checked and as the dataclass
    takes them."""
    if isinstance(data, Mapping):  # (NumPy numbers, in lists too, as EnvConfig takes them)
        data = {k: _python_values(v) for k, v in data.items()}
    fields = dict(check_fields(WindScheduleConfig, data, "env wind_schedule"))
    if "speed_range_mps" in fields:
        fields["speed_range_mps"] = tuple(fields["speed_range_mps"])
    if "script" in fields:
        fields["script"] = tuple(tuple(f) for f in fields["script"])
    return fields


def _small() -> EnvConfig:
    # Learnability was measured, not assumed (docs/env.md): with the default 10 m radius and a
    # 20-step hold a PPO baseline had not learnt to stop at the target after 192k steps; a 15 m
    # radius, a 5-step hold and 48 m corner margins (room to correct an overshoot before the
    # wall) got it to 96 % rolling success at 416k steps (0.71 at 352k, 0.99 from 448k on).
    return EnvConfig(
        city="small",
        time_limit_s=60.0,
        corner_margin_m=48.0,
        target_radius_m=15.0,
        hold_steps=5,
        wind_schedule=WindScheduleConfig(
            mode="random_walk",
            speed_range_mps=(0.0, 2.0),
            interval_s=20.0,
            blend_s=4.0,
            speed_step_mps=0.5,
            direction_step_deg=20.0,
        ),
    )


#: Named presets: ``default`` (the paper's scene: Manhattan-like 914.4 m square, 300 s limit,
#: building-shaped wind from the shipped field library, global wind 2–10 m/s random walk) and
#: ``small`` (an easy 256 m city with six buildings, light uniform wind 0–2 m/s, 60 s limit,
#: 15 m target radius, 5-step hold, corners 48 m inside) for fast learning tests.
ENV_PRESETS: dict[str, EnvConfig] = {"default": EnvConfig(wind="field"), "small": _small()}


def env_preset(name: str, **overrides: Any) -> EnvConfig:
    """The preset ``name`` with ``overrides`` applied (unknown fields and values of the wrong
    type are an error naming them)."""
    if not isinstance(name, str) or name not in ENV_PRESETS:  # (a list: unhashable, TypeError)
        raise GatetraceError(f"env preset must be one of {', '.join(ENV_PRESETS)}, got {name!r}")
    # (a wind_schedule mapping, from --env-set wind_schedule={...}: fields of the preset's)
    return ENV_PRESETS[name].replace(**overrides) if overrides else ENV_PRESETS[name]
