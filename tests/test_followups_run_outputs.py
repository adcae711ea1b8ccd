"""Follow-ups of earlier reviews: the pipeline's progress bars of its rollout, explain and
report stages."""

from __future__ import annotations

import shutil
from pathlib import Path

from gatetrace.pipeline import Budget, run_pipeline
from test_pipeline import _files

#: The shipped pretrained runs (copied, not trained) flown once: a pipeline in seconds.
ONE_FLIGHT = Budget("one-flight", preset="cpu", pretrained=True, total_steps=None, trajectories=1)


def _contents(folder: Path) -> dict[str, bytes]:
    """Every file below ``folder`` (by its path there) with its bytes."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in _files(folder)}


# --- the pipeline's progress bars -------------------------------------------------------------


def test_the_pipelines_rollout_explain_and_report_show_bars_and_write_the_same_files(
    tmp_path, capsys, monkeypatch
) -> None:
    # (only the training had a bar: the rollouts, the explain stage and the report ran for
    # many seconds without one, where gatetrace rollout, explain and report show theirs)
    monkeypatch.setenv("TTY_COMPATIBLE", "1")  # (stderr taken for a terminal)
    off = tmp_path / "off" / "pipe"
    run_pipeline(off, ONE_FLIGHT, variants=("ungated",), progress=False)
    assert capsys.readouterr().err == ""  # (nothing of a bar without progress)
    bar = tmp_path / "bar" / "pipe"
    shutil.copytree(off, bar)
    stages = ("rollout", "explain", "report")  # (named: each is done again)
    run_pipeline(bar, ONE_FLIGHT, stages=stages, variants=("ungated",), progress=True)
    err = capsys.readouterr().err
    assert "rollout ungated" in err and "1/1 trajectories ended" in err, err
    assert "explain ungated" in err and "integrated gradients" in err, err
    assert "report" in err and "steps" in err and "done" in err, err
    # the display changes nothing in what is written
    assert _contents(bar) == _contents(off)
