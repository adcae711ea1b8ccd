"""The benchmarks' argument checks (benchmarks/_args.py): correctness only, never timing."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import _args  # noqa: E402


def test_count_and_counts():
    assert _args.count("3") == 3
    assert _args.counts("1,64,4096") == [1, 64, 4096]
    for bad in ("0", "-2", "x", "1.5"):
        with pytest.raises(argparse.ArgumentTypeError):
            _args.count(bad)
    with pytest.raises(argparse.ArgumentTypeError):
        _args.counts("1,0")


def test_threads_and_seconds():
    assert _args.threads("2") == 2
    for bad in ("0", "1025"):
        with pytest.raises(argparse.ArgumentTypeError):
            _args.threads(bad)
    assert _args.seconds("0.5") == 0.5
    for bad in ("0", "-1", "nan", "inf", "x"):
        with pytest.raises(argparse.ArgumentTypeError):
            _args.seconds(bad)


def test_numba_threads_bounded_by_the_pool():
    import numba

    most = numba.config.NUMBA_NUM_THREADS
    assert _args.numba_threads(str(most)) == most
    with pytest.raises(argparse.ArgumentTypeError, match="numba has"):
        _args.numba_threads(str(most + 1))


def test_names_and_name():
    parse = _args.names(("paper", "cpu"))
    assert parse("cpu,paper,cpu") == ["cpu", "paper"]
    with pytest.raises(argparse.ArgumentTypeError, match=r"'bogus'.*paper, cpu"):
        parse("paper,bogus")
    one = _args.name(("default", "small"))
    assert one("small") == "small"
    for bad in ("default,small", "big"):
        with pytest.raises(argparse.ArgumentTypeError):
            one(bad)


@pytest.mark.parametrize(
    ("script", "argv"),
    [
        ("env_throughput.py", ["--config", "bogus"]),
        ("train_throughput.py", ["--threads", "0"]),
        ("sb3_padding.py", ["--draws", "0"]),
        ("preference_bootstrap.py", ["--sizes", "11x0x5"]),
    ],
)
def test_bad_argument_is_one_error(script, argv):
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    r = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *argv],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert f"{script}: error: argument {argv[0]}" in r.stderr


def test_preference_bootstrap_runs_at_a_tiny_size():
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    r = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "preference_bootstrap.py"),
         "--sizes", "3x5x70,2x4x3", "--repeat", "1"],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    rows = [line for line in r.stdout.splitlines() if line.strip().endswith("bit for bit")]
    assert len(rows) == 2, r.stdout


def test_help_is_the_whole_docstring():
    doc = "First line of a sentence that goes on\nto the second line.\n\nUsage: ``x [--n 3]``\n"
    shown = _args.parser_of(doc).format_help()
    assert all(line in shown for line in doc.splitlines())


BENCHMARKS = sorted(p for p in (ROOT / "benchmarks").glob("*.py") if not p.name.startswith("_"))


@pytest.mark.parametrize("path", BENCHMARKS, ids=lambda p: p.name)
def test_every_benchmark_builds_its_parser_from_its_docstring(path):
    # (the docstring's first line alone was the description: "… against the", "… that")
    assert "parser_of(__doc__)" in path.read_text(encoding="utf-8")


@pytest.mark.parametrize("script", ["trace_io.py", "hypervolume_speed.py", "city_import.py"])
def test_help_names_the_baseline_and_the_usage(script, capsys):
    import importlib.util

    spec = importlib.util.spec_from_file_location(script[:-3], ROOT / "benchmarks" / script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    with pytest.raises(SystemExit) as exc:
        mod.main(["--help"])
    assert exc.value.code == 0
    shown = capsys.readouterr().out
    assert "Usage: ``python benchmarks/" + script in shown
    assert " ".join(mod.__doc__.split("\n\n")[0].split()) in " ".join(shown.split())


@pytest.mark.parametrize("where", ["folder", "below a file"])
def test_train_throughput_refuses_an_unwritable_json_before_any_work(where, tmp_path, capsys):
    # (a folder was a GatetraceError traceback at the end, after minutes of training)
    import importlib.util

    spec = importlib.util.spec_from_file_location("tt", ROOT / "benchmarks/train_throughput.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    (tmp_path / "f").write_text("")
    target = tmp_path if where == "folder" else tmp_path / "f" / "out.json"
    with pytest.raises(SystemExit) as exc:
        mod.main(["--json", str(target), "--presets", "cpu"])
    assert exc.value.code == 2
    assert "error: argument --json: cannot write" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]


@pytest.mark.parametrize(
    ("script", "module", "argv"),
    [
        ("analysis_speed.py", "dtaidistance", ["--trajectories", "1", "--steps", "10"]),
        ("hypervolume_speed.py", "moocore", ["--sizes", "11x2"]),
        ("sb3_padding.py", "sb3_contrib", ["--lengths", "6"]),
        ("sb3_traces.py", "sb3_contrib", ["--presets", "cpu"]),
        ("train_throughput.py", "sb3_contrib", ["--presets", "cpu"]),
    ],
)
def test_a_benchmark_without_its_baseline_is_one_error(script, module, argv, monkeypatch, capsys):
    # (dtaidistance or sb3-contrib missing was an ImportError traceback)
    import importlib.util

    monkeypatch.setitem(sys.modules, module, None)  # (its import raises ImportError)
    spec = importlib.util.spec_from_file_location(script[:-3], ROOT / "benchmarks" / script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    with pytest.raises(SystemExit) as exc:
        mod.main(argv)
    assert exc.value.code == 2
    package = module.replace("_", "-")
    assert f"error: {package}, the baseline, is not installed" in capsys.readouterr().err


def test_the_bench_extra_installs_every_benchmark_baseline():
    import tomllib

    extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    bench = " ".join(extra["optional-dependencies"]["bench"])
    for name in ("dtaidistance", "moocore", "pylbm", "sb3-contrib"):
        assert name in bench
