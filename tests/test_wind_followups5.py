"""Follow-ups on the flow solver and the surrogate."""

from __future__ import annotations

import math
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from gatetrace.cli import main
from gatetrace.errors import GatetraceError
from gatetrace.wind import solver as S
from gatetrace.wind.surrogate import SurrogateConfig


def _small_lattice() -> S.Lattice:
    cfg = S.SolverConfig(resolution=4.0, margin=24.0, sponge=24.0, min_top=96.0,
                         store_height=64.0, u_top=0.05, surround="open")  # fmt: skip
    hm = np.zeros((80, 80))
    hm[30:50, 30:50] = 40.0
    return S.build_lattice(hm, 2.0, cfg, ceiling=40.0)


def test_the_memory_check_counts_what_a_solve_holds(monkeypatch) -> None:
    """The check counted 149 bytes a cell (one population array, the averaging sums as if over
    the whole lattice), where a solve holds two population arrays, about 250 bytes a cell: a
    machine with too little memory for the lattice passed it."""
    lat = _small_lattice()
    S.solve_direction(lat, 30.0, max_steps=2)  # (the kernels loaded: their allocations)
    tracemalloc.start()
    try:
        S.solve_direction(lat, 30.0, max_steps=2)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak > 200 * lat.cells  # (the populations alone are 152 bytes a cell)
    # a machine with 90 % of what the solve holds: refused before anything is allocated
    monkeypatch.setattr(S, "_physical_memory", lambda: int(0.9 * peak))
    with pytest.raises(GatetraceError, match="more than this machine's"):
        _small_lattice()
    # and one with what it holds, and a little more, is not
    monkeypatch.setattr(S, "_physical_memory", lambda: int(1.5 * peak))
    assert _small_lattice().shape == lat.shape


@pytest.mark.parametrize("threads", ["0", "-3", "2000"])
def test_train_surrogate_refuses_a_thread_count_before_the_library(
    tmp_path: Path, capsys, threads: str
) -> None:
    """``--threads 0`` was refused only once the library was read: without one, the command
    said to build it first, and the build's end met the refusal."""
    out = tmp_path / "m.pt"
    args = ["wind", "train-surrogate", "--city", "small", "--threads", threads, "--out", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "surrogate threads must be in [1, 1024]" in err
    assert "wind build" not in err
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(GatetraceError, match="threads"):
        SurrogateConfig(threads=int(threads)).validate()


def test_evaluate_surrogate_refuses_a_missing_model_before_the_library(
    tmp_path: Path, capsys
) -> None:
    """A ``--model`` not there was refused only once the library was read: without one, the
    command said to build it first (twenty minutes and more), and then refused the model."""
    missing = tmp_path / "nope.pt"
    assert main(["wind", "evaluate-surrogate", "--city", "small", "--model", str(missing)]) == 2
    err = capsys.readouterr().err
    assert f"wind surrogate {missing} does not exist" in err
    assert "wind build" not in err
    not_a_model = tmp_path / "m.pt"
    not_a_model.write_bytes(b"no model")
    assert main(["wind", "evaluate-surrogate", "--city", "small", "--model", str(not_a_model)]) == 2
    err = capsys.readouterr().err
    assert f"cannot read the wind surrogate {not_a_model}" in err
    assert "wind build" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.pt"]


def test_train_surrogate_refuses_a_missing_more_library_before_the_library(
    tmp_path: Path, capsys
) -> None:
    """A ``--more-library`` not there was refused only once the library was read: without
    one, the command said to build it first, and then refused the other city's file."""
    missing = tmp_path / "other.npz"
    args = ["wind", "train-surrogate", "--city", "small", "--more-library", str(missing),
            "--out", str(tmp_path / "m.pt")]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"wind field library {missing} does not exist" in err
    assert "wind build" not in err
    assert list(tmp_path.iterdir()) == []


def test_the_stored_box_reaches_a_flight_ceiling_above_the_stored_height() -> None:
    """A ceiling above ``store_height`` (a city file's) built a library that ended below it:
    the flight layer above read the field of the top stored layer (the field wind clamps
    there), without a word."""
    hm = np.zeros((80, 80))
    hm[30:50, 30:50] = 40.0
    kw = {"resolution": 4.0, "margin": 24.0, "sponge": 24.0, "min_top": 96.0,
          "store_height": 30.0, "u_top": 0.05, "surround": "open"}  # fmt: skip
    lat = S.build_lattice(hm, 2.0, S.SolverConfig(**kw), ceiling=52.0)
    top = (lat.store_nz - 1.5) * 4.0  # the top stored node layer's height
    assert top >= 52.0 + 2.0  # the first at or above the ceiling + dx/2
    # below the ceiling, store_height decides as before
    low = S.build_lattice(hm, 2.0, S.SolverConfig(**kw), ceiling=20.0)
    assert (low.store_nz - 1.5) * 4.0 >= 32.0 and low.store_nz < lat.store_nz
    assert low.store_nz == 1 + math.ceil(30.0 / 4.0) + 1
    res = S.solve_direction(lat, 0.0, max_steps=2)
    assert res.mean.shape[-1] == lat.store_nz


@pytest.mark.parametrize("max_mach", [0.05, 0.1, 0.2, 0.3])
def test_the_largest_u_top_a_mach_refusal_names_passes(max_mach: float) -> None:
    """The refusal rounded the largest u_top to the nearest: a max_mach of 0.05 named 0.0289,
    which is refused itself (0.0289 / c_s = 0.05006)."""
    with pytest.raises(GatetraceError, match="lower u_top to at most") as exc:
        S.SolverConfig(u_top=0.2, max_mach=max_mach).validate()
    most = float(str(exc.value).rsplit(" ", 1)[-1])
    S.SolverConfig(u_top=most, max_mach=max_mach).validate()
    assert most > max_mach * S.CS - 1e-4


@pytest.mark.parametrize("ceiling", [47.99, 45.0, 40.01, 33.33])
def test_the_resolution_a_ceiling_refusal_names_passes(ceiling: float) -> None:
    """The refusal rounded the coarsest spacing to the nearest hundredth: a ceiling of 47.99 m
    named 12.00 m, on which the ceiling spans 3.999 cells, refused itself."""
    hm = np.zeros((80, 80))
    hm[30:50, 30:50] = 40.0
    kw = {"margin": 24.0, "sponge": 24.0, "min_top": 96.0, "store_height": 64.0,
          "u_top": 0.05, "surround": "open"}  # fmt: skip
    with pytest.raises(GatetraceError, match="too coarse for the flight ceiling") as exc:
        S.build_lattice(hm, 2.0, S.SolverConfig(resolution=12.0, **kw), ceiling=ceiling)
    most = float(str(exc.value).rsplit(" ", 2)[-2])
    assert ceiling / most >= 4 and most > ceiling / 4 - 0.01
