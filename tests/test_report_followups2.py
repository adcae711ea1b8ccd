"""Follow-ups of a review of the report read as a safety reviewer who must file it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gatetrace.analysis import AnalysisConfig, analyze_traces
from gatetrace.groups import GroupSpec
from gatetrace.report import write_trace_report
from gatetrace.report.report import Report, _summary
from gatetrace.trace import write_traces
from gatetrace.trace.synthetic import synthetic_traces


def test_the_html_renders_the_paragraphs_bold_and_code_rather_than_their_markdown():
    """The summary's variant names (``**v**``) and the faithfulness section's command (in
    backticks) showed their asterisks and backticks in the HTML."""
    rep = Report("t")
    rep.p("**unconstrained** (2 trajectories): run `gatetrace explain a b` where p* < 0.05 & 1")
    html = rep.html()
    assert (
        "<p><strong>unconstrained</strong> (2 trajectories): run "
        "<code>gatetrace explain a b</code> where p* &lt; 0.05 &amp; 1</p>" in html
    ), html
    assert "**" not in html and "`" not in html
    # the Markdown keeps its markup
    assert "**unconstrained** (2 trajectories): run `gatetrace explain a b`" in rep.markdown()


GROUPS = GroupSpec.from_sizes(("wind", "penalty", "distance"), (3, 2, 1))


def _trace_report(tmp_path, tr, name: str = "v") -> str:
    path = write_traces(tmp_path / f"{name}.parquet", tr)
    return write_trace_report([path], tmp_path / "rep").with_suffix(".md").read_text()


def test_the_captions_say_the_example_trajectory_failed_where_none_succeeded(
    tmp_path, blank_alignment_figures
):
    """The default example is the first successful trajectory; where every flight failed it is
    the first, and Figures 6–7 and the alignment figures showed a failed flight as
    "trajectory 0" without a word; Table 5 read "over 1 trajectories"."""
    tr = synthetic_traces(1, 30, seed=2, steps_per_second=2, groups=GROUPS, variant="v")
    tr.outcome[:] = "collision"
    md = _trace_report(tmp_path, tr)
    what = "trajectory 0 (collision; no trajectory of v succeeded)"
    assert f"Figure 6 (v). Share p_t,k = g/(Σg+ε) of each category over {what}." in md
    assert f"Figure 7 (v). Uplift (g − 0.5)/0.5 × 100 % of each category over {what}." in md
    assert f"*Alignment (v, wind, raw, {what}): (A)" in md
    assert "raw observation, over 1 trajectory (paper Table 3)" in md
    assert "1 trajectories" not in md


def test_the_captions_name_a_chosen_example_trajectorys_outcome_and_not_a_success(
    tmp_path, blank_alignment_figures
):
    tr = synthetic_traces(2, 30, seed=2, steps_per_second=2, groups=GROUPS, variant="v")
    tr.outcome[tr.slices()[1]] = "timeout"
    path = write_traces(tmp_path / "v.parquet", tr)
    md = write_trace_report([path], tmp_path / "rep", AnalysisConfig(example_trajectory=1))
    md = md.with_suffix(".md").read_text()
    assert "each category over trajectory 1 (timeout)." in md
    assert "*Alignment (v, wind, raw, trajectory 1 (timeout)): (A)" in md
    assert "over 2 trajectories (paper Table 3)" in md
    # a successful example is named as before
    md = _trace_report(
        tmp_path / "ok", synthetic_traces(2, 30, seed=2, steps_per_second=2, groups=GROUPS)
    )
    assert (
        "each category over trajectory 0." in md
        and "*Alignment (v, wind, raw, trajectory 0): (A)" in md
    )


def _summary_of(traces: dict) -> str:
    results = {
        v: (json.loads(json.dumps(analyze_traces(t).to_dict())), None) for v, t in traces.items()
    }
    rep = Report("t")
    _summary(rep, traces, results)
    return "\n".join(b[1] for b in rep.blocks if b[0] == "p")


def _ungated(seed: int):
    tr = synthetic_traces(2, 12, seed=seed, steps_per_second=2, groups=GROUPS, variant="ungated")
    tr.gates[:] = 1.0
    tr.shares[:] = 1.0 / 3
    return tr


def test_an_ungated_trace_alone_is_not_called_the_baseline_of_others():
    """A report of the ungated variant's traces alone (or of ungated ones only) called it "the
    baseline of the others' outcomes and rewards", with no other in the report."""
    for traces in ({"ungated": _ungated(0)}, {"a": _ungated(0), "b": _ungated(1)}):
        text = _summary_of(traces)
        assert "its gates are constant (no gating)" in text, text
        assert "the others'" not in text, text
        assert "the report holds no trace of gates that vary for it to be the baseline of." in text
    gated = synthetic_traces(2, 12, seed=2, steps_per_second=2, groups=GROUPS, variant="v")
    text = _summary_of({"ungated": _ungated(0), "v": gated})
    assert "it is the baseline of the others' outcomes and rewards." in text, text


def test_the_faithfulness_caption_of_an_ungated_policy_says_its_share_bars_are_1_over_k(tmp_path):
    """The figure draws an ungated policy's mean shares (1/K each) beside its effects while its
    table reads "(no gates)"; the caption called them "the mean share" without a word."""
    from gatetrace.explain import ExplainConfig, explain, write_explanation
    from gatetrace.report.report import _faithfulness
    from test_explain import recorded, small_policy

    md = {}
    for variant in ("ungated", "unconstrained"):
        policy = small_policy(6, variant=variant)
        tr = recorded(policy)
        ex = explain(policy, tr, ExplainConfig(ig_steps=0))
        ex.meta.update(trace_sha256="t" * 64, model_sha256="m" * 64)
        write_explanation(ex, tmp_path / variant)
        rep = Report("r")
        (tmp_path / "fig").mkdir(exist_ok=True)
        _faithfulness(rep, variant, tmp_path / variant, "t" * 64, tmp_path / "fig", tr)
        md[variant] = rep.markdown()
    k = len(tr.meta.groups.names)
    assert (
        "*Faithfulness (ungated): per group the mean share, and its fraction of the total mean "
        f"ablation effect (its gates are all 1, so each share bar is 1/K = {1 / k:.3f}: no "
        "priority to rank the effects against).*" in md["ungated"]
    ), md["ungated"]
    assert (
        "*Faithfulness (unconstrained): per group the mean share, and its fraction of the total "
        "mean ablation effect.*" in md["unconstrained"]
    )


def test_table_6_quotes_the_papers_delta_figures_for_the_urban_drones_groups_only(
    tmp_path, blank_alignment_figures
):
    """Table 6's caption quoted the paper's "DTW −39 % wind, −19 % distance" for any trace,
    an own env's of other groups too."""
    from gatetrace.groups import URBAN_DRONE_GROUPS

    own = _trace_report(tmp_path / "own", synthetic_traces(2, 40, seed=1, groups=GROUPS))
    assert "Table 6 (v). Change from raw to one-second delta observation" in own
    assert "−39 %" not in own
    urban = synthetic_traces(2, 40, seed=1, groups=URBAN_DRONE_GROUPS)
    md = _trace_report(tmp_path / "urban", urban)
    assert "delta observation (paper: DTW −39 % wind, −19 % distance)" in md


# -- a second Ctrl-C while a stopped report cleans up -------------------------------------


@pytest.fixture(autouse=True)
def _python_sigint():
    """SIGINT as Python sets it, for the Ctrl-Cs these tests send: a shell's background job,
    as a CI run may be, starts with it ignored, and a Ctrl-C raised then was dropped (two
    tests failed in a background run)."""
    import signal

    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


def _second_stop_in(monkeypatch, module, name: str, sig=None) -> list[int]:
    """Make ``module.name`` (a cleanup step) deliver ``sig`` (Ctrl-C) to the process once, at
    its first call, before it does its work: a second Ctrl-C soon after the first; returns
    the calls' count, one entry each."""
    import signal

    sig = signal.SIGINT if sig is None else sig
    real = getattr(module, name)
    calls: list[int] = []

    def step(*a, **kw):
        calls.append(1)
        if len(calls) == 1:
            signal.raise_signal(sig)
        return real(*a, **kw)

    monkeypatch.setattr(module, name, step)
    return calls


def _stopped_fill(tmp):
    (tmp / "figures").mkdir()
    for i in range(20):
        (tmp / "figures" / f"f{i}.svg").write_text("<svg/>")
    raise KeyboardInterrupt


def test_a_second_ctrl_c_while_a_stopped_report_cleans_up_leaves_no_temporary_folder(
    tmp_path, monkeypatch
):
    import shutil

    import pytest

    from gatetrace.report.report import _write

    # (the second Ctrl-C, 20 ms after the first, stopped the removal of the temporary folder
    # midway: a .report.XXXXXXXX folder stayed, swept only once it was an hour old)
    calls = _second_stop_in(monkeypatch, shutil, "rmtree")
    with pytest.raises(KeyboardInterrupt):
        _write(tmp_path / "report", lambda fig_dir: _stopped_fill(fig_dir.parent))
    assert calls
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_ctrl_c_while_a_failed_report_cleans_up_stops_once_it_has(tmp_path, monkeypatch):
    import shutil

    import pytest

    from gatetrace._io import swap_in_folder
    from gatetrace.errors import GatetraceError

    def failed(tmp):
        (tmp / "a").write_text("1")
        raise GatetraceError("the report could not be made")

    # (the stop is not lost: it comes once the folder is gone, in place of the error)
    _second_stop_in(monkeypatch, shutil, "rmtree")
    with pytest.raises(KeyboardInterrupt):
        swap_in_folder(tmp_path / "report", failed)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_second_ctrl_c_while_a_stopped_write_cleans_up_leaves_no_temporary_file(
    tmp_path, monkeypatch
):
    import pathlib

    import pytest

    from gatetrace._io import atomic_path

    _second_stop_in(monkeypatch, pathlib.Path, "unlink")
    with pytest.raises(KeyboardInterrupt), atomic_path(tmp_path / "sub" / "report.md") as tmp:
        tmp.write_text("half")
        raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# -- Table 4 of a curriculum run without its summary.json ---------------------------------

_CURRICULUM_ROWS = [
    # episodes, cumulative, rolling (every episode), start reach, rolling at the reach
    (10, 0.90, 0.90, 0.5, 0.90),
    (20, 0.96, 0.97, 0.5, 0.97),  # (the level's rate: the curriculum moves on to reach 1)
    (30, 0.96, 0.96, 1.0, float("nan")),  # (no whole window at reach 1 yet)
    (40, 0.95, 0.95, 1.0, 0.60),
    (50, 0.96, 0.96, 1.0, 0.97),  # (the task's own rolling window reaches 95 %)
]


def _curriculum_metrics(path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    head = (
        "step,episodes,Environment/Cumulative Reward,Losses/Value Loss,Success/Cumulative Rate,"
        "Success/Rolling Rate,Curriculum/Start Reach,Curriculum/Rolling Rate At Reach"
    )
    rows = [head] + [
        f"{i * 1000},{e},{i},{1 / (i + 1)},{c},{r},{reach},{'' if at != at else at}"
        for i, (e, c, r, reach, at) in enumerate(_CURRICULUM_ROWS)
    ]
    path.write_text("\n".join(rows) + "\n")


def test_the_rolling_convergence_of_a_curriculum_run_is_its_tasks_own(tmp_path):
    from gatetrace.report.figures import read_metrics
    from gatetrace.report.report import _rolling_first

    # (without summary.json it was read from Success/Rolling Rate, which counts the episodes
    # begun at lower reaches too: 95 % at episode 20, on the curriculum's easy starts)
    _curriculum_metrics(tmp_path / "metrics.csv")
    m = read_metrics(tmp_path / "metrics.csv")
    assert _rolling_first(m) == 50
    del m["Curriculum/Rolling Rate At Reach"], m["Curriculum/Start Reach"]
    assert _rolling_first(m) == 20  # (a run without a curriculum: every episode's window)


@pytest.mark.usefixtures("blank_alignment_figures")
def test_table_4_of_a_curriculum_run_without_its_summary_says_which_window(tmp_path, monkeypatch):
    import numpy as np

    import gatetrace.report.figures as F
    from gatetrace.report import write_report

    # (the figures drawn, not rendered to PNG: the test is of Table 4)
    monkeypatch.setattr(F, "_save", lambda fig, path: Path(path))

    run = tmp_path / "run"
    _curriculum_metrics(run / "train" / "mine" / "metrics.csv")
    tr = synthetic_traces(2, 12, seed=3, groups=GROUPS)
    tr.obs[:] = 0.5
    tr.position[:] = np.nan
    write_traces(run / "traces" / "mine.parquet", tr)
    write_report(run)
    md = (run / "report" / "report.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| mine | 4000 |"))
    assert row.split(" | ")[3:5] == ["not in metrics.csv", "50"], row  # (it said 20 and 20)
    assert (
        "at the metrics rows; at the metrics rows of a run with a start curriculum, the rolling "
        "window of the episodes begun at the full reach, Curriculum/Rolling Rate At Reach, and "
        "no criterion episode: its Success/Cumulative Rate counts the episodes begun at lower "
        "reaches too)"
    ) in md


def test_a_sigterm_while_a_stopped_report_cleans_up_is_delivered_once_it_has(tmp_path, monkeypatch):
    import shutil
    import signal

    import pytest

    from gatetrace._io import swap_in_folder

    class Stopped(Exception):
        pass

    def terminate(*_a):
        raise Stopped

    # (held off during the cleanup of a Ctrl-C, it is another stop, not the same one again)
    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        _second_stop_in(monkeypatch, shutil, "rmtree", signal.SIGTERM)
        with pytest.raises(Stopped):
            swap_in_folder(tmp_path / "report", _stopped_fill)
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
