"""Follow-ups of the env review: single envs in forked worker processes, ..."""

from __future__ import annotations

import multiprocessing
from queue import Empty

import gymnasium as gym
import numpy as np
import pytest

import gatetrace.env  # noqa: F401  (registers the ids)
from gatetrace._threads import launch_numba_pool
from gatetrace.env import UrbanDroneVectorEnv
from gatetrace.errors import GatetraceError

NO_FORK = "fork" not in multiprocessing.get_all_start_methods()


@pytest.fixture(autouse=True)
def _tmp_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


@pytest.mark.skipif(NO_FORK, reason="no fork on this platform")
@pytest.mark.parametrize("config", ["small", "default"])  # uniform wind, field wind
def test_single_envs_run_in_forked_async_workers_as_in_sync_ones(config) -> None:
    # Gymnasium's AsyncVectorEnv forks its workers on Linux. With numba's pool running on GNU
    # OpenMP in the parent (every env starts it), a parallel kernel in a forked child killed
    # it ("fork() called from a process already using GNU OpenMP, this is unsafe") and the
    # parent failed with a bare EOFError; the one-drone env now runs its kernels serially.
    launch_numba_pool()
    kw = {"config": config, "time_limit_s": 10.0}
    forked = gym.make_vec(
        "gatetrace/UrbanDrone-v1", num_envs=2, vectorization_mode="async",
        vector_kwargs={"context": "fork"}, **kw,
    )  # fmt: skip
    try:
        ref = gym.make_vec("gatetrace/UrbanDrone-v1", num_envs=2, vectorization_mode="sync", **kw)
        obs, _ = forked.reset(seed=3)
        ref_obs, _ = ref.reset(seed=3)
        np.testing.assert_array_equal(obs, ref_obs)
        rng = np.random.default_rng(0)
        for _ in range(25):  # (past the 20-step limit: autoresets too)
            a = rng.integers(0, 3, (2, 3))
            got, want = forked.step(a), ref.step(a)
            for x, y in zip(got[:4], want[:4], strict=True):
                np.testing.assert_array_equal(x, y)
    finally:
        forked.close()


def _batched_env_in_child(queue) -> None:
    try:
        env = UrbanDroneVectorEnv(2, config="small")
        env.reset(seed=0)
        env.step(np.ones((2, 3), np.int64))
        queue.put("ran")
    except GatetraceError as exc:
        queue.put(f"error: {exc}")


@pytest.mark.skipif(NO_FORK, reason="no fork on this platform")
def test_a_batched_env_in_a_forked_child_is_one_error_not_a_silent_kill() -> None:
    # its parallel kernels cannot run there on GNU OpenMP: the child was killed at its first
    # reset without a word (its parent waited on it for nothing); now one error says why
    import numba

    launch_numba_pool()
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_batched_env_in_child, args=(queue,))
    child.start()
    got = "no word"
    for _ in range(120):  # (until it says something or ends)
        try:
            got = queue.get(timeout=1)
            break
        except Empty:
            if not child.is_alive():
                break
    child.join(60)
    if numba.threading_layer() == "omp":
        assert got.startswith("error: a batch of 2 drones (UrbanDroneVectorEnv) runs parallel")
        assert "'spawn'" in got
    else:  # (a fork-safe threading layer: it runs)
        assert got == "ran"


def test_a_pilot_without_a_path_says_where_and_what_to_change() -> None:
    # a site whose only way is an 8 m corridor: the city's route check passes, the pilot's 6 m
    # clearance does not; the error named neither the points nor a setting to change
    import shapely

    from gatetrace.city.grid import build_grid
    from gatetrace.city.model import Building, City
    from gatetrace.env.pilot import ScriptedPilot

    walls = (
        Building(shapely.box(0, 25, 100, 200), 100.0),
        Building(shapely.box(25, 0, 200, 17), 100.0),
    )
    grid = build_grid(City(buildings=walls, size_m=200.0, name="corridor"), 2.0, use_cache=False)
    start, target = np.array([15.0, 15.0, 30.0]), np.array([185.0, 185.0, 30.0])
    grid.check_route(tuple(start), tuple(target), "start sw / target ne")  # (a route exists)
    with pytest.raises(GatetraceError) as err:
        ScriptedPilot(grid, 15.0, 0.5).plan(start, target)
    msg = str(err.value)
    assert "from (15.0, 15.0) m to (185.0, 185.0) m of city 'corridor'" in msg
    assert "narrower than 12 m" in msg and "--env-set altitude_m=" in msg


@pytest.mark.parametrize("gusts", [False, True])
def test_the_single_envs_serial_kernels_fly_the_batched_envs_steps(gusts: bool) -> None:
    # the one-drone env runs serial twins of the env's and the field wind's kernels; N of them
    # must still equal one batch of N, field wind and gusts included
    from gymnasium.vector import SyncVectorEnv

    from gatetrace.env import UrbanDroneEnv

    kw = {"config": "default", "time_limit_s": 8.0, "wind_options": {"gusts": gusts}}
    batch = UrbanDroneVectorEnv(3, autoreset_mode="SameStep", **kw)
    ref = SyncVectorEnv([lambda: UrbanDroneEnv(**kw) for _ in range(3)], autoreset_mode="SameStep")
    np.testing.assert_array_equal(batch.reset(seed=5)[0], ref.reset(seed=5)[0])
    for k in range(24):  # (past the 16-step limit)
        a = np.ones((3, 3), np.int64)
        a[:, 0] = (k // 3) % 3
        got, want = batch.step(a), ref.step(a)
        for x, y in zip(got[:4], want[:4], strict=True):
            np.testing.assert_array_equal(x, y)
        going = ~(got[2] | got[3])  # (SyncVectorEnv's info of a finished one is its reset's)
        np.testing.assert_array_equal(got[4]["wind"][going], want[4]["wind"][going])


@pytest.mark.parametrize(
    ("action", "dtype", "where"),
    [
        ([1, 1, np.nan], np.float64, "nan on drone 1, axis 2"),
        ([1, np.inf, 1], np.float32, "inf on drone 1, axis 1"),
        ([1, 1.5, 1], np.float64, "1.5 on drone 1, axis 1"),
        ([-1, 0, 1], np.int64, "-1 on drone 1, axis 0"),
        ([1, 1, 2**64 - 1], np.uint64, "18446744073709551615 on drone 1, axis 2"),  # (unwrapped)
    ],
)
def test_a_bad_action_is_named_by_its_drone_axis_and_value(action, dtype, where) -> None:
    # the error named no entry, called a NaN or an infinity a "non-integer entry", and did
    # not say what the indices mean (the paper writes the actions −1, 0, +1)
    venv = UrbanDroneVectorEnv(3, config="small")
    venv.reset(seed=0)
    acts = np.ones((3, 3), dtype=dtype)
    acts[1] = action
    acts[2] = action  # (a second bad row: counted, not named)
    with pytest.raises(GatetraceError, match=rf"got {where} \(and 1 more entry\)") as err:
        venv.step(acts)
    if "on drone 1, axis 0" in where:
        assert "the paper's −1, 0, +1 are 0, 1, 2 here" in str(err.value)
    single = gym.make("gatetrace/UrbanDrone-v1", config="small").unwrapped
    single.reset(seed=0)
    with pytest.raises(GatetraceError, match=rf"got {where.replace('drone 1, ', '')}$"):
        single.step(np.asarray(action, dtype=acts.dtype))
    venv.step(np.ones((3, 3), dtype=np.int64))  # the episodes go on


@pytest.mark.parametrize("altitude", [3.0, 58.0])
def test_a_pilot_at_an_altitude_without_room_for_its_clearance_says_so(altitude) -> None:
    # the clearance counts the ground and the ceiling, so below 6 m (or above 54.96 m) no
    # point has the pilot's 6 m; the error blamed streets narrower than 12 m, which no street
    # width would have helped (gatetrace demo --env-set altitude_m=3)
    from gatetrace.env import UrbanDroneEnv
    from gatetrace.env.pilot import ScriptedPilot

    b = UrbanDroneEnv("small", altitude_m=altitude).batch
    with pytest.raises(GatetraceError) as err:
        ScriptedPilot(b.grid, 15.0, 0.5).plan(b.corners[0], b.corners[2])
    msg = str(err.value)
    assert "counts the ground and the ceiling" in msg and "narrower" not in msg
    assert "an altitude between 6 m and 54.96 m" in msg and "altitude_m" in msg
    with pytest.raises(GatetraceError, match=r"no route with 8 m .* between 8 m and 52\.96 m"):
        UrbanDroneVectorEnv(2, config="small", altitude_m=altitude, start_reach=0.5)
    ScriptedPilot(b.grid, 15.0, 0.5).plan(b.corners[0] * [1, 1, 0] + [0, 0, 30], b.corners[2])


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"seed": -1}, r"^UrbanDroneVectorEnv seeds must be ≥ 0, got -1"),
        ({"seed": 1.5}, r"^UrbanDroneVectorEnv seed .* got 1\.5"),
        ({"seed": [1, 2, 3]}, r"^UrbanDroneVectorEnv got 3 seeds for 2 drones"),
        ({"copy": None}, r"^copy must be True or False, got None"),  # (returned the buffer)
        ({"copy": "no"}, r"^copy must be True or False, got 'no'"),  # (copied)
    ],
)
def test_a_bad_seed_or_copy_of_the_vector_env_is_refused_when_it_is_made(kw, match) -> None:
    # the seed was checked at the first reset only, where its error spoke of the reset's seed,
    # and a copy that is no bool was taken as its truth value
    with pytest.raises(GatetraceError, match=match):
        UrbanDroneVectorEnv(2, config="small", **kw)
    env = UrbanDroneVectorEnv(2, config="small", seed=[3, None], copy=np.True_)
    obs, _ = env.reset()
    assert obs is not env.batch.obs


@pytest.mark.parametrize("bad", [None, "abc", "0.5", True, [0.5]])
def test_a_start_reach_that_is_no_number_is_one_error(bad) -> None:
    # None and a list were Python's TypeError, "abc" its ValueError; "0.5" and True were taken
    env = UrbanDroneVectorEnv(2, config="small")
    with pytest.raises(GatetraceError, match=r"^start_reach must be a number in \(0, 1\], got "):
        env.set_start_reach(bad)
    assert env.start_reach == 1.0
    env.set_start_reach(np.float32(1.0))  # (a NumPy number is one)


@pytest.mark.parametrize(
    ("n", "config", "match"),
    [
        ("abc", None, r"^num_envs must be a whole number in \[1, 10000000\], got 'abc'"),
        (2.5, None, r"^num_envs must be a whole number .* got 2\.5"),  # (2 drones before)
        (True, None, r"^num_envs must be a whole number .* got True"),  # (1 drone before)
        (2, "small", r"^a DroneBatch's config must be an EnvConfig .* got str"),
    ],
)
def test_a_drone_batch_of_bad_arguments_is_one_error(n, config, match) -> None:
    # a string count was Python's ValueError, a preset name for the config an AttributeError
    from gatetrace.env import DroneBatch, env_preset

    with pytest.raises(GatetraceError, match=match):
        DroneBatch(n, env_preset("small") if config is None else config)
    assert DroneBatch(np.int64(2), env_preset("small")).n == 2


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"plan_res_m": 0.0}, "plan_res_m must be above 0, got 0.0"),  # (an OverflowError)
        ({"plan_res_m": float("nan")}, "plan_res_m must be above 0, got nan"),
        ({"dt": 0.0}, "dt must be above 0"),
        ({"margin_m": -1.0}, "margin_m must be ≥ 0"),
        ({"lookahead_m": "8"}, "lookahead_m must be ≥ 0, got '8'"),
    ],
)
def test_a_pilot_of_bad_settings_is_one_error(kw, match) -> None:
    from gatetrace.env import UrbanDroneEnv
    from gatetrace.env.pilot import ScriptedPilot

    grid = UrbanDroneEnv("small").batch.grid
    with pytest.raises(GatetraceError, match=rf"^the scripted pilot's {match}"):
        ScriptedPilot(grid, **{"v_max": 15.0, "dt": 0.5, **kw})
    ScriptedPilot(grid, np.float32(15.0), np.float64(0.5), margin_m=0)  # (NumPy numbers, a 0)


@pytest.mark.parametrize(
    "changes",
    [
        {"hold_steps": np.int64(5)},
        {"dt_s": np.float32(0.25), "time_limit_s": np.float64(30.0)},
        {"preference": np.float32(0.5), "random_corners": np.True_},
        {"wind_schedule": {"interval_s": np.int64(10), "speed_range_mps": [np.float32(1), 2.0]}},
    ],
)
def test_numpy_numbers_in_an_env_config_are_the_python_numbers_they_hold(changes) -> None:
    # kept as NumPy numbers, to_dict was no JSON (the trace metadata stored "5" and "0.5",
    # which from_dict refused), and np.True_ was refused as no bool
    import json

    from gatetrace.env import EnvConfig, env_preset

    for cfg in (env_preset("small", **changes), EnvConfig.from_dict({**changes, "city": "small"})):
        d = cfg.to_dict()
        back = EnvConfig.from_dict(json.loads(json.dumps(d, allow_nan=False)))
        assert back.to_dict() == d and back.max_steps == cfg.max_steps
        for name, value in changes.items():
            if name != "wind_schedule":
                assert type(d[name]) is type(value.item()) and d[name] == value.item()
    direct = EnvConfig(city="small", hold_steps=np.int64(7))
    assert type(direct.hold_steps) is int and direct.hold_steps == 7


def test_numpy_values_of_the_wind_options_are_json_and_fly_the_same() -> None:
    # an array of zone discs went into a trace's recorded env as its text, and the uniform
    # wind refused the np.float32 zone gain
    import json

    from gatetrace.env import EnvConfig, UrbanDroneEnv, env_preset

    zones = {"zones": np.array([[100.0, 100.0, 20.0]]), "zone_gain": np.float32(2.0)}
    cfg = env_preset("small", wind_options=zones)
    back = EnvConfig.from_dict(json.loads(json.dumps(cfg.to_dict(), allow_nan=False)))
    assert back.wind_options == {"zones": [[100.0, 100.0, 20.0]], "zone_gain": 2.0}
    obs = [UrbanDroneEnv(c).reset(seed=0)[0] for c in (cfg, back)]
    np.testing.assert_array_equal(obs[0], obs[1])


def test_numpy_numbers_of_a_wind_schedule_made_in_python_are_json_in_the_env_config() -> None:
    import json

    from gatetrace.env import EnvConfig
    from gatetrace.wind.schedule import WindScheduleConfig

    ws = WindScheduleConfig(speed_mps=np.float32(3.0), speed_range_mps=(np.float64(1), 4.0))
    d = json.loads(json.dumps(EnvConfig(city="small", wind_schedule=ws).to_dict()))
    assert d["wind_schedule"]["speed_mps"] == 3.0
    assert d["wind_schedule"]["speed_range_mps"] == [1.0, 4.0]
    want = WindScheduleConfig(speed_mps=3.0, speed_range_mps=(1.0, 4.0))
    assert EnvConfig.from_dict(d).wind_schedule == want
