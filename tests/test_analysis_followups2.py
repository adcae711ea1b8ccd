"""Follow-ups of a review of the analysis protocol and the report against their definitions."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.analysis import analyze_traces
from gatetrace.analysis.correlation import correlation_structure
from gatetrace.report.report import Report, _summary
from gatetrace.trace.synthetic import synthetic_traces


def _summary_paragraph(tr: Any, name: str = "v") -> str:
    data = json.loads(json.dumps(analyze_traces(tr).to_dict()))
    rep = Report("t")
    _summary(rep, {name: tr}, {name: (data, None)})
    return next(b[1] for b in rep.blocks if b[0] == "p" and f"**{name}**" in b[1])


def test_the_summary_does_not_say_a_relation_of_one_trajectory_recurs_from_flight_to_flight():
    """With one trajectory the pooled test of a cell is that flight's p* alone: the summary
    said the relations that held "recur with one sign from flight to flight"."""
    tr = synthetic_traces(1, 200, seed=3, lags={"wind": 0}, gain=3.0, steps_per_second=2)
    para = _summary_paragraph(tr)
    assert "wind (raw, mean ρ +" in para and ", one trajectory)" in para, para
    assert "recurs with one sign from flight to flight" not in para, para
    assert "on one trajectory's p* alone, so no relation is shown to recur" in para, para


def test_the_summary_keeps_recurrence_for_relations_pooled_over_several_trajectories():
    tr = synthetic_traces(3, 200, seed=3, lags={"wind": 0}, gain=3.0, steps_per_second=2)
    para = _summary_paragraph(tr)
    assert "wind (raw, mean ρ +" in para, para
    assert "one trajectory" not in para, para
    assert (
        "hold at q < 0.05: the relation recurs with one sign from flight to flight." in (para)
        or "holds at q < 0.05: the relation recurs with one sign from flight to flight." in para
    )


def test_the_summary_names_categories_testable_raw_but_on_no_one_second_delta():
    """Flights no longer than the delta's n + 2 steps have no delta alignment at all; the
    summary named the raw categories that cannot be tested and said nothing of the delta."""
    tr = synthetic_traces(2, [3, 4], seed=5, steps_per_second=2)
    para = _summary_paragraph(tr)
    want = (
        "Not testable on the one-second delta: goal, kinematics, wind, position, signal, "
        "distance (the trajectory has 3 steps; the one-second delta (n = 2) needs more than 4: "
        "1 of 2; the trajectory has 4 steps; the one-second delta (n = 2) needs more than 4: "
        "1 of 2)."
    )
    assert want in para, para
    assert "Not testable: penalty (observation of 'penalty' is constant: 2 of 2)." in para
    # flights long enough for the delta: no such sentence (the penalty's delta is untestable
    # raw too, so it is named once, above)
    long = _summary_paragraph(synthetic_traces(2, [12, 14], seed=5, steps_per_second=2))
    assert "one-second delta:" not in long, long


def test_a_trace_of_one_step_is_not_said_to_have_constant_gates():
    """One step cannot show whether gates vary: the summary called a gated policy's one-step
    trace ungated ("its gates are constant (no gating) … the baseline of the others")."""
    para = _summary_paragraph(synthetic_traces(1, 1, seed=0))
    assert "no gating" not in para and "baseline" not in para, para
    assert "Not testable: goal (priority share of 'goal' has 1 sample" in para, para
    # an ungated policy's gates (1 on every step of two) still are
    tr = synthetic_traces(1, 2, seed=0)
    tr.gates[:] = 1.0
    tr.shares[:] = 1.0 / 7
    assert "its gates are constant (no gating)" in _summary_paragraph(tr)


def test_the_summary_says_which_relation_net_of_time_rests_on_one_trajectory():
    """Two flights of 3 steps have a p* but no ρ net of time (it needs 4 samples): the test
    net of time of the third alone was named beside those pooled over several, alike."""
    tr = synthetic_traces(3, [3, 3, 200], seed=3, lags={"wind": 0}, gain=3.0, steps_per_second=2)
    para = _summary_paragraph(tr)
    net = para[para.index("Net of time (") :]
    assert "wind (raw, net of time +" in net and ", one trajectory)" in net, para
    pooled = para[para.index("Pooled over") : para.index("Net of time (")]
    assert "wind (raw, mean ρ +" in pooled and "one trajectory" not in pooled, para


def test_an_example_trajectory_of_one_step_gets_a_sentence_not_blank_figures_6_7(tmp_path):
    """A line of one point draws nothing: Figures 6–7 of a one-step example trajectory were
    blank axes in the report."""
    from gatetrace.report import write_trace_report
    from gatetrace.trace import write_traces

    path = tmp_path / "short.parquet"
    write_traces(path, synthetic_traces(2, [1, 1], seed=0))
    out = tmp_path / "rep"
    write_trace_report([path], out)
    md = (out / "report.md").read_text()
    assert "Figures 6–7 are not drawn for short: its example trajectory 0 has one step" in md
    assert not list((out / "figures").glob("fig06_*")) and "fig07_" not in md


@pytest.mark.parametrize("shape", [(10, 3), (10, 1), (10,)])
def test_correlation_structure_refuses_gates_that_do_not_match_the_names(shape):
    """Gates of 3 columns under the names of 2 gave a 3 × 3 structure named by 2 (a wrong
    result without a word); a 1-D array failed in unpacking its shape."""
    gates = np.random.default_rng(0).random(shape)
    with pytest.raises(ValueError, match=r"correlation_structure expects gates \[T, 2\], got"):
        correlation_structure(gates, ("a", "b"))


def test_a_warping_path_that_cannot_fit_in_memory_is_one_error_before_it_is_allocated(
    monkeypatch,
):
    """The path pass keeps a byte per cell of the band (a flight of 10⁵ steps unwindowed: 9.3
    GiB a pair); it was allocated whatever the memory, an out-of-memory kill or numba's
    failed allocation as a traceback."""
    import gatetrace.analysis.dtw as D
    from gatetrace.errors import GatetraceError

    monkeypatch.setattr(D, "_physical_memory", lambda: 5_000)
    a = np.sin(np.arange(100.0) / 7)
    with pytest.raises(GatetraceError, match=r"series of 100 and 100 steps keeps a byte per cell"):
        D.dtw(a, a[::-1].copy())
    assert D.dtw(a, a[::-1].copy(), window=10).path.shape[1] == 2  # 100 × 21 bytes fit
    # the protocol refuses before any DTW, naming the window that narrows it
    tr = synthetic_traces(2, 100, seed=0, steps_per_second=2)
    called = []
    monkeypatch.setattr("gatetrace.analysis.protocol.dtw_batch", lambda *a, **k: called.append(1))
    with pytest.raises(GatetraceError, match=r"Sakoe–Chiba window .*analyze --window R, Analy"):
        analyze_traces(tr)
    assert not called


def test_the_example_paths_are_computed_as_many_at_once_as_fit_in_memory(monkeypatch):
    """Every example pair at once was checked against the memory: pairs that fit one by one
    (a band of 100 × 100 bytes each, 15,000 bytes of memory) were refused on 2 threads; now
    as many are computed at once as fit."""
    import gatetrace.analysis.dtw as D

    monkeypatch.setattr(D, "_physical_memory", lambda: 25_000)
    assert D.path_workers([(100, 100)] * 8, None, 16) == 2
    assert D.path_workers([(100, 100)] * 8, 10, 16) == 11  # 100 × 21 bytes a band
    assert D.path_workers([(100, 100)] * 8, None, 1) == 1
    monkeypatch.setattr(D, "_physical_memory", lambda: 15_000)
    assert D.path_workers([(100, 100)] * 8, None, 16) == 1
    monkeypatch.setattr("gatetrace.analysis.protocol.nb.get_num_threads", lambda: 2)
    res = analyze_traces(synthetic_traces(2, 100, seed=0, steps_per_second=2))
    assert res.examples["trajectory"].size == 1 and any(k.endswith("path") for k in res.examples)


def test_a_p_that_underflows_is_the_floor_and_never_prints_as_zero() -> None:
    """Student's t p of a long near-monotone pair underflowed to 0.0 (so did 2/Γ(N + 1) at
    |ρ| = 1 from N ≈ 171, and the pooled p of a large Z), and the report printed "0.000"."""
    from gatetrace.analysis.alignment import (
        P_FLOOR,
        format_p,
        spearman,
        spearman_net_of_time_all,
        stouffer_signed,
    )

    x = np.arange(3000.0)
    y = x + np.random.default_rng(0).normal(0.0, 30.0, x.size)
    rho, p = spearman(x, y)
    assert rho > 0.999 and p == P_FLOOR
    assert spearman(x, x)[1] == P_FLOOR  # the exact 2/N! at |ρ| = 1
    a = np.random.default_rng(1).normal(size=x.size)  # (white noise: N* near N)
    assert spearman_net_of_time_all(a, a + 0.01 * y / y.max(), x)[1] == P_FLOOR
    assert stouffer_signed([0.9] * 50, [1e-30] * 50)[1] == P_FLOOR
    assert format_p(p) == format_p(0.0) == "≤ 2.2e-308"
    assert format_p(P_FLOOR * 2) != "≤ 2.2e-308" and format_p(1e-300) == "1e-300"


def test_one_constant_gate_leaves_the_others_correlation_statistics_defined(tmp_path) -> None:
    """One constant gate made MAC, DI, the PC1 ratio and the residualized structure undefined
    for every pair; they are those of the gates that vary, with the constant one named."""
    from gatetrace.analysis.protocol import load_results, write_results
    from gatetrace.groups import GroupSpec

    rng = np.random.default_rng(0)
    g = rng.random((200, 4))
    g[:, 3] = g[:, 0] + 0.3 * g[:, 3]
    g4 = g.copy()
    g4[:, 1] = 1.0
    names = ("a", "b", "c", "d")
    s, sub = (
        correlation_structure(g4, names),
        correlation_structure(g[:, [0, 2, 3]], ("a", "c", "d")),
    )
    for k in ("mac", "di", "pc1_ratio", "residual_mac", "residual_di"):
        assert getattr(s, k) == getattr(sub, k), k
    # by hand: MAC over the pairs of a, c, d; PC1 of their Pearson matrix
    r = sub.spearman
    assert s.mac == pytest.approx((abs(r[0, 1]) + abs(r[0, 2]) + abs(r[1, 2])) / 3, abs=1e-15)
    c = np.corrcoef(g[:, [0, 2, 3]], rowvar=False)
    assert s.pc1_ratio == pytest.approx(np.linalg.eigvalsh(c)[-1] / 3)
    assert np.all(np.isnan(s.spearman[1])) and np.all(np.isnan(s.residual_spearman[:, 1]))
    keep = [0, 2, 3]
    assert np.array_equal(s.residual_spearman[np.ix_(keep, keep)], sub.residual_spearman)
    assert s.left_out == ("b",) and s.notes[0].endswith("are of the other 3 gates")
    # all but one gate constant: undefined, as before
    g4[:, 2] = 0.5
    g4[:, 3] = 0.5
    assert "gates b, c, d constant" in correlation_structure(g4, names).mac.reason

    groups = GroupSpec.from_sizes(("wind", "penalty", "distance", "goal"), (3, 2, 1, 1))
    tr = synthetic_traces(2, 40, seed=2, groups=groups)
    tr.gates[:, 1] = 1.0
    tr.shares[:] = tr.gates / (tr.gates.sum(axis=1, keepdims=True) + 1e-8)
    res = analyze_traces(tr)
    assert res.correlation["left_out"] == ["penalty"]
    pts = res.correlation["per_trajectory_summary"]["mac"]
    assert pts["n_defined"] == 2
    assert "2 trajectories: without gate penalty (constant over all steps)" in pts["notes"]
    write_results(res, tmp_path / "a")
    rows = (tmp_path / "a" / "correlation_summary.csv").read_text().splitlines()
    assert rows[1].startswith("mac,0.") and rows[1].endswith(
        ",without gate penalty (constant over all steps)"
    )
    load_results(tmp_path / "a")  # (left_out passes the check of what the report reads)


def test_the_per_trajectory_table_names_a_gate_left_out_in_that_trajectory(tmp_path) -> None:
    """A gate constant in one trajectory is left out of that trajectory's statistics: its row
    of correlation_per_trajectory.csv says so (it had no note)."""
    from gatetrace.analysis.protocol import write_results

    tr = synthetic_traces(2, 30, seed=2)
    tr.gates[tr.slices()[1], 2] = 0.9
    tr.shares[:] = tr.gates / (tr.gates.sum(axis=1, keepdims=True) + 1e-8)
    write_results(analyze_traces(tr), tmp_path / "a")
    rows = (tmp_path / "a" / "correlation_per_trajectory.csv").read_text().splitlines()
    name = tr.meta.groups.names[2]
    assert rows[1].startswith("0,") and rows[1].endswith(",")
    assert rows[2].startswith("1,0.") and rows[2].endswith(
        f",without gate {name} (constant over all steps)"
    )


@pytest.mark.parametrize("rho_raw", [0.001, -0.001, 0.0999, -0.05, 0.0])
def test_the_abs_rho_change_pct_is_undefined_for_a_near_zero_raw_rho(rho_raw: float) -> None:
    """Table 6's Δ|ρ| % divided by a mean raw ρ near 0: +0.001 → +0.155 read +15,400 %."""
    from gatetrace.analysis.protocol import ABS_RHO_PCT_MIN, delta_change_row

    row = delta_change_row(5, 1.0, 0.8, rho_raw, 0.155)
    assert row["abs_rho_change"] == pytest.approx(0.155 - abs(rho_raw))
    why = row["abs_rho_change_pct"]
    assert why.reason.startswith(f"|mean ρ raw| {abs(rho_raw):.3g} is below 0.1"), why
    edge = delta_change_row(5, 1.0, 0.8, -ABS_RHO_PCT_MIN, 0.155)["abs_rho_change_pct"]
    assert edge == pytest.approx(55.0)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31), st.integers(3, 6), st.data())
def test_a_constant_gate_anywhere_leaves_the_statistics_of_the_others(seed, k, data) -> None:
    """Inserting a constant gate at any place changes none of MAC, DI, the PC1 ratio and the
    residualized MAC and DI of the gates that vary."""
    g = np.random.default_rng(seed).random((40, k))
    at = data.draw(st.integers(0, k))
    with_const = np.insert(g, at, data.draw(st.sampled_from([0.0, 0.5, 1.0])), axis=1)
    names = tuple(f"g{i}" for i in range(k))
    a = correlation_structure(g, names)
    b = correlation_structure(with_const, (*names[:at], "c", *names[at:]))
    for key in ("mac", "di", "pc1_ratio", "residual_mac", "residual_di"):
        assert getattr(b, key) == pytest.approx(getattr(a, key), abs=1e-12), key
    assert b.left_out == ("c",)


@pytest.mark.parametrize(
    ("y", "orderings"),
    [
        ([1, 1, 2, 3, 4, 5, 6, 7, 8], 2),  # tie sizes 2, 1, …, 1: one sign only, 2!
        ([1, 1, 2, 3, 4, 5, 6, 7, 7], 2 * 2 * 2),  # 2, 1, …, 1, 2: symmetric, both signs
        ([1, 1, 1, 2, 2, 3, 4, 5, 6], 6 * 2),  # 3, 2, 1, …: one sign, 3! 2!
        ([1, 2, 3, 4, 5, 6, 7, 8, 9], 2),  # no ties: the orderings up and down
    ],
)
def test_the_p_of_a_perfect_rank_order_with_ties_is_the_permutation_p(y, orderings) -> None:
    """At |ρ| = 1 with N ≥ 9 the p was 2 · Π tᵢ! / N! whatever the ties: twice the
    permutation p (counted over all 9! orderings, as the exact p of N ≤ 8 is) where the tie
    sizes are not symmetric, since one sign cannot be perfect."""
    from gatetrace.analysis.alignment import spearman

    a = np.asarray(y, dtype=np.float64)
    for sign in (1.0, -1.0):
        rho, p = spearman(a, sign * a)
        assert rho == sign and p == pytest.approx(orderings / math.factorial(9), rel=1e-12)


def test_figure_8_says_which_constant_gates_its_statistics_leave_out(tmp_path, monkeypatch):
    import matplotlib.axes

    from gatetrace.report import figures as F

    g = np.random.default_rng(0).random((60, 4))
    g[:, 2] = 1.0
    corr = json.loads(json.dumps(correlation_structure(g, ("a", "b", "c", "d")).to_dict()))
    titles: list[str] = []
    real = matplotlib.axes.Axes.set_title
    monkeypatch.setattr(
        matplotlib.axes.Axes, "set_title", lambda ax, t, **kw: titles.append(t) or real(ax, t, **kw)
    )
    F.correlation_figure(corr, "t", tmp_path / "f.png")
    assert len(titles) == 2 and all(t.endswith("\n(without constant c)") for t in titles), titles
