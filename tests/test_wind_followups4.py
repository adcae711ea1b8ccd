"""Follow-ups on the wind runtime and the ``gatetrace wind`` commands."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from gatetrace.cli import main
from gatetrace.errors import GatetraceError
from gatetrace.wind.library import FORMAT_VERSION, FieldLibrary
from gatetrace.wind.solver import SolverConfig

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


N, NZ, DX = 8, 6, 10.0  # nodes across, node layers, node spacing in m: an 80 m square


def toy_library() -> FieldLibrary:
    """Two directions of a wind of speed 1 blowing towards each over an 80 m square."""
    mean = np.zeros((2, 3, N, N, NZ), np.float32)
    mean[0, 0], mean[1, 0] = 1.0, -1.0
    solid = np.zeros((N, N, NZ), np.uint8)
    solid[:, :, 0] = 1  # the ground layer
    mean[:, :, solid == 1] = 0.0
    meta = {
        "dx": DX,
        "city_size_m": N * DX,
        "ceiling_m": 40.0,
        "city_name": "toy",
        "format_version": FORMAT_VERSION,
        "solver": dataclasses.asdict(SolverConfig()),
    }
    rms = np.zeros((2, N, N, NZ), np.float32)
    return FieldLibrary(mean, rms, solid, np.array([0.0, 180.0]), meta)


@pytest.mark.parametrize(("shape", "res"), [((128, 128), 2.0), ((40, 40), 4.0), ((20, 40), 2.0)])
def test_a_picture_height_map_that_does_not_cover_the_librarys_square_is_refused(
    tmp_path: Path, shape: tuple[int, int], res: float
) -> None:
    """plot_field read any height map by the library's coordinates: another city's (or another
    cell size's) outlined its buildings over this library's wind, where the field wind refuses
    the same map."""
    from gatetrace.wind.plot import plot_field

    out = tmp_path / "w.png"
    tower = np.zeros(shape)
    tower[:5, :5] = 50.0
    with pytest.raises(
        GatetraceError, match=r"wind picture height map covers .* not the library's 80 m"
    ):
        plot_field(toy_library(), 0.0, 25.0, out, tower, res)
    assert not out.exists()
    # the map of the square (its last cell past the edge, as a city grid's may be) is drawn
    for ok_shape, ok_res in (((40, 40), 2.0), ((27, 27), 3.0)):
        stats = plot_field(toy_library(), 0.0, 25.0, out, np.zeros(ok_shape), ok_res)
        assert out.is_file() and stats["mean_speed"] == pytest.approx(1.0)


@pytest.mark.parametrize("ceiling", ["x", None, float("nan"), -5.0, 0, True])
def test_a_library_whose_ceiling_is_no_height_is_one_error_naming_it(
    tmp_path: Path, capsys, ceiling: object
) -> None:
    """The field wind and ``wind show`` read the library's ``ceiling_m`` for its zones: text or
    null was float()'s traceback, a NaN or negative ceiling a library without any zone."""
    lib = toy_library()
    lib.meta["ceiling_m"] = ceiling
    path = tmp_path / "lib.npz"
    lib.save(path)
    with pytest.raises(GatetraceError, match=r"ceiling_m .* is not a positive number of metres"):
        FieldLibrary.load(path)
    capsys.readouterr()
    assert main(["wind", "show", "--library", str(path), "--out", str(tmp_path / "w.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ceiling_m" in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "w.png").exists()
    # a library that records no ceiling is read with the 200 ft one, as before
    del lib.meta["ceiling_m"]
    lib.save(path)
    assert FieldLibrary.load(path).ceiling_m == 60.96


def test_a_numpy_direction_count_is_the_count_it_holds(tmp_path: Path, monkeypatch) -> None:
    """``load_library`` and ``build_library`` with ``np.int64(4)`` directions (of an arange, an
    array of counts) were json's TypeError ("Object of type int64 is not JSON serializable")
    from the cache key, where 4 is a valid count."""
    from gatetrace.city.manhattan import builtin_city
    from gatetrace.wind.library import library_key, load_library

    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path))
    small, cfg = builtin_city("small"), SolverConfig(resolution=15.0)
    assert library_key(small.digest(), cfg, np.int64(4)) == library_key(small.digest(), cfg, 4)
    with pytest.raises(GatetraceError, match=r"no wind field library .* \(all 4 directions\)"):
        load_library(small, cfg, np.int64(4), build_if_missing=False)


def test_wind_options_take_numpy_numbers_as_the_numbers_they_hold() -> None:
    """make_wind_model refused NumPy numbers that FieldWind itself takes ("field wind option
    zone_factor must be a number, got np.float32(1.2)", "directions must be a whole number in
    [2, 360], got np.int64(24)"; a uniform wind's zone_gain the same), while np.True_ was taken
    for gusts."""
    from gatetrace.city.manhattan import builtin_city
    from gatetrace.wind.factory import make_wind_model
    from gatetrace.wind.field import check_field_options
    from gatetrace.wind.schedule import WindScheduleConfig

    cfg, directions = check_field_options(
        "field", {"directions": np.int64(12), "resolution": np.float32(15.0)}
    )
    assert (cfg.resolution, directions) == (15.0, 12) and type(directions) is int
    sched = WindScheduleConfig(mode="fixed", speed_mps=4.0, random_initial=False)
    kw = {"city": builtin_city("manhattan"), "num_envs": 1, "schedule": sched, "horizon_s": 10.0}
    field = make_wind_model(
        "field",
        options={
            "directions": np.int64(24),
            "zone_factor": np.float32(1.5),
            "gusts": np.True_,
            "gust_scale": np.int64(2),
            "grid_res": np.float32(2.0),
        },
        **kw,
    )
    assert (field.gusts, field.gust_scale, field.library.num_directions) == (True, 2.0, 24)
    uniform = make_wind_model(
        "uniform", options={"zones": [[50.0, 50.0, 30.0]], "zone_gain": np.float32(2.0)}, **kw
    )
    uniform.reset(np.array([0]), np.array([1], dtype=np.uint64))
    out = [np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1, np.int64), np.zeros(1)]
    uniform.sample(np.array([[50.0, 50.0, 10.0]]), np.zeros(1), *out, np.zeros(1, np.int64))
    np.testing.assert_allclose(out[0], 2.0 * out[1])  # inside the disc: twice the global wind
    for kind, options, word in (
        ("field", {"zone_factor": np.bool_(True)}, "zone_factor"),
        ("field", {"directions": np.float64(24.0)}, "directions"),
        ("uniform", {"zone_gain": np.bool_(True)}, "zone_gain"),
    ):
        with pytest.raises(GatetraceError, match=word):
            make_wind_model(kind, options=options, **kw)


def test_the_detours_depth_scale_is_one_constant_of_both_wind_models() -> None:
    """The uniform wind restated the zones' 20 m depth scale of the closeness (the detour
    penalty's) as its own constant, so the two wind models could drift apart."""
    import gatetrace.wind.uniform as uniform
    import gatetrace.wind.zones as zones

    assert uniform.ZONE_DEPTH_SCALE_M is zones.ZONE_DEPTH_SCALE_M == 20.0


def test_a_picture_height_map_given_as_nested_lists_is_read_as_an_array(tmp_path: Path) -> None:
    """A height map of nested lists passed the picture's shape check and was an AttributeError
    ('list' object has no attribute 'shape') where it was read; lists that hold no numbers
    were the same."""
    from gatetrace.wind.plot import plot_field

    out = tmp_path / "w.png"
    heights = [[0.0] * 40 for _ in range(40)]
    for row in heights[:5]:
        row[:5] = [50.0] * 5  # a 10 m tower in the corner, drawn grey
    stats = plot_field(toy_library(), 0.0, 25.0, out, heights, 2.0)
    assert out.is_file() and stats["mean_speed"] == pytest.approx(1.0)
    for bad in ([["a"] * 40] * 40, [[0.0] * 40, [0.0] * 39]):
        with pytest.raises(GatetraceError, match=r"height map of numbers of metres"):
            plot_field(toy_library(), 0.0, 25.0, tmp_path / "x.png", bad, 2.0)
    assert not (tmp_path / "x.png").exists()
