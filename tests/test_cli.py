"""The command line turns bad input into one line and a non-zero exit, with no traceback."""

import signal
import subprocess
import sys
import time

import pytest

from gatetrace.cli import main


def test_help_exits_zero(capsys):
    assert main(["--help"]) == 0
    assert "run" in capsys.readouterr().out


@pytest.mark.parametrize(
    "words, paragraph",
    [
        (["wind", "build"], "(it cost minutes of solving), unless --force"),
        (["wind", "train-surrogate"], "every minute, and the same command continues from it"),
        (["wind", "evaluate-surrogate"], "it was not trained on; on another city of the same"),
    ],
)
def test_a_commands_help_wraps_its_paragraphs_at_the_terminals_width(
    words, paragraph, capsys, monkeypatch
):
    # (typer's rich help kept a docstring's line breaks after its first paragraph: at any
    # width "(it cost" ended one line and "minutes of solving)" began the next)
    monkeypatch.setenv("COLUMNS", "400")
    assert main([*words, "--help"]) == 0
    out = capsys.readouterr().out
    assert paragraph in out


def test_gatetrace_error_is_one_line_and_exit_2(capsys):
    assert main(["run", "--budget", "nope"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "error: budget must be one of quick, full, paper, got 'nope'"


def test_usage_error_exits_2_without_traceback(capsys):
    assert main(["run", "--no-such-option"]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_usage_errors_are_one_line_naming_the_command(capsys):
    cases = [
        (["run", "--no-such-option"], "No such option: --no-such-option", "gatetrace run"),
        (["run", "--seed", "x"], "Invalid value for '--seed'", "gatetrace run"),
        (["rollout"], "Missing argument 'model'", "gatetrace rollout"),
        (["wind", "nope"], "No such command 'nope'", "gatetrace wind"),
        # an option without its value: the error has no context, the path is read from argv
        (["city", "info", "--city"], "Option '--city' requires an argument", "gatetrace city info"),
    ]
    for args, what, command in cases:
        assert main(args) == 2
        out = capsys.readouterr()
        err = out.err.strip()
        assert err.startswith(f"error: {what}") and err.endswith(f"(see {command} --help)")
        assert "\n" not in err and out.out == ""
    # a group named alone shows its help (exit 2, as click does)
    assert main(["city"]) == 2
    assert "Build, check and picture the city" in capsys.readouterr().out


@pytest.mark.parametrize("module", ["gatetrace.cli", "gatetrace"])  # python -m gatetrace too
def test_console_script_exit_status(module):
    proc = subprocess.run(
        [sys.executable, "-m", module, "run", "--stage", "fly"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "stages must be among train, rollout, analyze, explain, report" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_analyze_names_a_folder_and_a_file_in_the_way(tmp_path, capsys):
    from gatetrace.trace.schema import write_traces
    from gatetrace.trace.synthetic import synthetic_traces

    assert main(["analyze", str(tmp_path)]) == 2
    assert "is a folder, not a trace file" in capsys.readouterr().err
    trace = write_traces(tmp_path / "t.parquet", synthetic_traces(2, [30, 20], seed=1))
    (tmp_path / "afile").write_text("keep")
    assert main(["analyze", str(trace), "-o", str(tmp_path / "afile")]) == 2
    assert "afile: it is a file, not a folder" in capsys.readouterr().err
    assert main(["analyze", str(trace), "-o", str(tmp_path / "afile" / "sub")]) == 2
    err = capsys.readouterr().err
    assert "afile is a file, not a folder" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "t.parquet"]


def _one_error_line(capsys, needle: str) -> None:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err, err
    assert needle in err, err


def test_bad_paths_seeds_and_counts_are_one_line(tmp_path, capsys):

    from gatetrace.train.pretrained import pretrained_run

    model = str(pretrained_run("ungated"))
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    # an output folder below a file: refused before the work
    assert main(["train", "--out", str(blocker / "run"), "--env-preset", "small"]) == 2
    _one_error_line(capsys, "is a file, not a folder")
    # a report folder below a file
    run = tmp_path / "pipe"
    (run / "traces").mkdir(parents=True)
    assert main(["report", str(run), "-o", str(blocker / "rep")]) == 2
    _one_error_line(capsys, "is a file, not a folder")
    # a pipeline record that is not UTF-8 text
    (tmp_path / "p1").mkdir()
    (tmp_path / "p1" / "pipeline.json").write_bytes(b"\xff\xfe")
    assert main(["run", "-o", str(tmp_path / "p1"), "--variant", "ungated"]) == 2
    _one_error_line(capsys, "is not a gatetrace pipeline record")
    # a seed past the 63-bit episode seeds, and a negative one, before anything is written
    assert main(["rollout", model, "--seed", str(2**64), "-o", str(tmp_path / "t.parquet")]) == 2
    _one_error_line(capsys, "episode seeds are 63-bit")
    assert main(["evaluate", model, "--episodes", "2", "--seed", str(2**64)]) == 2
    _one_error_line(capsys, "episode seeds are 63-bit")
    assert main(["run", "-o", str(tmp_path / "p2"), "--seed", "-1", "--variant", "ungated"]) == 2
    _one_error_line(capsys, "seed")
    assert not (tmp_path / "p2").exists()
    assert main(["demo", "--config", "small", "--seed", "-1", "--out", str(tmp_path / "d")]) == 2
    _one_error_line(capsys, "seed must be an integer ≥ 0")
    # demo's outputs are checked before it flies
    (tmp_path / "d2" / "summary.json").mkdir(parents=True)
    assert (
        main(["demo", "--config", "small", "--episodes", "1", "--out", str(tmp_path / "d2")]) == 2
    )
    _one_error_line(capsys, "it is a folder, not a file")
    assert not (tmp_path / "d2" / "demo.png").exists()
    # a thread count past any machine
    assert main(["evaluate", model, "--episodes", "2", "--threads", str(10**20)]) == 2
    _one_error_line(capsys, "threads must be in [1, 1024]")
    # metrics with a header and no rows
    (tmp_path / "m" / "train" / "ungated").mkdir(parents=True)
    (tmp_path / "m" / "traces").mkdir()
    src = tmp_path / "m" / "traces" / "ungated.parquet"
    assert main(["rollout", model, "--trajectories", "2", "--max-steps", "5", "-o", str(src)]) == 0
    header = (pretrained_run("ungated") / "metrics.csv").read_text().splitlines()[0]
    (tmp_path / "m" / "train" / "ungated" / "metrics.csv").write_text(header + "\n")
    capsys.readouterr()
    assert main(["report", str(tmp_path / "m")]) == 2
    _one_error_line(capsys, "hold no rows")
    # analyze: a folder in the place of one of its files writes none of them
    (tmp_path / "an" / "table3.csv").mkdir(parents=True)
    assert main(["analyze", str(src), "-o", str(tmp_path / "an")]) == 2
    _one_error_line(capsys, "it is a folder, not a file")
    assert [p.name for p in (tmp_path / "an").iterdir()] == ["table3.csv"]


def test_env_set_takes_wind_schedule_fields():
    import pytest

    from gatetrace.env.config import env_preset
    from gatetrace.errors import GatetraceError

    cfg = env_preset("small", wind_schedule={"speed_mps": 3.0})
    assert cfg.wind_schedule.speed_mps == 3.0
    assert (
        cfg.wind_schedule.mode == env_preset("small").wind_schedule.mode
    )  # the rest: the preset's
    with pytest.raises(GatetraceError, match="unknown env wind_schedule config field"):
        env_preset("small", wind_schedule={"nosuch": 1})


def test_an_os_error_is_one_line(tmp_path, monkeypatch, capsys):
    # what a folder the user may not write gives (not reproducible as root: raised here)
    import gatetrace.report

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(tmp_path / "rep"))

    monkeypatch.setattr(gatetrace.report, "write_report", denied)
    assert main(["report", str(tmp_path)]) == 2
    _one_error_line(capsys, f"cannot use {tmp_path / 'rep'}: Permission denied")


def test_ctrl_c_exits_130_with_one_line(tmp_path, monkeypatch, capsys):
    # typer answered the KeyboardInterrupt with its exit status 130 and no word; the
    # "interrupted" line was never printed
    import gatetrace.pipeline as pipeline

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "run_pipeline", stopped)
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--stage", "train"]) == 130
    assert capsys.readouterr().err == "interrupted\n"


def test_sigterm_removes_the_temporary_files_and_is_one_line(tmp_path):
    import signal

    # SIGTERM killed the process where it stood: the report's temporary folder stayed beside
    # the report (the cleanups of every atomic write run on an exception only)
    script = tmp_path / "term.py"
    script.write_text(
        "import os, signal, sys\n"
        "import gatetrace.report.report as report\n"
        "from gatetrace.cli import main\n"
        "def build(run, fig_dir, config, progress=None):\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    raise AssertionError('not stopped')\n"
        "report.build_report = build\n"
        "sys.exit(main(['report', sys.argv[1]]))\n"
    )
    run = tmp_path / "run"
    run.mkdir()
    proc = subprocess.run([sys.executable, str(script), str(run)], capture_output=True, text=True)
    assert (proc.returncode, proc.stderr) == (143, "terminated\n")
    assert list(run.iterdir()) == []
    # a SIGTERM the caller ignores (its handler SIG_IGN) stays ignored
    proc = subprocess.run(
        [sys.executable, str(script), str(run)],
        capture_output=True,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGTERM, signal.SIG_IGN),
    )
    assert proc.returncode == 1 and "AssertionError: not stopped" in proc.stderr


def test_run_help_says_where_it_writes_and_what_the_seed_seeds(capsys):
    assert main(["run", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.replace("│", " ").split())
    assert "Pipeline folder. Default: runs/BUDGET (runs/quick without --budget)." in text
    assert "the quick budget's shipped runs were trained with seed 0" in text
    # (it said "Only this variant", and the report covered every variant traced there)
    assert "The report covers every variant traced in the folder." in text


def test_an_empty_path_is_refused_before_anything_is_written(tmp_path, monkeypatch, capsys):
    # `--out ""` (an unset shell variable) read as the current folder: analyze and demo wrote
    # their files there, train trained a run there, and a file's check said "cannot write .:
    # it is a folder"
    from gatetrace.trace.schema import write_traces
    from gatetrace.trace.synthetic import synthetic_traces
    from gatetrace.train.pretrained import pretrained_run

    trace = write_traces(tmp_path / "in" / "t.parquet", synthetic_traces(2, [30, 20], seed=1))
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    cases = [
        (["analyze", str(trace), "-o", ""], "-o is an empty path"),
        (["demo", "--config", "small", "--episodes", "1", "--out="], "--out is an empty path"),
        (["train", "--out", "", "--total-steps", "0"], "--out is an empty path"),
        (["rollout", str(pretrained_run("ungated")), "-o", ""], "-o is an empty path"),
        (["evaluate", "", "--episodes", "1"], "MODEL is an empty path"),
        (["wind", "show", "--city", "small", "--library", ""], "--library is an empty path"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        _one_error_line(capsys, needle)
    assert list(work.iterdir()) == []
    # an empty value of an option that takes no path is that option's own check, as before
    assert main(["city", "info", "--city", ""]) == 2
    _one_error_line(capsys, "env city must be 'manhattan', 'small' or a GeoJSON path, got ''")


def test_an_end_of_file_no_stage_named_is_one_line(tmp_path, monkeypatch, capsys):
    # an EOFError (numpy's "No data left in file" for an empty .npz) that no stage turned into
    # a GatetraceError reached typer, which raised a bare Abort: a traceback, exit status 1
    import gatetrace.pipeline as pipeline

    def cut_short(*args, **kwargs):
        raise EOFError("No data left in file")

    monkeypatch.setattr(pipeline, "run_pipeline", cut_short)
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--stage", "train"]) == 2
    out = capsys.readouterr()
    err = out.err.strip()
    assert err == "error: a file ended before its data did (No data left in file)", err


def test_messages_count_in_words(capsys):
    # ("over 1 episodes", "unknown env setting(s): x", "1 value(s)")
    from gatetrace.errors import counted, noun
    from gatetrace.train.pretrained import pretrained_run

    assert (counted(1, "value"), counted(2048, "value"), counted(0, "value")) == (
        "1 value", "2,048 values", "0 values",
    )  # fmt: skip
    assert (noun(1, "entry", "entries"), noun(3, "entry", "entries")) == ("entry", "entries")
    assert main(["evaluate", str(pretrained_run("ungated")), "--episodes", "1"]) == 0
    assert " over 1 episode, " in capsys.readouterr().out


def test_an_option_given_twice_with_two_values_is_refused(tmp_path, capsys):
    # click took the last one and dropped the other without a word (`report T -o a --out b`
    # wrote b; `--seed 1 ... --seed 2` trained seed 2)
    from gatetrace.trace.schema import write_traces
    from gatetrace.trace.synthetic import synthetic_traces

    trace = str(write_traces(tmp_path / "t.parquet", synthetic_traces(2, [30, 20], seed=1)))
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    cases = [
        (["report", trace, "-o", a, "--out", b],
         f"-o and --out are one option, given twice ({a!r} and {b!r})"),
        (["analyze", trace, f"--out={a}", "--out", b],
         f"--out is given twice ({a!r} and {b!r}); give it once"),
        (["train", "--out", a, "--progress", "--no-progress"],
         "--progress and --no-progress are both given"),
    ]  # fmt: skip
    for argv, needle in cases:
        assert main(argv) == 2, argv
        _one_error_line(capsys, needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.parquet"]
    # the same value twice, and a repeatable option, are as before
    assert main(["run", "-o", a, "--stage", "analyze", "--stage", "report", "-o", a]) == 2
    _one_error_line(capsys, "does not exist; run the train stage first")


def test_an_option_given_again_without_its_value_says_so(capsys):
    # the second --out, the last word, has no value: it read "--out is given twice
    # ('a.parquet' and None)", Python's None for the value that is not there
    for argv, option, command in (
        (["rollout", "m", "--out", "a.parquet", "--out"], "--out", "gatetrace rollout"),
        (["analyze", "t.parquet", "--window", "3", "--window"], "--window", "gatetrace analyze"),
    ):
        assert main(argv) == 2
        _one_error_line(capsys, f"Option '{option}' requires an argument. (see {command} --help)")


def test_evaluate_json_never_replaces_a_file_that_is_not_a_result(tmp_path, capsys):
    # `evaluate RUN --json RUN/summary.json` replaced the training run's summary
    import shutil

    from gatetrace.train.pretrained import pretrained_run

    run = tmp_path / "run"
    shutil.copytree(pretrained_run("ungated"), run)
    before = (run / "summary.json").read_bytes()
    evaluate = ["evaluate", str(run), "--episodes", "1", "--json"]
    assert main([*evaluate, str(run / "summary.json")]) == 2
    _one_error_line(capsys, "summary.json exists and is not an earlier evaluation's result")
    assert (run / "summary.json").read_bytes() == before
    # an earlier result is replaced, as before
    assert main([*evaluate, str(tmp_path / "e.json")]) == 0
    assert main([*evaluate, str(tmp_path / "e.json")]) == 0


def test_rollout_never_replaces_a_parquet_file_of_other_data(tmp_path, capsys):
    # a Parquet file of other data named as --out was replaced by the traces without a word
    import pyarrow as pa
    import pyarrow.parquet as pq

    from gatetrace.train.pretrained import pretrained_run

    data = tmp_path / "data.parquet"
    pq.write_table(pa.table({"a": [1, 2]}), data)
    before = data.read_bytes()
    rollout = ["rollout", str(pretrained_run("ungated")), "--trajectories", "1", "--max-steps", "3"]
    assert main([*rollout, "-o", str(data)]) == 2
    _one_error_line(capsys, f"{data} exists and is a Parquet file without gatetrace traces")
    assert data.read_bytes() == before
    # an earlier trace file is replaced, as before
    out = tmp_path / "t.parquet"
    assert main([*rollout, "-o", str(out)]) == 0 and main([*rollout, "-o", str(out)]) == 0


def test_rollout_shows_progress_on_a_terminal_and_records_the_same_traces(
    tmp_path, capsys, monkeypatch
):
    from gatetrace.train.pretrained import pretrained_run

    rollout = ["rollout", str(pretrained_run("ungated")), "--trajectories", "2", "--max-steps", "4"]
    monkeypatch.setenv("TTY_COMPATIBLE", "1")  # (stderr taken for a terminal)
    files = {}
    for name, flags in (("bar", []), ("off", ["--no-progress"])):
        files[name] = tmp_path / f"{name}.parquet"
        assert main([*rollout, *flags, "-o", str(files[name])]) == 0
        out = capsys.readouterr()
        assert out.out.strip() == f"wrote {files[name]}"
        assert ("step 4/4" in out.err and "0/2 trajectories ended" in out.err) == (name == "bar")
    # the display sees the flights and changes nothing in the file
    assert files["bar"].read_bytes() == files["off"].read_bytes()


def test_rollout_runs_on_threads_and_refuses_a_count_out_of_range(tmp_path, capsys):
    import torch

    from gatetrace._threads import set_compute_threads
    from gatetrace.trace import read_traces
    from gatetrace.train.pretrained import pretrained_run

    rollout = ["rollout", str(pretrained_run("ungated")), "--trajectories", "1", "--max-steps", "3"]
    out = tmp_path / "t.parquet"
    before = torch.get_num_threads()
    try:
        for bad in ("0", "1025"):
            assert main([*rollout, "--threads", bad, "-o", str(out)]) == 2
            _one_error_line(capsys, f"threads must be in [1, 1024], got {bad}")
            assert not out.exists()
        assert main([*rollout, "--threads", "2", "-o", str(out)]) == 0
        # (stderr is no terminal here: no progress bar, though --no-progress is not given)
        assert capsys.readouterr().err == ""
        assert read_traces(out).meta.extra["torch_threads"] == 2
    finally:
        set_compute_threads(before)


def test_extra_arguments_are_counted_in_words(capsys):
    # click's own "Got unexpected extra argument(s) (...)"
    cases = [
        (["rollout", "m", "a b"], "error: Got an unexpected extra argument (a b)"),
        (["rollout", "m", "x", "--trajectories", "2", "y"], "error: Got 2 unexpected extra "
         "arguments (x y)"),
        (["city", "info", "--", "x"], "error: Got an unexpected extra argument (x)"),
    ]  # fmt: skip
    for argv, line in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith(line) and err.count("\n") == 1, err


def test_the_command_tree_is_built_once(monkeypatch, capsys):
    # the checks of the words before click built it again at every call (35 ms each), beside
    # the one app(...) builds
    import typer

    import gatetrace.cli as cli

    built = []
    real = typer.main.get_command
    monkeypatch.setattr(typer.main, "get_command", lambda app: built.append(app) or real(app))
    cli._command.cache_clear()
    assert main(["city", "info", "--help"]) == 0 and main(["wind", "show", "--help"]) == 0
    assert len(built) == 1
    capsys.readouterr()


@pytest.mark.parametrize("command", ["train", "record-demos", "demo"])
def test_a_wind_library_to_build_is_announced_before_the_work(
    command, tmp_path, monkeypatch, capsys
):
    # a field wind on a city without its library solves the flow first (minutes): train and
    # record-demos said nothing before them (demo did, and still does)
    import gatetrace.env.urban_drone
    import gatetrace.train.demos
    import gatetrace.train.run
    import gatetrace.wind.field
    from gatetrace.errors import GatetraceError

    asked = []

    def to_build(city, options):
        asked.append(city.name)
        return 24

    def work(*args, **kwargs):  # the work itself, stopped before it starts
        raise GatetraceError("stopped here")

    monkeypatch.setattr(gatetrace.wind.field, "library_to_build", to_build)
    monkeypatch.setattr(gatetrace.train.run, "start_run", work)
    monkeypatch.setattr(gatetrace.train.demos, "record_scripted", work)
    monkeypatch.setattr(gatetrace.env.urban_drone.UrbanDroneEnv, "__init__", work)
    field = ["--env-preset", "small", "--env-set", "wind=field"]
    args = {
        "train": ["train", "--out", str(tmp_path / "run"), *field],
        "record-demos": ["record-demos", "--out", str(tmp_path / "d.npz"), *field],
        "demo": ["demo", "--out", str(tmp_path / "demo"), "--env-preset", "default"],
    }[command]
    assert main(args) == 2
    err = capsys.readouterr().err
    said = "no wind field library for city '{}' yet: solving the flow for 24 directions first"
    city = "manhattan" if command == "demo" else "small"
    assert err.startswith(said.format(city)) and err.strip().endswith("error: stopped here")
    if command == "train":  # not before the refusal of a folder that holds a run
        (tmp_path / "run").mkdir()
        (tmp_path / "run" / "config.json").write_text("{}")
        assert main(args) == 2
        assert capsys.readouterr().err.strip() == "error: stopped here"
        (tmp_path / "run" / "config.json").unlink()
    # without the field wind (the small preset's own uniform wind): no such line
    if command != "demo":
        asked.clear()
        assert main(args[:-2]) == 2
        assert capsys.readouterr().err.strip() == "error: stopped here" and not asked


def test_the_surrogate_line_gives_a_short_solver_time_in_its_digits():
    # (a small library's 0.17 s per direction printed "vs solver 0 s")
    from gatetrace.commands.wind import _seconds

    assert [_seconds(v) for v in (0.1749, 3.21, 9.4, 9.6, 21.7, None)] == [
        "0.17 s", "3.2 s", "9.4 s", "10 s", "22 s", "an unknown time"
    ]  # fmt: skip


def test_the_run_command_names_every_stage_in_its_summary():
    # (its line in `gatetrace --help`, the first of its help, left out the explain stage)
    from gatetrace.cli import _command
    from gatetrace.pipeline import STAGES

    line = _command().commands["run"].help.splitlines()[0]
    words = {"train": "Train", "rollout": "rollouts", "analyze": "analysis", "explain": "explain",
             "report": "report"}  # fmt: skip
    at = [line.find(words[s]) for s in STAGES]
    assert -1 not in at and at == sorted(at), line


def test_run_refuses_a_training_run_folder_as_its_folder(tmp_path, capsys):
    # `gatetrace run --out RUN_DIR` wrote pipeline.json, train/, traces/, analysis/, explain/
    # and report/ in beside the run's own files
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    assert main(["run", "--out", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "holds a training run (its config.json)" in err
    assert sorted(p.name for p in run.iterdir()) == ["config.json"]


def test_train_refuses_a_pipeline_folder_as_its_run_folder(tmp_path, capsys, monkeypatch):
    # `gatetrace train --out runs/quick` wrote the run's config.json, logs and model in beside
    # the pipeline's products (and `gatetrace run` then refuses the folder as a training run)
    import gatetrace.train.run

    started = []
    monkeypatch.setattr(gatetrace.train.run, "start_run", lambda *a, **k: started.append(a))
    folder = tmp_path / "quick"
    (folder / "traces").mkdir(parents=True)
    (folder / "pipeline.json").write_text('{"budget": "quick", "seed": 0}')
    assert main(["train", "--out", str(folder), "--env-preset", "small"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {folder} is a pipeline folder (its pipeline.json)")
    assert not started and sorted(p.name for p in folder.iterdir()) == ["pipeline.json", "traces"]


def test_wind_build_counts_the_directions_solved(tmp_path, monkeypatch, capsys):
    # the directions run even-first, and each line gave the index of the one just solved as
    # "direction 11/12": at half-time of the build, followed by "direction 2/12"
    from types import SimpleNamespace

    import gatetrace.wind.library

    def build(city, cfg, directions, out, *, on_direction, progress, say, city_options):
        for d in [*range(0, directions, 2), *range(1, directions, 2)]:
            progress(5, 10, 0.5)
            progress(10, 10, 0.01)
            st = {"steps": 10, "converged": True, "residual": 0.01, "wall_s": 1.0, "mlups": 9.0}
            on_direction(d, 360.0 * d / directions, st)
        return SimpleNamespace(num_directions=directions, dx=10.0, meta={"total_wall_s": 4.0})

    monkeypatch.setattr(gatetrace.wind.library, "build_library", build)
    out = tmp_path / "lib.npz"
    assert main(["wind", "build", "--city", "small", "--directions", "4", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if "directions:" in x]  # (on stderr)
    assert [x.split(",")[0] for x in lines] == [
        "1/4 directions: 0° (direction 1)", "2/4 directions: 180° (direction 3)",
        "3/4 directions: 90° (direction 2)", "4/4 directions: 270° (direction 4)",
    ]  # fmt: skip
    # the bar's last frame, which a log keeps, is full (it read "all directions solved  step 0/10")
    assert "all directions solved" in err and "step 10/10" in err.split("all directions solved")[1]
    # one direction is one (it read "1 directions")
    assert main(["wind", "build", "--city", "small", "--directions", "1", "--out", str(out)]) == 0
    assert "wrote wind library for small: 1 direction, dx=" in capsys.readouterr().out


def test_a_trace_file_given_twice_is_named_so(tmp_path, capsys, monkeypatch):
    # it was "two trace files have the name 't' (t.parquet and ./t.parquet)", as if two files
    from pathlib import Path

    from gatetrace.trace.schema import write_traces
    from gatetrace.trace.synthetic import synthetic_traces

    monkeypatch.chdir(tmp_path)
    write_traces(tmp_path / "t.parquet", synthetic_traces(2, [30, 20], seed=1))
    for args in (["analyze", "t.parquet", "./t.parquet", "-o", "an"],
                 ["report", "t.parquet", str(tmp_path / "t.parquet"), "-o", "rep"]):  # fmt: skip
        assert main(args) == 2
        said = f"error: {Path(args[2])} is given twice; give each trace file once"
        _one_error_line(capsys, said)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.parquet"]


def test_version_is_printed_and_exits_zero(capsys) -> None:
    from gatetrace import __version__

    assert main(["--version"]) == 0
    assert capsys.readouterr().out == f"gatetrace {__version__}\n"
    assert main(["--version", "city", "info"]) == 0  # (eager: before any command runs)
    assert capsys.readouterr().out == f"gatetrace {__version__}\n"


def test_flying_commands_refuse_a_model_of_another_env_than_its_config_json(tmp_path, capsys):
    # a model copied into another run's folder (or its config.json edited) was flown in the
    # config.json's env; refused with one line naming both files, before anything is written
    import json

    import torch

    from gatetrace.policy import GroupGatedPolicy, policy_preset
    from gatetrace.train.checkpoint import save_model
    from gatetrace.train.envs import env_section

    torch.manual_seed(0)
    run = tmp_path / "run"
    run.mkdir()
    policy = GroupGatedPolicy(policy_preset("cpu"))
    save_model(run / "model.safetensors", policy, {"run": {"env": env_section("small")}})
    config = {"env": env_section("small", sensor_range_m=20.0)}
    (run / "config.json").write_text(json.dumps(config))
    out = tmp_path / "out"
    for args in (
        ["rollout", str(run), "-o", f"{out}.parquet"],
        ["evaluate", str(run), "--episodes", "1", "--json", f"{out}.json"],
        ["evaluate", str(run), "--preferences", "2", "--json", f"{out}.json"],
        ["monitor", str(run), "--out", str(out), "--fault", "wind:stuck@30"],
    ):
        assert main(args) == 2, args
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err, err
        assert f"{run / 'model.safetensors'} was trained in another env than" in err
        assert f"{run / 'config.json'} names" in err
        assert "env.sensor_range_m (50.0 in the model file, 20.0 in config.json)" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    assert sorted(p.name for p in run.iterdir()) == ["config.json", "model.safetensors"]


def test_every_option_of_every_command_is_named_in_the_docs():
    """`analyze --cost` was in no page of the docs: an option only --help names is one a
    reader of the docs does not know of. Each command's options
    (their first long name; ``--no-x`` of a pair goes with ``--x``) are named in docs/*.md or
    the README."""
    import re
    from pathlib import Path

    from gatetrace.cli import _command

    root = Path(__file__).resolve().parents[1]
    named = set()
    for page in [*sorted((root / "docs").glob("*.md")), root / "README.md"]:
        named |= set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", page.read_text("utf-8")))

    def leaves(cmd, path):
        subs = getattr(cmd, "commands", None)
        if subs is None:
            yield path, cmd
        for name, sub in (subs or {}).items():
            yield from leaves(sub, f"{path} {name}")

    missing = [
        f"{path} {long[0]}"
        for path, cmd in leaves(_command(), "gatetrace")
        for p in cmd.params
        if p.param_type_name == "option" and p.name != "help"
        for long in [[o for o in p.opts if o.startswith("--")]]
        if long and long[0] not in named
    ]
    assert not missing, f"options that no page of the docs names: {missing}"


def test_every_option_the_docs_give_a_command_is_one_it_has():
    """The other way round: each ``gatetrace CMD … --opt`` that the docs show (in code blocks,
    continued lines joined, and in the prose's `…` spans) names an option of CMD, so no page
    shows a command that the parser refuses."""
    import re
    from pathlib import Path

    from gatetrace.cli import _command

    root = Path(__file__).resolve().parents[1]
    top = _command()
    shown, bad = 0, []
    for page in [*sorted((root / "docs").glob("*.md")), root / "README.md"]:
        text = page.read_text("utf-8")
        lines = [
            line
            for block in re.findall(r"```(?:bash|sh)?\n(.*?)```", text, re.S)
            for line in block.replace("\\\n", " ").splitlines()
        ]
        lines += re.findall(
            r"`([^`\n]*gatetrace [^`\n]*)`", re.sub(r"```.*?```", "", text, flags=re.S)
        )
        for line in lines:
            for m in re.finditer(r"(?<![\w./-])gatetrace .*", line.split(" #")[0]):
                words = re.split(r"\s(?:\||;|&&|>|2>)\s|\)$", m.group(0))[0].split()[1:]
                cmd, path = top, ["gatetrace"]
                while words and getattr(cmd, "commands", None) and words[0] in cmd.commands:
                    cmd = cmd.commands[words[0]]
                    path.append(words.pop(0))
                if len(path) == 1:
                    continue
                shown += 1
                has = {o for p in cmd.params for o in p.opts + p.secondary_opts} | {"--help"}
                bad += [
                    f"{page.name}: {' '.join(path)} {w}"
                    for w in (w.split("=")[0] for w in words)
                    if re.fullmatch(r"--?[a-zA-Z][a-z0-9-]*", w) and w not in has
                ]
    assert shown > 100, shown  # (the commands were found)
    assert not bad, f"options that the docs give a command that has none of that name: {bad}"


def test_two_demos_into_one_folder_at_once_leave_a_picture_and_summary_of_one(
    tmp_path, monkeypatch
):
    # the picture and the summary were written one after the other, each atomically: two demos
    # at once left the picture of one beside the summary of the other
    import json
    import threading
    from pathlib import Path

    import gatetrace.city.plot as plot

    out = tmp_path / "d"
    first = threading.current_thread()
    drawn, first_drawn, second_done = {}, threading.Event(), threading.Event()
    draw = plot.save_city_picture

    def slow_draw(grid, picture, *a, **k):  # (the first demo pauses between its two writes)
        if threading.current_thread() is not first:  # (the second draws after the first)
            first_drawn.wait(10)
        written = draw(grid, picture, *a, **k)
        drawn[threading.current_thread() is first] = Path(picture).read_bytes()
        if threading.current_thread() is first:
            first_drawn.set()
            second_done.wait(0.5)
        return written

    monkeypatch.setattr(plot, "save_city_picture", slow_draw)
    args = ["demo", "--config", "small", "--episodes", "1", "--out", str(out), "--no-progress"]
    codes = []

    def second():
        try:
            codes.append(main([*args, "--seed", "5"]))
        finally:
            second_done.set()

    t = threading.Thread(target=second)
    t.start()
    try:
        assert main([*args, "--seed", "0"]) == 0
    finally:
        t.join(30)
    assert codes == [0] and drawn[True] != drawn[False]
    seed = json.loads((out / "summary.json").read_text())["episodes"][0]["seed"]
    assert (out / "demo.png").read_bytes() == drawn[seed == 0]
    assert sorted(p.name for p in out.iterdir()) == ["demo.png", "summary.json"]


def test_a_site_the_env_refuses_is_refused_before_the_line_that_its_library_is_solved(
    tmp_path, geojson_site, monkeypatch, capsys
):
    # `train` said "solving the flow for 24 directions first, which takes minutes" and then,
    # at once, that the start point is inside a building
    import gatetrace.wind.field

    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(gatetrace.wind.field, "library_to_build", lambda city, options: 24)
    site = geojson_site([(0, 0, 40, 40, 100), (874.4, 874.4, 914.4, 914.4, 100)])
    env = ["--env-set", f"city={site}", "--env-set", "geojson_crs=local"]
    assert main(["train", "--out", str(tmp_path / "run"), *env, "--env-set", "resolution_m=8"]) == 2
    err = capsys.readouterr().err
    assert "inside a building" in err and "solving the flow" not in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("slow", [False, True], ids=["", "slow-thread-start"])
@pytest.mark.parametrize("stop", ["ctrl-c", "sigterm"])
def test_a_stop_raised_inside_a_finalizer_still_stops_the_command(
    tmp_path, monkeypatch, stop, slow
):
    """A Ctrl-C (or SIGTERM) whose exception comes up inside a finalizer, as the garbage
    collector runs weakref callbacks in the middle of a report, was printed as "Exception
    ignored" and the command went on: it wrote its results and exited 0 (seen once in four
    Ctrl-Cs of `gatetrace report`). It now stops the command as any other stop does. With
    ``slow`` the hook's thread start returns 50 ms late, as on a loaded machine: the stop sent
    again 1 ms after the start landed inside the hook, and was dropped there (seen once in a
    full test run beside other work)."""
    import threading

    import gatetrace.analysis as analysis
    from gatetrace._stop import Terminated
    from gatetrace.trace import write_traces
    from gatetrace.trace.synthetic import synthetic_traces

    trace = write_traces(tmp_path / "t.parquet", synthetic_traces(2, [40, 30], seed=0))
    out = tmp_path / "an"
    real = analysis.analyze_traces
    hook = sys.unraisablehook

    class DroppedWithAStop:
        def __del__(self):
            raise KeyboardInterrupt if stop == "ctrl-c" else Terminated

    def analyze(tr, cfg):
        DroppedWithAStop()  # (its exception is unraisable: Python prints it and goes on)
        # the stop, sent again from a timer thread 1 ms later, lands in this wait; on a loaded
        # machine the thread may take longer than the 0.2 s this waited once (the test failed
        # now and then beside other work), so the wait ends at the stop, or after 20 s
        for _ in range(2000):
            time.sleep(0.01)
        return real(tr, cfg)

    monkeypatch.setattr(analysis, "analyze_traces", analyze)
    if slow:
        start = threading.Thread.start

        def late_start(self):
            start(self)
            time.sleep(0.05)

        monkeypatch.setattr(threading.Thread, "start", late_start)
    # (SIGINT as Python sets it: a shell's background job, as a CI run may be, starts with it
    # ignored, and a simulated one is then dropped as the real one would be)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        code = main(["analyze", str(trace), "--out", str(out)])
    finally:
        signal.signal(signal.SIGINT, before)
    assert code == (130 if stop == "ctrl-c" else 143)
    assert not out.exists()
    assert sys.unraisablehook is hook  # (put back: a caller's own hook is its own again)


def test_an_unraisable_error_that_is_no_stop_goes_to_the_callers_hook(tmp_path, monkeypatch):
    """Only a stop is delivered again; another exception of a finalizer is the caller's (its
    `sys.unraisablehook`) and the command finishes."""
    import gatetrace.analysis as analysis
    from gatetrace.trace import write_traces
    from gatetrace.trace.synthetic import synthetic_traces

    trace = write_traces(tmp_path / "t.parquet", synthetic_traces(2, [40, 30], seed=0))
    seen: list[type] = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: seen.append(u.exc_type))
    real = analysis.analyze_traces

    class DroppedWithAnError:
        def __del__(self):
            raise ValueError("a finalizer's own error")

    def analyze(tr, cfg):
        DroppedWithAnError()
        return real(tr, cfg)

    monkeypatch.setattr(analysis, "analyze_traces", analyze)
    assert main(["analyze", str(trace), "--out", str(tmp_path / "an")]) == 0
    assert seen == [ValueError]
    assert (tmp_path / "an" / "analysis.json").is_file()


def test_a_numba_thread_count_numba_cannot_take_is_one_error(capsys, monkeypatch):
    """``NUMBA_NUM_THREADS=0`` (docs/wind.md builds with ``NUMBA_NUM_THREADS=2``) was a
    ``ValueError`` traceback from the numba import of `wind build`, and a word a warning after
    which numba took every core."""
    for value in ("0", "-1", "two"):
        monkeypatch.setenv("NUMBA_NUM_THREADS", value)
        assert main(["wind", "build", "--city", "small", "--directions", "0"]) == 2
        err = capsys.readouterr().err
        assert (
            f"NUMBA_NUM_THREADS must be a whole number >= 1 (numba's thread count), got {value!r}"
            in err
        )
        assert len(err.strip().splitlines()) == 1
