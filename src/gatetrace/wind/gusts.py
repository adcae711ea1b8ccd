"""Dryden gusts with the MIL-F-8785C low-altitude scales and intensities.

Below 1000 ft the specification gives, with altitude ``h`` and lengths in feet and ``W20`` the
mean wind speed at 20 ft::

    L_w = h,   L_u = L_v = h / (0.177 + 0.000823 h) ** 1.2
    sigma_w = 0.1 W20,   sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h) ** 0.4

The gust at a drone is a first-order Gauss–Markov process per axis (the Dryden longitudinal
spectrum, used for all three axes here, a simplification of the second-order lateral and vertical
forms) with the correlation time ``L / V``: by Taylor's frozen-turbulence hypothesis the eddies are
carried past a slow drone at the mean wind speed ``V`` (at least 1 m/s). The exact discretisation
``g ← a g + sigma sqrt(1 − a²) n`` with ``a = exp(−V dt / L)`` keeps the variance at ``sigma²``
for any time step. ``u`` lies along the global wind, ``v`` across it, ``w`` vertical.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from gatetrace.wind.base import hash_normal, hash_normal_pair

__all__ = ["dryden_low_altitude"]

FT = 0.3048  # metres per foot


@nb.njit(cache=True, inline="always")
def dryden_low_altitude(h_m: float, w20: float) -> tuple[float, float, float, float]:
    """``(L_uv, L_w, sigma_uv, sigma_w)`` in m and m/s at altitude ``h_m`` for wind ``w20`` m/s.

    The altitude is clamped to [10 ft, 1000 ft], the range of the low-altitude model.
    """
    h = min(max(h_m / FT, 10.0), 1000.0)
    den = 0.177 + 0.000823 * h
    l_w = h * FT
    l_uv = h / den**1.2 * FT
    s_w = 0.1 * w20
    s_uv = s_w / den**0.4
    return l_uv, l_w, s_uv, s_w


@nb.njit(cache=True, inline="always")
def gust_step(
    state: np.ndarray,
    r: int,
    h_m: float,
    w20: float,
    v_mean: float,
    dt: float,
    seed: np.uint64,
    counter: int,
    restart: bool,
) -> None:
    """Advance the gust state ``state[r, 0:3]`` (u, v, w in m/s) by ``dt`` seconds in place.

    ``restart`` draws the state from its stationary distribution (episode start).
    """
    l_uv, l_w, s_uv, s_w = dryden_low_altitude(h_m, w20)
    v = max(v_mean, 1.0)
    n_u, n_v = hash_normal_pair(seed, 2 * counter)  # uniforms 4c, 4c+1
    n_w = hash_normal(seed, 2 * counter + 1)  # uniforms 4c+2, 4c+3
    if restart:
        state[r, 0] = s_uv * n_u
        state[r, 1] = s_uv * n_v
        state[r, 2] = s_w * n_w
        return
    c_uv = np.exp(-v * dt / l_uv)
    c_w = np.exp(-v * dt / l_w)
    k_uv = s_uv * np.sqrt(max(1.0 - c_uv * c_uv, 0.0))
    k_w = s_w * np.sqrt(max(1.0 - c_w * c_w, 0.0))
    state[r, 0] = c_uv * state[r, 0] + k_uv * n_u
    state[r, 1] = c_uv * state[r, 1] + k_uv * n_v
    state[r, 2] = c_w * state[r, 2] + k_w * n_w
