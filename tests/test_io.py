import os
import stat

import pytest

from gatetrace._io import (
    atomic_path,
    atomic_write_json,
    atomic_write_text,
    check_writable_dir,
    check_writable_file,
)
from gatetrace.errors import GatetraceError


def test_atomic_write_replaces_target(tmp_path):
    target = tmp_path / "sub" / "out.txt"
    atomic_write_text(target, "one")
    atomic_write_text(target, "two")
    assert target.read_text() == "two"
    assert [p.name for p in target.parent.iterdir()] == ["out.txt"]


def test_failed_write_leaves_nothing_half_written(tmp_path):
    target = tmp_path / "out.json"
    atomic_write_json(target, {"a": 1})
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("partial")
        raise RuntimeError("boom")
    assert target.read_text().strip().startswith("{")
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_a_folder_or_a_file_in_the_way_is_one_clear_error(tmp_path):
    (tmp_path / "afile").write_text("keep")
    (tmp_path / "adir").mkdir()
    for bad, needle in (
        (tmp_path / "afile" / "x.json", "afile is a file, not a folder"),
        (tmp_path / "afile" / "a" / "b" / "x.json", "afile is a file, not a folder"),
        (tmp_path / "adir", "adir: it is a folder, not a file"),
    ):
        with pytest.raises(GatetraceError, match=needle):
            check_writable_file(bad)
        with pytest.raises(GatetraceError, match=needle):
            atomic_write_json(bad, {"a": 1})
    with pytest.raises(GatetraceError, match="afile: it is a file, not a folder"):
        check_writable_dir(tmp_path / "afile")
    with pytest.raises(GatetraceError, match="afile is a file, not a folder"):
        check_writable_dir(tmp_path / "afile" / "sub")
    check_writable_dir(tmp_path / "adir" / "new")  # creates nothing
    check_writable_file(tmp_path / "new" / "x.json")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["adir", "afile"]
    assert (tmp_path / "afile").read_text() == "keep"


def test_written_files_get_the_usual_mode(tmp_path):
    old = os.umask(0o027)
    try:
        atomic_write_text(tmp_path / "out.txt", "one")
        with open(tmp_path / "plain.txt", "w") as f:
            f.write("one")
    finally:
        os.umask(old)
    mode = stat.S_IMODE((tmp_path / "out.txt").stat().st_mode)
    assert mode == 0o640 == stat.S_IMODE((tmp_path / "plain.txt").stat().st_mode)


def test_a_symlinked_output_is_written_through_its_link(tmp_path):
    # the rename replaced the link by a plain file: the file it pointed to (on another disk,
    # say) kept the old content, and the link was gone
    (tmp_path / "store").mkdir()
    real = tmp_path / "store" / "traces.parquet"
    real.write_text("old")
    link = tmp_path / "run" / "traces.parquet"
    link.parent.mkdir()
    link.symlink_to(real)
    atomic_write_text(link, "new")
    assert link.is_symlink() and real.read_text() == "new"
    assert sorted(p.name for p in tmp_path.rglob("*")) == [
        "run", "store", "traces.parquet", "traces.parquet"
    ]  # fmt: skip
    dangling = tmp_path / "run" / "later.json"  # (to a file not made yet: made there)
    dangling.symlink_to(tmp_path / "store" / "later.json")
    atomic_write_json(dangling, {"a": 1})
    assert dangling.is_symlink() and (tmp_path / "store" / "later.json").is_file()


def test_a_rewritten_file_keeps_its_mode(tmp_path):
    # (as open(path, "w") keeps it) a file made private with chmod 600 became world-readable
    for name in ("out.txt", "plain.txt"):
        (tmp_path / name).write_text("old")
        os.chmod(tmp_path / name, 0o600)
    atomic_write_text(tmp_path / "out.txt", "new")
    with open(tmp_path / "plain.txt", "w") as f:
        f.write("new")
    mode = stat.S_IMODE((tmp_path / "out.txt").stat().st_mode)
    assert mode == 0o600 == stat.S_IMODE((tmp_path / "plain.txt").stat().st_mode)


def test_an_output_that_is_no_plain_file_is_refused(tmp_path):
    # the rename replaced a named pipe (or, run as root, a device such as /dev/null) by a
    # plain file, and the reader at the other end got nothing
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    for write in (check_writable_file, lambda p: atomic_write_text(p, "x")):
        with pytest.raises(GatetraceError, match="pipe: it is not a plain file"):
            write(fifo)
    assert stat.S_ISFIFO(fifo.stat().st_mode) and sorted(tmp_path.iterdir()) == [fifo]
    with pytest.raises(GatetraceError, match="null: it is not a plain file"):
        check_writable_file(os.devnull)  # (checked only: nothing is written)


def test_a_failed_write_removes_the_folders_it_made_and_only_those(tmp_path):
    # the folders made for the target stayed behind, empty, after a failed write
    (tmp_path / "kept").mkdir()
    target = tmp_path / "kept" / "new" / "deeper" / "out.json"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("partial")
        raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["kept"]
    # a folder it made that another writer has put a file into meanwhile stays, with the file
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        (tmp_path / "kept" / "new" / "other.txt").write_text("someone else's")
        raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["kept", "new", "other.txt"]
    atomic_write_text(target, "done")  # (and a write that succeeds keeps its folders)
    assert target.read_text() == "done"


def test_a_refused_temporary_file_removes_the_folders_made_for_it(tmp_path, monkeypatch):
    import tempfile

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    with pytest.raises(GatetraceError, match=r"cannot write .*Permission denied"):
        atomic_write_text(tmp_path / "a" / "b" / "out.txt", "x")
    assert list(tmp_path.iterdir()) == []


_WRITER = """
import sys, time
from gatetrace._io import atomic_path
with atomic_path(sys.argv[1]) as tmp:
    tmp.write_text("partial")
    print(tmp, flush=True)
    time.sleep(600)
"""


def _age(path, seconds=2 * 3600):
    t = path.stat().st_mtime - seconds
    os.utime(path, (t, t))


def test_a_killed_writers_old_temporary_is_swept_by_the_next_write_and_a_live_ones_not(tmp_path):
    # kill -9 left the hidden .NAME.XXXXXXXX.tmp beside the output for good
    import signal
    import subprocess
    import sys
    from pathlib import Path

    target = tmp_path / "out.json"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1] / "src")}
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(target)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        tmp = Path(proc.stdout.readline().strip())
        assert tmp.is_file() and tmp.parent == tmp_path
        _age(tmp)  # old, but its writer is alive: kept
        atomic_write_text(target, "one")
        assert tmp.is_file()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
    young = tmp_path / ".out.json.abcd1234.tmp"  # a temporary made just now: kept
    young.write_text("x")
    atomic_write_text(target, "two")
    assert not tmp.exists() and young.is_file() and target.read_text() == "two"


def test_only_old_temporaries_of_the_targets_own_pattern_are_swept(tmp_path):
    import fcntl

    names = [
        ".out.json.k3j_x9a0.tmp",  # the target's own, old: swept
        ".out.json.k3j_x9a.tmp",  # (seven characters: not its pattern)
        ".out.json.K3J_X9A0.tmp",  # (mkstemp makes lower case only)
        ".out.json.k3j_x9a0.bak",
        ".other.json.k3j_x9a0.tmp",  # another target's
        "out.json.k3j_x9a0.tmp",  # not hidden
        ".out.json.locked00.tmp",  # held by a live writer
    ]
    for name in names:
        (tmp_path / name).write_text("x")
        _age(tmp_path / name)
    (tmp_path / ".out.json.folder00.tmp").mkdir()  # (a folder of that name is no file of ours)
    _age(tmp_path / ".out.json.folder00.tmp")
    with open(tmp_path / ".out.json.locked00.tmp", "rb") as held:
        fcntl.flock(held.fileno(), fcntl.LOCK_EX)
        atomic_write_text(tmp_path / "out.json", "new")
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted([*names[1:], ".out.json.folder00.tmp", "out.json"])


def test_without_locks_the_temporary_is_closed_before_the_rename(tmp_path, monkeypatch):
    # where fcntl is missing (Windows) the descriptor was held open across the rename, which
    # fails there for an open file; nothing is locked and nothing swept
    import gatetrace._io as io

    closed = []
    real_close, real_replace = os.close, os.replace
    monkeypatch.setattr(io, "fcntl", None)
    monkeypatch.setattr(io.os, "close", lambda fd: (closed.append(fd), real_close(fd))[1])
    monkeypatch.setattr(
        io.os, "replace", lambda a, b: (closed.append("replace"), real_replace(a, b))[1]
    )
    stale = tmp_path / ".out.txt.k3j_x9a0.tmp"
    stale.write_text("x")
    _age(stale)
    atomic_write_text(tmp_path / "out.txt", "one")
    assert (tmp_path / "out.txt").read_text() == "one" and stale.is_file()
    assert len(closed) == 2 and closed[-1] == "replace"
