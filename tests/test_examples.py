"""The examples stay runnable (tiny settings; their figures are in the docs)."""

from __future__ import annotations

import hashlib
import importlib.util
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.usefixtures("blank_alignment_figures")
def test_own_env_example_trains_records_and_reports(tmp_path, capsys, monkeypatch) -> None:
    own = _load("own_env")
    out = tmp_path / "own"
    args = ["--out", str(out), "--steps", "4096", "--trajectories", "3"]
    assert own.main(args) == 0
    made = ("train/reach/model.safetensors", "train/reach/metrics.csv", "traces/reach.parquet",
            "analysis/reach/analysis.json", "report/report.md")  # fmt: skip
    for f in made:
        assert (out / f).is_file(), f
    md = (out / "report" / "report.md").read_text()
    assert "Figure 3." in md and "## Variant: reach" in md
    said = capsys.readouterr().out
    assert "trained 4,096 env steps" in said and "of 3 trajectories succeed" in said
    model = (out / "train/reach/model.safetensors").read_bytes()
    # the traces name the model they flew (Table 1 showed "–": no model_sha256 was given)
    from gatetrace.trace import read_traces

    sha = hashlib.sha256(model).hexdigest()
    assert read_traces(out / "traces/reach.parquet").meta.model_sha256 == sha
    assert sha[:12] in md
    assert own.main(args) == 0  # a second run keeps the finished training run
    assert "kept the finished training run" in capsys.readouterr().out
    assert (out / "train/reach/model.safetensors").read_bytes() == model
    # other settings for the same folder: refused, the run kept as it was
    assert own.main([*args, "--variant", "constrained"]) == 2
    assert "was trained with other settings" in capsys.readouterr().err
    assert (out / "train/reach/model.safetensors").read_bytes() == model
    # under another name it is a run of its own, beside the first in one report (every variant
    # went to train/reach/ before, so a comparison needed a folder and a report of its own)
    assert own.main([*args, "--variant", "constrained", "--name", "reach_constrained"]) == 0
    for f in ("train/reach_constrained/model.safetensors", "traces/reach_constrained.parquet"):
        assert (out / f).is_file(), f
    md = (out / "report" / "report.md").read_text()
    assert "## Variant: reach\n" in md and "## Variant: reach_constrained\n" in md
    assert (out / "train/reach/model.safetensors").read_bytes() == model
    # the thread count may change (checked before the report, which the second run wrote
    # again for real: this run hands its folder to a stand-in, saving a third report)
    reported = []
    monkeypatch.setattr(own, "write_report", lambda folder: reported.append(folder) or folder)
    assert own.main([*args, "--threads", "2"]) == 0
    assert reported == [out] and "kept the finished training run" in capsys.readouterr().out
    assert (out / "train/reach/model.safetensors").read_bytes() == model
    assert own.main(["--out", str(tmp_path / "x"), "--trajectories", "0"]) == 2  # before training
    assert not (tmp_path / "x").exists()


def test_own_env_example_refuses_a_damaged_run_config_in_one_line(tmp_path, capsys) -> None:
    # (a JSONDecodeError traceback before)
    own = _load("own_env")
    run = tmp_path / "own" / "train" / "reach"
    run.mkdir(parents=True)
    (run / "config.json").write_text("{not json")
    assert own.main(["--out", str(tmp_path / "own"), "--steps", "4096"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "config.json" in err and err.count("\n") == 1
    assert not (run / "model.safetensors").exists()


def test_own_env_example_refuses_an_output_folder_below_a_file_in_one_line(tmp_path, capsys):
    # (a NotADirectoryError traceback from the trainer's mkdir before)
    own = _load("own_env")
    (tmp_path / "file").write_text("x")
    assert own.main(["--out", str(tmp_path / "file" / "own"), "--steps", "4096"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot write into ") and err.count("\n") == 1
    assert f"{tmp_path / 'file'} is a file, not a folder" in err


@pytest.mark.parametrize(
    ("summary", "stop_asked", "says"),
    [
        # the trainer finished its run (model and summary written) but the stop was asked
        # for: the example went on to fly and report instead of stopping as asked
        ({"interrupted": False, "env_steps": 4096, "success_rolling_rate": 1.0,
          "wall_time_s": 1.0}, True, "interrupted after the training finished"),
        # Ctrl-C: the trainer's checkpoint, its summary, no model (the example went on to load
        # the model an interrupted run has not written: 'not found')
        ({"interrupted": True, "env_steps": 2048}, False, "interrupted: run the example again"),
    ],
)  # fmt: skip
def test_own_env_example_stops_when_its_training_was_stopped(
    tmp_path, capsys, monkeypatch, summary, stop_asked, says
) -> None:
    own = _load("own_env")

    def stopped(self):
        self.stop_requested = stop_asked
        return dict(summary)

    monkeypatch.setattr(own.Trainer, "train", stopped)
    out = tmp_path / "own"
    assert own.main(["--out", str(out), "--steps", "4096", "--trajectories", "2"]) == 130
    err = capsys.readouterr().err
    assert err.startswith(says) and err.count("\n") == 1
    assert not (out / "traces").exists() and not (out / "report").exists()


def test_own_env_example_refuses_an_empty_out(tmp_path, capsys, monkeypatch) -> None:
    # (Path("") is the current folder: the run, the traces and the report were written there)
    own = _load("own_env")
    monkeypatch.chdir(tmp_path)
    assert own.main(["--out", "", "--steps", "4096", "--trajectories", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --out is an empty path") and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def test_own_env_example_refuses_a_name_that_is_not_one_folder(tmp_path, capsys) -> None:
    own = _load("own_env")
    for bad in ("", "../x", "a/b", "-x", ".hidden"):
        assert own.main(["--out", str(tmp_path / "own"), f"--name={bad}"]) == 2
        assert "--name" in capsys.readouterr().err
    assert not (tmp_path / "own").exists()


def test_own_env_example_stopped_after_its_training_says_so_in_one_line(
    tmp_path, capsys, monkeypatch
) -> None:
    """Ctrl-C while the traces were recorded (after the training, which stops itself) was a
    KeyboardInterrupt traceback; it is one line saying how to go on, exit status 130."""
    own = _load("own_env")
    summary = {"interrupted": False, "env_steps": 4096, "success_rolling_rate": 1.0,
               "wall_time_s": 1.0}  # fmt: skip

    def trained(self):
        self.stop_requested = False
        return dict(summary)

    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(own.Trainer, "train", trained)
    monkeypatch.setattr(own, "load_policy", ctrl_c)
    out = tmp_path / "own"
    assert own.main(["--out", str(out), "--steps", "4096", "--trajectories", "2"]) == 130
    err = capsys.readouterr().err
    assert err == f"interrupted: run the example again with --out {out} to continue\n"
    assert not (out / "traces").exists() and not (out / "report").exists()
