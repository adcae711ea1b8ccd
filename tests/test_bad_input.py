"""Bad input a user could give the train, city, wind and demo commands: one line naming what is
wrong, exit status 2, nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest

from gatetrace.cli import main
from gatetrace.errors import GatetraceError


def test_a_missing_or_folder_library_is_named_as_such(tmp_path: Path, capsys) -> None:
    # (both read "is not a readable wind field library ([Errno 2] No such file or directory…")
    from gatetrace.wind.library import FieldLibrary

    missing, folder = tmp_path / "typo.npz", tmp_path / "libs"
    folder.mkdir()
    with pytest.raises(GatetraceError, match=f"^wind field library {missing} does not exist"):
        FieldLibrary.load(missing)
    with pytest.raises(GatetraceError, match=f"^wind field library {folder} is a folder"):
        FieldLibrary.load(folder)
    picture = tmp_path / "w.png"
    for lib, why in ((missing, "does not exist"), (folder, "is a folder, not a file")):
        assert main(["wind", "show", "--city", "small", "--library", str(lib),
                     "--out", str(picture)]) == 2  # fmt: skip
        err = capsys.readouterr().err
        assert err == f"error: wind field library {lib} {why}.\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["libs"]
