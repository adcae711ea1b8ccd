"""Follow-ups of the progress and stop-line audit: ``report``'s progress, the stop line of a
command stopped while it builds its site's wind library, a plain file in the way of a folder
swap, two reports of one folder at once, and the wind command's import of a private name."""

from __future__ import annotations

import ast
import os
import signal
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import gatetrace
from gatetrace.cli import main

STOPS = {"ctrl-c": (130, "interrupted"), "sigterm": (143, "terminated")}


def _stop(how: str) -> None:
    """Stop this process as the user would: Ctrl-C (SIGINT) or a scheduler's SIGTERM."""
    if how == "ctrl-c":
        raise KeyboardInterrupt
    os.kill(os.getpid(), signal.SIGTERM)  # (gatetrace.cli.main turns it into its exit)
    raise AssertionError("SIGTERM did not stop the command")


# --- a command stopped while it builds its site's wind library --------------------------------

#: the small city with the field wind of a library of two directions (none cached yet: each
#: test has its own cache folder)
FIELD = ["--env-preset", "small", "--env-set", "wind=field",
         "--env-set", 'wind_options={"directions": 2, "resolution": 15}']  # fmt: skip


def _stop_at_second_direction(monkeypatch, how: str) -> list[float]:
    """The solver of the library build: the first direction "solved" at once (a field of the
    lattice's shape), the second one stopped as it starts."""
    import gatetrace.wind.library as library

    calls: list[float] = []

    def solve(lat, angle, **_kw):
        calls.append(angle)
        if len(calls) == 2:
            _stop(how)
        zeros = np.zeros((3, 2, 2, 2), np.float32)  # (no library is assembled of it)
        return SimpleNamespace(mean=zeros, rms=zeros, steps=1, converged=True, residual=0.0,
                               windows=1, wall_s=0.0, mlups=0.0)  # fmt: skip

    monkeypatch.setattr(library, "solve_direction", solve)
    return calls


@pytest.mark.parametrize("how", sorted(STOPS))
def test_a_training_stopped_building_its_wind_library_says_its_directions_are_kept(
    tmp_path, capsys, monkeypatch, how
) -> None:
    # (it said only "interrupted", or only how to resume the run, while the finished
    # directions of the library were kept and the next build resumes them)
    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path / "cache"))
    calls = _stop_at_second_direction(monkeypatch, how)
    run = tmp_path / "run"
    code, word = STOPS[how]
    args = ["train", "--out", str(run), *FIELD, "--total-steps", "4096", "--no-progress"]
    assert main(args) == code
    assert len(calls) == 2
    err = capsys.readouterr().err.strip().splitlines()
    parts = next((tmp_path / "cache").rglob("*.npz.parts"))
    kept = (
        f"{word}: the wind library's parts (1 of 2 directions solved) are kept in {parts}, "
        "which the next build of it resumes; "
    )
    assert not (run / "config.json").exists()  # (the env is made first: the same command)
    assert err[-1] == kept + "run the same command again to resume it", err
    assert [e for e in err if e.startswith(word)] == [err[-1]]  # (one line of it)


def test_a_rollout_stopped_building_its_wind_library_says_how_to_resume(
    tmp_path, capsys, monkeypatch
) -> None:
    from gatetrace.policy import GroupGatedPolicy, policy_preset
    from gatetrace.train.checkpoint import save_model

    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path / "cache"))
    model = tmp_path / "model.safetensors"
    save_model(model, GroupGatedPolicy(policy_preset("cpu")))
    _stop_at_second_direction(monkeypatch, "ctrl-c")
    out = tmp_path / "t.parquet"
    env = ["--env", "small"]
    import gatetrace.env.urban_drone as urban_drone

    real = urban_drone.make_config

    def field(preset, overrides):  # the small preset with the field wind of FIELD
        return real(preset, overrides).replace(
            wind="field", wind_options={"directions": 2, "resolution": 15}
        )

    monkeypatch.setattr(urban_drone, "make_config", field)
    assert main(["rollout", str(model), "--out", str(out), *env, "--no-progress"]) == 130
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("interrupted: the wind library's parts (1 of 2 directions solved)")
    assert last.endswith("which the next build of it resumes; run the same command again to "
                         "resume it")  # fmt: skip
    assert not out.exists()


def test_a_stop_before_the_library_build_saved_anything_says_nothing_of_it(
    tmp_path, capsys, monkeypatch
) -> None:
    import gatetrace.wind.library as library

    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path / "cache"))

    def solve(*_args, **_kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(library, "solve_direction", solve)
    run = tmp_path / "run"
    args = ["train", "--out", str(run), *FIELD, "--total-steps", "4096", "--no-progress"]
    assert main(args) == 130
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "wind library" not in last and last.startswith("interrupted")


def test_the_library_note_comes_before_the_commands_own_note(monkeypatch) -> None:
    # (a run with its config.json is continued with --resume, and the library's parts with it)
    from gatetrace import _stop

    monkeypatch.setattr(_stop, "_note", [])
    monkeypatch.setattr(_stop, "_library", [])
    _stop.note_of_library(lambda: "the parts are kept")
    with pytest.raises(KeyboardInterrupt), _stop.resume_note(lambda: "continue the run"):
        raise KeyboardInterrupt
    assert _stop.take_note() == "the parts are kept; continue the run"
    assert _stop.take_note() is None  # (cleared, both)
    _stop.note_of_library(lambda: None)  # (nothing of the library kept: the command's alone)
    with pytest.raises(KeyboardInterrupt), _stop.resume_note(lambda: "continue the run"):
        raise KeyboardInterrupt
    assert _stop.take_note() == "continue the run"


# --- the wind command's imports ------------------------------------------------------------------


def test_the_wind_commands_read_a_library_meta_by_its_public_name() -> None:
    # (commands/wind.py imported the library module's private _read_meta)
    import gatetrace.wind.library as library

    source = Path(gatetrace.__file__).parent / "commands" / "wind.py"
    private = [
        alias.name
        for node in ast.walk(ast.parse(source.read_text(encoding="utf-8")))
        if isinstance(node, ast.ImportFrom) and node.module == "gatetrace.wind.library"
        for alias in node.names
        if alias.name.startswith("_")
    ]
    assert "_read_meta" not in private and not hasattr(library, "_read_meta")
    assert "read_library_meta" in library.__all__


def test_the_library_meta_is_read_by_its_public_name(tmp_path) -> None:
    from gatetrace.errors import GatetraceError
    from gatetrace.wind.library import read_library_meta

    path = tmp_path / "lib.npz"
    np.savez(path, meta=np.array('{"key": "k", "city_digest": "d"}'))
    assert read_library_meta(path) == {"key": "k", "city_digest": "d"}
    (tmp_path / "other.npz").write_bytes(b"not a zip")
    with pytest.raises(GatetraceError, match="is not a readable wind field library"):
        read_library_meta(tmp_path / "other.npz")
