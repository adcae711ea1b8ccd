"""The whole pipeline on the small city with a tiny budget: every stage's product appears, a
finished stage is kept on a second run, and one stage reruns alone from its inputs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from gatetrace.errors import GatetraceError
from gatetrace.pipeline import Budget, run_pipeline

TINY = Budget("tiny", preset="cpu", pretrained=False, total_steps=4096, trajectories=2,
              env_preset="small")  # fmt: skip


@pytest.fixture(scope="module")
def pipeline_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipe")
    lines: list[str] = []
    report = run_pipeline(out, TINY, variants=("ungated", "unconstrained"), progress=False,
                          echo=lines.append)  # fmt: skip
    return out, report, lines


def test_every_stage_writes_its_product(pipeline_dir):
    out, report, _ = pipeline_dir
    for v in ("ungated", "unconstrained"):
        assert (out / "train" / v / "model.safetensors").is_file()
        assert (out / "train" / v / "metrics.csv").is_file()
        assert (out / "traces" / f"{v}.parquet").is_file()
        assert (out / "analysis" / v / "analysis.json").is_file()
    assert report == out / "report" / "report.html"
    html = report.read_text()
    assert "unconstrained" in html and "ungated" in html
    assert (out / "report" / "report.md").is_file()


def test_second_run_keeps_finished_products(pipeline_dir):
    out, _, _ = pipeline_dir
    trace = out / "traces" / "unconstrained.parquet"
    before = trace.stat().st_mtime_ns
    lines: list[str] = []
    run_pipeline(out, TINY, variants=("unconstrained",), stages=("train", "rollout"),
                 progress=False, echo=lines.append)  # fmt: skip
    assert any("finished run kept" in s for s in lines)
    # rollout was named explicitly, so it reruns from the kept model
    assert trace.stat().st_mtime_ns != before


def test_a_kept_run_flown_in_another_env_is_refused_before_any_variant_flies(
    pipeline_dir, tmp_path
):
    # (the rollout stage checked each variant as it came to it: the variants before it had
    # been flown again, their traces replaced, before the refusal)
    import json
    import shutil

    out = tmp_path / "pipe"
    shutil.copytree(pipeline_dir[0], out)
    config = out / "train" / "unconstrained" / "config.json"
    data = json.loads(config.read_text())
    data["env"]["resolved"]["sensor_range_m"] = 20.0  # (edited by hand)
    config.write_text(json.dumps(data))
    before = _files(out)
    with pytest.raises(GatetraceError, match="was trained in another env than the one"):
        run_pipeline(out, TINY, variants=("ungated", "unconstrained"), stages=("rollout",),
                     progress=False)  # fmt: skip
    assert _files(out) == before


def test_stage_without_its_input_is_a_clear_error(tmp_path):
    with pytest.raises(GatetraceError, match="run the rollout stage first"):
        run_pipeline(tmp_path, TINY, stages=("analyze",), progress=False)


def _files(folder):
    """Every file below ``folder`` with its inode and time stamp (a file written again, even
    with the same bytes, is another)."""
    return {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in folder.rglob("*") if p.is_file()}


def test_a_stage_missing_one_variants_input_writes_nothing(pipeline_dir, tmp_path):
    # the other variants' products are not made first: the stage stops before anything
    out = _copy(pipeline_dir, tmp_path)  # (trained: ungated and unconstrained)
    before = _files(out)
    with pytest.raises(GatetraceError, match=r"train/constrained; run the train stage first"):
        run_pipeline(out, TINY, stages=("rollout", "analyze"), progress=False)
    assert _files(out) == before
    (out / "traces" / "unconstrained.parquet").unlink()
    before = _files(out)
    with pytest.raises(GatetraceError, match=r"unconstrained\.parquet; run the rollout stage"):
        run_pipeline(out, TINY, variants=("ungated", "unconstrained"), stages=("analyze",),
                     progress=False)  # fmt: skip
    assert _files(out) == before
    (out / "traces" / "ungated.parquet").unlink()
    before = _files(out)
    with pytest.raises(GatetraceError, match=r"no trace file in .*; run the rollout stage first"):
        run_pipeline(out, TINY, stages=("train", "report"), progress=False)
    assert _files(out) == before


@pytest.mark.parametrize(
    ("make", "stages", "needle"),
    [
        (lambda o: shutil.rmtree(o / "report") or (o / "report").write_text("x"),
         ("rollout", "report"), "report is a file"),
        (lambda o: (o / "report" / "notes.txt").write_text("x"), ("analyze", "report"),
         "report holds more than an earlier report"),
        (lambda o: (o / "traces" / "ungated.parquet").unlink()
         or (o / "traces" / "ungated.parquet").mkdir(), ("rollout",),
         "ungated.parquet is a folder, where the pipeline writes a trace file"),
        (lambda o: shutil.rmtree(o / "analysis" / "ungated")
         or (o / "analysis" / "ungated").write_text("x"), ("train", "rollout", "analyze"),
         "analysis/ungated is a file, where the pipeline keeps a folder"),
    ],
)  # fmt: skip
def test_a_product_path_in_the_way_is_refused_before_any_stage(
    pipeline_dir, tmp_path, make, stages, needle
):
    # (the stages and variants before the one in the way are not run first)
    out = _copy(pipeline_dir, tmp_path)
    make(out)
    before = _files(out)
    with pytest.raises(GatetraceError, match=needle):
        run_pipeline(out, TINY, variants=("unconstrained", "ungated"), stages=stages,
                     progress=False)  # fmt: skip
    assert _files(out) == before


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"budget": "huge"}, "budget must be one of"),
        ({"stages": ("fly",)}, "stages must be among"),
        ({"variants": ("gated",)}, "variants must be among"),
        ({"threads": 0}, "threads must be"),
        # (refused by the training, after the folder and its record were written)
        ({"threads": 2000}, r"threads must be a whole number in \[1, 1024\], got 2000"),
        ({"threads": 1.5}, "threads must be a whole number"),
    ],
)
def test_bad_arguments_are_refused(tmp_path, kwargs, needle):
    args = {"budget": TINY, **kwargs}
    with pytest.raises(GatetraceError, match=needle):
        run_pipeline(tmp_path / "p", **args)
    assert not (tmp_path / "p").exists()


def _copy(pipeline_dir, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(pipeline_dir[0], out)
    return out


def _retrained(run: Path) -> None:
    """Put another model of the run's variant (its weights moved) in the run folder ``run``.
    (Changed with the check that a folder's run is of its variant: the tests copied the
    ungated run's model into the unconstrained folder, which the pipeline now refuses.)"""
    from gatetrace.train import checkpoint as ckpt

    tensors, meta = ckpt.read_file(run / "model.safetensors", ckpt.MODEL_FORMAT)
    moved = {k: t + 0.01 if t.is_floating_point() else t for k, t in tensors.items()}
    ckpt.write_file(run / "model.safetensors", moved, ckpt.MODEL_FORMAT, meta)


@pytest.mark.usefixtures("blank_alignment_figures")
def test_changed_inputs_are_noticed(pipeline_dir, tmp_path):
    out = _copy(pipeline_dir, tmp_path)
    lines: list[str] = []
    # a different model in the run folder: its traces are stale, so are the analysis and report
    _retrained(out / "train/unconstrained")
    run_pipeline(out, TINY, variants=("unconstrained",), progress=False, echo=lines.append)
    assert any(s.startswith("rollout unconstrained: 2 trajectories") for s in lines)
    assert any(s.startswith("analyze unconstrained: →") for s in lines)
    # an analysis interrupted after its marker was removed, or missing its arrays, is redone
    (out / "analysis/ungated/examples.npz").unlink()
    lines.clear()
    run_pipeline(out, TINY, variants=("ungated",), progress=False, echo=lines.append)
    assert any(s.startswith("analyze ungated: →") for s in lines)
    assert any("traces kept" in s for s in lines)


@pytest.mark.usefixtures("blank_alignment_figures")
def test_a_damaged_trace_file_is_recorded_again(pipeline_dir, tmp_path):
    out = _copy(pipeline_dir, tmp_path)
    trace = out / "traces" / "ungated.parquet"
    good = trace.read_bytes()
    raw = bytearray(good)  # its data pages overwritten, its footer (and metadata) intact
    footer = int.from_bytes(raw[-8:-4], "little")
    raw[4 : len(raw) - 8 - footer] = b"\xff" * (len(raw) - 12 - footer)
    trace.write_bytes(bytes(raw))
    lines: list[str] = []
    run_pipeline(out, TINY, variants=("ungated",), progress=False, echo=lines.append)
    assert any(s.startswith("rollout ungated: 2 trajectories") for s in lines)
    # (and says why: it said only that it flew)
    assert "rollout ungated: the earlier trace file is not readable; flying again" in lines
    assert trace.read_bytes() == good  # (the same rollout again)


@pytest.mark.usefixtures("blank_alignment_figures")
def test_traces_of_other_rollout_settings_are_recorded_again(pipeline_dir, tmp_path):
    from gatetrace.trace import read_traces
    from gatetrace.trace.rollout import RolloutConfig, record_traces

    out = _copy(pipeline_dir, tmp_path)
    trace = out / "traces" / "ungated.parquet"
    # the same model, flown by hand with another seed and count, into the pipeline's file
    record_traces(out / "train/ungated", trace, RolloutConfig(trajectories=1, seed=7))
    lines: list[str] = []
    run_pipeline(out, TINY, variants=("ungated",), progress=False, echo=lines.append)
    assert "rollout ungated: 2 trajectories → " + str(trace) in lines
    said = "rollout ungated: the earlier trace file was recorded with other rollout settings"
    assert f"{said}; flying again" in lines
    assert read_traces(trace).meta.seed == 0


@pytest.mark.usefixtures("blank_alignment_figures")
def test_report_recomputes_an_analysis_of_another_trace(pipeline_dir, tmp_path):
    import json
    import shutil

    from gatetrace.report import write_report

    out = _copy(pipeline_dir, tmp_path)
    shutil.copy(out / "traces/ungated.parquet", out / "traces/unconstrained.parquet")
    write_report(out)
    meta = json.loads((out / "analysis/unconstrained/analysis.json").read_text())["meta"]
    assert meta["trace"]["variant"] == "ungated"


@pytest.mark.usefixtures("blank_alignment_figures")
def test_named_stages_rerun_even_when_repeated(pipeline_dir, tmp_path):
    out = _copy(pipeline_dir, tmp_path)
    lines: list[str] = []
    run_pipeline(out, TINY, variants=("ungated",), stages=("analyze",) * 4, progress=False,
                 echo=lines.append)  # fmt: skip
    assert lines == ["analyze ungated: → " + str(out / "analysis" / "ungated")]
    lines.clear()  # (and a variant named twice is done once: --variant V --variant V)
    run_pipeline(out, TINY, variants=("ungated",) * 2, stages=("analyze",), progress=False,
                 echo=lines.append)  # fmt: skip
    assert lines == ["analyze ungated: → " + str(out / "analysis" / "ungated")]


def test_another_budget_or_seed_is_refused(pipeline_dir):
    out = pipeline_dir[0]
    before = (out / "pipeline.json").read_text()
    with pytest.raises(GatetraceError, match="was made with seed 0"):
        run_pipeline(out, TINY, seed=5, stages=("report",), progress=False)
    with pytest.raises(GatetraceError, match="was made with budget 'tiny'"):
        run_pipeline(out, "quick", variants=("ungated",), progress=False)
    assert (out / "pipeline.json").read_text() == before


def test_quick_budget_keeps_an_unfinished_training_run(tmp_path):
    run = tmp_path / "train" / "ungated"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text("{}")
    (run / "checkpoints" / "ckpt_0001234.safetensors").write_bytes(b"x")
    with pytest.raises(GatetraceError, match="unfinished training run"):
        run_pipeline(tmp_path, "quick", variants=("ungated",), stages=("train",), progress=False)
    assert (run / "checkpoints" / "ckpt_0001234.safetensors").is_file()


@pytest.mark.parametrize(
    ("summary", "resumed"),
    [
        ({"interrupted": True, "env_steps": 6144}, True),  # stopped after it trained on
        ({"interrupted": False, "env_steps": 4096}, True),  # stopped before (the old summary)
        ({"interrupted": False, "env_steps": 8192}, False),  # at its end: finished
        ({"interrupted": False, "env_steps": 4096, "stopped_early": True}, False),
        (None, False),  # a model without a summary (an older run's folder): kept as it was
    ],
)
def test_a_finished_run_extended_and_stopped_short_of_its_end_is_resumed(
    tmp_path, monkeypatch, summary, resumed
):
    # (train --resume --total-steps N keeps the model file of the run's old end until it
    # reaches N) the pipeline kept such a run as finished, and flew the model of its old end
    import gatetrace.train.run as run
    from gatetrace.train.pretrained import pretrained_run

    calls = []
    monkeypatch.setattr(run, "resume_run", lambda d, **kw: calls.append(d) or {})
    monkeypatch.setattr(run, "start_run", lambda d, **kw: calls.append(("new", d)) or {})
    run_dir = tmp_path / "train" / "ungated"
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "ckpt_0000001.safetensors").write_bytes(b"x")
    (run_dir / "config.json").write_text(json.dumps({"train": {"total_steps": 8192}}))
    # (a model file that reads: a damaged one is not kept as finished)
    shutil.copy(pretrained_run("ungated") / "model.safetensors", run_dir / "model.safetensors")
    if summary is not None:
        (run_dir / "summary.json").write_text(json.dumps(summary))
    lines: list[str] = []
    run_pipeline(tmp_path, TINY, variants=("ungated",), stages=("train",), progress=False,
                 echo=lines.append)  # fmt: skip
    assert calls == ([run_dir] if resumed else [])
    said = f"resuming {run_dir}" if resumed else f"finished run kept ({run_dir})"
    assert lines == [f"train   ungated: {said}"]
    if resumed:  # the quick budget, which resumes nothing, refuses it instead of keeping it
        quick = tmp_path / "quick"
        shutil.copytree(tmp_path / "train", quick / "train")
        with pytest.raises(GatetraceError, match="holds an unfinished training run"):
            run_pipeline(quick, "quick", variants=("ungated",), stages=("train",), progress=False)


@pytest.mark.parametrize("stage", ["rollout", "explain"])
def test_a_run_extended_and_stopped_short_is_not_flown_without_the_train_stage(tmp_path, stage):
    # (the rollout or explain stage alone flew or measured the model of the run's old end,
    # and the next train stage then trained the run on past the traces made of it)
    run_dir = tmp_path / "train" / "ungated"
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "ckpt_0000001.safetensors").write_bytes(b"x")
    (run_dir / "config.json").write_text(json.dumps({"train": {"total_steps": 8192}}))
    (run_dir / "model.safetensors").write_bytes(b"the model of its old end")
    (run_dir / "summary.json").write_text(json.dumps({"interrupted": True, "env_steps": 6144}))
    (tmp_path / "traces").mkdir()
    (tmp_path / "traces" / "ungated.parquet").write_bytes(b"an earlier trace")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    with pytest.raises(GatetraceError, match=r"extended and stopped short of its new end.*train"):
        run_pipeline(tmp_path, TINY, variants=("ungated",), stages=(stage,), progress=False)
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_a_run_interrupted_before_its_first_checkpoint_starts_again(tmp_path):
    run = tmp_path / "train" / "ungated"
    run.mkdir(parents=True)
    (run / "config.json").write_text("{}")
    lines: list[str] = []
    run_pipeline(tmp_path, TINY, variants=("ungated",), stages=("train",), progress=False,
                 echo=lines.append)  # fmt: skip
    assert any("no checkpoint yet; starting it again" in s for s in lines)
    assert (run / "model.safetensors").is_file()


def test_report_never_replaces_other_folders(pipeline_dir, tmp_path):
    from gatetrace.report import write_report

    out = pipeline_dir[0]
    mine = tmp_path / "userdir"
    mine.mkdir()
    (mine / "thesis.txt").write_text("precious")
    with pytest.raises(GatetraceError, match="not an earlier report"):
        write_report(out, mine)
    assert (mine / "thesis.txt").read_text() == "precious"
    for bad in (out, out.parent):
        with pytest.raises(GatetraceError, match="may not be the run folder"):
            write_report(out, bad)
    with pytest.raises(GatetraceError, match="does not exist"):
        write_report(tmp_path / "nowhere")
    assert not (tmp_path / "nowhere").exists()
    assert (out / "traces").is_dir()


@pytest.mark.usefixtures("blank_alignment_figures")
def test_the_pipeline_flies_a_site_of_your_own(tmp_path, geojson_site):
    import json

    from gatetrace.trace.schema import read_traces

    site = geojson_site([(300, 300, 380, 360, 40), (500, 520, 560, 600, 25)])
    env = {"city": str(site), "geojson_crs": "local"}
    out = tmp_path / "pipe"
    run_pipeline(out, TINY, variants=("ungated",), stages=("train", "rollout"), progress=False,
                 env_overrides=env)  # fmt: skip
    config = json.loads((out / "train/ungated/config.json").read_text())
    assert config["env"]["overrides"] == env and config["env"]["resolved"]["city"] == str(site)
    city = read_traces(out / "traces/ungated.parquet").meta.extra["city"]
    assert city["name"] == "site" and len(city["buildings"]) == 2  # flown where it was trained
    assert json.loads((out / "pipeline.json").read_text())["env"] == env
    with pytest.raises(GatetraceError, match="was made with env"):
        run_pipeline(out, TINY, variants=("ungated",), progress=False)
    # the later stages read the env from the run folders: they need not be given it again
    run_pipeline(out, TINY, variants=("ungated",), stages=("analyze",), progress=False)
    assert (out / "analysis/ungated/analysis.json").is_file()
    # the run stores the site's digest: a site file changed since the training is refused
    assert len(config["env"]["city_digest"]) > 8
    original = site.read_text()
    geojson_site([(300, 300, 380, 360, 45), (500, 520, 560, 600, 25)])  # one tower 5 m taller
    with pytest.raises(GatetraceError, match="not the site the run was trained on"):
        run_pipeline(out, TINY, variants=("ungated",), stages=("rollout",), progress=False)
    from gatetrace.trace.rollout import run_env_config

    with pytest.raises(GatetraceError, match=r"config\.json: the city file .* not the site"):
        run_env_config(out / "train/ungated")
    site.write_text(original)
    assert run_env_config(out / "train/ungated")["city"] == str(site)
    # what would be ignored or cannot work is refused before anything is written
    with pytest.raises(GatetraceError, match="quick budget flies the shipped pretrained runs"):
        run_pipeline(tmp_path / "q", "quick", env_overrides=env)
    with pytest.raises(GatetraceError, match="does not exist"):
        run_pipeline(tmp_path / "m", TINY, env_overrides={"city": str(tmp_path / "none.geojson")})
    with pytest.raises(GatetraceError, match="unknown env setting"):
        run_pipeline(tmp_path / "u", TINY, env_overrides={"citty": "x"})
    # a site that loads but cannot be flown: a building over the start corner
    blocked = geojson_site(
        [(0, 0, 60, 60, 40), (854.4, 854.4, 914.4, 914.4, 25)], name="blocked.geojson"
    )
    with pytest.raises(GatetraceError, match="inside a building"):
        run_pipeline(tmp_path / "b", TINY, env_overrides={**env, "city": str(blocked)})
    for options, needle in (
        ({"directions": "x"}, "wind option directions must be a whole number"),
        ({"resolution": -1}, "wind option resolution must be a number"),
        ({"typo": 1}, r"unknown field wind option \['typo'\]"),
    ):
        bad = {**env, "wind": "field", "wind_options": options}
        with pytest.raises(GatetraceError, match=needle):
            run_pipeline(tmp_path / "w", TINY, env_overrides=bad)
    from gatetrace.cli import main

    assert main(["run", "-o", str(tmp_path / "c"), "--env-set", f"city={site}"]) == 2
    assert not any((tmp_path / d).exists() for d in ("q", "m", "u", "c", "b", "w"))


@pytest.mark.parametrize("dt_s", [0.3, 2.0])
def test_a_step_the_rollouts_cannot_trace_is_refused_before_training(tmp_path, dt_s):
    # (the one-second delta needs whole steps per second; the rollout stage would refuse it)
    with pytest.raises(GatetraceError, match=f"env dt_s {dt_s:g} s cannot be traced: .*whole"):
        run_pipeline(tmp_path / "d", TINY, env_overrides={"dt_s": dt_s}, progress=False)
    assert not (tmp_path / "d").exists()


def test_a_new_site_gets_its_wind_library_first_with_a_line_per_direction(
    tmp_path, monkeypatch, geojson_site
):
    import gatetrace.wind.field as field

    site = geojson_site([(300, 300, 380, 360, 40)])
    calls = []

    def spy(city, options, *, on_direction=None, progress=None, say=None):  # the solver's part
        calls.append((city.name, dict(options)))  # is tested in test_wind_solver; here: is it
        say("direction 2 was solved by gatetrace 0.0.9: solving it again")  # called, and shown?
        on_direction(0, 0.0, {"steps": 10, "converged": True, "wall_s": 1.0})
        on_direction(2, 30.0, {"steps": 12, "converged": True, "wall_s": 1.5})  # (even-first)
        raise GatetraceError("stopped after the first direction")

    monkeypatch.setattr(field, "build_field_library", spy)
    lines: list[str] = []
    env = {"city": str(site), "geojson_crs": "local", "wind": "field"}
    with pytest.raises(GatetraceError, match="stopped after the first direction"):
        run_pipeline(tmp_path / "p", TINY, variants=("ungated",), progress=False,
                     echo=lines.append, env_overrides=env)  # fmt: skip
    assert calls == [("site", {})]
    # first, once, how the site's file was read (as train, demo and city show say it)
    assert lines[0] == (
        "note: no GeoJSON polygon is tagged a building (a building property such as "
        "building=yes), so its 1 polygon without a building tag was taken as a building"
    )
    lines = lines[1:]
    assert lines[0].startswith(
        "wind    no field library for city 'site' yet: solving the flow for 24"
    )
    assert lines[1] == "wind    direction 2 was solved by gatetrace 0.0.9: solving it again"
    assert lines[2] == "wind    1/24 directions: 0° (direction 1), 10 steps, converged=True, 1.0 s"
    # (the second solved is direction 3: its line counts 2 solved, not "direction 3/24")
    assert lines[3] == "wind    2/24 directions: 30° (direction 3), 12 steps, converged=True, 1.5 s"
    assert not any(line.startswith("note:") for line in lines)
    assert not (tmp_path / "p").exists()  # the library (a cache product) comes before the folder


def test_a_folders_later_runs_take_its_budget_and_seed(tmp_path, capsys):
    import json

    from gatetrace.cli import main

    out = tmp_path / "p"
    args = ["run", "-o", str(out), "--variant", "ungated", "--stage", "train", "--no-progress"]
    assert main([*args, "--seed", "3"]) == 0
    assert json.loads((out / "pipeline.json").read_text()) == {"budget": "quick", "seed": 3}
    capsys.readouterr()
    assert main(args) == 0  # neither given: the folder's own
    said = capsys.readouterr().out
    assert f"budget 'quick', seed 3 (from {out}/pipeline.json)" in said
    assert "finished run kept" in said
    assert main([*args, "--seed", "4"]) == 2  # one given: it must match
    assert "was made with seed 3 (now 4)" in capsys.readouterr().err
    (out / "pipeline.json").write_text('{"budget": "quick", "seed": "3"}')
    assert main(args) == 2
    assert "is not a gatetrace pipeline record" in capsys.readouterr().err


def test_force_redoes_a_folder_with_its_own_budget_and_seed(tmp_path, capsys):
    import json

    from gatetrace.cli import main

    out = tmp_path / "p"
    args = ["run", "-o", str(out), "--variant", "ungated", "--stage", "train", "--no-progress"]
    assert main([*args, "--seed", "3"]) == 0
    # (changed with the fix that keeps files no run writes: the mark was a file of its own,
    # "marker", which --force deleted; now it is refused, and the mark is a run's own file)
    (out / "train" / "ungated" / "summary.json").write_text("x")
    capsys.readouterr()
    # not given: the folder's (a full folder was redone as quick, its runs discarded)
    assert main([*args, "--force"]) == 0
    assert f"budget 'quick', seed 3 (from {out}/pipeline.json)" in capsys.readouterr().out
    assert json.loads((out / "pipeline.json").read_text()) == {"budget": "quick", "seed": 3}
    assert (out / "train" / "ungated" / "summary.json").read_text() != "x"  # (redone)
    assert main([*args, "--force", "--seed", "5"]) == 0  # given: that one
    assert json.loads((out / "pipeline.json").read_text()) == {"budget": "quick", "seed": 5}
    (out / "pipeline.json").write_text('{"budget": "quick", "seed": "3"}')
    assert main([*args, "--force"]) == 0  # a record it cannot read is replaced
    assert json.loads((out / "pipeline.json").read_text()) == {"budget": "quick", "seed": 0}


def test_a_record_without_its_seed_is_refused(tmp_path, capsys):
    from gatetrace.cli import main

    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "pipeline.json").write_text('{"budget": "quick"}')
    assert main(["run", "-o", str(tmp_path / "p"), "--stage", "report", "--seed", "0"]) == 2
    assert "is not a gatetrace pipeline record" in capsys.readouterr().err


def test_later_runs_and_force_train_a_site_folder_on_its_own_site(tmp_path, capsys, monkeypatch):
    import json

    import gatetrace.pipeline as pipeline
    from gatetrace.cli import main

    calls = []  # (the training itself is tested above; here: which env it is asked for)
    monkeypatch.setattr(pipeline, "run_pipeline", lambda out, budget, **kw: calls.append(
        (budget, kw["seed"], kw["env_overrides"])) or out)  # fmt: skip
    out = tmp_path / "p"
    out.mkdir()
    env = {"city": "site.geojson", "geojson_crs": "local"}
    (out / "pipeline.json").write_text(json.dumps({"budget": "full", "seed": 2, "env": env}))
    assert main(["run", "-o", str(out), "--force"]) == 0
    assert calls.pop() == ("full", 2, env)  # not the built-in city
    said = capsys.readouterr().out
    shown = json.dumps(env)  # (as --env-set takes its values: JSON)
    assert f"budget 'full', seed 2, env {shown} (from {out}/pipeline.json)" in said
    assert main(["run", "-o", str(out), "--force", "--budget", "full", "--seed", "2"]) == 0
    assert calls.pop() == ("full", 2, env)  # (also when the budget and seed are given)
    assert f"env {shown} (from {out}/pipeline.json)" in capsys.readouterr().out
    assert main(["run", "-o", str(out), "--force", "--env-set", "city=other.geojson"]) == 0
    assert calls.pop() == ("full", 2, {"city": "other.geojson"})  # given: that one
    assert main(["run", "-o", str(out), "--force", "--budget", "quick"]) == 0
    assert calls.pop() == ("quick", 2, {})  # (the quick budget trains nothing, takes none)
    # a resume too (an interrupted site run was refused for want of its --env-set)
    assert main(["run", "-o", str(out), "--stage", "train"]) == 0
    assert calls.pop() == ("full", 2, env)
    assert main(["run", "-o", str(out), "--stage", "report"]) == 0
    assert calls.pop() == ("full", 2, {})  # (stages that read the env from the run folders)
    (out / "pipeline.json").write_text(json.dumps({"budget": "full", "seed": 2, "env": "x"}))
    assert main(["run", "-o", str(out)]) == 2
    assert "is not a gatetrace pipeline record" in capsys.readouterr().err
    assert main(["run", "-o", str(out), "--force"]) == 0  # (replaced, as any unreadable one)
    assert calls.pop() == ("quick", 0, {})


def test_recorded_env_settings_are_named_as_json_not_as_python(tmp_path, capsys, monkeypatch):
    """The note of the settings taken from pipeline.json and the refusal of other ones named
    the env overrides as Python writes them ({'geojson_crs': None, 'random_corners': True}),
    not as the record and --env-set hold them (null, true)."""
    import json

    import gatetrace.pipeline as pipeline
    from gatetrace.cli import main

    out = tmp_path / "p"
    out.mkdir()
    env = {"city": "small", "geojson_crs": None, "random_corners": True}
    (out / "pipeline.json").write_text(json.dumps({"budget": "full", "seed": 0, "env": env}))
    shown = '{"city": "small", "geojson_crs": null, "random_corners": true}'
    assert main(["run", "-o", str(out), "--budget", "full", "--env-set", "city=small"]) == 2
    err = capsys.readouterr().err
    assert f'was made with env {shown} (now {{"city": "small"}})' in err
    assert "None" not in err and "True" not in err
    monkeypatch.setattr(pipeline, "run_pipeline", lambda out, budget, **kw: out)
    assert main(["run", "-o", str(out)]) == 0
    said = capsys.readouterr().out
    assert f"budget 'full', seed 0, env {shown} (from {out}/pipeline.json)" in said


def test_env_settings_are_compared_as_the_record_holds_them(tmp_path):
    # the record is JSON: a tuple given to run_pipeline was refused against the list it had
    # recorded for the same settings ("was made with env ... (now ...)")
    import json

    out = tmp_path / "p"
    out.mkdir()
    env = {"wind_schedule": {"speed_range_mps": (0.0, 2.0)}}
    record = {"budget": "tiny", "seed": 0, "env": env}
    (out / "pipeline.json").write_text(json.dumps(record))
    with pytest.raises(GatetraceError, match="no trace file"):  # (the same settings: on to
        run_pipeline(out, TINY, stages=["report"], env_overrides=env)  # the stage's input)
    with pytest.raises(GatetraceError, match="was made with env"):
        run_pipeline(out, TINY, stages=["report"], env_overrides={"time_limit_s": 30.0})


@pytest.mark.parametrize(
    ("finished", "line"),
    [
        (False, "interrupted at 4,096 env steps; its checkpoint is kept, and the next run of "
         "the folder resumes it"),
        # the stop found the run in its last update: it wrote its model and a finished summary
        # (the pipeline said "interrupted ...; the next run of the folder resumes it")
        (True, "interrupted in its last update at 4,096 env steps; the run is finished (its "
         "model is written), and the next run of the folder keeps it"),
    ],
)  # fmt: skip
def test_an_interrupted_training_stops_the_pipeline(tmp_path, monkeypatch, finished, line):
    # Ctrl-C or SIGTERM stops a training run after its update, with a checkpoint and no model;
    # the pipeline went on to train the next variant, then stopped at the rollout stage with
    # "no trained model ...; run the train stage first" (exit 2)
    import gatetrace.train.run as run

    calls = []

    def stopped(out, **options):  # (the trainer's own stop is tested in test_train)
        calls.append(options["variant"])
        (out / "checkpoints").mkdir(parents=True)
        (out / "checkpoints" / "ckpt_0004096.safetensors").write_bytes(b"")
        (out / "config.json").write_text("{}")
        if finished:
            (out / "model.safetensors").write_bytes(b"")
        state = "false" if finished else "true"
        (out / "summary.json").write_text(f'{{"interrupted": {state}, "env_steps": 4096}}')
        raise KeyboardInterrupt  # as start_run does once the checkpoint (or model) is written

    monkeypatch.setattr(run, "start_run", stopped)
    lines: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(tmp_path / "p", TINY, progress=False, echo=lines.append)
    assert calls == ["ungated"]
    assert lines[-1] == "train   ungated: " + line
    assert not (tmp_path / "p" / "traces").exists()


def test_a_training_interrupted_before_its_first_checkpoint_says_it_starts_again(
    tmp_path, monkeypatch
):
    import gatetrace.train.run as run

    def stopped(out, **options):  # Ctrl-C while the demonstrations are flown, say
        out.mkdir(parents=True)
        (out / "config.json").write_text("{}")
        raise KeyboardInterrupt

    monkeypatch.setattr(run, "start_run", stopped)
    lines: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(tmp_path / "p", TINY, progress=False, echo=lines.append)
    assert lines[-1] == (
        "train   ungated: interrupted before its first checkpoint; the next run of the folder "
        "starts it again"
    )


def test_force_stopped_in_its_first_training_leaves_no_earlier_run(tmp_path, monkeypatch):
    # --force discarded each run only when its turn came: stopped in the first, it left the
    # later variants' earlier runs, which the next run kept as finished (of another seed, say)
    import gatetrace.train.run as run

    out = tmp_path / "p"
    for v in ("ungated", "unconstrained"):
        (out / "train" / v).mkdir(parents=True)
        (out / "train" / v / "config.json").write_text("{}")
        (out / "train" / v / "model.safetensors").write_bytes(b"an earlier run's")

    def stopped(out, **options):
        raise KeyboardInterrupt

    monkeypatch.setattr(run, "start_run", stopped)
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(out, TINY, variants=("ungated", "unconstrained"), seed=5, force=True,
                     progress=False)  # fmt: skip
    assert not (out / "train" / "unconstrained").exists()


def test_force_of_some_variants_with_other_settings_is_refused(tmp_path):
    # the other variants' runs and traces stayed, of the old seed, under a record of the new
    import json

    out = tmp_path / "p"
    for v in ("ungated", "unconstrained"):
        (out / "train" / v).mkdir(parents=True)
        (out / "train" / v / "model.safetensors").write_bytes(b"a run of seed 0")
    (out / "pipeline.json").write_text(json.dumps({"budget": "tiny", "seed": 0}))
    before = _files(out)
    with pytest.raises(GatetraceError, match=r"seed 0 \(now 5\), and --force here would keep "
                       "the products of unconstrained; redo the whole folder"):  # fmt: skip
        run_pipeline(out, TINY, variants=("ungated",), seed=5, force=True, progress=False)
    with pytest.raises(GatetraceError, match="--force here would keep its training runs"):
        run_pipeline(out, TINY, stages=("rollout",), seed=5, force=True, progress=False)
    assert _files(out) == before
    # (the same settings: one variant is redone alone, as before)
    with pytest.raises(GatetraceError, match="train stage first"):
        run_pipeline(out, TINY, variants=("constrained",), stages=("rollout",), force=True)


def test_a_resumed_run_keeps_its_own_thread_count(tmp_path, monkeypatch):
    # (the same thread count makes the same updates) the pipeline resumed every run on its
    # --threads default of 1, so a run started with --threads 2 did not resume exactly
    import gatetrace.train.run as run
    from gatetrace.cli import main

    calls = []
    monkeypatch.setattr(run, "resume_run", lambda d, **kw: calls.append(kw["threads"]) or {})
    monkeypatch.setattr(run, "start_run", lambda d, **kw: calls.append(kw["threads"]) or {})
    out = tmp_path / "p"
    (out / "train" / "ungated" / "checkpoints").mkdir(parents=True)
    (out / "train" / "ungated" / "config.json").write_text("{}")
    (out / "train" / "ungated" / "checkpoints" / "ckpt_0002048.safetensors").write_bytes(b"x")
    # (--seed: a folder of products without its pipeline.json takes the budget and seed given)
    args = ["run", "-o", str(out), "--budget", "full", "--seed", "0", "--stage", "train"]
    args.append("--no-progress")
    assert main([*args, "--variant", "ungated"]) == 0
    assert main([*args, "--variant", "ungated", "--threads", "2"]) == 0
    assert calls == [None, 2]  # (None: the run's own)
    assert main([*args, "--variant", "constrained"]) == 0
    assert calls[-1] == 1  # a new run: one thread


@pytest.mark.usefixtures("blank_alignment_figures")
def test_an_analysis_of_other_settings_is_redone(pipeline_dir, tmp_path, monkeypatch):
    # (as traces of other rollout settings are) an analysis made by hand with another DTW
    # window into the pipeline's folder was kept as the pipeline's own
    import json

    import gatetrace.report as report
    from gatetrace.analysis.protocol import AnalysisConfig, analyze_file

    out = _copy(pipeline_dir, tmp_path)
    (out / "traces/unconstrained.parquet").unlink()  # (one variant's figures: a faster report)
    dest = out / "analysis" / "ungated"
    analyze_file(out / "traces/ungated.parquet", dest, AnalysisConfig(window=3))
    with monkeypatch.context() as m:  # (the report stage's own check follows)
        m.setattr(
            report,
            "write_report",
            lambda run, config=None, progress=None: run / "report/report.html",
        )
        lines: list[str] = []
        run_pipeline(out, TINY, variants=("ungated",), progress=False, echo=lines.append)
    assert "analyze ungated: → " + str(dest) in lines
    assert json.loads((dest / "analysis.json").read_text())["meta"]["config"]["window"] is None
    # the report stage alone too: its report is of the pipeline's analysis settings
    analyze_file(out / "traces/ungated.parquet", dest, AnalysisConfig(window=3))
    run_pipeline(out, TINY, variants=("ungated",), stages=("report",), progress=False)
    assert json.loads((dest / "analysis.json").read_text())["meta"]["config"]["window"] is None


def test_a_stage_or_variant_named_as_one_string_is_that_one(tmp_path):
    # stages="report" was read as the stages 'r', 'e', 'p', … and refused as unknown ones
    with pytest.raises(GatetraceError, match="does not exist; run the train stage first"):
        run_pipeline(tmp_path / "p", TINY, stages="report", variants="ungated", progress=False)
    with pytest.raises(GatetraceError, match=r"stages must be among .*, got \['fly'\]"):
        run_pipeline(tmp_path / "p", TINY, stages="fly", progress=False)
    assert not (tmp_path / "p").exists()


@pytest.mark.parametrize("stop", [KeyboardInterrupt, OSError])
def test_a_pretrained_copy_stopped_midway_leaves_no_temporary_folder(tmp_path, monkeypatch, stop):
    from gatetrace import pipeline

    def copy_half(src, dst, **kw):  # (a Ctrl-C or a full disk during the copy)
        (Path(dst) / "config.json").parent.mkdir(parents=True)
        shutil.copy(Path(src) / "config.json", Path(dst) / "config.json")
        raise stop

    monkeypatch.setattr(pipeline.shutil, "copytree", copy_half)
    with pytest.raises(stop):
        run_pipeline(tmp_path / "out", "quick", stages="train")
    # the hidden .ungated.copy was left behind, and the train folder made for it
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["pipeline.json"]


def test_threads_with_the_quick_budget_are_refused(tmp_path, capsys):
    from gatetrace.cli import main

    # (the quick budget trains nothing, and --threads was ignored without a word)
    assert main(["run", "--budget", "quick", "--threads", "2", "--out", str(tmp_path / "q")]) == 2
    assert capsys.readouterr().err.strip() == (
        "error: the quick budget trains nothing (it copies the shipped pretrained runs), so "
        "--threads, the training's thread count, does not apply; leave it out"
    )
    assert not (tmp_path / "q").exists()


@pytest.mark.usefixtures("blank_alignment_figures")
def test_the_explain_stage_writes_keeps_and_redoes_its_results(pipeline_dir, tmp_path):
    """The faithfulness check runs as a stage after the analysis: its results appear for every
    variant, are kept while the trace and model files are those it was made of, and are made
    again when the model changed (the rollout then records new traces too)."""
    import json

    out = pipeline_dir[0]
    for v in ("ungated", "unconstrained"):
        meta = json.loads((out / "explain" / v / "explain.json").read_text())["meta"]
        assert meta["variant"] == v and meta["results_version"] >= 1
    assert any(s.startswith("explain unconstrained: group ablation") for s in pipeline_dir[2])
    out = _copy(pipeline_dir, tmp_path)
    lines: list[str] = []
    run_pipeline(out, TINY, variants=("ungated", "unconstrained"), progress=False,
                 echo=lines.append)  # fmt: skip
    assert "explain ungated: results kept" in " ".join(lines)
    assert "explain unconstrained: results kept" in " ".join(lines)
    _retrained(out / "train/unconstrained")
    lines.clear()
    run_pipeline(out, TINY, variants=("unconstrained",), progress=False, echo=lines.append)
    assert any(s.startswith("explain unconstrained: group ablation") for s in lines)
    meta = json.loads((out / "explain/unconstrained/explain.json").read_text())["meta"]
    from gatetrace._io import sha256_file

    # (the model now in that run folder)
    assert meta["model_sha256"] == sha256_file(out / "train/unconstrained/model.safetensors")


def test_the_explain_stage_needs_its_inputs_and_its_folder(pipeline_dir, tmp_path):
    out = _copy(pipeline_dir, tmp_path)
    (out / "traces/ungated.parquet").unlink()
    with pytest.raises(GatetraceError, match=r"no trace file .*; run the rollout stage first"):
        run_pipeline(out, TINY, variants=("ungated",), stages=("explain",), progress=False)
    shutil.rmtree(out / "explain/unconstrained")
    (out / "explain/unconstrained").mkdir()
    (out / "explain/unconstrained/mine.txt").write_text("keep")
    with pytest.raises(GatetraceError, match="holds no earlier explain result"):
        run_pipeline(out, TINY, variants=("unconstrained",), stages=("explain",), progress=False)
    assert (out / "explain/unconstrained/mine.txt").read_text() == "keep"


def test_the_explain_stage_refuses_a_trace_of_another_model_before_any_variant(
    pipeline_dir, tmp_path
):
    # (a variant trained again after its rollout: its trace is not its model's)
    out = _copy(pipeline_dir, tmp_path)
    _retrained(out / "train/unconstrained")
    ungated = (out / "explain/ungated").stat().st_ino
    with pytest.raises(
        GatetraceError,
        match=r"unconstrained\.parquet was recorded by another model than .*; run the rollout",
    ):
        run_pipeline(out, TINY, variants=("ungated", "unconstrained"), stages=("explain",),
                     progress=False)  # fmt: skip
    assert (out / "explain/ungated").stat().st_ino == ungated  # (not made again first)


def test_an_explain_folder_with_other_files_is_refused_before_any_stage(pipeline_dir, tmp_path):
    # (write_explanation would refuse it too, but only after the stages before it had run)
    out = _copy(pipeline_dir, tmp_path)
    (out / "explain/unconstrained/notes.txt").write_text("keep")
    ungated = (out / "explain/ungated").stat().st_ino
    with pytest.raises(GatetraceError, match="holds other files beside an earlier explain result"):
        run_pipeline(out, TINY, variants=("ungated", "unconstrained"), stages=("explain",),
                     progress=False)  # fmt: skip
    assert (out / "explain/ungated").stat().st_ino == ungated  # (not made again)
    assert (out / "explain/unconstrained/notes.txt").read_text() == "keep"
    # an empty folder is used, as gatetrace explain uses one
    shutil.rmtree(out / "explain/unconstrained")
    (out / "explain/unconstrained").mkdir()
    run_pipeline(out, TINY, variants=("unconstrained",), stages=("explain",), progress=False)
    assert (out / "explain/unconstrained/explain.json").is_file()


@pytest.mark.usefixtures("blank_alignment_figures")
def test_the_report_shows_the_faithfulness_check_or_says_why_not(pipeline_dir, tmp_path):
    """Each variant's section holds its faithfulness figure and tables; without a result, or
    with one of another trace file, a sentence says so; a damaged explain.json is one error
    naming the file and the entry, and no report is written."""
    import json

    from gatetrace.report import write_report

    md = (pipeline_dir[0] / "report" / "report.md").read_text()
    assert md.count("### Faithfulness of the gates") == 2
    assert "![Faithfulness (unconstrained)" in md and "figures/fig_explain_unconstrained.png" in md
    assert (pipeline_dir[0] / "report/figures/fig_explain_unconstrained.png").is_file()
    assert "**Rank agreement of the shares with each measure across groups (unconstrained" in md
    assert "ungated has no gates (every gate is 1), so the effects have nothing" in md
    # the IG's nodes and their doubling for incomplete steps, as the result holds them
    ex = json.loads((pipeline_dir[0] / "explain/unconstrained/explain.json").read_text())
    cfg, ig = ex["meta"]["config"], ex["checks"]["ig_completeness"]
    assert f"integrated gradients with {cfg['ig_steps']} nodes, doubled up to 1 time for a" in md
    more = sum(m for n, m in ig["rows_by_nodes"].items() if int(n) > cfg["ig_steps"])
    pct = f"{100 * ig['fraction_within_1pct_first']:.0f} %"
    note = f"({pct} at the first node count; {more} steps attributed again with more nodes)"
    assert (note in md) == (more > 0), (note, ig)
    out = _copy(pipeline_dir, tmp_path)
    shutil.rmtree(out / "explain/ungated")
    path = out / "explain/unconstrained/explain.json"
    data = json.loads(path.read_text())
    data["meta"]["trace_sha256"] = "0" * 64
    path.write_text(json.dumps(data))
    write_report(out)
    md = (out / "report" / "report.md").read_text()
    assert "No faithfulness check of ungated in this folder" in md
    assert "the faithfulness check in explain/unconstrained/ is of another trace file" in md
    assert "fig_explain_unconstrained.png" not in md
    del data["comparison"]["over_time"]["summary"]["goal"]["p_eff_median"]
    data["meta"]["trace_sha256"] = json.loads(
        (out / "analysis/unconstrained/analysis.json").read_text()
    )["meta"]["trace_sha256"]
    path.write_text(json.dumps(data))
    before = (out / "report" / "report.md").read_text()
    with pytest.raises(GatetraceError) as exc:
        write_report(out)
    assert str(exc.value).startswith(f"{path}: comparison.over_time.summary.goal lacks")
    assert (out / "report" / "report.md").read_text() == before


@pytest.mark.usefixtures("blank_alignment_figures")
def test_the_report_does_not_show_a_result_of_other_definitions(pipeline_dir, tmp_path):
    """A result of another version's definitions (its results_version) is not shown as if it
    were this version's: a sentence says so, as for a result of another trace file."""
    import json

    from gatetrace.explain.run import EXPLAIN_VERSION
    from gatetrace.report import write_report

    out = _copy(pipeline_dir, tmp_path)
    path = out / "explain/unconstrained/explain.json"
    data = json.loads(path.read_text())
    data["meta"]["results_version"] = EXPLAIN_VERSION - 1
    path.write_text(json.dumps(data))
    write_report(out)
    md = (out / "report" / "report.md").read_text()
    assert "explain/unconstrained/ was made with other definitions of its measures" in md
    assert "fig_explain_unconstrained.png" not in md
    assert "fig_explain_ungated.png" in md  # (the other variant's is of this version)
    del data["meta"]["results_version"]
    path.write_text(json.dumps(data))
    with pytest.raises(GatetraceError, match="meta lacks 'results_version'"):
        write_report(out)


@pytest.mark.usefixtures("blank_alignment_figures")
def test_the_report_of_a_result_without_attributions_does_not_claim_them(pipeline_dir, tmp_path):
    """A result made with --ig-steps 0 has the ablation alone: the section's text and the
    figure's caption say so and name no integrated gradients it does not hold."""
    from gatetrace.explain import ExplainConfig, explain_run, write_explanation
    from gatetrace.report import write_report

    out = _copy(pipeline_dir, tmp_path)
    ex = explain_run(out / "train/unconstrained", out / "traces/unconstrained.parquet",
                     ExplainConfig(ig_steps=0))  # fmt: skip
    write_explanation(ex, out / "explain/unconstrained")
    write_report(out)
    md = (out / "report" / "report.md").read_text()
    section = md.split("## Variant: unconstrained")[1].split("### Faithfulness of the gates")[1]
    section = section.split("\n## ")[0]
    assert "made with --ig-steps 0" in section
    assert "integrated gradients put on it" not in section and "|IG|" not in section
    assert "Integrated gradients complete" not in section
    ungated = md.split("## Variant: ungated")[1].split("\n## ")[0]
    assert "integrated gradients put on it" in ungated and "of the total mean |IG|" in ungated


@pytest.mark.usefixtures("blank_alignment_figures")
def test_the_reports_p_of_the_means_reads_on_the_results_side_of_its_alpha(pipeline_dir, tmp_path):
    # (a result made with --alpha 0.1: a p of 0.0998 printed "0.100" read as above its level)
    import json

    from gatetrace.report import write_report

    out = _copy(pipeline_dir, tmp_path)
    path = out / "explain/unconstrained/explain.json"
    data = json.loads(path.read_text())
    data["meta"]["config"]["alpha"] = 0.1
    data["comparison"]["across_groups"]["pooled"]["ablation"]["p_of_means"] = 0.0998
    path.write_text(json.dumps(data))
    write_report(out)
    md = (out / "report" / "report.md").read_text()
    row = next(r for r in md.splitlines() if r.startswith("| ablation (TV) |"))
    assert "| 0.0998 |" in row and "0.100" not in row, row


def test_the_reports_settings_read_as_the_config_gives_them(pipeline_dir):
    """The faithfulness section's two-digit number format stays its own: the run
    configuration's settings read as they were set (300.0, not 3e+02)."""
    from gatetrace.report.report import _flatten
    from gatetrace.trace.schema import read_traces

    md = (pipeline_dir[0] / "report" / "report.md").read_text()
    config = read_traces(pipeline_dir[0] / "traces" / "unconstrained.parquet").meta.config
    floats = [(k, v) for k, v in _flatten(config) if k.startswith("env.") and type(v) is float]
    assert any(f"{v:.2g}" != str(v) for _, v in floats)  # (a value two digits would change)
    for k, v in floats:
        assert f"| {k} | {v} |" in md, k


@pytest.mark.parametrize(
    ("budget", "made", "force"),
    [
        ("quick", {}, False),  # copied over: the pretrained run in its place
        (TINY, {"config.json": "{}"}, False),  # started again: no checkpoint yet
        (TINY, {"config.json": "{}", "model.safetensors": "m"}, True),  # --force: all redone
    ],
)
def test_the_train_stage_never_deletes_files_no_run_writes(tmp_path, budget, made, force):
    # (a user's own files under train/<variant>/ went with the folder it replaced)
    run = tmp_path / "train" / "ungated"
    (run / "notes").mkdir(parents=True)
    (run / "notes.txt").write_text("mine")
    for name, text in made.items():
        (run / name).write_text(text)
    before = _files(tmp_path)
    with pytest.raises(GatetraceError) as info:
        run_pipeline(tmp_path, budget, variants=("ungated",), stages=("train",), force=force,
                     progress=False)  # fmt: skip
    new = "the pretrained run" if budget == "quick" else "a new run"
    assert str(info.value) == (
        f"{run} holds notes, notes.txt, which no training run writes; the train stage would "
        f"replace the folder with {new} and so delete them: move them out of it (or use "
        "another --out)"
    )
    assert _files(tmp_path) == before and not (tmp_path / "pipeline.json").exists()


def test_a_folder_of_a_runs_files_only_is_replaced_by_the_pretrained_run(tmp_path):
    # (an empty folder, or one with a run's own entries and a killed writer's temporary)
    run = tmp_path / "train" / "ungated"
    (run / "tb").mkdir(parents=True)
    (run / "metrics.csv").write_text("step\n")
    (run / ".summary.json.abcd1234.tmp").write_text("")
    (tmp_path / "train" / "constrained").mkdir()
    run_pipeline(tmp_path, "quick", variants=("ungated", "constrained"), stages=("train",),
                 progress=False)  # fmt: skip
    for v in ("ungated", "constrained"):
        assert (tmp_path / "train" / v / "model.safetensors").is_file()
    assert not (run / "tb").exists() and not (run / ".summary.json.abcd1234.tmp").exists()


def test_a_force_stopped_while_it_removes_a_run_leaves_none_of_it(tmp_path, monkeypatch):
    # (deleted in place, a Ctrl-C midway left the model without its config.json, which the
    # next run kept as a finished run and flew in the default env)
    import gatetrace.pipeline as pipeline

    run = tmp_path / "train" / "ungated"
    args = {"variants": ("ungated",), "stages": ("train",), "progress": False}
    run_pipeline(tmp_path, "quick", **args)
    real = shutil.rmtree

    def stopped(path, *a, **k):
        if (Path(path) / "config.json").is_file():
            (Path(path) / "config.json").unlink()  # (part of it deleted, then the stop)
            raise KeyboardInterrupt
        return real(path, *a, **k)

    monkeypatch.setattr(pipeline.shutil, "rmtree", stopped)
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(tmp_path, "quick", force=True, **args)
    monkeypatch.setattr(pipeline.shutil, "rmtree", real)
    assert not run.exists()
    run_pipeline(tmp_path, "quick", **args)  # (the discarded one's remains go too)
    assert (run / "config.json").is_file() and (run / "model.safetensors").is_file()
    assert sorted(p.name for p in run.parent.iterdir()) == ["ungated"]


def test_a_run_of_another_variant_in_a_variants_folder_is_refused(tmp_path):
    # (a run copied into the wrong folder was kept, flown and reported as the folder's variant)
    from gatetrace.train.pretrained import pretrained_run

    run = tmp_path / "train" / "ungated"
    args = {"variants": ("ungated",), "progress": False}
    run_pipeline(tmp_path, "quick", stages=("train",), **args)
    shutil.copy(pretrained_run("constrained") / "model.safetensors", run / "model.safetensors")
    before = _files(tmp_path)
    for stages, redo in ((("train",), " (or pass --force"), (("rollout",), "")):
        with pytest.raises(GatetraceError) as info:
            run_pipeline(tmp_path, "quick", stages=stages, **args)
        message = str(info.value)
        assert message.startswith(
            f"{run} holds a run of the constrained variant (its model.safetensors), where the "
            "pipeline keeps its ungated run: move it to train/constrained or away"
        )
        assert (redo in message) if redo else "--force" not in message
        assert _files(tmp_path) == before
    # a resumed run's config.json of another variant, too
    (run / "model.safetensors").unlink()
    config = json.loads((run / "config.json").read_text())
    config["policy"]["variant"] = "unconstrained"
    (run / "config.json").write_text(json.dumps(config))
    with pytest.raises(GatetraceError, match=r"unconstrained variant \(its config.json\)"):
        run_pipeline(tmp_path, "quick", stages=("train",), **args)
    run_pipeline(tmp_path, "quick", stages=("train",), force=True, **args)  # (replaced)
    assert (run / "model.safetensors").read_bytes() == (
        pretrained_run("ungated") / "model.safetensors"
    ).read_bytes()


def test_a_pipeline_folder_another_run_holds_is_refused_before_anything_is_written(
    tmp_path, capsys
):
    # (two `gatetrace run` of one folder at once copied the pretrained runs through the same
    # temporary folder, one removing the other's copy under way, and a --force of one
    # discarded the runs the other was training or flying)
    fcntl = pytest.importorskip("fcntl", reason="pipeline folders are locked by flock")
    import os

    from gatetrace.cli import main

    out = tmp_path / "pipe"
    out.mkdir()
    held = os.open(out, os.O_RDONLY)  # (another process's lock: flock locks are per open file)
    try:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        for extra in ([], ["--force"]):
            args = ["run", "--budget", "quick", "--out", str(out), "--stage", "train", *extra]
            assert main(args) == 2
            assert capsys.readouterr().err == (
                f"error: pipeline folder {out} is in use by another gatetrace run now (one that "
                "has not ended): wait for it to end, or stop it, before running the pipeline "
                "there again\n"
            )
            assert list(out.iterdir()) == []
    finally:
        os.close(held)
    # released: the folder is free again (its missing runs are then refused)
    with pytest.raises(GatetraceError, match="run the train stage first"):
        run_pipeline(out, "quick", stages="rollout")


def test_a_pipeline_refused_in_a_new_folder_leaves_no_folder(tmp_path):
    # the folder is made for its lock, and removed again where nothing went into it
    with pytest.raises(GatetraceError, match="rollout"):
        run_pipeline(tmp_path / "a" / "new", TINY, stages=("train", "explain"), variants="ungated")
    assert list(tmp_path.iterdir()) == []
