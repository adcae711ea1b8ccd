"""Global-wind schedule, uniform wind and the wind-model factory."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.errors import GatetraceError
from gatetrace.wind.base import hash_normal, hash_uniform, stream_seed
from gatetrace.wind.factory import make_wind_model
from gatetrace.wind.schedule import GlobalWindSchedule, WindScheduleConfig
from gatetrace.wind.uniform import UniformWind


def _eval(sched: GlobalWindSchedule, t: np.ndarray, ids: np.ndarray | None = None):
    m = len(t)
    vec, sp, di = np.zeros((m, 3)), np.zeros(m), np.zeros(m)
    sched.evaluate(np.asarray(t, dtype=np.float64), vec, sp, di, env_ids=ids)
    return vec, sp, di


def test_hash_streams_are_uniform_and_normal() -> None:
    s = np.uint64(stream_seed(np.uint64(123), 2))
    u = np.array([hash_uniform(s, i) for i in range(20000)])
    z = np.array([hash_normal(s, i) for i in range(20000)])
    assert 0.0 <= u.min() and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 0.01 and abs(u.var() - 1 / 12) < 0.003
    assert abs(z.mean()) < 0.03 and abs(z.std() - 1.0) < 0.03
    # different streams of the same seed are not the same sequence
    s2 = np.uint64(stream_seed(np.uint64(123), 3))
    assert hash_uniform(s, 0) != hash_uniform(s2, 0)


def test_fixed_schedule_is_constant_and_points_where_configured() -> None:
    cfg = WindScheduleConfig(
        mode="fixed",
        speed_mps=4.0,
        direction_deg=90.0,
        random_initial=False,
        random_direction=False,
    )
    sched = GlobalWindSchedule(cfg, 3, horizon_s=100.0)
    sched.reset(np.arange(3), np.array([1, 2, 3], dtype=np.uint64))
    vec, sp, _ = _eval(sched, np.array([0.0, 37.0, 99.0]))
    np.testing.assert_allclose(sp, 4.0)
    np.testing.assert_allclose(vec[:, 0], 0.0, atol=1e-12)  # 90° blows north
    np.testing.assert_allclose(vec[:, 1], 4.0)
    np.testing.assert_allclose(vec[:, 2], 0.0)
    assert sched.max_speed == 4.0


def test_scripted_schedule_blends_along_the_shorter_arc() -> None:
    cfg = WindScheduleConfig(
        mode="scripted", interval_s=10.0, blend_s=4.0, script=((2.0, 350.0), (6.0, 10.0))
    )
    sched = GlobalWindSchedule(cfg, 1, horizon_s=40.0)
    sched.reset(np.arange(1), np.array([9], dtype=np.uint64))
    t = np.array([5.0, 10.0, 12.0, 14.0, 30.0])
    _, sp, di = _eval(sched, t, np.zeros(5, dtype=np.int64))
    deg = np.rad2deg(di) % 360.0
    # before the change: keyframe 0; at t = 10 the blend starts at keyframe 0; halfway (t = 12)
    # smoothstep(0.5) = 0.5 → speed 4, direction 0° (through north of east, not via 180°)
    np.testing.assert_allclose(sp, [2.0, 2.0, 4.0, 6.0, 6.0])
    np.testing.assert_allclose(deg[[0, 1]], 350.0)
    assert min(deg[2], 360.0 - deg[2]) < 1e-9
    np.testing.assert_allclose(deg[[3, 4]], 10.0)
    assert sched.max_speed == 6.0


def test_random_walk_stays_in_range_changes_and_is_seeded() -> None:
    cfg = WindScheduleConfig(mode="random_walk", speed_range_mps=(1.0, 5.0), interval_s=5.0)
    a = GlobalWindSchedule(cfg, 4, horizon_s=300.0)
    a.reset(np.arange(4), np.array([7, 8, 9, 7], dtype=np.uint64))
    a.materialize()
    assert a.key_speed.min() >= 1.0 and a.key_speed.max() <= 5.0
    assert np.ptp(a.key_speed[0]) > 0.5 and np.ptp(a.key_dir[0]) > 0.1
    np.testing.assert_array_equal(a.key_speed[0], a.key_speed[3])  # same seed, same schedule
    assert not np.array_equal(a.key_speed[0], a.key_speed[1])
    # a drone's schedule does not depend on where it sits in the batch
    b = GlobalWindSchedule(cfg, 10, horizon_s=300.0)
    b.reset(np.array([6]), np.array([8], dtype=np.uint64))
    _eval(b, np.array([300.0]), np.array([6]))  # lazily generates every keyframe of drone 6
    np.testing.assert_array_equal(b.key_speed[6], a.key_speed[1])
    np.testing.assert_array_equal(b.key_dir[6], a.key_dir[1])


@settings(max_examples=25)
@given(st.integers(0, 2**63 - 1), st.floats(0.0, 290.0))
def test_blended_wind_has_no_jumps(seed: int, t0: float) -> None:
    cfg = WindScheduleConfig(interval_s=10.0, blend_s=4.0, speed_step_mps=3.0)
    sched = GlobalWindSchedule(cfg, 1, horizon_s=300.0)
    sched.reset(np.zeros(1, np.int64), np.array([seed], dtype=np.uint64))
    t = t0 + np.linspace(0.0, 1.0, 101)
    vec, _, _ = _eval(sched, t, np.zeros(101, np.int64))
    step = np.linalg.norm(np.diff(vec, axis=0), axis=1)
    # largest change per 0.01 s: 1.5 (smoothstep slope) × max keyframe change / blend × 0.01 s
    bound = 1.5 * 2 * cfg.max_speed / cfg.blend_s * 0.01 + 1e-9
    assert step.max() <= bound


def test_subset_evaluation_matches_full() -> None:
    cfg = WindScheduleConfig(interval_s=3.0, blend_s=2.0)
    sched = GlobalWindSchedule(cfg, 5, horizon_s=30.0)
    sched.reset(np.arange(5), np.arange(5).astype(np.uint64))
    t = np.array([0.5, 3.5, 7.0, 11.2, 29.0])
    full, _, _ = _eval(sched, t)
    ids = np.array([3, 1], dtype=np.int64)
    part, _, _ = _eval(sched, t[ids], ids)
    np.testing.assert_array_equal(part, full[ids])


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"mode": "gusty"}, "mode"),
        ({"speed_range_mps": (5.0, 1.0)}, "speed_range_mps"),
        ({"interval_s": 0.0}, "interval_s"),
        ({"blend_s": 40.0, "interval_s": 30.0}, "blend_s"),
        # no blend at all was an instantaneous jump at every interval, which the schedule
        # promises never to make
        ({"blend_s": 0.0}, r"blend_s must be in \(0, interval_s = 30\] s .* jump\), got 0.0"),
        ({"mode": "scripted"}, "keyframe"),
        ({"mode": "scripted", "script": ((-1.0, 0.0),)}, "keyframe 0"),
        # a non-finite direction made the global wind NaN; a string was a ValueError and a
        # bare number a TypeError
        ({"mode": "scripted", "script": ((5.0, 0.0), (5.0, float("nan")))}, "keyframe 1"),
        ({"mode": "scripted", "script": ((5.0, float("inf")),)}, "keyframe 0"),
        ({"mode": "scripted", "script": (("5", 0.0),)}, "keyframe 0"),
        ({"mode": "scripted", "script": (5.0,)}, "keyframe 0"),
        ({"speed_step_mps": -1.0}, "speed_step_mps"),
        # made in Python rather than through the env's config: a TypeError from a comparison,
        # a ValueError from unpacking, and a string flag that was on
        ({"speed_mps": "3"}, "speed_mps must be a number"),
        ({"interval_s": None}, "interval_s must be a number"),
        ({"blend_s": True}, "blend_s must be a number"),
        ({"speed_range_mps": (1.0, 2.0, 3.0)}, "speed_range_mps must be 2 numbers"),
        ({"speed_range_mps": ("a", 2.0)}, "speed_range_mps must be 2 numbers"),
        ({"speed_range_mps": 5.0}, "speed_range_mps must be 2 numbers"),
        ({"random_initial": "no"}, "random_initial must be true or false"),
        ({"mode": "scripted", "script": 5.0}, "script must be a list"),
    ],
)
def test_schedule_config_errors_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(GatetraceError, match=field):
        WindScheduleConfig(**kwargs)


@pytest.mark.parametrize(
    ("num_envs", "horizon", "want"),
    [
        (2.5, 60.0, "num_envs, a whole number ≥ 1, got 2.5"),  # (2 drones before)
        ("3", 60.0, "num_envs, a whole number"),  # (a TypeError)
        (0, 60.0, "num_envs, a whole number ≥ 1, got 0"),
        (2, "60", "horizon must be a positive number of seconds"),  # (a TypeError)
        (2, float("nan"), "horizon must be a positive number of seconds"),
    ],
)
def test_a_schedule_of_a_drone_count_or_horizon_of_the_wrong_kind_is_one_error(
    num_envs, horizon, want
) -> None:
    with pytest.raises(GatetraceError, match=want):
        GlobalWindSchedule(WindScheduleConfig(), num_envs, horizon)


def test_uniform_wind_zone_discs() -> None:
    cfg = WindScheduleConfig(
        mode="fixed", speed_mps=2.0, direction_deg=0.0, random_initial=False, random_direction=False
    )
    wind = UniformWind(3, cfg, 60.0, zones=[(100.0, 100.0, 30.0)], zone_gain=2.0)
    wind.reset(np.arange(3), np.zeros(3, np.uint64))
    pos = np.array([[100.0, 100.0, 20.0], [120.0, 100.0, 20.0], [145.0, 100.0, 20.0]])
    w, g = np.zeros((3, 3)), np.zeros((3, 3))
    zone, near = np.zeros(3, np.int64), np.zeros(3, np.int64)
    close = np.zeros(3)
    wind.sample(pos, np.zeros(3), w, g, zone, close, near)
    np.testing.assert_allclose(g[:, 0], 2.0)
    np.testing.assert_allclose(w[:, 0], [4.0, 4.0, 2.0])  # × gain inside the disc
    np.testing.assert_array_equal(zone, [0, 0, -1])
    np.testing.assert_allclose(close, [1.0, 0.5, 0.0])  # depth 30 m → 1, 10 m → 0.5
    np.testing.assert_array_equal(near, [0, 0, 0])  # 15 m outside the edge, margin 20 m
    assert wind.max_speed == 4.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"zones": [(1.0, 2.0)]}, "zones must be a list of"),  # numpy's reshape ValueError
        ({"zones": [(1.0, 2.0, 3.0), (4.0, 5.0)]}, "zones must be a list of"),
        ({"zones": "abc"}, "zones must be a list of"),
        ({"zones": [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]}, "zones must be a list of"),  # was 2 discs
        ({"zones": [("100", "100", "50")]}, "zones must be a list of"),  # read as numbers
        ({"zones": [(100.0, "100", 50.0)]}, "zones must be a list of"),
        ({"zones": [(True, False, True)]}, "zones must be a list of"),  # a disc of radius 1
        ({"zone_gain": "2"}, "zone_gain must be a number"),  # a TypeError from a comparison
        ({"approach_margin_m": None}, "approach_margin_m must be a number"),
    ],
)
def test_uniform_wind_options_of_the_wrong_kind_are_one_error(kwargs: dict, message: str) -> None:
    with pytest.raises(GatetraceError, match=message):
        UniformWind(1, WindScheduleConfig(), 10.0, **kwargs)


def test_uniform_wind_without_zones_has_none() -> None:
    wind = make_wind_model(
        "uniform", city=None, num_envs=2, schedule=WindScheduleConfig(), horizon_s=60.0
    )
    wind.reset(np.arange(2), np.array([1, 2], dtype=np.uint64))
    zone, near = np.zeros(2, np.int64), np.zeros(2, np.int64)
    w, g, c = np.zeros((2, 3)), np.zeros((2, 3)), np.ones(2)
    wind.sample(np.full((2, 3), 50.0), np.array([0.0, 10.0]), w, g, zone, c, near)
    np.testing.assert_array_equal(w, g)
    assert (zone == -1).all() and (near == -1).all() and (c == 0).all()
    assert 0.0 < np.linalg.norm(w[0]) <= wind.max_speed


def test_factory_rejects_unknown_kind_and_options() -> None:
    with pytest.raises(GatetraceError, match="wind model must be one of"):
        make_wind_model("cfd", city=None, num_envs=1, schedule=WindScheduleConfig(), horizon_s=1)
    with pytest.raises(GatetraceError, match="unknown uniform wind option"):
        make_wind_model(
            "uniform",
            city=None,
            num_envs=1,
            schedule=WindScheduleConfig(),
            horizon_s=1,
            options={"library": "x"},
        )
    with pytest.raises(GatetraceError, match="radius"):
        UniformWind(1, WindScheduleConfig(), 1.0, zones=[(0.0, 0.0, -5.0)])


def test_a_schedule_too_big_for_the_memory_is_refused_before_its_arrays(monkeypatch) -> None:
    import gatetrace.wind.schedule as sched_mod

    cfg = WindScheduleConfig(interval_s=0.1, blend_s=0.05)
    monkeypatch.setattr(sched_mod, "_physical_memory", lambda: 2**30)  # a 1 GiB machine
    # 64 drones × 10,000,001 keyframes × 32 bytes: about 19 GiB
    with pytest.raises(GatetraceError, match=r"10,000,001 keyframes per drone, about 19\.1 GiB"):
        GlobalWindSchedule(cfg, 64, horizon_s=1e6)
    assert GlobalWindSchedule(cfg, 64, horizon_s=300.0).num_keyframes == 3001  # what fits


def test_times_far_beyond_the_horizon_hold_the_last_keyframe() -> None:
    """An episode time past the int64 keyframe index (1e20 s) read memory outside the keyframe
    arrays (its index overflowed); it holds the last keyframe, as any time beyond the horizon
    does (an infinite time is no episode time: one error, below)."""
    cfg = WindScheduleConfig(
        mode="scripted", interval_s=10.0, blend_s=1.0, script=((2.0, 0.0), (6.0, 90.0))
    )
    sched = GlobalWindSchedule(cfg, 1, horizon_s=40.0)
    sched.reset(np.zeros(1, np.int64), np.zeros(1, np.uint64))
    t = np.array([45.0, 1e20, 1e300, 1.7e308])
    vec, sp, di = _eval(sched, t, np.zeros(4, np.int64))
    np.testing.assert_array_equal(sp, 6.0)
    np.testing.assert_array_equal(di, np.deg2rad(90.0))
    np.testing.assert_array_equal(vec, np.repeat(vec[:1], 4, axis=0))


def test_huge_directions_are_reduced_modulo_360_exactly() -> None:
    """The radians of a direction of 1e17° pointed 4.4° off its angle modulo 360° (280°)."""
    script = ((2.0, 1e17), (3.0, -4.5e16))
    cfg = WindScheduleConfig(mode="scripted", interval_s=10.0, blend_s=1.0, script=script)
    sched = GlobalWindSchedule(cfg, 1, horizon_s=20.0)
    sched.reset(np.zeros(1, np.int64), np.zeros(1, np.uint64))
    _, _, di = _eval(sched, np.array([0.0, 15.0]), np.zeros(2, np.int64))
    np.testing.assert_array_equal(di, np.deg2rad([280.0, np.fmod(-4.5e16, 360.0)]))
    fixed = WindScheduleConfig(
        mode="fixed", direction_deg=1e17, random_direction=False, random_initial=False
    )
    one = GlobalWindSchedule(fixed, 1, horizon_s=20.0)
    one.reset(np.zeros(1, np.int64), np.zeros(1, np.uint64))
    assert _eval(one, np.array([3.0]))[2][0] == np.deg2rad(280.0)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, -0.5, -1e-300])
def test_a_non_finite_or_negative_episode_time_is_one_error_naming_it(bad: float) -> None:
    """A NaN or negative time read as 0 s and gave the first keyframe without a word (an
    infinite one the last); it is one error naming the value and its row, and no output is
    written."""
    cfg = WindScheduleConfig(
        mode="scripted", interval_s=10.0, blend_s=1.0, script=((2.0, 0.0), (6.0, 90.0))
    )
    sched = GlobalWindSchedule(cfg, 3, horizon_s=40.0)
    sched.reset(np.arange(3), np.zeros(3, np.uint64))
    t = np.array([15.0, 25.0, bad])
    vec, sp, di = np.full((3, 3), 7.0), np.full(3, 7.0), np.full(3, 7.0)
    with pytest.raises(
        GatetraceError, match=rf"finite seconds ≥ 0 since the episode's start, got {bad} at row 2"
    ):
        sched.evaluate(t, vec, sp, di)
    assert np.all(vec == 7.0) and np.all(sp == 7.0) and np.all(di == 7.0)
    uniform = UniformWind(3, cfg, 40.0)
    uniform.reset(np.arange(3), np.zeros(3, np.uint64))
    out = (np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1, np.int64), np.zeros(1),
           np.zeros(1, np.int64))  # fmt: skip
    with pytest.raises(GatetraceError, match=rf"got {bad} at row 0"):
        uniform.sample(np.zeros((1, 3)), np.array([bad]), *out, env_ids=np.array([1]))


def _uniform_out(m: int):
    return (np.zeros((m, 3)), np.zeros((m, 3)), np.zeros(m, np.int64), np.zeros(m),
            np.zeros(m, np.int64))  # fmt: skip


@pytest.mark.parametrize(
    ("ids", "message"),
    [
        (np.array([0, 3]), r"drone indices in \[0, 3\), got 3"),
        (np.array([-1, 0]), r"drone indices in \[0, 3\), got -1"),
        (np.array([2**40]), r"drone indices in \[0, 3\), got 1099511627776"),
        (np.array([0.0, 1.7]), "1-D array of drone indices, got float64"),
        (np.zeros((1, 2), np.int64), r"1-D array of drone indices, got int64 of shape \(1, 2\)"),
    ],
)
def test_drone_ids_out_of_range_are_one_error(ids: np.ndarray, message: str) -> None:
    """The kernels index the per-drone arrays with the ids unchecked: an id out of range read
    and wrote outside them (a negative one wrapped round to another drone). Every public
    method that takes ids checks them once, before any state changes."""
    cfg = WindScheduleConfig(interval_s=3.0, blend_s=2.0)
    sched = GlobalWindSchedule(cfg, 3, horizon_s=30.0)
    sched.reset(np.arange(3), np.arange(3, dtype=np.uint64))
    before = (sched.key_speed.copy(), sched.generated.copy())
    m = ids.shape[0]
    with pytest.raises(GatetraceError, match=message):
        sched.reset(ids, np.zeros(m, np.uint64))
    with pytest.raises(GatetraceError, match=message):
        sched.materialize(ids)
    with pytest.raises(GatetraceError, match=message):
        _eval(sched, np.full(m, 29.0), ids)
    np.testing.assert_array_equal(sched.key_speed, before[0])
    np.testing.assert_array_equal(sched.generated, before[1])
    uniform = UniformWind(3, cfg, 30.0)
    with pytest.raises(GatetraceError, match=message):
        uniform.reset(ids, np.zeros(m, np.uint64))
    with pytest.raises(GatetraceError, match=message):
        uniform.sample(np.zeros((m, 3)), np.zeros(m), *_uniform_out(m), env_ids=ids)


def test_rows_that_do_not_match_the_drone_ids_are_one_error() -> None:
    """A time, seed or output array shorter than the ids was read or written past its end."""
    sched = GlobalWindSchedule(WindScheduleConfig(), 4, horizon_s=30.0)
    ids = np.array([0, 2, 3])
    with pytest.raises(GatetraceError, match="episode_seeds has 2 rows for 3 drone indices"):
        sched.reset(ids, np.zeros(2, np.uint64))
    sched.reset(ids, np.zeros(3, np.uint64))
    with pytest.raises(GatetraceError, match="t has 2 rows for 3 drone indices"):
        _eval(sched, np.zeros(2), ids)
    with pytest.raises(GatetraceError, match="t has 3 rows for 4 drone indices"):
        _eval(sched, np.zeros(3))  # all 4 drones
    vec = np.zeros((2, 3))
    with pytest.raises(GatetraceError, match="out_vec has 2 rows for 3 drone indices"):
        sched.evaluate(np.zeros(3), vec, env_ids=ids)
    uniform = UniformWind(4, WindScheduleConfig(), 30.0, zones=[(0.0, 0.0, 5.0)])
    uniform.reset(np.arange(4), np.zeros(4, np.uint64))
    out = _uniform_out(3)
    with pytest.raises(GatetraceError, match="pos has 2 rows for 3 drone indices"):
        uniform.sample(np.zeros((2, 3)), np.zeros(3), *out, env_ids=ids)
    assert not any(a.any() for a in out)  # nothing written


def test_a_schedule_object_where_its_settings_belong_is_one_error() -> None:
    """The wind models take the schedule's settings; given a built schedule (or a dict) they
    failed on an attribute deep inside, and now say what they take."""
    built = GlobalWindSchedule(WindScheduleConfig(), 2, 10.0)
    with pytest.raises(
        GatetraceError, match=r"WindScheduleConfig, got GlobalWindSchedule \(give its \.config\)"
    ):
        UniformWind(2, built, 10.0)
    with pytest.raises(GatetraceError, match=r"must be a WindScheduleConfig, got dict$"):
        GlobalWindSchedule({"speed_mps": 3.0}, 2, 10.0)
