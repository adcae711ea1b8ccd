"""Field library and the runtime field wind, on a small box city at a coarse lattice."""

from __future__ import annotations

import functools
import math
import tempfile
from pathlib import Path

import numba
import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.city import Building, City, build_grid
from gatetrace.errors import GatetraceError
from gatetrace.wind.field import FieldWind, lookup_field
from gatetrace.wind.library import FieldLibrary, build_library, library_key, load_library
from gatetrace.wind.schedule import WindScheduleConfig
from gatetrace.wind.solver import SolverConfig, inflow_profile

CFG = SolverConfig(
    resolution=10.0,
    margin=30.0,
    sponge=20.0,
    min_top=100.0,
    store_height=70.0,
    spinup_flowthroughs=0.5,
    max_flowthroughs=1.5,
)
DIRECTIONS = 8


_BOXES = [(96.0, 96.0, 136.0, 136.0, 40.0), (96.0, 152.0, 120.0, 176.0, 24.0)]
"""The box city's buildings: (x0, y0, x1, y1, height) in m."""


def box_city() -> City:
    """A 240 m square: a 40 m tower in the middle, a 24 m block beside it, open edges."""
    return City(
        buildings=tuple(Building(shapely.box(*b[:4]), b[4]) for b in _BOXES),
        size_m=240.0,
        name="wind-test-box",
    )


@pytest.fixture(scope="module")
def city() -> City:
    return box_city()


@functools.cache
def small_library() -> FieldLibrary:
    """The box city's library, solved once per test session (shared with the surrogate tests
    and the city picture test). On its tiny lattice numba's parallel kernels lose to one thread
    several times over (a barrier per step; worse on a loaded machine), and the library is the
    same to the bit at any thread count: it is solved on one."""
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "lib.npz"
            build_library(box_city(), CFG, DIRECTIONS, out)
            return FieldLibrary.load(out)
    finally:
        numba.set_num_threads(threads)


@pytest.fixture(scope="module")
def library() -> FieldLibrary:
    return small_library()


def field_wind(library: FieldLibrary, city: City, n: int = 4, **kw) -> FieldWind:
    grid = build_grid(city, 2.0)
    sched = WindScheduleConfig(
        mode="fixed",
        speed_mps=kw.pop("speed", 5.0),
        random_initial=False,
        random_direction=False,
        direction_deg=kw.pop("direction", 0.0),
    )
    return FieldWind(library, grid.height, grid.res, n, sched, 60.0, **kw)


def test_no_nan_for_every_direction(library: FieldLibrary) -> None:
    assert library.mean.shape[0] == DIRECTIONS
    assert np.all(np.isfinite(library.mean))
    assert np.all(np.isfinite(library.rms))
    assert library.rms.min() >= 0


def test_metadata(library: FieldLibrary, city: City) -> None:
    m = library.meta
    assert m["city_digest"] == city.digest()
    assert m["key"] == library_key(city.digest(), CFG, DIRECTIONS)
    assert m["solver"]["resolution"] == CFG.resolution
    assert m["dx"] == pytest.approx(10.0)
    assert len(m["directions"]) == DIRECTIONS
    assert "package_version" in m


def test_zero_inside_buildings(library: FieldLibrary) -> None:
    solid = library.solid.astype(bool)
    assert solid[:, :, 0].all()
    assert solid[11, 11, 1:5].all()  # the tower's centre column below 40 m
    assert not solid[11, 11, 5:].any()
    assert np.all(library.mean[:, :, solid] == 0)


def test_far_field_matches_inflow_profile(library: FieldLibrary) -> None:
    # Wind towards east (direction 0): the upwind edge strip x < 24 m, away from the buildings'
    # lateral extent, sees the undisturbed boundary layer.
    z = library.z_levels()
    prof = inflow_profile(z, CFG)
    u = library.mean[0]
    for j in (0, 1, 22, 23):
        for k in range(2, library.mean.shape[-1] - 1):
            assert u[0, 1, j, k] == pytest.approx(prof[k], rel=0.12), (j, k)
            assert abs(u[1, 1, j, k]) < 0.08 * prof[k]
            assert abs(u[2, 1, j, k]) < 0.08 * prof[k]


def test_mean_field_is_nearly_divergence_free(library: FieldLibrary) -> None:
    dx = library.dx
    solid = library.solid.astype(bool)
    # Nodes whose 6 neighbours are fluid, below the top stored layer.
    ok = ~solid
    for ax in range(3):
        for s in (1, -1):
            ok &= ~np.roll(solid, s, axis=ax)
    ok[[0, -1], :, :] = ok[:, [0, -1], :] = False
    ok[:, :, [0, -1]] = False
    for d in range(DIRECTIONS):
        u = library.mean[d].astype(np.float64)
        div = sum(np.gradient(u[a], dx, axis=a) for a in range(3))
        speed = np.sqrt((u**2).sum(0))
        rel = np.abs(div[ok]).mean() * dx / speed[ok].mean()
        assert rel < 0.05, (d, rel)


def test_building_makes_a_wake(library: FieldLibrary) -> None:
    # Behind the tower (east of it for an east wind) the speed at 20 m is well below the
    # speed beside it in the free stream.
    u = library.mean[0]
    k = 3  # z = 25 m
    speed = np.sqrt((u[:, :, :, k] ** 2).sum(0))
    wake = speed[14:16, 10:13].mean()
    free = speed[14:16, 0:2].mean()
    assert wake < 0.6 * free


def test_lookup_at_nodes_returns_stored_values(library: FieldLibrary) -> None:
    field = np.ascontiguousarray(np.moveaxis(library.mean, 1, -1))
    dx = library.dx
    rng = np.random.default_rng(0)
    n, nz = field.shape[1], field.shape[3]
    idx = np.column_stack(
        [rng.integers(0, n, 200), rng.integers(0, n, 200), rng.integers(0, nz, 200)]
    )
    pos = np.column_stack([(idx[:, 0] + 0.5) * dx, (idx[:, 1] + 0.5) * dx, (idx[:, 2] - 0.5) * dx])
    for d in (0, 3):
        got = lookup_field(field, dx, float(d), pos)
        want = field[d, idx[:, 0], idx[:, 1], idx[:, 2]]
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


@given(st.floats(0.0, 8.0), st.floats(1e-4, 1e-3))
def test_direction_blending_is_continuous(library: FieldLibrary, a: float, eps: float) -> None:
    field = np.ascontiguousarray(np.moveaxis(library.mean, 1, -1))
    pos = np.array([[60.0, 60.0, 30.0], [150.0, 120.0, 12.0], [20.0, 200.0, 50.0]])
    lo = lookup_field(field, library.dx, a, pos)
    hi = lookup_field(field, library.dx, a + eps, pos)
    # Linear in angle between neighbours: the change is at most eps × the largest jump.
    jump = np.abs(np.diff(np.concatenate([field, field[:1]]), axis=0)).max()
    assert np.abs(hi - lo).max() <= eps * jump + 1e-6


def test_blend_midway_is_the_average(library: FieldLibrary) -> None:
    field = np.ascontiguousarray(np.moveaxis(library.mean, 1, -1))
    pos = np.array([[60.0, 60.0, 30.0], [150.0, 120.0, 12.0]])
    mid = lookup_field(field, library.dx, 2.5, pos)
    avg = 0.5 * (
        lookup_field(field, library.dx, 2.0, pos) + lookup_field(field, library.dx, 3.0, pos)
    )
    np.testing.assert_allclose(mid, avg, rtol=1e-6, atol=1e-7)
    wrap = lookup_field(field, library.dx, 7.5, pos)
    avg = 0.5 * (
        lookup_field(field, library.dx, 7.0, pos) + lookup_field(field, library.dx, 0.0, pos)
    )
    np.testing.assert_allclose(wrap, avg, rtol=1e-6, atol=1e-7)


def _sample(model: FieldWind, pos: np.ndarray, t: np.ndarray, env_ids: np.ndarray | None = None):
    m = pos.shape[0]
    out = dict(
        wind=np.zeros((m, 3)), glob=np.zeros((m, 3)), zone=np.zeros(m, np.int64),
        close=np.zeros(m), near=np.zeros(m, np.int64),
    )  # fmt: skip
    model.sample(pos, t, out["wind"], out["glob"], out["zone"], out["close"], out["near"],
                 env_ids=env_ids)  # fmt: skip
    return out


def test_field_wind_scales_with_speed_and_zeroes_buildings(library: FieldLibrary, city: City):
    pos = np.array([[116.0, 116.0, 20.0], [30.0, 30.0, 30.0], [200.0, 100.0, 10.0], [5, 5, -1.0]])
    t = np.zeros(4)
    seeds = np.arange(4, dtype=np.uint64)
    slow = field_wind(library, city)
    slow.reset(np.arange(4), seeds)
    a = _sample(slow, pos, t)
    fast = field_wind(library, city, speed=10.0)
    fast.reset(np.arange(4), seeds)
    b = _sample(fast, pos, t)
    assert np.all(a["wind"][0] == 0) and np.all(a["wind"][3] == 0)  # in the tower, underground
    np.testing.assert_allclose(b["wind"], 2.0 * a["wind"])
    np.testing.assert_allclose(a["glob"][:, 0], 5.0)
    assert a["wind"][1, 0] > 0
    assert np.abs(a["wind"]).max() <= slow.max_speed


def test_zones_are_valid_and_move_with_the_wind(library: FieldLibrary, city: City) -> None:
    model = field_wind(library, city, zone_factor=1.05)
    z = model.zones
    assert z.zone.max() < 64
    assert z.closeness.min() >= 0 and z.closeness.max() <= 1
    inside = z.zone >= 0
    assert inside.any(), "expected some strong-wind nodes around the tower"
    assert np.array_equal(z.near[inside], z.zone[inside])
    assert np.all(z.closeness[~inside] == 0)
    assert np.all(z.zone[:, library.solid.astype(bool)] < 0)
    assert not np.array_equal(inside[0], inside[DIRECTIONS // 2])  # zones move with the wind
    # Sampled ids agree with the grid of the nearest direction.
    m = 500
    rng = np.random.default_rng(1)
    pos = np.column_stack([rng.uniform(0, 240, m), rng.uniform(0, 240, m), rng.uniform(1, 60, m)])
    model.reset(np.arange(4), np.arange(4, dtype=np.uint64))
    big = field_wind(library, city, n=m, zone_factor=1.05)
    big.reset(np.arange(m), np.arange(m, dtype=np.uint64))
    out = _sample(big, pos, np.zeros(m))
    assert np.all((out["zone"] < 0) | (out["near"] == out["zone"]))
    assert np.all((out["close"] >= 0) & (out["close"] <= 1))
    assert np.all(out["close"][out["zone"] < 0] == 0)


def test_near_zone_reaches_solid_nodes_beside_a_zone() -> None:
    # a strong street (speed 2) along a solid wall, calm elsewhere: the wall's nodes next to the
    # zone carry its id as "near", since a drone in the open beside the wall can be nearest to
    # one of them, and a −1 there would read as leaving the zone's vicinity
    from gatetrace.wind.zones import compute_zones

    n, nz, dx = 16, 5, 10.0
    solid = np.zeros((n, n, nz), np.uint8)
    solid[:, :, 0] = 1  # ground
    solid[8:, :, 1:3] = 1  # a 20 m block over half the square
    mean = np.zeros((1, 3, n, n, nz), np.float32)
    mean[0, 0, 6:8, :, 1:3] = 2.0  # the street beside the block
    z = compute_zones(mean, solid, dx, n * dx, ceiling=40.0, factor=1.2, approach_margin_m=10.0)
    zid = z.zone[0, 7, 8, 1]
    assert zid >= 0
    assert z.near[0, 8, 8, 1] == zid  # the wall node beside the street
    assert z.zone[0, 8, 8, 1] == -1 and z.closeness[0, 8, 8, 1] == 0.0  # but never inside
    assert z.near[0, 14, 8, 1] == -1  # deep in the block, beyond the margin


def test_gusts_are_seeded_and_have_dryden_intensity(library: FieldLibrary, city: City) -> None:
    m = 2000
    pos = np.tile([[30.0, 30.0, 40.0]], (m, 1))
    models = [field_wind(library, city, n=m, gusts=True) for _ in range(2)]
    calm = field_wind(library, city, n=m)
    outs = []
    for model in [*models, calm]:
        model.reset(np.arange(m), np.arange(m, dtype=np.uint64) * 7 + 1)
        for step in range(5):
            out = _sample(model, pos, np.full(m, 0.5 * step))
        outs.append(out["wind"])
    np.testing.assert_array_equal(outs[0], outs[1])
    gust = outs[0] - outs[2]
    from gatetrace.wind.gusts import dryden_low_altitude

    w20 = 5.0 * models[0].w20_ratio
    _, _, s_uv, s_w = dryden_low_altitude(40.0, w20)
    assert gust[:, 0].std() == pytest.approx(s_uv, rel=0.1)
    assert gust[:, 2].std() == pytest.approx(s_w, rel=0.1)


def test_the_runtime_wind_does_not_read_the_stored_fluctuation(
    library: FieldLibrary, city: City
) -> None:
    # docs/wind.md: the library's rms is stored, but the gusts are the Dryden model's
    m = 16
    rng = np.random.default_rng(5)
    pos = np.column_stack([rng.uniform(0, 240, m), rng.uniform(0, 240, m), rng.uniform(1, 60, m)])
    louder = FieldLibrary(
        library.mean, 4 * library.rms + 1, library.solid, library.angles_deg, library.meta
    )
    winds = []
    for lib in (library, louder):
        model = field_wind(lib, city, n=m, gusts=True)
        model.reset(np.arange(m), np.arange(m, dtype=np.uint64) + 3)
        winds.append([_sample(model, pos, np.full(m, 0.5 * k))["wind"] for k in range(3)])
    np.testing.assert_array_equal(winds[0], winds[1])


def test_batched_rows_equal_single_drones(library: FieldLibrary, city: City) -> None:
    m = 6
    rng = np.random.default_rng(2)
    pos = np.column_stack([rng.uniform(0, 240, m), rng.uniform(0, 240, m), rng.uniform(1, 60, m)])
    seeds = np.arange(m, dtype=np.uint64) + 11
    batch = field_wind(library, city, n=m, gusts=True)
    sched = WindScheduleConfig(mode="random_walk")
    grid = build_grid(city, 2.0)
    batch = FieldWind(library, grid.height, grid.res, m, sched, 120.0, gusts=True)
    batch.reset(np.arange(m), seeds)
    full = _sample(batch, pos, np.full(m, 40.0))
    for r in range(m):
        one = FieldWind(library, grid.height, grid.res, 1, sched, 120.0, gusts=True)
        one.reset(np.array([0]), seeds[r : r + 1])
        out = _sample(one, pos[r : r + 1], np.array([40.0]))
        np.testing.assert_array_equal(out["wind"][0], full["wind"][r])


@pytest.mark.parametrize("count", [2.5, "24", True, 0, 361])
def test_a_direction_count_that_is_no_whole_number_in_range_is_one_error(
    city: City, tmp_path: Path, count: object
) -> None:
    """build_library(num_directions=2.5) solved 3 directions 144° apart (np.arange(2.5)) into
    a library keyed as of 2.5 directions; "24" was a TypeError from the comparison."""
    with pytest.raises(GatetraceError, match="wind directions must be a whole number in"):
        build_library(city, CFG, count, tmp_path / "lib.npz")  # type: ignore[arg-type]
    assert not any(tmp_path.iterdir())


def test_load_library_checks_the_city(library: FieldLibrary, city: City, tmp_path: Path) -> None:
    path = tmp_path / "lib.npz"
    library.save(path)
    assert load_library(city, CFG, DIRECTIONS, path).meta["city_digest"] == city.digest()
    other = City(buildings=(Building(shapely.box(10, 10, 50, 50), 30.0),), size_m=240.0)
    with pytest.raises(GatetraceError, match="another digest") as err:
        load_library(other, CFG, DIRECTIONS, path)
    # both cities named: the library's and the one it is used with (it named the first only)
    assert f"built for city {city.name!r}, not for {other.name!r}" in str(err.value)
    edited = City(buildings=other.buildings, size_m=240.0, name=city.name)
    with pytest.raises(GatetraceError, match=f"another form of city {city.name!r}"):
        load_library(edited, CFG, DIRECTIONS, path)
    with pytest.raises(GatetraceError, match="wind build"):
        load_library(other, CFG, DIRECTIONS, build_if_missing=False)
    assert library_key(other.digest(), CFG, DIRECTIONS) != library_key(
        city.digest(), CFG, DIRECTIONS
    )


def test_bad_field_options_are_refused(library: FieldLibrary, city: City) -> None:
    with pytest.raises(GatetraceError, match="zone_factor"):
        field_wind(library, city, zone_factor=0.0)
    with pytest.raises(GatetraceError, match="gust_scale"):
        field_wind(library, city, gust_scale=-1.0)
    # made in Python, not through make_field_wind's option check: TypeErrors from the range
    # comparisons, and gusts "false" on
    for kw, want in (
        ({"zone_factor": "1.2"}, "zone_factor must be a number"),
        ({"approach_margin_m": None}, "approach_margin_m must be a number"),
        ({"gust_scale": [1.0]}, "gust_scale must be a number"),
        ({"gusts": "false"}, "gusts must be true or false"),
    ):
        with pytest.raises(GatetraceError, match=want):
            field_wind(library, city, **kw)


@pytest.mark.parametrize("res", [0.0, -2.0, math.nan, math.inf, True, "2"])
def test_a_height_map_cell_size_that_is_no_length_is_refused(
    library: FieldLibrary, city: City, res: object
) -> None:
    """``height_res`` 0 put every position in the height map's last cell (x / 0 = inf, clamped)
    and a negative, NaN or infinite one in its first: the buildings no longer blocked the wind,
    and nothing said so."""
    grid = build_grid(city, 2.0)
    with pytest.raises(GatetraceError, match=r"height_res .* must be a finite number of metres"):
        FieldWind(library, grid.height, res, 1, WindScheduleConfig(), 60.0)
    with pytest.raises(GatetraceError, match=r"height must be a \[hx, hy\] height map"):
        FieldWind(library, grid.height.ravel(), grid.res, 1, WindScheduleConfig(), 60.0)


@pytest.mark.parametrize(
    ("option", "value", "want"),
    [
        ("gusts", "false", "true or false"),  # was silently on: bool('false') is True
        ("build_if_missing", 0, "true or false"),
        ("zone_factor", "1.2", "a number"),  # these were TypeErrors from a comparison
        ("approach_margin_m", None, "a number"),
        ("gust_scale", [1.0], "a number"),
        ("grid_res", "a", "a number"),  # a ValueError from float()
        ("library", 5, "a file path"),  # a TypeError from np.load
    ],
)
def test_field_wind_options_of_the_wrong_kind_are_one_error(
    city: City, option: str, value: object, want: str
) -> None:
    from gatetrace.wind.factory import make_wind_model
    from gatetrace.wind.field import check_field_options

    with pytest.raises(GatetraceError, match=f"field wind option {option} must be {want}"):
        check_field_options("field", {option: value})
    with pytest.raises(GatetraceError, match=f"wind option {option} must be {want}"):
        make_wind_model(
            "surrogate", city=city, num_envs=1, schedule=WindScheduleConfig(), horizon_s=10.0,
            options={"model": "none.pt", option: value},
        )  # fmt: skip
    check_field_options("field", {"gusts": np.True_, "zone_factor": 2, "library": Path("x")})


def test_max_speed_bounds_the_flight_layer(library: FieldLibrary, city: City) -> None:
    model = field_wind(library, city)
    zn = library.z_levels()
    top = np.sqrt((library.mean[..., zn <= 61 + library.dx] ** 2).sum(1)).max()
    assert model.max_speed == pytest.approx(model.schedule.max_speed * top)
    assert math.isfinite(model.max_speed)


def test_factory_makes_field_wind(library: FieldLibrary, city: City, tmp_path: Path) -> None:
    from gatetrace.wind.factory import make_wind_model

    path = tmp_path / "lib.npz"
    library.save(path)
    sched = WindScheduleConfig()
    model = make_wind_model(
        "field", city=city, num_envs=3, schedule=sched, horizon_s=60.0,
        options={"library": str(path), "gusts": True, "zone_factor": 1.1},
    )  # fmt: skip
    assert isinstance(model, FieldWind) and model.gusts
    model.reset(np.arange(3), np.arange(3, dtype=np.uint64))
    out = _sample(model, np.array([[30.0, 30.0, 30.0]] * 3), np.zeros(3))
    assert np.all(np.isfinite(out["wind"]))
    with pytest.raises(GatetraceError, match=r"unknown field wind option \['colour'\]"):
        make_wind_model(
            "field", city=city, num_envs=1, schedule=sched, horizon_s=60.0,
            options={"library": str(path), "colour": 1},
        )  # fmt: skip
    with pytest.raises(GatetraceError, match=r"unknown field wind options \['colour', 'size'\]"):
        make_wind_model(
            "field", city=city, num_envs=1, schedule=sched, horizon_s=60.0,
            options={"library": str(path), "colour": 1, "size": 2},
        )  # fmt: skip


def test_a_named_library_must_be_of_the_directions_and_resolution_named(
    library: FieldLibrary, city: City, tmp_path: Path
) -> None:
    from gatetrace.wind.factory import make_wind_model

    path = tmp_path / "lib.npz"
    library.save(path)

    def make(**options):
        return make_wind_model(
            "field", city=city, num_envs=1, schedule=WindScheduleConfig(), horizon_s=10.0,
            options={"library": str(path), **options},
        )  # fmt: skip

    # the settings of the file itself, or none: the file as it is
    assert make(directions=DIRECTIONS, resolution=CFG.resolution).library.num_directions == 8
    assert make().library.num_directions == DIRECTIONS
    with pytest.raises(GatetraceError, match="holds 8 directions, not the 4 of the option"):
        make(directions=4)  # was silently the 8 of the file
    with pytest.raises(GatetraceError, match=r"resolution of 10\.0 m, not the 5\.0 m"):
        make(resolution=5.0)


def test_one_drone_at_many_times(library: FieldLibrary, city: City) -> None:
    model = field_wind(library, city, n=1)
    model.reset(np.array([0]), np.array([5], dtype=np.uint64))
    m = 50
    ids = np.zeros(m, dtype=np.int64)
    pos = np.tile([[30.0, 30.0, 30.0]], (m, 1))
    out = [np.zeros((m, 3)), np.zeros((m, 3)), np.zeros(m, np.int64), np.zeros(m),
           np.zeros(m, np.int64)]  # fmt: skip
    model.sample(pos, np.linspace(0, 50, m), *out, env_ids=ids)
    assert np.all(np.isfinite(out[0])) and np.allclose(out[1][:, 0], 5.0)


def test_one_gusty_drone_at_many_times_is_stepped_through_them_in_order(
    library: FieldLibrary, city: City
) -> None:
    """The rows of one drone raced on its gust state in the parallel kernel: the result
    changed from run to run with more than one thread."""
    m = 400
    times = np.linspace(0.0, 60.0, m)
    pos = np.tile([[60.0, 70.0, 30.0]], (m, 1))
    batch = field_wind(library, city, n=1, gusts=True)
    batch.reset(np.array([0]), np.array([5], dtype=np.uint64))
    out = _sample(batch, pos, times, env_ids=np.zeros(m, dtype=np.int64))
    one = field_wind(library, city, n=1, gusts=True)
    one.reset(np.array([0]), np.array([5], dtype=np.uint64))
    for r in range(m):  # the same drone, one time after the other
        step = _sample(one, pos[r : r + 1], times[r : r + 1])
        np.testing.assert_array_equal(out["wind"][r], step["wind"][0])
    assert np.ptp(out["wind"][:, 2]) > 0  # the gusts move


def test_shipped_library_matches_the_builtin_city() -> None:
    from gatetrace.city import builtin_city
    from gatetrace.wind.library import default_library_path, shipped_library_path

    city = builtin_city("manhattan")
    path = shipped_library_path(city.name)
    if not path.exists():
        pytest.skip("no shipped library in this checkout")
    # The default lookup must find the shipped file (else every user would rebuild it).
    assert default_library_path(city, SolverConfig(), 24) == path
    lib = FieldLibrary.load(path)
    assert lib.meta["city_digest"] == city.digest()
    assert lib.num_directions == 24
    assert np.all(np.isfinite(lib.mean))
    assert np.all(lib.mean[:, :, lib.solid.astype(bool)] == 0)


def _reference_sample(model: FieldWind, library: FieldLibrary, pos: np.ndarray):
    """The field wind's lookup written out in NumPy: blend, trilinear, buildings, zones."""
    field = np.moveaxis(library.mean, 1, -1).astype(np.float64)  # [D, n, n, nz, 3]
    n_dir, n, _, nz, _ = field.shape
    sp = np.zeros(len(pos))
    th = np.zeros(len(pos))
    model.schedule.evaluate(np.zeros(len(pos)), np.zeros((len(pos), 3)), sp, th)
    a = th / model.step_rad
    j0 = np.floor(a).astype(np.int64) % n_dir
    j1 = (j0 + 1) % n_dir
    wd = a - np.floor(a)
    g = pos / library.dx + np.array([-0.5, -0.5, 0.5])
    c = np.clip(g, 0.0, [n - 1.0, n - 1.0, nz - 1.0])
    i0 = np.minimum(c.astype(np.int64), [n - 2, n - 2, nz - 2])
    f = c - i0
    val = np.zeros((len(pos), 3))
    for corner in range(8):
        d = np.array([corner & 1, (corner >> 1) & 1, (corner >> 2) & 1])
        w = np.prod(np.where(d, f, 1.0 - f), axis=1)
        i, j, k = (i0 + d).T
        val += w[:, None] * (
            (1.0 - wd)[:, None] * field[j0, i, j, k] + wd[:, None] * field[j1, i, j, k]
        )
    wind = sp[:, None] * val
    hn = model.height.shape[0]
    hi = np.clip(np.floor(pos[:, :2] / model.height_res).astype(np.int64), 0, hn - 1)
    blocked = (pos[:, 2] < model.height[hi[:, 0], hi[:, 1]]) | (pos[:, 2] < 0.0)
    wind[blocked] = 0.0
    jn = np.where(wd < 0.5, j0, j1)
    nn = np.clip((g + 0.5).astype(np.int64), 0, [n - 1, n - 1, nz - 1])
    zone = model.zones.zone[jn, nn[:, 0], nn[:, 1], nn[:, 2]].astype(np.int64)
    zone[blocked] = -1
    return wind, zone


def test_field_wind_matches_a_numpy_reference(library: FieldLibrary, city: City) -> None:
    m = 3000
    rng = np.random.default_rng(7)
    pos = np.column_stack(
        [rng.uniform(-20, 260, m), rng.uniform(-20, 260, m), rng.uniform(-5, 90, m)]
    )
    grid = build_grid(city, 2.0)
    model = FieldWind(library, grid.height, grid.res, m, WindScheduleConfig(), 60.0,
                      zone_factor=1.05)  # fmt: skip
    model.reset(np.arange(m), np.arange(m, dtype=np.uint64) + 3)
    out = _sample(model, pos, np.zeros(m))
    wind, zone = _reference_sample(model, library, pos)
    np.testing.assert_allclose(out["wind"], wind, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(out["zone"], zone)
    assert (zone >= 0).any() and (np.abs(wind).sum(1) == 0).any()


def test_damaged_or_partial_cache_entries_are_not_served(
    library: FieldLibrary, city: City, monkeypatch, tmp_path: Path
) -> None:
    from gatetrace.wind.library import default_library_path

    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path / "cache"))
    target = default_library_path(city, CFG, DIRECTIONS)
    library.save(target)
    assert load_library(city, CFG, DIRECTIONS, build_if_missing=False).num_directions == DIRECTIONS
    # `wind build --partial` stores fewer directions under its own key: not the full library
    half = library_key(city.digest(), CFG, DIRECTIONS // 2)
    part = FieldLibrary(
        library.mean[::2], library.rms[::2], library.solid, library.angles_deg[::2],
        {**library.meta, "key": half},
    )  # fmt: skip
    part.save(target)
    with pytest.raises(GatetraceError, match=f"all {DIRECTIONS} directions"):
        load_library(city, CFG, DIRECTIONS, build_if_missing=False)
    for junk in (b"", b"PK\x03\x04 a truncated zip"):  # EOFError, BadZipFile inside numpy
        target.write_bytes(junk)
        with pytest.raises(GatetraceError, match="not a readable wind field library"):
            FieldLibrary.load(target)
        with pytest.raises(GatetraceError, match="run `gatetrace wind build` first"):
            load_library(city, CFG, DIRECTIONS, build_if_missing=False)
    # not an archive (numpy's advice to unpickle it is not passed on), or one without the arrays
    target.write_bytes(b"plain text, no archive")
    with pytest.raises(GatetraceError, match=r"library \(not an .npz archive\)") as err:
        FieldLibrary.load(target)
    assert "pickle" not in str(err.value)
    np.savez(target.with_suffix(".other.npz"), a=np.zeros(2))
    with pytest.raises(GatetraceError, match=r"library \(meta is not a file in the archive\)"):
        FieldLibrary.load(target.with_suffix(".other.npz"))


def test_a_library_with_damaged_compressed_data_is_one_error_and_rebuilt_from_the_cache(
    library: FieldLibrary, city: City, monkeypatch, tmp_path: Path
) -> None:
    import zipfile

    from gatetrace.wind.library import default_library_path

    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path / "cache"))
    target = default_library_path(city, CFG, DIRECTIONS)
    library.save(target)
    with zipfile.ZipFile(target) as z:
        info = z.getinfo("mean.npy")
    data = bytearray(target.read_bytes())
    local = info.header_offset  # the local header: 30 bytes, the name, an extra field
    names = int.from_bytes(data[local + 26 : local + 28], "little")
    extra = int.from_bytes(data[local + 28 : local + 30], "little")
    # the mean field's first deflate block header: a final block of the reserved type 3
    data[local + 30 + names + extra] = 0b111
    target.write_bytes(bytes(data))
    with pytest.raises(GatetraceError, match="not a readable wind field library"):
        FieldLibrary.load(target)  # was zlib.error: 'Error -3 while decompressing data'
    with pytest.raises(GatetraceError, match="not a readable wind field library"):
        load_library(city, CFG, DIRECTIONS, target)
    with pytest.raises(GatetraceError, match="run `gatetrace wind build` first"):
        load_library(city, CFG, DIRECTIONS, build_if_missing=False)  # a damaged cache entry


def test_a_damaged_cache_entry_counts_as_a_library_to_build(
    library: FieldLibrary, city: City, monkeypatch, tmp_path: Path
) -> None:
    # `train`, `record-demos` and `run` announce the solving (minutes) where library_to_build
    # says a library is to be built; a damaged cache entry, which the env builds again, was
    # taken for a library at hand, and the build ran without a word
    from gatetrace.wind.field import library_to_build
    from gatetrace.wind.library import default_library_path

    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path / "cache"))
    options = {"resolution": CFG.resolution, "directions": DIRECTIONS}
    cfg = SolverConfig(resolution=CFG.resolution)  # the settings the options name
    target = default_library_path(city, cfg, DIRECTIONS)
    assert library_to_build(city, options) == DIRECTIONS  # none there
    key = library_key(city.digest(), cfg, DIRECTIONS)
    good = FieldLibrary(
        library.mean, library.rms, library.solid, library.angles_deg, {**library.meta, "key": key}
    )
    good.save(target)
    assert library_to_build(city, options) is None
    assert library_to_build(city, {**options, "build_if_missing": False}) is None
    for junk in (b"", b"PK\x03\x04 a truncated zip", b"plain text, no archive"):
        target.write_bytes(junk)
        assert library_to_build(city, options) == DIRECTIONS
    # a library of other settings saved there (not the one the env would load)
    library.save(target)
    assert library_to_build(city, options) == DIRECTIONS


def _altered(lib: FieldLibrary, what: str) -> FieldLibrary:
    mean, rms, solid, angles, meta = lib.mean, lib.rms, lib.solid, lib.angles_deg, dict(lib.meta)
    if what == "fewer fields":  # the lookup took 4 fields 45° apart for 8 directions
        mean, rms = mean[:4], rms[:4]
    elif what == "cropped":  # a broadcasting ValueError in the zones
        mean = mean[:, :, :10, :10]
    elif what == "spacing":  # every position read at twice its distance, silently
        meta["dx"] = 2 * meta["dx"]
    elif what == "no spacing":  # a KeyError
        del meta["dx"]
    elif what == "solver":  # a TypeError from SolverConfig
        meta["solver"] = {**meta["solver"], "a_setting_of_another_version": 1}
    elif what == "refused solver":  # z_ref 0: an infinite W20, infinite gusts and max_speed
        meta["solver"] = {**meta["solver"], "z_ref": 0.0}
    elif what == "uneven":  # the field wind's error named no file
        angles = angles.copy()
        angles[1] += 10.0
    elif what == "nan":  # NaN wind in the observation
        mean = mean.copy()
        mean[0, 0, 5, 5, 3] = np.nan
    elif what == "no directions":  # a ZeroDivisionError
        mean, rms, angles = mean[:0], rms[:0], angles[:0]
    return FieldLibrary(mean, rms, solid, angles, meta)


@pytest.mark.parametrize(
    "what",
    [
        "fewer fields",
        "cropped",
        "spacing",
        "no spacing",
        "solver",
        "refused solver",
        "uneven",
        "nan",
        "no directions",
    ],
)
def test_a_library_whose_arrays_or_metadata_disagree_is_one_error(
    library: FieldLibrary, city: City, tmp_path: Path, what: str
) -> None:
    path = tmp_path / "lib.npz"
    _altered(library, what).save(path)
    with pytest.raises(GatetraceError, match=r"not a usable wind field library: .*wind build"):
        load_library(city, CFG, DIRECTIONS, path)


def test_a_library_that_records_no_city_is_named_so(
    library: FieldLibrary, city: City, tmp_path: Path
) -> None:
    path = tmp_path / "lib.npz"
    meta = {k: v for k, v in library.meta.items() if k != "city_digest"}
    FieldLibrary(library.mean, library.rms, library.solid, library.angles_deg, meta).save(path)
    with pytest.raises(GatetraceError, match=r"records no city .*no city_digest") as err:
        load_library(city, CFG, DIRECTIONS, path)
    assert "earlier form" not in str(err.value)  # (it said so, of its own city)


def test_a_library_whose_meta_is_not_an_object_is_one_error(
    library: FieldLibrary, tmp_path: Path
) -> None:
    path = tmp_path / "lib.npz"
    np.savez(path, mean=library.mean, rms=library.rms, solid=library.solid,
             angles_deg=library.angles_deg, meta=np.array("[1, 2]"))  # fmt: skip
    with pytest.raises(GatetraceError, match="its meta is no object"):
        FieldLibrary.load(path)  # was an AttributeError


def test_wind_commands_check_their_outputs_and_options_first(tmp_path: Path, capsys) -> None:
    from gatetrace.cli import main

    (tmp_path / "adir").mkdir()
    args = ["wind", "build", "--city", "small", "--directions", "4", "--out"]
    assert main([*args, str(tmp_path / "adir")]) == 2  # refused before any direction is solved
    assert "is a folder, not a file" in capsys.readouterr().err
    assert main(["wind", "train-surrogate", "--city", "small", "--out", str(tmp_path)]) == 2
    assert "is a folder, not a file" in capsys.readouterr().err
    for opt in (["--zone-factor", "-1"], ["--direction", "nan"]):
        assert (
            main(["wind", "show", "--city", "small", "--out", str(tmp_path / "w.png"), *opt]) == 2
        )
        assert capsys.readouterr().err.startswith("error:")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir"]


def test_wind_commands_refuse_a_seed_with_a_city_file(city: City, tmp_path: Path, capsys) -> None:
    import json

    from gatetrace.cli import main

    path = tmp_path / "city.json"
    path.write_text(json.dumps(city.to_dict()))
    out = str(tmp_path / "w.png")
    for extra in (["--seed", "5"], ["--city", "small"]):  # the seed was silently ignored
        assert main(["wind", "show", "--city-file", str(path), *extra, "--out", out]) == 2
        assert "--city, --seed and the GeoJSON options cannot" in capsys.readouterr().err
    assert not (tmp_path / "w.png").exists()


def test_wind_commands_take_a_geojson_site_as_the_env_reads_it(
    tmp_path: Path, capsys, geojson_site
) -> None:
    from gatetrace.cli import main
    from gatetrace.env import env_preset
    from gatetrace.env.core import load_city

    site = geojson_site([(300, 300, 400, 400, 40), (500, 500, 600, 560, 25)])
    lib = tmp_path / "site_lib.npz"
    common = ["--city", str(site), "--crs", "local"]
    build = ["wind", "build", *common, "--directions", "2", "--max-flowthroughs", "0.05"]
    assert main([*build, "--out", str(lib)]) == 0
    assert f"s of solver time, to {lib}\n" in capsys.readouterr().out  # where it went
    # the library is of the site as the env reads it: the same city digest
    city = load_city(env_preset("default", city=str(site), geojson_crs="local"))
    assert FieldLibrary.load(lib).meta["city_digest"] == city.digest()
    assert (
        main(["wind", "show", *common, "--library", str(lib), "--out", str(tmp_path / "w.png")])
        == 0
    )
    assert (tmp_path / "w.png").is_file()
    assert main(["wind", "show", "--city", str(tmp_path / "none.geojson")]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.parametrize("gusts", [False, True])
def test_a_nan_position_gives_nan_wind_and_leaves_the_other_rows_alone(
    library: FieldLibrary, city: City, gusts: bool
) -> None:
    """The lookup's index maths used to cast a NaN coordinate to an integer (undefined: the
    offset it gave addressed memory outside the field); a NaN row reads a safe node now."""
    n = 5
    pos = np.array([[np.nan, 50, 10], [50, np.nan, 10], [50, 50, np.nan], [60, 70, 30],
                    [np.inf, -np.inf, 1e300]])  # fmt: skip
    model = field_wind(library, city, n=n, gusts=gusts)
    model.reset(np.arange(n), np.arange(n, dtype=np.uint64))
    out = _sample(model, pos, np.zeros(n))
    assert np.all(np.isnan(out["wind"][:3]))
    assert np.all(np.isfinite(out["wind"][3:]))  # far outside: the nearest edge's wind
    clean = field_wind(library, city, n=n, gusts=gusts)
    clean.reset(np.arange(n), np.arange(n, dtype=np.uint64))
    ok = _sample(clean, pos[3:], np.zeros(2), env_ids=np.arange(3, n))
    np.testing.assert_array_equal(out["wind"][3:], ok["wind"])


def test_a_nan_or_infinite_direction_gives_nan_wind() -> None:
    from gatetrace.wind.field import _sample_kernel

    # the arrays of the kinds the field wind passes (float32 field, read-only float32 heights,
    # int8 zone ids, float32 closeness), so the kernel compiled for it is reused
    n, nz, n_dir = 4, 3, 2
    fi = np.ones(n * n * nz * (n_dir + 1) * 3, np.float32)
    height = np.zeros((4, 4), np.float32)
    height.flags.writeable = False
    zone = np.full(n_dir * n * n * nz, -1, np.int8)
    m = 4
    out = [np.zeros((m, 3)), np.zeros(m, np.int64), np.zeros(m), np.zeros(m, np.int64)]
    direction = np.array([np.nan, np.inf, 1e300, 0.5])
    pos = np.full((m, 3), 2.0)
    _sample_kernel(pos, np.ones(m), direction, fi, n, nz, n_dir, 1.0, np.pi, height, 1.0,
                   zone, np.zeros(zone.shape, np.float32), zone, *out)  # fmt: skip
    assert np.all(np.isnan(out[0][:3])) and np.allclose(out[0][3], 1.0)


@pytest.mark.parametrize("turns", [1.5e16, 1e17, -4.5e16, 1e300])
def test_a_huge_global_direction_is_the_same_direction_modulo_360(
    library: FieldLibrary, city: City, turns: float
) -> None:
    """A direction of 1.5e16° or more lost its angle in the conversion to radians, and the
    lookup gave NaN wind for it; it is reduced modulo 360° exactly first."""
    pos = np.array([[30.0, 30.0, 30.0], [200.0, 100.0, 10.0], [150.0, 116.0, 20.0]])
    same = math.fmod(turns, 360.0)  # exact
    out = {}
    for d in (turns, same):
        model = field_wind(library, city, n=3, direction=d)
        model.reset(np.arange(3), np.zeros(3, np.uint64))
        out[d] = _sample(model, pos, np.zeros(3))
    assert np.all(np.isfinite(out[turns]["wind"]))
    for name in ("wind", "glob", "zone", "close", "near"):
        np.testing.assert_array_equal(out[turns][name], out[same][name])


@pytest.mark.parametrize("gusts", [False, True])
def test_a_nan_episode_time_is_one_error(library: FieldLibrary, city: City, gusts: bool) -> None:
    """A NaN episode time gave the first keyframe's wind (and stepped the gusts by NaN)."""
    model = field_wind(library, city, n=2, gusts=gusts)
    model.reset(np.arange(2), np.arange(2, dtype=np.uint64))
    with pytest.raises(
        GatetraceError, match="finite seconds ≥ 0 since the episode's start, got nan at row 1"
    ):
        _sample(model, np.full((2, 3), 30.0), np.array([0.5, np.nan]))
    # (a negative one read as 0 s too, and with gusts restarted the drone's gust process)
    with pytest.raises(GatetraceError, match=r"finite seconds ≥ 0 .*got -0\.5 at row 0"):
        _sample(model, np.full((2, 3), 30.0), np.array([-0.5, 1.0]))
    ok = _sample(model, np.full((2, 3), 30.0), np.array([0.5, 1.0]))  # its state is untouched
    fresh = field_wind(library, city, n=2, gusts=gusts)
    fresh.reset(np.arange(2), np.arange(2, dtype=np.uint64))
    np.testing.assert_array_equal(ok["wind"], _sample(fresh, np.full((2, 3), 30.0),
                                                      np.array([0.5, 1.0]))["wind"])  # fmt: skip


@pytest.mark.parametrize("gusts", [False, True])
def test_drone_ids_out_of_range_or_short_rows_are_one_error(
    library: FieldLibrary, city: City, gusts: bool
) -> None:
    """The lookup kernels index the gust states and the schedules with the ids unchecked (an
    id of 4 for 4 drones wrote outside them); they are checked once in NumPy, as are the rows
    of the positions and times against them, before any state or output changes."""
    model = field_wind(library, city, n=4, gusts=gusts)
    model.reset(np.arange(4), np.arange(4, dtype=np.uint64))
    state = (model._gust_seed.copy(), model.schedule.key_dir.copy())
    pos = np.full((2, 3), 30.0)
    for ids in (np.array([1, 4]), np.array([-1, 0])):
        with pytest.raises(GatetraceError, match=r"drone indices in \[0, 4\)"):
            model.reset(ids, np.zeros(2, np.uint64))
        with pytest.raises(GatetraceError, match=r"drone indices in \[0, 4\)"):
            _sample(model, pos, np.zeros(2), env_ids=ids)
    np.testing.assert_array_equal(model._gust_seed, state[0])
    np.testing.assert_array_equal(model.schedule.key_dir, state[1])
    with pytest.raises(GatetraceError, match="pos has 2 rows for 3 drone indices"):
        model.sample(pos, np.zeros(3), *_outs(3), env_ids=np.array([0, 1, 2]))
    with pytest.raises(GatetraceError, match="t has 1 row for 2 drone indices"):
        _sample(model, pos, np.zeros(1), env_ids=np.array([0, 1]))


def _outs(m: int):
    return (np.zeros((m, 3)), np.zeros((m, 3)), np.zeros(m, np.int64), np.zeros(m),
            np.zeros(m, np.int64))  # fmt: skip


def test_wind_show_finds_the_library_wind_build_cached_for_the_city_and_settings(
    tmp_path: Path, monkeypatch, capsys
) -> None:
    """`wind build` caches a library under its city and settings (as the env's field wind
    looks it up); `wind show` looked only for 24 directions at 10 m, and said to run `gatetrace
    wind build` when the library built with other settings was there. It takes the build's
    settings, and a missing library's error names the command that builds it."""
    from gatetrace.city import builtin_city
    from gatetrace.cli import main

    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "w.png"
    show = ["wind", "show", "--city", "small", "--directions", "4", "--out", str(out)]
    assert main(show) == 2
    err = capsys.readouterr().err
    assert "run `gatetrace wind build --city small --directions 4` first" in err
    # what `gatetrace wind build --city small --directions 4` caches (20 steps a direction)
    build_library(builtin_city("small"), SolverConfig(), 4, max_steps=20)
    # (a build cut to a step limit is cached under the limit's settings, and says where)
    assert main(["wind", "build", "--city", "small", "--directions", "2",
                 "--max-flowthroughs", "0.02"]) == 0  # fmt: skip
    cached = str(tmp_path / "cache" / "wind")
    assert f"s of solver time, to {cached}" in capsys.readouterr().out
    assert main([*show[:4], "--directions", "2", "--max-flowthroughs", "0.02",
                 "--out", str(out)]) == 0  # fmt: skip
    assert main(show) == 0 and out.is_file()
    capsys.readouterr()
    out.unlink()
    for other in (["--directions", "8"], ["--directions", "4", "--resolution", "8"]):
        assert main([*show[:4], *other, "--out", str(out)]) == 2  # not taken for it
        assert f"run `gatetrace wind build --city small {' '.join(other)}` first" in (
            capsys.readouterr().err
        )
    assert main(["wind", "show", "--city", "manhattan", "--seed", "1", "--out", str(out)]) == 2
    assert "run `gatetrace wind build --city manhattan --seed 1` first" in capsys.readouterr().err
    # with --library the settings would be ignored: refused
    assert main([*show, "--library", str(tmp_path / "lib.npz")]) == 2
    assert "--directions name the cached library" in capsys.readouterr().err
    assert not out.exists()


def test_a_nan_position_leaves_the_drones_gusts_as_they_were(
    library: FieldLibrary, city: City
) -> None:
    """A NaN position stepped the drone's gust state with a NaN mean speed: its gusts, and so
    its wind, stayed NaN for the rest of the episode at every position. The row is NaN, and the
    gust state is not stepped by it."""
    pos = np.array([[60.0, 70.0, 30.0]])
    hit = field_wind(library, city, n=1, gusts=True)
    clean = field_wind(library, city, n=1, gusts=True)
    for model in (hit, clean):
        model.reset(np.zeros(1, np.int64), np.full(1, 7, np.uint64))
        _sample(model, pos, np.zeros(1))
    assert np.all(np.isnan(_sample(hit, np.array([[np.nan, 70.0, 30.0]]), np.full(1, 0.1))["wind"]))
    after = _sample(hit, pos, np.full(1, 0.2))["wind"]
    np.testing.assert_array_equal(after, _sample(clean, pos, np.full(1, 0.2))["wind"])
    # and a NaN row at the episode's start leaves its restart to the first real one
    for model in (hit, clean):
        model.reset(np.zeros(1, np.int64), np.full(1, 8, np.uint64))
    _sample(hit, np.array([[60.0, 70.0, np.nan]]), np.zeros(1))
    np.testing.assert_array_equal(
        _sample(hit, pos, np.full(1, 0.1))["wind"], _sample(clean, pos, np.full(1, 0.1))["wind"]
    )


def _zones_library(city: City) -> FieldLibrary:
    """One direction on an open 80 × 80 × 10 lattice of 2.5 m (of a 15 m ceiling: the flight
    layer's nodes reach 16.25 m), wind 0.5 × global but 2 × in a 3-node zone at 8.75 m, at one
    lone node at 3.75 m and in the two layers above the flight layer."""
    n, nz, dx = 80, 10, 2.5
    mean = np.zeros((1, 3, n, n, nz), np.float32)
    mean[0, 0] = 0.5
    mean[0, 0, 10:13, 10, 4] = 2.0
    mean[0, 0, 40, 40, 2] = 2.0
    mean[0, 0, :, :, 8:] = 2.0
    solid = np.zeros((n, n, nz), np.uint8)
    solid[:, :, 0] = 1
    meta = {"format_version": 1, "key": "zones-test", "city_name": city.name,
            "city_digest": city.digest(), "city_size_m": city.size_m,
            "ceiling_m": city.ceiling_m, "dx": dx, "solver": SolverConfig().to_dict()}  # fmt: skip
    return FieldLibrary(mean, np.zeros((1, n, n, nz), np.float32), solid, np.zeros(1), meta)


def test_wind_show_says_which_node_layer_its_zone_share_is_of_and_why_strong_wind_is_in_none(
    tmp_path: Path, capsys
) -> None:
    """`wind show` read "strong-wind zones cover 0.0% of the open area" beside a map of wind
    above the factor: the zones are those of the node layer nearest the altitude, and strong
    nodes there in components too small for a zone, or above the flight layer, are in none. It
    names the layer and the reason; and a zone of 3 nodes in 6 400 read "0.0%" too."""
    import json

    from gatetrace.cli import main

    city = City(buildings=(), size_m=200.0, ceiling_m=15.0, name="zones-test")
    lib, city_file = tmp_path / "lib.npz", tmp_path / "city.json"
    _zones_library(city).save(lib)
    city_file.write_text(json.dumps(city.to_dict()))
    show = ["wind", "show", "--city-file", str(city_file), "--library", str(lib),
            "--out", str(tmp_path / "w.png"), "--altitude", "4"]  # fmt: skip
    assert main(show) == 0
    said = capsys.readouterr().out.split(" × global; ")[1].strip()
    assert said == (
        "strong-wind zones cover 0.0% of the open area at 3.8 m (the node layer nearest 4 m, "
        "whose zones the field wind reports there); 0.02% more is strong wind in components of "
        "fewer than 3 nodes, which are no zones"
    )
    # (pictures of a few pixels: the words are the same)
    from gatetrace.commands.wind import _zone_words
    from gatetrace.wind.plot import plot_field

    said = {a: _zone_words(plot_field(FieldLibrary.load(lib), 0.0, a, tmp_path / "p.png",
                                      pixel_m=40.0), a) for a in (8.0, 20.0)}  # fmt: skip
    assert said[8.0] == (
        "strong-wind zones cover 0.05% of the open area at 8.8 m (the node layer nearest 8 m, "
        "whose zones the field wind reports there)"
    )
    assert said[20.0].startswith("strong-wind zones cover 0.0% of the open area at 21.2 m (")
    assert said[20.0].endswith(
        "; 100.0% of it is strong wind, but above the flight layer (zones end at 16.2 m)"
    )
    # a layer inside buildings everywhere has no share (it read "cover nan%", with NumPy's
    # warning of an empty mean)
    import warnings

    roofed = FieldLibrary.load(lib)
    roofed.solid[:, :, 1] = 1  # (the layer at 1.25 m solid all over)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        solid = plot_field(roofed, 0.0, 1.0, tmp_path / "p.png", pixel_m=40.0)
    assert _zone_words(solid, 1.0) == (
        "no strong-wind zone share at 1.2 m: the node layer nearest 1 m is inside buildings "
        "everywhere"
    )


def test_wind_show_points_its_arrow_along_a_huge_direction_modulo_360(
    library: FieldLibrary, tmp_path: Path, monkeypatch
) -> None:
    """The picture's arrow took the radians of the direction as given: at 1e17° it pointed 4.4°
    off the 280° its fields and zones were drawn for."""
    from matplotlib.axes import Axes

    from gatetrace.wind.plot import plot_field

    arrows = []
    real = Axes.annotate
    monkeypatch.setattr(
        Axes, "annotate", lambda self, *a, **kw: arrows.append(kw["xy"]) or real(self, *a, **kw)
    )
    stats = [plot_field(library, d, 30.0, tmp_path / f"{i}.png") for i, d in enumerate((1e17, 280))]
    assert stats[0] == stats[1]
    assert arrows[0] == arrows[1]


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"direction_deg": math.nan}, "direction_deg must be a finite number"),  # (ValueError)
        ({"direction_deg": math.inf}, "direction_deg must be a finite number"),
        ({"height_res": 0.0}, "height_res must be a finite number of metres > 0"),
        ({"height_res": -2.0}, "height_res must be"),
        ({"pixel_m": 0.0}, "pixel_m must be a finite number of metres > 0"),  # (ZeroDivision)
        ({"pixel_m": -4.0}, "pixel_m must be"),
        ({"zone_factor": math.nan}, "zone_factor must be in"),
        ({"altitude_m": "30"}, "altitude must be in"),  # (a TypeError from the comparison)
    ],
)
def test_a_wind_picture_of_values_that_are_no_direction_or_length_is_one_error(
    library: FieldLibrary, city: City, tmp_path: Path, kw: dict, match: str
) -> None:
    """plot_field took any direction, cell size and pixel: NaN was math.floor's ValueError, a
    pixel of 0 a ZeroDivisionError, a height-map cell of 0 numpy's cast of an infinity."""
    from gatetrace.wind.plot import plot_field

    grid = build_grid(city, 2.0)
    args = {"direction_deg": 30.0, "altitude_m": 30.0, "height": grid.height,
            "height_res": grid.res, **kw}  # fmt: skip
    out = tmp_path / "w.png"
    with pytest.raises(GatetraceError, match=match):
        plot_field(library, out=out, **args)
    assert not out.exists()


@pytest.mark.parametrize("gusts", [False, True])
def test_positions_or_outputs_of_the_wrong_width_are_one_error(
    library: FieldLibrary, city: City, gusts: bool
) -> None:
    """The kernels read three columns of ``pos`` and write three of ``out_wind`` and
    ``out_global`` per row unchecked (a ``[M, 2]`` position was read past its end); the shapes
    are checked once in NumPy, before any output changes."""
    model = field_wind(library, city, n=2, gusts=gusts)
    model.reset(np.arange(2), np.arange(2, dtype=np.uint64))
    outs = _outs(2)
    with pytest.raises(GatetraceError, match=r"pos has shape \(2, 2\); it must be \[2, 3\]"):
        model.sample(np.full((2, 2), 30.0), np.zeros(2), *outs)
    wide = (np.zeros((2, 4)), *outs[1:])
    with pytest.raises(GatetraceError, match=r"out_wind has shape \(2, 4\)"):
        model.sample(np.full((2, 3), 30.0), np.zeros(2), *wide)
    narrow = (outs[0], np.zeros(2), *outs[2:])
    with pytest.raises(GatetraceError, match=r"out_global has shape \(2,\)"):
        model.sample(np.full((2, 3), 30.0), np.zeros(2), *narrow)
    with pytest.raises(GatetraceError, match=r"t has shape \(2, 1\); it must be \[2\]"):
        model.sample(np.full((2, 3), 30.0), np.zeros((2, 1)), *outs)
    with pytest.raises(GatetraceError, match=r"wind pos must be a NumPy array, got list"):
        model.sample([[30.0, 30.0, 30.0]] * 2, np.zeros(2), *outs)
    assert not outs[0].any() and not outs[1].any()


def test_a_library_of_one_direction_is_refused_by_the_field_wind(
    library: FieldLibrary, city: City, tmp_path: Path
) -> None:
    """A one-direction library (``wind build --directions 1``, or ``--partial`` after its first
    direction) served its field for every global direction: with the global wind blowing west
    the local wind blew east."""
    from gatetrace.wind.field import make_field_wind
    from gatetrace.wind.plot import plot_field

    one = FieldLibrary(library.mean[:1], library.rms[:1], library.solid, library.angles_deg[:1],
                       dict(library.meta))  # fmt: skip
    with pytest.raises(GatetraceError, match="at least 2 directions to follow the global wind"):
        field_wind(one, city, direction=180.0)
    sched = WindScheduleConfig()
    with pytest.raises(GatetraceError, match=r"directions must be a whole number in \[2, 360\]"):
        make_field_wind("field", city=city, num_envs=1, schedule=sched, horizon_s=60.0,
                        options={"directions": 1, "build_if_missing": False})  # fmt: skip
    out = tmp_path / "w.png"
    with pytest.raises(GatetraceError, match="holds one direction, 0°, and no field for 90°"):
        plot_field(one, 90.0, 30.0, out)
    assert not out.exists()
    plot_field(one, 360.0, 30.0, out)  # its own direction is drawn
    assert out.exists()


# Invariants of the lookup, on any position, direction and speed (hypothesis).

_EDGE_M = 3.0  # metres: points this close to a wall are left out (the 2 m height map's cells)


def _inside(x: float, y: float, z: float) -> bool:
    """Whether (x, y, z) is below the ground or inside a box of :func:`box_city`."""
    return z < 0.0 or any(b[0] <= x <= b[2] and b[1] <= y <= b[3] and z < b[4] for b in _BOXES)


def _near_a_wall(x: float, y: float, z: float) -> bool:
    return any(
        b[0] - _EDGE_M < x < b[2] + _EDGE_M
        and b[1] - _EDGE_M < y < b[3] + _EDGE_M
        and (min(x - b[0], b[2] - x, y - b[1], b[3] - y) < _EDGE_M or abs(z - b[4]) < _EDGE_M)
        for b in _BOXES
    )


@functools.cache
def _height_map() -> tuple[np.ndarray, float]:
    grid = build_grid(box_city(), 2.0)
    return grid.height, grid.res


_in_a_box = st.sampled_from(_BOXES).flatmap(
    lambda b: st.tuples(
        st.floats(b[0] + _EDGE_M, b[2] - _EDGE_M),
        st.floats(b[1] + _EDGE_M, b[3] - _EDGE_M),
        st.floats(-20.0, b[4] - _EDGE_M),
    )
)
_anywhere = st.tuples(st.floats(-50.0, 290.0), st.floats(-50.0, 290.0), st.floats(-20.0, 120.0))


@settings(max_examples=25)
@given(
    st.lists(st.one_of(_in_a_box, _anywhere), min_size=1, max_size=8),
    st.floats(-720.0, 720.0),
    st.floats(0.5, 30.0),
    st.booleans(),
)
def test_the_wind_is_zero_inside_buildings_and_below_the_ground_for_any_position(
    library: FieldLibrary, city: City, points: list, direction: float, speed: float, gusts: bool
) -> None:
    pos = np.array([p for p in points if not _near_a_wall(*p)] or [[5.0, 5.0, -1.0]])
    m = pos.shape[0]
    sched = WindScheduleConfig(mode="fixed", speed_mps=speed, random_initial=False,
                               random_direction=False, direction_deg=direction)  # fmt: skip
    model = FieldWind(library, *_height_map(), m, sched, 60.0, gusts=gusts)
    model.reset(np.arange(m), np.arange(m, dtype=np.uint64))
    out = _sample(model, pos, np.zeros(m))
    blocked = np.array([_inside(*p) for p in pos])
    assert np.all(out["wind"][blocked] == 0.0)
    assert np.all(out["zone"][blocked] == -1) and np.all(out["close"][blocked] == 0.0)
    free = out["wind"][~blocked]
    assert np.isfinite(free).all()
    # in the open the wind blows (the field is not zero there: no node of the stored box is
    # calm in all three components)
    assert np.all(np.abs(free).sum(axis=1) > 0.0)


@settings(max_examples=25)
@given(
    st.lists(_anywhere, min_size=1, max_size=8),
    st.floats(-720.0, 720.0),
    st.integers(0, 2**32),
)
def test_the_wind_scales_linearly_with_the_global_speed(
    library: FieldLibrary, city: City, points: list, direction: float, seed: int
) -> None:
    """Twice as many drones as points, each at its own speed (drawn from 0–30 m/s), the same
    direction: the wind of row r and of row r + m, at the same point, are in the ratio of
    their global speeds."""
    pos = np.array(points)
    m = pos.shape[0]
    sched = WindScheduleConfig(mode="fixed", random_initial=True, random_direction=False,
                               direction_deg=direction, speed_range_mps=(0.0, 30.0))  # fmt: skip
    model = FieldWind(library, *_height_map(), 2 * m, sched, 60.0)
    model.reset(np.arange(2 * m), np.arange(2 * m, dtype=np.uint64) + np.uint64(seed))
    out = _sample(model, np.concatenate([pos, pos]), np.zeros(2 * m))
    speed = np.linalg.norm(out["glob"], axis=1)
    a, b = out["wind"][:m], out["wind"][m:]
    np.testing.assert_allclose(speed[m:, None] * a, speed[:m, None] * b, rtol=1e-9, atol=1e-9)
    # and the zones do not depend on it (they are relative to the global speed)
    for key in ("zone", "close", "near"):
        np.testing.assert_array_equal(out[key][:m], out[key][m:])


@given(
    st.integers(0, DIRECTIONS - 1),
    st.lists(
        st.tuples(st.integers(0, 23), st.integers(0, 23), st.integers(0, 8)),
        min_size=1,
        max_size=16,
    ),
    st.integers(-2, 2),
)
def test_a_lookup_at_a_grid_node_in_a_library_direction_is_the_stored_value(
    library: FieldLibrary, d: int, nodes: list, turns: int
) -> None:
    field = np.ascontiguousarray(np.moveaxis(library.mean, 1, -1))
    n, nz = field.shape[1], field.shape[3]
    assert (n, nz) == (24, 9)  # (the strategy's ranges)
    idx = np.array(nodes)
    dx = library.dx
    pos = np.column_stack([(idx[:, 0] + 0.5) * dx, (idx[:, 1] + 0.5) * dx, (idx[:, 2] - 0.5) * dx])
    got = lookup_field(field, dx, float(d + turns * DIRECTIONS), pos)  # whole turns: the same
    want = field[d, idx[:, 0], idx[:, 1], idx[:, 2]]
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


@given(st.floats(1e-9, 0.05))
def test_direction_blending_is_continuous_across_the_seam_at_360(
    library: FieldLibrary, eps: float
) -> None:
    """Just below 360° (the last direction blended with direction 0's copy after it) and just
    above 0° the lookup meets direction 0's field: no jump at the seam."""
    field = np.ascontiguousarray(np.moveaxis(library.mean, 1, -1))
    pos = np.array([[60.0, 60.0, 30.0], [150.0, 120.0, 12.0], [20.0, 200.0, 50.0]])
    at = {a: lookup_field(field, library.dx, a, pos) for a in (0.0, 8.0, 8.0 - eps, -eps, eps)}
    np.testing.assert_array_equal(at[8.0], at[0.0])
    jump = np.abs(np.diff(np.concatenate([field, field[:1]]), axis=0)).max()
    for a in (8.0 - eps, -eps, eps):
        assert np.abs(at[a] - at[0.0]).max() <= eps * jump + 1e-6


def test_the_env_error_for_a_missing_library_names_the_build_of_its_city_and_settings(
    library: FieldLibrary, city: City, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The field wind's error for a missing library (``build_if_missing`` off) said to run
    ``gatetrace wind build`` alone, which builds the built-in city's 24 directions at 10 m
    (or says its shipped library is up to date): not the library the env looks for."""
    from gatetrace.city.manhattan import small_city
    from gatetrace.wind.field import make_field_wind

    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path / "cache"))
    sched = WindScheduleConfig()
    cases = (
        (small_city(), {"directions": 4, "resolution": 15},
         "gatetrace wind build --city small --directions 4 --resolution 15"),
        (small_city(), {"resolution": 12.5}, "gatetrace wind build --city small --resolution 12.5"),
        (city, {"directions": 6}, "gatetrace wind build --city SITE.geojson --directions 6"),
    )  # fmt: skip
    for site, opts, command in cases:
        with pytest.raises(GatetraceError) as err:
            make_field_wind("field", city=site, num_envs=1, schedule=sched, horizon_s=60.0,
                            options={**opts, "build_if_missing": False})  # fmt: skip
        assert f"run `{command}` first" in str(err.value)
    # and so does the error for a named library of another city (it said `gatetrace wind build`)
    lib = tmp_path / "box.npz"
    library.save(lib)
    with pytest.raises(GatetraceError) as err:
        make_field_wind("field", city=small_city(), num_envs=1, schedule=sched, horizon_s=60.0,
                        options={"library": str(lib), "directions": DIRECTIONS})  # fmt: skip
    assert str(err.value).endswith(
        f"build one for 'small' with `gatetrace wind build --city small --directions {DIRECTIONS}`"
    )
