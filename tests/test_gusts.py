"""Dryden gusts: exact discretisation of the first- and second-order MIL-F-8785C forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm, solve_continuous_lyapunov

from gatetrace.wind.gusts import (
    dryden_low_altitude,
    first_order_transition,
    gust_series,
    second_order_transition,
)

SQRT3 = math.sqrt(3.0)


def rho_first(x: float) -> float:
    """Dryden longitudinal autocorrelation at ``x = V τ / L``."""
    return math.exp(-x)


def rho_second(x: float) -> float:
    """Dryden lateral / vertical autocorrelation at ``x = V τ / L``."""
    return (1.0 - 0.5 * x) * math.exp(-x)


def phi_and_chol(h: float) -> tuple[np.ndarray, np.ndarray]:
    p11, p12, p21, p22, l11, l21, l22 = second_order_transition(h)
    return np.array([[p11, p12], [p21, p22]]), np.array([[l11, 0.0], [l21, l22]])


def test_second_order_autocorrelation_formula_matches_the_filter() -> None:
    # (1 + √3 s) / (1 + s)² in controllable canonical form (time in units of L / V): its output
    # autocorrelation is the closed form the tests below check against.
    a = np.array([[0.0, 1.0], [-1.0, -2.0]])
    b = np.array([[0.0], [1.0]])
    c = np.array([[1.0, SQRT3]])
    p = solve_continuous_lyapunov(a, -b @ b.T)
    var = (c @ p @ c.T).item()
    for x in (0.0, 0.1, 0.5, 1.0, 2.0, 5.0):
        got = (c @ expm(a * x) @ p @ c.T).item() / var
        assert got == pytest.approx(rho_second(x), abs=1e-12)


@given(st.floats(1e-9, 50.0))
def test_second_order_transition_keeps_unit_covariance(h: float) -> None:
    phi, chol = phi_and_chol(h)
    np.testing.assert_allclose(phi @ phi.T + chol @ chol.T, np.eye(2), rtol=0, atol=1e-12)
    assert chol[0, 0] >= 0 and chol[1, 1] >= 0


@given(st.floats(1e-6, 5.0), st.integers(0, 8))
def test_second_order_transition_has_the_dryden_autocorrelation(h: float, k: int) -> None:
    # With the stationary covariance I, the gust's autocorrelation at lag k steps is (Φ^k)₁₁.
    phi, _ = phi_and_chol(h)
    assert np.linalg.matrix_power(phi, k)[0, 0] == pytest.approx(rho_second(k * h), abs=1e-12)


@given(st.floats(1e-6, 5.0), st.floats(1e-6, 5.0))
def test_second_order_transition_is_a_matrix_exponential(h1: float, h2: float) -> None:
    # Φ(h1) Φ(h2) = Φ(h1 + h2): one generator for every step, so any dt is exact.
    a, _ = phi_and_chol(h1)
    b, _ = phi_and_chol(h2)
    c, _ = phi_and_chol(h1 + h2)
    np.testing.assert_allclose(a @ b, c, rtol=0, atol=1e-12)


@given(st.floats(1e-9, 50.0))
def test_first_order_transition_keeps_unit_variance(h: float) -> None:
    a, k = first_order_transition(h)
    assert a == pytest.approx(math.exp(-h), rel=1e-14)
    assert a * a + k * k == pytest.approx(1.0, abs=1e-14)


def _stats(h_m: float, w20: float, v: float, dt: float, m: int = 20000, steps: int = 16):
    seeds = np.arange(m, dtype=np.uint64) * 2654435761 + 12345
    g = gust_series(seeds, steps, dt, h_m, w20, v)
    l_uv, l_w, s_uv, s_w = dryden_low_altitude(h_m, w20)
    return g, (l_uv, l_uv, l_w), (s_uv, s_uv, s_w)


AXES = ((0, rho_first), (1, rho_second), (3, rho_second))  # state columns of u, v, w


@settings(max_examples=12)
@given(st.floats(2.0, 60.0), st.floats(1.0, 15.0), st.floats(0.05, 5.0))
def test_gust_variance_and_autocorrelation_match_dryden(h_m: float, v: float, dt: float) -> None:
    w20 = 6.0
    g, scales, sigmas = _stats(h_m, w20, v, dt)
    for (col, rho), length, sigma in zip(AXES, scales, sigmas, strict=True):
        x = g[:, :, col] / sigma
        assert x.var() == pytest.approx(1.0, rel=0.03), col
        for k in (1, 2, 4, 8):
            est = (x[:, :-k] * x[:, k:]).mean()
            assert est == pytest.approx(rho(v * k * dt / length), abs=0.03), (col, k)


def test_gust_variance_is_independent_of_dt() -> None:
    # Far beyond one correlation time for the longest step, and deep inside it for the shortest.
    for dt in (0.01, 0.1, 0.5, 2.0, 20.0):
        g, _, sigmas = _stats(30.0, 5.0, 3.0, dt, m=20000, steps=12)
        for col, sigma in zip((0, 1, 3), sigmas, strict=True):
            last = g[:, -1, col] / sigma  # after 11 steps of dt
            assert last.var() == pytest.approx(1.0, rel=0.04), (dt, col)
        for col, sigma in zip((2, 4), sigmas[1:], strict=True):  # the auxiliary states too
            assert (g[:, -1, col] / sigma).var() == pytest.approx(1.0, rel=0.04), (dt, col)


def test_gust_series_is_deterministic_per_seed() -> None:
    seeds = np.array([3, 5, 7], dtype=np.uint64)
    a = gust_series(seeds, 10, 0.5, 20.0, 5.0, 2.0)
    b = gust_series(seeds[1:2], 10, 0.5, 20.0, 5.0, 2.0)
    np.testing.assert_array_equal(a[1], b[0])
    assert np.all(np.isfinite(a))
