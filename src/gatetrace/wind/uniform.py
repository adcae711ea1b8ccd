"""Uniform wind: the scheduled global wind everywhere, with optional configured zone discs.

A uniform wind knows nothing about buildings, so it has no building-shaped strong-wind zones.
By default it has no zones at all (the detour reward is then always 0). For experiments with
the detour logic, strong-wind zones can be configured explicitly as vertical cylinders
(discs in plan view, all heights) ``(x, y, radius)`` in metres; inside a disc the wind is the
global wind times ``zone_gain``. These discs are fixed in space: they do not move with the
global wind as the field model's zones do.

Closeness (for the detour penalty): depth inside the disc scaled by 20 m,
``clip((radius − distance to centre) / 20 m, 0, 1)``. Near: the distance to the disc's edge is
below ``approach_margin_m`` (or the drone is inside).
"""

from __future__ import annotations

from collections.abc import Sequence

import numba as nb
import numpy as np

from gatetrace.errors import GatetraceError
from gatetrace.wind.base import WindModel, check_env_ids, check_rows
from gatetrace.wind.schedule import GlobalWindSchedule, WindScheduleConfig, _real
from gatetrace.wind.zones import ZONE_DEPTH_SCALE_M  # (the field wind's zones' own: one scale)

__all__ = ["ZONE_DEPTH_SCALE_M", "UniformWind"]


@nb.njit(cache=True)
def _zones_kernel(
    pos: np.ndarray,
    zones: np.ndarray,
    gain: float,
    margin: float,
    depth_scale: float,
    out_wind: np.ndarray,
    out_global: np.ndarray,
    out_zone: np.ndarray,
    out_closeness: np.ndarray,
    out_near: np.ndarray,
) -> None:
    n_zones = zones.shape[0]
    for r in range(pos.shape[0]):
        zone = -1
        near = -1
        close = 0.0
        for z in range(n_zones):
            dx = pos[r, 0] - zones[z, 0]
            dy = pos[r, 1] - zones[z, 1]
            dist = np.sqrt(dx * dx + dy * dy)
            if zone < 0 and dist < zones[z, 2]:
                zone = z
                close = min(max((zones[z, 2] - dist) / depth_scale, 0.0), 1.0)
            if near < 0 and dist < zones[z, 2] + margin:
                near = z
        if zone >= 0:
            near = zone
        f = gain if zone >= 0 else 1.0
        for a in range(3):
            out_wind[r, a] = f * out_global[r, a]
        out_zone[r] = zone
        out_closeness[r] = close
        out_near[r] = near


class UniformWind(WindModel):
    """The scheduled global wind at every position, optionally stronger inside zone discs.

    Args:
        num_envs: N drones.
        schedule: the global-wind schedule settings.
        horizon_s: longest episode in seconds.
        zones: zone discs ``((x, y, radius), ...)`` in metres (at most 64); empty for none.
        zone_gain: wind multiplier inside a zone disc (≥ 1).
        approach_margin_m: distance from a zone's edge within which a drone counts as near, in m.
    """

    def __init__(
        self,
        num_envs: int,
        schedule: WindScheduleConfig,
        horizon_s: float,
        zones: Sequence[Sequence[float]] = (),
        zone_gain: float = 1.5,
        approach_margin_m: float = 20.0,
    ) -> None:
        for name, value in (("zone_gain", zone_gain), ("approach_margin_m", approach_margin_m)):
            if not _real(value):  # (a NumPy one too: np.float32(2) was "must be a number")
                raise GatetraceError(f"uniform wind {name} must be a number, got {value!r}")
        try:  # discs of 3 numbers each (a ragged list or a string was numpy's error)
            zones_arr = np.array(zones, dtype=np.float64)
            fits = zones_arr.size == 0 or (zones_arr.ndim == 2 and zones_arr.shape[1] == 3)
            # numbers, not text that numpy would read as numbers (("100", "100", "50") was)
            fits = fits and (zones_arr.size == 0 or np.asarray(zones).dtype.kind in "iuf")
        except (TypeError, ValueError):
            fits = False
        if not fits:
            raise GatetraceError(
                f"uniform wind zones must be a list of (x, y, radius) discs in m, got {zones!r}"
            )
        zones_arr = zones_arr.reshape(-1, 3)
        if zones_arr.shape[0] > 64:
            raise GatetraceError(
                f"uniform wind takes at most 64 zone discs, got {zones_arr.shape[0]}"
            )
        if np.any(zones_arr[:, 2] <= 0.0) or not np.all(np.isfinite(zones_arr)):
            raise GatetraceError(
                "uniform wind zone discs need finite (x, y, radius) with radius > 0 m"
            )
        if not (1.0 <= zone_gain <= 10.0):
            raise GatetraceError(f"uniform wind zone_gain must be in [1, 10], got {zone_gain}")
        if not (0.0 <= approach_margin_m <= 1000.0):
            raise GatetraceError(
                f"uniform wind approach_margin_m must be in [0, 1000] m, got {approach_margin_m}"
            )
        # (the schedule checks num_envs: int() of it first was a ValueError or TypeError)
        self.schedule = GlobalWindSchedule(schedule, num_envs, horizon_s)
        self.num_envs = int(num_envs)
        self.zones = zones_arr
        self.zone_gain = float(zone_gain)
        self.approach_margin_m = float(approach_margin_m)
        self.max_zones = max(1, zones_arr.shape[0])
        gain = self.zone_gain if zones_arr.shape[0] else 1.0
        self.max_speed = max(self.schedule.max_speed * gain, 1e-6)

    def reset(self, env_ids: np.ndarray, episode_seeds: np.ndarray) -> None:
        self.schedule.reset(env_ids, episode_seeds)

    def sample(
        self,
        pos: np.ndarray,
        t: np.ndarray,
        out_wind: np.ndarray,
        out_global: np.ndarray,
        out_zone: np.ndarray,
        out_closeness: np.ndarray,
        out_near: np.ndarray,
        env_ids: np.ndarray | None = None,
        vel: np.ndarray | None = None,
    ) -> None:
        s = self.schedule
        ids = s._all_ids if env_ids is None else check_env_ids(env_ids, self.num_envs)
        check_rows(ids.shape[0], pos=pos, t=t, out_wind=out_wind, out_global=out_global,
                   out_zone=out_zone, out_closeness=out_closeness, out_near=out_near)  # fmt: skip
        if vel is not None:  # (the uniform wind has no gusts: it does not read the velocities)
            check_rows(ids.shape[0], vel=vel)
        s._evaluate(ids, t, out_global)  # (checks t)
        if self.zones.shape[0] == 0:
            out_wind[...] = out_global
            out_zone.fill(-1)
            out_closeness.fill(0.0)
            out_near.fill(-1)
            return
        _zones_kernel(
            pos,
            self.zones,
            self.zone_gain,
            self.approach_margin_m,
            ZONE_DEPTH_SCALE_M,
            out_wind,
            out_global,
            out_zone,
            out_closeness,
            out_near,
        )
