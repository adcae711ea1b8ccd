"""Numba kernels of the urban-drone task, batched over drones (one row per drone).

Every kernel loops over drones with ``prange`` and touches only its own row, so a drone's
trajectory does not depend on the batch it is in: N single envs equal one batched env.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from gatetrace.city.grid import clearance_at, collides_at
from gatetrace.wind.base import STREAM_ENV, hash_uniform, mix64, stream_seed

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
    "move_kernel",
    "reset_kernel",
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

    ``actions`` ``[N, 3]`` in {0, 1, 2}. The segment is checked for collisions at spacing ≤ res;
    a colliding drone stops at the first colliding sample.
    """
    for i in nb.prange(pos.shape[0]):
        if mode[i] != MODE_STEP:
            continue
        vx = (actions[i, 0] - 1) * v_max + wind[i, 0]
        vy = (actions[i, 1] - 1) * v_max + wind[i, 1]
        vz = (actions[i, 2] - 1) * v_max + wind[i, 2]
        length = np.sqrt(vx * vx + vy * vy + vz * vz) * dt
        x0, y0, z0 = pos[i, 0], pos[i, 1], pos[i, 2]
        # Samples of the (small, cache-resident) height map along the path; a clearance-field
        # shortcut was tried and is slower: the 3-D field does not fit in the CPU caches.
        n = max(1, int(np.ceil(length / res)))
        x, y, z = x0, y0, z0
        hit = False
        for k in range(1, n + 1):
            f = dt * k / n
            x = x0 + vx * f
            y = y0 + vy * f
            z = z0 + vz * f
            if collides_at(height, res, size, ceiling, x, y, z):
                hit = True
                break
        pos[i, 0] = x
        pos[i, 1] = y
        pos[i, 2] = z
        vel[i, 0] = vx
        vel[i, 1] = vy
        vel[i, 2] = vz
        collided[i] = hit
        t_step[i] += 1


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
    ``MODE_RESET`` get their first observation, zero reward and ``d_0``; ``MODE_IDLE`` rows are
    left alone.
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
            d0[i] = max(dist, 1e-6)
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
