"""The protocol over synthetic traces with planted relations, and its written results."""

from __future__ import annotations

import copy
import csv
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.analysis import (
    AnalysisConfig,
    Undefined,
    analyze_file,
    analyze_traces,
    load_results,
    write_results,
)
from gatetrace.analysis.alignment import P_FLOOR
from gatetrace.errors import GatetraceError
from gatetrace.trace.synthetic import synthetic_traces
from test_analysis_stats import bh_by_hand


@pytest.fixture(scope="module")
def planted():
    tr = synthetic_traces(
        6, 400, seed=3, lags={"wind": 5, "distance": 0}, common_mode=0.8, noise=0.3
    )
    return tr, analyze_traces(tr)


def test_planted_relations_are_recovered(planted) -> None:
    _, res = planted
    raw = res.summary["raw"]
    unrelated = ("goal", "kinematics", "position")
    # distance: gate = σ(a·z(x)) at the same step → strongest ρ, smallest DTW
    assert raw["distance"]["rho_mean"] > 0.6
    assert all(raw["distance"]["dtw_mean"] < raw[c]["dtw_mean"] for c in unrelated)
    # wind lags by 5 steps: DTW still sees the shape, ρ at matched steps stays positive
    assert all(raw["wind"]["dtw_mean"] < raw[c]["dtw_mean"] for c in unrelated)
    assert all(abs(raw[c]["rho_mean"]) < raw["wind"]["rho_mean"] for c in unrelated)
    # the common mode shows in the raw gates and goes away after removing PC1
    corr = res.correlation
    assert corr["pc1_ratio"] > 0.3 and corr["residual_di"] > corr["di"]
    # penalty observation is constant per episode: undefined with the reason, no number
    pen = raw["penalty"]
    assert isinstance(pen["dtw_mean"], Undefined) and pen["n_defined"] == 0
    assert "constant" in pen["notes"][0]


def test_autocorrelation_adjusted_p_in_rows_table_and_csv(planted, tmp_path: Path) -> None:
    """Every defined alignment row carries N* ≤ N and p* ≥ p; Table 3 their median and count
    over the trajectories; the CSVs write both."""
    _, res = planted
    defined = [r for r in res.alignment if not r["undefined"]]
    assert defined
    for r in defined:
        assert 2.0 < r["n_eff"] <= r["n"] and r["p"] <= r["p_eff"] <= 1.0
    # the synthetic series drift (a smoothed noise): far fewer effective pairs than steps
    assert np.median([r["n_eff"] / r["n"] for r in defined]) < 0.5
    for mode, cats in res.summary.items():
        for c, x in cats.items():
            mine = [r for r in defined if r["mode"] == mode and r["category"] == c]
            assert x["n_defined_eff"] == len(mine)
            assert x["n_significant_eff"] == sum(r["p_eff"] < 0.05 for r in mine)
            assert x["n_significant_eff"] <= x["n_significant"]
            if mine:
                assert x["p_eff_median"] == pytest.approx(np.median([r["p_eff"] for r in mine]))
            else:
                assert isinstance(x["p_eff_median"], Undefined)
    # the planted distance relation is strong enough to survive the adjustment
    assert res.summary["raw"]["distance"]["n_significant_eff"] == 6
    write_results(res, tmp_path)
    rows = list(csv.DictReader((tmp_path / "alignment.csv").open()))
    assert {"n_eff", "p_eff"} <= set(rows[0])
    pen = next(r for r in rows if r["category"] == "penalty")
    assert pen["p_eff"] == pen["n_eff"] == "undefined"
    t3 = next(r for r in csv.DictReader((tmp_path / "table3.csv").open())
              if (r["mode"], r["category"]) == ("raw", "distance"))  # fmt: skip
    assert t3["n_significant_eff"] == "6" and float(t3["p_eff_median"]) < 0.05


def test_a_p_star_undefined_in_some_trajectories_is_a_note(monkeypatch) -> None:
    """A trajectory whose series leave N* ≤ 2 has no p*: Table 3 counts the others and says how
    many and why, and with none left its median p* is undefined."""
    from gatetrace.analysis import alignment

    tr = synthetic_traces(3, 60, seed=5)
    real = alignment.effective_pairs
    calls = iter(range(10**6))  # (the first call is of trajectory 0's first group, the goal)
    monkeypatch.setattr(
        alignment, "effective_pairs", lambda a, b: 2.0 if next(calls) == 0 else real(a, b)
    )
    res = analyze_traces(tr, AnalysisConfig(delta_categories=()))
    goal = res.summary["raw"]["goal"]
    assert goal["n_defined"] == 3 and goal["n_defined_eff"] == 2
    assert goal["notes"] == ["1 trajectory: p* undefined, the series' autocorrelation leaves 2 "
                             "or fewer effective independent pairs"]  # fmt: skip
    assert isinstance(goal["p_eff_median"], float)
    monkeypatch.setattr(alignment, "effective_pairs", lambda a, b: 2.0)
    res = analyze_traces(tr, AnalysisConfig(delta_categories=()))
    wind = res.summary["raw"]["wind"]
    assert wind["n_defined_eff"] == 0 and wind["n_significant_eff"] == 0
    assert wind["p_eff_median"] == Undefined(
        "no trajectory has an autocorrelation-adjusted p* of wind (raw)"
    )
    assert wind["notes"] == [
        "3 trajectories: p* undefined, the series' autocorrelation leaves 2 or fewer effective "
        "independent pairs",
        # (N* = 2 leaves no p net of time either, which the note says)
        "3 trajectories: p* net of time undefined (the residuals' autocorrelation leaves too "
        "few effective independent pairs)",
    ]


def test_q_star_corrects_the_p_star_of_all_alignments_at_once(planted, tmp_path: Path) -> None:
    """q* is the Benjamini–Hochberg q-value of each p* among the p* of every alignment of the
    analysis (worked out here by hand), Table 3 counts q* < α, the CSVs write both."""
    tr, res = planted
    tested = [r for r in res.alignment if isinstance(r["p_eff"], float)]
    m = len(tested)
    assert res.meta["fdr_family_size"] == m and m > 20
    ps = np.array([r["p_eff"] for r in tested])
    want = bh_by_hand(ps)
    got = np.array([r["q_eff"] for r in tested])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0.0)
    assert np.all(got >= ps)
    # an undefined p* leaves q* undefined for the same reason
    for r in res.alignment:
        if not isinstance(r["p_eff"], float):
            assert r["q_eff"] == r["p_eff"] and isinstance(r["q_eff"], Undefined)
    for mode, cats in res.summary.items():
        for c, x in cats.items():
            mine = [r for r in tested if r["mode"] == mode and r["category"] == c]
            assert x["n_discoveries_eff"] == sum(r["q_eff"] < 0.05 for r in mine)
            assert x["n_discoveries_eff"] <= x["n_significant_eff"]
    # the planted distance relation survives the correction too; some others lose it
    assert res.summary["raw"]["distance"]["n_discoveries_eff"] == 6
    n_sig = sum(x["n_significant_eff"] for cats in res.summary.values() for x in cats.values())
    n_disc = sum(x["n_discoveries_eff"] for cats in res.summary.values() for x in cats.values())
    assert n_disc < n_sig
    # Benjamini–Yekutieli is BH times the harmonic sum of m: never fewer q*, more conservative
    by = analyze_traces(tr, AnalysisConfig(fdr="by"))
    q_by = np.array([r["q_eff"] for r in by.alignment if isinstance(r["p_eff"], float)])
    harmonic = np.sum(1.0 / np.arange(1, m + 1))
    np.testing.assert_allclose(q_by, np.minimum(want * harmonic, 1.0), rtol=1e-12)
    assert by.meta["config"]["fdr"] == "by"
    write_results(res, tmp_path)
    rows = list(csv.DictReader((tmp_path / "alignment.csv").open()))
    dist = [r for r in rows if (r["mode"], r["category"]) == ("raw", "distance")]
    assert all(float(r["q_eff"]) >= float(r["p_eff"]) for r in dist)
    pen = next(r for r in rows if r["category"] == "penalty")
    assert pen["q_eff"] == "undefined"
    t3 = next(r for r in csv.DictReader((tmp_path / "table3.csv").open())
              if (r["mode"], r["category"]) == ("raw", "distance"))  # fmt: skip
    assert t3["n_discoveries_eff"] == "6"
    assert load_results(tmp_path)[0]["meta"]["fdr_family_size"] == m


def test_the_pooled_test_combines_each_categorys_trajectories(planted, tmp_path: Path) -> None:
    """Table 3's pooled p is the signed Stouffer p of its trajectories' (ρ, p*), worked out
    here; its q corrects all categories and modes at once; both are in table3.csv."""
    from scipy.stats import norm

    _, res = planted
    cells = []
    for mode, cats in res.summary.items():
        for c, x in cats.items():
            mine = [r for r in res.alignment if (r["mode"], r["category"]) == (mode, c)
                    and isinstance(r["p_eff"], float)]  # fmt: skip
            if not mine:
                assert isinstance(x["p_pooled"], Undefined) and isinstance(x["q_pooled"], Undefined)
                continue
            z = sum(np.sign(r["rho"]) * norm.isf(r["p_eff"] / 2) for r in mine) / np.sqrt(len(mine))
            assert x["z_pooled"] == pytest.approx(z, rel=1e-12)
            assert x["p_pooled"] == pytest.approx(2 * norm.sf(abs(z)), rel=1e-12)
            cells.append(x)
    want = bh_by_hand([x["p_pooled"] for x in cells])
    np.testing.assert_allclose([x["q_pooled"] for x in cells], want, rtol=1e-12)
    # the planted distance relation pools to far below α; penalty (constant) has none
    assert res.summary["raw"]["distance"]["q_pooled"] < 1e-6
    write_results(res, tmp_path)
    t3 = {(r["mode"], r["category"]): r for r in csv.DictReader((tmp_path / "table3.csv").open())}
    assert float(t3[("raw", "distance")]["q_pooled"]) < 1e-6
    assert t3[("raw", "penalty")]["p_pooled"] == "undefined"


def _first_distance_pair(tr, res):
    """The first raw distance alignment row of ``res`` and its pair series from ``tr``."""
    from gatetrace.analysis.alignment import pair_series

    row = next(r for r in res.alignment if (r["category"], r["mode"]) == ("distance", "raw"))
    s = tr.slices()[row["trajectory"]]
    g = tr.meta.groups["distance"]
    k = tr.meta.groups.names.index("distance")
    ps = pair_series(tr.shares[s, k], tr.obs[s, g.slice], mode="raw", lag=2, category="distance")
    return row, ps


def test_rho_net_of_time_in_rows_table_and_csv(planted, tmp_path: Path) -> None:
    from gatetrace.analysis.alignment import spearman_net_of_time

    tr, res = planted
    row, ps = _first_distance_pair(tr, res)
    assert row["rho_net_time"] == spearman_net_of_time(ps.priority, ps.observation, ps.steps)
    for mode, cats in res.summary.items():
        for c, x in cats.items():
            mine = [r for r in res.alignment if (r["mode"], r["category"]) == (mode, c)]
            got = [r["rho_net_time"] for r in mine if isinstance(r["rho_net_time"], float)]
            if got:
                assert x["rho_net_time_mean"] == pytest.approx(np.mean(got), rel=1e-12)
            else:
                assert isinstance(x["rho_net_time_mean"], Undefined)
    # the planted distance gate follows its observation step by step: it stays net of time
    assert res.summary["raw"]["distance"]["rho_net_time_mean"] > 0.5
    pen = next(r for r in res.alignment if r["category"] == "penalty")
    assert isinstance(pen["rho_net_time"], Undefined) and "constant" in pen["rho_net_time"].reason
    write_results(res, tmp_path)
    rows = list(csv.DictReader((tmp_path / "alignment.csv").open()))
    assert "rho_net_time" in rows[0]
    t3 = next(r for r in csv.DictReader((tmp_path / "table3.csv").open())
              if (r["mode"], r["category"]) == ("raw", "distance"))  # fmt: skip
    assert float(t3["rho_net_time_mean"]) > 0.5


def test_p_net_of_time_in_rows_pooled_and_in_the_csvs(planted, tmp_path: Path) -> None:
    """Each alignment's p* net of time is that of its pair series; Table 3 pools them per
    category and mode (signed Stouffer on ρ net of time, worked out here) with its own q over
    all the cells; both CSVs carry them, and analysis.json reads back."""
    from scipy.stats import norm

    from gatetrace.analysis.alignment import spearman_net_of_time_all

    tr, res = planted
    row, ps = _first_distance_pair(tr, res)
    assert (row["rho_net_time"], row["p_net_time"]) == spearman_net_of_time_all(
        ps.priority, ps.observation, ps.steps
    )
    cells = []
    for mode, cats in res.summary.items():
        for c, x in cats.items():
            mine = [r for r in res.alignment if (r["mode"], r["category"]) == (mode, c)
                    and isinstance(r["p_net_time"], float)]  # fmt: skip
            if not mine:
                assert isinstance(x["p_pooled_net_time"], Undefined)
                assert isinstance(x["q_pooled_net_time"], Undefined)
                continue
            z = sum(np.sign(r["rho_net_time"]) * norm.isf(r["p_net_time"] / 2) for r in mine)
            z /= np.sqrt(len(mine))
            assert x["z_pooled_net_time"] == pytest.approx(z, rel=1e-12)
            assert x["p_pooled_net_time"] == pytest.approx(2 * norm.sf(abs(z)), rel=1e-12)
            cells.append(x)
    np.testing.assert_allclose(
        [x["q_pooled_net_time"] for x in cells],
        bh_by_hand([x["p_pooled_net_time"] for x in cells]),
        rtol=1e-12,
    )
    # the planted distance gate follows its observation step by step, net of time too
    assert res.summary["raw"]["distance"]["q_pooled_net_time"] < 1e-6
    pen = res.summary["raw"]["penalty"]
    assert isinstance(pen["p_pooled_net_time"], Undefined)
    write_results(res, tmp_path)
    rows = list(csv.DictReader((tmp_path / "alignment.csv").open()))
    assert any(r["p_net_time"] not in ("", "undefined") for r in rows)
    t3 = {(r["mode"], r["category"]): r for r in csv.DictReader((tmp_path / "table3.csv").open())}
    assert float(t3[("raw", "distance")]["q_pooled_net_time"]) < 1e-6
    assert t3[("raw", "penalty")]["p_pooled_net_time"] == "undefined"
    back = load_results(tmp_path)[0]
    assert back["summary"]["raw"]["distance"]["q_pooled_net_time"] == pytest.approx(
        res.summary["raw"]["distance"]["q_pooled_net_time"]
    )


def test_a_trend_degree_takes_out_that_polynomial_in_every_alignment(planted) -> None:
    """``trend_degree`` reaches every alignment's ρ net of time and p*, and is recorded."""
    from gatetrace.analysis.alignment import pair_series, spearman_net_of_time_all

    tr, res1 = planted
    res3 = analyze_traces(tr, AnalysisConfig(trend_degree=3))
    assert res3.meta["config"]["trend_degree"] == 3 and res1.meta["config"]["trend_degree"] == 1
    k = tr.meta.groups.names.index("distance")
    g = tr.meta.groups["distance"]
    moved = 0
    for r1, r3 in zip(res1.alignment, res3.alignment, strict=True):
        if (r3["category"], r3["mode"]) != ("distance", "raw"):
            continue
        s = tr.slices()[r3["trajectory"]]
        ps = pair_series(
            tr.shares[s, k], tr.obs[s, g.slice], mode="raw", lag=2, category="distance"
        )
        want = spearman_net_of_time_all(ps.priority, ps.observation, ps.steps, 3)
        assert (r3["rho_net_time"], r3["p_net_time"]) == want
        assert r3["rho"] == r1["rho"]  # (only the net-of-time statistics change)
        moved += r3["rho_net_time"] != r1["rho_net_time"]
    assert moved > 0


def test_a_p_star_of_0_pools_and_corrects_without_an_error() -> None:
    """A share that follows its observation exactly over a long flight has |ρ| = 1 and a p* of
    2/Γ(N* + 1), 0 in floating point from N* ≈ 171: the pooled test refused it (p not in (0,
    1]) and the whole analysis failed."""
    tr = synthetic_traces(2, 1500, seed=1, lags={"distance": 0}, noise=0.0)
    k = tr.meta.groups.names.index("distance")
    col = tr.meta.groups["distance"].start
    tr.obs[:, col] = np.random.default_rng(0).uniform(size=tr.obs.shape[0])  # (N* ≈ N)
    # the gate whose share is 0.01 + 0.1 x, the same ranks as x: |ρ| = 1
    want = 0.01 + 0.1 * tr.obs[:, col].astype(np.float64)
    others = tr.gates.astype(np.float64).sum(axis=1) - tr.gates[:, k]
    tr.gates[:, k] = want * (others + 1e-8) / (1.0 - want)
    tr.shares[:] = tr.gates / (tr.gates.sum(axis=1, keepdims=True) + 1e-8)
    res = analyze_traces(tr, AnalysisConfig(delta_categories=()))
    rows = [r for r in res.alignment if (r["category"], r["mode"]) == ("distance", "raw")]
    assert all(abs(r["rho"]) == 1.0 for r in rows)
    # (the underflow is the floor, the smallest normal double: it was 0.0)
    assert any(r["p_eff"] == P_FLOOR for r in rows), [r["n_eff"] for r in rows]
    x = res.summary["raw"]["distance"]
    assert x["p_pooled"] < 1e-300 and x["q_pooled"] < 1e-300


def test_a_q_star_of_an_analysis_without_any_p_star_is_undefined(monkeypatch) -> None:
    from gatetrace.analysis import alignment

    monkeypatch.setattr(alignment, "effective_pairs", lambda a, b: 2.0)
    res = analyze_traces(synthetic_traces(2, 60, seed=5), AnalysisConfig(delta_categories=()))
    assert res.meta["fdr_family_size"] == 0
    assert all(isinstance(r["q_eff"], Undefined) for r in res.alignment)
    assert all(x["n_discoveries_eff"] == 0 for x in res.summary["raw"].values())


def test_uplift_stats_csv_notes_a_cv_over_a_mean_nearer_0_than_one_std(
    planted, tmp_path: Path
) -> None:
    """The report's note on an uplift CV that measures the mean's nearness to the 0.5 baseline
    is in the analysis' uplift_stats.csv too (its readers had the CV without it)."""
    import copy

    from gatetrace.analysis.stats import UPLIFT_CV_NOTE

    _, res = planted
    res = copy.deepcopy(res)
    near, far = list(res.uplift_stats)[:2]
    res.uplift_stats[near].update(mean=1.2, std=50.0, cv_pct=50.0 / 1.2 * 100.0)
    res.uplift_stats[far].update(mean=-60.0, std=20.0, cv_pct=20.0 / 60.0 * 100.0)
    res.share_stats[near].update(mean=1.2, std=50.0, cv_pct=50.0 / 1.2 * 100.0)
    write_results(res, tmp_path)
    up = {r["category"]: r for r in csv.DictReader((tmp_path / "uplift_stats.csv").open())}
    sh = {r["category"]: r for r in csv.DictReader((tmp_path / "share_stats.csv").open())}
    assert up[near]["note"] == UPLIFT_CV_NOTE
    assert up[far]["note"] == "" and sh[near]["note"] == ""  # (a share's zero is a real zero)


def test_planted_lag_found_by_path_and_window(planted) -> None:
    tr, _ = planted
    lagged = analyze_traces(tr, AnalysisConfig(window=10, delta_categories=()))
    lockstep = analyze_traces(tr, AnalysisConfig(window=0, delta_categories=()))
    # with a window wider than the 5-step lag DTW absorbs it; lock-step (r = 0) cannot
    assert (
        lagged.summary["raw"]["wind"]["dtw_mean"]
        < 0.8 * lockstep.summary["raw"]["wind"]["dtw_mean"]
    )
    path = lagged.examples["wind/raw/path"]
    inner = path[(path[:, 0] > 30) & (path[:, 0] < 350)]
    # priority index i (gate) matches observation index j = i − 5
    assert np.median(inner[:, 0] - inner[:, 1]) == pytest.approx(5, abs=1)


def test_delta_change_and_single_trajectory() -> None:
    tr = synthetic_traces(1, 300, seed=1)
    res = analyze_traces(tr, AnalysisConfig(delta_categories=("wind", "distance")))
    s = res.summary["raw"]["wind"]
    assert isinstance(s["dtw_std"], Undefined) and "at least 2 trajectories" in s["dtw_std"].reason
    assert math.isfinite(s["dtw_mean"])
    # the undefined spread's reason is in the row's notes (CSV and report), though every
    # trajectory is defined
    assert s["notes"] == ["a spread needs at least 2 trajectories with a defined value"]
    pts = res.correlation["per_trajectory_summary"]["di"]
    assert pts["n_defined"] == 1 and isinstance(pts["std"], Undefined)
    assert pts["mean"] == pytest.approx(res.correlation["di"])  # one trajectory: pooled = alone
    dc = res.delta_change["wind"]
    assert dc["n"] == 1
    assert dc["dtw_change_pct"] == pytest.approx(
        (dc["dtw_delta"] - dc["dtw_raw"]) / dc["dtw_raw"] * 100
    )
    assert set(res.delta_change) == {"wind", "distance"}
    assert "goal" not in res.summary["delta"]


def test_delta_of_the_vector_or_of_its_norm() -> None:
    tr = synthetic_traces(2, 200, seed=3)
    vec = analyze_traces(tr)
    ser = analyze_traces(tr, AnalysisConfig(delta_of="series"))
    assert vec.meta["config"]["delta_of"] == "vector" and ser.meta["config"]["delta_of"] == "series"

    def rows(res, cat, mode):
        return [r for r in res.alignment if r["category"] == cat and r["mode"] == mode]

    for cat in ("signal", "distance"):  # 1-D groups: the same delta
        assert [r["rho"] for r in rows(vec, cat, "delta")] == [
            r["rho"] for r in rows(ser, cat, "delta")
        ]
    # a 3-D group: another series (the norm of the change against the change of the norm)
    assert [r["rho"] for r in rows(vec, "wind", "delta")] != [
        r["rho"] for r in rows(ser, "wind", "delta")
    ]
    assert [r["rho"] for r in rows(vec, "wind", "raw")] == [
        r["rho"] for r in rows(ser, "wind", "raw")
    ]
    form = r"the delta form \(delta_of, --delta-of\) must be 'vector' or 'series'"
    with pytest.raises(GatetraceError, match=form):
        AnalysisConfig(delta_of="norm")


def test_nan_in_observation_is_undefined_not_a_number() -> None:
    tr = synthetic_traces(2, 200, seed=2)
    tr.obs[10, 15] = np.nan  # distance group of trajectory 0
    res = analyze_traces(tr)
    row = next(
        r
        for r in res.alignment
        if r["trajectory"] == 0 and r["category"] == "distance" and r["mode"] == "raw"
    )
    assert isinstance(row["dtw"], Undefined) and "NaN" in row["undefined"]
    assert res.summary["raw"]["distance"]["n_defined"] == 1


def test_an_infinite_observation_is_undefined_without_a_warning() -> None:
    """inf − inf in the one-second delta printed numpy's 'invalid value encountered in
    subtract' RuntimeWarning beside the result (gatetrace analyze's output too)."""
    import warnings

    tr = synthetic_traces(2, 60, seed=2, lags={})
    tr.obs[5:20, 6:9] = np.inf  # the wind group of trajectory 0 (the trace reader keeps it)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = analyze_traces(tr)
    rows = [r for r in res.alignment if r["trajectory"] == 0 and r["category"] == "wind"]
    assert [r["mode"] for r in rows] == ["raw", "delta"]
    assert all("NaN or infinite" in r["undefined"] for r in rows)


def test_results_written_and_read_back(planted, tmp_path: Path) -> None:
    _, res = planted
    files = write_results(res, tmp_path)
    names = {f.name for f in files}
    assert {
        "analysis.json",
        "table3.csv",
        "alignment.csv",
        "delta_change.csv",
        "examples.npz",
    } <= names
    text = (tmp_path / "analysis.json").read_text()
    assert "NaN" not in text and "Infinity" not in text  # strict JSON
    data, arrays = load_results(tmp_path)
    assert data["summary"]["raw"]["wind"]["dtw_mean"] == pytest.approx(
        res.summary["raw"]["wind"]["dtw_mean"]
    )
    assert data["summary"]["raw"]["penalty"]["dtw_mean"]["undefined"]
    assert "wind/raw/path" in arrays
    rows = list(csv.DictReader((tmp_path / "table3.csv").open()))
    pen = next(r for r in rows if r["mode"] == "raw" and r["category"] == "penalty")
    assert pen["dtw_mean"] == "undefined" and "constant" in pen["notes"]
    json.loads(text)


def test_csv_p_values_read_on_their_side_of_the_levels(tmp_path: Path) -> None:
    """alignment.csv and table3.csv wrote p to 6 significant digits: 0.04999996, below 0.05,
    read 0.05, and 0.00999999 read 0.01 (α = 0.02 is a level too). Each p is now written as
    the number itself, so it is on its side of every level."""
    res = analyze_traces(synthetic_traces(2, 60, seed=2), AnalysisConfig(alpha=0.02))
    defined = [r for r in res.alignment if isinstance(r["p"], float)]
    want = {0.04999996: "0.04999996", 0.0199999996: "0.0199999996", 0.123456789: "0.123456789"}
    for r, p in zip(defined, want, strict=False):
        r["p"] = p
    res.summary["raw"]["wind"]["p_median"] = 0.00999999
    write_results(res, tmp_path)
    rows = {
        (int(r["trajectory"]), r["category"], r["mode"]): r["p"]
        for r in csv.DictReader((tmp_path / "alignment.csv").open())
    }
    got = [rows[(r["trajectory"], r["category"], r["mode"])] for r in defined[: len(want)]]
    assert got == list(want.values())
    t3 = list(csv.DictReader((tmp_path / "table3.csv").open()))
    wind = next(r for r in t3 if r["mode"] == "raw" and r["category"] == "wind")
    assert wind["p_median"] == "0.00999999"


def _cells_equal(cell: str, value: Any, where: str) -> None:
    if isinstance(value, Undefined) or value is None:
        assert cell in ("undefined", ""), where
    elif isinstance(value, float):
        assert float(cell) == value, (where, cell, value)
    else:
        assert cell == str(value), where


@settings(max_examples=10, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.floats(0.0, 1.0),
            st.sampled_from(
                [1e-300, 4.9e-324, 1.0 - 2**-53, 0.05 - 1e-17, 1.2733946622003795e-174]
            ),
        ),
        min_size=1,
        max_size=12,
    )
)
def test_every_analysis_csv_reads_back_as_the_numbers_computed(planted, ps) -> None:
    """The CSVs wrote floats to 6 significant digits (p and q with a few more near a level):
    every p, ρ, N*, DTW, mean and matrix entry read back from them differed from the
    analysis' own (all 30 alignments of a 3-flight pretrained trace, by up to 4e-6), p's
    within 5e-7 of one another read as ties, and a q recomputed from the p* of alignment.csv
    was not the q* beside it. Each float is now the shortest text that reads back as itself."""
    import tempfile

    _, res = planted
    res = copy.deepcopy(res)
    defined = [r for r in res.alignment if isinstance(r["p_eff"], float)]
    for r, p in zip(defined, ps, strict=False):
        r["p_eff"] = p
        r["rho"] = 1.0 - p / 3.0
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        write_results(res, out)
        read = {f: list(csv.DictReader((out / f).open())) for f in (
            "alignment.csv", "table3.csv", "share_stats.csv", "uplift_stats.csv",
            "delta_change.csv", "correlation_summary.csv", "correlation_per_trajectory.csv",
            "correlation_spearman.csv", "correlation_residual.csv", "cair.csv")}  # fmt: skip
    for row, r in zip(read["alignment.csv"], res.alignment, strict=True):
        for c, cell in row.items():
            _cells_equal(cell, r[c], f"alignment.csv {c}")
    t3 = {(r["mode"], r["category"]): r for r in read["table3.csv"]}
    for mode, cats in res.summary.items():
        for c, v in cats.items():
            for k, cell in t3[(mode, c)].items():
                if k not in ("mode", "category", "notes"):
                    _cells_equal(cell, v[k], f"table3.csv {mode} {c} {k}")
    for fname, stats in (
        ("share_stats.csv", res.share_stats),
        ("uplift_stats.csv", res.uplift_stats),
        ("delta_change.csv", res.delta_change),
    ):
        for row in read[fname]:
            for k, cell in row.items():
                if k not in ("category", "note"):
                    _cells_equal(cell, stats[row["category"]][k], f"{fname} {k}")
    corr = res.correlation
    for row in read["correlation_summary.csv"]:
        _cells_equal(row["value"], corr[row["statistic"]], row["statistic"])
    matrices = {"correlation_spearman.csv": "spearman", "cair.csv": "cair"}
    matrices["correlation_residual.csv"] = "residual_spearman"
    for fname, key in matrices.items():
        for row, want in zip(read[fname], corr[key], strict=True):
            for name, value in zip(corr["names"], want, strict=True):
                _cells_equal(row[name], value, f"{fname} {row['category']} {name}")


def test_bad_config_and_missing_results(tmp_path: Path) -> None:
    tr = synthetic_traces(1, 50)
    with pytest.raises(GatetraceError, match="not observation groups"):
        analyze_traces(tr, AnalysisConfig(delta_categories=("lidar",)))
    with pytest.raises(GatetraceError, match="window"):
        AnalysisConfig(window=-1)
    with pytest.raises(GatetraceError, match="example trajectory"):
        analyze_traces(tr, AnalysisConfig(example_trajectory=9))
    with pytest.raises(GatetraceError, match="run gatetrace analyze"):
        load_results(tmp_path)
    for text in ("5", "[1, 2]"):  # valid JSON, not an analysis (5 raised a TypeError)
        (tmp_path / "analysis.json").write_text(text)
        with pytest.raises(GatetraceError, match="not a gatetrace analysis"):
            load_results(tmp_path)


def test_analyze_file_is_a_stage(tmp_path: Path) -> None:
    from gatetrace.trace import write_traces

    p = write_traces(tmp_path / "t.parquet", synthetic_traces(2, 80, seed=9))
    res = analyze_file(p, tmp_path / "out")
    data, _ = load_results(tmp_path / "out")
    assert data["meta"]["n_trajectories"] == 2 == res.meta["n_trajectories"]


def test_an_analysis_made_again_is_the_same_byte_for_byte(tmp_path: Path) -> None:
    """The same trace file gives the same files in another folder (docs/analysis.md): the
    protocol draws no random numbers and writes no clock time or folder name."""
    from gatetrace.trace import write_traces

    p = write_traces(tmp_path / "t.parquet", synthetic_traces(3, 40, seed=9))
    files = []
    for name in ("a", "b"):
        analyze_file(p, tmp_path / name)
        files.append({q.name: q.read_bytes() for q in sorted((tmp_path / name).iterdir())})
    assert len(files[0]) >= 10 and files[0].keys() == files[1].keys()
    assert [n for n in files[0] if files[0][n] != files[1][n]] == []


def test_analyze_file_records_the_checksum_of_the_bytes_it_analysed(
    tmp_path: Path, monkeypatch
) -> None:
    """The pipeline hashes a trace file, then analyze_file read it: a file replaced in between
    was analysed under the checksum of the one before (and without one given, the file was
    hashed again after the analysis, as late)."""
    import gatetrace.analysis.protocol as P
    from gatetrace._io import sha256_file
    from gatetrace.trace import write_traces

    p = write_traces(tmp_path / "t.parquet", synthetic_traces(2, 40, seed=9))
    analysed = sha256_file(p)
    analyze_file(p, tmp_path / "a")
    data, _ = load_results(tmp_path / "a")
    assert data["meta"]["trace_sha256"] == analysed
    other = write_traces(tmp_path / "other.parquet", synthetic_traces(2, 40, seed=8))
    real = P.analyze_traces

    def then_replaced(traces, config=None):
        other.replace(p)
        return real(traces, config)

    monkeypatch.setattr(P, "analyze_traces", then_replaced)
    analyze_file(p, tmp_path / "b")
    data, _ = load_results(tmp_path / "b")
    assert data["meta"]["trace_sha256"] == analysed != sha256_file(p)


def test_a_window_past_any_trace_is_refused() -> None:
    with pytest.raises(GatetraceError, match="DTW window must be in"):
        AnalysisConfig(window=10**20)
    # the report's DTW sentence would say "radius 2.5 steps" of a DTW run with radius 2
    with pytest.raises(GatetraceError, match=r"a whole number\) or none, got 2.5"):
        AnalysisConfig(window=2.5)


@pytest.mark.parametrize(
    ("setting", "needle"),
    [
        ({"alpha": "0.05"}, r"alpha must be a number in \(0, 1\), got '0.05'"),
        ({"alpha": None}, r"alpha must be a number in \(0, 1\), got None"),
        ({"alpha": True}, r"alpha must be a number in \(0, 1\), got True"),
        # a string was taken letter by letter ("delta categories ['w', 'i', 'n', 'd']")
        ({"delta_categories": "wind"}, r"a list of group names or none, got 'wind'"),
        ({"delta_categories": 5}, r"a list of group names or none, got 5"),
        ({"delta_categories": ("wind", None)}, r"a list of group names or none, got \('wind'"),
        # true was trajectory 1, and '1' was reported as "trajectory 1 is not in the traces"
        ({"example_trajectory": True}, r"example trajectory must be a whole number or none"),
        ({"example_trajectory": "1"}, r"example trajectory must be a whole number or none"),
        ({"example_trajectory": 1.0}, r"example trajectory must be a whole number or none"),
        ({"fdr": "holm"}, r"false-discovery-rate method must be 'bh' .* or 'by' .*got 'holm'"),
        ({"fdr": None}, r"false-discovery-rate method must be 'bh' .*got None"),
        ({"trend_degree": 0}, r"trend degree must be a whole number in \[1, 5\], got 0"),
        ({"trend_degree": 6}, r"trend degree must be a whole number in \[1, 5\], got 6"),
        ({"trend_degree": 2.0}, r"trend degree must be a whole number in \[1, 5\], got 2.0"),
        ({"trend_degree": True}, r"trend degree must be a whole number in \[1, 5\], got True"),
    ],
)
def test_a_setting_of_the_wrong_type_is_one_error(setting, needle) -> None:
    with pytest.raises(GatetraceError, match=needle):
        AnalysisConfig(**setting)


def test_settings_of_numpy_and_list_types_are_fine() -> None:
    tr = synthetic_traces(2, 40, seed=2, lags={})
    cfg = AnalysisConfig(
        alpha=np.float64(0.1), delta_categories=["wind"], example_trajectory=np.int64(1)
    )
    res = analyze_traces(tr, cfg)
    assert res.meta["example_trajectory"] == 1 and list(res.delta_change) == ["wind"]


def test_per_trajectory_correlation_names_why_trajectories_are_undefined() -> None:
    """The mean over trajectories of MAC, DI, … said only that the statistic was undefined on
    every trajectory (or counted fewer defined) without the trajectories' reasons, which the
    other aggregates (Table 3) give."""
    from gatetrace.groups import GroupSpec

    groups = GroupSpec.from_sizes(("wind", "penalty", "distance"), (3, 2, 1))
    tr = synthetic_traces(3, [30, 30, 2], seed=1, groups=groups)
    s = tr.slices()[1]
    # trajectory 1: the wind and penalty gates constant, one gate left that varies (with one
    # constant gate the statistics are those of the other two)
    tr.gates[s, :2] = 0.7
    tr.shares[:] = tr.gates / (tr.gates.sum(axis=1, keepdims=True) + 1e-8)
    pts = analyze_traces(tr).correlation["per_trajectory_summary"]["mac"]
    assert pts["n_defined"] == 1
    assert pts["notes"] == [
        "1 trajectory: gates wind, penalty constant over all steps (no gating?)",
        "1 trajectory: correlation structure needs at least 3 steps, got 2",
        "a spread needs at least 2 trajectories with a defined value",
    ]
    tr.gates[:] = 1.0
    tr.shares[:] = 1.0 / (3.0 + 1e-8)
    pts = analyze_traces(tr).correlation["per_trajectory_summary"]["mac"]
    assert pts["notes"][0] == (
        "2 trajectories: gates wind, penalty, distance constant over all steps (no gating?)"
    )
    assert pts["notes"][-1] == "mac is undefined on every trajectory"


def test_a_nan_gate_is_one_error_naming_column_and_row() -> None:
    """Traces made in memory (not read from a file) with a NaN gate were analysed with every
    pooled statistic undefined; they are refused as the trace reader refuses them."""
    tr = synthetic_traces(2, 60, seed=2, lags={})
    tr.gates[65, 0] = np.nan
    with pytest.raises(
        GatetraceError,
        match=r"traces: column gate_goal holds a NaN or infinite value at row 65 "
        r"\(trajectory 1, step 5\)",
    ):
        analyze_traces(tr)


@pytest.mark.parametrize(
    ("rho_raw", "rho_delta", "change", "abs_change", "abs_pct"),
    [
        # a negative ρ that weakens: the signed Δρ/|ρ_raw| read "+70 %", a stronger-looking number
        (-0.5, -0.15, 0.35, -0.35, -70.0),
        (-0.5, -0.85, -0.35, 0.35, 70.0),  # and one that strengthens read "−70 %"
        (0.4, 0.6, 0.2, 0.2, 50.0),
        (0.4, -0.1, -0.5, -0.3, -75.0),  # a sign flip: its strength falls by three quarters
    ],
)
def test_the_rho_change_in_percent_is_of_its_strength(
    rho_raw: float, rho_delta: float, change: float, abs_change: float, abs_pct: float
) -> None:
    from gatetrace.analysis.protocol import DELTA_CHANGE_KEYS, delta_change_row, sign_change_note

    row = delta_change_row(4, 2.0, 1.5, rho_raw, rho_delta)
    assert list(row) == list(DELTA_CHANGE_KEYS)
    assert row["n"] == 4 and row["dtw_change_pct"] == pytest.approx(-25.0)
    assert row["rho_change"] == pytest.approx(change)
    assert row["abs_rho_change"] == pytest.approx(abs_change)
    assert row["abs_rho_change_pct"] == pytest.approx(abs_pct)
    assert "rho_change_pct" not in row  # (the signed percentage is gone, not kept beside)
    flips = rho_raw * rho_delta < 0
    assert sign_change_note(row) == (
        f"ρ changes sign ({rho_raw:+.3f} raw, {rho_delta:+.3f} delta)" if flips else ""
    )
    zero = delta_change_row(4, 0.0, 1.5, 0.0, 0.2)
    assert isinstance(zero["dtw_change_pct"], Undefined)
    assert zero["abs_rho_change_pct"].reason.startswith("|mean ρ raw| 0 is below 0.1")


def test_trajectories_without_a_p_net_of_time_are_a_note() -> None:
    """A trajectory whose observation is monotone in time has no ρ net of time nor its p*:
    Table 3's mean and pooled test net of time are over the others, and its notes say how
    many are left out and why."""
    tr = synthetic_traces(3, 60, seed=5)
    s = tr.slices()[tr.trajectory_ids()[0]]
    g = tr.meta.groups["distance"]
    tr.obs[s, g.slice] = np.linspace(1.0, 0.1, s.stop - s.start)[:, None]
    res = analyze_traces(tr, AnalysisConfig(delta_categories=()))
    dist = res.summary["raw"]["distance"]
    assert dist["n_defined"] == 3
    assert dist["notes"] == [
        "1 trajectory: p* net of time undefined (the observation of 'distance' is monotone in "
        "time: nothing of it is left net of time)"
    ]
    mine = [r for r in res.alignment if (r["mode"], r["category"]) == ("raw", "distance")]
    assert sum(isinstance(r["p_net_time"], float) for r in mine) == 2


@pytest.fixture(scope="module")
def small():
    """Three short trajectories, the second too short for the one-second delta (12 steps,
    n = 10), with a planted wind and distance relation; analysed with the defaults."""
    tr = synthetic_traces(3, [40, 12, 33], seed=5, lags={"wind": 2, "distance": 0})
    return tr, analyze_traces(tr)


def _by_hand(tr, tid: int, category: str, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """The (share, observation) pair of SPEC §8 written out: the group's share column against
    its observation columns (the value of a 1-D group, the Euclidean norm of a vector one),
    or against ‖o_t − o_{t−n}‖ for t ≥ n, n the steps per second."""
    s = tr.slices()[tid]
    g = tr.meta.groups[category]
    p = tr.shares[s, tr.meta.groups.names.index(category)].astype(np.float64)
    o = tr.obs[s, g.slice].astype(np.float64)
    if mode == "raw":
        return p, (o[:, 0] if g.size == 1 else np.linalg.norm(o, axis=1))
    n = tr.meta.steps_per_second
    return p[n:], np.linalg.norm(o[n:] - o[:-n], axis=1)


def test_each_alignment_is_dtw_python_and_scipy_on_the_groups_own_series(small) -> None:
    """Every defined alignment row against the reference libraries on the pair built by hand:
    DTW of dtw-python (symmetric1, |·| cost) on the z-normalized (population std) series over
    its path length, its path for the example trajectory, and SciPy's Spearman ρ (and, above
    8 samples, its p) at the same steps."""
    import dtw as dtwpy
    from scipy.stats import spearmanr

    tr, res = small
    checked = 0
    for r in res.alignment:
        if r["undefined"]:
            continue
        p, x = _by_hand(tr, r["trajectory"], r["category"], r["mode"])
        ref = dtwpy.dtw(
            (p - p.mean()) / p.std(), (x - x.mean()) / x.std(), step_pattern=dtwpy.symmetric1
        )
        assert r["n"] == p.size and r["path_length"] == len(ref.index1)
        assert r["dtw"] == pytest.approx(ref.distance / len(ref.index1), rel=1e-12)
        sp = spearmanr(p, x)
        assert r["rho"] == pytest.approx(sp.statistic, abs=1e-12)
        if r["n"] > 8:
            assert r["p"] == pytest.approx(sp.pvalue, rel=1e-9)
        if r["trajectory"] == res.meta["example_trajectory"]:
            path = res.examples[f"{r['category']}/{r['mode']}/path"]
            np.testing.assert_array_equal(path, np.column_stack([ref.index1, ref.index2]))
        checked += 1
    # goal, kinematics, wind, position, signal, distance raw in 3, delta in 2 (penalty constant)
    assert checked == 6 * 3 + 6 * 2
    short = [r for r in res.alignment if r["trajectory"] == 1 and r["mode"] == "delta"]
    assert all("needs more than 12" in r["undefined"] for r in short)


def test_table3_and_the_delta_change_by_hand_from_the_rows(small) -> None:
    """Table 3: per category and mode the mean and sample std (ddof 1) of DTW and ρ over the
    trajectories where they are defined, the median p and the count of p < α; the delta
    change: the means over the trajectories where raw and delta are both defined (not the 12
    steps one), ΔDTW % = (DTW_delta − DTW_raw) / DTW_raw × 100 and Δρ = ρ_delta − ρ_raw."""
    import statistics

    _, res = small
    rows = {(r["trajectory"], r["category"], r["mode"]): r for r in res.alignment}
    for mode, tids in (("raw", (0, 1, 2)), ("delta", (0, 2))):
        for cat in ("wind", "distance", "goal"):
            got = res.summary[mode][cat]
            sel = [rows[(t, cat, mode)] for t in tids]
            for key in ("dtw", "rho"):
                v = [r[key] for r in sel]
                assert got[f"{key}_mean"] == pytest.approx(statistics.mean(v), rel=1e-12)
                assert got[f"{key}_std"] == pytest.approx(statistics.stdev(v), rel=1e-12)
            assert got["p_median"] == pytest.approx(statistics.median(r["p"] for r in sel))
            assert got["n_significant"] == sum(r["p"] < 0.05 for r in sel)
            assert got["n_defined"] == len(tids) and got["n_trajectories"] == 3
    for cat in ("wind", "distance"):
        dc = res.delta_change[cat]
        raw = statistics.mean(rows[(t, cat, "raw")]["dtw"] for t in (0, 2))
        delta = statistics.mean(rows[(t, cat, "delta")]["dtw"] for t in (0, 2))
        rho_raw = statistics.mean(rows[(t, cat, "raw")]["rho"] for t in (0, 2))
        rho_delta = statistics.mean(rows[(t, cat, "delta")]["rho"] for t in (0, 2))
        assert dc["n"] == 2 and dc["dtw_raw"] == pytest.approx(raw, rel=1e-12)
        assert dc["dtw_raw"] != pytest.approx(res.summary["raw"][cat]["dtw_mean"], rel=1e-9)
        assert dc["dtw_change_pct"] == pytest.approx((delta - raw) / raw * 100.0, rel=1e-12)
        assert dc["rho_change"] == pytest.approx(rho_delta - rho_raw, abs=1e-12)


def test_band_statistics_pool_every_step_of_every_trajectory(small) -> None:
    """Share band (in %) and uplift statistics over all steps of all trajectories, of the
    shares and gates the trace holds: NumPy's mean and population std on every row, in
    double precision (the float32 shares were multiplied by 100 in float32, off by up to an
    ulp of float32, 4e-9 of the mean)."""
    tr, res = small
    for k, name in enumerate(tr.meta.groups.names):
        p = tr.shares[:, k].astype(np.float64) * 100.0
        u = (tr.gates[:, k].astype(np.float64) - 0.5) / 0.5 * 100.0
        for got, x in ((res.share_stats[name], p), (res.uplift_stats[name], u)):
            assert got["mean"] == pytest.approx(x.mean(), rel=1e-12)
            assert got["std"] == pytest.approx(x.std(), rel=1e-12)
            assert got["cv_pct"] == pytest.approx(x.std() / abs(x.mean()) * 100.0, rel=1e-12)
            assert (got["min"], got["max"]) == (x.min(), x.max())
            assert got["range"] == pytest.approx(x.max() - x.min(), rel=1e-12)


def test_a_one_step_trajectory_is_undefined_with_reasons_not_an_error(tmp_path: Path) -> None:
    """A trajectory of one step (a collision at the first step) has no alignment and no
    correlation structure of its own: each is undefined with a reason that counts its step
    ("1 step", not "1 steps"); its step still counts in the pooled statistics, and the
    results are written and read back. Traces of one such trajectory alone too."""
    import warnings

    tr = synthetic_traces(3, [1, 30, 2], seed=4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = analyze_traces(tr)
    mine = {
        (r["category"], r["mode"]): r["undefined"] for r in res.alignment if r["trajectory"] == 0
    }
    assert mine[("wind", "raw")] == "priority share of 'wind' has 1 sample, at least 3 are needed"
    assert mine[("wind", "delta")] == (
        "the trajectory has 1 step; the one-second delta (n = 10) needs more than 12"
    )
    assert res.correlation["per_trajectory"]["0"]["mac"] == Undefined(
        "correlation structure needs at least 3 steps, got 1"
    )
    assert res.summary["raw"]["wind"]["n_defined"] == 1
    assert res.share_stats["wind"]["mean"] == pytest.approx(
        tr.shares[:, 2].astype(np.float64).mean() * 100.0, rel=1e-12
    )  # (all 33 steps)
    write_results(res, tmp_path / "a")
    load_results(tmp_path / "a", tr)
    alone = analyze_traces(synthetic_traces(1, [1], seed=4))
    assert isinstance(alone.correlation["mac"], Undefined)
    assert all(r["undefined"] for r in alone.alignment)
    assert isinstance(alone.delta_change["wind"]["dtw_change_pct"], Undefined)
    write_results(alone, tmp_path / "b")
    load_results(tmp_path / "b")


def test_a_grouping_of_one_group_has_no_alignment() -> None:
    """With one group the share g / (g + ε) is 1 but for its last float32 digits: the
    alignment of those digits with the observation was computed and reported (a z-normalised
    DTW of rounding, a rank correlation of a few tied levels). It is undefined, with the
    reason; the share statistics are still given."""
    import dataclasses

    from gatetrace.analysis.protocol import ONE_GROUP
    from gatetrace.groups import GroupSpec

    one = GroupSpec.from_sizes(["all"], [3])
    tr = synthetic_traces(3, 60, seed=1, groups=one, lags={})
    rng = np.random.default_rng(0)
    gates = rng.uniform(0.2, 0.9, size=(tr.n_rows, 1)).astype(np.float32)
    shares = (gates / (gates + np.float32(1e-6))).astype(np.float32)
    assert np.ptp(shares) > 0  # (the rounding varies: a series that is not constant)
    res = analyze_traces(dataclasses.replace(tr, gates=gates, shares=shares))
    assert res.alignment and all(r["undefined"] == ONE_GROUP.reason for r in res.alignment)
    assert "ranks no priority" in ONE_GROUP.reason
    assert res.share_stats["all"]["mean"] == pytest.approx(100.0, abs=1e-3)


def _rows(tr, order: np.ndarray):
    """``tr`` (traces) with its rows in ``order``."""
    import dataclasses

    def take(v):
        if isinstance(v, np.ndarray):
            return v[order]
        return {k: x[order] for k, x in v.items()} if isinstance(v, dict) else v

    return dataclasses.replace(
        tr, **{f.name: take(getattr(tr, f.name)) for f in dataclasses.fields(tr)}
    )


def test_traces_in_memory_with_rows_out_of_order_are_refused() -> None:
    """Traces made in memory step by step (every trajectory's step 0, then every step 1, …)
    were analysed with each trajectory's slice a mix of all of them; a trace file refuses such
    rows when read, and the protocol now does too."""
    tr = synthetic_traces(2, 30, seed=1)
    assert analyze_traces(tr).alignment
    step_major = _rows(tr, np.lexsort((tr.trajectory, tr.step)))
    with pytest.raises(GatetraceError, match="traces: rows are not sorted by trajectory"):
        analyze_traces(step_major)
    swapped = np.arange(tr.n_rows)
    swapped[[3, 4]] = [4, 3]
    with pytest.raises(GatetraceError, match="trajectory 0 has steps that are not 0, 1, 2"):
        analyze_traces(_rows(tr, swapped))


def test_traces_in_memory_that_no_trace_file_could_hold_are_refused() -> None:
    """Observations narrower than the groups were sliced short without a word (NumPy slicing
    past the end), and shares written by hand from other numbers than the gates were analysed
    as they were: the protocol runs the trace file's own checks on traces made in memory."""
    tr = synthetic_traces(2, 30, seed=1)
    narrow = dataclasses.replace(tr, obs=tr.obs[:, :-1])
    with pytest.raises(
        GatetraceError, match=r"traces: obs has shape \(60, 15\), expected \(60, 16\)"
    ):
        analyze_traces(narrow)
    shares = tr.shares.copy()
    shares[5, 0] *= 0.5
    with pytest.raises(GatetraceError, match=r"traces: the shares at row 5 .* not the gates"):
        analyze_traces(dataclasses.replace(tr, shares=shares))


def test_two_analyses_written_into_one_folder_at_once_are_never_mixed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, race
) -> None:
    # each file was atomic, the set not: two writers at once left the tables of one beside
    # the analysis.json of the other, which read as a finished analysis
    import gatetrace.analysis.protocol as protocol

    one, two = (analyze_traces(synthetic_traces(2, 60, seed=s)) for s in (4, 5))
    write_results(two, tmp_path / "alone")
    out = tmp_path / "out"
    write = protocol.atomic_write_text

    def slow_write(target, text):  # (the first writer pauses after its first file)
        write(target, text)
        race.pause()

    monkeypatch.setattr(protocol, "atomic_write_text", slow_write)
    assert race.run(lambda: write_results(one, out), lambda: write_results(two, out)) == []
    alone = {p.name: p.read_bytes() for p in (tmp_path / "alone").iterdir()}
    assert {p.name: p.read_bytes() for p in out.iterdir()} == alone  # (the second's, whole)


def test_examples_npz_holds_the_documented_keys_dtypes_and_shapes(planted, tmp_path: Path) -> None:
    """docs/analysis.md's examples.npz row named priority, observation, steps and path only:
    it did not name the `trajectory` entry, nor say that priority is a fraction, which steps a
    delta has, or that an undefined alignment has no arrays."""
    tr, res = planted
    write_results(res, tmp_path)
    with np.load(tmp_path / "examples.npz") as z:
        arrays = {k: z[k] for k in z.files}
    ex = res.meta["example_trajectory"]
    assert arrays.pop("trajectory").tolist() == [ex]
    t = tr.slices()[ex].stop - tr.slices()[ex].start
    n = tr.meta.steps_per_second
    defined = {f"{r['category']}/{r['mode']}" for r in res.alignment
               if r["trajectory"] == ex and not r["undefined"]}  # fmt: skip
    assert {k.rsplit("/", 1)[0] for k in arrays} == defined and "penalty/raw" not in defined
    for key in defined:
        p, o, s, path = (arrays[f"{key}/{a}"] for a in ("priority", "observation", "steps", "path"))
        assert p.dtype == o.dtype == np.float64 and s.dtype == path.dtype == np.int64
        assert p.ndim == 1 and p.shape == o.shape == s.shape and path.shape[1] == 2
        first = n if key.endswith("/delta") else 0
        assert s.tolist() == list(range(first, t))
        assert 0 <= p.min() and p.max() < 1  # (a fraction, not %)
        assert path.min() >= 0 and path.max() < p.size


def test_share_and_uplift_stats_csv_are_in_percent(planted, tmp_path: Path) -> None:
    """docs/analysis.md's output table gave share_stats.csv's columns without their unit: the
    values are % (a mean share of 0.14 reads 14), as analysis.json's share_stats_pct."""
    tr, res = planted
    write_results(res, tmp_path)
    share = {r["category"]: r for r in csv.DictReader((tmp_path / "share_stats.csv").open())}
    uplift = {r["category"]: r for r in csv.DictReader((tmp_path / "uplift_stats.csv").open())}
    for k, name in enumerate(tr.meta.groups.names):
        want = 100.0 * np.asarray(tr.shares[:, k], dtype=np.float64)
        assert float(share[name]["mean"]) == pytest.approx(want.mean())
        assert float(share[name]["max"]) == pytest.approx(want.max())
        up = (np.asarray(tr.gates[:, k], dtype=np.float64) - 0.5) / 0.5 * 100.0
        assert float(uplift[name]["min"]) == pytest.approx(up.min())


def test_an_example_trajectory_not_in_many_traces_lists_a_few_ids() -> None:
    # (of hundreds of trajectories, the error listed every id)
    from gatetrace.analysis.protocol import AnalysisConfig, analyze_traces
    from gatetrace.trace.synthetic import synthetic_traces

    tr = synthetic_traces(12, 8, seed=0)
    with pytest.raises(GatetraceError) as e:
        analyze_traces(tr, AnalysisConfig(example_trajectory=99))
    assert str(e.value) == (
        "example trajectory 99 is not in the traces [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, … (12 in all)]"
    )
