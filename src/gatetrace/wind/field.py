"""Building-shaped wind for N drones: the field library behind the :class:`WindModel` interface.

Per drone and step (all in one numba kernel, parallel over drones):

1. the global wind (speed ``U``, direction ``θ``) from the drone's
   :class:`~gatetrace.wind.schedule.GlobalWindSchedule` at its episode time;
2. the two library directions around ``θ`` and the blending weight ``w`` (linear in angle);
3. trilinear interpolation of both fields at the position, blended and scaled:
   ``wind = U ((1 − w) F_j(x) + w F_{j+1}(x))``;
4. optional Dryden gusts (:mod:`gatetrace.wind.gusts`) in the frame of the global wind, their
   time scales set by the drone's airspeed where :meth:`FieldWind.sample` is given the drones'
   velocities (else by the local mean wind speed, as for a drone at rest);
5. zero inside buildings (``z < height(x, y)`` on the city height map, the collision rule) and
   below the ground;
6. strong-wind zone id, closeness and near id from the precomputed zone grids
   (:mod:`gatetrace.wind.zones`) of the library direction nearest ``θ``: the zones move when the
   global wind turns.

Positions outside the stored box are clamped to its faces (the field above the stored height
is the field at its top layer).
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Callable, Mapping
from typing import Any

import numba as nb
import numpy as np

from gatetrace._threads import launch_numba_pool, serial_twin
from gatetrace.errors import GatetraceError, noun
from gatetrace.wind.base import STREAM_GUST, WindModel, check_env_ids, check_rows, stream_seed
from gatetrace.wind.gusts import GUST_STATE_SIZE, gust_step
from gatetrace.wind.library import (
    FieldLibrary,
    _builtin_words,
    _rebuild_command,
    angle_spacing,
    option_number,
)
from gatetrace.wind.schedule import GlobalWindSchedule, WindScheduleConfig, _real
from gatetrace.wind.solver import SolverConfig, inflow_profile
from gatetrace.wind.zones import compute_zones

# numba's cache knows this file's text only: the digest of the gatetrace modules its
# cached kernels take code or values from (scripts/numba_stamps.py --write renews it)
_NUMBA_DEPENDS = "gatetrace.wind.base gatetrace.wind.gusts 6bc6fb2d4abc5a32"

__all__ = ["FieldWind", "interleave_directions", "lookup_field"]

W20_HEIGHT_M = 6.096  # metres: 20 ft, where MIL-F-8785C gives the reference wind W20


def interleave_directions(field: np.ndarray) -> np.ndarray:
    """The kernel's layout of a field stack: ``[D, n, n, nz, 3]`` → flat ``[n, n, nz, D + 1, 3]``.

    The directions are innermost, with direction 0 repeated after the last, so the two
    directions ``j`` and ``j + 1`` that a lookup blends are 6 adjacent floats at every node: one
    trilinear pass over 8 nodes reads both fields, and ``j + 1`` needs no wrap-around.
    """
    f = np.asarray(field, dtype=np.float32)
    f = np.concatenate([f, f[:1]], axis=0)
    return np.ascontiguousarray(np.moveaxis(f, 0, 3)).reshape(-1)


@nb.njit(cache=True, inline="always")
def _lookup_row(
    r, pos, speed, direction, fi, n, nz, n_dir, dx, step_rad, hflat, hn, hs, hres,
):  # fmt: skip  # pragma: no cover - numba
    """Row ``r``: the field wind ``U ((1 − wd) F_j0 + wd F_j0+1)`` at its position, whether the
    position is blocked (inside a building or below the ground: ``z < height(x, y)`` or
    ``z < 0``), and the flat offset of its zone node (the node nearest the position, in the
    library direction nearest θ). ``fi`` is :func:`interleave_directions` of the fields."""
    s_k = (n_dir + 1) * 3  # float offsets between nodes along z, y, x
    s_l = nz * s_k
    s_i = n * s_l
    x = pos[r, 0]
    y = pos[r, 1]
    z = pos[r, 2]
    u = speed[r]
    a = direction[r] / step_rad
    # A NaN position or a NaN, infinite or huge direction reads the node at the origin and
    # gives NaN wind (below), never an index made from a NaN.
    bad = not (abs(a) < 1e15) or x != x or y != y or z != z
    if bad:
        x = y = z = a = 0.0
    fl = math.floor(a)
    wd = a - fl
    j0 = int(fl) % n_dir
    gx = x / dx - 0.5
    gy = y / dx - 0.5
    gz = z / dx + 0.5
    # (clamped as floats, so that an infinite coordinate is never cast to an integer)
    hi = int(min(max(x / hres, 0.0), hn - 1.0))
    hj = int(min(max(y / hres, 0.0), hs - 1.0))
    blocked = z < hflat[np.uint64(hi * hs + hj)] or z < 0.0
    # Trilinear over the 8 nodes around the (clamped) position, both directions at once:
    # 6 adjacent floats per node, weighted (1 − wd) and wd.
    cx = min(max(gx, 0.0), n - 1.0)
    cy = min(max(gy, 0.0), n - 1.0)
    cz = min(max(gz, 0.0), nz - 1.0)
    i0 = min(int(cx), n - 2)
    l0 = min(int(cy), n - 2)
    k0 = min(int(cz), nz - 2)
    fx = cx - i0
    fy = cy - l0
    fz = cz - k0
    base = i0 * s_i + l0 * s_l + k0 * s_k + j0 * 3
    wa = 1.0 - wd
    bx = 0.0
    by = 0.0
    bz = 0.0
    for c in range(8):
        di = c & 1
        dj = (c >> 1) & 1
        dk = (c >> 2) & 1
        w = (fx if di else 1.0 - fx) * (fy if dj else 1.0 - fy) * (fz if dk else 1.0 - fz)
        o = np.uint64(base + di * s_i + dj * s_l + dk * s_k)  # unsigned: no wrap-around code
        w0 = w * wa
        w1 = w * wd
        bx += w0 * fi[o] + w1 * fi[o + np.uint64(3)]
        by += w0 * fi[o + np.uint64(1)] + w1 * fi[o + np.uint64(4)]
        bz += w0 * fi[o + np.uint64(2)] + w1 * fi[o + np.uint64(5)]
    jn = j0 if wd < 0.5 else (j0 + 1 if j0 + 1 < n_dir else 0)
    ni = int(min(max(gx + 0.5, 0.0), n - 1.0))
    nj = int(min(max(gy + 0.5, 0.0), n - 1.0))
    nk = int(min(max(gz + 0.5, 0.0), nz - 1.0))
    zo = np.uint64(((jn * n + ni) * n + nj) * nz + nk)
    if bad:
        return math.nan, math.nan, math.nan, blocked, zo
    return u * bx, u * by, u * bz, blocked, zo


@nb.njit(cache=True, inline="always")
def _write_row(r, wx, wy, wz, blocked, zo, zone, close, near, out_wind, out_zone, out_close,
               out_near):  # fmt: skip  # pragma: no cover - numba
    if blocked:
        out_wind[r, 0] = 0.0
        out_wind[r, 1] = 0.0
        out_wind[r, 2] = 0.0
        out_zone[r] = -1
        out_close[r] = 0.0
        out_near[r] = -1
    else:
        out_wind[r, 0] = wx
        out_wind[r, 1] = wy
        out_wind[r, 2] = wz
        out_zone[r] = zone[zo]
        out_close[r] = close[zo]
        out_near[r] = near[zo]


@nb.njit(cache=True, parallel=True)
def _sample_kernel(
    pos, speed, direction, fi, n, nz, n_dir, dx, step_rad, height, hres, zone, close, near,
    out_wind, out_zone, out_close, out_near,
):  # fmt: skip  # pragma: no cover - numba
    """The lookup without gusts (see :func:`_lookup_row`). ``zone``, ``close``, ``near`` are
    the flat ``[D, n, n, nz]`` zone grids, ``height`` the ``[hn, hn]`` height map. The global
    wind output is the schedule's (not touched here)."""
    hflat = height.reshape(-1)
    hn = height.shape[0]
    hs = height.shape[1]
    for r in nb.prange(pos.shape[0]):
        wx, wy, wz, blocked, zo = _lookup_row(
            r, pos, speed, direction, fi, n, nz, n_dir, dx, step_rad, hflat, hn, hs, hres
        )
        _write_row(r, wx, wy, wz, blocked, zo, zone, close, near,
                   out_wind, out_zone, out_close, out_near)  # fmt: skip


# One row (the single env's drone) without a parallel launch, which a process forked from one
# whose numba pool runs (Gymnasium's AsyncVectorEnv) could not make (gatetrace._threads).
_sample_kernel_serial = serial_twin(_sample_kernel)


@nb.njit(cache=True, inline="always")
def _gust_row(
    r, pos, t, ids, speed, direction, fi, n, nz, n_dir, dx, step_rad, hflat, hn, hs, hres,
    zone, close, near, gust_scale, w20_ratio, gust, vel, has_vel, out_wind, out_zone, out_close,
    out_near,
):  # fmt: skip  # pragma: no cover - numba
    """Row ``r`` of :func:`_sample_kernel_gusts`: the lookup plus drone ``ids[r]``'s gusts,
    stepped to its episode time ``t[r]``; ``gust`` is the tuple of the per-drone gust arrays
    (state, seed, counter, last time, restart flag: one argument, as a call of more than 30
    arguments is one that numba cannot inline). Their time scales ``T = L / V`` take for ``V`` the
    drone's airspeed ``|vel[r] − w|`` with ``has_vel``, else the local mean speed ``|w|`` (a
    drone at rest), ``w`` the field's wind at the position before gusts; at least 1 m/s."""
    wx, wy, wz, blocked, zo = _lookup_row(
        r, pos, speed, direction, fi, n, nz, n_dir, dx, step_rad, hflat, hn, hs, hres
    )
    gust_state, gust_seed, gust_counter, gust_last_t, gust_restart = gust
    d = ids[r]
    tt = t[r]
    u = speed[r]
    th = direction[r]
    restart = gust_restart[d] or tt < gust_last_t[d]
    dt = tt - gust_last_t[d]
    # not on a NaN row (a NaN position): its NaN mean speed made the drone's gusts NaN for the
    # rest of its episode; the state waits for the next real row
    if (restart or dt > 0.0) and wx == wx:
        ax = wx
        ay = wy
        az = wz
        if has_vel:
            ax -= vel[r, 0]
            ay -= vel[r, 1]
            az -= vel[r, 2]
        vair = math.sqrt(ax * ax + ay * ay + az * az)
        gust_step(gust_state, d, max(pos[r, 2], 0.0), w20_ratio * u, vair, dt,
                  gust_seed[d], gust_counter[d], restart)  # fmt: skip
        gust_counter[d] += 1
        gust_restart[d] = False
        gust_last_t[d] = tt
    cth = math.cos(th)
    sth = math.sin(th)
    gu = gust_scale * gust_state[d, 0]
    gv = gust_scale * gust_state[d, 1]
    wx += gu * cth - gv * sth
    wy += gu * sth + gv * cth
    wz += gust_scale * gust_state[d, 3]
    _write_row(r, wx, wy, wz, blocked, zo, zone, close, near,
               out_wind, out_zone, out_close, out_near)  # fmt: skip


@nb.njit(cache=True, parallel=True)
def _sample_kernel_gusts(
    pos, t, ids, speed, direction, fi, n, nz, n_dir, dx, step_rad, height, hres,
    zone, close, near, gust_scale, w20_ratio, gust_state, gust_seed, gust_counter,
    gust_last_t, gust_restart, vel, has_vel, out_wind, out_zone, out_close, out_near,
):  # fmt: skip  # pragma: no cover - numba
    """:func:`_sample_kernel` plus the Dryden gusts of drone ``ids[r]`` at episode time ``t[r]``
    (a separate kernel: the gust code in the calm loop slowed it down by a third), parallel
    over rows of distinct drones."""
    hflat = height.reshape(-1)
    hn = height.shape[0]
    hs = height.shape[1]
    gust = (gust_state, gust_seed, gust_counter, gust_last_t, gust_restart)
    for r in nb.prange(pos.shape[0]):
        _gust_row(r, pos, t, ids, speed, direction, fi, n, nz, n_dir, dx, step_rad, hflat, hn,
                  hs, hres, zone, close, near, gust_scale, w20_ratio, gust, vel, has_vel,
                  out_wind, out_zone, out_close, out_near)  # fmt: skip


@nb.njit(cache=True)
def _sample_kernel_gusts_serial(
    pos, t, ids, speed, direction, fi, n, nz, n_dir, dx, step_rad, height, hres,
    zone, close, near, gust_scale, w20_ratio, gust_state, gust_seed, gust_counter,
    gust_last_t, gust_restart, vel, has_vel, out_wind, out_zone, out_close, out_near,
):  # fmt: skip  # pragma: no cover - numba
    """:func:`_sample_kernel_gusts` row after row, for rows that share a drone: its gust
    state is stepped through their times in order (in parallel the rows raced on it)."""
    hflat = height.reshape(-1)
    hn = height.shape[0]
    hs = height.shape[1]
    gust = (gust_state, gust_seed, gust_counter, gust_last_t, gust_restart)
    for r in range(pos.shape[0]):
        _gust_row(r, pos, t, ids, speed, direction, fi, n, nz, n_dir, dx, step_rad, hflat, hn,
                  hs, hres, zone, close, near, gust_scale, w20_ratio, gust, vel, has_vel,
                  out_wind, out_zone, out_close, out_near)  # fmt: skip


@nb.njit(cache=True)
def _first_nonfinite_row(vel: np.ndarray) -> int:  # pragma: no cover - numba
    """The first row of ``vel`` ``[M, 3]`` with a NaN or infinite entry, or −1 (one pass, no
    allocation)."""
    for r in range(vel.shape[0]):
        for k in range(3):
            if not math.isfinite(vel[r, k]):
                return r
    return -1


@nb.njit(cache=True)
def _repeats(ids: np.ndarray, n: int) -> bool:  # pragma: no cover - numba
    """Whether a drone index occurs twice in ``ids`` (each in ``[0, n)``)."""
    seen = np.zeros(n, dtype=np.bool_)
    for r in range(ids.shape[0]):
        if seen[ids[r]]:
            return True
        seen[ids[r]] = True
    return False


@nb.njit(cache=True)
def _reset_gusts(ids, seeds, gust_seed, gust_counter, gust_restart):  # pragma: no cover - numba
    for r in range(ids.shape[0]):
        d = ids[r]
        gust_seed[d] = stream_seed(seeds[r], STREAM_GUST)
        gust_counter[d] = 0
        gust_restart[d] = True


def lookup_field(field: np.ndarray, dx: float, angle_index: float, pos: np.ndarray) -> np.ndarray:
    """Blended trilinear lookup of a field stack, for tests and pictures.

    Args:
        field: ``[D, n, n, nz, 3]`` float32 fields (component last).
        dx: node spacing in m.
        angle_index: fractional direction index (``θ / spacing``).
        pos: ``[M, 3]`` positions in m.

    Returns:
        ``[M, 3]`` field values (unscaled, no zeroing inside buildings; zero below the
        ground, ``z < 0``, as in the field wind).
    """
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    m = pos.shape[0]
    n_dir, n, _, nz, _ = field.shape
    out = np.empty((m, 3))
    step = 2 * math.pi / n_dir
    size = n_dir * n * n * nz
    no_height = np.zeros((1, 1), np.float32)
    no_height.flags.writeable = False  # (read-only as the field wind's: one compiled kernel)
    launch_numba_pool()  # (its first parallel kernel reset torch's thread count)
    _sample_kernel(
        pos, np.ones(m), np.full(m, angle_index * step), interleave_directions(field), n, nz,
        n_dir, float(dx), step, no_height, 1e9, np.full(size, -1, np.int8),
        np.zeros(size, np.float32), np.full(size, -1, np.int8),
        out, np.empty(m, np.int64), np.empty(m), np.empty(m, np.int64),
    )  # fmt: skip
    return out


def _check_covers_square(
    shape: tuple[int, ...], res: float, library: FieldLibrary, what: str
) -> None:
    """Refuse a ``[hx, hy]`` height map of cell size ``res`` m that does not cover the square
    of ``library`` (its cells times its cell size more than one cell off the square's side, as
    a map of another city or cell size is): it would be read by the library's coordinates.
    ``what`` names its user in the error."""
    size = float(library.meta["city_size_m"])
    extent = np.array(shape, dtype=np.float64) * res
    if np.any(np.abs(extent - size) >= res + 1e-6):
        raise GatetraceError(
            f"{what} height map covers {extent[0]:g} × {extent[1]:g} m ({shape[0]} × "
            f"{shape[1]} cells of {res:g} m), not the library's {size:g} m square; pass the "
            "height map of the library's city with its own cell size"
        )


ZONE_FACTOR_RANGE = (0.5, 10.0)
"""The strong-wind factors (local / global speed) a field wind accepts."""


class FieldWind(WindModel):
    """Local wind from a field library, scaled by each drone's global-wind schedule.

    Args:
        library: the per-direction fields.
        height: ``[hx, hy]`` building heights in m of the city (the collision height map).
        height_res: its cell size in m.
        num_envs: N drones.
        schedule: global-wind schedule settings.
        horizon_s: longest episode in seconds.
        zone_factor: a node is in a strong-wind zone where its speed exceeds this factor times
            the global speed.
        approach_margin_m: "near" distance from a zone's edge in m.
        gusts: add Dryden gusts (MIL-F-8785C low altitude). Their time scales are
            ``T = L / V``, ``V`` the drone's airspeed ``|vel − w|`` when :meth:`sample` is given
            the velocities ``vel`` (``w`` the field's wind at the drone, before gusts), else the
            local mean speed ``|w|``; at least 1 m/s. With gusts on, ``uses_velocity`` is True,
            so the environment passes its drones' velocities.
        gust_scale: multiplier on the gust intensities.
    """

    def __init__(
        self,
        library: FieldLibrary,
        height: np.ndarray,
        height_res: float,
        num_envs: int,
        schedule: WindScheduleConfig,
        horizon_s: float,
        *,
        zone_factor: float = 1.2,
        approach_margin_m: float = 20.0,
        gusts: bool = False,
        gust_scale: float = 1.0,
    ) -> None:
        launch_numba_pool()  # (its lookups' parallel kernels reset torch's thread count)
        # (made in Python rather than by make_field_wind, which checks the options' kinds, a
        # string was a TypeError from the comparisons below, and gusts="false" was on)
        for name, value in (
            ("zone_factor", zone_factor),
            ("approach_margin_m", approach_margin_m),
            ("gust_scale", gust_scale),
        ):
            if not _real(value):
                raise GatetraceError(f"field wind {name} must be a number, got {value!r}")
        if not isinstance(gusts, bool | np.bool_):
            raise GatetraceError(f"field wind gusts must be true or false, got {gusts!r}")
        lo, hi = ZONE_FACTOR_RANGE
        if not lo <= zone_factor <= hi:
            raise GatetraceError(
                f"field wind zone_factor must be in [{lo:g}, {hi:g}], got {zone_factor}"
            )
        if not 0.0 <= approach_margin_m <= 1000.0:
            raise GatetraceError(
                f"field wind approach_margin_m must be in [0, 1000] m, got {approach_margin_m}"
            )
        if not 0.0 <= gust_scale <= 10.0:
            raise GatetraceError(f"field wind gust_scale must be in [0, 10], got {gust_scale}")
        # (0 put every position in the height map's last cell, x / 0 = inf clamped; a negative,
        # NaN or infinite one in its first: the buildings no longer blocked the wind)
        if not (_real(height_res) and math.isfinite(height_res) and height_res > 0):
            raise GatetraceError(
                "field wind height_res (the height map's cell size) must be a finite number of "
                f"metres > 0, got {height_res!r}"
            )
        if not isinstance(library, FieldLibrary):  # (a path was an AttributeError)
            raise GatetraceError(
                f"the field wind's library must be a FieldLibrary (FieldLibrary.load(path) "
                f"reads a file), got {type(library).__name__}"
            )
        step_deg = angle_spacing(library.angles_deg)
        if library.num_directions < 2:
            # (its one field served every global direction: a wind blowing east while the
            # global wind blew west)
            # (the command it named, `gatetrace wind build --directions 24`, built the
            # built-in city's library at 10 m, whatever city and settings this one was of)
            raise GatetraceError(
                f"the field wind needs a library of at least 2 directions to follow the global "
                f"wind, got one of {library.angles_deg[0]:g}° only; build one with more "
                f"directions of its city and settings: {_rebuild_command(library.meta, 24)}"
            )
        self.library = library
        # (the schedule checks num_envs: int() of it first was a ValueError or TypeError)
        self.schedule = GlobalWindSchedule(schedule, num_envs, horizon_s)
        self.num_envs = int(num_envs)
        self.dx = library.dx
        self.step_rad = math.radians(step_deg)
        self._fi = interleave_directions(np.moveaxis(library.mean, 1, -1))
        self._shape = (library.mean.shape[2], library.mean.shape[4], library.mean.shape[0])
        # read-only (as a city grid's heights are), so that the kernels are compiled for one
        # kind of height array, whoever passes it
        self.height = np.ascontiguousarray(height, dtype=np.float32).view()
        if self.height.ndim != 2 or self.height.size == 0:  # (the kernels read [hx, hy])
            raise GatetraceError(
                f"field wind height must be a [hx, hy] height map, got shape {self.height.shape}"
            )
        self.height.flags.writeable = False
        self.height_res = float(height_res)
        # (a map of another city or cell size was read by the library's coordinates: a 256 m
        # city's map under the 914 m library blocked the wind by its edge cells beyond 256 m)
        _check_covers_square(self.height.shape, self.height_res, library, "field wind")
        ceiling = library.ceiling_m
        zones = compute_zones(
            library.mean, library.solid, self.dx, float(library.meta["city_size_m"]), ceiling,
            factor=zone_factor, approach_margin_m=approach_margin_m,
        )  # fmt: skip
        self.zones = zones
        # Flat zone grids for the kernel (views: compute_zones makes them C-contiguous).
        self._zone_flat = tuple(
            np.ascontiguousarray(g).reshape(-1) for g in (zones.zone, zones.closeness, zones.near)
        )
        self.max_zones = 64
        cfg = SolverConfig(**library.meta["solver"])
        self.w20_ratio = float(inflow_profile(np.array(W20_HEIGHT_M), cfg))
        self.gusts = bool(gusts)
        self.gust_scale = float(gust_scale)
        self.uses_velocity = self.gusts  # (the calm lookup reads no velocity: it gets none)
        zn = library.z_levels()
        flight = zn <= ceiling + self.dx
        fmax = float(np.sqrt((library.mean[..., flight] ** 2).sum(axis=1)).max())
        gust_bound = 0.0
        if self.gusts:
            # 3 sigma of the strongest low-altitude intensity (at 10 ft), all axes.
            gust_bound = 3.0 * math.sqrt(3.0) * 0.1 * self.w20_ratio / (0.177 + 0.00823) ** 0.4
        self.max_speed = max(self.schedule.max_speed * (fmax + gust_scale * gust_bound), 1e-6)
        n = self.num_envs
        self._gust_state = np.zeros((n, GUST_STATE_SIZE))
        self._gust_seed = np.zeros(n, dtype=np.uint64)
        self._gust_counter = np.zeros(n, dtype=np.int64)
        self._gust_last_t = np.zeros(n)
        self._gust_restart = np.ones(n, dtype=np.bool_)
        self._all_ids = np.arange(n, dtype=np.int64)
        self._speed = np.zeros(n)
        self._dir = np.zeros(n)
        self._no_vel = np.zeros((1, 3))  # (the gust kernels' vel when none is given)

    def reset(self, env_ids: np.ndarray, episode_seeds: np.ndarray) -> None:
        ids = check_env_ids(env_ids, self.num_envs)
        check_rows(ids.shape[0], episode_seeds=episode_seeds)
        seeds = np.ascontiguousarray(episode_seeds, dtype=np.uint64)
        self.schedule._reset(ids, seeds)  # (checked and converted once, here)
        _reset_gusts(ids, seeds, self._gust_seed, self._gust_counter, self._gust_restart)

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
        """See :meth:`WindModel.sample`. ``vel`` (read with gusts on only) sets each drone's
        gust time scales by its airspeed; without it they are those of a drone at rest."""
        ids = self._all_ids if env_ids is None else check_env_ids(env_ids, self.num_envs)
        m = ids.shape[0]
        check_rows(m, pos=pos, t=t, out_wind=out_wind, out_global=out_global, out_zone=out_zone,
                   out_closeness=out_closeness, out_near=out_near)  # fmt: skip
        if vel is not None:
            check_rows(m, vel=vel)
            if self.gusts:
                vel = _checked_velocities(vel)
        if m > self._speed.shape[0]:  # the same drone at many times (tests, pictures)
            self._speed = np.zeros(m)
            self._dir = np.zeros(m)
        sp = self._speed[:m]
        di = self._dir[:m]
        self.schedule._evaluate(ids, t, out_global, sp, di)  # (arrays checked above; t there)
        if self.gusts:
            # (one row: serially, as the one-drone env's kernels run; see _sample_kernel_serial)
            shared = m == 1 or (env_ids is not None and _repeats(ids, self.num_envs))
            kernel = _sample_kernel_gusts_serial if shared else _sample_kernel_gusts
            kernel(
                pos, t, ids, sp, di, self._fi, *self._shape, self.dx, self.step_rad,
                self.height, self.height_res, *self._zone_flat, self.gust_scale,
                self.w20_ratio, self._gust_state, self._gust_seed, self._gust_counter,
                self._gust_last_t, self._gust_restart,
                self._no_vel if vel is None else vel, vel is not None,
                out_wind, out_zone, out_closeness, out_near,
            )  # fmt: skip
        else:
            (_sample_kernel_serial if m == 1 else _sample_kernel)(
                pos, sp, di, self._fi, *self._shape, self.dx, self.step_rad, self.height,
                self.height_res, *self._zone_flat, out_wind, out_zone, out_closeness, out_near,
            )  # fmt: skip


def _checked_velocities(vel: np.ndarray) -> np.ndarray:
    """``vel`` as the gust kernels read it (``[M, 3]`` float64, C-contiguous), each entry a
    finite number of m/s (a NaN one would make the drone's gusts NaN for the rest of its
    episode)."""
    if vel.dtype.kind not in "iuf":
        raise GatetraceError(f"wind vel must hold numbers of m/s, got dtype {vel.dtype}")
    v = np.ascontiguousarray(vel, dtype=np.float64)
    bad = _first_nonfinite_row(v)
    if bad >= 0:
        raise GatetraceError(
            f"wind vel (the drones' velocities in m/s) must be finite, got {v[bad].tolist()} "
            f"in row {bad}"
        )
    return v


FIELD_OPTIONS = (
    "library",
    "directions",
    "resolution",
    "zone_factor",
    "approach_margin_m",
    "gusts",
    "gust_scale",
    "build_if_missing",
    "grid_res",
)
SURROGATE_OPTIONS = (*FIELD_OPTIONS, "model")


_OPTION_TYPES = {
    "library": "path",
    "model": "path",
    "zone_factor": "number",
    "approach_margin_m": "number",
    "gust_scale": "number",
    "grid_res": "number",
    "gusts": "bool",
    "build_if_missing": "bool",
}
"""The kind of value each option takes (``resolution`` and ``directions``: see
:func:`_library_settings`)."""


def _option_fits(value: Any, kind: str) -> bool:
    if kind == "path":
        return value is None or isinstance(value, str | os.PathLike)
    if kind == "number":  # (a NumPy one too: np.float32(1.2) was "must be a number")
        return _real(value)
    return isinstance(value, bool | np.bool_)  # a string 'false' is not off


def check_field_options(kind: str, options: Mapping[str, Any]) -> tuple[SolverConfig, int]:
    """Check the option names of a ``field`` or ``surrogate`` wind, the kinds of their values
    and the library settings they name; returns those settings (see
    :func:`_library_settings`)."""
    allowed = FIELD_OPTIONS if kind == "field" else SURROGATE_OPTIONS
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise GatetraceError(
            f"unknown {kind} wind {noun(len(unknown), 'option')} {unknown}; allowed: "
            f"{', '.join(allowed)}"
        )
    words = {"path": "a file path", "number": "a number", "bool": "true or false"}
    for name, value in options.items():
        want = _OPTION_TYPES.get(name)
        if want is not None and not _option_fits(value, want):
            raise GatetraceError(f"{kind} wind option {name} must be {words[want]}, got {value!r}")
    return _library_settings(options)


def _library_settings(options: Mapping[str, Any]) -> tuple[SolverConfig, int]:
    """The solver settings and direction count that the options ``resolution`` (10 m) and
    ``directions`` (24) name (a value of the wrong kind is one error naming it)."""
    res, directions = options.get("resolution", 10.0), options.get("directions", 24)
    # (NumPy numbers as the numbers they hold: np.int64(24) was "must be a whole number")
    whole = isinstance(directions, numbers.Integral) and not isinstance(directions, bool | np.bool_)
    if not (_real(res) and math.isfinite(res) and res > 0):
        raise GatetraceError(f"wind option resolution must be a number of metres > 0, got {res!r}")
    # (1 solved a library whose one field the field wind then refused to use for every
    # global direction)
    if not (whole and 2 <= directions <= 360):
        raise GatetraceError(
            f"wind option directions must be a whole number in [2, 360], got {directions!r}"
        )
    return SolverConfig(resolution=float(res)), int(directions)


def library_to_build(city: Any, options: Mapping[str, Any]) -> int | None:
    """The number of directions :func:`make_field_wind` (kind ``field``) would first have to
    solve for ``city`` with ``options``, or None when its library is at hand (shipped, cached,
    or named by the ``library`` option): a caller can say so before minutes of solving. A
    cache entry that does not load as that library (a damaged file) is one to build, as
    :func:`~gatetrace.wind.library.load_library` builds it again (it was taken for one at hand).
    """
    from gatetrace.wind.library import (
        default_library_path,
        finished_library,
        library_key,
        shipped_library_path,
    )

    if options.get("library") is not None or not options.get("build_if_missing", True):
        return None
    cfg, directions = _library_settings(options)
    target = default_library_path(city, cfg, directions)
    if target == shipped_library_path(city.name):  # (its key was read and matches)
        return None
    key = library_key(city.digest(), cfg, directions)
    return None if finished_library(target, key, city) is not None else directions


def build_field_library(
    city: Any,
    options: Mapping[str, Any],
    *,
    on_direction: Callable[[int, float, dict[str, Any]], None] | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    say: Callable[[str], None] | None = None,
) -> None:
    """Build (and cache) the library that :func:`make_field_wind` would build for ``city`` with
    ``options``, with the callbacks of :func:`~gatetrace.wind.library.build_library` (so a caller
    can show progress, and the parts of another package version that are solved again; an
    interrupted build keeps its finished directions). One that another process is building
    now is waited for and taken (``wait``)."""
    from gatetrace.wind.library import build_library

    cfg, directions = _library_settings(options)
    build_library(
        city, cfg, directions, on_direction=on_direction, progress=progress, say=say, wait=True
    )


def make_field_wind(
    kind: str,
    *,
    city: object,
    num_envs: int,
    schedule: WindScheduleConfig,
    horizon_s: float,
    options: dict[str, object],
) -> FieldWind:
    """The ``field`` (solver library) or ``surrogate`` (learned fields) wind for ``city``.

    Options: ``library`` (a library file; default the shipped or cached one for the city),
    ``directions`` (24), ``resolution`` (lattice spacing in m, 10), ``zone_factor``,
    ``approach_margin_m``, ``gusts``, ``gust_scale`` (see :class:`FieldWind`),
    ``build_if_missing`` (build the library when none is found, default True), ``grid_res``
    (the cell size in m of the height map that marks where the wind is blocked, 2; the
    environment passes its ``resolution_m``, so this is its collision map); for ``surrogate``
    also ``model`` (a file written by ``gatetrace wind train-surrogate``).
    """
    from gatetrace.city import build_grid
    from gatetrace.wind.library import load_library

    cfg, directions = check_field_options(kind, options)
    opts = dict(options)
    opts.pop("resolution", None)
    opts.pop("directions", None)
    grid = build_grid(city, float(opts.pop("grid_res", 2.0)))
    path = opts.pop("library", None)
    build = bool(opts.pop("build_if_missing", True))
    if kind == "surrogate":
        from gatetrace.wind.surrogate import surrogate_library

        model = opts.pop("model", None)
        lib = surrogate_library(city, model, directions)
    else:
        command = _build_command(city, cfg, directions)
        lib = load_library(city, cfg, directions, path, build_if_missing=build,
                           build_command=command)  # fmt: skip
        if path is not None:
            _check_named_library(lib, path, options, command)
    return FieldWind(lib, grid.height, grid.res, num_envs, schedule, horizon_s, **opts)


def _build_command(city: Any, cfg: SolverConfig, directions: int) -> str:
    """The ``gatetrace wind build`` command line that caches the library of ``city`` with the
    options ``directions`` and ``resolution``, for the error that says none is there (it said
    ``gatetrace wind build`` alone, which builds the built-in city's 24 directions at 10 m: not
    the library the env looks for). A city that is no built-in one is named ``SITE.geojson``
    (with the GeoJSON options the env reads it with, as the build takes them)."""
    import shlex

    words = ["gatetrace", "wind", "build"]
    words += _builtin_words(city.name, city.digest()) or ["--city", "SITE.geojson"]
    if directions != 24:
        words += ["--directions", str(directions)]
    if cfg.resolution != 10.0:
        words += ["--resolution", option_number(cfg.resolution)]
    return shlex.join(words)


def _check_named_library(
    lib: FieldLibrary, path: object, options: Mapping[str, Any], command: str
) -> None:
    """A ``library`` named together with ``directions`` or ``resolution`` must be of those
    settings (they were ignored: a 24-direction file served ``directions=12``); the error
    names ``command``, the build of the library of the options."""
    solved = lib.meta.get("solver", {}).get("resolution")

    # (it said to build that library with `gatetrace wind build` alone, which builds the
    # built-in city's 24 directions at 10 m)
    def then(option: str) -> str:
        return (
            f"leave the option {option} out, or leave the library option out and build the "
            f"library of the options with `{command}` (the env then finds it in the cache)"
        )

    if "directions" in options and lib.num_directions != options["directions"]:
        raise GatetraceError(
            f"wind library {path} holds {lib.num_directions} directions, not the "
            f"{options['directions']} of the option directions; {then('directions')}"
        )
    if "resolution" in options and solved != float(options["resolution"]):
        raise GatetraceError(
            f"wind library {path} was solved at a resolution of {solved} m, not the "
            f"{options['resolution']} m of the option resolution; {then('resolution')}"
        )
