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
