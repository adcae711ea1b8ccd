"""Two builds of one wind field library, in two real processes: a second ``wind build`` is
refused, a run that needs the missing library waits for the first and uses what it wrote, and a
killed holder leaves no lock behind (the build resumes its finished directions)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import gatetrace
from gatetrace.city import City
from gatetrace.cli import main
from gatetrace.errors import GatetraceError
from gatetrace.wind.solver import SolverConfig
from test_wind_solver import _solved_angles

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="builds are locked by flock")

# the small lattice of tests/test_wind_solver.py, on an empty 160 m square: a direction of
# 30 steps solves in well under a second
SETUP = """
    import signal

    signal.signal(signal.SIGINT, signal.default_int_handler)  # (a background job ignores it)
    from gatetrace.city import City
    from gatetrace.wind.solver import SolverConfig

    SMALL = SolverConfig(resolution=8.0, margin=24.0, sponge=24.0, min_top=96.0,
                         store_height=64.0, u_top=0.05, surround="open")
    city = City(buildings=(), size_m=160.0, name="lock-test")
"""
SMALL = SolverConfig(resolution=8.0, margin=24.0, sponge=24.0, min_top=96.0,
                     store_height=64.0, u_top=0.05, surround="open")  # fmt: skip
city = City(buildings=(), size_m=160.0, name="lock-test")  # (as SETUP makes them in the child)


def _child(script: str, tmp_path: Path) -> subprocess.Popen:
    """A Python process running ``SETUP`` and ``script``, on this gatetrace and the cache of
    ``tmp_path``; it says ``ready`` on stdout once it holds the lock."""
    env = {
        **os.environ,
        "GATETRACE_CACHE": str(tmp_path / "cache"),
        "PYTHONPATH": os.pathsep.join(
            [str(Path(gatetrace.__file__).parents[1]), os.environ.get("PYTHONPATH", "")]
        ),
    }
    code = textwrap.dedent(SETUP) + textwrap.dedent(script)
    child = subprocess.Popen(
        [sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True
    )
    line = child.stdout.readline()  # (blocks until the child holds the lock, or ends)
    assert line.strip() == "ready", f"the child ended first ({child.wait()})"
    return child


def _kill(child: subprocess.Popen) -> None:
    if child.poll() is None:
        child.send_signal(signal.SIGKILL)
    child.wait(timeout=30)
    child.stdout.close()


def test_a_second_wind_build_of_the_same_output_is_refused_naming_it(
    tmp_path, capsys, monkeypatch
) -> None:
    import gatetrace.wind.library as library

    out = tmp_path / "out" / "lib.npz"
    holder = _child(  # another build's lock, held until the process is killed
        f"""
        import time
        from pathlib import Path
        from gatetrace.wind.library import _building

        with _building(Path({str(out)!r}), wait=False):
            print("ready", flush=True)
            time.sleep(600)
        """,
        tmp_path,
    )

    def solve(*_args, **_kw):  # (a broken lock: fail at once, not after a build of minutes)
        raise AssertionError("solved beside the build that holds the lock")

    monkeypatch.setattr(library, "solve_direction", solve)
    try:
        args = ["wind", "build", "--city", "small", "--directions", "2", "--out", str(out)]
        assert main(args) == 2
        err = capsys.readouterr().err
        assert f"the wind field library {out} is being built by another process now" in err
        assert "resumes the directions it finished" in err
        assert main([*args, "--partial"]) == 2  # it would overwrite the build's end
        assert "rerun this command to assemble" in capsys.readouterr().err
        # nothing written, and the holder's parts folder left as it is
        assert sorted(p.name for p in out.parent.iterdir()) == ["lib.npz.parts"]
    finally:
        _kill(holder)
    # killed (kill -9: no cleanup ran), the holder leaves no lock: a build takes it at once
    with library._building(out, wait=False):
        pass


def test_a_run_that_needs_the_library_waits_for_its_build_and_uses_it(
    tmp_path, monkeypatch
) -> None:
    from gatetrace.wind.library import FieldLibrary, library_cache_path, library_key, load_library

    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path / "cache"))
    go = tmp_path / "go"
    builder = _child(  # a build of the cached library that pauses after its first direction
        f"""
        import time
        from pathlib import Path
        from gatetrace.wind.library import build_library

        def pause(d, angle, stats):
            if d == 0:
                print("ready", flush=True)
                while not Path({str(go)!r}).exists():
                    time.sleep(0.02)

        build_library(city, SMALL, 2, max_steps=30, on_direction=pause)
        """,
        tmp_path,
    )
    solved = _solved_angles(monkeypatch)
    said: list[str] = []

    def say(line: str) -> None:  # (the line comes before the wait: then the build goes on)
        said.append(line)
        go.touch()

    try:
        lib = load_library(city, SMALL, 2, say=say)
        assert builder.wait(timeout=60) == 0
    finally:
        _kill(builder)
    target = library_cache_path(library_key(city.digest(), SMALL, 2))
    assert len(said) == 1 and "waiting for another process that is building" in said[0]
    assert str(target) in said[0]
    assert solved == []  # the other process's library, not one solved again here
    np.testing.assert_array_equal(lib.mean, FieldLibrary.load(target).mean)
    assert sorted(p.name for p in target.parent.iterdir()) == [target.name]  # parts removed


@pytest.mark.parametrize("stop", [signal.SIGKILL, signal.SIGINT], ids=["kill-9", "ctrl-c"])
def test_a_build_waiting_for_a_stopped_one_resumes_its_finished_directions(
    tmp_path, monkeypatch, stop
) -> None:
    from gatetrace.wind.library import build_library, library_key

    out = tmp_path / "out" / "lib.npz"
    holder = _child(  # stopped after its first direction, while it holds the lock
        f"""
        import time
        from gatetrace.wind.library import build_library

        def hang(d, angle, stats):
            print("ready", flush=True)
            time.sleep(600)

        build_library(city, SMALL, 2, {str(out)!r}, max_steps=30, on_direction=hang)
        """,
        tmp_path,
    )
    with pytest.raises(GatetraceError, match="being built by another process"):
        build_library(city, SMALL, 2, out, max_steps=30)  # (an explicit build: refused)
    solved = _solved_angles(monkeypatch)
    said: list[str] = []

    def kill(line: str) -> None:
        said.append(line)
        holder.send_signal(stop)
        holder.wait(timeout=60)  # stopped: its finished direction kept, nothing half-written
        left = sorted(p.relative_to(out.parent).as_posix() for p in out.parent.rglob("*"))
        key = library_key(city.digest(), SMALL, 2)
        assert left == ["lib.npz.parts", f"lib.npz.parts/dir000_{key}.npz"]

    t0 = time.monotonic()
    try:
        lib = build_library(city, SMALL, 2, out, max_steps=30, say=kill, wait=True)
    finally:
        _kill(holder)
    assert len(said) == 1 and time.monotonic() - t0 < 60
    assert solved == [180.0]  # the killed build's first direction is resumed, not solved again
    assert lib.num_directions == 2 and sorted(p.name for p in out.parent.iterdir()) == ["lib.npz"]


def test_a_target_that_cannot_be_written_is_refused_before_anything_is_solved(
    tmp_path, monkeypatch
) -> None:
    # a folder at the cached library's path (not a library: built again) was refused by the
    # save, after every direction was solved
    from gatetrace.wind.library import library_cache_path, library_key, load_library

    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path / "cache"))
    target = library_cache_path(library_key(city.digest(), SMALL, 2))
    target.mkdir(parents=True)
    solved = _solved_angles(monkeypatch)
    with pytest.raises(GatetraceError, match=r"cannot write .*: it is a folder, not a file"):
        load_library(city, SMALL, 2)
    assert solved == [] and sorted(p.name for p in target.parent.iterdir()) == [target.name]


def test_a_build_ending_leaves_the_parts_folder_a_next_build_made_after_its_own(tmp_path) -> None:
    # the build removes its parts folder at its end and then lets go of its lock: a build
    # starting between the two makes a new folder and locks it, which the first one removed
    # when empty, so a third build found no lock to wait for
    from gatetrace.wind.library import _building

    out = tmp_path / "lib.npz"
    parts = tmp_path / "lib.npz.parts"
    with _building(out, wait=False):
        parts.rmdir()  # (as a finished build removes its own)
        parts.mkdir()  # (the next build's, made once this one's was gone)
    assert parts.is_dir()
    with _building(out, wait=False):  # (and one that is its own goes, once empty)
        pass
    assert list(tmp_path.iterdir()) == []


def test_wind_show_says_a_missing_library_is_being_built_now(tmp_path, monkeypatch, capsys):
    # (it said a build had stopped midway, and to rerun it: which is refused while it runs)
    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path / "cache"))
    holder = _child(
        """
        import time
        from gatetrace.city import builtin_city
        from gatetrace.wind.library import _building, default_library_path
        from gatetrace.wind.solver import SolverConfig

        target = default_library_path(builtin_city("small"), SolverConfig(), 4)
        with _building(target, wait=False):
            print("ready", flush=True)
            time.sleep(600)
        """,
        tmp_path,
    )
    try:
        out = tmp_path / "wind.png"
        assert (
            main(["wind", "show", "--city", "small", "--directions", "4", "--out", str(out)]) == 2
        )
    finally:
        _kill(holder)
    err = " ".join(capsys.readouterr().err.split())
    assert "with these settings is being built by another process now (0 of its 4" in err, err
    assert "`gatetrace wind build --city small --directions 4 --partial` to assemble" in err
    assert not out.exists()


def test_a_partial_assembly_finding_no_parts_leaves_the_folder_a_build_made_meanwhile(
    tmp_path,
) -> None:
    # with no parts folder nothing was locked, yet the assembly's end removed the folder at the
    # path when empty: a build starting meanwhile lost the folder it had made and locked, and
    # the next build found no lock to be refused by
    import fcntl

    from gatetrace.wind.library import _building

    out = tmp_path / "lib.npz"
    parts = tmp_path / "lib.npz.parts"
    held: list[int] = []
    try:
        with _building(out, wait=False, create=False):
            parts.mkdir()  # (the new build's, locked)
            held.append(os.open(parts, os.O_RDONLY))
            fcntl.flock(held[0], fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert parts.is_dir()
        with pytest.raises(GatetraceError, match="being built by another process"):
            with _building(out, wait=False):
                pass
    finally:
        for fd in held:
            os.close(fd)


def test_a_partial_assembly_whose_parts_folder_a_new_build_replaced_is_refused(
    tmp_path, monkeypatch
) -> None:
    # its lock was taken on a parts folder that a build ending removed meanwhile, and a new
    # build made and locked another at the path: the assembly went on beside that build,
    # unlocked, where it is to be refused (its end would be overwritten by the build's)
    import fcntl

    from gatetrace import _io
    from gatetrace.wind.library import _building

    out = tmp_path / "lib.npz"
    parts = tmp_path / "lib.npz.parts"
    parts.mkdir()
    held: list[int] = []
    real = _io.is_open_at

    def replaced(path, fd) -> bool:  # (as the lock is taken on the folder first opened)
        if not held:
            parts.rmdir()  # a build ending: its empty folder goes
            parts.mkdir()  # and a new build makes its own and locks it
            held.append(os.open(parts, os.O_RDONLY))
            fcntl.flock(held[0], fcntl.LOCK_EX | fcntl.LOCK_NB)
        return real(path, fd)

    monkeypatch.setattr(_io, "is_open_at", replaced)
    try:
        with pytest.raises(GatetraceError, match="rerun this command to assemble"):
            with _building(out, wait=False, create=False):
                pytest.fail("assembled beside the build that holds the parts folder now")
    finally:
        for fd in held:
            os.close(fd)
    assert parts.is_dir()  # (the new build's)


def test_a_file_at_the_parts_path_is_one_error_before_anything_is_solved(
    tmp_path, monkeypatch
) -> None:
    from gatetrace.wind.library import assemble_parts, build_library

    out = tmp_path / "out" / "lib.npz"
    parts = tmp_path / "out" / "lib.npz.parts"
    parts.parent.mkdir()
    parts.write_text("not a folder")
    solved = _solved_angles(monkeypatch)
    with pytest.raises(GatetraceError) as err:
        build_library(city, SMALL, 2, out, max_steps=30)
    assert str(err.value) == f"cannot build {out}: {parts}, its parts folder, is a file"
    with pytest.raises(GatetraceError) as err:
        assemble_parts(city, SMALL, 2, out)
    assert str(err.value) == f"cannot open {parts} (Not a directory)"
    assert solved == [] and [p.name for p in parts.parent.iterdir()] == [parts.name]
    assert parts.read_text() == "not a folder"


def test_a_target_where_no_parts_folder_can_be_made_is_one_error_not_a_loop(
    tmp_path, monkeypatch
) -> None:
    """On a file system that makes no folders (``--out /proc/lib.npz``: mkdir says ENOENT
    while the folder above stands) the build retried making its parts folder for ever, as if
    a folder above had been removed meanwhile."""
    import errno

    from gatetrace.wind.library import build_library

    real = Path.mkdir
    calls = []

    def mkdir(self, *args, **kwargs):
        if self.name.endswith(".parts"):
            calls.append(self)
            if len(calls) > 100:  # (the loop: fail the test, do not hang it)
                raise RuntimeError("made again and again")
            raise FileNotFoundError(errno.ENOENT, os.strerror(errno.ENOENT), str(self))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    solved = _solved_angles(monkeypatch)
    target = tmp_path / "lib.npz"
    with pytest.raises(GatetraceError, match=r"cannot write .*lib\.npz\.parts \(No such file"):
        build_library(city, SMALL, 2, target)
    assert solved == [] and len(calls) == 1 and not any(tmp_path.iterdir())
