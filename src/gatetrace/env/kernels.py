"""Numba kernels of the urban-drone task, batched over drones (one row per drone).

Every kernel loops over drones with ``prange`` and touches only its own row, so a drone's
trajectory does not depend on the batch it is in: N single envs equal one batched env.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from gatetrace._threads import serial_twin
from gatetrace.city.grid import clearance_at, collides_at
from gatetrace.wind.base import STREAM_ENV, hash_uniform, mix64, stream_seed

# numba's cache knows this file's text only: the digest of the gatetrace modules its
# cached kernels take code or values from (scripts/numba_stamps.py --write renews it)
_NUMBA_DEPENDS = "gatetrace.city.grid gatetrace.wind.base a9a1f3aa9a8ee9fd"

__all__ = [
    "MODE_IDLE",
    "MODE_RESET",
    "MODE_STEP",
    "NUM_COMPONENTS",
    "OUTCOME_COLLISION",
    "OUTCOME_RUNNING",
    "OUTCOME_SUCCESS",
    "OUTCOME_TIMEOUT",
    "episode_seed",
    "finish_kernel",
    "finish_kernel_serial",
    "move_kernel",
    "move_kernel_serial",
    "reset_kernel",
    "reset_kernel_serial",
]

OUTCOME_RUNNING = 0
OUTCOME_SUCCESS = 1
OUTCOME_COLLISION = 2
OUTCOME_TIMEOUT = 3

MODE_IDLE = 0  # row untouched
MODE_STEP = 1  # row took a step
MODE_RESET = 2  # row was just reset: fill its first observation, zero reward

NUM_COMPONENTS = 6  # distance, time, coverage, success, collision, detour
C_DIST, C_TIME, C_COV, C_SUCC, C_COLL, C_DET = 0, 1, 2, 3, 4, 5

SUCCESS_REWARD = 10.0
COLLISION_REWARD = -10.0
TIME_PENALTY = 0.01  # per step, × ω0
COVERAGE_PENALTY = 0.01  # per step without coverage, × ω1
DETOUR_PENALTY = 0.1  # per step inside a zone, × closeness
DETOUR_BONUS = 10.0  # once per zone passed (left nearer the target) without entering
# "Passed": left the zone's vicinity at least this much nearer the target than on coming near
# it (the wind models' default approach margin), so that a zone the global wind moves past a
# hovering or drifting drone is not one it passed
DETOUR_PASS_M = 20.0
PROGRESS_SCALE = 100.0  # distance progress (d_{t-1} - d_t) / d_0 × 100

_ONE = np.uint64(1)


@nb.njit(cache=True, inline="always")
def episode_seed(key: np.uint64, episode: np.uint64) -> np.uint64:
    """Seed of episode number ``episode`` of the drone whose stream key is ``key``."""
    return mix64(mix64(key) ^ mix64(episode + np.uint64(0x5DEECE66D)))


@nb.njit(cache=True, parallel=True)
def reset_kernel(
    ids: np.ndarray,
    keys: np.ndarray,
    episode: np.ndarray,
    pref_in: np.ndarray,
    random_corners: bool,
    start_idx: int,
    target_idx: int,
    corners: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    target: np.ndarray,
    pref: np.ndarray,
    hold: np.ndarray,
    t_step: np.ndarray,
    prev_near: np.ndarray,
    m_entered: np.ndarray,
    m_rewarded: np.ndarray,
    outcome: np.ndarray,
    seeds_out: np.ndarray,
) -> None:
    """Start new episodes for rows ``ids``: draw ω0 (unless ``pref_in[r]`` ≥ 0) and corners.

    ``corners`` is ``[4, 3]`` (sw, se, ne, nw start/target points in m); ``seeds_out[r]`` receives
    the episode seed that the wind model draws from.
    """
    for r in nb.prange(ids.shape[0]):
        d = ids[r]
        e = episode[d]
        episode[d] = e + _ONE
        es = episode_seed(keys[d], e)
        seeds_out[r] = es
        s = stream_seed(es, STREAM_ENV)
        w0 = pref_in[r] if pref_in[r] >= 0.0 else hash_uniform(s, 0)
        a = start_idx
        b = target_idx
        if random_corners:
            a = min(int(4.0 * hash_uniform(s, 1)), 3)
            b = (a + 1 + min(int(3.0 * hash_uniform(s, 2)), 2)) % 4
        for k in range(3):
            pos[d, k] = corners[a, k]
            target[d, k] = corners[b, k]
            vel[d, k] = 0.0
        pref[d, 0] = w0
        pref[d, 1] = 1.0 - w0
        hold[d] = 0
        t_step[d] = 0
        prev_near[d] = -1
        m_entered[d] = np.uint64(0)
        m_rewarded[d] = np.uint64(0)
        outcome[d] = OUTCOME_RUNNING


@nb.njit(cache=True, parallel=True)
def move_kernel(
    mode: np.ndarray,
    actions: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    wind: np.ndarray,
    t_step: np.ndarray,
    v_max: float,
    dt: float,
    height: np.ndarray,
    res: float,
    size: float,
    ceiling: float,
    collided: np.ndarray,
) -> None:
    """Integrate ``v_actual = (a − 1)·v_max + w`` over ``dt`` for rows with ``mode == MODE_STEP``.

    ``actions`` ``[N, 3]`` in {0, 1, 2}. The whole segment is checked against the height map
    (every cell it crosses) and the flight volume; a colliding drone stops just past the first
    colliding point of the segment.
    """
    for i in nb.prange(pos.shape[0]):
        if mode[i] != MODE_STEP:
            continue
        vx = (actions[i, 0] - 1) * v_max + wind[i, 0]
        vy = (actions[i, 1] - 1) * v_max + wind[i, 1]
        vz = (actions[i, 2] - 1) * v_max + wind[i, 2]
        x0, y0, z0 = pos[i, 0], pos[i, 1], pos[i, 2]
        dx, dy, dz = vx * dt, vy * dt, vz * dt
        s = _first_hit(height, res, size, ceiling, x0, y0, z0, dx, dy, dz)
        hit = s >= 0.0
        if not hit:
            s = 1.0
        pos[i, 0] = x0 + dx * s
        pos[i, 1] = y0 + dy * s
        pos[i, 2] = z0 + dz * s
        vel[i, 0] = vx
        vel[i, 1] = vy
        vel[i, 2] = vz
        collided[i] = hit
        t_step[i] += 1


@nb.njit(cache=True, inline="always")
def _first_hit(
    height: np.ndarray,
    res: float,
    size: float,
    ceiling: float,
    x0: float,
    y0: float,
    z0: float,
    dx: float,
    dy: float,
    dz: float,
) -> float:
    """Fraction s ∈ [0, 1] of the segment ``p0 + s·d`` at which it first collides (a point just
    past the first colliding one, for which :func:`collides_at` holds), or −1 if it does not.

    Walks the height-map cells that the segment's plan view crosses (z is linear inside each, so
    its lowest point there is at an end); sampling at cell spacing missed the corners of cells
    that a step only cut.
    """
    length = np.sqrt(dx * dx + dy * dy + dz * dz)
    if not np.isfinite(length):
        return 1.0
    if length == 0.0:
        return 0.0 if collides_at(height, res, size, ceiling, x0, y0, z0) else -1.0
    tiny = 1e-6 / length  # 1 µm along the segment: past a boundary, whatever the rounding
    best = 2.0
    # the flight volume (convex): where the segment first reaches its boundary
    s_vol = 2.0
    for p, d, hi in ((x0, dx, size), (y0, dy, size), (z0, dz, ceiling)):
        if d > 0.0:
            s_vol = min(s_vol, (hi - p) / d)
        elif d < 0.0:
            s_vol = min(s_vol, -p / d)
    s_vol = max(s_vol, 0.0)
    if s_vol <= 1.0:
        sc = min(s_vol + tiny, 1.0)
        if collides_at(height, res, size, ceiling, x0 + dx * sc, y0 + dy * sc, z0 + dz * sc):
            best = sc
    # the height map's cells, in the order the segment crosses them
    nx, ny = height.shape
    ci = int(np.floor(x0 / res))
    cj = int(np.floor(y0 / res))
    inf = np.inf
    if dx > 0.0:
        tmx, tdx, si = ((ci + 1) * res - x0) / dx, res / dx, 1
    elif dx < 0.0:
        tmx, tdx, si = (ci * res - x0) / dx, -res / dx, -1
    else:
        tmx, tdx, si = inf, inf, 0
    if dy > 0.0:
        tmy, tdy, sj = ((cj + 1) * res - y0) / dy, res / dy, 1
    elif dy < 0.0:
        tmy, tdy, sj = (cj * res - y0) / dy, -res / dy, -1
    else:
        tmy, tdy, sj = inf, inf, 0
    s = 0.0
    while s < best:
        s_end = min(tmx, tmy, 1.0)
        h = height[min(max(ci, 0), nx - 1), min(max(cj, 0), ny - 1)]
        cand = 2.0
        if z0 + dz * s < h:
            cand = s
        elif z0 + dz * s_end < h:  # (descending into the cell's building)
            cand = (h - z0) / dz
        if cand < best:
            sc = min(cand + tiny, 0.5 * (cand + s_end))
            if collides_at(height, res, size, ceiling, x0 + dx * sc, y0 + dy * sc, z0 + dz * sc):
                best = sc
        if s_end >= 1.0:
            break
        if tmx < tmy:
            s = tmx
            tmx += tdx
            ci += si
        else:
            s = tmy
            tmy += tdy
            cj += sj
    return best if best <= 1.0 else -1.0


@nb.njit(cache=True, inline="always")
def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


@nb.njit(cache=True, parallel=True)
def finish_kernel(
    ids: np.ndarray,
    mode: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    target: np.ndarray,
    pref: np.ndarray,
    wind: np.ndarray,
    zone: np.ndarray,
    close: np.ndarray,
    near: np.ndarray,
    collided: np.ndarray,
    t_step: np.ndarray,
    hold: np.ndarray,
    d0: np.ndarray,
    dprev: np.ndarray,
    prev_near: np.ndarray,
    near_d: np.ndarray,
    m_entered: np.ndarray,
    m_rewarded: np.ndarray,
    towers: np.ndarray,
    cover_r: float,
    clear: np.ndarray,
    res: float,
    size: float,
    ceiling: float,
    target_radius: float,
    hold_steps: int,
    max_steps: int,
    sensor_range: float,
    v_norm: float,
    w_norm: float,
    min_d0: float,
    coverage: np.ndarray,
    clearance: np.ndarray,
    comps: np.ndarray,
    reward: np.ndarray,
    term: np.ndarray,
    trunc: np.ndarray,
    outcome: np.ndarray,
    obs: np.ndarray,
) -> None:
    """Coverage, clearance, reward components (eq. 24–31), episode end and observation (eq. 33).

    Only rows ``ids`` are visited. Rows with ``MODE_STEP`` get the full transition; rows with
    ``MODE_RESET`` get their first observation, zero reward and ``d_0`` (their distance to the
    target, at least ``min_d0``: the longest step, so that one step's distance term lies in
    [−100, 100]); ``MODE_IDLE`` rows are left alone.
    """
    r2 = cover_r * cover_r
    for r in nb.prange(ids.shape[0]):
        i = ids[r]
        m = mode[i]
        if m == MODE_IDLE:
            continue
        x, y, z = pos[i, 0], pos[i, 1], pos[i, 2]
        cov = 0.0
        for k in range(towers.shape[0]):
            dx = x - towers[k, 0]
            dy = y - towers[k, 1]
            if dx * dx + dy * dy < r2:
                cov = 1.0
                break
        clr = clearance_at(clear, res, size, ceiling, x, y, z)
        gx = target[i, 0] - x
        gy = target[i, 1] - y
        gz = target[i, 2] - z
        dist = np.sqrt(gx * gx + gy * gy + gz * gz)
        for c in range(comps.shape[1]):
            comps[i, c] = 0.0
        done = False
        cut = False
        if m == MODE_RESET:
            d0[i] = max(dist, min_d0)
            dprev[i] = dist
            # A zone the drone starts in was entered; one it starts beside it did not come
            # near: leaving either from the start is no detour, so neither can pay the bonus.
            if zone[i] >= 0:
                m_entered[i] |= _ONE << np.uint64(zone[i])
            if near[i] >= 0:
                m_rewarded[i] |= _ONE << np.uint64(near[i])
        else:
            comps[i, C_DIST] = (dprev[i] - dist) / d0[i] * PROGRESS_SCALE
            comps[i, C_TIME] = -TIME_PENALTY * pref[i, 0]
            if cov == 0.0:
                comps[i, C_COV] = -COVERAGE_PENALTY * pref[i, 1]
            if collided[i]:
                comps[i, C_COLL] = COLLISION_REWARD
                done = True
                outcome[i] = OUTCOME_COLLISION
            else:
                if dist < target_radius:
                    hold[i] += 1
                else:
                    hold[i] = 0
                if hold[i] >= hold_steps:
                    comps[i, C_SUCC] = SUCCESS_REWARD
                    done = True
                    outcome[i] = OUTCOME_SUCCESS
            zi = zone[i]
            if zi >= 0:
                comps[i, C_DET] = -DETOUR_PENALTY * close[i]
                m_entered[i] |= _ONE << np.uint64(zi)
            pn = prev_near[i]
            if pn >= 0 and near[i] != pn and dist < near_d[i] - DETOUR_PASS_M and not collided[i]:
                # Passed: left the zone's vicinity nearer the target than on approaching it.
                # Not on a collision: inside a building the wind reports no near zone, which
                # would read as leaving the vicinity and pay the bonus for the crash.
                bit = _ONE << np.uint64(pn)
                if (m_entered[i] & bit) == 0 and (m_rewarded[i] & bit) == 0:
                    comps[i, C_DET] += DETOUR_BONUS
                    m_rewarded[i] |= bit
            if not done and t_step[i] >= max_steps:
                cut = True
                outcome[i] = OUTCOME_TIMEOUT
            dprev[i] = dist
        if near[i] >= 0 and near[i] != prev_near[i]:
            near_d[i] = dist
        prev_near[i] = near[i]
        total = 0.0
        for c in range(comps.shape[1]):
            total += comps[i, c]
        reward[i] = total
        term[i] = done
        trunc[i] = cut
        coverage[i] = cov
        clearance[i] = clr
        obs[i, 0] = _clip(gx / size, -1.0, 1.0)
        obs[i, 1] = _clip(gy / size, -1.0, 1.0)
        obs[i, 2] = _clip(gz / ceiling, -1.0, 1.0)
        obs[i, 3] = _clip(vel[i, 0] / v_norm, -1.0, 1.0)
        obs[i, 4] = _clip(vel[i, 1] / v_norm, -1.0, 1.0)
        obs[i, 5] = _clip(vel[i, 2] / v_norm, -1.0, 1.0)
        obs[i, 6] = _clip(wind[i, 0] / w_norm, -1.0, 1.0)
        obs[i, 7] = _clip(wind[i, 1] / w_norm, -1.0, 1.0)
        obs[i, 8] = _clip(wind[i, 2] / w_norm, -1.0, 1.0)
        obs[i, 9] = _clip(x / size, 0.0, 1.0)
        obs[i, 10] = _clip(y / size, 0.0, 1.0)
        obs[i, 11] = _clip(z / ceiling, 0.0, 1.0)
        obs[i, 12] = cov
        obs[i, 13] = pref[i, 0]
        obs[i, 14] = pref[i, 1]
        obs[i, 15] = min(clr, sensor_range) / sensor_range


@nb.njit(cache=True)
def route_start_kernel(
    ids: np.ndarray,
    seeds: np.ndarray,
    route: np.ndarray,
    to_go: np.ndarray,
    lo: float,
    hi: float,
    pos: np.ndarray,
) -> None:
    """Move the starts of rows ``ids`` onto the route ``[P, 3]``: each at a distance to the target
    along the route drawn uniformly in [lo, hi] from its episode seed. ``to_go[P]`` is each route
    point's distance to the target along the route, decreasing; points between are interpolated."""
    last = to_go.shape[0] - 1
    for r in range(ids.shape[0]):
        d = ids[r]
        u = hash_uniform(stream_seed(seeds[r], STREAM_ENV), 3)  # 0–2 are ω0 and the corners
        want = lo + (hi - lo) * u
        k = 0
        while k < last and to_go[k + 1] >= want:
            k += 1
        if k == last:
            f = 0.0
        else:
            seg = to_go[k] - to_go[k + 1]
            f = (to_go[k] - want) / seg if seg > 0.0 else 0.0
        for c in range(3):
            pos[d, c] = route[k, c] + f * (route[min(k + 1, last), c] - route[k, c])


# The same kernels row after row, for one drone (the single env): fork-safe and without the
# cost of a parallel launch (see gatetrace._threads.serial_twin).
reset_kernel_serial = serial_twin(reset_kernel)
move_kernel_serial = serial_twin(move_kernel)
finish_kernel_serial = serial_twin(finish_kernel)
