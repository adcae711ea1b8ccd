"""Dryden gusts with the MIL-F-8785C low-altitude scales and intensities.

Below 1000 ft the specification gives, with altitude ``h`` and lengths in feet and ``W20`` the
mean wind speed at 20 ft::

    L_w = h,   L_u = L_v = h / (0.177 + 0.000823 h) ** 1.2
    sigma_w = 0.1 W20,   sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h) ** 0.4

and the Dryden shaping filters (driven by unit white noise, ``T = L / V``)::

    H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + T_u s)
    H_v(s) = sigma_v sqrt(L_v / (pi V)) (1 + sqrt(3) T_v s) / (1 + T_v s) ** 2
    H_w(s) = sigma_w sqrt(L_w / (pi V)) (1 + sqrt(3) T_w s) / (1 + T_w s) ** 2

whose autocorrelations are ``sigma² exp(−τ/T)`` (u) and ``sigma² (1 − τ/(2T)) exp(−τ/T)`` (v, w).
By Taylor's frozen-turbulence hypothesis the drone meets the eddies, frozen in the mean wind
``w``, at its airspeed ``V = |v − w|`` (MIL-F-8785C's ``V``; ``v`` its ground velocity), at least
1 m/s, so ``T = L / V`` in seconds: the field wind passes the airspeed of each drone whose
velocity it is given, else ``|w|``, that of a drone at rest. ``u`` lies along the global wind,
``v`` across it, ``w`` vertical.

Discretisation, exact for any time step ``dt`` (``h = dt / T``):

* u, first order: ``u ← a u + sigma sqrt(1 − a²) n`` with ``a = exp(−h)``.
* v and w, second order: each is a 2-state linear SDE. In the coordinates ``(g, e)``, ``g`` the
  gust and ``e`` an auxiliary state uncorrelated with it, both with stationary variance
  ``sigma²`` (a whitening of the Jordan realisation of the filter), the transition matrix
  ``Φ(h) = exp(A h)`` and the process-noise covariance ``Q = sigma² (I − Φ Φᵀ)`` are::

      Φ(h) = exp(−h) [[1 − h/2, −(2 − √3) h/2], [(2 + √3) h/2, 1 + h/2]]
      Q / sigma² = [[1 − E (1 − h + (2 − √3) h²),  −E h (√3 − h)],
                    [−E h (√3 − h),  1 − E (1 + h + (2 + √3) h²)]],   E = exp(−2h)

  so ``(g, e) ← Φ (g, e) + sigma Lq n`` with ``Lq`` the Cholesky factor of ``Q / sigma²``.
  ``Φ₁₁(h) = (1 − h/2) exp(−h)`` is the Dryden lateral autocorrelation, and the stationary
  covariance ``sigma² I`` is kept for any ``dt``.

A restart draws every state from the stationary distribution (``sigma`` times a standard normal).
The per-drone state is 5 numbers in m/s: ``u, v, e_v, w, e_w``.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from gatetrace.wind.base import hash_normal, hash_normal_pair

# numba's cache knows this file's text only: the digest of the gatetrace modules its
# cached kernels take code or values from (scripts/numba_stamps.py --write renews it)
_NUMBA_DEPENDS = "gatetrace.wind.base 8f28e35716133728"

__all__ = [
    "GUST_STATE_SIZE",
    "dryden_low_altitude",
    "first_order_transition",
    "gust_series",
    "gust_step",
    "second_order_transition",
]

FT = 0.3048  # metres per foot
GUST_STATE_SIZE = 5  # u, v, e_v, w, e_w
_SQRT3 = math.sqrt(3.0)
_H_FORGOTTEN = 800.0  # dt / T beyond which exp(−dt / T) underflows to 0
_A = 2.0 - _SQRT3
_B = 2.0 + _SQRT3


@nb.njit(cache=True, inline="always")
def dryden_low_altitude(h_m: float, w20: float) -> tuple[float, float, float, float]:
    """``(L_uv, L_w, sigma_uv, sigma_w)`` in m and m/s at altitude ``h_m`` for wind ``w20`` m/s.

    The altitude is clamped to [10 ft, 1000 ft], the range of the low-altitude model.
    """
    h = min(max(h_m / FT, 10.0), 1000.0)
    den = 0.177 + 0.000823 * h
    p = den**0.4
    l_w = h * FT
    l_uv = h / (p * p * p) * FT
    s_w = 0.1 * w20
    s_uv = s_w / p
    return l_uv, l_w, s_uv, s_w


@nb.njit(cache=True, inline="always")
def first_order_transition(h: float) -> tuple[float, float]:
    """``(a, k)``: ``g ← a g + k sigma n`` is the exact first-order step over ``h = dt / T``."""
    em = math.expm1(-h)
    return 1.0 + em, math.sqrt(max(-em * (2.0 + em), 0.0))


@nb.njit(cache=True, inline="always")
def second_order_transition(
    h: float,
) -> tuple[float, float, float, float, float, float, float]:
    """``(p11, p12, p21, p22, l11, l21, l22)``: the exact second-order step over ``h = dt / T``.

    ``Φ = [[p11, p12], [p21, p22]]`` is the transition matrix of the whitened state
    ``(g, e)`` and ``[[l11, 0], [l21, l22]]`` the Cholesky factor of ``I − Φ Φᵀ``, the
    process-noise covariance divided by ``sigma²``.
    """
    return _second_order(h, math.expm1(-h))


@nb.njit(cache=True, inline="always")
def _second_order(h: float, em: float) -> tuple[float, float, float, float, float, float, float]:
    """:func:`second_order_transition` given ``em = expm1(−h)``."""
    # past h = 746 exp(−h) is 0 in float64 and the step forgets the state: the same numbers as
    # at 800, where h² (which overflowed beyond h = 1.3e154, an airspeed of 1e154 m/s, and
    # made the state NaN: 0 · inf) is finite
    h = min(h, _H_FORGOTTEN)
    ex = 1.0 + em  # exp(-h)
    one_m_e2 = -em * (2.0 + em)  # 1 - exp(-2h), without cancellation
    e2 = ex * ex
    p11 = ex * (1.0 - 0.5 * h)
    p12 = -ex * (0.5 * _A * h)
    p21 = ex * (0.5 * _B * h)
    p22 = ex * (1.0 + 0.5 * h)
    q11 = one_m_e2 + e2 * h * (1.0 - _A * h)
    q12 = -e2 * h * (_SQRT3 - h)
    q22 = one_m_e2 - e2 * h * (1.0 + _B * h)
    l11 = math.sqrt(max(q11, 0.0))
    l21 = q12 / l11 if l11 > 0.0 else 0.0
    l22 = math.sqrt(max(q22 - l21 * l21, 0.0))
    return p11, p12, p21, p22, l11, l21, l22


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
    """Advance the gust state ``state[r, 0:5]`` (u, v, e_v, w, e_w in m/s) by ``dt`` s in place.

    ``v_mean`` is the speed ``V`` at which the drone meets the frozen eddies (its airspeed, or
    the mean wind speed for a drone at rest; at least 1 m/s is used): ``T = L / V``.

    ``restart`` draws the state from its stationary distribution (episode start). Step
    ``counter`` uses the uniforms ``6 counter … 6 counter + 5`` of the stream ``seed``.
    """
    l_uv, l_w, s_uv, s_w = dryden_low_altitude(h_m, w20)
    v = max(v_mean, 1.0)
    n0, n1 = hash_normal_pair(seed, 3 * counter)
    n2, n3 = hash_normal_pair(seed, 3 * counter + 1)
    n4 = hash_normal(seed, 3 * counter + 2)
    if restart:
        state[r, 0] = s_uv * n0
        state[r, 1] = s_uv * n1
        state[r, 2] = s_uv * n2
        state[r, 3] = s_w * n3
        state[r, 4] = s_w * n4
        return
    h_uv = v * dt / l_uv
    em = math.expm1(-h_uv)  # shared by u and v (L_u = L_v)
    k = math.sqrt(max(-em * (2.0 + em), 0.0))
    state[r, 0] = (1.0 + em) * state[r, 0] + k * s_uv * n0
    p11, p12, p21, p22, l11, l21, l22 = _second_order(h_uv, em)
    g = state[r, 1]
    e = state[r, 2]
    state[r, 1] = p11 * g + p12 * e + s_uv * (l11 * n1)
    state[r, 2] = p21 * g + p22 * e + s_uv * (l21 * n1 + l22 * n2)
    h_w = v * dt / l_w
    p11, p12, p21, p22, l11, l21, l22 = _second_order(h_w, math.expm1(-h_w))
    g = state[r, 3]
    e = state[r, 4]
    state[r, 3] = p11 * g + p12 * e + s_w * (l11 * n3)
    state[r, 4] = p21 * g + p22 * e + s_w * (l21 * n3 + l22 * n4)


@nb.njit(cache=True)
def gust_series(
    seeds: np.ndarray, n_steps: int, dt: float, h_m: float, w20: float, v_mean: float
) -> np.ndarray:  # pragma: no cover - numba
    """``[M, n_steps, 5]`` gust states of ``M`` drones (one per seed) at fixed altitude, wind and
    speed ``v_mean`` through the eddies (as :func:`gust_step`), started from the stationary
    distribution and stepped by ``dt`` s, exactly as the field wind steps them (for tests and
    pictures)."""
    m = seeds.shape[0]
    out = np.empty((m, n_steps, GUST_STATE_SIZE))
    state = np.zeros((m, GUST_STATE_SIZE))
    for r in range(m):
        for c in range(n_steps):
            gust_step(state, r, h_m, w20, v_mean, dt, seeds[r], c, c == 0)
            for q in range(GUST_STATE_SIZE):
                out[r, c, q] = state[r, q]
    return out
