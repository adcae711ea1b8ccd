"""The lattice-Boltzmann solver: generated kernel, settings checks, resumable runs."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from gatetrace.errors import GatetraceError
from gatetrace.wind import _lbm_codegen, _lbm_kernel
from gatetrace.wind.solver import SolverConfig, build_lattice, inflow_profile, solve_direction

SMALL = SolverConfig(
    resolution=8.0,
    margin=24.0,
    sponge=24.0,
    min_top=96.0,
    store_height=64.0,
    u_top=0.05,
    surround="open",
)


def box_heightmap(size_cells: int = 80, res: float = 2.0) -> np.ndarray:
    """A 160 m square at 2 m with one 40 m tower in the middle and a 16 m block."""
    hm = np.zeros((size_cells, size_cells))
    hm[30:50, 30:50] = 40.0
    hm[10:20, 55:70] = 16.0
    return hm


def test_generated_kernel_matches_generator() -> None:
    committed = Path(_lbm_kernel.__file__).read_text()
    assert ast.dump(ast.parse(committed)) == ast.dump(ast.parse(_lbm_codegen.generate()))


def test_lattice_velocities_are_symmetric() -> None:
    c = np.stack([_lbm_kernel.CX, _lbm_kernel.CY, _lbm_kernel.CZ], axis=1)
    assert np.array_equal(c[_lbm_kernel.OPP], -c)
    w = _lbm_kernel.W
    assert w.sum() == pytest.approx(1.0)
    # Second moment of the weights is c_s^2 = 1/3 on each axis, isotropic.
    assert np.allclose((w[:, None, None] * c[:, :, None] * c[:, None, :]).sum(0), np.eye(3) / 3)


def test_equilibrium_moments() -> None:
    out = np.empty(19)
    _lbm_kernel.equilibrium(1.2, 0.03, -0.02, 0.01, out)
    c = np.stack([_lbm_kernel.CX, _lbm_kernel.CY, _lbm_kernel.CZ], axis=1)
    assert out.sum() == pytest.approx(1.2)
    assert np.allclose(out @ c / 1.2, [0.03, -0.02, 0.01])


def test_mach_too_high_is_refused() -> None:
    with pytest.raises(GatetraceError, match="Mach number"):
        build_lattice(box_heightmap(), 2.0, SolverConfig(u_top=0.2))


def test_resolution_too_coarse_for_ceiling_is_refused() -> None:
    with pytest.raises(GatetraceError, match="too coarse for the flight ceiling"):
        build_lattice(box_heightmap(), 2.0, SolverConfig(resolution=20.0))


def test_resolution_too_coarse_for_buildings_is_refused() -> None:
    hm = np.zeros((80, 80))
    hm[::10, :] = 30.0  # 2 m thin walls every 20 m: they vanish or fatten on an 8 m lattice
    with pytest.raises(GatetraceError, match="too coarse"):
        build_lattice(hm, 2.0, SMALL)


def test_other_bad_settings_are_refused() -> None:
    with pytest.raises(GatetraceError, match="tau0"):
        SolverConfig(tau0=0.5).validate()
    with pytest.raises(GatetraceError, match="profile"):
        SolverConfig(profile="cubic").validate()
    with pytest.raises(GatetraceError, match="square"):
        build_lattice(np.zeros((4, 5)), 2.0, SMALL)


def test_inflow_profile_is_normalised_at_reference_height() -> None:
    for profile in ("power", "log"):
        cfg = SolverConfig(profile=profile)
        z = np.array([5.0, cfg.z_ref, 200.0])
        u = inflow_profile(z, cfg)
        assert u[1] == pytest.approx(1.0)
        assert u[0] < u[1] < u[2]


def test_lattice_layout() -> None:
    lat = build_lattice(box_heightmap(), 2.0, SMALL)
    off, n = lat.offset, lat.city_cells
    assert n == 20
    assert lat.solid[:, :, 0].all()  # ground layer
    # The 40 m tower covers cells 7.5..12.5 → centres 7..12 at 8 m; z centres below 40 m.
    zc = (np.arange(lat.shape[2]) - 0.5) * 8.0
    col = lat.solid[off + 10, off + 10, :]
    assert np.array_equal(col[1:] == 1, zc[1:] < 40.0)
    assert not lat.solid[:off, :, 1:].any()  # margins are free (open surroundings)


def test_periodic_surroundings_repeat_the_city() -> None:
    cfg = SolverConfig(**{**SMALL.to_dict(), "surround": "periodic"})
    lat = build_lattice(box_heightmap(), 2.0, cfg)
    off, n = lat.offset, lat.city_cells
    ns = off - 3  # margin of 24 m = 3 cells
    # A margin cell west of the square is the city's cell at the east edge, and so on.
    np.testing.assert_array_equal(
        lat.solid[off - 3 : off, off : off + n], lat.solid[off + n - 3 : off + n, off : off + n]
    )
    np.testing.assert_array_equal(
        lat.solid[off + n : off + n + 3, off : off + n], lat.solid[off : off + 3, off : off + n]
    )
    sponges = np.concatenate([lat.solid[:ns], lat.solid[-ns:]])
    assert sponges[:, off : off + n, 1:].any()  # the sponges hold the repeated city too
    assert lat.profile.max() == pytest.approx(SMALL.u_top)  # the Mach-checked peak speed


def test_checkpointed_run_resumes_exactly(tmp_path: Path) -> None:
    lat = build_lattice(box_heightmap(), 2.0, SMALL)
    steps = 400
    ref = solve_direction(lat, 30.0, max_steps=steps)
    ckpt = tmp_path / "state.npz"
    calls = {"n": 0}

    def interrupt(step: int, planned: int, residual: float) -> None:
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        solve_direction(
            lat, 30.0, checkpoint=ckpt, progress=interrupt, max_steps=steps, checkpoint_every_s=0
        )
    assert ckpt.exists()
    resumed = solve_direction(lat, 30.0, checkpoint=ckpt, max_steps=steps)
    assert not ckpt.exists()
    assert resumed.steps == ref.steps
    np.testing.assert_array_equal(resumed.mean, ref.mean)
    np.testing.assert_array_equal(resumed.rms, ref.rms)


def test_checkpoint_of_another_direction_is_ignored(tmp_path: Path) -> None:
    lat = build_lattice(box_heightmap(), 2.0, SMALL)
    ckpt = tmp_path / "state.npz"
    calls = {"n": 0}

    def interrupt(step: int, planned: int, residual: float) -> None:
        calls["n"] += 1
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        solve_direction(
            lat, 0.0, checkpoint=ckpt, progress=interrupt, max_steps=200, checkpoint_every_s=0
        )
    a = solve_direction(lat, 90.0, checkpoint=ckpt, max_steps=200)
    b = solve_direction(lat, 90.0, max_steps=200)
    np.testing.assert_array_equal(a.mean, b.mean)
