"""Follow-ups of a review of ``gatetrace run``: the pipeline folder given as a link to nothing,
a product folder that takes no new file (refused before any stage does its work), the thread
count the policy is flown and replayed on, and a ``--force`` of other settings that kept the
traces of the old ones."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.errors import GatetraceError
from gatetrace.pipeline import run_pipeline
from test_io import unwritable_folder  # noqa: F401 (a fixture)


def test_a_pipeline_folder_that_links_to_nothing_is_named_as_such(tmp_path, capsys):
    from gatetrace.cli import main

    # (it was "error: cannot write into OUT (File exists)", from the folder made for the lock)
    link = tmp_path / "out"
    link.symlink_to(tmp_path / "nowhere")
    assert main(["run", "--out", str(link), "--stage", "train"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: pipeline folder {link} is a link to {tmp_path / 'nowhere'}, which does not "
        "exist; make that folder first, or give --out another folder"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert not (tmp_path / "nowhere").exists()


@pytest.mark.parametrize("stage", ["rollout", "analyze"])
def test_a_product_folder_that_takes_no_file_is_refused_before_the_stage_works(
    tmp_path,
    monkeypatch,
    unwritable_folder,  # noqa: F811 (the fixture imported from test_io)
    stage,
):
    import gatetrace.analysis
    import gatetrace.trace.rollout

    # (the rollout flew its trajectories, the analysis was made, then the write failed)
    def work(*a, **kw):
        raise AssertionError("the stage did its work before its folder was checked")

    monkeypatch.setattr(gatetrace.trace.rollout, "record_traces", work)
    monkeypatch.setattr(gatetrace.analysis, "analyze_file", work)
    out = tmp_path / "q"
    run_pipeline(out, "quick", stages="train", variants="ungated", progress=False)
    sub = "traces" if stage == "rollout" else "analysis"
    if stage == "analyze":
        (out / "traces").mkdir()
        (out / "traces" / "ungated.parquet").write_bytes(b"not read before the analysis")
    (out / sub).symlink_to(unwritable_folder, target_is_directory=True)
    with pytest.raises(
        GatetraceError, match=f"^cannot write into {out / sub}.*: no file can be made"
    ):
        run_pipeline(out, "quick", stages=stage, variants="ungated", progress=False)


def test_the_policy_is_flown_and_replayed_on_one_thread_whatever_the_machine_has(
    tmp_path, monkeypatch
):
    import torch

    import gatetrace.explain
    import gatetrace.trace.rollout
    from gatetrace._threads import set_compute_threads
    from gatetrace.pipeline import Budget

    # (the rollout and explain stages ran on torch's default, the machine's core count, where
    # gatetrace rollout and explain use one thread: the traces' values and action
    # probabilities differed in their last digits between machines and from those commands')
    seen: dict[str, int] = {}
    flown = gatetrace.trace.rollout.record_traces

    def record(*a, **kw):
        seen["rollout"] = torch.get_num_threads()
        return flown(*a, **kw)

    def explain(*a, **kw):
        seen["explain"] = torch.get_num_threads()
        raise KeyboardInterrupt  # (nothing more is needed of it)

    monkeypatch.setattr(gatetrace.trace.rollout, "record_traces", record)
    monkeypatch.setattr(gatetrace.explain, "explain_run", explain)
    one = Budget("one", preset="cpu", pretrained=True, total_steps=None, trajectories=1)
    before = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        with pytest.raises(KeyboardInterrupt):
            run_pipeline(tmp_path / "q", one, stages=("train", "rollout", "explain"),
                         variants="ungated", progress=False)  # fmt: skip
    finally:
        set_compute_threads(before)
    assert seen == {"rollout": 1, "explain": 1}


def test_force_with_other_settings_without_the_rollout_stage_keeps_no_old_traces(tmp_path):
    import json

    # (--force --seed 5 --stage train replaced the runs and the record, and kept the traces
    # flown with seed 0, which the later analyze, explain and report stages used as seed 5's)
    out = tmp_path / "q"
    (out / "train").mkdir(parents=True)
    (out / "traces").mkdir()
    (out / "traces" / "ungated.parquet").write_bytes(b"flown with seed 0")
    (out / "pipeline.json").write_text(json.dumps({"budget": "quick", "seed": 0}))
    before = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    with pytest.raises(GatetraceError, match=r"seed 0 \(now 5\), and --force here would keep "
                       r"its traces \(run the rollout stage with it\)"):  # fmt: skip
        run_pipeline(out, "quick", stages="train", seed=5, force=True, progress=False)
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == before
    assert json.loads((out / "pipeline.json").read_text())["seed"] == 0


def _damage(path: Path) -> None:
    """Flip one byte near the end of ``path`` (inside a model file's tensors)."""
    data = bytearray(path.read_bytes())
    data[-100] ^= 0xFF
    path.write_bytes(bytes(data))


def test_a_damaged_kept_model_is_copied_again_by_the_quick_budget_and_said(tmp_path):
    from gatetrace.train.checkpoint import MODEL_FORMAT, read_file

    # (it was kept as a finished run, and the rollout stage failed on its checksum)
    out = tmp_path / "q"
    run_pipeline(out, "quick", stages="train", variants="ungated", progress=False)
    model = out / "train" / "ungated" / "model.safetensors"
    for damage in (_damage, lambda p: p.write_bytes(p.read_bytes()[:-500])):
        damage(model)
        said: list[str] = []
        run_pipeline(out, "quick", stages="train", variants="ungated", progress=False,
                     echo=said.append)  # fmt: skip
        assert said[0].startswith(f"train   ungated: {model} ") and said[0].endswith(
            "; copying the pretrained run again"
        ), said
        assert said[1].startswith("train   ungated: pretrained run copied"), said
        read_file(model, MODEL_FORMAT)  # (whole again)


def _finished_full_run(tmp_path: Path) -> Path:
    """A pipeline folder of the full budget whose ungated run is finished (the shipped one)."""
    import json
    import shutil

    from gatetrace.train.pretrained import pretrained_run

    out = tmp_path / "f"
    (out / "train").mkdir(parents=True)
    shutil.copytree(pretrained_run("ungated"), out / "train" / "ungated")
    (out / "pipeline.json").write_text(json.dumps({"budget": "full", "seed": 0}))
    return out


def test_a_damaged_model_of_a_run_trained_here_is_refused_before_anything_is_written(tmp_path):
    out = _finished_full_run(tmp_path)
    model = out / "train" / "ungated" / "model.safetensors"
    _damage(model)
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    with pytest.raises(GatetraceError) as err:
        run_pipeline(out, "full", variants="ungated", progress=False)
    assert str(err.value) == (
        f"{model} is damaged: its tensors and metadata do not match the stored checksum; "
        f"pass --force to train the run in {out / 'train' / 'ungated'} again (or move it away)"
    )
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    # the rollout stage alone: refused before any variant is flown
    with pytest.raises(GatetraceError, match=r"is damaged: .*; run the train stage first"):
        run_pipeline(out, "full", stages="rollout", variants="ungated", progress=False)
    assert not (out / "traces").exists()


@pytest.fixture(scope="module")
def quick_ungated(tmp_path_factory) -> Path:
    """A quick-budget pipeline folder of the ungated variant, analysed and explained."""
    out = tmp_path_factory.mktemp("quick") / "q"
    run_pipeline(out, "quick", stages=("train", "rollout", "analyze", "explain"),
                 variants="ungated", progress=False)  # fmt: skip
    return out


_DAMAGES = {
    "deleted": lambda p: p.unlink(),
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]),
    "emptied": lambda p: p.write_bytes(b""),
}


def test_the_markers_record_every_file_their_writers_write(quick_ungated):
    from gatetrace.analysis import protocol
    from gatetrace.explain import run as explain_run

    # (the products checked are those written, not a hand-kept list of them)
    for folder, marker, mod in (
        (quick_ungated / "analysis" / "ungated", "analysis.json", protocol),
        (quick_ungated / "explain" / "ungated", "explain.json", explain_run),
    ):
        import json

        written = {p.name for p in folder.iterdir() if not p.name.startswith(".")}
        assert written == set(mod.RESULT_FILES) == {marker, *mod.PRODUCTS}
        files = json.loads((folder / marker).read_text())["meta"]["files"]
        assert set(files) == written - {marker}


@pytest.mark.parametrize("damage", sorted(_DAMAGES))
def test_an_analysis_with_a_file_deleted_or_truncated_is_not_kept(quick_ungated, tmp_path, damage):
    import shutil

    from gatetrace._io import sha256_file
    from gatetrace.analysis.protocol import (
        PRODUCTS,
        AnalysisConfig,
        damaged_results,
        results_are_of,
    )

    # (only analysis.json and examples.npz were looked at: a table missing was kept)
    sha = sha256_file(quick_ungated / "traces" / "ungated.parquet")
    for name in PRODUCTS:
        folder = tmp_path / name
        shutil.copytree(quick_ungated / "analysis" / "ungated", folder)
        assert results_are_of(folder, sha, AnalysisConfig())
        assert damaged_results(folder) is None
        _DAMAGES[damage](folder / name)
        assert not results_are_of(folder, sha, AnalysisConfig())
        word = "is missing" if damage == "deleted" else "differs from what was written"
        assert damaged_results(folder) == f"{name} {word}"


@pytest.mark.parametrize("damage", sorted(_DAMAGES))
def test_an_explanation_with_a_file_deleted_or_truncated_is_not_kept(
    quick_ungated, tmp_path, damage
):
    import json
    import shutil

    from gatetrace.explain import ExplainConfig, explanation_is_of
    from gatetrace.explain.run import PRODUCTS, damaged_explanation

    meta = json.loads((quick_ungated / "explain" / "ungated" / "explain.json").read_text())["meta"]
    shas = meta["trace_sha256"], meta["model_sha256"]
    for name in PRODUCTS:
        folder = tmp_path / name
        shutil.copytree(quick_ungated / "explain" / "ungated", folder)
        assert explanation_is_of(folder, *shas, ExplainConfig())
        assert damaged_explanation(folder) is None
        _DAMAGES[damage](folder / name)
        assert not explanation_is_of(folder, *shas, ExplainConfig())
        word = "is missing" if damage == "deleted" else "differs from what was written"
        assert damaged_explanation(folder) == f"{name} {word}"


def test_the_pipeline_redoes_a_damaged_analysis_and_explanation_and_says_so(
    quick_ungated, tmp_path, monkeypatch
):
    import shutil

    import gatetrace.report

    monkeypatch.setattr(gatetrace.report, "write_report", lambda out, **kw: out / "report")
    out = tmp_path / "q"
    shutil.copytree(quick_ungated, out)
    (out / "analysis" / "ungated" / "table3.csv").unlink()
    groups = out / "explain" / "ungated" / "groups.csv"
    groups.write_bytes(groups.read_bytes()[:100])
    said: list[str] = []
    run_pipeline(out, "quick", variants="ungated", progress=False, echo=said.append)
    assert "analyze ungated: the earlier results are incomplete (table3.csv is missing); " \
        "analysing again" in said, said  # fmt: skip
    assert "explain ungated: the earlier results are incomplete (groups.csv differs from what " \
        "was written); measuring again" in said, said  # fmt: skip
    assert (out / "analysis" / "ungated" / "table3.csv").read_bytes() == (
        quick_ungated / "analysis" / "ungated" / "table3.csv"
    ).read_bytes()
    assert (
        groups.read_bytes() == (quick_ungated / "explain" / "ungated" / "groups.csv").read_bytes()
    )
    said.clear()  # (and kept the next time)
    run_pipeline(out, "quick", variants="ungated", progress=False, echo=said.append)
    assert f"analyze ungated: results kept ({out / 'analysis' / 'ungated'})" in said
    assert f"explain ungated: results kept ({out / 'explain' / 'ungated'})" in said


def test_an_earlier_versions_analysis_without_digests_is_kept_only_whole(quick_ungated, tmp_path):
    import json
    import shutil

    from gatetrace._io import sha256_file
    from gatetrace.analysis.protocol import AnalysisConfig, damaged_results, results_are_of

    sha = sha256_file(quick_ungated / "traces" / "ungated.parquet")
    folder = tmp_path / "a"
    shutil.copytree(quick_ungated / "analysis" / "ungated", folder)
    data = json.loads((folder / "analysis.json").read_text())
    del data["meta"]["files"]  # (as an earlier version wrote it)
    (folder / "analysis.json").write_text(json.dumps(data))
    assert results_are_of(folder, sha, AnalysisConfig()) and damaged_results(folder) is None
    (folder / "alignment.csv").unlink()
    assert not results_are_of(folder, sha, AnalysisConfig())
    assert damaged_results(folder) == "alignment.csv is missing"


def test_a_report_of_one_variant_says_it_covers_every_variant_traced(
    quick_ungated, tmp_path, monkeypatch
):
    import shutil

    import gatetrace.report

    # (with --variant V it covered every trace file in traces/ without a word)
    monkeypatch.setattr(gatetrace.report, "write_report", lambda out, **kw: out / "report")
    out = tmp_path / "q"
    shutil.copytree(quick_ungated, out)
    said: list[str] = []
    run_pipeline(out, "quick", stages="report", variants="ungated", progress=False,
                 echo=said.append)  # fmt: skip
    assert "report: writing HTML and Markdown" in said, said
    shutil.copyfile(out / "traces" / "ungated.parquet", out / "traces" / "constrained.parquet")
    said.clear()
    run_pipeline(out, "quick", stages="report", variants="ungated", progress=False,
                 echo=said.append)  # fmt: skip
    assert (
        f"report: writing HTML and Markdown of every variant traced in {out / 'traces'} "
        "(constrained, ungated), not of ungated alone"
    ) in said, said
    # a trace file of no variant's, put there by hand: said as such, not as fewer variants
    # (every variant run, it was "…, not of ungated and constrained and unconstrained alone")
    for v in ("constrained", "unconstrained", "mine"):
        shutil.copyfile(out / "traces" / "ungated.parquet", out / "traces" / f"{v}.parquet")
    for variants, alone in (("ungated", ", not of ungated alone"), (None, "")):
        said.clear()
        run_pipeline(out, "quick", stages="report", progress=False, echo=said.append,
                     **({"variants": variants} if variants else {}))  # fmt: skip
        assert said[0] == (
            f"report: writing HTML and Markdown of every variant traced in {out / 'traces'} "
            f"(constrained, mine, unconstrained, ungated){alone}; mine.parquet is no variant's "
            "of the pipeline (not flown by it)"
        ), said


def test_the_lock_file_a_killed_analysis_leaves_goes_with_the_next_read_or_write(
    quick_ungated, tmp_path
):
    import shutil

    from gatetrace.analysis.protocol import analyze_traces, current_results, write_results
    from gatetrace.trace.schema import read_traces_sha256

    # (docs/pipeline.md: a kill -9 during an analysis leaves .analysis.json.lock in its
    # folder; the report's read of the folder, or the next analysis of it, removes it)
    tr, sha = read_traces_sha256(quick_ungated / "traces" / "ungated.parquet")
    folder = tmp_path / "a"
    shutil.copytree(quick_ungated / "analysis" / "ungated", folder)
    lock = folder / ".analysis.json.lock"
    lock.write_bytes(b"")  # (what the killed writer left: no process holds it)
    current_results(folder, tr, sha)  # (the report's read of a kept analysis)
    assert not lock.exists()
    lock.write_bytes(b"")
    write_results(analyze_traces(tr), folder, trace_sha256=sha)
    assert not lock.exists()


def test_the_reports_read_of_an_analysis_redoes_one_with_a_file_missing(quick_ungated, tmp_path):
    import shutil

    from gatetrace.analysis.protocol import current_results
    from gatetrace.trace.schema import read_traces_sha256

    # (write_report reads each variant's analysis with current_results: one missing a table
    # was read, and the report made without it)
    tr, sha = read_traces_sha256(quick_ungated / "traces" / "ungated.parquet")
    folder = tmp_path / "a"
    shutil.copytree(quick_ungated / "analysis" / "ungated", folder)
    (folder / "delta_change.csv").unlink()
    current_results(folder, tr, sha)
    assert (folder / "delta_change.csv").read_bytes() == (
        quick_ungated / "analysis" / "ungated" / "delta_change.csv"
    ).read_bytes()


@settings(max_examples=40, deadline=None)
@given(
    contents=st.lists(st.binary(max_size=40), min_size=1, max_size=5),
    damage=st.lists(st.sampled_from(["keep", "delete", "change"]), min_size=5, max_size=5),
)
def test_changed_files_names_exactly_the_files_deleted_or_changed(tmp_path_factory, contents,
                                                                  damage):  # fmt: skip
    from gatetrace._io import changed_files, file_digests

    folder = tmp_path_factory.mktemp("f")
    names = [f"f{i}.csv" for i in range(len(contents))]
    for n, c in zip(names, contents, strict=True):
        (folder / n).write_bytes(c)
    recorded = file_digests(folder, names)
    want = []
    for n, c, d in zip(names, contents, damage, strict=False):
        if d == "delete":
            (folder / n).unlink()
        elif d == "change":
            (folder / n).write_bytes(c + b"x")
        if d != "keep":
            want.append(n)
    assert changed_files(folder, recorded, names) == want
    assert changed_files(folder, {**recorded, "other.csv": "0" * 64}, names) is None


@pytest.mark.parametrize(
    ("option", "what"), [("--stage", "stages must be among"), ("--variant", "variants must be")]
)
def test_an_unknown_stage_or_variant_is_refused_before_the_folders_settings_are_said(
    tmp_path, capsys, option, what
) -> None:
    # `budget 'quick', seed 0 (from OUT/pipeline.json)` was printed, then the error
    import json

    from gatetrace.cli import main

    out = tmp_path / "out"
    out.mkdir()
    (out / "pipeline.json").write_text(json.dumps({"budget": "quick", "seed": 0}))
    assert main(["run", "--out", str(out), option, "nosuch"]) == 2
    said = capsys.readouterr()
    assert said.out == "" and said.err.startswith(f"error: {what}"), said
    assert sorted(p.name for p in out.iterdir()) == ["pipeline.json"]


@pytest.mark.parametrize(
    ("name", "damage", "why"),
    [
        ("model.safetensors", Path.unlink, "is missing"),
        ("summary.json", Path.unlink, "is missing"),
        (
            "metrics.csv",
            lambda p: p.write_text("step\n"),
            "differs from the pretrained run this gatetrace version ships (edited, or copied by "
            "another version)",
        ),
    ],
)
def test_a_pretrained_copy_missing_or_edited_is_copied_again_and_said(tmp_path, name, damage, why):
    from gatetrace.train.pretrained import pretrained_run

    # (without its model it was refused as "an unfinished training run; finish it with the
    # budget that started it", the quick budget's own copy; without its summary.json or with
    # an edited metrics.csv it was kept, and the report's convergence table changed)
    out = tmp_path / "q"
    args = {"stages": "train", "variants": "ungated", "progress": False}
    run_pipeline(out, "quick", **args)
    run = out / "train" / "ungated"
    damage(run / name)
    said: list[str] = []
    run_pipeline(out, "quick", echo=said.append, **args)
    assert said == [
        f"train   ungated: {run / name} {why}; copying the pretrained run again",
        f"train   ungated: pretrained run copied to {run}",
    ]
    src = pretrained_run("ungated")
    assert sorted(p.name for p in run.iterdir()) == sorted(p.name for p in src.iterdir())
    assert (run / name).read_bytes() == (src / name).read_bytes()
    said.clear()  # (whole again: kept)
    run_pipeline(out, "quick", echo=said.append, **args)
    assert said == [f"train   ungated: finished run kept ({run})"]


@pytest.mark.parametrize(
    ("changed", "copied"),
    [(("model.safetensors",), True), (("model.safetensors", "config.json"), False)],
)
def test_a_copy_made_by_another_version_is_copied_again_where_it_still_matches(
    tmp_path, monkeypatch, changed, copied
):
    import shutil

    import gatetrace.train.pretrained as pretrained

    # (an upgrade that changed the shipped model: it said the model "differs from the shipped
    # pretrained run's", as if edited; one that changed both files keeps the old copy)
    out = tmp_path / "q"
    args = {"stages": "train", "variants": "ungated", "progress": False}
    run_pipeline(out, "quick", **args)
    shipped = tmp_path / "shipped"
    shutil.copytree(pretrained.pretrained_run("ungated"), shipped)
    for name in changed:  # (as another version ships it)
        (shipped / name).write_bytes((shipped / name).read_bytes() + b" ")
    monkeypatch.setattr(pretrained, "pretrained_run", lambda variant: shipped)
    run = out / "train" / "ungated"
    said: list[str] = []
    run_pipeline(out, "quick", echo=said.append, **args)
    if copied:
        assert said == [
            f"train   ungated: {run / 'model.safetensors'} differs from the pretrained run this "
            "gatetrace version ships (edited, or copied by another version); copying the "
            "pretrained run again",
            f"train   ungated: pretrained run copied to {run}",
        ]
    else:  # (no copy of this version's run: a run of one's own, kept)
        assert said == [f"train   ungated: finished run kept ({run})"]


@pytest.mark.parametrize(
    ("where", "said"),
    [
        ("p/report", "holds a report (its report.html)"),
        ("p/analysis/ungated", "holds an analysis (its analysis.json)"),
        ("p/explain/ungated", "holds a faithfulness result (its explain.json)"),
        ("p/train/ungated", "holds a training run (its config.json)"),
        ("p/traces", "is the traces folder of the pipeline folder"),
        ("p/analysis", "is the analysis folder of the pipeline folder"),
    ],
)
def test_another_products_folder_is_refused_as_the_pipeline_folder(tmp_path, capsys, where, said):
    from gatetrace.cli import main

    # (the pipeline wrote its pipeline.json, train/, traces/ … in among a report's, an
    # analysis's or its own folder's files, and the pipeline folder around it then refused
    # its own report or explain folder as holding other files)
    p = tmp_path / "p"
    for f in ("pipeline.json", "report/report.html", "analysis/ungated/analysis.json",
              "explain/ungated/explain.json", "train/ungated/config.json",
              "traces/ungated.parquet"):  # fmt: skip
        (p / f).parent.mkdir(parents=True, exist_ok=True)
        (p / f).write_text("{}")
    before = sorted(tmp_path.rglob("*"))
    out = tmp_path / where
    assert main(["run", "--out", str(out), "--stage", "train", "--variant", "ungated"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {out} {said}") and "give --out a folder of its own" in err
    assert err.count("\n") == 0, err
    with pytest.raises(GatetraceError, match=said.replace("(", r"\(").replace(")", r"\)")):
        run_pipeline(out, "quick", stages="train", variants="ungated", progress=False)
    assert sorted(tmp_path.rglob("*")) == before


@pytest.mark.parametrize(
    ("entries", "refused"),
    [
        ({}, None),  # (an empty folder: nothing in it to lose)
        ({"report.md": "# gatetrace report: q\n", "figures/fig.png": "x"}, None),  # (no HTML)
        ({"report.md": "# my own notes\n"}, "is not an earlier report"),
        ({"figures/mine.png": "x"}, "is not an earlier report"),
        ({"report.html": "x", "notes.txt": "x"}, "holds more than an earlier report"),
    ],
)
def test_a_report_folder_without_its_html_or_empty_is_an_earlier_report(
    tmp_path, monkeypatch, entries, refused
):
    import json

    import gatetrace.report

    # (both were refused as "holds more than an earlier report", and no report could be
    # written there again, by gatetrace run or gatetrace report)
    out = tmp_path / "q"
    (out / "traces").mkdir(parents=True)
    (out / "traces" / "ungated.parquet").write_bytes(b"")
    (out / "pipeline.json").write_text(json.dumps({"budget": "quick", "seed": 0}))
    (out / "report").mkdir()
    for name, text in entries.items():
        (out / "report" / name).parent.mkdir(exist_ok=True)
        (out / "report" / name).write_text(text)
    written = []
    monkeypatch.setattr(
        gatetrace.report, "write_report", lambda o, **kw: written.append(o) or o / "r.html"
    )
    if refused is None:
        run_pipeline(out, "quick", stages="report", progress=False)
        assert written == [out]
    else:
        with pytest.raises(GatetraceError, match=f"^{out / 'report'} {refused} "):
            run_pipeline(out, "quick", stages="report", progress=False)
        assert written == []


def _unfinished_run_folder(tmp_path, budget: str):
    """A pipeline folder of ``budget`` whose ungated run is unfinished (a checkpoint, no
    model), with a trace file in its place; (the folder, the run)."""
    import json

    out = tmp_path / "f"
    run = out / "train" / "ungated"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "ckpt_0000003.safetensors").write_bytes(b"x")
    (run / "config.json").write_text("{}")
    (out / "traces").mkdir()
    (out / "traces" / "ungated.parquet").write_bytes(b"")
    (out / "pipeline.json").write_text(json.dumps({"budget": budget, "seed": 0}))
    return out, run


@pytest.mark.parametrize("stage", ["rollout", "explain"])
def test_an_unfinished_run_is_named_as_such_by_the_stages_that_fly_it(tmp_path, stage):
    # (it was "no trained model in …", as if nothing had been trained there)
    out, run = _unfinished_run_folder(tmp_path, "full")
    with pytest.raises(GatetraceError) as err:
        run_pipeline(out, "full", stages=stage, variants="ungated", progress=False)
    assert str(err.value) == (
        f"the training run in {run} is unfinished (a checkpoint, no model.safetensors yet); "
        "run the train stage first, which resumes it"
    )
    (run / "checkpoints" / "ckpt_0000003.safetensors").unlink()
    with pytest.raises(GatetraceError, match=f"^no trained model in {run}; run the train"):
        run_pipeline(out, "full", stages=stage, variants="ungated", progress=False)


@pytest.mark.parametrize("stage", ["rollout", "explain"])
def test_an_unfinished_run_in_a_quick_folder_gets_the_quick_budgets_advice(tmp_path, stage):
    # (it said "run the train stage first, which resumes it", but the quick budget's train
    # stage refuses an unfinished run unless --force)
    out, run = _unfinished_run_folder(tmp_path, "quick")
    with pytest.raises(GatetraceError) as err:
        run_pipeline(out, "quick", stages=stage, variants="ungated", progress=False)
    assert str(err.value) == (
        f"the training run in {run} is unfinished (a checkpoint, no model.safetensors yet), and "
        "the quick budget trains nothing; finish it with the budget that started it, or run the "
        "train stage with --force to replace it with the pretrained run"
    )
    with pytest.raises(GatetraceError, match="finish it with the budget that started it, or "):
        run_pipeline(out, "quick", stages="train", variants="ungated", progress=False)


def test_the_pipeline_says_why_it_makes_an_earlier_analysis_or_explanation_again(
    quick_ungated, tmp_path, monkeypatch
):
    import json
    import shutil

    import gatetrace.report

    # (it said only "analyze ungated: → …", as if there had been none)
    monkeypatch.setattr(gatetrace.report, "write_report", lambda out, **kw: out / "report")
    out = tmp_path / "q"
    shutil.copytree(quick_ungated, out)
    marker = out / "analysis" / "ungated" / "analysis.json"
    marker.write_bytes(marker.read_bytes()[:1000])
    ex = out / "explain" / "ungated" / "explain.json"
    data = json.loads(ex.read_text())
    data["meta"]["trace_sha256"] = "0" * 64
    ex.write_text(json.dumps(data))
    said: list[str] = []
    run_pipeline(out, "quick", variants="ungated", progress=False, echo=said.append)
    assert "analyze ungated: the earlier results are not readable (analysis.json); analysing " \
        "again" in said, said  # fmt: skip
    assert "explain ungated: the earlier results are of another trace or model file; " \
        "measuring again" in said, said  # fmt: skip
    data = json.loads(marker.read_text())
    data["meta"]["config"]["window"] = 5  # (as gatetrace analyze --window 5 records it)
    marker.write_text(json.dumps(data))
    said.clear()
    run_pipeline(out, "quick", variants="ungated", progress=False, echo=said.append)
    assert "analyze ungated: the earlier results were made with other settings or " \
        "definitions; analysing again" in said, said  # fmt: skip
    assert f"explain ungated: results kept ({ex.parent})" in said, said
    marker.unlink()  # (its tables left without it)
    said.clear()
    run_pipeline(out, "quick", variants="ungated", progress=False, echo=said.append)
    assert "analyze ungated: the earlier results are incomplete (analysis.json is missing); " \
        "analysing again" in said, said  # fmt: skip


@pytest.mark.parametrize(
    ("record", "said"),
    [
        ({"budget": "quick", "seed": 0}, "budget 'quick' (which starts from the pretrained runs "
         "shipped with gatetrace), seed 0."),
        ({"budget": "full", "seed": 3, "env": {"city": "site.geojson", "geojson_crs": None}},
         "budget 'full' (which trains its runs in the folder), seed 3, env settings "
         '{"city": "site.geojson", "geojson_crs": null}.'),
        ({"budget": "mine", "seed": 1}, "budget 'mine', seed 1."),
        ("not a record", None),
        (None, None),
    ],
)  # fmt: skip
def test_the_report_says_what_the_pipeline_folders_record_holds(tmp_path, record, said):
    import json

    from gatetrace.report.report import _pipeline_record

    # (the report did not say whether its runs were the shipped pretrained ones or trained
    # there, nor with which budget)
    if record is not None:
        (tmp_path / "pipeline.json").write_text(json.dumps(record))
    got = _pipeline_record(tmp_path)
    if said is None:
        assert got is None
    else:
        assert got == f"The pipeline folder's record (pipeline.json): {said}"


def test_the_report_of_a_quick_folder_says_its_budget_starts_from_the_shipped_runs(
    quick_ungated, tmp_path
):
    import shutil

    from gatetrace import __version__
    from gatetrace.report import write_report

    out = tmp_path / "q"
    shutil.copytree(quick_ungated, out)
    write_report(out)
    md = (out / "report" / "report.md").read_text().splitlines()
    assert md[2] == (
        f"Made by gatetrace {__version__} from 1 training run and 1 trace file. The pipeline "
        "folder's "
        "record (pipeline.json): budget 'quick' (which starts from the pretrained runs shipped "
        "with gatetrace), seed 0. Definitions are at the end."
    ), md[2]


def test_a_report_md_that_is_no_file_is_not_opened_by_the_report_folder_check(
    tmp_path, monkeypatch
):
    import os
    import pathlib

    from gatetrace.report.report import _is_report_dir

    # (a FIFO named report.md was opened before it was found to be no file: the open blocked
    # until something wrote into the FIFO)
    folder = tmp_path / "report"
    folder.mkdir()
    os.mkfifo(folder / "report.md")
    opened = pathlib.Path.open

    def no_fifo(self, *args, **kwargs):
        assert self.name != "report.md", "report.md opened"
        return opened(self, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "open", no_fifo)
    assert _is_report_dir(folder) is False


# -- the traces' digest of their own data -------------------------------------------------


def _recorded_traces(out: Path, variant: str = "ungated", trajectories: int = 10) -> Path:
    """A trace file in ``out/traces`` that the rollout stage takes as recorded from the run's
    model file with the pipeline's rollout settings (synthetic data under that metadata)."""
    import json

    from gatetrace._io import sha256_file
    from gatetrace.groups import URBAN_DRONE_GROUPS
    from gatetrace.trace.rollout import RolloutConfig
    from gatetrace.trace.schema import write_traces
    from gatetrace.trace.synthetic import synthetic_traces

    tr = synthetic_traces(2, 12, seed=1, groups=URBAN_DRONE_GROUPS, variant=variant)
    tr.meta.model_sha256 = sha256_file(out / "train" / variant / "model.safetensors")
    rollout = RolloutConfig(trajectories=trajectories, seed=0).to_dict()
    tr.meta.config = {"rollout": json.loads(json.dumps(rollout, default=str))}
    tr.meta.seed = 0
    (out / "traces").mkdir(exist_ok=True)
    return write_traces(out / "traces" / f"{variant}.parquet", tr)


def _edit_data_keep_metadata(trace: Path, column: str = "reward") -> None:
    """Change one value of ``column`` as another tool would, the file's metadata kept."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(trace)
    values = table.column(column).to_numpy().copy()
    values[3] += 1.0
    i = table.schema.get_field_index(column)
    table = table.set_column(i, table.schema.field(i), pa.array(values))
    pq.write_table(table, trace)  # (the schema's metadata, gatetrace's, goes with it)


def test_a_trace_file_carries_the_digest_of_its_data(tmp_path):
    from gatetrace.groups import URBAN_DRONE_GROUPS
    from gatetrace.trace.schema import read_traces, traces_data_sha256, write_traces
    from gatetrace.trace.synthetic import synthetic_traces

    trace = write_traces(tmp_path / "t.parquet",
                         synthetic_traces(2, 12, seed=1, groups=URBAN_DRONE_GROUPS))  # fmt: skip
    tr = read_traces(trace)
    assert tr.meta.data_sha256 is not None
    assert traces_data_sha256(tr) == tr.meta.data_sha256
    _edit_data_keep_metadata(trace)
    edited = read_traces(trace)
    assert edited.meta.data_sha256 == tr.meta.data_sha256  # (the metadata kept)
    assert traces_data_sha256(edited) != edited.meta.data_sha256
    # a digest that is no SHA-256 is refused as the other fields are
    import json

    import pyarrow.parquet as pq

    table = pq.read_table(trace)
    md = json.loads(table.schema.metadata[b"gatetrace"])
    md["data_sha256"] = 5
    pq.write_table(table.replace_schema_metadata({b"gatetrace": json.dumps(md)}), trace)
    with pytest.raises(GatetraceError, match=r": data_sha256 must be 64 lowercase hex digits or "
                       r"null, got 5$"):  # fmt: skip
        read_traces(trace)


@settings(max_examples=10, deadline=None)
@given(
    n=st.integers(1, 3),
    steps=st.integers(2, 9),
    seed=st.integers(0, 2**16),
    row=st.integers(0, 10**6),
    column=st.sampled_from(["obs", "gates", "action", "value", "position", "outcome"]),
)
def test_the_data_digest_is_the_written_one_and_any_value_changes_it(n, steps, seed, row, column):
    import tempfile

    from gatetrace.groups import URBAN_DRONE_GROUPS
    from gatetrace.trace.schema import read_traces, traces_data_sha256, write_traces
    from gatetrace.trace.synthetic import synthetic_traces

    with tempfile.TemporaryDirectory() as tmp:
        made = synthetic_traces(n, steps, seed=seed, groups=URBAN_DRONE_GROUPS)
        trace = write_traces(Path(tmp) / "t.parquet", made)
        tr = read_traces(trace)
    assert traces_data_sha256(tr) == tr.meta.data_sha256  # (read back: the written digest)
    r = row % tr.n_rows
    x = getattr(tr, column)
    if column == "outcome":
        x[r] = str(x[r]) + "x"
    elif column == "action":
        x[r, 0] = (x[r, 0] + 1) % 3
    elif x.ndim == 1:
        x[r] += 0.5
    else:
        x[r, 0] += 0.5
    assert traces_data_sha256(tr) != tr.meta.data_sha256


class _Flown(Exception):
    """What the stand-in rollout or analysis raises: the pipeline stops there."""


def _rollout_stage(out: Path, monkeypatch) -> tuple[list[str], list[Path]]:
    """Run the pipeline of ``out`` (not naming its stages, which would redo them all) up to its
    rollout stage of the ungated variant, flying nothing; returns what it said, and the trace
    files it would have flown."""
    import gatetrace.analysis
    import gatetrace.trace.rollout

    flown: list[Path] = []

    def stop(*a, **kw):
        raise _Flown

    monkeypatch.setattr(gatetrace.trace.rollout, "record_traces",
                        lambda run, trace, *a, **kw: flown.append(trace))  # fmt: skip
    monkeypatch.setattr(gatetrace.analysis, "analyze_file", stop)
    said: list[str] = []
    with pytest.raises(_Flown):
        run_pipeline(out, "full", variants="ungated", progress=False, echo=said.append)
    return [s for s in said if s.startswith("rollout")], flown


def test_a_trace_file_whose_data_were_edited_is_flown_again(tmp_path, monkeypatch):
    # (its metadata kept, it passed the rollout stage as finished, and the analysis and the
    # report described data that the rollout had not recorded)
    out = _finished_full_run(tmp_path)
    trace = _recorded_traces(out)
    assert _rollout_stage(out, monkeypatch) == ([f"rollout ungated: traces kept ({trace})"], [])
    _edit_data_keep_metadata(trace)
    said, flown = _rollout_stage(out, monkeypatch)
    assert said[0] == (
        "rollout ungated: the earlier trace file holds other data than it was recorded with "
        "(changed after the rollout, its metadata kept: the digest of its data in the metadata "
        "does not match); flying again"
    ), said
    assert flown == [trace]


def test_a_trace_file_without_a_digest_is_flown_again_by_the_rollout_stage(tmp_path, monkeypatch):
    import json

    import pyarrow.parquet as pq

    out = _finished_full_run(tmp_path)
    trace = _recorded_traces(out)
    table = pq.read_table(trace)  # (as an earlier version wrote it: no data_sha256)
    md = json.loads(table.schema.metadata[b"gatetrace"])
    del md["data_sha256"]
    pq.write_table(table.replace_schema_metadata({b"gatetrace": json.dumps(md)}), trace)
    said, flown = _rollout_stage(out, monkeypatch)
    assert said[0] == (
        "rollout ungated: the earlier trace file carries no digest of its data (written by an "
        "earlier gatetrace version), so its data cannot be checked; flying again"
    ), said
    assert flown == [trace]


@pytest.mark.parametrize("stage", ["analyze", "report"])
def test_the_later_stages_alone_refuse_a_trace_file_whose_data_were_edited(tmp_path, stage):
    out = _finished_full_run(tmp_path)
    trace = _recorded_traces(out)
    _edit_data_keep_metadata(trace)
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    with pytest.raises(GatetraceError) as err:
        run_pipeline(out, "full", stages=stage, variants="ungated", progress=False)
    assert str(err.value) == (
        f"trace file {trace} holds other data than it was recorded with (changed after the "
        "rollout, its metadata kept: the digest of its data in the metadata does not match); "
        "run the rollout stage first"
    )
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before


# -- a pipeline folder whose pipeline.json was lost ------------------------------------


def test_a_folder_of_products_without_its_record_is_refused_unless_told_its_settings(
    tmp_path, capsys, monkeypatch
):
    import gatetrace.pipeline as pipeline
    from gatetrace.cli import main

    # (a plain gatetrace run took the quick budget and seed 0: it kept the full budget's
    # finished runs and copied the shipped runs for the other variants, a mix of the two)
    out = _finished_full_run(tmp_path)
    (out / "pipeline.json").unlink()
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    for told, missing in (([], "--budget and --seed"), (["--budget", "full"], "--seed"),
                           (["--seed", "0"], "--budget")):  # fmt: skip
        assert main(["run", "--out", str(out), "--no-progress", *told]) == 2
        assert capsys.readouterr().err.strip() == (
            f"error: {out} holds a pipeline's products (train/ungated) but no pipeline.json, "
            f"the record of the budget and seed they were made with; give the {missing} they "
            "were made with (a run with the train stage records them again), or use another "
            "--out"
        )
        assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    # told both, it runs with them
    ran: list[tuple] = []
    monkeypatch.setattr(pipeline, "run_pipeline", lambda *a, **kw: ran.append(a) or out)
    assert main(["run", "--out", str(out), "--budget", "full", "--seed", "0"]) == 0
    assert ran == [(out, "full")]


def test_the_products_of_a_folder_without_its_record_are_named(tmp_path):
    from gatetrace.pipeline import unrecorded_products

    out = tmp_path / "p"
    assert unrecorded_products(out) is None
    (out / "train" / "ungated").mkdir(parents=True)  # (empty: nothing made there yet)
    (out / "train" / ".ungated.copy").mkdir()  # (a temporary)
    assert unrecorded_products(out) is None
    for f in ("train/ungated/config.json", "traces/ungated.parquet", "traces/constrained.parquet",
              "report/report.html"):  # fmt: skip
        (out / f).parent.mkdir(parents=True, exist_ok=True)
        (out / f).write_text("{}")
    assert unrecorded_products(out) == (
        "train/ungated, traces/constrained.parquet, traces/ungated.parquet and 1 more"
    )
    (out / "pipeline.json").write_text('{"budget": "full", "seed": 0}')
    assert unrecorded_products(out) is None
