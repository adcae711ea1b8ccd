"""Follow-ups of a review of the report and the analysis CLI."""

from __future__ import annotations

from pathlib import Path

import pytest

from gatetrace.errors import GatetraceError
from gatetrace.groups import GroupSpec
from gatetrace.report import write_report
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
