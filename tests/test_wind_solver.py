"""The lattice-Boltzmann solver: generated kernel, settings checks, resumable runs."""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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


@pytest.fixture(scope="module")
def small_lattice():
    """The box height map on the SMALL lattice, built once (the solver only reads it)."""
    return build_lattice(box_heightmap(), 2.0, SMALL)


@pytest.fixture(scope="module")
def reference_run(small_lattice):
    """``reference_run(steps)``: the uninterrupted run of ``steps`` steps at 30° on the small
    lattice, solved once per module for the tests that compare another run with it."""
    runs = {}

    def run(steps: int):
        if steps not in runs:
            runs[steps] = solve_direction(small_lattice, 30.0, max_steps=steps)
        return runs[steps]

    return run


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


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        # each was a ZeroDivisionError or a ValueError (a NaN cast to a step count) in the
        # lattice or the solver, or (a roughness above z_ref) a profile of the wrong sign
        ({"z_ref": 0.0}, "z_ref must be a finite height > 0 m, got 0.0"),
        ({"z_ref": -5.0}, "z_ref must be a finite height > 0 m, got -5.0"),
        ({"z_ref": float("nan")}, "z_ref must be a finite height > 0 m, got nan"),
        ({"profile": "log", "z0": 0.0}, r"z0 must be in \(0, z_ref = 60.96\) m, got 0.0"),
        ({"profile": "log", "z0": 60.96}, r"z0 must be in \(0, z_ref = 60.96\) m, got 60.96"),
        ({"profile": "log", "z0": 100.0}, r"z0 must be in \(0, z_ref = 60.96\) m, got 100.0"),
    ],
)
def test_a_profile_that_cannot_be_normalised_is_refused(kwargs: dict, message: str) -> None:
    with pytest.raises(GatetraceError, match=message):
        build_lattice(box_heightmap(), 2.0, SolverConfig(**{**SMALL.to_dict(), **kwargs}))


def test_every_number_setting_must_be_finite() -> None:
    """A NaN switched a check off (max_mach, min_cells_ceiling, max_footprint_error: the Mach,
    ceiling and footprint checks passed) or was a ValueError, and an infinite margin, sponge or
    stored height an OverflowError, while building the lattice."""
    import dataclasses

    numbers = [f.name for f in dataclasses.fields(SolverConfig) if f.type in ("float", "int")]
    assert len(numbers) > 20
    for name in numbers:
        for value in (float("nan"), float("inf")):
            with pytest.raises(GatetraceError, match=rf"wind .*{name}.*{value}"):
                SolverConfig(**{**SMALL.to_dict(), name: value}).validate()
    for name, value in (("margin", -1.0), ("store_height", 0.0), ("smagorinsky", -0.1)):
        with pytest.raises(GatetraceError, match=rf"wind solver {name} must be .*got {value}"):
            SolverConfig(**{**SMALL.to_dict(), name: value}).validate()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        # Mach 0.87 was let through by a limit of 1
        ({"max_mach": 1.0, "u_top": 0.5}, r"max_mach must be in \(0, 0.3\] .*got 1.0"),
        # every u_top was refused, "lower u_top to at most -0.5774"
        ({"max_mach": -1.0}, r"max_mach must be in \(0, 0.3\] .*got -1.0"),
        ({"max_mach": 0.0}, r"max_mach must be in \(0, 0.3\] .*got 0.0"),
        # the resolution check was off: a 40 m spacing under a 61 m ceiling passed
        ({"min_cells_ceiling": 0}, "min_cells_ceiling must be finite and >= 1, got 0"),
        ({"min_cells_ceiling": -3}, "min_cells_ceiling must be finite and >= 1, got -3"),
        # every city was refused, its footprint changed "by 0% (limit -10%)"
        ({"max_footprint_error": -0.1}, "max_footprint_error must be >= 0, got -0.1"),
    ],
)
def test_check_settings_that_switch_their_check_off_or_refuse_everything_are_refused(
    kwargs: dict, message: str
) -> None:
    with pytest.raises(GatetraceError, match=rf"wind solver {message}"):
        SolverConfig(**{**SMALL.to_dict(), **kwargs}).validate()
    SolverConfig(**SMALL.to_dict()).validate()  # (the settings around them are fine)


@pytest.mark.parametrize(
    ("name", "value", "want"),
    [
        ("resolution", "10", "a number"),  # (a TypeError from the comparison)
        ("u_top", None, "a number"),  # (a TypeError from the Mach number's division)
        ("tol", True, "a number"),
        ("sample_every", 2.5, "a whole number"),  # (a window no step count reaches)
        ("min_windows", "3", "a number"),
    ],
)
def test_a_solver_setting_of_the_wrong_kind_is_one_error(name, value, want) -> None:
    with pytest.raises(GatetraceError, match=rf"wind solver {name} must be {want}, got"):
        SolverConfig(**{**SMALL.to_dict(), name: value}).validate()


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
    hm = box_heightmap()
    hm[:4, :] = 10.0  # buildings touch the west and south edges: the copies abut exactly
    hm[:, :4] = 10.0
    lat = build_lattice(hm, 2.0, cfg)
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


def _empty_runs(line: np.ndarray) -> list[int]:
    """Lengths of the runs of building-free cells along a 1-D occupancy line."""
    runs, n = [], 0
    for occupied in line:
        if occupied:
            if n:
                runs.append(n)
            n = 0
        else:
            n += 1
    return runs + ([n] if n else [])


def test_periodic_copies_share_the_edge_streets() -> None:
    """A square ending in a street on both sides meets its copy in one street, not two."""
    hm = np.full((80, 80), 20.0)  # 160 m at 2 m: blocks with 16 m streets at both edges
    for a in (slice(0, 8), slice(36, 44), slice(72, 80)):
        hm[a, :] = 0.0
        hm[:, a] = 0.0
    cfg = SolverConfig(**{**SMALL.to_dict(), "surround": "periodic", "margin": 48.0})
    lat = build_lattice(hm, 2.0, cfg)
    off, n = lat.offset, lat.city_cells
    row = lat.solid[:, off + n // 4, 1]  # across the x-avenues, inside a block along y
    runs = _empty_runs(row)
    assert runs and max(runs) == 2  # every street 16 m = 2 cells: the inner one and the joins
    col = lat.solid[off + n // 4, :, 1]
    assert max(_empty_runs(col)) == 2


@pytest.mark.parametrize(("steps", "stop_at_call"), [(300, 2), (500, 5)])
def test_checkpointed_run_resumes_exactly(
    tmp_path: Path, small_lattice, reference_run, steps: int, stop_at_call: int
) -> None:
    """Interrupted in the spin-up (300 steps: the spin-up is half of them, reports at steps
    110 and 150, the state saved at 110) or while averaging (500 steps: reports at 110, 220,
    250, 360 and 470, the state saved after the first averaging window at 360)."""
    lat = small_lattice
    ref = reference_run(steps)
    ckpt = tmp_path / "state.npz"
    calls = {"n": 0}

    def interrupt(step: int, planned: int, residual: float) -> None:
        calls["n"] += 1
        if calls["n"] == stop_at_call:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        solve_direction(
            lat, 30.0, checkpoint=ckpt, progress=interrupt, max_steps=steps, checkpoint_every_s=0
        )
    assert ckpt.exists()
    resumed = solve_direction(lat, 30.0, checkpoint=ckpt, max_steps=steps)
    assert not ckpt.exists()
    assert resumed.steps == ref.steps and resumed.windows == ref.windows
    assert resumed.residual == ref.residual
    np.testing.assert_array_equal(resumed.mean, ref.mean)
    np.testing.assert_array_equal(resumed.rms, ref.rms)


def test_checkpoint_of_another_direction_is_ignored(tmp_path: Path, small_lattice) -> None:
    lat = small_lattice
    ckpt = tmp_path / "state.npz"
    calls = {"n": 0}

    def interrupt(step: int, planned: int, residual: float) -> None:
        calls["n"] += 1
        if calls["n"] == 2:  # the state of the first report (step 110) is saved
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        solve_direction(
            lat, 0.0, checkpoint=ckpt, progress=interrupt, max_steps=300, checkpoint_every_s=0
        )
    assert ckpt.exists()  # (stopped at its first report, the run had saved nothing to ignore)
    saved = ckpt.read_bytes()
    a = solve_direction(lat, 90.0, checkpoint=ckpt, max_steps=200)
    b = solve_direction(lat, 90.0, max_steps=200)
    np.testing.assert_array_equal(a.mean, b.mean)
    # the 0° state is not the 90° run's own: it wrote none over it, so it leaves it (it was
    # removed), and the 0° run still resumes from it
    assert ckpt.read_bytes() == saved


def _window_steps(lat, cfg: SolverConfig) -> tuple[int, int]:
    ft = lat.flowthrough_steps()
    window = max(40, round(cfg.window_flowthroughs * ft / 10) * 10)
    spin = int(cfg.spinup_flowthroughs * ft) // 10 * 10
    return spin, window


def test_averaging_stops_when_the_standard_error_is_below_tol() -> None:
    cfg = SolverConfig(**{**SMALL.to_dict(), "spinup_flowthroughs": 0.5, "tol": 1.0})
    lat = build_lattice(box_heightmap(), 2.0, cfg)
    spin, window = _window_steps(lat, cfg)
    res = solve_direction(lat, 0.0)
    assert res.converged and res.windows == cfg.min_windows
    assert res.steps == spin + cfg.min_windows * window
    assert 0 < res.residual < 1.0


def test_unconverged_run_stops_at_the_limit_and_averages_after_the_spinup() -> None:
    # (2 flow-throughs: a spin-up of 220 steps, then 6 windows of 110 before the limit)
    cfg = SolverConfig(
        **{**SMALL.to_dict(), "spinup_flowthroughs": 0.5, "max_flowthroughs": 2.0, "tol": 1e-9}
    )
    lat = build_lattice(box_heightmap(), 2.0, cfg)
    spin, window = _window_steps(lat, cfg)
    hard = int(2.0 * lat.flowthrough_steps())
    res = solve_direction(lat, 0.0)
    assert not res.converged and res.steps == hard
    assert res.windows == (hard - spin) // window
    # More windows, smaller standard error (the flow is statistically steady after the spin-up).
    short = solve_direction(lat, 0.0, max_steps=spin + 2 * window + 10)
    assert short.windows == 2 and res.windows >= 6
    assert res.residual < short.residual


def test_bad_averaging_settings_are_refused() -> None:
    with pytest.raises(GatetraceError, match="min_windows"):
        build_lattice(box_heightmap(), 2.0, SolverConfig(**{**SMALL.to_dict(), "min_windows": 1}))
    # each one named, with its value
    for name, value, need in (
        ("window_flowthroughs", 0.0, "> 0"),
        ("max_flowthroughs", -1.0, "> 0"),
        ("spinup_flowthroughs", float("nan"), ">= 0"),
        ("tol", 0.0, "> 0"),
        ("max_flowthroughs", float("inf"), "> 0"),  # was an OverflowError in the solver
        ("spinup_flowthroughs", float("inf"), ">= 0"),
        ("window_flowthroughs", float("inf"), "> 0"),
        ("sample_every", 0, ">= 1"),  # was a ZeroDivisionError in the solver
    ):
        with pytest.raises(
            GatetraceError, match=f"solver {name} must be finite and {need}, got {value}"
        ):
            SolverConfig(**{**SMALL.to_dict(), name: value}).validate()
    for value in (float("inf"), float("nan"), -1.0):
        with pytest.raises(GatetraceError, match=f"finite number of metres > 0, got {value}"):
            SolverConfig(resolution=value).validate()


def test_wind_build_refuses_an_endless_step_limit_and_leaves_nothing(
    tmp_path: Path, capsys
) -> None:
    from gatetrace.cli import main

    out = tmp_path / "lib.npz"
    args = ["wind", "build", "--city", "small", "--directions", "2", "--out", str(out)]
    assert main([*args, "--max-flowthroughs", "inf"]) == 2
    assert "max_flowthroughs must be finite" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_a_lattice_too_large_for_the_memory_is_refused() -> None:
    with pytest.raises(GatetraceError, match="GiB, more than this machine"):
        build_lattice(box_heightmap(), 2.0, SolverConfig(resolution=0.001))
    # (1e-300 m was an OverflowError traceback from the memory figure, 5e-324 m one from the
    # count of cells across, which is infinite)
    for dx in (1e-300, 5e-324):
        with pytest.raises(GatetraceError, match=r"cells across the city of .* far beyond any"):
            build_lattice(box_heightmap(), 2.0, SolverConfig(resolution=dx))


def test_solver_is_symmetric_under_the_squares_rotations_and_mirrors() -> None:
    """The surrogate's augmentation rests on it: the lattice turned by 90° (or mirrored) with the
    wind turned with it gives the turned (mirrored) field, to float32 rounding."""
    import dataclasses

    lat = build_lattice(
        box_heightmap(), 2.0, SolverConfig(**{**SMALL.to_dict(), "surround": "periodic"})
    )
    ref = solve_direction(lat, 30.0, max_steps=300)
    scale = np.abs(ref.mean).max()
    turned = dataclasses.replace(
        lat, solid=np.ascontiguousarray(np.rot90(lat.solid, 1, axes=(0, 1)))
    )
    got = solve_direction(turned, 120.0, max_steps=300).mean
    want = np.rot90(ref.mean, 1, axes=(1, 2))
    want = np.stack([-want[1], want[0], want[2]])  # (u, v) turned by 90° counter-clockwise
    assert np.abs(got - want).max() < 1e-4 * scale
    mirrored = dataclasses.replace(lat, solid=np.ascontiguousarray(lat.solid[::-1]))
    got = solve_direction(mirrored, 150.0, max_steps=300).mean  # x → −x: 30° becomes 150°
    want = ref.mean[:, ::-1].copy()
    want[0] = -want[0]
    assert np.abs(got - want).max() < 1e-4 * scale
    # and the comparison can fail: the unturned field is far from the turned one
    assert np.abs(ref.mean - np.rot90(ref.mean, 1, axes=(1, 2))).max() > 0.1 * scale


def test_a_damaged_state_checkpoint_starts_the_direction_over(
    tmp_path: Path, small_lattice, reference_run
) -> None:
    lat = small_lattice
    ref = reference_run(300)
    ckpt = tmp_path / "state.npz"
    good = tmp_path / "good.npz"
    calls = {"n": 0}

    def interrupt(step: int, planned: int, residual: float) -> None:
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        solve_direction(
            lat, 30.0, checkpoint=good, progress=interrupt, max_steps=300, checkpoint_every_s=0
        )
    data = good.read_bytes()
    for junk in (b"", data[: len(data) // 2]):  # (a file that is no npz at all: refused, below)
        ckpt.write_bytes(junk)
        again = solve_direction(lat, 30.0, checkpoint=ckpt, max_steps=300)
        assert again.steps == ref.steps and not ckpt.exists()
        np.testing.assert_array_equal(again.mean, ref.mean)


def test_a_file_at_the_checkpoint_path_that_is_no_solver_state_is_refused_and_kept(
    tmp_path: Path, small_lattice
) -> None:
    """A finished run removed whatever file was at its checkpoint path (and its periodic
    checkpoints replaced it): a file that is no solver state is refused before the run, and
    left as it was."""
    ckpt = tmp_path / "results.npz"
    np.savez(tmp_path / "other.npz", mean=np.ones(3))
    others = {
        "not an npz archive": b"my notes",
        "without a solver state's key": (tmp_path / "other.npz").read_bytes(),
    }
    for why, data in others.items():
        ckpt.write_bytes(data)
        with pytest.raises(GatetraceError, match=f"results.npz holds a file that is no solver "
                           f"state \\(.*{why}"):  # fmt: skip
            solve_direction(small_lattice, 30.0, checkpoint=ckpt, max_steps=20)
        assert ckpt.read_bytes() == data
    ckpt.unlink()
    ckpt.mkdir()
    with pytest.raises(GatetraceError, match=r"no solver state \(a folder\)"):
        solve_direction(small_lattice, 30.0, checkpoint=ckpt, max_steps=20)
    assert ckpt.is_dir()


def test_a_damaged_finished_direction_is_solved_again(tmp_path: Path) -> None:
    from gatetrace.city import City
    from gatetrace.wind.library import assemble_parts, build_library

    city = City(buildings=(), size_m=160.0, name="parts-test")
    out = tmp_path / "lib.npz"
    kw = {"heightmap": (box_heightmap(), 2.0)}
    ref = build_library(city, SMALL, 2, out, max_steps=30, keep_parts=True, **kw)
    parts = sorted((tmp_path / "lib.npz.parts").iterdir())
    assert [p.name[:6] for p in parts] == ["dir000", "dir001"]
    data = parts[1].read_bytes()
    parts[1].write_bytes(data[: len(data) // 2])  # truncated outside the build
    # --partial: the damaged direction counts as unfinished (it was a BadZipFile traceback)
    assert assemble_parts(city, SMALL, 2, out, **kw).num_directions == 1
    solved = []
    again = build_library(
        city, SMALL, 2, out, max_steps=30, keep_parts=True,
        on_direction=lambda d, a, st: solved.append(d), **kw,
    )  # fmt: skip
    assert solved == [0, 1] and parts[1].read_bytes() != data[: len(data) // 2]
    np.testing.assert_array_equal(again.mean, ref.mean)
    np.testing.assert_array_equal(again.rms, ref.rms)


def test_a_built_library_is_the_one_that_loading_it_gives(tmp_path: Path) -> None:
    # the fields are stored as float16: the library a build returned held them unrounded, so
    # the env that built it flew other winds (and rollouts) than every env that loaded it
    from gatetrace.city import City
    from gatetrace.wind.library import FieldLibrary, build_library

    city = City(buildings=(), size_m=160.0, name="parts-test")
    out = tmp_path / "lib.npz"
    built = build_library(city, SMALL, 2, out, max_steps=30, heightmap=(box_heightmap(), 2.0))
    loaded = FieldLibrary.load(out)
    assert built.mean.dtype == loaded.mean.dtype == np.float32
    np.testing.assert_array_equal(built.mean, loaded.mean)
    np.testing.assert_array_equal(built.rms, loaded.rms)


def test_a_build_stopped_before_anything_was_saved_leaves_no_parts_folder(tmp_path: Path) -> None:
    from gatetrace.city import City
    from gatetrace.wind.library import build_library

    city = City(buildings=(), size_m=160.0, name="parts-test")
    out = tmp_path / "lib.npz"
    kw = {"heightmap": (box_heightmap(), 2.0), "max_steps": 30}

    def stop(*_args) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # in the first direction, before a checkpoint
        build_library(city, SMALL, 2, out, progress=stop, **kw)
    assert list(tmp_path.iterdir()) == []  # an empty lib.npz.parts was left behind
    with pytest.raises(KeyboardInterrupt):  # after the first direction: kept, to resume
        build_library(city, SMALL, 2, out, on_direction=stop, **kw)
    assert [p.name[:6] for p in (tmp_path / "lib.npz.parts").iterdir()] == ["dir000"]


def _solved_angles(monkeypatch) -> list[float]:
    """Record the directions a build solves (and does not read from a finished part)."""
    import gatetrace.wind.library as library

    solved: list[float] = []
    real = library.solve_direction

    def solve(lat, angle, **kw):
        solved.append(angle)
        return real(lat, angle, **kw)

    monkeypatch.setattr(library, "solve_direction", solve)
    return solved


def test_parts_solved_by_another_version_are_solved_again(tmp_path: Path, monkeypatch) -> None:
    import gatetrace.wind.library as library
    from gatetrace.city import City

    city = City(buildings=(), size_m=160.0, name="parts-test")
    out = tmp_path / "lib.npz"
    kw = {"heightmap": (box_heightmap(), 2.0), "max_steps": 30, "keep_parts": True}
    ref = library.build_library(city, SMALL, 2, out, **kw)
    solved = _solved_angles(monkeypatch)
    said: list[str] = []
    library.build_library(city, SMALL, 2, out, say=said.append, **kw)
    assert solved == [] and said == []  # this version's parts are reused, without a word
    # parts of another version (whose solver may differ) are solved again, each with a line
    monkeypatch.setattr(library, "__version__", "9.9.9")
    again = library.build_library(city, SMALL, 2, out, say=said.append, **kw)
    assert solved == [0.0, 180.0] and len(said) == 2
    assert f"gatetrace {ref.meta['package_version']}" in said[0] and "9.9.9" in said[0]
    np.testing.assert_array_equal(again.mean, ref.mean)
    assert again.meta["package_version"] == "9.9.9"
    # a part of a version that recorded none is stale too; --partial leaves it out
    key = library.library_key(city.digest(), SMALL, 2)
    part = tmp_path / "lib.npz.parts" / f"dir001_{key}.npz"
    with np.load(part) as z:
        arrays = {k: z[k] for k in z.files if k != "package_version"}
    np.savez(part, **arrays)
    said.clear()
    partial = library.assemble_parts(
        city, SMALL, 2, out, heightmap=kw["heightmap"], say=said.append
    )
    assert partial.num_directions == 1
    assert len(said) == 1 and "direction 2/2 (180°)" in said[0] and "no version" in said[0]
    solved.clear()
    said.clear()
    library.build_library(city, SMALL, 2, out, say=said.append, **kw)
    assert solved == [180.0] and len(said) == 1 and "no version" in said[0]


def test_a_state_checkpoint_of_another_version_starts_the_direction_over(
    tmp_path: Path, monkeypatch, small_lattice, reference_run
) -> None:
    import gatetrace.wind.solver as solver

    lat = small_lattice
    ckpt = tmp_path / "state.npz"
    steps: list[int] = []

    def interrupt(step: int, planned: int, residual: float) -> None:
        steps.append(step)
        if len(steps) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        solve_direction(
            lat, 30.0, checkpoint=ckpt, progress=interrupt, max_steps=300, checkpoint_every_s=0
        )
    first = steps[0]
    monkeypatch.setattr(solver, "__version__", "9.9.9")
    steps.clear()
    said: list[str] = []
    again = solve_direction(
        lat, 30.0, checkpoint=ckpt, progress=lambda s, p, r: steps.append(s), max_steps=300,
        say=said.append,
    )  # fmt: skip
    assert steps[0] == first  # started over, not resumed from the second report
    np.testing.assert_array_equal(again.mean, reference_run(300).mean)
    assert len(said) == 1 and "9.9.9" in said[0] and "starts over" in said[0]


def test_a_finished_build_removes_only_its_own_parts(tmp_path: Path) -> None:
    from gatetrace.city import City
    from gatetrace.wind.library import build_library, library_key

    city = City(buildings=(), size_m=160.0, name="parts-test")
    out = tmp_path / "lib.npz"
    kw = {"heightmap": (box_heightmap(), 2.0), "max_steps": 30}
    parts = tmp_path / "lib.npz.parts"

    def stop(*_args) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # a 4-direction build of the same file, unfinished
        build_library(city, SMALL, 4, out, on_direction=stop, **kw)
    other = sorted(p.name for p in parts.iterdir())
    assert other == [f"dir000_{library_key(city.digest(), SMALL, 4)}.npz"]
    build_library(city, SMALL, 2, out, **kw)  # another direction set, beside it, finished
    assert sorted(p.name for p in parts.iterdir()) == other
    build_library(city, SMALL, 4, out, **kw)  # the last build: the folder goes too
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lib.npz"]


def test_a_finished_build_removes_its_own_leftover_temporaries(tmp_path: Path) -> None:
    """A build killed while writing a part leaves the part's temporary file; the finished
    build removes it with its parts (as it did when it removed the whole folder), and the
    temporaries of another build's parts stay."""
    from gatetrace.city import City
    from gatetrace.wind.library import build_library, library_key

    city = City(buildings=(), size_m=160.0, name="parts-test")
    out = tmp_path / "lib.npz"
    parts = tmp_path / "lib.npz.parts"
    parts.mkdir()
    own, other = (library_key(city.digest(), SMALL, d) for d in (2, 4))
    (parts / f".dir001_{own}.npz.k3j2h_7q.tmp").write_bytes(b"cut short")
    (parts / f".state000_{own}.npz.x9q0w1e2.tmp").write_bytes(b"cut short")
    (parts / f".dir000_{other}.npz.p0w4r5t6.tmp").write_bytes(b"being written")
    build_library(city, SMALL, 2, out, heightmap=(box_heightmap(), 2.0), max_steps=30)
    assert [p.name for p in parts.iterdir()] == [f".dir000_{other}.npz.p0w4r5t6.tmp"]


@pytest.mark.skipif(sys.platform == "win32", reason="file locks are POSIX flock here")
def test_a_finished_build_keeps_a_temporary_a_live_writer_holds(tmp_path: Path) -> None:
    """A temporary of one of the build's own parts that a live writer holds locked (a build of
    the same settings running beside it) is not removed under that writer."""
    from gatetrace._io import lock_temporary
    from gatetrace.city import City
    from gatetrace.wind.library import build_library, library_key

    city = City(buildings=(), size_m=160.0, name="parts-test")
    out = tmp_path / "lib.npz"
    parts = tmp_path / "lib.npz.parts"
    parts.mkdir()
    key = library_key(city.digest(), SMALL, 2)
    live = parts / f".dir001_{key}.npz.abcd1234.tmp"
    live.write_bytes(b"being written")
    fd = lock_temporary(live)
    try:
        build_library(city, SMALL, 2, out, heightmap=(box_heightmap(), 2.0), max_steps=30)
        assert [p.name for p in parts.iterdir()] == [live.name]
    finally:
        os.close(fd)


def test_the_wind_commands_defaults_are_the_solver_and_library_defaults() -> None:
    """The CLI restates them so that it imports no numba before a command runs; a default
    changed on one side only would have `wind show` look for another library than `wind build`
    caches."""
    import inspect

    from gatetrace.commands import wind as W
    from gatetrace.wind.library import build_library, load_library

    assert (W.DEFAULT_RESOLUTION, W.DEFAULT_U_TOP) == (SolverConfig.resolution, SolverConfig.u_top)
    for f in (build_library, load_library):
        assert inspect.signature(f).parameters["num_directions"].default == W.DEFAULT_DIRECTIONS


def _signal_in_step(monkeypatch, at_step: int, sig: int) -> list[int]:
    """Send ``sig`` to this process from inside the ``at_step``-th kernel step of the next run
    (after the streaming, before the step's boundaries and its count: a KeyboardInterrupt
    raised there would leave a state of no step); returns the list of steps streamed."""
    import signal

    from gatetrace.wind import solver

    real = solver.K.step
    streamed: list[int] = []

    def step(*args) -> None:
        real(*args)
        streamed.append(len(streamed) + 1)
        if len(streamed) == at_step:
            signal.raise_signal(sig)

    monkeypatch.setattr(solver.K, "step", step)
    return streamed


@contextlib.contextmanager
def _ctrl_c_raises():
    """SIGINT as Python sets it by default (a KeyboardInterrupt), whatever this process was
    given: a shell's background job starts with SIGINT ignored, which the solver leaves so."""
    import signal

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _saved_step(ckpt: Path) -> int:
    with np.load(ckpt, allow_pickle=False) as z:
        return int(z["step"])


@pytest.mark.parametrize(
    ("sig_name", "at_step"),
    [("SIGINT", 123), ("SIGTERM", 305)],  # in the spin-up; mid-window, between samples
)
def test_a_signal_mid_step_saves_the_state_of_that_step_and_the_run_resumes_exactly(
    tmp_path: Path, monkeypatch, small_lattice, reference_run, sig_name: str, at_step: int
) -> None:
    """Ctrl-C or SIGTERM (as the command line handles it: raised where the program is) waits
    for the end of the step it comes in; that step's state is saved, however long ago the last
    periodic checkpoint was, and the run resumed from it ends as the uninterrupted one (500
    steps: the spin-up is 250, windows of 110)."""
    import signal

    from gatetrace.cli import _terminate, _Terminated

    ref = reference_run(500)
    ckpt = tmp_path / "state.npz"
    sig = getattr(signal, sig_name)
    raised = KeyboardInterrupt if sig == signal.SIGINT else _Terminated
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        with _ctrl_c_raises(), monkeypatch.context() as m:
            _signal_in_step(m, at_step, sig)
            with pytest.raises(raised):
                solve_direction(
                    small_lattice, 30.0, checkpoint=ckpt, max_steps=500, checkpoint_every_s=1e9
                )
            assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        assert signal.getsignal(signal.SIGTERM) is _terminate  # (its handler is back)
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert _saved_step(ckpt) == at_step  # (no periodic checkpoint was due)
    resumed = solve_direction(small_lattice, 30.0, checkpoint=ckpt, max_steps=500)
    assert not ckpt.exists()
    assert resumed.steps == ref.steps and resumed.windows == ref.windows
    assert resumed.residual == ref.residual
    np.testing.assert_array_equal(resumed.mean, ref.mean)
    np.testing.assert_array_equal(resumed.rms, ref.rms)


def test_a_signal_in_the_step_that_converges_is_saved_converged(
    tmp_path: Path, monkeypatch
) -> None:
    """Ctrl-C in the step whose window made the run converge: the state is saved after that
    step, and the resumed run ends there as converged (it does not step on past the end of the
    uninterrupted run)."""
    import signal

    cfg = SolverConfig(**{**SMALL.to_dict(), "spinup_flowthroughs": 0.1,
                          "window_flowthroughs": 0.1, "min_windows": 2, "tol": 10.0})  # fmt: skip
    lat = build_lattice(box_heightmap(), 2.0, cfg)
    ref = solve_direction(lat, 0.0)
    assert ref.converged and ref.windows == 2
    ckpt = tmp_path / "state.npz"
    with _ctrl_c_raises(), monkeypatch.context() as m:
        _signal_in_step(m, ref.steps, signal.SIGINT)
        with pytest.raises(KeyboardInterrupt):
            solve_direction(lat, 0.0, checkpoint=ckpt, checkpoint_every_s=1e9)
    assert _saved_step(ckpt) == ref.steps
    resumed = solve_direction(lat, 0.0, checkpoint=ckpt)
    assert resumed.converged and resumed.steps == ref.steps and resumed.windows == ref.windows
    assert resumed.residual == ref.residual
    np.testing.assert_array_equal(resumed.mean, ref.mean)
    np.testing.assert_array_equal(resumed.rms, ref.rms)


def test_a_signal_without_a_checkpoint_file_stops_the_run_at_the_end_of_the_step(
    monkeypatch, small_lattice
) -> None:
    """Without a checkpoint file nothing is saved; the interrupt still comes, at the end of
    the step (no later one is streamed), with the handler as it was."""
    import signal

    streamed = _signal_in_step(monkeypatch, 40, signal.SIGINT)
    with _ctrl_c_raises():
        with pytest.raises(KeyboardInterrupt):
            solve_direction(small_lattice, 30.0, max_steps=300)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert streamed[-1] == 40


@settings(max_examples=3, deadline=None)
@given(at_step=st.integers(min_value=1, max_value=299))
def test_a_run_interrupted_in_any_step_resumes_to_the_uninterrupted_result(
    small_lattice, reference_run, at_step: int
) -> None:
    """Wherever in a step the interrupt lands, the saved state is that of the step's end and
    the resumed run equals the uninterrupted one (300 steps: spin-up and averaging)."""
    import signal
    import tempfile

    ref = reference_run(300)
    with (
        tempfile.TemporaryDirectory() as tmp,
        _ctrl_c_raises(),
        pytest.MonkeyPatch.context() as m,
    ):
        ckpt = Path(tmp) / "state.npz"
        _signal_in_step(m, at_step, signal.SIGINT)
        with pytest.raises(KeyboardInterrupt):
            solve_direction(
                small_lattice, 30.0, checkpoint=ckpt, max_steps=300, checkpoint_every_s=1e9
            )
        m.undo()
        assert _saved_step(ckpt) == at_step
        resumed = solve_direction(small_lattice, 30.0, checkpoint=ckpt, max_steps=300)
    assert resumed.steps == ref.steps and resumed.residual == ref.residual
    np.testing.assert_array_equal(resumed.mean, ref.mean)
    np.testing.assert_array_equal(resumed.rms, ref.rms)


def test_a_lattice_too_coarse_for_the_buildings_names_one_that_keeps_them() -> None:
    """The refusal gave the change of the built-up area and its limit, not what to set: it now
    names a finer spacing, which builds."""
    import re

    hm = np.zeros((80, 80))
    hm[::10, :] = 30.0
    with pytest.raises(GatetraceError) as err:
        build_lattice(hm, 2.0, SMALL)
    said = str(err.value)
    found = re.search(r"a lattice of ([0-9.]+) m keeps it within the limit", said)
    assert found, said
    finer = float(found.group(1))
    assert 2.0 <= finer < SMALL.resolution
    build_lattice(hm, 2.0, dataclasses.replace(SMALL, resolution=finer))  # (builds: no error)
    one_cell = np.zeros((80, 80))
    one_cell[40, 40] = 30.0  # (one 2 m cell of the map: of the spacings tried, only the map's own)
    with pytest.raises(GatetraceError, match="a lattice of 2 m keeps it within the limit"):
        build_lattice(one_cell, 2.0, dataclasses.replace(SMALL, resolution=3.0))
    mottled = (np.random.default_rng(0).random((80, 80)) < 0.3) * 30.0
    exact = dataclasses.replace(SMALL, resolution=3.0, max_footprint_error=0.0)
    with pytest.raises(GatetraceError, match="no lattice down to the height map's own 2 m keeps"):
        build_lattice(mottled, 2.0, exact, size=170.0)  # (no spacing samples it exactly)


def test_wind_build_refuses_a_step_limit_of_no_step_and_leaves_nothing(
    tmp_path: Path, capsys
) -> None:
    """``--max-flowthroughs 1e-9`` ran no step and stored the initial state (the inflow
    profile) as the solved field of every direction."""
    from gatetrace.cli import main

    out = tmp_path / "lib.npz"
    args = ["wind", "build", "--city", "small", "--directions", "2", "--out", str(out)]
    assert main([*args, "--max-flowthroughs", "1e-9"]) == 2
    err = capsys.readouterr().err
    assert "max_flowthroughs 1e-09 gives no lattice step (a flow-through is " in err, err
    assert list(tmp_path.iterdir()) == []
