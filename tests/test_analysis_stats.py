"""Shares, uplift, band statistics, correlation structure, Spearman and the alignment series."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.stats import spearmanr

from gatetrace.analysis.alignment import (
    EXACT_P_MAX_N,
    delta_magnitude,
    effective_pairs,
    false_discovery_q,
    observation_series,
    pair_series,
    spearman,
    spearman_all,
    spearman_effective,
    spearman_net_of_time,
    spearman_net_of_time_all,
    spearman_with_net_of_time,
    stouffer_signed,
    znorm,
)
from gatetrace.analysis.correlation import (
    cair_matrix,
    correlation_structure,
    decoupling_index,
    mean_abs_offdiag,
    pc1_ratio,
    residualize_common_mode,
    spearman_matrix,
)
from gatetrace.analysis.dtw import dtw
from gatetrace.analysis.stats import band_stats, shares, uplift
from gatetrace.analysis.undefined import Undefined, check_series


def test_shares_uplift_and_band_stats_by_hand() -> None:
    g = np.array([[0.5, 0.5], [0.75, 0.25]])
    np.testing.assert_allclose(shares(g), [[0.5, 0.5], [0.75, 0.25]], rtol=1e-7)
    # (0.75 − 0.5) / 0.5 × 100 = 50 %, (0.25 − 0.5) / 0.5 × 100 = −50 %
    np.testing.assert_allclose(uplift(g), [[0.0, 0.0], [50.0, -50.0]])
    st_ = band_stats(np.array([[1.0, 0.0], [3.0, 0.0]]), ["a", "b"])
    # a: mean 2, population std 1, CV 50 %, min 1, max 3, range 2
    assert st_["a"] == {
        "mean": 2.0,
        "std": 1.0,
        "cv_pct": 50.0,
        "min": 1.0,
        "max": 3.0,
        "range": 2.0,
    }
    assert isinstance(st_["b"]["cv_pct"], Undefined) and "mean 0" in st_["b"]["cv_pct"].reason
    nan = band_stats(np.array([[np.nan], [1.0]]), ["c"])
    assert all(isinstance(v, Undefined) and "NaN" in v.reason for v in nan["c"].values())
    # an infinite value (band_stats takes any array) is not called a NaN
    inf = band_stats(uplift(np.array([[np.inf], [0.5], [0.25]])), ["d"])
    assert all(
        isinstance(v, Undefined) and v.reason == "d holds 1 NaN or infinite value"
        for v in inf["d"].values()
    )


def test_a_constant_column_has_no_spread() -> None:
    """The std of 4,155 copies of 30.052863043613353 came out 7e-15 (the mean's rounding), so a
    constant gate's CV read 2e-14 % rather than 0."""
    v = 30.052863043613353
    st_ = band_stats(np.full((4155, 2), [v, -v]), ["a", "b"])
    for k in ("a", "b"):
        assert st_[k]["std"] == 0.0 and st_[k]["cv_pct"] == 0.0 and st_[k]["range"] == 0.0
    assert st_["a"]["mean"] == v and st_["b"]["mean"] == -v


@settings(max_examples=50, deadline=None)
@given(
    arrays(np.float64, st.tuples(st.integers(1, 30), st.integers(1, 9)), elements=st.floats(0, 1))
)
def test_shares_are_nonnegative_and_sum_to_at_most_one(g: np.ndarray) -> None:
    p = shares(g)
    assert np.all(p >= 0) and np.all(p.sum(axis=1) <= 1.0 + 1e-12)


def test_mac_di_pc1_by_hand() -> None:
    r = np.array([[1.0, 0.5, -0.2], [0.5, 1.0, 0.8], [-0.2, 0.8, 1.0]])
    # MAC = (|0.5| + |−0.2| + |0.8|) / 3 = 1.5 / 3 = 0.5, DI = 0.5
    assert mean_abs_offdiag(r) == pytest.approx(0.5)
    assert decoupling_index(r) == pytest.approx(0.5)
    # [[1, ρ], [ρ, 1]] has eigenvalues 1 ± ρ: PC1 ratio = (1 + 0.6) / 2 = 0.8
    assert pc1_ratio(np.array([[1.0, 0.6], [0.6, 1.0]])) == pytest.approx(0.8)
    # equicorrelated 3×3 with ρ = 0.4: λ1 = 1 + 2ρ = 1.8, ratio 1.8 / 3 = 0.6
    c = np.full((3, 3), 0.4) + 0.6 * np.eye(3)
    assert pc1_ratio(c) == pytest.approx(0.6)


def test_cair_by_hand() -> None:
    g = np.array([[1.0, 4.0, 1.0], [2.0, 3.0, 3.0], [3.0, 2.0, 2.0], [4.0, 1.0, 4.0]])
    # medians 2.5 each: active a = [0,0,1,1], b = [1,1,0,0], c = [0,1,0,1]
    # (a, b): exactly one at all 4 steps, at least one at all 4 → 4/4 = 1
    # (a, c): exactly one at t = 1, 2; at least one at t = 1, 2, 3 → 2/3
    # (b, c): exactly one at t = 0, 3; at least one at t = 0, 1, 3 → 2/3
    m = cair_matrix(g)
    assert m[0, 1] == pytest.approx(1.0) and m[0, 2] == pytest.approx(2 / 3)
    assert m[1, 2] == pytest.approx(2 / 3) and m[2, 1] == pytest.approx(2 / 3)
    assert np.all(np.isnan(np.diag(m)))


def test_cair_undefined_for_a_gate_never_above_its_median() -> None:
    # gate b saturates at 1.0 on 60 % of the steps: its median is 1.0, so it is never "active"
    # and a plain count would give CAIR 1 with every gate
    rng = np.random.default_rng(0)
    g = rng.random((100, 3))
    g[:60, 1] = 1.0
    assert cair_matrix(g)[0, 1] == pytest.approx(1.0)
    s = correlation_structure(g, ("a", "b", "c"))
    assert np.all(np.isnan(s.cair[1])) and np.all(np.isnan(s.cair[:, 1]))
    assert np.isfinite(s.cair[0, 2]) and 0.0 < s.cair[0, 2] < 1.0
    assert any("CAIR undefined for gate b:" in n for n in s.notes)
    assert isinstance(s.mac, float)  # the rank statistics stay defined
    # exactly half at the maximum (even T): the median lies below it, the gate is active
    g2 = rng.random((100, 3))
    g2[:50, 1] = 1.0
    assert correlation_structure(g2, ("a", "b", "c")).notes == []
    # with a constant gate besides, the saturated gate's note is kept
    g[:, 2] = 0.5
    s = correlation_structure(g, ("a", "b", "c"))
    assert s.notes[0] == (
        "gate c constant over all steps (no gating?): MAC, DI, the PC1 ratio and the "
        "residualized structure are of the other 2 gates"
    )
    assert any("CAIR undefined for gate b:" in n for n in s.notes[1:])


def test_spearman_matrix_and_pair_equal_scipy() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 5))
    x[:, 1] = x[:, 0] + 0.5 * x[:, 1]
    x[:, 4] = np.round(x[:, 4])  # ties
    x[:2, 4] = 7.0
    np.testing.assert_allclose(spearman_matrix(x), spearmanr(x).statistic, atol=1e-12)
    for n in (3, 4, 10, 200):
        a, b = x[:n, 0], np.round(x[:n, 1], 1)
        rho, p = spearman(a, b)
        ref = spearmanr(a, b)
        assert rho == pytest.approx(ref.statistic, abs=1e-12)
        if n > EXACT_P_MAX_N:  # (below, the exact permutation p: the next tests)
            assert p == pytest.approx(ref.pvalue, rel=1e-9, abs=1e-300)


def _brute_p(x: np.ndarray, y: np.ndarray) -> float:
    """P(|ρ| ≥ |ρ_obs|) over all N! orderings of y, ρ recomputed by scipy each time."""
    import itertools

    r = abs(spearmanr(x, y).statistic)
    perms = list(itertools.permutations(range(x.size)))
    hits = sum(abs(spearmanr(x, y[list(q)]).statistic) >= r - 1e-9 for q in perms)
    return hits / len(perms)


def test_spearman_p_of_a_few_samples_is_the_exact_permutation_p() -> None:
    """scipy's t approximation gave p = 0 at |ρ| = 1 with N = 3, which the report showed as if
    it were evidence; of 3 samples, one ordering in 3 is as monotone (two-sided), p = 1/3."""
    assert spearman(np.arange(3.0), np.array([0.1, 0.5, 0.9])) == (1.0, pytest.approx(1 / 3))
    assert spearman(np.arange(4.0), -np.arange(4.0)) == (-1.0, pytest.approx(2 / 24))
    rng = np.random.default_rng(4)
    for n in range(3, 7):
        for _ in range(4):
            x = rng.integers(0, 4, n).astype(float)  # ties in both
            y = rng.integers(0, 4, n).astype(float)
            if np.ptp(x) == 0 or np.ptp(y) == 0:
                continue
            rho, p = spearman(x, y)
            assert rho == pytest.approx(spearmanr(x, y).statistic, abs=1e-12)
            assert p == pytest.approx(_brute_p(x, y), abs=1e-12)


def test_spearman_exact_p_equals_scipy_permutation_test_without_ties() -> None:
    from scipy.stats import permutation_test

    rng = np.random.default_rng(5)
    for n in (4, 5, 6):  # (scipy calls the statistic once per ordering)
        x, y = rng.normal(size=n), rng.normal(size=n)
        ref = permutation_test(
            (x,), lambda a, y=y: spearmanr(a, y).statistic, permutation_type="pairings",
            n_resamples=np.inf,
        )  # fmt: skip
        assert spearman(x, y)[1] == pytest.approx(ref.pvalue, rel=1e-9)


def test_spearman_p_at_a_perfect_rank_match_is_the_chance_of_one() -> None:
    """Above the exact range, |ρ| = 1 gave p = 0 (t is infinite); the chance of so perfect an
    ordering is 2 · Π(tᵢ!) / N! (the ties' orderings), which is what it shows."""
    import math

    n = EXACT_P_MAX_N + 1
    assert spearman(np.arange(n, dtype=float), np.arange(n) ** 2.0)[1] == pytest.approx(
        2 / math.factorial(n), rel=1e-12
    )
    y = np.array([0, 0, 1, 2, 3, 3, 3, 4, 5, 6, 7, 8], dtype=float)  # ties of 2 and 3
    rho, p = spearman(y, y)
    # (tie sizes 2, 1, 1, 3, 1, … not symmetric: no ordering has ρ = −1, so the chance is
    # Π(tᵢ!) / N!, not twice it, which this test pinned before)
    assert rho == 1.0 and p == pytest.approx(2 * 6 / math.factorial(12), rel=1e-12)


@pytest.mark.parametrize(
    ("x", "why"),
    [
        (np.ones(10), "constant"),
        (np.array([1.0, 2.0]), "at least 3"),
        (np.array([1.0, np.nan, 2.0, 3.0]), "NaN"),
    ],
)
def test_spearman_undefined_with_reason(x: np.ndarray, why: str) -> None:
    rho, p = spearman(x, np.arange(x.size, dtype=float))
    assert isinstance(rho, Undefined) and isinstance(p, Undefined) and why in rho.reason


def test_common_mode_raises_pc1_and_residualizing_removes_it() -> None:
    rng = np.random.default_rng(1)
    t, k = 3000, 6
    indep = rng.normal(size=(t, k))
    common = rng.normal(size=(t, 1))
    g0 = 1 / (1 + np.exp(-indep))
    g1 = 1 / (1 + np.exp(-(indep + 1.5 * common)))
    s0 = correlation_structure(g0, tuple("abcdef"))
    s1 = correlation_structure(g1, tuple("abcdef"))
    # independent gates: PC1 near 1/K, DI near 1; a shared mode of variance 2.25 vs 1
    # gives off-diagonal Pearson correlation 2.25 / 3.25 ≈ 0.69 and PC1 ≈ (1 + 5·0.69)/6 ≈ 0.74
    assert s0.pc1_ratio < 0.25 and s0.di > 0.9
    assert 0.65 < s1.pc1_ratio < 0.82 and s1.di < 0.45
    assert s1.residual_di > 0.7  # after removing PC1, the gates decouple again
    z = residualize_common_mode(g1)
    assert abs(np.corrcoef(z @ np.ones(k), common[:, 0])[0, 1]) < 0.1


def test_correlation_structure_undefined_cases() -> None:
    ones = np.ones((50, 3))
    s = correlation_structure(ones, ("a", "b", "c"))
    assert isinstance(s.mac, Undefined) and "constant" in s.mac.reason and "a, b, c" in s.mac.reason
    s2 = correlation_structure(np.random.default_rng(0).random((2, 3)), ("a", "b", "c"))
    assert isinstance(s2.di, Undefined) and "3 steps" in s2.di.reason
    # two gates: the raw structure is defined, the residual one is not (it read MAC 1, DI 0
    # for any two gates, independent ones included)
    g2 = np.random.default_rng(1).random((200, 2))
    s3 = correlation_structure(g2, ("a", "b"))
    assert isinstance(s3.mac, float) and isinstance(s3.pc1_ratio, float)
    assert isinstance(s3.residual_di, Undefined) and "at least 3 gates" in s3.residual_di.reason
    assert isinstance(s3.residual_mac, Undefined) and np.isnan(s3.residual_spearman).all()
    assert s3.notes == [s3.residual_di.reason]
    # three steps: the same (the centred steps span 2 directions, PC1 takes one)
    s4 = correlation_structure(np.random.default_rng(2).random((3, 5)), tuple("abcde"))
    assert isinstance(s4.di, float) and isinstance(s4.residual_mac, Undefined)
    assert "at least 4 steps, got 3" in s4.residual_mac.reason
    s5 = correlation_structure(np.random.default_rng(2).random((4, 5)), tuple("abcde"))
    assert isinstance(s5.residual_mac, float) and s5.residual_mac < 1.0 - 1e-6
    g = np.random.default_rng(0).random((20, 2))
    g[3, 1] = np.nan
    assert "NaN" in correlation_structure(g, ("a", "b")).pc1_ratio.reason


def test_series_reduction_delta_and_pairs() -> None:
    o = np.array([[3.0, 4.0], [0.0, 0.0], [6.0, 8.0], [6.0, 8.0]])
    np.testing.assert_allclose(observation_series(o), [5.0, 0.0, 10.0, 10.0])
    # n = 2: ‖o_2 − o_0‖ = ‖(3, 4)‖ = 5, ‖o_3 − o_1‖ = ‖(6, 8)‖ = 10
    np.testing.assert_allclose(delta_magnitude(o, 2), [5.0, 10.0])
    assert delta_magnitude(o, 4).size == 0
    z = znorm(np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(z, np.array([-1.0, 0.0, 1.0]) * np.sqrt(1.5))
    share = np.linspace(0.1, 0.2, 4)
    ps = pair_series(share, o, mode="delta", lag=2, category="wind")
    # the trajectory is too short for the delta: the reason says so, not "the priority …"
    assert ps.undefined is not None
    assert ps.undefined.reason == (
        "the trajectory has 4 steps; the one-second delta (n = 2) needs more than 4"
    )
    # a turn at constant speed: the norm of the change is 2, the change of the norm 0
    turn = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    np.testing.assert_allclose(delta_magnitude(turn, 2), [2.0, 2.0])
    np.testing.assert_allclose(delta_magnitude(turn, 2, of="series"), [0.0, 0.0])
    np.testing.assert_allclose(delta_magnitude(o, 2, of="series"), [5.0, 10.0])
    np.testing.assert_allclose(delta_magnitude(o[:, :1], 1, of="series"), [3.0, 6.0, 0.0])
    long_o = np.random.default_rng(0).normal(size=(30, 2))
    ps = pair_series(np.linspace(0.1, 0.2, 30), long_o, mode="delta", lag=5, category="wind")
    assert ps.undefined is None and ps.priority.size == 25 and ps.steps[0] == 5
    const = pair_series(np.full(30, 0.1), long_o, mode="raw", lag=5, category="goal")
    assert "priority share of 'goal' is constant" in const.undefined.reason
    assert check_series(np.array([1.0, np.inf, 2.0]), "x") is not None


gate_matrices = arrays(
    np.float64, st.tuples(st.integers(3, 40), st.integers(2, 6)), elements=st.floats(0.01, 0.99)
)


@settings(max_examples=50, deadline=None)
@given(gate_matrices)
def test_correlation_structure_invariants(g: np.ndarray) -> None:
    names = tuple(f"g{i}" for i in range(g.shape[1]))
    s = correlation_structure(g, names)
    r = s.spearman
    ok = ~np.isnan(r)
    assert np.allclose(r[ok], r.T[ok]) and np.all(np.abs(r[ok]) <= 1.0)
    cair = s.cair[~np.isnan(s.cair)]
    assert np.all((cair >= 0.0) & (cair <= 1.0))
    if isinstance(s.mac, Undefined):
        assert any(np.ptp(g[:, i]) == 0 for i in range(g.shape[1]))
    else:
        assert 0.0 <= s.mac <= 1.0 and s.di == pytest.approx(1.0 - s.mac)
        assert 1.0 / g.shape[1] - 1e-9 <= s.pc1_ratio <= 1.0 + 1e-9


@settings(max_examples=50, deadline=None)
@given(
    arrays(np.float64, st.integers(3, 60), elements=st.integers(-1000, 1000).map(float)),
    st.integers(0, 2**31),
)
def test_spearman_is_rank_invariant_and_bounded(x: np.ndarray, seed: int) -> None:
    y = np.random.default_rng(seed).normal(size=x.size)
    rho, p = spearman(x, y)
    if isinstance(rho, Undefined):
        assert np.ptp(x) == 0
        return
    assert -1.0 <= rho <= 1.0 and 0.0 <= p <= 1.0
    rho2, _ = spearman(x**3 - 5.0, y)  # a strictly increasing transform keeps the ranks
    assert rho2 == pytest.approx(rho, abs=1e-12)


def _ar1(rng: np.random.Generator, n: int, phi: float) -> np.ndarray:
    """A stationary AR(1) series x_t = φ x_(t−1) + e_t."""
    e = rng.normal(size=n)
    x = np.empty(n)
    x[0] = e[0] / np.sqrt(1.0 - phi * phi)
    for t in range(1, n):
        x[t] = phi * x[t - 1] + e[t]
    return x


def test_p_star_holds_its_level_on_independent_autocorrelated_series() -> None:
    """Two independent but slowly drifting series (AR(1), φ = 0.9, as a share and an observation
    are) correlate by chance: Spearman's p, which takes the steps as independent, put p < 0.05
    in about half of 300 such pairs; p* (Bartlett's effective number of pairs) near 5 %."""
    rng = np.random.default_rng(7)
    n, reps = 200, 300
    plain = adjusted = 0
    n_eff = []
    for _ in range(reps):
        x, y = _ar1(rng, n, 0.9), _ar1(rng, n, 0.9)
        _, p = spearman(x, y)
        ne, pe = spearman_effective(x, y)
        plain += p < 0.05
        adjusted += pe < 0.05
        n_eff.append(ne)
    assert plain / reps > 0.35
    assert 0.02 <= adjusted / reps <= 0.10
    # the theory for two AR(1) of φ: N* ≈ N (1 − φ²) / (1 + φ²) = 21 (ranks, lags ≤ N/5: more)
    assert 15.0 < float(np.median(n_eff)) < 45.0


def test_p_star_equals_p_without_shared_autocorrelation() -> None:
    """White noise against white noise: N* is N (or within a few %) and p* = p where N* = N;
    an alternating series against a smooth one (autocorrelations of opposite signs) has N* = N."""
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=400), rng.normal(size=400)
    ne, pe = spearman_effective(x, y)
    assert 0.9 * 400 <= ne <= 400 and pe >= spearman(x, y)[1]
    # an alternating series against a trend: their autocorrelations have opposite signs at odd
    # lags, so the sum is negative and N* stays N
    alt = np.where(np.arange(60) % 2 == 0, 1.0, -1.0)
    trend = np.arange(60.0) ** 2
    assert effective_pairs(alt, trend) == 60.0
    assert spearman_effective(alt, trend) == (60.0, spearman(alt, trend)[1])
    # four samples have no lag within N // 5: nothing to adjust
    assert spearman_effective(np.arange(4.0), np.array([0.0, 2.0, 1.0, 3.0])) == (
        4.0, spearman(np.arange(4.0), np.array([0.0, 2.0, 1.0, 3.0]))[1]
    )  # fmt: skip


def test_p_star_of_a_perfect_ordering_and_too_few_effective_pairs(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """At |ρ| = 1 the t statistic is infinite: p* is the chance 2/Γ(N* + 1) of so perfect an
    ordering of N* independent samples (not 0); with N* ≤ 2 (Student's t then has no degrees
    of freedom) it is undefined, with the reason. (The lags up to N // 5 keep N* above 2 for the
    series tried, a trend included, so N* is forced there.)"""
    import math

    from gatetrace.analysis import alignment

    t = np.arange(50, dtype=float)
    ne, pe = spearman_effective(t, t**2)
    assert 2.0 < ne < 50.0
    assert pe == pytest.approx(max(spearman(t, t**2)[1], 2.0 / math.gamma(ne + 1.0)), rel=1e-12)
    monkeypatch.setattr(alignment, "effective_pairs", lambda a, b: 2.0)
    ne, pe = spearman_effective(t, np.sin(t))
    assert ne == 2.0 and isinstance(pe, Undefined)
    assert pe.reason == (
        "the series' autocorrelation leaves 2.00 effective independent pairs of 50; a p needs "
        "more than 2"
    )
    monkeypatch.undo()
    rho, pe = spearman_effective(np.ones(10), np.arange(10.0))
    assert isinstance(rho, Undefined) and isinstance(pe, Undefined) and "constant" in pe.reason


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, st.integers(3, 80), elements=st.integers(-50, 50).map(float)),
    st.integers(0, 2**31),
    st.floats(0.0, 0.99),
)
def test_p_star_is_at_least_p_and_n_star_at_most_n(x: np.ndarray, seed: int, phi: float) -> None:
    """For any series, ties and autocorrelation: 0 < N* ≤ N, p ≤ p* ≤ 1, both symmetric in the
    two series and unchanged by a strictly increasing transform (they are of the ranks)."""
    y = _ar1(np.random.default_rng(seed), x.size, phi)
    rho, p = spearman(x, y)
    ne, pe = spearman_effective(x, y)
    if isinstance(rho, Undefined):
        assert isinstance(ne, Undefined) and isinstance(pe, Undefined)
        return
    assert 0.0 < ne <= x.size
    if isinstance(pe, Undefined):
        assert ne <= 2.0
    else:
        assert p <= pe <= 1.0
    ne2, pe2 = spearman_effective(y, x)
    ne3, pe3 = spearman_effective(x**3 - 5.0, np.exp(y / 10.0))
    assert ne2 == pytest.approx(ne, rel=1e-9) and ne3 == pytest.approx(ne, rel=1e-9)
    if not isinstance(pe, Undefined):
        assert pe2 == pytest.approx(pe, rel=1e-9, abs=1e-15)
        assert pe3 == pytest.approx(pe, rel=1e-9, abs=1e-15)


@settings(max_examples=80, deadline=None)
@given(
    arrays(np.float64, st.integers(1, 60), elements=st.floats(0.0, 1.0)),
    st.sampled_from(["bh", "by"]),
    st.randoms(use_true_random=False),
)
def test_q_values_keep_the_order_and_lie_between_p_and_one(p, method, rnd) -> None:
    """p ≤ q ≤ 1 and p_i ≤ p_j ⇒ q_i ≤ q_j; reordering the family reorders the q-values; BY's
    q-values are never below BH's; the smallest p times the family size bounds the smallest q."""
    q = false_discovery_q(p, method)
    assert q.shape == p.shape and np.all(q >= p - 1e-15) and np.all(q <= 1.0)
    order = np.argsort(p, kind="stable")
    assert np.all(np.diff(q[order]) >= -1e-15)
    perm = list(range(p.size))
    rnd.shuffle(perm)
    np.testing.assert_allclose(false_discovery_q(p[perm], method), q[perm], rtol=1e-12)
    bh = false_discovery_q(p, "bh")
    assert np.all(false_discovery_q(p, "by") >= bh - 1e-15)
    assert bh.min() <= min(1.0, p.min() * p.size) + 1e-15


def test_the_uplift_cv_note_is_for_a_mean_nearer_0_than_one_std() -> None:
    from gatetrace.analysis.stats import UPLIFT_CV_NOTE, uplift_cv_note

    assert uplift_cv_note({"mean": 1.0, "std": 2.0}) == UPLIFT_CV_NOTE
    assert uplift_cv_note({"mean": -1.0, "std": 2.0}) == UPLIFT_CV_NOTE
    assert uplift_cv_note({"mean": 2.0, "std": 2.0}) == ""
    assert uplift_cv_note({"mean": -3.0, "std": 2.0}) == ""
    assert uplift_cv_note({"mean": Undefined("no samples"), "std": Undefined("no samples")}) == ""


def bh_by_hand(p) -> np.ndarray:
    """Benjamini–Hochberg q-values written out: sort, m·p/rank, running minimum from the top,
    capped at 1, back in the given order (the other test files check against it too)."""
    ps = np.asarray(p, dtype=np.float64)
    m = ps.size
    order = np.argsort(ps, kind="stable")
    q_sorted = np.minimum(
        np.minimum.accumulate((ps[order] * m / np.arange(1, m + 1))[::-1])[::-1], 1.0
    )
    out = np.empty(m)
    out[order] = q_sorted
    return out


def test_rho_net_of_time_is_the_correlation_of_the_ranks_residuals_on_time() -> None:
    """The partial rank correlation given time, against its other form: the Pearson
    correlation of the ranks' least-squares residuals on the time ranks; and a planted common
    trend, which makes ρ large, leaves nothing net of time."""
    from scipy.stats import rankdata

    rng = np.random.default_rng(4)
    t = np.arange(300)
    trend = t / 300.0
    x = trend + rng.normal(0, 0.2, 300)
    y = trend + 0.5 * x + rng.normal(0, 0.3, 300)

    def resid(a: np.ndarray) -> np.ndarray:
        ra, rt = rankdata(a), rankdata(t)
        design = np.column_stack([np.ones_like(rt), rt])
        return ra - design @ np.linalg.lstsq(design, ra, rcond=None)[0]

    want = np.corrcoef(resid(x), resid(y))[0, 1]
    assert spearman_net_of_time(x, y, t) == pytest.approx(want, rel=1e-10)
    assert spearman_net_of_time(y, x, t) == pytest.approx(want, rel=1e-10)
    # two series that only share the trend: large ρ, next to nothing net of time
    a, b = trend + rng.normal(0, 0.1, 300), trend + rng.normal(0, 0.1, 300)
    assert spearman(a, b)[0] > 0.8 and abs(spearman_net_of_time(a, b, t)) < 0.15
    # a series monotone in time has nothing left; too few samples, a constant: undefined
    why = spearman_net_of_time(trend, y, t)
    assert isinstance(why, Undefined) and "first series is monotone in time" in why.reason
    assert isinstance(spearman_net_of_time(x[:3], y[:3], t[:3]), Undefined)
    assert isinstance(spearman_net_of_time(np.ones(10), y[:10], t[:10]), Undefined)


def test_p_net_of_time_by_hand() -> None:
    """ρ net of time's p*: the t p of the partial correlation on N − 3 degrees of freedom, and
    on N* − 3 with N* Bartlett's number of the rank residuals' independent pairs, the larger of
    the two; written out with least squares, SciPy's t and the autocorrelation by definition."""
    import math

    from scipy.stats import rankdata
    from scipy.stats import t as student_t

    rng = np.random.default_rng(11)
    n = 240
    t = np.arange(n)
    x = _ar1(rng, n, 0.8) + t / 60.0
    y = 0.4 * x + _ar1(rng, n, 0.8) + t / 80.0
    design = np.column_stack([np.ones(n), rankdata(t)])

    def resid(a: np.ndarray) -> np.ndarray:
        ra = rankdata(a)
        return ra - design @ np.linalg.lstsq(design, ra, rcond=None)[0]

    ex, ey = resid(x), resid(y)
    r = float(np.corrcoef(ex, ey)[0, 1])

    def acf(a: np.ndarray, j: int) -> float:
        c = a - a.mean()
        return float(np.sum(c[:-j] * c[j:]) / np.sum(c * c))

    inv = 1.0 / n + 2.0 / n * sum(
        (n - j) / n * acf(ex, j) * acf(ey, j) for j in range(1, n // 5 + 1)
    )
    n_eff = min(float(n), 1.0 / inv)
    assert 10.0 < n_eff < n / 2  # (autocorrelated: the adjustment matters here)

    def p_t(dof: float) -> float:
        return float(2.0 * student_t.sf(abs(r) * math.sqrt(dof / (1.0 - r * r)), dof))

    rho, p_star = spearman_net_of_time_all(x, y, t)
    assert rho == pytest.approx(r, rel=1e-10)
    assert rho == spearman_net_of_time(x, y, t)
    assert p_star == pytest.approx(max(p_t(n - 3.0), p_t(n_eff - 3.0)), rel=1e-8)
    assert p_star > p_t(n - 3.0)


def test_p_net_of_time_holds_its_level_where_p_star_takes_a_shared_trend_for_a_relation() -> None:
    """Two independent AR(1) series (φ = 0.9) that share a linear trend over the flight: p*
    finds a relation in far more than 5 % of 300 pairs (the trend), the p* of ρ net of time in
    about 5 %; without the trend the two agree on about 5 %. And a relation under the trend is
    still found net of time."""
    rng = np.random.default_rng(5)
    n, reps = 200, 300
    t = np.arange(n)
    trend = 3.0 * t / n / math.sqrt(1.0 - 0.81)
    raw = net = 0
    for _ in range(reps):
        x, y = _ar1(rng, n, 0.9) + trend, _ar1(rng, n, 0.9) + trend
        raw += spearman_effective(x, y)[1] < 0.05
        net += spearman_net_of_time_all(x, y, t)[1] < 0.05
    assert raw / reps > 0.2
    assert 0.02 <= net / reps <= 0.10
    found = 0
    for _ in range(40):
        x = _ar1(rng, n, 0.9) + trend
        y = x + 0.5 * _ar1(rng, n, 0.9) + trend
        found += spearman_net_of_time_all(x, y, t)[1] < 0.05
    assert found >= 36
    raw = net = 0  # (without the trend: the two agree on about the level)
    for _ in range(reps):
        x, y = _ar1(rng, n, 0.9), _ar1(rng, n, 0.9)
        raw += spearman_effective(x, y)[1] < 0.05
        net += spearman_net_of_time_all(x, y, t)[1] < 0.05
    assert 0.02 <= raw / reps <= 0.10 and 0.02 <= net / reps <= 0.10


def test_p_net_of_time_of_a_perfect_residual_match_and_too_few_pairs(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """At |ρ net of time| = 1 the t statistic is infinite: p* is the chance 2/Γ(N*) of a
    perfect ordering of N* − 1 independent samples (one is the line's), not 0; with N* ≤ 3 it
    is undefined with the reason, and so are too few samples and a series monotone in time."""
    from gatetrace.analysis import alignment

    t = np.arange(40)
    wiggle = np.sin(t * 1.3)
    x = t + 8.0 * wiggle
    rho, p_star = spearman_net_of_time_all(x, x, t)
    assert rho == 1.0 and 0.0 < p_star < 1.0
    monkeypatch.setattr(alignment, "effective_pairs", lambda a, b: 7.5)
    assert spearman_net_of_time_all(x, x, t)[1] == pytest.approx(2.0 / math.gamma(7.5), rel=1e-12)
    monkeypatch.setattr(alignment, "effective_pairs", lambda a, b: 3.0)
    rho, why = spearman_net_of_time_all(x, wiggle, t)
    assert isinstance(rho, float) and isinstance(why, Undefined)
    assert why.reason == (
        "the residuals' autocorrelation leaves 3.00 effective independent pairs of 40; a p net "
        "of time needs more than 3"
    )
    monkeypatch.undo()
    for bad in (spearman_net_of_time_all(x[:3], x[:3], t[:3]),
                spearman_net_of_time_all(t * 2.0, wiggle, t)):  # fmt: skip
        assert all(isinstance(v, Undefined) for v in bad)


def test_p_net_of_a_polynomial_trend_by_hand() -> None:
    """With ``degree`` d the residuals are those of a least-squares polynomial of degree d in
    the rank of time, and each term costs a degree of freedom (t p on N − 2 − d and N* − 2 − d);
    degree 1 is the line of the partial rank correlation."""
    from scipy.stats import rankdata
    from scipy.stats import t as student_t

    rng = np.random.default_rng(12)
    n, d = 200, 3
    t = np.arange(n)
    arc = np.sin(np.pi * t / n)  # (rises and falls)
    x = _ar1(rng, n, 0.6) + 3.0 * arc
    y = 0.3 * x + _ar1(rng, n, 0.6) + 2.0 * arc
    rt = rankdata(t)
    design = np.column_stack([rt**k for k in range(d + 1)])

    def resid(a: np.ndarray) -> np.ndarray:
        ra = rankdata(a)
        return ra - design @ np.linalg.lstsq(design, ra, rcond=None)[0]

    ex, ey = resid(x), resid(y)
    r = float(np.corrcoef(ex, ey)[0, 1])
    n_eff = effective_pairs(ex - ex.mean(), ey - ey.mean())

    def p_t(dof: float) -> float:
        return float(2.0 * student_t.sf(abs(r) * math.sqrt(dof / (1.0 - r * r)), dof))

    rho, p_star = spearman_net_of_time_all(x, y, t, degree=d)
    assert rho == pytest.approx(r, rel=1e-9)
    assert p_star == pytest.approx(max(p_t(n - 2.0 - d), p_t(n_eff - 2.0 - d)), rel=1e-7)
    assert spearman_net_of_time(x, y, t, 3) == rho
    assert spearman_net_of_time_all(x, y, t, 1) == spearman_net_of_time_all(x, y, t)
    for bad in (0, 6, 2.5, True):
        with pytest.raises(ValueError, match="degree must be a whole number in"):
            spearman_net_of_time_all(x, y, t, bad)
    # fewer than d + 3 samples; a series on the trend itself (a monotone one: its ranks are
    # those of time, which any degree fits)
    why = spearman_net_of_time_all(x[:5], y[:5], t[:5], 3)[0]
    assert why.reason == "5 samples: a correlation net of a degree-3 trend in time needs at least 6"
    why = spearman_net_of_time_all(np.exp(t / 50.0), y, t, 2)[0]
    assert isinstance(why, Undefined) and why.reason == (
        "the first series follows a degree-2 trend in time: nothing of it is left net of time"
    )


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, st.integers(1, 60), elements=st.integers(-20, 20).map(float)),
    st.integers(0, 2**31),
    st.integers(1, 3),
    st.booleans(),
)
def test_the_combined_alignment_equals_its_two_parts(x, seed, degree, shuffled_times) -> None:
    """:func:`spearman_with_net_of_time` (each series ranked once) gives exactly what
    :func:`spearman_all` and :func:`spearman_net_of_time_all` give, for steps that run upward
    (ranked without a sort) and for times in any order with ties."""
    rng = np.random.default_rng(seed)
    y = rng.integers(-5, 5, x.size).astype(float)
    t = rng.integers(0, 4, x.size).astype(float) if shuffled_times else np.arange(x.size) * 2.0
    got = spearman_with_net_of_time(x, y, t, degree)
    want = (*spearman_all(x, y), *spearman_net_of_time_all(x, y, t, degree))
    assert len(got) == 6
    for g, w in zip(got, want, strict=True):
        assert g == w or (isinstance(g, Undefined) and g.reason == w.reason)
    if not shuffled_times and x.size > 3:  # (the steps' ranks without a sort are rankdata's)
        from scipy.stats import rankdata

        shifted = spearman_net_of_time_all(x, y, rankdata(t) * 7.0, degree)
        for g, w in zip(shifted, want[4:], strict=True):
            assert g == w or (isinstance(g, Undefined) and g.reason == w.reason)
    with pytest.raises(ValueError, match="times must be of the series' length"):
        spearman_with_net_of_time(np.arange(6.0), np.sin(np.arange(6.0)), np.arange(5))


def test_a_trend_that_rises_and_falls_needs_a_degree_above_1() -> None:
    """Two independent AR(1) series sharing an arc over the flight (up, then down): the line
    leaves the arc in and its p* net of time finds a relation far too often; degree 2 takes it
    out and holds about its level."""
    rng = np.random.default_rng(9)
    n, reps = 200, 200
    t = np.arange(n)
    arc = 3.0 * np.sin(np.pi * t / n) / math.sqrt(1.0 - 0.25)
    hits = {1: 0, 2: 0}
    for _ in range(reps):
        x, y = _ar1(rng, n, 0.5) + arc, _ar1(rng, n, 0.5) + arc
        for d in hits:
            hits[d] += spearman_net_of_time_all(x, y, t, d)[1] < 0.05
    assert hits[1] / reps > 0.3
    assert 0.01 <= hits[2] / reps <= 0.10


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, st.integers(4, 80), elements=st.integers(-50, 50).map(float)),
    st.integers(0, 2**31),
    st.floats(0.0, 0.99),
)
def test_p_net_of_time_is_a_p_symmetric_and_of_the_ranks(
    x: np.ndarray, seed: int, phi: float
) -> None:
    """For any series (ties, autocorrelation): the p* of ρ net of time lies in (0, 1], at least
    the plain t p of the partial correlation on N − 3 degrees of freedom, symmetric in the two
    series, and unchanged by strictly increasing transforms of either series or of time."""
    import math

    from scipy.stats import t as student_t

    rng = np.random.default_rng(seed)
    y = _ar1(rng, x.size, phi)
    t = np.sort(rng.permutation(x.size * 3)[: x.size]).astype(float)
    rho, p_star = spearman_net_of_time_all(x, y, t)
    if isinstance(rho, Undefined):
        assert isinstance(p_star, Undefined)
        return
    assert -1.0 <= rho <= 1.0
    if not isinstance(p_star, Undefined):
        assert 0.0 < p_star <= 1.0
        if abs(rho) < 1.0:
            dof = x.size - 3.0
            tstat = abs(rho) * math.sqrt(dof / ((1.0 - rho) * (1.0 + rho)))
            assert p_star >= float(2.0 * student_t.sf(tstat, dof)) * (1.0 - 1e-12)
    rho2, p2 = spearman_net_of_time_all(y, x, t)
    rho3, p3 = spearman_net_of_time_all(x**3 - 5.0, np.exp(y / 10.0), np.sqrt(t) + 1.0)
    assert rho2 == pytest.approx(rho, abs=1e-12) and rho3 == pytest.approx(rho, abs=1e-12)
    for other in (p2, p3):
        if isinstance(p_star, Undefined):
            assert isinstance(other, Undefined)
        else:
            assert other == pytest.approx(p_star, rel=1e-9, abs=1e-15)


def test_the_signed_stouffer_pool_by_hand() -> None:
    from scipy.stats import norm

    rho, p = [0.4, 0.2, -0.1], [0.01, 0.2, 0.5]
    z = [norm.isf(0.005), norm.isf(0.1), -norm.isf(0.25)]
    want_z = sum(z) / np.sqrt(3)
    got_z, got_p = stouffer_signed(rho, p)
    assert got_z == pytest.approx(want_z, rel=1e-12)
    assert got_p == pytest.approx(2 * norm.sf(abs(want_z)), rel=1e-12)
    # one sign in every test pools to a smaller p than any alone; opposite signs cancel
    assert stouffer_signed([0.3] * 4, [0.1] * 4)[1] < 0.1
    assert stouffer_signed([0.3, -0.3], [0.1, 0.1]) == (0.0, 1.0)
    assert stouffer_signed([0.0, 0.5], [1.0, 1.0]) == (0.0, 1.0)
    assert stouffer_signed([], [])[1].reason == "no trajectory has a defined p* to pool"
    assert stouffer_signed([], [], what="q")[0].reason == "no trajectory has a defined q to pool"
    for bad in (([0.1], [-0.1]), ([0.1], [1.5]), ([np.nan], [0.5]), ([0.1, 0.2], [0.5])):
        with pytest.raises(ValueError):
            stouffer_signed(*bad)
    # a p* that underflowed to 0 (2/Γ(N* + 1) at |ρ| = 1 and N* ≥ 171) is the smallest double
    z, p0 = stouffer_signed([1.0, 1.0], [0.0, 0.0])
    assert z == pytest.approx(2 * norm.isf(np.finfo(np.float64).tiny / 2) / np.sqrt(2))
    assert 0.0 <= p0 < 1e-300


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, st.integers(1, 30), elements=st.floats(-1.0, 1.0)),
    st.floats(1e-12, 1.0),
    st.integers(0, 2**31),
)
def test_the_pooled_p_is_a_p_and_keeps_the_signs_meaning(rho, p0, seed) -> None:
    """A pooled p lies in (0, 1]; flipping every sign flips Z and keeps p; it does not depend
    on the tests' order."""
    p = np.random.default_rng(seed).uniform(p0, 1.0, rho.size)
    z, pp = stouffer_signed(rho, p)
    assert 0.0 < pp <= 1.0
    z2, pp2 = stouffer_signed(-rho, p)
    assert z2 == pytest.approx(-z, abs=1e-9) and pp2 == pytest.approx(pp, rel=1e-9, abs=1e-300)
    order = np.random.default_rng(seed + 1).permutation(rho.size)
    assert stouffer_signed(rho[order], p[order])[1] == pytest.approx(pp, rel=1e-9, abs=1e-300)


def test_q_values_refuse_what_is_not_a_family_of_p_values() -> None:
    assert false_discovery_q([], "bh").size == 0
    # sorted 0.01, 0.03, 0.04, 0.5 → 4p/i = 0.04, 0.06, 0.0533, 0.5 → running minimum from the top
    want = [0.04, 0.16 / 3, 0.16 / 3, 0.5]
    np.testing.assert_allclose(false_discovery_q([0.01, 0.04, 0.03, 0.5]), want, rtol=1e-12)
    with pytest.raises(ValueError, match="method must be one of"):
        false_discovery_q([0.1], "holm")
    for bad in ([0.1, 1.5], [np.nan], [[0.1]]):
        with pytest.raises(ValueError, match="1-D array of p-values in"):
            false_discovery_q(bad)


@pytest.mark.parametrize("n", [5, 9, 10, 37, 200, 1001])
def test_effective_pairs_is_bartletts_sum_written_out(n: int) -> None:
    """The FFT autocorrelation inside N* against the formula's sums, lag by lag."""
    rng = np.random.default_rng(n)
    x, y = _ar1(rng, n, 0.8), _ar1(rng, n, 0.6)

    def r(a: np.ndarray, j: int) -> float:
        c = a - a.mean()
        return float(np.sum(c[: n - j] * c[j:]) / np.sum(c * c))

    shared = sum((n - j) / n * r(x, j) * r(y, j) for j in range(1, n // 5 + 1))
    want = min(float(n), n / (1.0 + 2.0 * shared))
    assert effective_pairs(x, y) == pytest.approx(want, rel=1e-10)


def test_residuals_that_match_to_rounding_are_a_perfect_match() -> None:
    """Residuals that match but whose correlation rounds to 0.9999999999999998 are |ρ net of
    time| = 1, with the chance of a perfect ordering (1/12 for 5 samples less the line), not
    the t p of a ρ just below 1 (it gave 1.9e-8)."""
    t = np.arange(5)
    x = np.array([0.0, 3.0, 2.0, 1.0, 4.0])
    y = np.array([1.0, 4.0, 2.0, 0.0, 3.0])
    for a, b, sign in ((x, y, 1.0), (np.array([1.0, 0.0, 2.0, 4.0, 3.0]), y, -1.0)):
        rho, p_star = spearman_net_of_time_all(a, b, t)
        assert rho == sign
        assert p_star >= 2.0 / math.gamma(5.0)
        assert spearman_with_net_of_time(a, b, t)[4:] == (rho, p_star)


def test_times_that_fit_no_trend_of_the_degree_or_hold_nan() -> None:
    """Times of fewer than d + 1 distinct values fit no degree-d trend: ρ net of time is
    undefined with why (equal times divided by zero or gave a ρ of −1, and too few distinct
    ones took out directions that are no trend's); d + 1 distinct times are fitted as
    least squares fits them; a NaN time is refused (it gave a ρ of −1), as is a time series
    of another length."""
    from scipy.stats import rankdata

    rng = np.random.default_rng(3)
    x, y = rng.standard_normal(12), rng.standard_normal(12)
    for t, d in ((np.zeros(12), 1), (np.zeros(12), 2), (np.repeat([0.0, 1.0, 2.0], 4), 3)):
        k = np.unique(t).size
        for v in spearman_net_of_time_all(x, y, t, d):
            assert isinstance(v, Undefined) and v.reason == (
                f"the times take {k} distinct values; a correlation net of a degree-{d} trend "
                f"in time needs at least {d + 1}"
            )
    t = np.repeat([0.0, 1.0, 2.0, 3.0], 3)  # (4 distinct times: a cubic fits them exactly)
    rt = rankdata(t)
    design = np.column_stack([rt**k for k in range(4)])

    def resid(a: np.ndarray) -> np.ndarray:
        ra = rankdata(a)
        return ra - design @ np.linalg.lstsq(design, ra, rcond=None)[0]

    want = float(np.corrcoef(resid(x), resid(y))[0, 1])
    assert spearman_net_of_time_all(x, y, t, 3)[0] == pytest.approx(want, rel=1e-9)
    t = np.arange(12.0)
    t[4] = np.nan
    for d in (1, 2):
        with pytest.raises(ValueError, match="the times must not hold NaN"):
            spearman_net_of_time_all(x, y, t, d)
    with pytest.raises(ValueError, match="times must be of the series' length"):
        spearman_net_of_time_all(x[:3], y[:3], np.arange(4), 1)


def test_a_long_series_one_swap_off_the_trend_is_not_monotone() -> None:
    """A series of 10⁵ steps monotone but for one swapped pair keeps a residual (‖e‖²/‖r‖²
    2.4e-14) far above rounding (about 1e-28): ρ net of time is defined, not "monotone in
    time"; the monotone series itself, with 1e-9 noise, still is, at every degree."""
    rng = np.random.default_rng(5)
    n = 100_000
    t = np.arange(n)
    y = rng.standard_normal(n)
    swapped = np.arange(n, dtype=np.float64)
    swapped[[500, 501]] = swapped[[501, 500]]
    for d in (1, 3):
        rho, p_star = spearman_net_of_time_all(swapped, y, t, d)
        assert isinstance(rho, float) and abs(rho) < 0.05 and isinstance(p_star, float)
        assert spearman_net_of_time_all(swapped, swapped, t, d)[0] == 1.0
        why = spearman_net_of_time_all(t + 1e-9 * rng.standard_normal(n), y, t, d)[0]
        assert isinstance(why, Undefined) and "nothing of it is left net of time" in why.reason


def test_pc1_ratio_is_of_the_gates_pearson_matrix_mac_of_their_ranks() -> None:
    """SPEC §8: MAC and DI on the Spearman matrix, the PC1 ratio on the gates' correlation
    matrix, read as the Pearson one (the variance share of the standardized gates' first
    principal component). Gates a and b have the same ranks (ρ = 1) but b has an outlier."""
    g = np.array(
        [[0.1, 0.1, 0.3], [0.2, 0.2, 0.1], [0.3, 0.3, 0.5], [0.4, 0.4, 0.2], [0.5, 0.9, 0.4]]
    )
    s = correlation_structure(g, ("a", "b", "c"))
    # ranks of c: 3, 1, 5, 2, 4; against 1 … 5: Σd² = 4 + 1 + 4 + 4 + 1 = 14,
    # ρ = 1 − 6 · 14 / (5 · 24) = 0.3; MAC = (1 + 0.3 + 0.3) / 3, DI = 1 − MAC
    np.testing.assert_allclose(s.spearman, [[1, 1, 0.3], [1, 1, 0.3], [0.3, 0.3, 1]], atol=1e-12)
    assert s.mac == pytest.approx(1.6 / 3, abs=1e-12) and s.di == pytest.approx(1 - 1.6 / 3)
    # the first principal component of the standardized gates, by SVD (not by eigvalsh)
    z = (g - g.mean(axis=0)) / g.std(axis=0)
    sv = np.linalg.svd(z, compute_uv=False)
    assert s.pc1_ratio == pytest.approx(sv[0] ** 2 / np.sum(sv**2), rel=1e-12)
    # of the Spearman matrix it would be (3 + √(1 + 8 · 0.3²)) / 2 / 3 = 0.7186, not 0.7026
    assert abs(s.pc1_ratio - (3 + math.sqrt(1.72)) / 6) > 0.01


def test_the_residualized_structure_is_of_the_gates_less_their_first_component() -> None:
    """SPEC §8: the Spearman matrix, MAC and DI again on the standardized gates with their
    first principal component removed, computed here by SVD (the rank-1 term of the largest
    singular value) and SciPy's Spearman."""
    rng = np.random.default_rng(11)
    common = rng.normal(size=(60, 1))
    g = 1.0 / (1.0 + np.exp(-(rng.normal(size=(60, 4)) + common * [1.0, 0.8, 0.6, 1.2])))
    s = correlation_structure(g, tuple("abcd"))
    z = (g - g.mean(axis=0)) / g.std(axis=0)
    u, sv, vt = np.linalg.svd(z, full_matrices=False)
    res = z - sv[0] * np.outer(u[:, 0], vt[0])
    want = spearmanr(res).statistic
    np.testing.assert_allclose(s.residual_spearman, want, atol=1e-12)
    off = np.abs(want[np.triu_indices(4, k=1)])
    assert s.residual_mac == pytest.approx(off.mean(), abs=1e-12)
    assert s.residual_di == pytest.approx(1.0 - off.mean(), abs=1e-12)
    assert s.residual_di > s.di  # (the common mode coupled them)


def test_the_cv_of_a_negative_mean_is_of_its_size() -> None:
    """CV = std / |mean| × 100 %: an uplift averaging −40 % with std 20 % has CV 50 %, not
    −50 % (SPEC's std/mean read on a mean below the 0.5 baseline)."""
    row = band_stats(np.array([[-20.0], [-60.0]]), ["k"])["k"]
    assert row["mean"] == -40.0 and row["std"] == 20.0 and row["cv_pct"] == 50.0


@settings(max_examples=40, deadline=None)
@given(
    arrays(
        np.float64,
        st.tuples(st.integers(4, 30), st.integers(3, 5)),
        elements=st.integers(1, 99).map(lambda v: v / 100.0),
    ),
    st.lists(st.floats(0.5, 3.0), min_size=5, max_size=5),
)
def test_the_rank_statistics_ignore_a_monotone_rescaling_of_each_gate(g, powers) -> None:
    """The Spearman matrix, MAC, DI and CAIR (above the gate's own median) depend on each
    gate's ordering only: a strictly increasing map of each gate (a power, then a shift)
    leaves them as they are; the PC1 ratio, of the Pearson matrix, need not."""
    k = g.shape[1]
    h = g ** np.array(powers[:k]) + np.arange(k)
    names = tuple(f"g{i}" for i in range(k))
    a, b = correlation_structure(g, names), correlation_structure(h, names)
    np.testing.assert_allclose(a.spearman, b.spearman, atol=1e-12, equal_nan=True)
    np.testing.assert_array_equal(a.cair, b.cair)
    if isinstance(a.mac, Undefined):
        assert isinstance(b.mac, Undefined)
    else:
        assert a.mac == pytest.approx(b.mac, abs=1e-12) and a.di == pytest.approx(b.di, abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(
    arrays(
        np.float64,
        st.tuples(st.integers(2, 25), st.integers(1, 4)),
        elements=st.floats(-1.0, 1.0, allow_subnormal=False),
    ),
    st.integers(1, 5),
)
def test_the_change_of_the_norm_is_at_most_the_norm_of_the_change(o, n) -> None:
    """|‖o_t‖ − ‖o_{t−n}‖| ≤ ‖o_t − o_{t−n}‖ (the reverse triangle inequality): the series form
    of the one-second delta never exceeds the vector form, and equals it for a 1-D group."""
    vec, ser = delta_magnitude(o, n), delta_magnitude(o, n, of="series")
    assert vec.shape == ser.shape == (max(0, o.shape[0] - n),)
    assert np.all(ser <= vec + 1e-12)
    if o.shape[1] == 1:
        np.testing.assert_allclose(ser, vec, atol=1e-15)


@settings(max_examples=50, deadline=None)
@given(
    arrays(np.float64, st.tuples(st.integers(1, 30), st.integers(1, 9)), elements=st.floats(0, 1)),
    st.floats(1e-9, 1e-2),
)
def test_shares_sum_to_one_less_the_epsilons_part_and_keep_the_gates_proportions(
    g: np.ndarray, eps: float
) -> None:
    """Σ_k p_t,k = Σg / (Σg + ε) = 1 − ε / (Σg + ε): one but for ε's part (exactly 0 for a row
    of zero gates), and p_t,k / p_t,j = g_t,k / g_t,j (the share of a gate is its part of the
    step's sum)."""
    p = shares(g, eps)
    total = g.sum(axis=1)
    np.testing.assert_allclose(p.sum(axis=1), 1.0 - eps / (total + eps), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(p * (total + eps)[:, None], g, rtol=1e-12, atol=1e-15)


@settings(max_examples=50, deadline=None)
@given(st.integers(3, 60), st.integers(0, 2**31))
def test_spearman_is_symmetric_and_a_decreasing_map_flips_only_its_sign(n: int, seed: int) -> None:
    """ρ(x, y) = ρ(y, x) with the same p, N* and p*; a strictly decreasing map of one series
    reverses its ranks, so ρ changes sign and p, N* and p* stay (the test is two-sided, the
    autocorrelation of reversed ranks is that of the ranks)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=n).cumsum()
    y = 0.5 * x + rng.normal(size=n)
    rho, p, n_eff, p_eff = spearman_all(x, y)
    swapped = spearman_all(y, x)
    assert swapped[0] == pytest.approx(rho, abs=1e-12) and swapped[1] == pytest.approx(p, rel=1e-9)
    assert swapped[2] == pytest.approx(n_eff, rel=1e-9)
    flipped = spearman_all(-(x**3) - 2.0, y)
    assert flipped[0] == pytest.approx(-rho, abs=1e-12)
    assert flipped[1] == pytest.approx(p, rel=1e-9, abs=1e-300)
    assert flipped[2] == pytest.approx(n_eff, rel=1e-9)
    if isinstance(p_eff, Undefined):
        assert isinstance(flipped[3], Undefined) and isinstance(swapped[3], Undefined)
    else:
        assert flipped[3] == pytest.approx(p_eff, rel=1e-9, abs=1e-300)
        assert swapped[3] == pytest.approx(p_eff, rel=1e-9, abs=1e-300)


def test_tied_gates_give_the_same_residualized_structure_in_any_order() -> None:
    """Three gates equal on every step and a fourth that ties with them on all but two: their
    residuals are equal up to the eigenvector's rounding, and ranking that noise made the
    residualized MAC 0.81 in some orders of the gates and 1.0 in others (found by the
    property below)."""
    import itertools

    g = np.full((13, 4), 0.25)
    g[0, :3] = 0.5
    g[11, 3] = 0.5
    macs = set()
    for order in itertools.permutations(range(4)):
        s = correlation_structure(g[:, order], tuple(f"g{i}" for i in order))
        macs.add(round(float(s.residual_mac), 12))
    assert macs == {1.0}


@settings(max_examples=40, deadline=None)
@given(
    arrays(
        np.float64, st.tuples(st.integers(4, 40), st.integers(3, 6)), elements=st.floats(0.01, 0.99)
    ),
    st.randoms(use_true_random=False),
)
def test_the_residualized_structure_lies_in_range_and_ignores_the_gates_order(g, rnd) -> None:
    """The residualized MAC and DI lie in [0, 1] and sum to one, as the raw ones do; CAIR is
    symmetric; and listing the gates in another order permutes the matrices and leaves MAC, DI,
    the PC1 ratio and the residualized MAC and DI as they are."""
    k = g.shape[1]
    names = tuple(f"g{i}" for i in range(k))
    s = correlation_structure(g, names)
    ok = ~np.isnan(s.cair)
    assert np.array_equal(ok, ok.T) and np.allclose(s.cair[ok], s.cair.T[ok])
    if isinstance(s.residual_di, float):
        assert 0.0 <= s.residual_mac <= 1.0 and 0.0 <= s.residual_di <= 1.0
        assert s.residual_mac + s.residual_di == pytest.approx(1.0)
    order = list(range(k))
    rnd.shuffle(order)
    t = correlation_structure(g[:, order], tuple(names[i] for i in order))
    np.testing.assert_allclose(t.spearman, s.spearman[np.ix_(order, order)], atol=1e-12)
    np.testing.assert_array_equal(t.cair, s.cair[np.ix_(order, order)])
    for key in ("mac", "di", "pc1_ratio", "residual_mac", "residual_di"):
        a, b = getattr(s, key), getattr(t, key)
        if isinstance(a, Undefined):
            assert isinstance(b, Undefined), key
        else:
            assert b == pytest.approx(a, abs=1e-9), key


@settings(max_examples=40, deadline=None)
@given(
    st.integers(20, 60),
    st.integers(0, 2**31),
    st.sampled_from([0.25, 2.0, 8.0]),
    st.sampled_from([-3.0, 0.0, 0.5]),
    st.booleans(),
)
def test_the_alignment_ignores_the_observations_units(n, seed, scale, shift, flip) -> None:
    """x → a·x + b (an observation in other units, a 1-D group) changes neither the DTW of the
    z-normalized series nor ρ and p of the raw alignment for a > 0; a < 0 flips ρ's sign only.
    The one-second delta |x_t − x_{t−n}| is the same series times |a|: its DTW and ρ stay."""
    rng = np.random.default_rng(seed)
    share = 0.1 + 0.01 * rng.normal(size=n).cumsum()
    obs = rng.normal(size=(n, 1)).cumsum(axis=0)
    a = -scale if flip else scale
    got = {}
    for key, o in (("first", obs), ("moved", a * obs + shift)):
        for mode in ("raw", "delta"):
            ps = pair_series(share, o, mode=mode, lag=3, category="distance")
            assert ps.undefined is None
            rho, p = spearman(ps.priority, ps.observation)
            d = dtw(znorm(ps.priority), znorm(ps.observation))
            got[key, mode] = (rho, p, d.distance, d.path_length)
    for mode in ("raw", "delta"):
        rho, p, dist, length = got["first", mode]
        rho2, p2, dist2, length2 = got["moved", mode]
        sign = -1.0 if flip and mode == "raw" else 1.0
        assert rho2 == pytest.approx(sign * rho, abs=1e-12) and p2 == pytest.approx(p, rel=1e-9)
        if sign > 0:
            assert dist2 == pytest.approx(dist, rel=1e-9) and length2 == length
