"""Follow-ups of a review of the analysis protocol's maths against SPEC §8 and docs/analysis.md:
each definition on small cases worked by hand or with SciPy as an independent reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import permutation_test, spearmanr

from gatetrace.analysis import AnalysisConfig, analyze_traces
from gatetrace.analysis.alignment import P_FLOOR, spearman_all
from gatetrace.analysis.dtw import dtw, dtw_distance
from gatetrace.analysis.undefined import Undefined
from gatetrace.trace.synthetic import synthetic_traces


def test_dtw_total_cost_is_symmetric_and_its_normalised_distance_follows_the_tie_rule() -> None:
    """Worked by hand (docs/analysis.md): a = 0, 1, 0, 2 against b = 1, 2, 1, 2, 0 has cheapest
    paths of cost 5 with 6 and with 5 pairs. The tie rule (diagonal, then (i−1, j), then
    (i, j−1)) takes the 6-pair one for (a, b), and for (b, a), whose 'up' is (a, b)'s 'left',
    the 5-pair one: D is symmetric, D / L is not (tests/test_analysis_dtw.py asserted it was)."""
    a, b = np.array([0.0, 1.0, 0.0, 2.0]), np.array([1.0, 2.0, 1.0, 2.0, 0.0])
    ab, ba = dtw(a, b), dtw(b, a)
    assert ab.total_cost == ba.total_cost == 5.0
    assert ab.path.tolist() == [[0, 0], [1, 1], [1, 2], [1, 3], [2, 4], [3, 4]]
    assert ba.path.tolist() == [[0, 0], [1, 1], [2, 2], [3, 3], [4, 3]]
    assert ab.distance == 5.0 / 6.0 and ba.distance == 1.0
    assert dtw_distance(a, b) == 5.0 / 6.0 and dtw_distance(b, a) == 1.0
    for x, y in ((a, b), (b, a)):  # (each a cheapest path: its local costs sum to D)
        p = dtw(x, y).path
        assert np.abs(x[p[:, 0]] - y[p[:, 1]]).sum() == 5.0


_STATS = ("dtw", "path_length", "rho", "p", "n_eff", "p_eff", "q_eff", "rho_net_time", "p_net_time")


@settings(max_examples=12, deadline=None, derandomize=True)
@given(
    st.lists(st.integers(2, 40), min_size=1, max_size=3),
    st.integers(1, 5),
    st.integers(0, 2**20),
    st.one_of(st.none(), st.integers(0, 8)),
    st.integers(1, 3),
    st.sampled_from(["bh", "by"]),
)
def test_every_alignment_row_keeps_the_orders_its_definitions_imply(
    lengths, sps, seed, window, degree, fdr
) -> None:
    """Per row: P_FLOOR ≤ p ≤ p* ≤ q* ≤ 1 (p* = max(p, ·), BH/BY q ≥ p), 0 < N* ≤ N, |ρ| ≤ 1,
    d ≥ 0 and N ≤ L ≤ 2N − 1 (a warping path of two series of N steps), N = T raw and T − n
    delta (n the steps per second); an undefined row is undefined in every statistic. Per
    Table 3 cell: q* < α ⇒ p* < α ⇒ p* defined ⇒ defined, and p ≤ q of each pooled test."""
    tr = synthetic_traces(
        len(lengths), lengths, seed=seed, steps_per_second=sps, lags={"wind": 0, "distance": 2}
    )
    res = analyze_traces(tr, AnalysisConfig(window=window, trend_degree=degree, fdr=fdr))
    steps = dict(zip(tr.slices(), lengths, strict=True))
    for r in res.alignment:
        if r["undefined"]:
            assert all(r[k] == Undefined(r["undefined"]) for k in _STATS if k != "path_length")
            continue
        n = r["n"]
        assert n == steps[r["trajectory"]] - (sps if r["mode"] == "delta" else 0)
        assert P_FLOOR <= r["p"] <= 1.0 and -1.0 <= r["rho"] <= 1.0 and r["dtw"] >= 0.0
        assert n <= r["path_length"] <= 2 * n - 1 and 0.0 < r["n_eff"] <= n
        if isinstance(r["p_eff"], float):
            assert r["p"] <= r["p_eff"] <= r["q_eff"] <= 1.0
        if isinstance(r["p_net_time"], float):
            assert P_FLOOR <= r["p_net_time"] <= 1.0 and -1.0 <= r["rho_net_time"] <= 1.0
    for cats in res.summary.values():
        for x in cats.values():
            assert (
                x["n_discoveries_eff"]
                <= x["n_significant_eff"]
                <= x["n_defined_eff"]
                <= x["n_defined"]
                <= x["n_trajectories"]
            )
            for p, q in (("p_pooled", "q_pooled"), ("p_pooled_net_time", "q_pooled_net_time")):
                if isinstance(x[p], float):
                    assert P_FLOOR <= x[p] <= x[q] <= 1.0


def test_p_star_is_p_where_the_series_share_no_autocorrelation_also_for_a_few_tied_samples():
    """x = 0, 0, 1, 1, 2 and y = 1, 1, 0, 0, 2: ρ = 1/9, and the exact permutation p is 88/120
    (SciPy's permutation test of |ρ|, below); the lag-1 autocorrelations have opposite signs, so
    N* = N = 5 and there is nothing to allow for. p* was max(p, Student's t p on 3 degrees of
    freedom) = 0.859, the t approximation the exact p replaces; the docs say p* = p there."""
    x = np.array([0.0, 0.0, 1.0, 1.0, 2.0])
    y = np.array([1.0, 1.0, 0.0, 0.0, 2.0])
    rho, p, n_eff, p_eff = spearman_all(x, y)
    assert rho == pytest.approx(1.0 / 9.0, rel=1e-12) and n_eff == 5.0
    ref = permutation_test(
        (x, y),
        lambda a, b: abs(spearmanr(a, b).statistic),  # (P(|ρ_π| ≥ |ρ|), as the docs define p)
        permutation_type="pairings",
        n_resamples=np.inf,
        alternative="greater",
    )
    assert p == pytest.approx(ref.pvalue, rel=1e-12) and p == pytest.approx(88 / 120, rel=1e-12)
    assert spearmanr(x, y).pvalue == pytest.approx(0.8588, abs=1e-4)  # (the t p: not p*)
    assert p_eff == p
    # where N* < N, p* still allows for it: N* from the shared autocorrelation, p* ≥ the t p
    t = np.arange(8.0)
    rho, p, n_eff, p_eff = spearman_all(t, np.array([0.0, 2.0, 1.0, 3.0, 5.0, 4.0, 7.0, 6.0]))
    assert n_eff < 8.0 and p_eff > p
