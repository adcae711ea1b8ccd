"""Follow-ups of a review of the faithfulness check, the sensor-fault monitor and the report's
wording of the pooled test."""

from __future__ import annotations

import copy
import csv
import io
import json
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.analysis import analyze_traces
from gatetrace.report.report import Report, _summary
from gatetrace.trace.synthetic import synthetic_traces


def _summary_paragraph(tr: Any, name: str = "v") -> tuple[str, dict[str, Any]]:
    data = json.loads(json.dumps(analyze_traces(tr).to_dict()))
    rep = Report("t")
    _summary(rep, {name: tr}, {name: (data, None)})
    return next(b[1] for b in rep.blocks if b[0] == "p" and f"**{name}**" in b[1]), data


def _wind_signs(data: dict[str, Any]) -> tuple[int, int]:
    """(raw wind flights of the pooled sign, raw wind flights pooled), from the rows."""
    z = data["summary"]["raw"]["wind"]["z_pooled"]
    rows = [r for r in data["alignment"] if (r["mode"], r["category"]) == ("raw", "wind")]
    rhos = [r["rho"] for r in rows if isinstance(r["p_eff"], float)]
    return sum(np.sign(v) == np.sign(z) for v in rhos), len(rhos)


def _one_strong_flight(n_weak: int, lags: dict[str, int] | None = None) -> Any:
    """Flight 0 with a strong positive wind relation; ``n_weak`` others whose wind share is
    noise with a faint negative relation (``lags``: the relations planted in every flight
    before, the wind's among them)."""
    tr = synthetic_traces(1 + n_weak, 200, seed=3, lags=lags or {"wind": 0}, gain=6.0,
                          steps_per_second=2)  # fmt: skip
    k = tr.meta.groups.names.index("wind")
    rng = np.random.default_rng(0)
    for tid, s in tr.slices().items():
        if tid:
            g = tr.gates[s, k]
            tr.gates[s, k] = 0.5 + 0.002 * (0.5 - g) + 0.1 * rng.standard_normal(g.size)
    tr.shares[:] = tr.gates / (tr.gates.sum(axis=1, keepdims=True) + 1e-6)
    return tr


def test_one_strong_flight_is_not_said_to_make_a_relation_recur_with_one_sign():
    """The signed Stouffer test does not check that the flights' signs agree: one strong flight
    against four weak ones of the other sign pooled to q < 0.05, and the summary said the
    relation "recurs with one sign from flight to flight"."""
    para, data = _summary_paragraph(_one_strong_flight(4))
    same, n = _wind_signs(data)
    assert n == 5 and same <= 2 and data["summary"]["raw"]["wind"]["q_pooled"] < 0.05
    assert "wind (raw, mean ρ +" in para, para
    assert f"the pooled sign in {same} of 5 flights)" in para, para
    assert "recurs with one sign from flight to flight" not in para, para
    assert (
        "wind (raw) has the pooled sign in at most half of its flights, so it is not shown to "
        "recur with one sign" in para
    ), para


def test_the_summary_tells_a_relation_that_recurs_from_one_that_one_flight_carries():
    para, _ = _summary_paragraph(_one_strong_flight(4, {"wind": 0, "distance": 0}))
    assert "distance (raw, mean ρ +" in para and "the pooled sign in 5 of 5 flights)" in para
    assert (
        ": distance (raw) recurs with one sign from flight to flight; wind (raw) has the pooled "
        "sign in at most half of its flights, so it is not shown to recur with one sign" in para
    ), para


def test_a_relation_of_one_sign_in_every_flight_still_recurs_and_says_how_many():
    tr = synthetic_traces(3, 200, seed=3, lags={"wind": 0}, gain=3.0, steps_per_second=2)
    para, data = _summary_paragraph(tr)
    assert _wind_signs(data) == (3, 3)
    assert "the pooled sign in 3 of 3 flights)" in para, para
    assert "the relation recurs with one sign from flight to flight." in para, para


@pytest.fixture(scope="module")
def explained() -> Any:
    from gatetrace.explain import ExplainConfig, explain
    from test_explain import recorded, small_policy

    policy = small_policy()
    return explain(policy, recorded(policy, lengths=(12, 9)), ExplainConfig(ig_steps=2))


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=8), st.integers(0, 2**32 - 1))
def test_effects_csv_reads_back_as_the_measured_numbers(explained: Any, tvs, seed) -> None:
    """effects.csv wrote 9 significant digits: TVs very near 1 all read "1", and a rank
    correlation recomputed from the file was not explain's own (0.143 against 0.166 for a
    quick-pipeline trace's goal)."""
    from scipy.stats import spearmanr

    from gatetrace.explain.run import _tables

    ex = copy.copy(explained)
    rng = np.random.default_rng(seed)
    tv = rng.choice(np.array([*tvs, 1.0 - 1e-12, 1.0 - 3e-12, 1.0 - 2e-16]), size=ex.tv.shape)
    ex.tv = tv
    rows = list(csv.DictReader(io.StringIO(_tables(ex)["effects.csv"])))
    blocks = {"share": ex.shares, "tv": ex.tv, "kl": ex.kl, "dvalue": ex.dvalue, "ig": ex.ig}
    for prefix, want in blocks.items():
        got = np.array([[float(r[f"{prefix}_{g}"]) for g in ex.groups] for r in rows])
        np.testing.assert_array_equal(got, want)
    k = ex.groups.index("goal")
    got = np.array([float(r["tv_goal"]) for r in rows])
    assert spearmanr(got, ex.shares[:, k])[0] == spearmanr(tv[:, k], ex.shares[:, k])[0]


def test_too_few_groups_compared_says_so_and_names_those_left_out() -> None:
    """A trace of one step is its own mean baseline, so every group is left out of the rank
    agreement across groups; its reason read "the groups' mean shares has 0 samples"."""
    from gatetrace.explain import explain
    from test_explain import recorded, small_policy

    policy = small_policy()
    ex = explain(policy, recorded(policy, lengths=(1,)))
    pooled = ex.comparison["across_groups"]["pooled"]["ablation"]
    why = pooled["rho_of_means"].reason
    assert why.startswith(
        "0 groups compared, and a rank correlation across groups needs at least 3"
    )
    assert "left out, their columns equal to the baseline at every step: goal, kinematics" in why
    assert pooled["rho_mean"].reason == why
    rows = ex.comparison["across_groups"]["per_trajectory"]
    assert all(r["rho"].reason == why for r in rows)
    assert "samples" not in why


def test_the_clean_rates_after_the_fault_count_the_clean_flights_that_reach_its_start():
    """A detection's rate counts the faulty flights that reach the fault's start; its clean
    counterparts counted every clean flight, those that ended before the start too (which
    cannot alarm after it), so the clean rate read lower than the detection's rule gives."""
    import dataclasses

    from gatetrace.analysis.monitor import MonitorConfig, compare_traces

    clean = synthetic_traces(2, [200, 50], seed=1, steps_per_second=2)  # (the 2nd ends at 25 s)
    sl = clean.slices()[0]
    clean.shares[sl.start + 100 : sl.stop, 2] *= 0.5  # (the wind's share halves at 50 s)
    faulty = dataclasses.replace(clean, shares=clean.shares.copy())
    wind = compare_traces(clean, faulty, 50.0, ["wind"], MonitorConfig(cusum_h=8.0))["summary"][
        "wind"
    ]
    assert wind["reached"] == 1 and wind["detection_rate"] == 1.0
    assert wind["clean_alarm_after_start_rate"] == 1.0  # (it read 0.5: 1 of 2)
    assert wind["clean_rho_undefined_rate"] == 0.0


def test_the_agreement_and_alignment_csvs_read_back_as_explains_own_p_values(explained) -> None:
    # (their p, p*, q* and p* net of time were written to 6 significant digits, while the
    # analysis' CSVs and effects.csv read back as the numbers computed)
    from gatetrace.analysis.undefined import Undefined
    from gatetrace.explain.run import _tables

    tables = _tables(explained)
    rows = list(csv.DictReader(io.StringIO(tables["alignment.csv"])))
    want = explained.comparison["over_time"]["rows"]
    assert len(rows) == len(want) > 0
    checked = 0
    for got, row in zip(rows, want, strict=True):
        for c in ("rho", "rho_net_time", "p", "n_eff", "p_eff", "q_eff", "p_net_time"):
            if isinstance(row[c], Undefined):
                assert got[c] == "undefined"
            else:
                assert float(got[c]) == row[c], (c, got[c], row[c])
                checked += 1
    assert checked > 0
    rows = list(csv.DictReader(io.StringIO(tables["agreement.csv"])))
    for got, row in zip(rows, explained.comparison["across_groups"]["per_trajectory"], strict=True):
        if not isinstance(row["p"], Undefined):
            assert float(got["p"]) == row["p"]


def test_a_trace_with_no_defined_alignment_says_so_in_one_sentence() -> None:
    # (it read "Of its 0 defined alignments, 0 have p < 0.05, … the 0 tests at once", then a
    # pooled test of 0 categories)
    from gatetrace.trace.synthetic import synthetic_traces

    para, _ = _summary_paragraph(synthetic_traces(2, [2, 2]))
    assert "None of its alignments is defined, so none is tested. Not testable: goal (" in para
    assert "Of its" not in para and "Pooled over" not in para and "Net of time" not in para
    para, _ = _summary_paragraph(synthetic_traces(2, 60, seed=1))
    assert "Of its" in para and "None of its alignments" not in para
