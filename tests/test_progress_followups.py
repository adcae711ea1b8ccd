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


# --- report's progress ---------------------------------------------------------------------------


def _trace_files(folder: Path, groups: tuple[str, ...] = ("wind",)) -> list[Path]:
    """Two small trace files (``b`` and ``a``) of the observation groups ``groups`` (one group:
    no alignment figures, a report in a second)."""
    from gatetrace.groups import GroupSpec
    from gatetrace.trace import write_traces
    from gatetrace.trace.synthetic import synthetic_traces

    sizes = {"wind": 3, "distance": 1}
    spec = GroupSpec.from_sizes(groups, tuple(sizes[g] for g in groups))
    folder.mkdir(parents=True, exist_ok=True)
    return [
        write_traces(folder / f"{name}.parquet", synthetic_traces(2, 30, seed=i, groups=spec))
        for i, name in enumerate(("b", "a"))
    ]


@pytest.mark.usefixtures("blank_alignment_figures")
def test_a_report_tells_its_progress_of_each_step(tmp_path) -> None:
    # (a report took 9 s a variant without a word)
    from gatetrace.report import write_trace_report

    calls: list[tuple[int, int, str]] = []
    files = _trace_files(tmp_path / "t", ("wind", "distance"))
    write_trace_report(files, tmp_path / "rep", progress=lambda *a: calls.append(a))
    figures = [c for c in calls if ": alignment of " in c[2]]
    assert [c for c in calls if c not in figures] == [
        (0, 4, "reading a"), (0, 4, "analysing a"), (1, 4, "reading b"), (1, 4, "analysing b"),
        (2, 4, "figures of a"), (3, 4, "figures of b"), (4, 4, "done"),
    ]  # fmt: skip
    # each alignment figure named within its variant's step
    drawn = sorted(p.name for p in (tmp_path / "rep" / "figures").glob("fig_align_*.png"))
    assert len(figures) == len(drawn) > 0 and {c[:2] for c in figures} == {(2, 4), (3, 4)}
    assert figures[0][2] == "figures of a: alignment of wind (raw)"
    assert figures[-1][2].startswith("figures of b: alignment of ")


def test_report_shows_progress_on_a_terminal_and_writes_the_same_report(
    tmp_path, capsys, monkeypatch
) -> None:
    traces = [str(p) for p in _trace_files(tmp_path / "t")[1:]]  # (one: a report in a second)
    monkeypatch.setenv("TTY_COMPATIBLE", "1")  # (stderr taken for a terminal)
    for name, flags in (("bar", []), ("off", ["--no-progress"])):
        assert main(["report", *traces, "-o", str(tmp_path / name), *flags]) == 0
        said = capsys.readouterr()
        assert said.out == f"wrote {tmp_path / name}/report.html and {tmp_path / name}/report.md\n"
        shown = "report" in said.err and "2/2 steps" in said.err and "done" in said.err
        assert shown == (name == "bar") and (said.err == "") == (name == "off"), said.err
    # the display changes nothing in what is written
    for name in ("report.html", "report.md"):
        assert (tmp_path / "bar" / name).read_bytes() == (tmp_path / "off" / name).read_bytes()
    figures = [sorted(p.name for p in (tmp_path / d / "figures").iterdir()) for d in ("bar", "off")]
    assert figures[0] == figures[1] and figures[0]
    for name in figures[0]:
        bar, off = ((tmp_path / d / "figures" / name).read_bytes() for d in ("bar", "off"))
        assert bar == off, name


def test_the_step_bar_is_drawn_on_a_terminal_only(monkeypatch, capsys) -> None:
    # (a log or a pipe got the bar's last frame between the lines of the command)
    from gatetrace._progress import step_bar

    monkeypatch.setenv("TTY_COMPATIBLE", "0")
    monkeypatch.setenv("TTY_INTERACTIVE", "0")
    with step_bar(True, "report") as shown:
        assert shown is None
    monkeypatch.setenv("TTY_COMPATIBLE", "1")
    with step_bar(False, "report") as shown:
        assert shown is None
    with step_bar(True, "report") as shown:
        assert shown is not None
        assert capsys.readouterr().err == ""  # (started at the first step only)
        shown(1, 2, "figures of a")
    assert "1/2 steps" in capsys.readouterr().err


# --- a plain file in the way of a folder swap -------------------------------------------------


def _listing(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*"))


@pytest.mark.parametrize("kind", ["file", "link"])
def test_a_file_where_a_swap_moves_the_earlier_folder_aside_is_one_error_naming_it(
    tmp_path, kind
) -> None:
    # (the rename of the earlier folder onto it failed with a bare OSError "Not a directory",
    # after the work; no swap puts anything but a folder there, so it is not removed)
    from gatetrace._io import swap_in_folder
    from gatetrace.errors import GatetraceError

    out = tmp_path / "report"
    out.mkdir()
    (out / "earlier").write_text("0")
    old = tmp_path / ".report.old"
    if kind == "file":
        old.write_text("mine")
    else:
        (tmp_path / "elsewhere").mkdir()
        old.symlink_to(tmp_path / "elsewhere")
    before = _listing(tmp_path)
    filled = []
    what = "a file" if kind == "file" else "a link"
    with pytest.raises(GatetraceError) as err:
        swap_in_folder(out, filled.append)
    assert str(err.value) == (
        f"cannot write into {out}: {old}, where the folder it replaces is moved aside, is "
        f"{what}, not a folder; remove it or name another folder"
    )
    assert filled == [] and _listing(tmp_path) == before  # (refused before the work)


def test_a_file_put_where_the_earlier_folder_goes_during_the_work_is_refused_at_the_swap(
    tmp_path,
) -> None:
    from gatetrace._io import swap_in_folder
    from gatetrace.errors import GatetraceError

    out = tmp_path / "report"
    out.mkdir()
    (out / "earlier").write_text("0")
    old = tmp_path / ".report.old"

    def fill(tmp: Path) -> None:
        (tmp / "new").write_text("1")
        old.write_text("mine")  # (another program's, meanwhile)

    with pytest.raises(GatetraceError, match=r"\.report\.old, where the folder it replaces"):
        swap_in_folder(out, fill)
    assert _listing(tmp_path) == [".report.old", "report", "report/earlier"]
    assert old.read_text() == "mine"


def test_report_into_a_folder_with_a_file_in_the_swaps_way_exits_with_one_line(
    tmp_path, capsys
) -> None:
    (trace,) = _trace_files(tmp_path / "t")[1:]
    rep = tmp_path / "rep"
    rep.mkdir()
    (rep / "report.html").write_text("<title>gatetrace report: earlier</title>")
    (tmp_path / ".rep.old").write_text("mine")
    before = _listing(tmp_path)
    assert main(["report", str(trace), "-o", str(rep), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: cannot write into {rep}: {tmp_path / '.rep.old'}, where ")
    assert err.count("\n") == 1 and _listing(tmp_path) == before


# --- two reports of one folder at once --------------------------------------------------------


def test_a_report_reads_the_analysis_it_checked_while_another_report_writes_the_folder(
    tmp_path, monkeypatch
) -> None:
    # the report checked (and made) a variant's analysis and then read it without the folder's
    # lock: another report of the folder writing its own between (of a trace file replaced
    # meanwhile, or of other settings) had it read that one, the tables of another trace
    # beside this trace's Table 1 and figures
    import shutil
    import threading

    import gatetrace.analysis.protocol as P
    import gatetrace.report.report as report
    from gatetrace.trace.schema import read_traces_sha256

    b, a = _trace_files(tmp_path / "t")
    run = tmp_path / "run"
    (run / "traces").mkdir(parents=True)
    shutil.copy(a, run / "traces" / "a.parquet")
    alone = tmp_path / "alone" / "run"  # (of the same name: the report's title)
    shutil.copytree(run, alone)
    report.write_report(alone)  # (the report of the folder, with no other writer)
    other, other_sha = read_traces_sha256(b)  # (the other report's trace, of another seed)
    others = P.analyze_traces(other)
    load, write = P.load_results, P.write_results
    writers: list[threading.Thread] = []

    def raced(out_dir, traces=None):  # another report writes the folder just before the read
        if not writers:
            adir = Path(out_dir)
            writers.append(threading.Thread(
                target=lambda: write(others, adir, trace_sha256=other_sha)
            ))  # fmt: skip
            writers[0].start()
            writers[0].join(0.5)  # (done at once, where nothing holds the folder's lock)
        return load(out_dir, traces)

    monkeypatch.setattr(P, "load_results", raced)
    # (and the report module's own name for it, where it read the analysis folder itself)
    monkeypatch.setattr(report, "load_results", raced, raising=False)
    try:
        report.write_report(run)
    finally:
        for t in writers:
            t.join(30)
    assert writers and not writers[0].is_alive()
    for name in ("report.md", "report.html"):
        got = (run / "report" / name).read_text(encoding="utf-8")
        assert got == (alone / "report" / name).read_text(encoding="utf-8"), name


def test_a_current_analysis_in_a_folder_this_process_cannot_write_is_read_without_its_lock(
    tmp_path, monkeypatch
) -> None:
    # (the lock's file cannot be made there: a report of a read-only run folder with its
    # analyses made, written elsewhere with --out, read them, and still does)
    import gatetrace.analysis.protocol as P
    from gatetrace.trace.schema import read_traces_sha256

    (trace,) = _trace_files(tmp_path / "t")[1:]
    tr, sha = read_traces_sha256(trace)
    adir = tmp_path / "analysis" / "a"
    P.write_results(P.analyze_traces(tr), adir, trace_sha256=sha)

    def no_lock(target):
        raise PermissionError(13, "Permission denied", str(target))

    monkeypatch.setattr(P, "output_lock", no_lock)
    monkeypatch.setattr(P.os, "access", lambda path, mode: Path(path) != adir)
    data, arrays = P.current_results(adir, tr, sha)
    assert data["meta"]["trace_sha256"] == sha and arrays
