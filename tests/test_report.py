"""The report renders from a small run and holds every figure and table."""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np
import pytest

from gatetrace.env import REWARD_COMPONENTS
from gatetrace.errors import GatetraceError
from gatetrace.groups import GroupSpec
from gatetrace.report import write_report
from gatetrace.trace import write_traces
from gatetrace.trace.synthetic import synthetic_traces
from gatetrace.train.metrics import METRIC_COLUMNS, reward_tags  # the run-folder contract

GROUPS = GroupSpec.from_sizes(("wind", "penalty", "distance"), (3, 2, 1))


def _small_run(root: Path) -> Path:
    rng = np.random.default_rng(0)
    for k, variant in enumerate(("ungated", "constrained", "unconstrained")):
        d = root / "train" / variant
        d.mkdir(parents=True)
        with (d / "metrics.csv").open("w", newline="") as f:
            w = csv.writer(f)
            # (and a trainer's extra columns after the fixed ones: the reward components')
            tags = reward_tags(REWARD_COMPONENTS)
            w.writerow([*METRIC_COLUMNS, *tags])
            for i in range(20):
                rate = min(1.0, i / (10 + 3 * k))
                reward = 10 * rate + rng.normal(0, 0.2)
                w.writerow(
                    [
                        i * 500,
                        i * 7,
                        i,
                        reward,
                        90,
                        1 / (1 + i),
                        0.1,
                        1.0,
                        3e-4,
                        rate,
                        min(1.0, 1.2 * rate),  # the rolling rate leads the cumulative one
                        400,
                        *np.full(len(tags), reward / len(tags)),
                    ]
                )
    tr = synthetic_traces(
        3, 120, seed=4, lags={"wind": 3}, common_mode=0.5, groups=GROUPS, variant="unconstrained"
    )
    write_traces(root / "traces" / "unconstrained.parquet", tr)
    flat = synthetic_traces(2, [80, 81], seed=5, groups=GROUPS, variant="ungated")
    flat.gates[:] = 1.0
    flat.shares[:] = 1.0 / 3
    write_traces(root / "traces" / "ungated.parquet", flat)
    return root


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = _small_run(tmp_path_factory.mktemp("run"))
    write_report(run)
    return run


def test_the_training_figures_captions_say_which_line_is_which(rendered: Path) -> None:
    """Figure 4's caption did not say, as Figure 3's does, that the thin line is per summary
    period and the thick one a moving mean."""
    md = (rendered / "report" / "report.md").read_text()
    for what in ("Cumulative reward", "Value loss"):
        n = 3 if what == "Cumulative reward" else 4
        want = (
            f"*Figure {n}. {what} during training (thin: per summary period; thick: moving mean).*"
        )
        assert want in md, what
    # and the alignment figures' names what panel C prints beside ρ and p
    assert (
        "(C) Spearman scatter with ρ, p, N and, where defined, p*, N* (autocorrelation) and q*"
        in md
    )


def test_every_figure_and_table_is_in_both_documents(rendered: Path) -> None:
    rep = rendered / "report"
    md = (rep / "report.md").read_text()
    html = (rep / "report.html").read_text()
    assert "from 3 training runs and 2 trace files. Definitions" in md  # (was "run(s)")
    figs_md = re.findall(r"!\[[^\]]*\]\((figures/[^)]+\.png)\)", md)
    figs_html = re.findall(r'<img src="(figures/[^"]+\.png)"', html)
    assert figs_md == figs_html
    on_disk = sorted(p.name for p in (rep / "figures").glob("*.png"))
    assert sorted(Path(f).name for f in figs_md) == on_disk
    for f in on_disk:
        assert (rep / "figures" / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    expected = {
        "fig03_reward.png",
        "fig04_value_loss.png",
        "fig05_map_unconstrained.png",
        "fig05_map_ungated.png",
        "fig06_share_unconstrained.png",
        "fig07_uplift_unconstrained.png",
        "fig08_correlation_unconstrained.png",
        "fig_align_unconstrained_wind_raw.png",
        "fig_align_unconstrained_wind_delta.png",
        "fig_align_unconstrained_distance_raw.png",
        "fig_align_unconstrained_distance_delta.png",
    }
    assert set(on_disk) == expected  # penalty is constant per episode: no alignment figure
    for caption in (
        "Table 1. Trace files",
        "Table 2. Observation groups",
        "Table 4. Convergence",
        "Band statistics of the share",
        "Band statistics of the uplift",
        "Correlation summary",
        "CAIR per pair",
        "Correlation statistics per trajectory",
        "Table 5a (unconstrained)",
        "Table 5b (unconstrained)",
        "Table 6 (unconstrained)",
    ):
        assert caption in md and caption in html
    assert "Alignment figure for penalty (raw) not drawn" in md
    # the definitions say how p is had, and what Table 6's Δ|ρ| is
    assert "Spearman p, two-sided: for N ≤ 8 samples the exact permutation p" in md
    assert "Δ|ρ| = |ρ delta| − |ρ raw|, the change of the association's strength" in md
    # Table 1's mean trajectory length is not cut to a whole number (80 and 81 steps: 80.5)
    assert (
        next(line for line in md.splitlines() if line.startswith("| ungated |")).split(" | ")[4]
        == "80.500"
    )
    # an undefined value has its reason beside it: Table 6, the per-trajectory statistics
    row = next(line for line in md.splitlines() if line.startswith("| penalty | 0 |"))
    assert row.rstrip(" |").endswith(
        "no trajectory has both raw and delta alignment of penalty defined"
    )
    ungated = md[md.index("Correlation statistics per trajectory (ungated)") :]
    row = next(line for line in ungated.splitlines() if line.startswith("| mac |"))
    assert row.endswith("| mac is undefined on every trajectory |"), row
    assert "gates of ungated are constant" in md and "Figure 8 is not drawn for ungated" in md
    assert (
        "constant over all steps" in md
    )  # the ungated correlation structure says why it is undefined
    # metadata: seed and package version of each trace file
    row = next(
        line for line in md.splitlines() if line.startswith("| unconstrained | unconstrained")
    )
    assert "| 4 |" in row and "0.1.0" in row
    # Table 4: ungated's cumulative rate stays above 95 % from row 10 (episode 70) on, its
    # rolling rate first reaches 95 % at row 8 (episode 56)
    row = next(line for line in md.splitlines() if line.startswith("| ungated | 9500 |"))
    assert "| 70 | 56 |" in row, row


@pytest.mark.usefixtures("blank_alignment_figures")
def test_convergence_table_takes_the_runs_own_episodes(tmp_path: Path) -> None:
    """A run folder's summary.json gives the exact episodes; rows are used only without it."""
    import json

    run = _small_run(tmp_path / "run")
    summary = {"converged_episode_cumulative": 64, "converged_episode_rolling": 51}
    (run / "train" / "ungated" / "summary.json").write_text(json.dumps(summary))
    unreached = {"converged_episode_cumulative": None, "converged_episode_rolling": 60}
    (run / "train" / "constrained" / "summary.json").write_text(json.dumps(unreached))
    write_report(run)
    md = (run / "report" / "report.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| ungated | 9500 |"))
    assert "| 64 | 51 |" in row, row  # not the rows' 70 and 56
    row = next(line for line in md.splitlines() if line.startswith("| constrained | 9500 |"))
    assert "| not reached | 60 |" in row, row
    assert "from the run's summary.json where it has one, else at the metrics rows" in md
    (run / "train" / "ungated" / "summary.json").write_text('{"episodes": 3}')
    with pytest.raises(GatetraceError, match=r"ungated/summary\.json is not a training summary"):
        write_report(run)


@pytest.mark.usefixtures("blank_alignment_figures")
def test_report_redoes_an_analysis_of_other_settings(tmp_path: Path) -> None:
    """A config given to the report is the one its tables show; without one a finished
    analysis of the trace file is kept as it is."""
    import json

    from gatetrace.analysis import AnalysisConfig

    run = _small_run(tmp_path / "run")
    write_report(run, config=AnalysisConfig(window=5, alpha=0.2))
    meta = json.loads((run / "analysis" / "unconstrained" / "analysis.json").read_text())["meta"]
    assert meta["config"]["window"] == 5 and meta["config"]["alpha"] == 0.2
    md = (run / "report" / "report.md").read_text()
    assert "| p < 0.2 |" in md and "p < 0.05" not in md and "radius 5 steps" in md
    write_report(run)  # no config: the analysis is kept
    meta = json.loads((run / "analysis" / "unconstrained" / "analysis.json").read_text())["meta"]
    assert meta["config"]["alpha"] == 0.2
    write_report(run, config=AnalysisConfig(window=np.int64(5), alpha=0.2))  # the same: kept
    # (a numpy integer window raised "Object of type int64 is not JSON serializable")
    write_report(run, config=AnalysisConfig())  # other settings: redone
    meta = json.loads((run / "analysis" / "unconstrained" / "analysis.json").read_text())["meta"]
    assert meta["config"]["window"] is None and meta["config"]["alpha"] == 0.05
    md = (run / "report" / "report.md").read_text()
    assert "| p < 0.05 |" in md and "no window" in md


@pytest.mark.usefixtures("blank_alignment_figures")
def test_an_analysis_without_this_versions_settings_is_redone(tmp_path: Path) -> None:
    """An analysis of the same trace file recorded by a version without some setting (here
    alpha and delta_of, which came later) is redone rather than read with the key missing."""
    import json

    root, path, data = _reported_analysis(tmp_path)
    del data["meta"]["config"]["alpha"], data["meta"]["config"]["delta_of"]
    path.write_text(json.dumps(data))
    write_report(root)  # was: KeyError 'alpha'
    assert json.loads(path.read_text())["meta"]["config"]["alpha"] == 0.05
    assert "| p < 0.05 |" in (root / "report" / "report.md").read_text()


def test_table_headers_say_their_units(rendered: Path) -> None:
    """Table 5's and 6's DTW columns did not say that they are in standard deviations, the
    band statistics' columns (but CV) that they are in %, Table 4's "steps" which steps."""
    md = (rendered / "report" / "report.md").read_text()
    heads = [line for line in md.splitlines() if line.startswith("| ")]
    for want in (
        "| trace | variant | trajectories | successes | mean steps per trajectory | Δt (s) |",
        "| variant | env steps trained | episodes |",
        "| category | mean (%) | std (%) | CV (%) | min (%) | max (%) | range (%) | note |",
        "| category | DTW mean (σ) | DTW std (σ) | ρ mean | ρ std | ρ net of time, mean "
        "| median p |",
        "| category | trajectories | DTW raw (σ) | DTW delta (σ) | ΔDTW (%) |",
    ):
        assert any(h.startswith(want) for h in heads), want
    assert "DTW distances are in standard deviations (σ) of the z-normalized series." in md


def test_the_definitions_say_what_the_p_values_assume(rendered: Path) -> None:
    """Spearman's p takes the steps of a trajectory as independent samples, which consecutive
    steps are not: the report said nothing, and its count of p < α read as a test at α."""
    md = (rendered / "report" / "report.md").read_text()
    assert "Both p's take the N steps of a trajectory as independent samples" in md
    assert "read 'median p' and the count of p < α as descriptive" in md
    # … and p*, which allows for the autocorrelation, has its definition and its own columns
    assert "p* allows for the autocorrelation: Bartlett's effective number" in md
    heads = [ln for ln in md.splitlines() if ln.startswith("| category | DTW mean")]
    assert heads and all("| median p* (autocorrelation) | p* < 0.05 |" in h for h in heads)
    assert all("| ρ std | ρ net of time, mean | median p |" in h for h in heads)
    # … and q*, the correction for the many tests, with its family's size and its method
    assert "q* corrects for that: the p* of all the analysis' alignments" in md
    import json

    found = sorted((rendered / "analysis").glob("*/analysis.json"))
    assert len(found) == 2
    sizes = []
    for path in found:
        data = json.loads(path.read_text())
        m = data["meta"]["fdr_family_size"]
        assert m == sum(isinstance(r["p_eff"], float) for r in data["alignment"])
        sizes.append(m)
        size = f"{m} tests" if m else "no p* defined"
        want = (
            f"| p* < 0.05 | q* < 0.05 (Benjamini–Hochberg, {size}) | pooled p* (signed Stouffer "
            "over trajectories) | pooled q* | pooled q* net of time | defined |"
        )
        assert sum(want in h for h in heads) >= 1, (want, heads)
    assert max(sizes) > 0  # (the ungated traces' shares are constant: no test at all)


def test_the_summary_opens_the_report_with_each_variants_findings(rendered: Path) -> None:
    """The summary's counts are those of each analysis: the alignments below α at p, p* and q*,
    the findings (q* < α) by category and mode, the largest mean shares and the categories
    that cannot be tested."""
    import json

    md = (rendered / "report" / "report.md").read_text()
    assert md.index("## Summary") < md.index("## Run metadata")
    summary = md[md.index("## Summary") : md.index("## Run metadata")]
    paras = {ln.split("**")[1]: ln for ln in summary.splitlines() if ln.startswith("**")}
    assert set(paras) == {"unconstrained", "ungated"}
    assert "its gates are constant (no gating)" in paras["ungated"]
    para = paras["unconstrained"]
    data = json.loads((rendered / "analysis" / "unconstrained" / "analysis.json").read_text())
    rows = data["alignment"]
    below = [sum(isinstance(r[k], float) and r[k] < 0.05 for r in rows)
             for k in ("p", "p_eff", "q_eff")]  # fmt: skip
    defined = sum(not r["undefined"] for r in rows)
    assert (
        f"Of its {defined} defined alignments, {below[0]} have p < 0.05, {below[1]} keep it "
        f"allowing for the autocorrelation (p* < 0.05) and {below[2]} once corrected for the "
        f"{data['meta']['fdr_family_size']} tests at once" in para
    ), para
    found = [(r["category"], r["mode"]) for r in rows
             if isinstance(r["q_eff"], float) and r["q_eff"] < 0.05]  # fmt: skip
    assert found  # (the fixture's planted relations hold)
    for c, mode in set(found):
        n = found.count((c, mode))
        assert f"{c} ({mode}) in {n} of " in para, (c, mode, para)
    pooled = [(m, c, x) for m, cats in data["summary"].items() for c, x in cats.items()
              if isinstance(x["q_pooled"], float)]  # fmt: skip
    assert f"(signed Stouffer on their p*, the {len(pooled)} categories and modes" in para
    for m, c, x in pooled:
        net = x["rho_net_time_mean"]
        net = f"net of time {net:+.2f}" if isinstance(net, float) else "net of time undefined"
        # (with the count of the flights of the pooled sign where two or more are pooled)
        held = any(
            f"{c} ({m}, mean ρ {x['rho_mean']:+.2f}, {net}{end}" in para
            for end in (")", ", one trajectory)", ", the pooled sign in ")
        )
        assert held == (x["q_pooled"] < 0.05), (m, c, x["q_pooled"], para)
    # … and the same test net of time: which cells hold once each series' trend is taken out
    net_held = []
    for m, c, x in pooled:
        q = x["q_pooled_net_time"]
        if isinstance(q, float) and q < 0.05:
            net_held.append(f"{c} ({m}, net of time {x['rho_net_time_mean']:+.2f})")
    assert "Net of time (the same pooled test on ρ net of time" in para
    assert net_held  # (the fixture's planted relations follow their observation step by step)
    start = para.index("Net of time (the same pooled test")
    for h in net_held:
        assert h in para[start:], (h, para)
    import re

    assert len(re.findall(r"net of time [+-]", para[start:])) == len(net_held), para[start:]
    assert "once the trend is taken out" not in para  # (every cell that holds, holds net)
    means = {c: x["mean"] for c, x in data["share_stats_pct"].items()}
    first = max(means, key=means.get)
    assert f"Largest mean shares: {first} {means[first]:.1f} %" in para
    assert "Not testable: " in para and "penalty (observation of 'penalty' is constant" in para


def test_the_summary_names_what_holds_pooled_but_not_net_of_time(rendered: Path) -> None:
    """A relation that holds pooled but not once each series' trend is taken out is named as
    such; with none left net of time, the summary says that none holds."""
    import json

    from gatetrace.report.report import Report, _summary
    from gatetrace.trace import read_traces

    tr = read_traces(rendered / "traces" / "unconstrained.parquet")
    data = json.loads((rendered / "analysis" / "unconstrained" / "analysis.json").read_text())
    cells = [(m, c, x) for m, cats in data["summary"].items() for c, x in cats.items()
             if isinstance(x["q_pooled"], float)]  # fmt: skip
    assert len(cells) >= 3
    (m0, c0, x0), (m1, c1, x1), (m2, c2, x2) = cells[:3]
    for x, q in ((x0, 0.001), (x1, 0.002), (x2, 0.003)):  # (three that hold pooled, in order)
        x["q_pooled"] = x["q_pooled_net_time"] = q
    for _, _, x in cells[3:]:
        x["q_pooled"] = x["q_pooled_net_time"] = 0.6

    def para() -> str:
        rep = Report("t")
        _summary(rep, {"unconstrained": tr}, {"unconstrained": (data, None)})
        return next(b[1] for b in rep.blocks if b[0] == "p" and "**unconstrained**" in b[1])

    assert "once the trend is taken out" not in para()
    x0["q_pooled_net_time"] = 0.5
    assert f"; {c0} ({m0}) does not, once the trend is taken out." in para()
    x1["q_pooled_net_time"] = 0.9
    got = para()
    assert f"{c2} ({m2}, net of time " in got[got.index("Net of time (") :]
    assert f"; {c0} ({m0}), {c1} ({m1}) do not, once the trend is taken out." in got
    for cats in data["summary"].values():
        for x in cats.values():
            if isinstance(x["q_pooled_net_time"], float):
                x["q_pooled_net_time"] = 0.7
    assert (
        "taken out), none holds at q < 0.05: what holds above does not once the trend is taken out."
        in para()
    )
    # one of each: "1 has", "1 keeps", "1 test" (it read "1 have p < 0.05")
    for i, r in enumerate(data["alignment"]):
        for k in ("p", "p_eff", "q_eff"):
            if isinstance(r[k], float):
                r[k] = 0.01 if i == 0 else 0.5
    data["meta"]["fdr_family_size"] = 1
    assert (
        "1 has p < 0.05, 1 keeps it allowing for the autocorrelation (p* < 0.05) and 1 once "
        "corrected for the 1 test at once" in para()
    )
    data["meta"]["config"]["trend_degree"] = 3  # (an analysis made with --trend-degree 3)
    assert "on ρ net of time, each series' degree-3 trend in time over the flight taken out)" in (
        para()
    )


def test_the_summary_says_what_cannot_be_tested_net_of_time_not_that_it_does_not_hold(
    rendered: Path,
) -> None:
    """A relation that holds pooled but has no p net of time in any trajectory (each series
    on the trend, say) is named as not testable net of time with why, not as one that does not
    hold once the trend is taken out."""
    import json

    from gatetrace.report.report import Report, _summary
    from gatetrace.trace import read_traces

    tr = read_traces(rendered / "traces" / "unconstrained.parquet")
    data = json.loads((rendered / "analysis" / "unconstrained" / "analysis.json").read_text())
    cells = [(m, c, x) for m, cats in data["summary"].items() for c, x in cats.items()
             if isinstance(x["q_pooled"], float)]  # fmt: skip
    (m0, c0, x0), (m1, c1, x1), (m2, c2, x2) = cells[:3]
    for x, q in ((x0, 0.001), (x1, 0.002), (x2, 0.003)):
        x["q_pooled"] = x["q_pooled_net_time"] = q
    for _, _, x in cells[3:]:
        x["q_pooled"] = x["q_pooled_net_time"] = 0.6
    why = f"no trajectory has a defined p net of time of {c0} ({m0}) to pool"
    x0["q_pooled_net_time"] = {"undefined": why}

    def para() -> str:
        rep = Report("t")
        _summary(rep, {"unconstrained": tr}, {"unconstrained": (data, None)})
        return next(b[1] for b in rep.blocks if b[0] == "p" and "**unconstrained**" in b[1])

    got = para()
    assert f"hold at q < 0.05; {c0} ({m0}) cannot be tested net of time ({why})." in got, got
    assert "once the trend is taken out" not in got
    x1["q_pooled_net_time"] = 0.9
    got = para()
    assert (
        f"; {c1} ({m1}) does not, once the trend is taken out; {c0} ({m0}) cannot be tested "
        f"net of time ({why})." in got
    ), got
    x2["q_pooled_net_time"] = 0.9
    got = para()
    assert (
        f"none holds at q < 0.05: {c1} ({m1}), {c2} ({m2}) do not once the trend is taken out; "
        f"{c0} ({m0}) cannot be tested net of time ({why})." in got
    ), got


def test_the_summary_says_a_trend_degree_above_1_takes_out_a_rise_and_fall(
    rendered: Path,
) -> None:
    """The summary's closing caveat says the test net of time leaves in a trend that rises and
    falls only for an analysis net of a line; net of a polynomial it says that one is out."""
    import json

    from gatetrace.report.report import Report, _summary
    from gatetrace.trace import read_traces

    tr = read_traces(rendered / "traces" / "unconstrained.parquet")
    data = json.loads((rendered / "analysis" / "unconstrained" / "analysis.json").read_text())

    def caveat() -> str:
        rep = Report("t")
        _summary(rep, {"unconstrained": tr}, {"unconstrained": (data, None)})
        return next(b[1] for b in rep.blocks if b[0] == "p" and "Each figure is" in b[1])

    assert "takes a trend in time out, though not one that rises and falls)" in caveat()
    data["meta"]["config"]["trend_degree"] = 2
    got = caveat()
    assert "not one that rises and falls" not in got
    assert "a polynomial of degree 2 in it, which takes out one that rises and falls too)" in got


def test_table_2_names_a_one_entry_groups_index_once(rendered: Path) -> None:
    md = (rendered / "report" / "report.md").read_text()
    assert "| wind | 0–2 | 3 | Euclidean norm |" in md
    assert "| distance | 5 | 1 | value |" in md and "5–5" not in md  # (was "5–5")


def test_analysis_written_as_a_stage(rendered: Path) -> None:
    assert (rendered / "analysis" / "unconstrained" / "analysis.json").is_file()
    assert (rendered / "analysis" / "ungated" / "table3.csv").is_file()


def test_failed_report_leaves_the_previous_one(rendered: Path, tmp_path: Path) -> None:
    before = (rendered / "report" / "report.md").read_text()
    bad = rendered / "train" / "constrained" / "metrics.csv"
    good = bad.read_text()
    bad.write_text("step,episodes\n1,2\n")
    try:
        with pytest.raises(GatetraceError, match="lack the column"):
            write_report(rendered)
    finally:
        bad.write_text(good)
    assert (rendered / "report" / "report.md").read_text() == before
    assert not [p for p in rendered.iterdir() if p.name.startswith(".report")]
    with pytest.raises(GatetraceError, match="holds no traces"):
        write_report(tmp_path)
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(GatetraceError, match=r"notes\.txt is a file, not a folder"):
        write_report(tmp_path / "notes.txt")  # it read "does not exist"


def test_a_report_that_fails_to_swap_in_puts_the_previous_one_back(
    tmp_path: Path, monkeypatch
) -> None:
    """The previous report was moved aside before the new one was renamed into its place: a
    rename that failed there (or an interrupt between the two) left no report, the previous
    one hidden as .report.old, which the next report removed."""
    from gatetrace.report import write_trace_report

    src = write_traces(tmp_path / "t.parquet", _flat_trace())
    out = tmp_path / "rep"
    before = (write_trace_report([src], out).with_suffix(".md")).read_text()
    real = Path.rename

    def refused(self, target):
        if Path(target) == out and self.name != ".rep.old":  # (the new one into its place)
            raise OSError(16, "Device or resource busy")
        return real(self, target)

    monkeypatch.setattr(Path, "rename", refused)
    with pytest.raises(OSError, match="busy"):
        write_trace_report([src], out)
    monkeypatch.undo()
    assert (out / "report.md").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep", "t.parquet"]


def test_map_without_a_city_holds_every_path(tmp_path: Path, monkeypatch) -> None:
    """Without a city the map's square starts at the origin, or below it where an env puts its
    origin inside the area: the paths at negative x and y were cut off."""
    from gatetrace.report import figures as F

    limits, norms = [], []

    def keep(fig, path):
        ax = fig.axes[0]
        limits.append((ax.get_xlim(), ax.get_ylim()))
        norms.extend(c.norm.vmax for c in ax.collections if c.get_array() is not None)
        return Path(path)

    monkeypatch.setattr(F, "_save", keep)
    tr = synthetic_traces(2, 40, seed=1, groups=GROUPS)
    tr.position[:, :2] = np.abs(tr.position[:, :2])
    F.trajectory_map(tr, tmp_path / "a.png", "urban")  # positions ≥ 0: from the origin, as before
    (x0, x1), (y0, y1) = limits[-1]
    top = float(np.nanmax(tr.position[:, :2]))
    assert (x0, y0) == (0.0, 0.0) and x1 == y1 == pytest.approx(top * 1.02)
    tr.position[:, :2] -= 450.0  # an origin at the area's centre
    F.trajectory_map(tr, tmp_path / "b.png", "centred")
    (x0, x1), (y0, y1) = limits[-1]
    lo, hi = tr.position[:, :2].min(axis=0), tr.position[:, :2].max(axis=0)
    assert x0 < lo[0] and y0 < lo[1] and x1 > hi[0] and y1 > hi[1]
    assert x1 - x0 == pytest.approx(y1 - y0)  # square
    tr.position[:5, 1] = np.nan  # a few steps without y, one at an infinite x
    tr.position[7, 0] = np.inf
    tr.wind_local[3, 0] = np.inf  # one infinite wind reading: the colour scale stays finite
    F.trajectory_map(tr, tmp_path / "c.png", "gaps")
    assert all(np.isfinite(limits[-1]).ravel())
    speeds = np.linalg.norm(tr.wind_local, axis=1)
    assert norms[-1] == pytest.approx(speeds[np.isfinite(speeds)].max())


def test_map_from_a_real_rollout(tmp_path: Path) -> None:
    import torch

    from gatetrace.policy import GroupGatedPolicy, policy_preset
    from gatetrace.report.figures import trajectory_map
    from gatetrace.trace import read_traces
    from gatetrace.trace.rollout import RolloutConfig, rollout

    torch.manual_seed(1)
    policy = GroupGatedPolicy(policy_preset("cpu"))
    tr = rollout(
        policy, "small", RolloutConfig(trajectories=2, max_steps=30, deterministic=False, seed=3)
    )
    tr = read_traces(write_traces(tmp_path / "t.parquet", tr))
    path, shows = trajectory_map(tr, tmp_path / "map.png", "test")
    # drawn over the city and the wind map that the rollout stored in the trace file
    assert (
        "buildings (white: above the flight ceiling" in shows
        and "local wind speed at z = " in shows
    )
    assert path.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.usefixtures("blank_alignment_figures")
def test_a_report_of_trace_files_outside_a_pipeline_folder(rendered: Path, tmp_path) -> None:
    """`gatetrace report T.parquet ... -o OUT`: the same variant sections as the folder's
    report, no training figures, and nothing written beside the trace files."""
    import shutil

    from gatetrace.cli import main

    src = tmp_path / "mine"
    src.mkdir()
    for v in ("ungated", "unconstrained"):
        shutil.copy(rendered / "traces" / f"{v}.parquet", src / f"{v}.parquet")
    out = tmp_path / "rep"
    assert main(["report", str(src / "unconstrained.parquet"), str(src / "ungated.parquet"),
                 "-o", str(out)]) == 0  # fmt: skip
    md = (out / "report.md").read_text()
    assert md.startswith("# gatetrace report: unconstrained, ungated\n")
    assert "A report of trace files has no training metrics" in md
    folder = (rendered / "report" / "report.md").read_text()
    for v in ("ungated", "unconstrained"):
        assert f"## Variant: {v}" in md
        # the variant's figures are those of the folder's report
        figs = sorted(p.name for p in (out / "figures").glob(f"*_{v}.png"))
        assert figs == sorted(p.name for p in (rendered / "report/figures").glob(f"*_{v}.png"))
        # and so are its tables (the analysis made with the defaults, as the folder's)
        part = md.split(f"## Variant: {v}")[1].split("## Variant:")[0].split("## Definitions")[0]
        ref = folder.split(f"## Variant: {v}")[1].split("## Variant:")[0].split("## Definitions")[0]
        # (but for the folder's faithfulness section: a trace file does not name its run)
        assert part == ref.split("### Faithfulness of the gates")[0]
    assert "Faithfulness of the gates" not in md and "### Faithfulness of the gates" in folder
    assert sorted(p.name for p in src.iterdir()) == ["unconstrained.parquet", "ungated.parquet"]
    # a second report replaces the first
    assert main(["report", str(src / "ungated.parquet"), "-o", str(out)]) == 0
    assert "## Variant: unconstrained" not in (out / "report.md").read_text()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["{src}/ungated.parquet"], "a report of trace files needs --out"),
        (["{src}/ungated.parquet", "{src}/b/ungated.parquet", "-o", "{tmp}/r"],
         "two trace files have the name 'ungated'"),
        (["{src}/ungated.parquet", "{src}", "-o", "{tmp}/r"], "is a folder; give a pipeline"),
        (["{src}/nope.parquet", "-o", "{tmp}/r"], "trace file .*nope.parquet does not exist"),
        (["{src}/ungated.parquet", "-o", "{src}"], "may not hold the trace files"),
        (["{src}/ungated.parquet", "-o", "{src}/b"], "exists and is not an earlier report"),
        (["{src}/junk.parquet", "-o", "{tmp}/deep/er/rep"], "not a readable Parquet file"),
        (["{tmp}/typo"], "run folder .*typo does not exist"),
        # an existing file of another suffix is a trace file, not a missing run folder
        (["{src}/junk.txt"], "a report of trace files needs --out"),
        (["{src}/junk.txt", "-o", "{tmp}/r"], "trace file .*junk.txt is not a readable Parquet"),
    ],
)  # fmt: skip
def test_a_bad_report_of_trace_files_is_one_error(rendered, tmp_path, capsys, args, needle):
    import shutil

    from gatetrace.cli import main

    src = tmp_path / "src"
    (src / "b").mkdir(parents=True)
    for d in (src, src / "b"):
        shutil.copy(rendered / "traces" / "ungated.parquet", d / "ungated.parquet")
    (src / "junk.parquet").write_text("not parquet")
    (src / "junk.txt").write_text("not parquet")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert main(["report", *(a.format(src=src, tmp=tmp_path) for a in args)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and re.search(needle, err) and "\n" not in err
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_figure_links_of_unusual_trace_names_work(rendered: Path, tmp_path) -> None:
    import shutil
    from urllib.parse import unquote

    from gatetrace.report import write_trace_report

    odd = tmp_path / "my run#1.parquet"
    shutil.copy(rendered / "traces" / "ungated.parquet", odd)
    html = (write_trace_report([odd], tmp_path / "rep")).read_text()
    md = (tmp_path / "rep" / "report.md").read_text()
    links = re.findall(r'<img src="([^"]+)"', html)
    assert links == re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md) and links
    for link in links:
        assert " " not in link and "#" not in link
        assert (tmp_path / "rep" / unquote(link)).is_file()


@pytest.mark.usefixtures("blank_alignment_figures")
def test_trace_files_of_other_groupings_each_list_their_groups(tmp_path: Path) -> None:
    """Table 2 listed the first file's groups alone, also for a file grouped otherwise."""
    from gatetrace.report import write_trace_report

    other = GroupSpec.from_sizes(("wind", "distance"), (3, 1))
    a = write_traces(tmp_path / "a.parquet", synthetic_traces(2, 40, seed=1, groups=GROUPS))
    b = write_traces(tmp_path / "b.parquet", synthetic_traces(2, 40, seed=2, groups=other))
    md = (write_trace_report([a, b], tmp_path / "rep")).with_suffix(".md").read_text()
    assert "of each trace file (they differ)" in md
    assert "| a | penalty | 3–4 | 2 | Euclidean norm |" in md
    assert "| b | distance | 3 | 1 | value |" in md
    same = write_trace_report([a], tmp_path / "rep1").with_suffix(".md").read_text()
    assert "| penalty | 3–4 | 2 | Euclidean norm |" in same and "(they differ)" not in same


def test_figures_of_a_trace_name_with_a_bracket_render(rendered: Path, tmp_path) -> None:
    """A "]" in a trace file's name ended the Markdown alt text early: the image was not one."""
    import shutil
    from urllib.parse import unquote

    markdown_it = pytest.importorskip("markdown_it")  # (a dependency of rich)
    from gatetrace.report import write_trace_report

    odd = tmp_path / "x]y.parquet"
    shutil.copy(rendered / "traces" / "ungated.parquet", odd)
    write_trace_report([odd], tmp_path / "rep")
    md = (tmp_path / "rep" / "report.md").read_text()
    tokens = markdown_it.MarkdownIt("commonmark").parse(md)
    images = [c for t in tokens if t.children for c in t.children if c.type == "image"]
    assert len(images) == md.count("![") > 0
    assert all((tmp_path / "rep" / unquote(i.attrs["src"])).is_file() for i in images)
    rendered_md = markdown_it.MarkdownIt("commonmark").render(md)
    assert '<img src="figures/fig05_map_x%5Dy.png" alt="Figure 5 (x]y).' in rendered_md


@pytest.mark.usefixtures("blank_alignment_figures")
def test_a_line_break_in_a_config_value_keeps_the_table(tmp_path: Path) -> None:
    """A trace's own config value with a line break ended its Markdown table row early."""
    from gatetrace.report import write_trace_report

    tr = synthetic_traces(2, 40, seed=1, groups=GROUPS)
    tr.meta.config = {"note": "first line\nsecond | line"}
    a = write_traces(tmp_path / "a.parquet", tr)
    md = write_trace_report([a], tmp_path / "rep").with_suffix(".md").read_text()
    assert "| note | first line second \\| line |" in md


def test_delta_figure_names_the_delta_it_shows(tmp_path: Path, monkeypatch) -> None:
    """With --delta-of series the delta of a vector group is the change of its norm; the
    figure labelled it ‖Δ1s wind‖, the norm of the change."""
    from gatetrace.analysis import AnalysisConfig
    from gatetrace.report import figures as F
    from gatetrace.report import write_trace_report

    labels: list[str] = []

    def keep(fig, path):
        labels.extend(ax.get_ylabel() for ax in fig.axes)
        return Path(path)

    monkeypatch.setattr(F, "_save", keep)
    a = write_traces(tmp_path / "a.parquet", synthetic_traces(2, 60, seed=1, groups=GROUPS))
    for of, want in (("series", "|Δ1s ‖wind‖| (3 entries)"), ("vector", "‖Δ1s wind‖ (3 entries)")):
        labels.clear()
        cfg = AnalysisConfig(delta_of=of, delta_categories=("wind",))
        write_trace_report([a], tmp_path / f"rep_{of}", config=cfg)
        assert f"observation {want}" in labels


def _quick_trace():
    """A trace whose report draws few figures (quick): gated, but without positions (no map)
    and with constant observations (no alignment figures)."""
    tr = synthetic_traces(2, 12, seed=3, groups=GROUPS)
    tr.obs[:] = 0.5
    tr.position[:] = np.nan
    return tr


def test_a_report_made_again_is_the_same_byte_for_byte(tmp_path: Path, monkeypatch) -> None:
    """The same inputs give the same report, whenever it is made (a clock time in it made
    every regeneration a change to file)."""
    import datetime as dt

    import gatetrace.report.report as R
    from gatetrace.report import write_trace_report

    class Clock(dt.datetime):
        ticks = 0

        @classmethod
        def now(cls, tz=None):
            cls.ticks += 1
            return dt.datetime(2030, 1, 1, tzinfo=tz) + dt.timedelta(hours=cls.ticks)

    monkeypatch.setattr(R, "datetime", Clock, raising=False)
    src = write_traces(tmp_path / "t.parquet", _quick_trace())
    files = []
    for name in ("a", "b"):
        write_trace_report([src], tmp_path / name)
        files.append({p.relative_to(tmp_path / name): p.read_bytes()
                      for p in sorted((tmp_path / name).rglob("*")) if p.is_file()})  # fmt: skip
    assert len(files[0]) > 3 and files[0].keys() == files[1].keys()
    assert [p for p in files[0] if files[0][p] != files[1][p]] == []


def test_no_correlation_heatmap_of_gates_without_a_defined_correlation(tmp_path: Path) -> None:
    """Gates of too few steps have no rank correlation: a heatmap of dashes was drawn as
    Figure 8; a sentence with the reason replaces it, as for constant gates. (Gates with a
    NaN were the other case; a trace file holding one is now refused when read.)"""
    from gatetrace.report import write_trace_report

    tr = synthetic_traces(1, 2, seed=6, lags={}, groups=GROUPS)
    write_traces(tmp_path / "short.parquet", tr)
    write_trace_report([tmp_path / "short.parquet"], tmp_path / "rep")
    md = (tmp_path / "rep" / "report.md").read_text()
    assert not (tmp_path / "rep" / "figures" / "fig08_correlation_short.png").exists()
    assert (
        "Figure 8 is not drawn for short: no rank correlation of its gates is defined "
        "(correlation structure needs at least 3 steps, got 2)." in md
    )
    assert (tmp_path / "rep" / "figures" / "fig06_share_short.png").exists()  # still drawn


def test_a_trace_file_with_a_broken_map_background_is_one_error(tmp_path: Path) -> None:
    """A trace file from elsewhere whose metadata's city cannot be drawn stopped the report
    with a ValueError from matplotlib's polygon; one error names the file, nothing is left."""
    import json

    import pyarrow.parquet as pq

    from gatetrace.report import write_trace_report
    from gatetrace.trace.schema import META_KEY

    good = write_traces(tmp_path / "t.parquet", synthetic_traces(2, 30, seed=1, groups=GROUPS))
    table = pq.read_table(good)
    md = json.loads(table.schema.metadata[META_KEY])
    md["extra"] = {"city": {"size_m": 100, "buildings": [{"exterior": [], "height_m": 5}]}}
    pq.write_table(
        table.replace_schema_metadata({META_KEY: json.dumps(md)}), tmp_path / "odd.parquet"
    )
    with pytest.raises(GatetraceError, match=r"odd.parquet: extra\['city'\] is not a City"):
        write_trace_report([tmp_path / "odd.parquet"], tmp_path / "rep")
    assert not (tmp_path / "rep").exists()


def test_convergence_of_metrics_without_a_success_rate_is_not_called_unreached(
    tmp_path: Path,
) -> None:
    """metrics.csv of another trainer (the reward and value-loss columns alone) says nothing
    of convergence: Table 4 said "not reached" for both episodes."""
    run = tmp_path / "run"
    (run / "train" / "mine").mkdir(parents=True)
    rows = ["step,Environment/Cumulative Reward,Losses/Value Loss"]
    rows += [f"{i * 100},{i},{1 / (i + 1)}" for i in range(5)]
    (run / "train" / "mine" / "metrics.csv").write_text("\n".join(rows) + "\n")
    write_traces(run / "traces" / "mine.parquet", _quick_trace())
    write_report(run)
    md = (run / "report" / "report.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| mine | 400 |"))
    assert "| not in metrics.csv | not in metrics.csv |" in row, row
    assert "not reached" not in row


def test_map_paths_without_wind_readings_are_drawn(tmp_path: Path, monkeypatch) -> None:
    """An env that gives positions but no wind (rollout_env records NaN): the paths were
    coloured by NaN, which the colour map draws transparent, so the map showed no path while
    its caption said they were coloured by the wind measured along them."""
    from gatetrace.report import figures as F

    colours = []

    def keep(fig, path):
        for c in fig.axes[0].collections:
            if c.get_array() is not None and len(c.get_segments()):
                c.update_scalarmappable()
                colours.append(np.asarray(c.get_colors()))
        return Path(path)

    monkeypatch.setattr(F, "_save", keep)
    tr = synthetic_traces(2, 40, seed=1, groups=GROUPS)
    tr.wind_local[:] = np.nan
    _, shows = F.trajectory_map(tr, tmp_path / "a.png", "no wind")
    assert len(colours) == 2 and all(np.all(c[:, 3] > 0) for c in colours)  # visible
    assert "the trace holds no wind readings" in shows and "measured along" not in shows
    colours.clear()
    tr = synthetic_traces(2, 40, seed=1, groups=GROUPS)
    tr.wind_local[5, 0] = np.nan  # one missing reading: its segment is drawn too
    _, shows = F.trajectory_map(tr, tmp_path / "b.png", "a gap")
    assert all(np.all(c[:, 3] > 0) for c in colours) and "measured along" in shows


def test_every_axis_of_the_correlation_figure_is_labelled(tmp_path: Path, monkeypatch) -> None:
    """Figure 8's heatmaps had category ticks but no axis labels (every other figure's axes
    are labelled)."""
    from gatetrace.analysis.correlation import correlation_structure
    from gatetrace.report import figures as F

    axes: list[tuple[str, str]] = []

    def keep(fig, path):
        axes.extend((ax.get_xlabel(), ax.get_ylabel()) for ax in fig.axes
                    if ax.get_label() != "<colorbar>")  # fmt: skip
        return Path(path)

    monkeypatch.setattr(F, "_save", keep)
    gates = np.random.default_rng(0).uniform(0.1, 0.9, (50, 4))
    corr = correlation_structure(gates, ("a", "b", "c", "d")).to_dict()
    F.correlation_figure(corr, "t", tmp_path / "c.png")
    cbar = ("", "Spearman ρ (signed; — = undefined)")  # (the colour bar's own axes)
    assert [a for a in axes if a != cbar] == [("gate j (category)", "gate i (category)")] * 2


def test_making_figures_leaves_the_users_matplotlib_backend(tmp_path: Path) -> None:
    """Importing the report switched matplotlib to Agg for the whole process (a notebook's
    inline plots stopped showing) and drew through pyplot's global figures."""
    import os
    import subprocess
    import sys

    import gatetrace

    env = {**os.environ, "PYTHONPATH": str(Path(gatetrace.__file__).parents[1])}
    code = (
        "import matplotlib; matplotlib.use('svg'); import matplotlib.pyplot as plt\n"
        "from gatetrace.report import figures as F\n"
        "import numpy as np\n"
        "F.uplift_figure(np.arange(5.0), np.ones((5, 2)), ('a', 'b'), 't', "
        f"__import__('pathlib').Path({str(tmp_path / 'u.png')!r}))\n"
        "print(matplotlib.get_backend(), len(plt.get_fignums()))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60,
        env=env,
    ).stdout.split()  # fmt: skip
    assert out == ["svg", "0"]
    assert (tmp_path / "u.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _flat_trace():
    """A trace whose report draws no figure: constant gates, no positions, constant
    observations (for tests of the report's tables)."""
    tr = _quick_trace()
    tr.gates[:] = 1.0
    tr.shares[:] = 1.0 / 3
    return tr


def test_run_configuration_shows_the_settings_where_trace_files_differ(tmp_path: Path) -> None:
    """Table 3 listed the first trace file's settings alone, as if every file had them: a file
    flown in another city or from another rollout seed read as the same run."""
    from gatetrace.report import write_trace_report

    paths = []
    for name, city, seed in (("a", "manhattan", 0), ("b", "small", 7)):
        tr = _flat_trace()
        tr.meta.config = {
            "env": {"city": city, "dt_s": 0.5},
            "rollout": {"seed": seed},
            "policy": {"variant": name},
        }
        paths.append(write_traces(tmp_path / f"{name}.parquet", tr))
    md = write_trace_report(paths, tmp_path / "rep").with_suffix(".md").read_text()
    assert "| env.dt_s | 0.5 |" in md  # the same in both: one value
    assert "| setting | a | b |" in md
    assert "| env.city | manhattan | small |" in md
    assert "| rollout.seed | 0 | 7 |" in md
    assert "| policy.variant | a | b |" in md
    assert "not flown with the same settings (env.city, rollout.seed)" in md
    # the policies' own settings differing (the variants of one pipeline) is no warning
    same = []
    for name in ("a", "b"):
        tr = _flat_trace()
        tr.meta.config = {"env": {"city": "manhattan"}, "policy": {"variant": name}}
        same.append(write_traces(tmp_path / "s" / f"{name}.parquet", tr))
    md = write_trace_report(same, tmp_path / "rep2").with_suffix(".md").read_text()
    assert "| policy.variant | a | b |" in md and "not flown with the same settings" not in md
    one = write_trace_report(same[:1], tmp_path / "rep3").with_suffix(".md").read_text()
    assert "**Table 3. Run configuration**" in one and "| policy.variant | a |" in one


def test_a_setting_of_null_reads_as_a_dash_not_as_python_none(tmp_path: Path) -> None:
    """A setting that is JSON null (no stop, no cap, a preference drawn per episode) read
    "None" in Tables 3, 3b and 4b, Python's word, not the report's: it reads "–", as a cell
    with no value does elsewhere in the report, also inside a list."""
    from gatetrace.report import write_trace_report
    from gatetrace.report.report import _provenance_rows

    paths = []
    for name, cap in (("a", None), ("b", 50)):
        tr = _flat_trace()
        tr.meta.config = {
            "env": {"geojson_crs": None, "speed_range_mps": [None, 10.0]},
            "rollout": {"max_steps": cap},
        }
        paths.append(write_traces(tmp_path / f"{name}.parquet", tr))
    md = write_trace_report(paths, tmp_path / "rep").with_suffix(".md").read_text()
    html = (tmp_path / "rep" / "report.html").read_text()
    assert "| env.geojson_crs | – |" in md and "| rollout.max_steps | – | 50 |" in md
    assert "| env.speed_range_mps | [null, 10.0] |" in md
    assert "None" not in md and "None" not in html
    records = {"a": ({"train": {"seed": 0, "stop_at_eval": None}}, {"stopped_early": None})}
    rows = {r[0]: r[1:] for r in _provenance_rows(records)}
    assert rows["train.stop_at_eval"] == ["–"]
    assert rows["stopped early (summary.json)"] == ["–"]


def test_traces_of_another_model_than_the_training_run_are_named(tmp_path: Path) -> None:
    """A pipeline folder whose train/<variant> was trained again after its traces were recorded
    showed the new run's curves and convergence beside the old model's traces, as one policy,
    without a word."""
    import hashlib

    run = tmp_path / "run"
    d = run / "train" / "constrained"
    d.mkdir(parents=True)
    with (d / "metrics.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(METRIC_COLUMNS)
        w.writerow([500, 7, 1, 1.0, 90, 0.5, 0.1, 1.0, 3e-4, 0.5, 0.5, 400])
    (d / "model.safetensors").write_bytes(b"the model trained again")
    tr = _flat_trace()
    tr.meta.model_sha256 = hashlib.sha256(b"the model first trained").hexdigest()
    write_traces(run / "traces" / "constrained.parquet", tr)
    md = write_report(run).with_suffix(".md").read_text()
    old, new = tr.meta.model_sha256[:12], hashlib.sha256(b"the model trained again").hexdigest()
    assert (
        f"Warning: constrained.parquet was recorded from another model (sha256 {old}) than "
        f"constrained's training run holds (model.safetensors, sha256 {new[:12]}); the training "
        "curves and convergence of constrained are not of the policy" in md
    )
    tr.meta.model_sha256 = new
    write_traces(run / "traces" / "constrained.parquet", tr)
    assert "Warning:" not in write_report(run).with_suffix(".md").read_text()


def test_trace_files_table_names_each_files_checksum_and_its_analysis(tmp_path: Path) -> None:
    """Table 1 gave the model's checksum but not the trace file's, nor which version made the
    analysis the report kept: a reviewer could not tell which files the tables were made of."""
    import json

    from gatetrace._io import sha256_file

    run = tmp_path / "run"
    trace = write_traces(run / "traces" / "unconstrained.parquet", _flat_trace())
    write_report(run)
    path = run / "analysis" / "unconstrained" / "analysis.json"
    data = json.loads(path.read_text())
    data["meta"]["package_version"] = "0.0.9"  # kept: of this trace file, with every setting
    path.write_text(json.dumps(data))
    md = write_report(run).with_suffix(".md").read_text()
    head = next(line for line in md.splitlines() if line.startswith("| trace | variant |"))
    assert head.endswith("| model sha256 | package | trace sha256 | analysed by |"), head
    row = next(line for line in md.splitlines() if line.startswith("| unconstrained |"))
    assert row.endswith(f"| {sha256_file(trace)[:12]} | 0.0.9 |"), row


def test_trace_files_table_gives_the_mean_steps_as_they_are(tmp_path: Path) -> None:
    """Table 1's mean trajectory length was rounded to 0.1 and then printed to 3 decimals:
    trajectories of 12, 13 and 13 steps read 12.700, not 12.667."""
    from gatetrace.report import write_trace_report

    tr = synthetic_traces(3, [12, 13, 13], seed=3, groups=GROUPS)
    tr.obs[:] = 0.5
    tr.position[:] = np.nan
    tr.gates[:] = 1.0
    tr.shares[:] = 1.0 / 3
    a = write_traces(tmp_path / "a.parquet", tr)
    md = write_trace_report([a], tmp_path / "rep").with_suffix(".md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| a |"))
    assert row.split(" | ")[4] == "12.667", row


def test_per_trajectory_correlation_rows_give_the_trajectories_reasons(tmp_path: Path) -> None:
    """The row of an undefined mean over trajectories said only "undefined on every
    trajectory", not why the trajectories were."""
    from gatetrace.report import write_trace_report

    a = write_traces(tmp_path / "a.parquet", _flat_trace())
    md = write_trace_report([a], tmp_path / "rep").with_suffix(".md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| di |") and "every" in line)
    assert row.endswith(
        "| 0 | 2 trajectories: gates wind, penalty, distance constant over all steps "
        "(no gating?) \\| di is undefined on every trajectory |"
    ), row


def test_analyses_of_other_settings_kept_side_by_side_are_named(tmp_path: Path) -> None:
    """A pipeline folder whose analyses were made with other settings (one with a DTW window,
    one without) put their Tables 5–6 side by side as if comparable, without a word."""
    from gatetrace._io import sha256_file
    from gatetrace.analysis import AnalysisConfig, analyze_traces, write_results
    from gatetrace.trace import read_traces

    run = tmp_path / "run"
    for v in ("constrained", "unconstrained"):
        write_traces(run / "traces" / f"{v}.parquet", _flat_trace())
    t = run / "traces" / "unconstrained.parquet"
    res = analyze_traces(read_traces(t), AnalysisConfig(window=5, alpha=0.01, example_trajectory=1))
    write_results(res, run / "analysis" / "unconstrained", trace_sha256=sha256_file(t))
    md = write_report(run).with_suffix(".md").read_text()
    assert (
        "Warning: the analyses were not made with the same settings (alpha: constrained 0.05, "
        "unconstrained 0.01; window: constrained none, unconstrained 5)" in md
    )  # (the example trajectory, which only the figures show, is not a difference)
    write_report(run, config=AnalysisConfig())  # both redone with the defaults
    assert "Warning:" not in (run / "report" / "report.md").read_text()
    # a difference below 6 significant digits is named as it is (both read 0.05)
    res = analyze_traces(read_traces(t), AnalysisConfig(alpha=0.05000001))
    write_results(res, run / "analysis" / "unconstrained", trace_sha256=sha256_file(t))
    md = write_report(run).with_suffix(".md").read_text()
    assert "(alpha: constrained 0.05, unconstrained 0.05000001)" in md


def test_a_killed_report_writers_old_temporary_folder_is_swept_and_a_live_ones_not(
    tmp_path: Path,
) -> None:
    # kill -9 during a report left its hidden .report.XXXXXXXX folder beside the report for good
    import fcntl
    import os

    from gatetrace.report.report import _write

    class Rep:  # (what _write asks of a report)
        def markdown(self) -> str:
            return "# r"

        def html(self) -> str:
            return "<p>r</p>"

    def old(p: Path) -> Path:
        t = p.stat().st_mtime - 2 * 3600
        os.utime(p, (t, t))
        return p

    dead = old(_mkdir(tmp_path / ".report.k3j_x9a0" / "figures").parent)
    live = old(_mkdir(tmp_path / ".report.live0000"))
    young = _mkdir(tmp_path / ".report.young000")
    other = old(_mkdir(tmp_path / ".reports.k3j_x9a0"))  # (another report's)
    fd = os.open(live, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # a live writer's
        _write(tmp_path / "report", lambda fig_dir: Rep())
    finally:
        os.close(fd)
    assert not dead.exists() and live.is_dir() and young.is_dir() and other.is_dir()
    assert (tmp_path / "report" / "report.md").read_text() == "# r\n"


def _mkdir(p: Path) -> Path:
    p.mkdir(parents=True)
    return p


@pytest.mark.usefixtures("blank_alignment_figures")
def test_an_analysis_of_earlier_definitions_is_redone(tmp_path: Path) -> None:
    """An analysis kept from a version whose Table 6 held the signed Δρ % (a negative ρ that
    weakened read "+70 %") was shown as it was, under this version's headers; one recorded
    without this version's definitions is redone."""
    import json

    root, path, data = _reported_analysis(tmp_path)
    assert data["meta"]["results_version"] >= 3
    del data["meta"]["results_version"]
    for row in data["delta_change"].values():  # as the earlier version wrote it
        row["rho_change_pct"] = row.pop("abs_rho_change_pct")
        del row["abs_rho_change"]
    path.write_text(json.dumps(data))
    write_report(root)
    data = json.loads(path.read_text())
    assert all("abs_rho_change_pct" in r for r in data["delta_change"].values())
    md = (root / "report" / "report.md").read_text()
    assert "| Δ|ρ| (% of |ρ raw|) |" in md.replace("\\|", "|")


@pytest.mark.usefixtures("blank_alignment_figures")
def test_training_provenance_of_each_variant_is_in_the_report(tmp_path: Path) -> None:
    """The report named no training run setting: a reviewer could not tell the seed, preset,
    variant, recipe, PPO settings or steps of the run that made the traces. Table 4b gives
    them from train/<variant>/config.json and summary.json, and says where a run has none."""
    import json

    run = _small_run(tmp_path / "run")
    d = run / "train" / "unconstrained"
    config = {
        "gatetrace_version": "0.1.0", "preset": "cpu",
        "policy": {"variant": "unconstrained", "gate_eps": 1e-6},
        "ppo": {"learning_rate": 0.0003, "batch_size": 512, "beta": 0.0},
        "train": {"seed": 7, "total_steps": 4000000, "demos": "scripted"},
        "env": {"preset": "default", "overrides": {}, "resolved": {"dt_s": 0.5}},
    }  # fmt: skip
    (d / "config.json").write_text(json.dumps(config))
    summary = {
        "converged_episode_cumulative": 41, "converged_episode_rolling": 100,
        "env_steps": 4001792, "episodes": 18517, "updates": 977, "interrupted": False,
        "stopped_early": False, "wall_time_s": 1724.9,
    }  # fmt: skip
    (d / "summary.json").write_text(json.dumps(summary))
    write_report(run)
    md = (run / "report" / "report.md").read_text()
    html = (run / "report" / "report.html").read_text()
    cap = "Table 4b. Training provenance"
    assert cap in md and cap in html
    rows = {
        line.split(" | ")[0].lstrip("| "): line
        for line in md[md.index(cap) :].split("\n\n")[1].splitlines()
    }
    # columns: setting, ungated, unconstrained (the traces' variants, in the variants' order)
    assert rows["seed"] == "| seed | (no config.json) | 7 |"
    assert rows["preset"].endswith("| cpu |") and rows["variant"].endswith("| unconstrained |")
    assert rows["recipe"].endswith("| (name not recorded; its options are below) |")  # (older)
    assert rows["ppo.learning_rate"].endswith("| 0.0003 |")
    assert rows["total steps (train.total_steps)"].endswith("| 4000000 |")
    assert rows["env steps trained (summary.json)"].endswith("| 4001792 |")
    assert "ungated: train/ungated/config.json" in md  # the sentence naming what is missing
    # a damaged config.json is one error naming it, and the earlier report is kept
    (d / "config.json").write_text("{not json")
    with pytest.raises(GatetraceError, match=r"unconstrained/config\.json is not a training"):
        write_report(run)
    assert cap in (run / "report" / "report.md").read_text()


def test_training_provenance_names_the_recipe_a_run_recorded() -> None:
    from gatetrace.report.report import _provenance_rows

    records = {
        "sharp": ({"recipe": "sharp", "train": {"seed": 0}}, {}),
        "none": ({"recipe": None, "train": {"seed": 0}}, {}),
        "older": ({"train": {"seed": 0}}, {}),  # (a run of before the config held the name)
    }
    rows = {r[0]: r[1:] for r in _provenance_rows(records)}
    assert rows["recipe"] == [
        "sharp", "(none: the options below as given)",
        "(name not recorded; its options are below)",
    ]  # fmt: skip


@pytest.mark.usefixtures("blank_alignment_figures")
def test_a_report_of_trace_files_says_it_has_no_training_provenance(tmp_path: Path) -> None:
    from gatetrace.report import write_trace_report

    src = write_traces(tmp_path / "t.parquet", synthetic_traces(1, 40, seed=2, groups=GROUPS))
    write_trace_report([src], tmp_path / "rep")
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "Table 4b" not in md
    assert "no training provenance" in md


@pytest.mark.usefixtures("blank_alignment_figures")
def test_a_report_of_an_analysis_without_delta_says_so(tmp_path: Path) -> None:
    """An analysis made with no delta categories (the Python API's delta_categories=()) left
    out Tables 5b and 6 without a word; the report says there was no delta analysis."""
    from gatetrace.analysis import AnalysisConfig
    from gatetrace.report import write_trace_report

    src = write_traces(tmp_path / "t.parquet", synthetic_traces(2, 40, seed=2, groups=GROUPS))
    write_trace_report([src], tmp_path / "rep", config=AnalysisConfig(delta_categories=()))
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "**Table 5a (t)" in md and "**Table 5b" not in md and "**Table 6" not in md
    assert (
        "No one-second delta analysis for t: the analysis was made with no delta categories, "
        "so Tables 5b and 6 are not shown." in md
    )


def _reported_analysis(tmp_path: Path) -> tuple[Path, Path, dict]:
    """A run folder with one variant's traces, reported once: the folder, its analysis.json
    and what that file holds."""
    import json

    root = tmp_path / "run"
    tr = synthetic_traces(2, 60, seed=4, groups=GROUPS, variant="unconstrained")
    write_traces(root / "traces" / "unconstrained.parquet", tr)
    write_report(root)
    path = root / "analysis" / "unconstrained" / "analysis.json"
    return root, path, json.loads(path.read_text())


@pytest.mark.parametrize(
    ("p", "alpha", "want"),
    [
        (0.04999, None, "0.04999"),  # read "0.050" at 3 decimals: not significant at 0.05
        (0.049996, None, "0.049996"),
        (0.00995, None, "0.00995"),  # "0.010"
        (0.0500001, None, "0.050"),  # on the same side as 0.050 already
        (0.0009996, None, "0.0009996"),  # "0.001" at 3 significant digits
        (0.0123, None, "0.012"),
        (0.5, None, "0.500"),
        (1.0, None, "1.000"),
        (0.0, None, "≤ 2.2e-308"),  # (a p that underflowed: it printed "0.000")
        (2.5e-7, None, "2.5e-07"),
        (0.0999, 0.1, "0.0999"),  # α = 0.1 is a level too
        (0.0999, None, "0.100"),
        (float("nan"), None, "undefined"),
        ({"undefined": "why"}, None, "undefined"),
    ],
)
def test_a_printed_p_is_on_the_same_side_of_each_level_as_p(p, alpha, want) -> None:
    from gatetrace.analysis.alignment import format_p

    assert format_p(p, alpha) == want


def test_the_reports_p_values_read_on_their_side_of_the_levels(tmp_path: Path, monkeypatch):
    """Table 5's median p and the alignment figure's p were printed to 3 decimals (3
    significant digits in the figure): a p of 0.049996, significant at 0.05, read 0.050."""
    import json

    from gatetrace.report import figures as F

    root, path, data = _reported_analysis(tmp_path)
    ex = data["meta"]["example_trajectory"]
    row = next(r for r in data["alignment"]
               if (r["trajectory"], r["category"], r["mode"]) == (ex, "wind", "raw"))  # fmt: skip
    assert isinstance(row["p"], float)
    row["p"] = 0.049996
    data["summary"]["raw"]["wind"]["p_median"] = 0.049996
    path.write_text(json.dumps(data))
    titles: list[str] = []

    def keep(fig, out):
        titles.extend(ax.get_title() for ax in fig.axes)
        return Path(out)

    monkeypatch.setattr(F, "_save", keep)
    md = write_report(root).with_suffix(".md").read_text()
    table = md[md.index("**Table 5a") :]
    wind = next(line for line in table.splitlines() if line.startswith("| wind |"))
    assert "| 0.049996 |" in wind, wind
    assert any("p = 0.049996," in t for t in titles), titles


@pytest.mark.usefixtures("blank_alignment_figures")
def test_the_p_below_alpha_column_names_alpha_as_counted(tmp_path: Path) -> None:
    """Table 5's "p < α" header printed α to 6 significant digits: counted with α = 0.05000001,
    a p of exactly 0.05 was counted under a header "p < 0.05"."""
    from gatetrace.analysis import AnalysisConfig
    from gatetrace.report import write_trace_report

    src = write_traces(tmp_path / "t.parquet", _quick_trace())
    for alpha, want in ((0.05000001, "p < 0.05000001"), (0.05, "p < 0.05")):
        rep = tmp_path / f"rep{alpha}"
        write_trace_report([src], rep, config=AnalysisConfig(alpha=alpha))
        head = next(line for line in (rep / "report.md").read_text().splitlines()
                    if line.startswith("| category | DTW mean"))  # fmt: skip
        # (p* is counted against the same α, and its header says so)
        assert f"| median p | {want} | median p* (autocorrelation) | p* {want[2:]} |" in head


def test_the_report_records_the_checksum_of_the_traces_it_analysed(tmp_path: Path, monkeypatch):
    """The report read each trace file, then hashed it again (a second read): a file replaced
    in between (a rollout recording it again) was analysed, and named in Table 1, under the
    checksum of the new file, so the analysis of the old traces was kept as the new one's."""
    import json

    import gatetrace.report.report as R
    from gatetrace._io import sha256_file

    root = tmp_path / "run"
    trace = write_traces(root / "traces" / "unconstrained.parquet", _flat_trace())
    analysed = sha256_file(trace)
    other = _flat_trace()
    other.meta.seed = 99
    other = write_traces(tmp_path / "other.parquet", other)
    real = R.checked_extra

    def then_replaced(extra):  # (called once the trace file is read)
        if other.exists():
            other.replace(trace)
        return real(extra)

    monkeypatch.setattr(R, "checked_extra", then_replaced)
    md = write_report(root).with_suffix(".md").read_text()
    meta = json.loads((root / "analysis" / "unconstrained" / "analysis.json").read_text())["meta"]
    assert meta["trace_sha256"] == analysed != sha256_file(trace)
    row = next(line for line in md.splitlines() if line.startswith("| unconstrained |"))
    assert f"| {analysed[:12]} |" in row, row


@pytest.fixture(scope="module")
def analysed_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder with one variant's traces and its analysis (the report removed)."""
    import shutil

    root = tmp_path_factory.mktemp("analysed") / "run"
    tr = synthetic_traces(2, 60, seed=4, groups=GROUPS, variant="unconstrained")
    write_traces(root / "traces" / "unconstrained.parquet", tr)
    write_report(root)
    shutil.rmtree(root / "report")
    return root


def _example_row(data: dict) -> dict:
    ex = data["meta"]["example_trajectory"]
    return next(r for r in data["alignment"]
                if (r["trajectory"], r["category"], r["mode"]) == (ex, "wind", "raw"))  # fmt: skip


_JSON_EDITS = {
    "summary.raw": lambda d: d["summary"].__setitem__("raw", []),
    "summary.raw.wind lacks 'dtw_mean'": lambda d: d["summary"]["raw"]["wind"].pop("dtw_mean"),
    "summary.raw.wind.notes": lambda d: d["summary"]["raw"]["wind"].__setitem__("notes", 5),
    "share_stats_pct.wind": lambda d: d["share_stats_pct"].__setitem__("wind", [1.0]),
    "uplift_stats_pct.penalty lacks 'range'": lambda d: d["uplift_stats_pct"]["penalty"].pop(
        "range"
    ),
    "correlation.cair": lambda d: d["correlation"]["cair"].pop(),
    "correlation.spearman": lambda d: d["correlation"]["spearman"][0].__setitem__(1, "x"),
    "correlation lacks 'mac'": lambda d: d["correlation"].pop("mac"),
    "correlation.notes": lambda d: d["correlation"].__setitem__("notes", 3),
    "correlation.per_trajectory_summary.mac": lambda d: d["correlation"][
        "per_trajectory_summary"
    ].__setitem__("mac", [1]),
    "alignment is a dict": lambda d: d.__setitem__("alignment", {}),
    "alignment[0] lacks 'mode'": lambda d: d["alignment"][0].pop("mode"),
    "alignment[0].path_length": lambda d: d["alignment"][0].__setitem__("path_length", "x"),
    "alignment[0] lacks 'p_eff'": lambda d: d["alignment"][0].pop("p_eff"),
    "alignment[0].n_eff": lambda d: d["alignment"][0].__setitem__("n_eff", "many"),
    "summary.raw.wind lacks 'n_significant_eff'": lambda d: d["summary"]["raw"]["wind"].pop(
        "n_significant_eff"
    ),
    "summary.raw.wind lacks 'n_discoveries_eff'": lambda d: d["summary"]["raw"]["wind"].pop(
        "n_discoveries_eff"
    ),
    "alignment[0].q_eff": lambda d: d["alignment"][0].__setitem__("q_eff", "low"),
    "meta.fdr_family_size": lambda d: d["meta"].__setitem__("fdr_family_size", -1),
    "meta.config: the false-discovery-rate method": lambda d: d["meta"]["config"].__setitem__(
        "fdr", "holm"
    ),
    "delta_change is a list": lambda d: d.__setitem__("delta_change", []),
    "delta_change.wind lacks 'rho_raw'": lambda d: d["delta_change"]["wind"].pop("rho_raw"),
    "meta.example_trajectory": lambda d: d["meta"].__setitem__("example_trajectory", "x"),
    "meta.example_trajectory 9 is not a trajectory": lambda d: d["meta"].__setitem__(
        "example_trajectory", 9
    ),
    "meta lacks 'dtw_definition'": lambda d: d["meta"].pop("dtw_definition"),
    "meta lacks 'delta_lag_steps'": lambda d: d["meta"].pop("delta_lag_steps"),
}

_NPZ_EDITS = {
    "wind/raw/priority has the shape (60, 1)": lambda z: z.__setitem__(
        "wind/raw/priority", z["wind/raw/priority"][:, None]
    ),
    "wind/raw/priority holds <U32": lambda z: z.__setitem__(
        "wind/raw/priority", z["wind/raw/priority"].astype(str)
    ),
    "wind/raw/path has the shape": lambda z: z.__setitem__(
        "wind/raw/path", z["wind/raw/path"][:, 0]
    ),
    "wind/raw/path holds float64": lambda z: z.__setitem__(
        "wind/raw/path", z["wind/raw/path"] + 0.5
    ),
    "wind/raw/path holds indices outside": lambda z: z.__setitem__(
        "wind/raw/path", z["wind/raw/path"] + 1000
    ),
    "wind/raw/steps is missing": lambda z: z.pop("wind/raw/steps"),
    "wind/raw/observation has the shape (5,)": lambda z: z.__setitem__(
        "wind/raw/observation", z["wind/raw/observation"][:5]
    ),
}


@pytest.mark.parametrize(
    ("name", "entry"),
    [("analysis.json", k) for k in _JSON_EDITS] + [("examples.npz", k) for k in _NPZ_EDITS],
)
def test_a_results_file_of_a_wrong_inner_structure_is_one_error(
    analysed_run: Path, tmp_path: Path, name: str, entry: str
) -> None:
    """An analysis.json or examples.npz whose top level was right but an inner entry wrong (a
    list for an object, a key missing in a table, an array of another shape or dtype) raised
    a KeyError, TypeError, ValueError or IndexError from the report: now one error naming the
    file and the entry, and no report folder."""
    import json
    import shutil

    root = tmp_path / "run"
    shutil.copytree(analysed_run, root)
    adir = root / "analysis" / "unconstrained"
    if name == "analysis.json":
        data = json.loads((adir / name).read_text())
        _JSON_EDITS[entry](data)
        (adir / name).write_text(json.dumps(data))
    else:
        with np.load(adir / name) as z:
            arrays = {k: z[k] for k in z.files}
        _NPZ_EDITS[entry](arrays)
        np.savez(adir / name, **arrays)
        # (as its writer recorded it: a file changed since it was written is made again)
        from gatetrace._io import sha256_file

        data = json.loads((adir / "analysis.json").read_text())
        data["meta"]["files"]["examples.npz"] = sha256_file(adir / name)
        (adir / "analysis.json").write_text(json.dumps(data))
    with pytest.raises(GatetraceError) as err:
        write_report(root)
    msg = str(err.value)
    assert msg.startswith(str(adir / name)) and entry in msg, msg
    assert sorted(p.name for p in root.iterdir()) == ["analysis", "traces"]


def test_a_results_file_as_written_passes_the_check(analysed_run: Path) -> None:
    """The check takes every analysis the protocol writes (e.g. undefined statistics, a
    per-trajectory summary) as it is."""
    from gatetrace.analysis import load_results
    from gatetrace.trace import read_traces

    tr = read_traces(analysed_run / "traces" / "unconstrained.parquet")
    data, arrays = load_results(analysed_run / "analysis" / "unconstrained", tr)
    assert _example_row(data)["undefined"] == "" and "wind/raw/path" in arrays


@pytest.mark.usefixtures("blank_alignment_figures")
def test_the_results_check_takes_trajectory_ids_below_zero(tmp_path: Path) -> None:
    """A trace file's trajectory ids are whole numbers, not checked to be ≥ 0: the check of
    the results read them as counts and refused the analysis it had just made of one."""
    from gatetrace.report import write_trace_report

    tr = synthetic_traces(2, 40, seed=4, groups=GROUPS)
    tr.trajectory = tr.trajectory - 5
    src = write_traces(tmp_path / "t.parquet", tr)
    md = write_trace_report([src], tmp_path / "rep").with_suffix(".md").read_text()
    assert "trajectory -5" in md


@pytest.mark.usefixtures("blank_alignment_figures")
def test_an_uplift_cv_over_a_mean_near_the_baseline_has_a_note(tmp_path: Path) -> None:
    """An uplift averaging near 0 (a gate near 0.5) had a CV of thousands of % with no word: the
    uplift's zero is the 0.5 baseline, so that CV measures the mean's nearness to it."""
    import json

    from gatetrace.analysis.stats import UPLIFT_CV_NOTE

    root, path, data = _reported_analysis(tmp_path)
    up = data["uplift_stats_pct"]
    near, far = list(up)[:2]
    up[near].update(mean=1.2, std=50.0, cv_pct=4166.7)
    up[far].update(mean=-60.0, std=20.0, cv_pct=33.3)
    data["share_stats_pct"][near].update(mean=1.2, std=50.0, cv_pct=4166.7)
    path.write_text(json.dumps(data))
    write_report(root)
    md = (root / "report" / "report.md").read_text()
    rows = [ln for ln in md.splitlines() if ln.startswith(f"| {near} | 1.200 | 50.000 |")]
    assert len(rows) == 2  # the share row and the uplift row
    notes = [UPLIFT_CV_NOTE in r.replace("\\|", "|") for r in rows]
    assert notes == [False, True]  # a share's zero is a real zero: no note there
    far_row = next(ln for ln in md.splitlines() if ln.startswith(f"| {far} | -60.000 |"))
    assert UPLIFT_CV_NOTE not in far_row.replace("\\|", "|")
    assert "its CV grows without bound as the mean nears 0.5" in md


def test_the_ig_note_says_how_many_steps_were_attributed_again() -> None:
    """Integrated gradients with their incomplete steps' nodes doubled: the note gives the
    share complete before and after, and how many steps got more nodes; a result where none
    did (or of a version without the record) says only the share."""
    from gatetrace.report.report import Report, _ig_note

    def note(ig: dict) -> str:
        rep = Report("t")
        _ig_note(rep, {"checks": {"ig_completeness": ig}})
        return rep.blocks[0][1]

    ig = {"fraction_within_1pct": 0.43, "fraction_within_1pct_first": 0.337,
          "rows_by_nodes": {"32": 719, "64": 1417}}  # fmt: skip
    assert "on 43 % of the steps (34 % at the first node count; 1,417 steps attributed again" in (
        note(ig)
    )
    ig["rows_by_nodes"] = {"32": 2136}
    assert "on 43 % of the steps: read the rankings" in note(ig)
    assert "on 43 % of the steps: read the rankings" in note({"fraction_within_1pct": 0.43})


@pytest.mark.usefixtures("blank_alignment_figures")
def test_an_analysis_net_of_a_polynomial_trend_names_its_degree(tmp_path: Path) -> None:
    """With ``trend_degree`` 3 Table 5 names the degree in both of its net-of-time columns and
    the summary says which trend was taken out (the columns read as net of a line)."""
    from gatetrace.analysis import AnalysisConfig
    from gatetrace.report import write_trace_report

    src = write_traces(tmp_path / "t.parquet", synthetic_traces(3, 120, seed=2))
    md = write_trace_report([src], tmp_path / "rep", config=AnalysisConfig(trend_degree=3))
    text = md.with_suffix(".md").read_text()
    heads = [ln for ln in text.splitlines() if ln.startswith("| category | DTW mean")]
    assert heads and all(
        "| ρ net of time (degree 3), mean |" in h and "| pooled q* net of time (degree 3) |" in h
        for h in heads
    )
    assert "each series' degree-3 trend in time over the flight taken out" in text
