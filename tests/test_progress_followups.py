"""Follow-ups of the progress and stop-line audit: ``report``'s progress, the stop line of a
command stopped while it builds its site's wind library, a plain file in the way of a folder
swap, two reports of one folder at once, and the wind command's import of a private name."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

import gatetrace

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
