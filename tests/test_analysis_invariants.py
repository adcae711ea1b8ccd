"""Invariants of the analysis protocol that hold by its definitions (docs/analysis.md), checked
as properties: of the trajectories' order, of the groups' order, of the steps' order where a
statistic pools them, and of the transforms each statistic's definition ignores."""

from __future__ import annotations

import dataclasses
import json
import math
import random

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from gatetrace.analysis import AnalysisConfig, Undefined, analyze_traces
from gatetrace.analysis.alignment import spearman_all
from gatetrace.analysis.correlation import correlation_structure
from gatetrace.analysis.dtw import dtw
from gatetrace.analysis.stats import band_stats, shares
from gatetrace.groups import GroupSpec
from gatetrace.trace.synthetic import synthetic_traces

fast = settings(max_examples=6, deadline=None, derandomize=True)


def _same(a, b, where: str = "") -> None:
    """Two result trees equal: texts, counts and reasons exactly, numbers to rounding."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), where
        for k in a:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and not isinstance(b, bool):
        assert isinstance(b, float), (where, a, b)
        assert b == pytest.approx(a, rel=1e-9, abs=1e-12) or (math.isnan(a) and math.isnan(b)), (
            where,
            a,
            b,
        )
    else:
        assert a == b, (where, a, b)


def _reordered(tr, perm: list[int]):
    """``tr`` with its trajectories in the order ``perm`` (old ids), renumbered 0, 1, …: new
    trajectory j is old trajectory ``perm[j]``, so the rows stay sorted by trajectory."""
    sl = tr.slices()
    order = np.concatenate([np.arange(sl[t].start, sl[t].stop) for t in perm])
    ids = np.concatenate([np.full(sl[t].stop - sl[t].start, j) for j, t in enumerate(perm)])

    def take(v):
        if isinstance(v, np.ndarray):
            return v[order]
        return {k: x[order] for k, x in v.items()} if isinstance(v, dict) else v

    out = dataclasses.replace(
        tr, **{f.name: take(getattr(tr, f.name)) for f in dataclasses.fields(tr)}
    )
    return dataclasses.replace(out, trajectory=ids.astype(tr.trajectory.dtype))


def _regrouped(tr, order: list[int]):
    """``tr`` with its observation groups listed (and laid out) in ``order``: the observation
    blocks, gates and shares move with their groups."""
    groups = tr.meta.groups
    spec = GroupSpec.from_sizes([groups.names[i] for i in order], [groups.sizes[i] for i in order])
    cols = np.concatenate([np.arange(g.start, g.stop) for g in (groups.groups[i] for i in order)])
    meta = dataclasses.replace(tr.meta, groups=spec)
    kw = {"obs": tr.obs[:, cols], "gates": tr.gates[:, order], "shares": tr.shares[:, order]}
    if tr.obs_true is not None:
        kw["obs_true"] = tr.obs_true[:, cols]
    return dataclasses.replace(tr, meta=meta, **kw)


def _without_meta(res) -> dict:
    d = res.to_dict()
    d.pop("meta")
    return d


traces_args = st.tuples(st.lists(st.integers(8, 40), min_size=2, max_size=4), st.integers(0, 2**16))


@fast
@given(traces_args, st.randoms(use_true_random=False))
def test_results_follow_their_trajectory_whatever_the_order_in_the_file(args, rnd) -> None:
    """Listing the trajectories in another order (renumbered so the rows stay sorted) moves
    every per-trajectory result with its trajectory and leaves the pooled ones (band and
    correlation statistics over all steps, Table 3, the delta change, the q-values of the
    one family) as they are."""
    lengths, seed = args
    tr = synthetic_traces(len(lengths), lengths, seed=seed, lags={"wind": 2, "distance": 0})
    perm = list(range(len(lengths)))
    rnd.shuffle(perm)
    cfg = AnalysisConfig(example_trajectory=0)
    a = analyze_traces(tr, cfg)
    b = analyze_traces(_reordered(tr, perm), AnalysisConfig(example_trajectory=perm.index(0)))
    da, db = _without_meta(a), _without_meta(b)
    # per trajectory: new j is old perm[j]
    old = {(r["trajectory"], r["category"], r["mode"]): r for r in da.pop("alignment")}
    for r in db.pop("alignment"):
        want = dict(old[(perm[r["trajectory"]], r["category"], r["mode"])])
        want["trajectory"] = r["trajectory"]
        _same(want, r, "alignment")
    pa, pb = da["correlation"].pop("per_trajectory"), db["correlation"].pop("per_trajectory")
    for j, t in enumerate(perm):
        _same(pa[str(t)], pb[str(j)], f"correlation.per_trajectory.{j}")
    _same(da, db)
    for k, v in a.examples.items():
        np.testing.assert_array_equal(v, b.examples[k] if k != "trajectory" else [0])


@fast
@given(traces_args, st.randoms(use_true_random=False))
def test_results_follow_their_group_whatever_the_order_of_the_groups(args, rnd) -> None:
    """Listing the observation groups in another order (their observation blocks, gates and
    shares with them) permutes every per-group result and the correlation matrices, and
    leaves each group's numbers and the pooled MAC, DI and PC1 ratio as they are."""
    lengths, seed = args
    tr = synthetic_traces(len(lengths), lengths, seed=seed, lags={"wind": 2, "distance": 0})
    k = len(tr.meta.groups)
    order = list(range(k))
    rnd.shuffle(order)
    a, b = analyze_traces(tr), analyze_traces(_regrouped(tr, order))
    da, db = a.to_dict(), b.to_dict()
    names = tr.meta.groups.names
    for sect in ("share_stats_pct", "uplift_stats_pct", "delta_change"):
        assert list(db[sect]) == [names[i] for i in order]
        _same(da[sect], {c: db[sect][c] for c in names}, sect)
    for mode in da["summary"]:
        _same(da["summary"][mode], {c: db["summary"][mode][c] for c in names}, mode)
    rows = {(r["trajectory"], r["category"], r["mode"]): r for r in db["alignment"]}
    assert len(rows) == len(da["alignment"])
    for r in da["alignment"]:
        _same(r, rows[(r["trajectory"], r["category"], r["mode"])], "alignment")
    ca, cb = da["correlation"], db["correlation"]
    inv = np.argsort(order)  # old index i sits at inv[i] in the new order
    for key in ("spearman", "cair", "residual_spearman"):
        m = np.array(cb[key], dtype=np.float64)[np.ix_(inv, inv)]
        want = np.array(ca[key], dtype=np.float64)
        np.testing.assert_allclose(m, want, atol=1e-9, equal_nan=True, err_msg=key)
    for key in ("mac", "di", "pc1_ratio", "residual_mac", "residual_di"):
        _same(ca[key], cb[key], key)
    _same(ca["per_trajectory"], cb["per_trajectory"], "per_trajectory")
    for key, v in a.examples.items():
        np.testing.assert_array_equal(v, b.examples[key])


def _with_gates(tr, gates: np.ndarray):
    """``tr`` with these gates and their shares g / (Σg + 1e-6), in float32 as a trace holds."""
    g = np.asarray(gates, dtype=np.float32)
    s = g.astype(np.float64) / (g.astype(np.float64).sum(axis=1, keepdims=True) + 1e-6)
    return dataclasses.replace(tr, gates=g, shares=s.astype(np.float32))


def _non_finite(tree) -> list[float]:
    """The NaN and infinite numbers of a result tree (dicts, lists; a matrix's undefined
    entries are None)."""
    if isinstance(tree, dict):
        return [v for x in tree.values() for v in _non_finite(x)]
    if isinstance(tree, (list, tuple)):
        return [v for x in tree for v in _non_finite(x)]
    if isinstance(tree, float) and not math.isfinite(tree):
        return [tree]
    return []


def _undefined_reasons(tree) -> list[str]:
    if isinstance(tree, dict):
        if set(tree) == {"undefined"}:
            return [tree["undefined"]]
        return [r for v in tree.values() for r in _undefined_reasons(v)]
    if isinstance(tree, list):
        return [r for v in tree for r in _undefined_reasons(v)]
    return []


@fast
@given(
    st.lists(st.integers(1, 30), min_size=1, max_size=3),
    st.integers(1, 12),
    st.integers(0, 2**16),
    st.sets(st.integers(0, 6), max_size=7),
    st.booleans(),
)
def test_the_delta_lag_is_a_second_and_nothing_undefined_is_a_nan(
    lengths, sps, seed, flat, flat_obs
) -> None:
    """The one-second delta pairs step t with step t − n, n the trace's steps per second: every
    delta row has T − n samples (none for T ≤ n) and the results record n. Gates (or an
    observation) held constant, trajectories too short for a delta or for a correlation: each
    statistic they leave undefined is {"undefined": reason} with a reason, never a NaN or an
    infinity in the JSON."""
    tr = synthetic_traces(len(lengths), lengths, seed=seed, steps_per_second=sps)
    g = tr.gates.copy()
    for k in flat:
        g[:, k] = 0.5
    tr = _with_gates(tr, g)
    if flat_obs:
        obs = tr.obs.copy()
        obs[:, tr.meta.groups["wind"].slice] = 0.25
        tr = dataclasses.replace(tr, obs=obs)
    res = analyze_traces(tr)
    assert res.meta["delta_lag_steps"] == sps
    steps = {t: s.stop - s.start for t, s in tr.slices().items()}
    for r in res.alignment:
        want = steps[r["trajectory"]] - (sps if r["mode"] == "delta" else 0)
        assert r["n"] == max(0, want), r
        if r["mode"] == "delta" and steps[r["trajectory"]] <= sps + 2:
            assert f"(n = {sps})" in r["undefined"]
        elif r["n"] >= 3 and (r["category"] == "penalty" or (flat_obs and r["category"] == "wind")):
            assert f"of {r['category']!r} is constant" in r["undefined"], r
    tree = [getattr(res, f.name) for f in dataclasses.fields(res) if f.name != "examples"]
    assert not _non_finite(tree)  # (before the JSON form, which writes any NaN as undefined)
    data = res.to_dict()
    json.dumps(data, allow_nan=False)  # (a NaN or an infinity anywhere is a ValueError)
    assert all(isinstance(r, str) and r for r in _undefined_reasons(data))


finite_columns = arrays(
    np.float64,
    st.tuples(st.integers(1, 30), st.integers(1, 4)),
    elements=st.floats(-1e6, 1e6, allow_subnormal=False),
)


#: Columns of a value and its next few floats (a gate saturated but for its last bits; not of
#: 0, whose next floats are subnormal).
near_constant = st.tuples(
    st.integers(1, 10_000).map(lambda i: i / 10.0)
    | st.integers(-10_000, -1).map(lambda i: i / 10.0),
    arrays(np.int64, st.tuples(st.integers(2, 30), st.integers(1, 3)), elements=st.integers(0, 2)),
).map(lambda t: t[0] + t[1] * np.spacing(t[0]))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    st.one_of(finite_columns, near_constant),
    st.sampled_from([-3.0, -0.5, 0.25, 2.0, 1e3]),
    st.randoms(use_true_random=False),
)
@example(np.array([[202.2], [202.20000000000002], [202.2]]), 2.0, random.Random(0))
def test_band_statistics_lie_in_their_range_and_cv_ignores_the_scale(x, c, rnd) -> None:
    """Each column's mean lies in [min, max], its std is ≥ 0 and its range is max − min; the
    statistics pool the steps, so their order does not matter; and scaling a column by c ≠ 0
    scales its mean by c and its std by |c| and leaves its CV (std / |mean|) as it is. (The
    rounding of the sum put the mean of 202.2, 202.20000000000002, 202.2 at
    202.19999999999996, below its minimum.)"""
    names = tuple(f"k{i}" for i in range(x.shape[1]))
    s = band_stats(x, names)
    order = list(range(x.shape[0]))
    rnd.shuffle(order)
    _same(s, band_stats(x[order], names))
    scaled = band_stats(c * x, names)
    for name in names:
        row, big = s[name], scaled[name]
        assert row["min"] <= row["mean"] <= row["max"], row
        assert row["std"] >= 0.0 and row["range"] == row["max"] - row["min"]
        assert big["mean"] == pytest.approx(c * row["mean"], rel=1e-9, abs=1e-9)
        assert big["std"] == pytest.approx(abs(c) * row["std"], rel=1e-9, abs=1e-9)
        if isinstance(row["cv_pct"], Undefined):
            assert isinstance(big["cv_pct"], Undefined)
        elif abs(row["mean"]) > 1e-6 * (abs(row["min"]) + abs(row["max"])):
            assert big["cv_pct"] == pytest.approx(row["cv_pct"], rel=1e-6)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    arrays(np.float64, st.tuples(st.integers(1, 20), st.integers(1, 8)), elements=st.floats(0, 1)),
    arrays(np.float64, 20, elements=st.floats(0.01, 100.0)),
)
def test_shares_lie_in_0_1_and_ignore_a_steps_scale_with_its_epsilon(g, c) -> None:
    """p = g / (Σg + ε) lies in [0, 1]; scaling the gates of a step and ε by one c > 0 leaves
    its shares (ε fixed, they are not quite: it weighs less against larger gates)."""
    c = c[: g.shape[0], None]
    p = shares(g)
    assert np.all((p >= 0.0) & (p <= 1.0))
    np.testing.assert_allclose(shares(c * g, 1e-8 * c), p, rtol=1e-12, atol=1e-15)


step_gates = arrays(
    np.float64,
    st.tuples(st.integers(3, 30), st.integers(2, 5)),
    elements=st.integers(0, 8).map(lambda v: v / 8.0),
)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(step_gates, st.randoms(use_true_random=False))
def test_the_correlation_structure_pools_the_steps_in_any_order(g, rnd) -> None:
    """Every statistic of the correlation structure is over the steps pooled, so taking the
    steps in another order changes none of them; the Spearman matrix has 1 on its diagonal
    (NaN on the row and column of a constant gate), and so has the residualized one where
    it is defined."""
    names = tuple(f"g{i}" for i in range(g.shape[1]))
    s = correlation_structure(g, names)
    order = list(range(g.shape[0]))
    rnd.shuffle(order)
    t = correlation_structure(g[order], names)
    for key in ("spearman", "cair", "residual_spearman"):
        np.testing.assert_allclose(
            getattr(t, key), getattr(s, key), atol=1e-9, equal_nan=True, err_msg=key
        )
    for key in ("mac", "di", "pc1_ratio", "residual_mac", "residual_di"):
        a, b = getattr(s, key), getattr(t, key)
        if isinstance(a, Undefined):
            assert b == a, key
        else:
            assert b == pytest.approx(a, abs=1e-9), key
    const = np.ptp(g, axis=0) == 0.0
    d = np.diag(s.spearman)
    assert np.all(d[~const] == 1.0) and np.all(np.isnan(d[const]))
    assert np.all(np.isnan(s.spearman[const, :])) and np.all(np.isnan(s.spearman[:, const]))
    if isinstance(s.residual_mac, float):
        assert np.all(np.diag(s.residual_spearman) == 1.0)


tied_series = arrays(np.float64, st.integers(3, 40), elements=st.integers(-5, 5).map(float))


@settings(max_examples=80, deadline=None, derandomize=True)
@given(tied_series, st.integers(0, 2**31), st.sampled_from(["x", "y"]))
def test_spearman_ignores_an_increasing_map_of_either_series(x, seed, which) -> None:
    """ρ depends on the ranks only: a strictly increasing map of either series (ties kept)
    leaves ρ, p, N* and p*; ρ(x, −y) = −ρ(x, y) with the same p; ρ lies in [−1, 1] and p in
    [0, 1]."""
    y = np.round(np.random.default_rng(seed).normal(size=x.size) * 2.0)
    base = spearman_all(x, y)
    if isinstance(base[0], Undefined):
        assert np.ptp(x) == 0 or np.ptp(y) == 0
        return
    rho, p, n_eff, p_eff = base
    assert -1.0 <= rho <= 1.0 and 0.0 <= p <= 1.0 and 0.0 < n_eff <= x.size

    def up(v):
        return np.exp(v / 3.0) + v**3

    moved = spearman_all(up(x), y) if which == "x" else spearman_all(x, up(y))
    negated = spearman_all(x, -y)
    assert moved[0] == pytest.approx(rho, abs=1e-12) and moved[1] == pytest.approx(p, rel=1e-9)
    assert moved[2] == pytest.approx(n_eff, rel=1e-9)
    assert negated[0] == pytest.approx(-rho, abs=1e-12)
    assert negated[1] == pytest.approx(p, rel=1e-9, abs=1e-300)
    for other in (moved, negated):
        if isinstance(p_eff, Undefined):
            assert isinstance(other[3], Undefined)
        else:
            assert other[3] == pytest.approx(p_eff, rel=1e-9, abs=1e-300)


int_series = arrays(np.float64, st.integers(1, 25), elements=st.integers(-50, 50).map(float))


@settings(max_examples=80, deadline=None, derandomize=True)
@given(
    int_series,
    int_series,
    st.sampled_from(["abs", "sq"]),
    st.integers(-1000, 1000),
    st.integers(-3, 3),
    st.integers(0, 5),
    st.booleans(),
)
def test_dtw_ignores_one_shift_of_both_and_scales_with_them(
    a, b, cost, shift, power, extra, windowed
) -> None:
    """The local cost is of a − b, so adding one constant to both series changes neither the
    distance nor the path; scaling both by s > 0 scales the distance by s (|·|, and √ of the
    mean square); and reversing both leaves the cheapest total cost (the path reversed is a
    path of the reversed series), without a window or on equal lengths: the band |i − j| ≤ r
    starts at (0, 0), so reversed series of unequal lengths get another band. Whole numbers
    and powers of two: no rounding in the way."""
    window = abs(a.size - b.size) + extra if windowed else None
    res = dtw(a, b, cost=cost, window=window)
    moved = dtw(a + shift, b + shift, cost=cost, window=window)
    assert moved.distance == res.distance and moved.total_cost == res.total_cost
    np.testing.assert_array_equal(moved.path, res.path)
    s = 2.0**power
    scaled = dtw(s * a, s * b, cost=cost, window=window)
    assert scaled.distance == s * res.distance
    np.testing.assert_array_equal(scaled.path, res.path)
    if window is None or a.size == b.size:
        back = dtw(a[::-1].copy(), b[::-1].copy(), cost=cost, window=window)
        assert back.total_cost == res.total_cost


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    step_gates,
    st.lists(st.sampled_from([-4.0, -1.0, -0.5, 0.25, 2.0]), min_size=5, max_size=5),
    st.lists(st.integers(-3, 3), min_size=5, max_size=5),
)
def test_the_structures_summaries_ignore_an_affine_map_of_each_gate(g, scales, shifts) -> None:
    """g_k → a_k g_k + b_k with a_k ≠ 0: a decreasing map (a_k < 0) flips the signs of gate k's
    correlations and the MAC takes their size only; the PC1 ratio is of the Pearson matrix,
    which the map changes to D C D (D = diag(sign a_k)), of the same eigenvalues; and the
    residuals of the mapped gates are D times the residuals. So MAC, DI, the PC1 ratio and
    the residualized MAC and DI stay as they are."""
    k = g.shape[1]
    names = tuple(f"g{i}" for i in range(k))
    h = g * np.array(scales[:k]) + np.array(shifts[:k], dtype=np.float64)
    a, b = correlation_structure(g, names), correlation_structure(h, names)
    d = np.sign(np.array(scales[:k]))
    np.testing.assert_allclose(b.spearman, a.spearman * np.outer(d, d), atol=1e-12)
    for key in ("mac", "di", "pc1_ratio", "residual_mac", "residual_di"):
        x, y = getattr(a, key), getattr(b, key)
        if isinstance(x, Undefined):
            assert isinstance(y, Undefined), key
        else:
            assert y == pytest.approx(x, abs=1e-9), key
