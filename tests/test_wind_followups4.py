"""Follow-ups on the wind runtime and the ``gatetrace wind`` commands."""

from __future__ import annotations

import re
from pathlib import Path

from gatetrace.cli import main

# two directions of the small city, a step limit that averages no window: seconds to solve
BUILD = ["wind", "build", "--city", "small", "--directions", "2", "--max-flowthroughs", "0.02",
         "--resolution", "15"]  # fmt: skip


def test_a_direction_without_a_residual_estimate_says_so_in_its_line(
    tmp_path: Path, capsys
) -> None:
    """The line of a finished direction whose run averaged fewer than two windows read
    ``residual=inf``, as if the run had diverged (the bar said ``-`` there already)."""
    assert main([*BUILD, "--out", str(tmp_path / "lib.npz")]) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if " directions: " in ln]
    assert len(lines) == 2
    for line in lines:
        assert re.search(r"converged=False, residual=-, ", line), line
