"""The scripts and benchmarks that reproduce figures the docs quote: a fast run of each on tiny
inputs (its table's columns, its figures on a case known by hand) and its refusal of bad
arguments. Correctness only, never timing."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from gatetrace.groups import GroupSpec, ObservationGroup
from gatetrace.trace.schema import write_traces
from gatetrace.trace.synthetic import synthetic_traces

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


def load(path: str) -> ModuleType:
    """The script at ``path`` (from the repository's root) as a module, its ``main`` not run."""
    spec = importlib.util.spec_from_file_location(Path(path).stem, ROOT / path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def table(out: str) -> list[list[str]]:
    """The cells of every Markdown table row printed (header and separator left out)."""
    rows = [line for line in out.splitlines() if line.startswith("|") and "---" not in line]
    return [[c.strip() for c in line.strip("|").split("|")] for line in rows]


def refused(mod: ModuleType, argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """``mod.main(argv)`` exits 2 with one argparse error; its stderr."""
    with pytest.raises(SystemExit) as exc:
        mod.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and "Traceback" not in err
    return err


# --- scripts/explain_baseline_distance.py -------------------------------------------------------


@pytest.fixture(scope="module")
def distance() -> ModuleType:
    return load("scripts/explain_baseline_distance.py")


def test_baseline_distance_on_a_case_known_by_hand(distance, tmp_path, capsys) -> None:
    two = GroupSpec((ObservationGroup("a", 0, 1), ObservationGroup("b", 1, 3)))
    tr = synthetic_traces(2, 4, groups=two, lags={})
    # a: 0, 1, 0, 1, … (mean 0.5: 0.5 from the data, spacing 1); b: constant (mean on the data)
    tr.obs[:, 0] = np.arange(8) % 2
    tr.obs[:, 1:] = 2.0
    path = write_traces(tmp_path / "t.parquet", tr)
    distance.main([str(path)])
    rows = table(capsys.readouterr().out)
    assert rows[0] == list(distance.COLUMNS)
    a, b = rows[1], rows[2]
    assert a[:5] == ["a", "1", "0.5", "1", "0.5"]
    # masked by the mean, a row is 0.5 from the nearest observation (itself with a at 0 or 1),
    # where two distinct observations are 1 apart; by zero, a row is another row (a at 0)
    assert a[5:7] == ["0.5", "0.5"] and a[7:] == ["0", "0"]
    assert b[:5] == ["b", "2", "0", "0", "—"]
    assert b[5] == "0" and b[7:] == ["2.83", "2.83"]  # (zero: b (2, 2) → (0, 0), √8 away)


def test_baseline_distance_refuses_bad_arguments(distance, tmp_path, capsys) -> None:
    assert "does not exist" in refused(distance, [str(tmp_path / "none.parquet")], capsys)
    path = write_traces(tmp_path / "t.parquet", synthetic_traces(1, 5))
    assert "--rows" in refused(distance, [str(path), "--rows", "0"], capsys)


def test_baseline_distance_draws_its_rows_by_the_seed(distance, tmp_path, capsys) -> None:
    path = write_traces(tmp_path / "t.parquet", synthetic_traces(2, 30))
    outs = []
    for seed in (0, 0, 1):
        distance.main([str(path), "--rows", "7", "--seed", str(seed)])
        outs.append(capsys.readouterr().out)
    assert outs[0] == outs[1] and outs[0] != outs[2]
    assert "60 rows, 2 trajectories, 7 measured" in outs[0]


def test_the_scripts_run_from_the_command_line() -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    for script in ("scripts/explain_baseline_distance.py",):
        r = subprocess.run(
            [sys.executable, str(ROOT / script), "--help"],
            capture_output=True, text=True, env=env, timeout=120,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        assert r.stdout.startswith("usage:")
