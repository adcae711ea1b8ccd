"""Follow-ups of a review of the report and the analysis CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gatetrace.analysis import AnalysisConfig, analyze_traces
from gatetrace.errors import GatetraceError
from gatetrace.groups import GroupSpec
from gatetrace.report import write_report
from gatetrace.report.report import Report, _summary
from gatetrace.trace import write_traces
from gatetrace.trace.synthetic import synthetic_traces

GROUPS = GroupSpec.from_sizes(("wind", "penalty", "distance"), (3, 2, 1))


def _pipeline(root: Path) -> Path:
    tr = synthetic_traces(2, 30, seed=4, lags={"wind": 3}, groups=GROUPS, variant="unconstrained")
    write_traces(root / "traces" / "unconstrained.parquet", tr)
    return root


@pytest.mark.parametrize(
    "inside", ["analysis", "analysis/unconstrained", "traces", "train", "explain", "explain/x/y"]
)
def test_the_report_folder_may_not_be_one_the_report_reads(tmp_path, inside):
    """``gatetrace report RUN -o RUN/analysis`` wrote the analyses it made into
    RUN/analysis/<variant>/ and then swapped its report in for that folder: the analyses were
    lost, and RUN/analysis was a report folder."""
    run = _pipeline(tmp_path / "run")
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    top = inside.split("/")[0]
    with pytest.raises(GatetraceError, match=f"may not be the run folder's {top}/"):
        write_report(run, run / inside)
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before  # nothing written


def test_a_report_folder_beside_the_inputs_is_written(tmp_path, blank_alignment_figures):
    run = _pipeline(tmp_path / "run")
    html = write_report(run, run / "analysis-report")
    assert html.is_file() and (run / "analysis" / "unconstrained" / "analysis.json").is_file()


def test_dollar_signs_in_trace_names_are_drawn_as_written(tmp_path, monkeypatch):
    """Matplotlib reads text between two dollar signs as mathtext: a trace file
    ``b$\\foo$.parquet`` was a ValueError of its parser (a traceback, no report) and
    ``a$x$.parquet`` was labelled with an italic x."""
    import matplotlib.text

    import gatetrace.report.figures as F
    from gatetrace.report import write_trace_report

    drawn: list = []
    save = F._save

    def keep(fig, path):
        drawn.append(fig)
        return save(fig, path)

    monkeypatch.setattr(F, "_save", keep)
    tr = synthetic_traces(2, 20, seed=3, lags={"wind": 2}, groups=GROUPS, variant="v")
    names = ("b$\\foo$", "a$x$")
    paths = [write_traces(tmp_path / f"{n}.parquet", tr) for n in names]
    write_trace_report(paths, tmp_path / "rep")
    assert (tmp_path / "rep" / "figures" / "fig_align_a$x$_wind_raw.png").is_file()
    texts = [
        t
        for fig in drawn
        for t in fig.findobj(matplotlib.text.Text)
        if any(n in t.get_text().replace("\\$", "$") for n in names)
    ]
    assert len(texts) >= 2 * 7  # each file's map, share, uplift, heatmap and 3 alignments
    for t in texts:
        shown, math = t._preprocess_math(t.get_text())
        assert not math and any(n in shown for n in names), shown


def _summary_text(tr, cfg: AnalysisConfig | None = None) -> str:
    data = json.loads(json.dumps(analyze_traces(tr, cfg).to_dict()))
    rep = Report("t")
    _summary(rep, {"v": tr}, {"v": (data, None)})
    return rep.blocks[1][1]


def test_the_summary_counts_one_trajectory_and_one_pooled_cell_in_the_singular():
    """An analysis of one trajectory read "wind (raw) in 1 of 1 trajectories", and one whose
    pooled test is of one category and mode "the 1 categories and modes corrected at once"."""
    tr = synthetic_traces(1, 200, seed=4, lags={"wind": 3}, groups=GROUPS, variant="v")
    text = _summary_text(tr)
    assert "wind (raw) in 1 of 1 trajectory." in text, text
    assert "trajectories." not in text and "the 4 categories and modes corrected at once" in text
    tr.obs[:, 5] = 0.5  # (distance constant: wind raw is the only cell pooled)
    text = _summary_text(tr, AnalysisConfig(delta_categories=()))
    assert "(signed Stouffer on their p*, the one category and mode pooled), wind (raw" in text
    assert "1 categories" not in text, text
    # several trajectories keep the plural
    text = _summary_text(synthetic_traces(3, 200, seed=4, lags={"wind": 3}, groups=GROUPS))
    assert " of 3 trajectories." in text, text


def test_a_trace_file_given_twice_to_write_trace_report_is_named_so(tmp_path, monkeypatch):
    """``write_trace_report(["a.parquet", "./a.parquet"], …)`` said "two trace files have the
    name 'a' (a.parquet and a.parquet)", as if they were two files (the CLI said it right)."""
    from gatetrace.report import write_trace_report

    _pipeline(tmp_path)
    monkeypatch.chdir(tmp_path / "traces")
    with pytest.raises(GatetraceError, match=r"^unconstrained\.parquet is given twice; give each"):
        write_trace_report(["unconstrained.parquet", "./unconstrained.parquet"], tmp_path / "r")
    assert not (tmp_path / "r").exists()


def test_one_trajectory_and_a_lag_of_one_step_are_named_in_the_singular(
    tmp_path, monkeypatch, blank_alignment_figures
):
    """Figure 5's title read "v: 1 inference trajectories", and the DTW sentence of traces of
    one step per second "with n = 1 steps (one second)"."""
    import gatetrace.report.report as report
    from gatetrace.report import write_trace_report

    titles = []
    drawn = report.F.trajectory_map

    def keep(tr, path, title):
        titles.append(title)
        return drawn(tr, path, title)

    monkeypatch.setattr(report.F, "trajectory_map", keep)
    tr = synthetic_traces(1, 40, seed=2, steps_per_second=1, groups=GROUPS, variant="v")
    path = write_traces(tmp_path / "v.parquet", tr)
    md = write_trace_report([path], tmp_path / "rep").with_suffix(".md").read_text()
    assert titles == ["v: 1 inference trajectory"]
    assert "with n = 1 step (one second)." in md and "= 1 steps" not in md


def _metrics(path: Path, reward: str, loss: str = "0.5") -> None:
    from gatetrace.train.metrics import METRIC_COLUMNS

    path.parent.mkdir(parents=True, exist_ok=True)
    values = {"step": None, "Environment/Cumulative Reward": reward, "Losses/Value Loss": loss}
    rows = [
        ",".join(str(i * 100) if c == "step" else values.get(c, "1") for c in METRIC_COLUMNS)
        for i in range(1, 4)
    ]
    path.write_text(",".join(METRIC_COLUMNS) + "\n" + "\n".join(rows) + "\n")


def test_a_training_figure_of_no_values_is_a_sentence_and_a_run_without_them_is_named(
    tmp_path, blank_alignment_figures
):
    """A run in whose summary periods no episode ended has no cumulative reward on any row
    (NaN): Figure 3 was drawn empty, and a run without a line was left out of it, without a
    word."""
    run = _pipeline(tmp_path / "run")
    _metrics(run / "train" / "unconstrained" / "metrics.csv", reward="")
    md = write_report(run).with_suffix(".md").read_text()
    assert (
        "Figure 3 (cumulative episode reward) is not drawn: no row of the training metrics "
        "(train/<variant>/metrics.csv) holds a value of Environment/Cumulative Reward (no "
        "episode ended in any summary period)." in md
    ), md
    assert "fig03_reward.png" not in md and "figures/fig04_value_loss.png" in md
    assert not (run / "report" / "figures" / "fig03_reward.png").exists()
    _metrics(run / "train" / "constrained" / "metrics.csv", reward="2.5")
    md = write_report(run).with_suffix(".md").read_text()
    assert (
        "*Figure 3. Cumulative reward during training (thin: per summary period; thick: moving "
        "mean); no line of unconstrained: its metrics.csv holds no value of Environment/"
        "Cumulative Reward.*" in md
    ), md
    assert (
        "*Figure 4. Value loss during training (thin: per summary period; thick: moving "
        "mean).*" in md
    )


def test_the_summary_of_a_grouping_of_one_group_names_its_largest_share_in_the_singular():
    groups = GroupSpec.from_sizes(("x",), (6,))
    text = _summary_text(synthetic_traces(2, 30, seed=1, groups=groups, lags={"x": 2}))
    assert "Largest mean share: x 100.0 % (1/K = 100.0 %)." in text, text
    assert "Largest mean shares: distance" in _summary_text(synthetic_traces(2, 30, groups=GROUPS))


def test_table_4s_final_values_say_why_they_are_not_there(tmp_path, blank_alignment_figures):
    """A last summary period in which no episode ended has no cumulative reward (NaN): Table 4
    read "undefined" without why; metrics without a success rate or episode count left those
    cells blank."""
    run = _pipeline(tmp_path / "run")
    _metrics(run / "train" / "unconstrained" / "metrics.csv", reward="2.5")
    csv_path = run / "train" / "unconstrained" / "metrics.csv"
    lines = csv_path.read_text().splitlines()
    head = lines[0].split(",")
    last = lines[-1].split(",")
    last[head.index("Environment/Cumulative Reward")] = ""
    csv_path.write_text("\n".join([*lines[:-1], ",".join(last)]) + "\n")
    md = write_report(run).with_suffix(".md").read_text()
    row = next(x for x in md.splitlines() if x.startswith("| unconstrained | 300 |"))
    assert row.endswith(
        "| 1.000 | undefined (no episode ended in the last summary period) | 0.500 |"
    ), row
    # another trainer's metrics: the reward and value loss alone
    csv_path.write_text(
        "step,Environment/Cumulative Reward,Losses/Value Loss\n100,1,0.5\n200,2,0.25\n"
    )
    md = write_report(run).with_suffix(".md").read_text()
    row = next(x for x in md.splitlines() if x.startswith("| unconstrained | 200 |"))
    assert row == (
        "| unconstrained | 200 | not in metrics.csv | not in metrics.csv | not in metrics.csv "
        "| not in metrics.csv | 2.000 | 0.250 |"
    ), row


def test_alignment_figures_of_names_that_join_alike_are_two_files(
    tmp_path, blank_alignment_figures
):
    """Trace files ``a`` and ``a_b`` with the categories ``b_c`` and ``c`` both named their
    alignment figure fig_align_a_b_c_raw.png: the second was drawn over the first, and the
    report showed it twice."""
    from gatetrace.report import write_trace_report

    groups = GroupSpec.from_sizes(("b_c", "c"), (2, 1))
    tr = synthetic_traces(2, 30, seed=2, lags={"b_c": 2, "c": 1}, groups=groups)
    paths = [write_traces(tmp_path / f"{n}.parquet", tr) for n in ("a", "a_b")]
    md = write_trace_report(paths, tmp_path / "rep").with_suffix(".md").read_text()
    links = [x for x in md.splitlines() if x.startswith("![Alignment")]
    assert "(figures/fig_align_a_b_c_raw.png)" in links[0] and "(a, b_c, raw" in links[0]
    shown = [x[x.rindex("(") + 1 : -1] for x in links]
    assert len(shown) == len(set(shown)) == 8, shown
    assert "figures/fig_align_a_b_c_raw_2.png" in shown
    assert all((tmp_path / "rep" / f).is_file() for f in shown)


def test_an_analysis_setting_a_trace_file_cannot_take_names_the_file(tmp_path):
    """``write_trace_report([a, b], out, AnalysisConfig(example_trajectory=2))`` with b of two
    trajectories said "example trajectory 2 is not in the traces [0, 1]", not of which file."""
    from gatetrace.report import write_trace_report

    a = write_traces(tmp_path / "a.parquet", synthetic_traces(3, 20, seed=1, groups=GROUPS))
    b = write_traces(tmp_path / "b.parquet", synthetic_traces(2, 20, seed=1, groups=GROUPS))
    with pytest.raises(GatetraceError) as err:
        write_trace_report([a, b], tmp_path / "rep", AnalysisConfig(example_trajectory=2))
    assert str(err.value) == (
        f"trace file {b}: example trajectory 2 is not in the traces [0, 1]"
    ), err.value
    assert not (tmp_path / "rep").exists()


def test_a_folder_of_ones_own_report_html_is_not_replaced(tmp_path: Path, capsys) -> None:
    """Any file named report.html made its folder an earlier report, and the report replaced
    the folder with one's own page in it; an earlier report's HTML is still replaced."""
    from gatetrace.cli import main
    from gatetrace.trace import write_traces
    from gatetrace.trace.synthetic import synthetic_traces

    trace = write_traces(tmp_path / "t.parquet", synthetic_traces(2, [40, 30], seed=0))
    rep = tmp_path / "rep"
    rep.mkdir()
    (rep / "report.html").write_text("<!DOCTYPE html><title>My site survey</title>")
    assert main(["report", str(trace), "-o", str(rep), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "exists and is not an earlier report" in err and err.count("\n") == 1
    assert (rep / "report.html").read_text() == "<!DOCTYPE html><title>My site survey</title>"
    earlier = "<!DOCTYPE html>\n<html><head><title>gatetrace report: earlier</title>"
    (rep / "report.html").write_text(earlier)  # (as a report writes its head)
    assert main(["report", str(trace), "-o", str(rep), "--no-progress"]) == 0  # (replaced)
    made = (rep / "report.html").read_text()
    assert made != earlier and "<title>gatetrace report: " in made[:200]
