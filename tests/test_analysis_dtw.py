"""DTW against dtaidistance and dtw-python, and its invariants."""

from __future__ import annotations

import dtw as dtwpy
import numpy as np
import pytest
from dtaidistance import dtw as dtai
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from gatetrace.analysis.dtw import dtw, dtw_batch, dtw_distance, local_cost_matrix
from gatetrace.errors import GatetraceError

SIZES = [(1, 1), (2, 7), (8, 8), (31, 25), (60, 60), (97, 120)]


@pytest.mark.parametrize(("n", "m"), SIZES)
def test_abs_cost_equals_dtw_python_symmetric1(n: int, m: int) -> None:
    rng = np.random.default_rng(n * 1000 + m)
    a, b = rng.normal(size=n), rng.normal(size=m)
    ref = dtwpy.dtw(a, b, step_pattern=dtwpy.symmetric1)  # distance = Σ |a_i − b_j| on the path
    res = dtw(a, b, normalize=False)
    assert res.distance == pytest.approx(ref.distance, rel=1e-12)
    np.testing.assert_array_equal(res.path[:, 0], ref.index1)
    np.testing.assert_array_equal(res.path[:, 1], ref.index2)
    # path-length normalization: total cost / number of matched pairs
    assert dtw(a, b).distance == pytest.approx(ref.distance / len(ref.index1), rel=1e-12)
    assert dtw_distance(a, b) == pytest.approx(ref.distance / len(ref.index1), rel=1e-12)


@pytest.mark.parametrize(("n", "m"), SIZES)
def test_sq_cost_equals_dtaidistance(n: int, m: int) -> None:
    rng = np.random.default_rng(7 + n * 31 + m)
    a, b = rng.normal(size=n), rng.normal(size=m)
    # dtaidistance: sqrt of the minimal sum of squared differences, same three steps
    ref = dtai.distance(a, b, use_pruning=False)
    assert dtw_distance(a, b, cost="sq", normalize=False) == pytest.approx(ref, rel=1e-12)
    res = dtw(a, b, cost="sq")
    ref_path = dtai.warping_path(a, b)
    assert [tuple(p) for p in res.path.tolist()] == [tuple(map(int, p)) for p in ref_path]
    assert res.distance == pytest.approx(np.sqrt(ref**2 / len(ref_path)), rel=1e-12)


@pytest.mark.parametrize("r", [0, 1, 3, 10])
def test_sakoe_chiba_window_matches_both_libraries(r: int) -> None:
    rng = np.random.default_rng(r)
    a, b = rng.normal(size=40), rng.normal(size=40)
    ref_py = dtwpy.dtw(
        a,
        b,
        step_pattern=dtwpy.symmetric1,
        window_type="sakoechiba",
        window_args={"window_size": r},
    )
    res = dtw(a, b, window=r, normalize=False)
    assert res.distance == pytest.approx(ref_py.distance, rel=1e-12)
    assert np.all(np.abs(res.path[:, 0] - res.path[:, 1]) <= r)
    # dtaidistance's window=w allows |i − j| ≤ w − 1
    ref_dtai = dtai.distance(a, b, window=r + 1, use_pruning=False)
    assert dtw_distance(a, b, window=r, cost="sq", normalize=False) == pytest.approx(
        ref_dtai, rel=1e-12
    )


def test_window_zero_is_euclidean_and_batch_agrees() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=50), rng.normal(size=50)
    assert dtw_distance(a, b, window=0) == pytest.approx(np.mean(np.abs(a - b)), rel=1e-12)
    pairs = [(rng.normal(size=n), rng.normal(size=n + 3)) for n in (5, 20, 64)]
    d, length = dtw_batch(pairs)
    for (x, y), dv, lv in zip(pairs, d, length, strict=True):
        res = dtw(x, y)
        assert dv == pytest.approx(res.distance, rel=1e-12)
        assert lv == res.path_length


def test_planted_lag_is_recovered_by_the_path() -> None:
    # b is a delayed by k steps: the interior of the path runs along j = i + k
    rng = np.random.default_rng(0)
    k, t = 6, 400
    x = np.convolve(rng.normal(size=t + k + 50), np.ones(15) / 15, mode="same")[25 : 25 + t + k]
    a, b = x[k:], x[:t]  # a_i = x_{i+k}, b_j = x_j: a_i matches b_{i+k}
    res = dtw(a, b)
    inner = res.path[(res.path[:, 0] > 20) & (res.path[:, 0] < t - 40)]
    offsets = inner[:, 1] - inner[:, 0]
    assert np.median(offsets) == k
    assert res.distance < 0.1 * dtw_distance(a, rng.permutation(b))


def test_bad_inputs_raise_one_sentence() -> None:
    a = np.arange(5.0)
    with pytest.raises(GatetraceError, match="NaN"):
        dtw(np.array([1.0, np.nan]), a)
    with pytest.raises(GatetraceError, match="non-empty"):
        dtw(np.zeros(0), a)
    with pytest.raises(GatetraceError, match="narrower"):
        dtw(a, np.arange(9.0), window=2)
    with pytest.raises(GatetraceError, match="local cost"):
        dtw(a, a, cost="cosine")
    # a negative radius is named as such (it read as narrower than a length difference of 0)
    with pytest.raises(GatetraceError, match="whole number ≥ 0, got -1"):
        dtw(a, a, window=-1)
    # a fractional radius was cut to its whole part while the result recorded the fraction
    for bad in (2.5, True):
        with pytest.raises(GatetraceError, match="whole number ≥ 0"):
            dtw_distance(a, a, window=bad)
    assert dtw(a, a[::-1].copy(), window=np.int64(2)).window == 2


def test_local_cost_matrix_downsamples() -> None:
    a, b = np.arange(1000.0), np.arange(30.0)
    c, ii, jj = local_cost_matrix(a, b, max_size=100)
    assert c.shape == (ii.size, jj.size) and ii.size <= 100 and jj.size == 30
    assert c[3, 4] == abs(a[ii[3]] - b[jj[4]])


series = arrays(np.float64, st.integers(1, 40), elements=st.floats(-100, 100, allow_nan=False))


@settings(max_examples=60, deadline=None)
@given(series, series, st.sampled_from(["abs", "sq"]))
def test_dtw_is_symmetric_nonnegative_and_zero_on_itself(
    a: np.ndarray, b: np.ndarray, cost: str
) -> None:
    dab = dtw_distance(a, b, cost=cost)
    assert dab >= 0.0
    # (D is symmetric; d = D / L only where the cheapest path is unique: the tie rule may pick
    # cheapest paths of different lengths for (a, b) and (b, a), tests/test_analysis_followups3.py)
    total = dtw_distance(a, b, cost=cost, normalize=False)
    assert total == dtw_distance(b, a, cost=cost, normalize=False)
    assert dtw_distance(a, a, cost=cost) == 0.0
    res = dtw(a, b, cost=cost)
    # the path is monotone, continuous, and runs corner to corner
    steps = np.diff(res.path, axis=0)
    assert tuple(res.path[0]) == (0, 0) and tuple(res.path[-1]) == (a.size - 1, b.size - 1)
    assert np.all((steps >= 0) & (steps <= 1)) and np.all(steps.sum(axis=1) >= 1)
    assert max(a.size, b.size) <= res.path_length <= a.size + b.size - 1
    # on equal lengths DTW never costs more than the lock-step (diagonal) alignment
    if a.size == b.size:
        lock = np.abs(a - b).sum() if cost == "abs" else np.square(a - b).sum()
        assert res.total_cost <= lock + 1e-9 * (1 + lock)


def _reference_dtw(a: np.ndarray, b: np.ndarray, r: int, sq: bool) -> tuple[float, int]:
    """D(n−1, m−1) and the path length L by the plain recurrence, ties broken as documented:
    diagonal, then (i − 1, j), then (i, j − 1)."""
    n, m = a.size, b.size
    d = np.full((n + 1, m + 1), np.inf)
    ln = np.zeros((n + 1, m + 1), dtype=np.int64)
    d[0, 0] = 0.0
    for i in range(n):
        for j in range(max(0, i - r), min(m, i + r + 1)):
            c = (a[i] - b[j]) ** 2 if sq else abs(a[i] - b[j])
            prev = [(d[i, j], ln[i, j]), (d[i, j + 1], ln[i, j + 1]), (d[i + 1, j], ln[i + 1, j])]
            best = min(range(3), key=lambda k: (prev[k][0], k))  # the first of equal costs
            d[i + 1, j + 1] = c + prev[best][0]
            ln[i + 1, j + 1] = prev[best][1] + 1
    return float(d[n, m]), int(ln[n, m])


tied = arrays(np.float64, st.integers(1, 9), elements=st.integers(0, 2).map(float))


@settings(max_examples=150, deadline=None)
@given(tied, tied, st.sampled_from(["abs", "sq"]), st.integers(0, 9), st.booleans())
def test_ties_are_broken_as_documented_in_every_pass(
    a: np.ndarray, b: np.ndarray, cost: str, extra: int, windowed: bool
) -> None:
    """On series of few values (many equal-cost predecessors) the path length L, by which the
    distance is divided, depends on the tie rule: the distance pass, the batch and the path
    pass all follow it."""
    window = abs(a.size - b.size) + extra if windowed else None
    r = window if window is not None else max(a.size, b.size)
    total, length = _reference_dtw(a, b, r, cost == "sq")
    res = dtw(a, b, window=window, cost=cost, normalize=False)
    assert res.total_cost == pytest.approx(total, abs=1e-12) and res.path_length == length
    i, j = res.path[:, 0], res.path[:, 1]
    c = np.square(a[i] - b[j]) if cost == "sq" else np.abs(a[i] - b[j])
    assert c.sum() == pytest.approx(total, abs=1e-12) and np.all(np.abs(i - j) <= r)
    want = total / length if cost == "abs" else np.sqrt(total / length)
    assert dtw_distance(a, b, window=window, cost=cost) == pytest.approx(want, abs=1e-12)
    d, lens = dtw_batch([(a, b)], window=window, cost=cost)
    assert d[0] == pytest.approx(want, abs=1e-12) and int(lens[0]) == length
