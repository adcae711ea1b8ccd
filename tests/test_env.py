"""The single urban-drone env: Gymnasium API, observation, rewards, episode ends, MO form."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

import gatetrace.env as genv
from gatetrace.env import (
    OUTCOME_COLLISION,
    OUTCOME_SUCCESS,
    OUTCOME_TIMEOUT,
    REWARD_COMPONENTS,
    URBAN_DRONE_GROUPS,
    EnvConfig,
    UrbanDroneEnv,
    UrbanDroneVectorEnv,
    env_preset,
)
from gatetrace.env.pilot import ScriptedPilot
from gatetrace.errors import GatetraceError
from gatetrace.wind.schedule import WindScheduleConfig

CALM = WindScheduleConfig(mode="fixed", speed_mps=0.0, random_initial=False, random_direction=False)
HOVER = np.array([1, 1, 1])
DIAG = np.array([2, 2, 1])


@pytest.fixture(autouse=True)
def _tmp_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


def _rollout(env: gym.Env, seed: int, n: int, action_seed: int) -> list:
    rng = np.random.default_rng(action_seed)
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    for _ in range(n):
        obs, r, te, tr, info = env.step(rng.integers(0, 3, 3))
        out.append((obs, r, te, tr, info))
        if te or tr:
            obs, info = env.reset()
            out.append((obs, info))
    return out


def test_field_wind_blocks_on_the_collision_map() -> None:
    env = UrbanDroneEnv(config=env_preset("default", resolution_m=4.0))
    batch = env.unwrapped.batch
    assert batch.wind.height_res == 4.0 == batch.grid.res
    np.testing.assert_array_equal(batch.wind.height, batch.grid.height)


def test_no_detour_bonus_for_flying_into_a_building() -> None:
    # The field wind reports no near zone inside a building; on a crash from a zone's vicinity
    # that once read as "left the vicinity nearer the target" and paid +10 against the −10.
    n = 1024
    venv = UrbanDroneVectorEnv(n, config=env_preset("default"), autoreset_mode="SameStep")
    venv.reset(seed=0)
    rng = np.random.default_rng(1)
    batch = venv.batch
    det = REWARD_COMPONENTS.index("detour")
    crashes_from_near = bonuses = 0
    for _ in range(80):
        near_before = batch.near.copy()
        a = np.stack(
            [rng.choice(3, n, p=[0.1, 0.3, 0.6]), rng.choice(3, n, p=[0.1, 0.3, 0.6]),
             rng.choice(3, n, p=[0.2, 0.6, 0.2])], axis=1,
        )  # fmt: skip
        _, _, _, _, info = venv.step(a)
        crash = info["outcome"] == OUTCOME_COLLISION
        crashes_from_near += int(np.count_nonzero(crash & (near_before >= 0)))
        bonuses += int(np.count_nonzero(info["reward_components"][:, det] > 0))
        assert np.all(info["reward_components"][crash, det] <= 0.0)
    assert crashes_from_near > 100  # the case arises often
    assert bonuses > 0  # and passing a zone still pays


@pytest.mark.parametrize("centre", [(48.0, 48.0), (48.0, 30.0)])
def test_no_detour_bonus_for_leaving_a_zone_from_the_start(centre) -> None:
    # a zone disc around the start (inside it), or beside it (near it): flying away from the
    # corner toward the target neither passes the zone nor comes near it, so pays nothing
    calm = WindScheduleConfig(
        mode="fixed", speed_mps=0.0, random_initial=False, random_direction=False
    )
    env = UrbanDroneEnv(
        config="small", wind_schedule=calm, wind_options={"zones": [(*centre, 10.0)]}
    )
    _, info = env.reset(seed=0)
    b = env.batch
    assert (b.zone[0] == 0) if centre == (48.0, 48.0) else (b.zone[0] == -1 and b.near[0] == 0)
    det = REWARD_COMPONENTS.index("detour")
    paid = []
    for _ in range(8):
        _, _, term, _, info = env.step([2, 2, 1])
        paid.append(info["reward_components"][det])
        assert not term
    assert b.near[0] == -1  # it has left the zone's vicinity
    assert max(paid) <= 0.0, paid


@pytest.mark.parametrize(
    ("moves", "paid"),
    [
        # east past the disc at (90, 26) (22 m south of the path): leaves its vicinity 26 m
        # nearer the target, a pass
        ([[2, 1, 1]] * 10, True),
        # east into the vicinity, then north out of it only 6 m nearer: no pass
        ([[2, 1, 1]] * 3 + [[1, 2, 1]] * 2, False),
    ],
)
def test_the_detour_bonus_needs_a_pass(moves, paid) -> None:
    calm = WindScheduleConfig(
        mode="fixed", speed_mps=0.0, random_initial=False, random_direction=False
    )
    env = UrbanDroneEnv(
        config="small", wind_schedule=calm, wind_options={"zones": [(90.0, 26.0, 10.0)]}
    )
    env.reset(seed=0)
    det = REWARD_COMPONENTS.index("detour")
    bonus, seen_near = 0.0, False
    for a in moves:
        _, _, term, _, info = env.step(a)
        assert not term and env.batch.zone[0] == -1  # never inside the disc
        seen_near |= bool(env.batch.near[0] == 0)
        bonus += max(info["reward_components"][det], 0.0)
    assert seen_near and env.batch.near[0] == -1
    assert bonus == (10.0 if paid else 0.0)


@pytest.mark.filterwarnings("ignore:.*reward returned by `step\\(\\)` must be a float")
def test_check_env_passes_for_scalar_and_vector_reward() -> None:
    check_env(gym.make("gatetrace/UrbanDrone-v1", config="small").unwrapped, skip_render_check=True)
    check_env(
        gym.make("gatetrace/UrbanDroneMO-v1", config="small").unwrapped, skip_render_check=True
    )


def test_render_without_a_render_mode_renders_nothing() -> None:
    # Gymnasium's convention for render_mode None (the envs' only one): no render is computed;
    # render() raised a bare NotImplementedError, in the vector env too
    envs = [
        gym.make("gatetrace/UrbanDrone-v1", config="small"),
        gym.make_vec("gatetrace/UrbanDrone-v1", 2, vectorization_mode="vector_entry_point",
                     config="small"),
    ]  # fmt: skip
    for env in envs:
        env.reset(seed=0)
        assert env.render_mode is None and env.render() is None
        env.close()


def test_same_seed_same_rollout_and_other_seed_differs() -> None:
    a = _rollout(UrbanDroneEnv("small"), 11, 150, 5)
    b = _rollout(UrbanDroneEnv("small"), 11, 150, 5)
    c = _rollout(UrbanDroneEnv("small"), 12, 150, 5)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x[0], y[0])
        for k in x[-1]:
            np.testing.assert_array_equal(x[-1][k], y[-1][k])
        assert x[1:-1] == y[1:-1]
    assert not np.array_equal(a[0][0], c[0][0])  # another seed: another ω0 and wind


def test_single_env_seeds_as_the_vector_env_takes_them() -> None:
    # drone i of a vector env reset with seed s flies UrbanDroneEnv().reset(seed=s + i); with
    # a NumPy s that was gymnasium's "Seed must be a python integer"
    venv = UrbanDroneVectorEnv(2, config="small")
    obs, _ = venv.reset(seed=np.int64(5))
    for i in range(2):
        o, _ = UrbanDroneEnv("small").reset(seed=np.int64(5) + i)
        np.testing.assert_array_equal(o, obs[i])
    for bad in (-1, 2.5, "3", True, [1]):
        with pytest.raises(GatetraceError, match="reset seed must be None or a whole number"):
            UrbanDroneEnv("small").reset(seed=bad)


def test_reset_observation_layout() -> None:
    env = UrbanDroneEnv("small", preference=0.3)
    obs, info = env.reset(seed=0)
    city = env.batch.city
    scale = np.array([city.size_m, city.size_m, city.ceiling_m])
    pos, target = info["position"], info["target"]
    assert obs.dtype == np.float32 and obs.shape == (URBAN_DRONE_GROUPS.obs_dim,)
    np.testing.assert_allclose(pos, [48.0, 48.0, 30.0])
    np.testing.assert_allclose(target, [208.0, 208.0, 30.0])
    np.testing.assert_allclose(obs[URBAN_DRONE_GROUPS["goal"].slice], (target - pos) / scale, 1e-6)
    np.testing.assert_array_equal(obs[URBAN_DRONE_GROUPS["kinematics"].slice], 0.0)
    w = info["wind"] / env.batch.max_wind
    np.testing.assert_allclose(obs[URBAN_DRONE_GROUPS["wind"].slice], w, atol=1e-6)
    np.testing.assert_allclose(obs[URBAN_DRONE_GROUPS["position"].slice], pos / scale, 1e-6)
    d_tower = np.linalg.norm(np.array(city.towers) - pos[:2], axis=1)
    assert obs[12] == float((d_tower < city.coverage_radius_m).any()) == info["coverage"]
    np.testing.assert_allclose(obs[13:15], [0.3, 0.7], atol=1e-7)
    assert obs[15] == pytest.approx(min(info["clearance"], 50.0) / 50.0, abs=1e-6)
    # options override the config's preference for one episode
    obs, _ = env.reset(options={"preference": 0.9})
    np.testing.assert_allclose(obs[13:15], [0.9, 0.1], atol=1e-7)


def test_velocity_is_command_plus_wind() -> None:
    env = UrbanDroneEnv(
        "small",
        wind_schedule=WindScheduleConfig(
            mode="fixed",
            speed_mps=2.0,
            direction_deg=90.0,
            random_initial=False,
            random_direction=False,
        ),
    )
    _, info0 = env.reset(seed=1)
    _, _, _, _, info = env.step(np.array([2, 1, 1]))
    np.testing.assert_allclose(info["velocity"], [15.0, 2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(info["position"] - info0["position"], [7.5, 1.0, 0.0], atol=1e-12)


def test_progress_rewards_telescope_and_time_penalty_scales_with_w0() -> None:
    env = UrbanDroneEnv("small", wind_schedule=CALM, preference=0.25)
    _, info = env.reset(seed=0)
    d0 = np.linalg.norm(info["target"] - info["position"])
    comps = []
    for _ in range(6):
        _, r, _, _, info = env.step(DIAG)
        comps.append(info["reward_components"])
        assert r == pytest.approx(info["reward_components"].sum(), abs=1e-12)
    comps = np.array(comps)
    d = np.linalg.norm(info["target"] - info["position"])
    assert comps[:, 0].sum() == pytest.approx((d0 - d) / d0 * 100.0, rel=1e-9)
    np.testing.assert_allclose(comps[:, 1], -0.01 * 0.25)
    cov = comps[:, 2]
    assert set(np.round(cov, 12)) <= {0.0, -0.0075}


def test_hover_until_timeout_is_truncation() -> None:
    env = UrbanDroneEnv("small", wind_schedule=CALM, time_limit_s=5.0)
    env.reset(seed=0)
    for k in range(10):
        _, _, te, tr, info = env.step(HOVER)
        assert not te
        assert tr == (k == 9)
    assert info["outcome"] == OUTCOME_TIMEOUT and info["elapsed_steps"] == 10
    with pytest.raises(GatetraceError, match="reset"):
        env.step(HOVER)


@settings(max_examples=30)
@given(st.integers(0, 5), st.floats(0.02, 0.98), st.floats(0.02, 0.98), st.floats(0.02, 0.98))
def test_position_inside_a_building_ends_as_collision(k, u, v, w) -> None:
    env = UrbanDroneEnv("small", wind_schedule=CALM)
    env.reset(seed=0)
    b = env.batch.city.buildings[k]
    x0, y0, x1, y1 = b.footprint.bounds
    env.batch.pos[0] = [x0 + u * (x1 - x0), y0 + v * (y1 - y0), w * min(b.height_m, 60.0)]
    _, _, te, tr, info = env.step(HOVER)
    assert te and not tr and info["outcome"] == OUTCOME_COLLISION
    assert info["reward_components"][REWARD_COMPONENTS.index("collision")] == -10.0


@settings(max_examples=30)
@given(st.sampled_from(["x-", "x+", "y-", "y+", "z-", "z+"]), st.floats(0.0, 50.0))
def test_position_outside_the_volume_ends_as_collision(side, depth) -> None:
    env = UrbanDroneEnv("small", wind_schedule=CALM)
    env.reset(seed=0)
    size, ceil = env.batch.city.size_m, env.batch.city.ceiling_m
    p = {
        "x-": [-depth, 5, 20],
        "x+": [size + depth, 5, 20],
        "y-": [5, -depth, 20],
        "y+": [5, size + depth, 20],
        "z-": [5, 5, -depth],
        "z+": [5, 5, ceil + depth],
    }[side]
    env.batch.pos[0] = p
    _, _, te, _, info = env.step(HOVER)
    assert te and info["outcome"] == OUTCOME_COLLISION


def test_flying_into_a_wall_collides_on_the_path() -> None:
    env = UrbanDroneEnv("small", wind_schedule=CALM)
    env.reset(seed=0)
    # 1 m south of the north-west tower (y from 140): one step north (7.5 m) would cross it
    env.batch.pos[0] = [80.0, 139.0, 30.0]
    _, _, te, _, info = env.step(np.array([1, 2, 1]))
    assert te and info["outcome"] == OUTCOME_COLLISION
    assert 139.0 < info["position"][1] <= 141.0  # stopped at the wall, not 7.5 m further


def test_cutting_the_corner_of_a_building_collides() -> None:
    # one step north-west (7.5 m each way, samples 1.25 m apart) past the south-west corner of
    # the north-west tower (60, 140): the path crosses the tower's 0.8 m corner, which no
    # sample of the path lay in, so the drone flew through the building without a collision
    env = UrbanDroneEnv("small", wind_schedule=CALM)
    env.reset(seed=0)
    env.batch.pos[0] = [62.275, 138.525, 30.0]
    _, _, te, _, info = env.step(np.array([0, 2, 1]))
    assert te and info["outcome"] == OUTCOME_COLLISION
    assert env.batch.grid.collides(info["position"])[0]
    np.testing.assert_allclose(info["position"], [60.8, 140.0, 30.0], atol=1e-3)  # its entry


@settings(max_examples=60, deadline=None)
@given(
    st.floats(1.0, 255.0),
    st.floats(1.0, 255.0),
    st.floats(1.0, 59.0),
    st.tuples(st.integers(0, 2), st.integers(0, 2), st.integers(0, 2)),
)
def test_a_step_collides_iff_its_path_meets_the_height_map(x, y, z, action) -> None:
    # the path of a step, densely sampled: no colliding point before the stop, and a step that
    # does not collide has none at all (also in a cell corner that the step only cuts)
    env = UrbanDroneEnv("small", wind_schedule=CALM)
    env.reset(seed=0)
    grid = env.batch.grid
    start = np.array([x, y, z])
    if grid.collides(start)[0]:
        return
    env.batch.pos[0] = start
    _, _, te, _, info = env.step(np.array(action))
    end = start + (np.array(action) - 1.0) * env.config.v_max_mps * env.config.dt_s
    f = np.linspace(0.0, 1.0, 4001)[:, None]
    path = start + f * (end - start)
    hits = grid.collides(path)
    collided = info["outcome"] == OUTCOME_COLLISION
    assert collided == te and (collided or not hits.any())
    if collided:  # (also where the path only grazes a cell, between two of the dense points)
        stop = info["position"]
        assert grid.collides(stop)[0]
        frac = np.linalg.norm(stop - start) / np.linalg.norm(end - start)
        np.testing.assert_allclose(stop, start + frac * (end - start), atol=1e-9)  # on the path
        before = np.linalg.norm(path - start, axis=1) < np.linalg.norm(stop - start) - 1e-3
        assert not hits[before].any()
    else:
        np.testing.assert_allclose(info["position"], end)


def test_scripted_pilot_solves_small_and_random_policy_does_not() -> None:
    env = UrbanDroneEnv("small")
    pilot = ScriptedPilot(env.batch.grid, env.config.v_max_mps, env.config.dt_s)
    outcomes, lengths = [], []
    for ep in range(12):
        _, info = env.reset(seed=ep)
        pilot.plan(info["position"], info["target"])
        te = tr = False
        while not (te or tr):
            _, _, te, tr, info = env.step(pilot.act(info["position"], info["wind"]))
        outcomes.append(int(info["outcome"]))
        lengths.append(int(info["elapsed_steps"]))
        if info["outcome"] == OUTCOME_SUCCESS:
            assert info["reward_components"][REWARD_COMPONENTS.index("success")] == 10.0
            assert info["hold"] == env.config.hold_steps
    assert outcomes.count(OUTCOME_SUCCESS) >= 11
    assert min(lengths) > env.config.hold_steps + 18  # ~21 steps of flight (226 m) first
    rng = np.random.default_rng(0)
    random_success = 0
    for ep in range(20):
        env.reset(seed=100 + ep)
        while True:
            _, _, te, tr, info = env.step(rng.integers(0, 3, 3))
            if te or tr:
                break
        random_success += int(info["outcome"] == OUTCOME_SUCCESS)
    assert random_success == 0


@pytest.mark.parametrize("wind", ["calm", "preset"])
@pytest.mark.parametrize(
    ("config", "pairs"),
    [
        ("small", [(a, b) for a in ("sw", "se", "ne", "nw") for b in ("sw", "se", "ne", "nw")]),
        ("default", [("sw", "ne"), ("nw", "se")]),
    ],
)
def test_scripted_pilot_reaches_every_target_without_crossing_a_building(config, pairs, wind):
    # the docs' claim (every episode a success) on each start/target pair of the built-in
    # cities, calm and in the preset's wind, and no step's path through the height map
    for a, b in [(a, b) for a, b in pairs if a != b]:
        kw = {"wind_schedule": CALM} if wind == "calm" else {}
        env = UrbanDroneEnv(config, start_corner=a, target_corner=b, **kw)
        grid = env.batch.grid
        pilot = ScriptedPilot(grid, env.config.v_max_mps, env.config.dt_s)
        _, info = env.reset(seed=3)
        pilot.plan(info["position"], info["target"])
        te = tr = False
        f = np.linspace(0.0, 1.0, 41)[1:, None]
        while not (te or tr):
            p0 = info["position"]
            _, _, te, tr, info = env.step(pilot.act(info["position"], info["wind"]))
            assert not grid.collides(p0 + f * (info["position"] - p0)).any(), (a, b)
        assert info["outcome"] == OUTCOME_SUCCESS, (a, b, int(info["outcome"]))


def _zone_env(zone):
    return UrbanDroneEnv("small", wind_schedule=CALM, wind_options={"zones": [zone]})


def test_detour_penalty_inside_and_bonus_once_when_passing_near() -> None:
    det = REWARD_COMPONENTS.index("detour")
    # a zone on the diagonal: flying straight through is penalised and earns no bonus
    env = _zone_env((128.0, 128.0, 20.0))
    env.reset(seed=0)
    through = []
    for _ in range(20):
        _, _, te, _, info = env.step(DIAG)
        through.append(info["reward_components"][det])
        assert not te
    through = np.array(through)
    assert (through < 0).sum() >= 3 and through.min() >= -0.1 and through.max() == 0.0
    # a zone whose edge passes 12 m from the path: +10 exactly once, no penalty
    off = 20.0 + 12.0
    env = _zone_env((128.0 + off / np.sqrt(2), 128.0 - off / np.sqrt(2), 20.0))
    env.reset(seed=0)
    near = [env.step(DIAG)[4]["reward_components"][det] for _ in range(20)]
    assert sorted(near)[-1] == 10.0 and sorted(near)[-2] == 0.0 and min(near) == 0.0
    # the same zone approached and then turned away from: it was not passed, so no bonus
    env.reset(seed=0)
    near_id = env.unwrapped.batch.near
    back = []
    while near_id[0] < 0:
        back.append(env.step(DIAG)[4]["reward_components"][det])
    for _ in range(2):  # a step nearer, then back out the way it came
        back.append(env.step(DIAG)[4]["reward_components"][det])
    while near_id[0] >= 0:
        back.append(env.step(np.array([0, 0, 1]))[4]["reward_components"][det])
    assert len(back) > 10 and back == [0.0] * len(back)
    # ... and loitering past it afterwards pays once, on leaving it nearer the target
    later = []
    for _ in range(30):
        _, _, te, _, info = env.step(DIAG)
        later.append(info["reward_components"][det])
        if te:
            break
    assert sorted(later)[-1] == 10.0 and sorted(later)[-2] == 0.0


@pytest.mark.filterwarnings("ignore:.*reward returned by `step\\(\\)` must be a float")
def test_mo_env_vector_reward_and_linear_scalarisation() -> None:
    from mo_gymnasium.wrappers import LinearReward

    mo = gym.make("gatetrace/UrbanDroneMO-v1", config="small")
    assert mo.unwrapped.reward_space.shape == (6,)
    lin = LinearReward(mo, weight=np.ones(6, dtype=np.float32))
    sc = gym.make("gatetrace/UrbanDrone-v1", config="small")
    lin.reset(seed=4)
    sc.reset(seed=4)
    rng = np.random.default_rng(1)
    for _ in range(40):
        a = rng.integers(0, 3, 3)
        _, r_lin, te, tr, info = lin.step(a)
        _, r_sc, te2, tr2, _ = sc.step(a)
        np.testing.assert_allclose(info["vector_reward"], info["reward_components"])
        assert r_lin == pytest.approx(r_sc, abs=1e-5)
        assert (te, tr) == (te2, tr2)
        if te or tr:
            lin.reset()
            sc.reset()


def test_vector_rewards_lie_in_the_reward_space() -> None:
    # the space was float32 while the rewards are float64 arrays: contains() was always False
    mo = UrbanDroneEnv("small", reward_mode="vector")
    venv = UrbanDroneVectorEnv(8, config="small", reward_mode="vector", autoreset_mode="SameStep")
    mo.reset(seed=2)
    venv.reset(seed=2)
    rng = np.random.default_rng(3)
    for _ in range(60):
        a = rng.integers(0, 3, (8, 3))
        _, r, te, tr, _ = mo.step(a[0])
        assert mo.reward_space.contains(r), r
        if te or tr:
            mo.reset()
        _, rv, _, _, _ = venv.step(a)
        assert venv.reward_space.contains(rv), rv


def test_groups_reexported_and_presets() -> None:
    assert genv.URBAN_DRONE_GROUPS.sizes == (3, 3, 3, 3, 1, 2, 1)
    small = env_preset("small")
    assert small.city == "small" and small.max_steps == 120
    assert EnvConfig().max_steps == 600 and EnvConfig().steps_per_second == 2.0
    assert EnvConfig.from_dict(small.to_dict()) == small
    assert env_preset("small", dt_s=0.25).max_steps == 240


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("dt_s", 0.0),
        ("time_limit_s", -1.0),
        ("v_max_mps", 0.0),
        ("target_radius_m", 0.0),
        ("hold_steps", 0),
        ("start_corner", "north"),
        ("sensor_range_m", 0.1),
        ("preference", 1.5),
        ("resolution_m", 0.01),
        ("geojson_fit", "stretch"),
        ("geojson_crs", " "),
        ("geojson_default_height_m", 0.0),
        ("geojson_default_height_m", 2000.5),
        # wrong types: a TypeError from a comparison, a ValueError from int(nan), or accepted
        ("dt_s", "0.5"),
        ("time_limit_s", None),
        ("resolution_m", [2.0]),
        ("v_max_mps", True),
        ("hold_steps", float("nan")),
        ("hold_steps", float("inf")),
        ("hold_steps", None),
        ("random_corners", "false"),
        ("geojson_repair", 1),
        ("wind_options", 1),
        ("city_seed", 1.5),
        ("start_corner", ["sw"]),
        ("preference", "0.5"),
    ],
)
def test_config_errors_name_the_field(field, value) -> None:
    with pytest.raises(GatetraceError, match=field):
        EnvConfig(**{field: value})


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        # the same small city (or site) was built whatever the seed, silently, where `gatetrace
        # city` refuses --seed with such a city
        ({"city": "small", "city_seed": 3}, "city_seed applies to the manhattan city only"),
        ({"city": "small", "city_seed": -1}, "city_seed applies to the manhattan city only"),
        ({"city": "site.geojson", "city_seed": 1}, "not to 'site.geojson'"),
    ],
)
def test_a_city_seed_that_seeds_nothing_is_refused(changes, match) -> None:
    with pytest.raises(GatetraceError, match=match):
        EnvConfig(**changes)
    with pytest.raises(GatetraceError, match=match):
        env_preset("small" if changes.get("city") == "small" else "default", **changes)
    assert EnvConfig(city_seed=3).city_seed == 3  # the manhattan generator's seed
    assert EnvConfig(city="small", city_seed=0).city == "small"


@pytest.mark.parametrize(
    ("action", "match"),
    [
        ([1, 1], "shape"),
        ([1, 1, 1, 1], "shape"),
        (np.ones((2, 3), np.int64), "shape"),
        (None, "shape"),
        ("abc", "shape"),
        ([1, [1, 1], 1], "shape"),  # (numpy's 'inhomogeneous shape' ValueError before)
        ([[1, 1, 1], [1]], "shape"),
        ([1.0, 1.0, np.nan], "whole numbers"),
        ([1.5, 1, 1], "whole numbers"),
        ([3, 1, 1], r"\{0, 1, 2\}"),
        ([-1, 1, 1], r"\{0, 1, 2\}"),
    ],
)
def test_single_env_refuses_an_action_outside_the_space(action, match) -> None:
    # one GatetraceError naming the problem, not numpy's reshape error; the episode goes on
    env = UrbanDroneEnv("small")
    env.reset(seed=0)
    with pytest.raises(GatetraceError, match=match):
        env.step(action)
    _, _, te, tr, info = env.step([[1, 1, 1]])  # one action given as [1, 3]: accepted
    assert info["elapsed_steps"] == 1 and not (te or tr)


def test_an_unknown_keyword_setting_is_one_error_naming_the_settings() -> None:
    # a typo in gym.make(..., dtt=0.5) or UrbanDroneEnv(..., speed=3) was a TypeError from
    # EnvConfig.__init__
    for make in (
        lambda: UrbanDroneEnv("small", speed=3),
        lambda: UrbanDroneVectorEnv(2, config="small", speed=3),
        lambda: gym.make("gatetrace/UrbanDrone-v1", config="small", speed=3),
        lambda: EnvConfig().replace(speed=3),
    ):
        with pytest.raises(GatetraceError, match=r"unknown env setting.*speed; the settings are"):
            make()
    # a schedule mapping changes fields of the config's own schedule, as env_preset does
    ws = UrbanDroneEnv("small", wind_schedule={"speed_mps": 1.0}).config.wind_schedule
    assert ws.speed_mps == 1.0 and ws.speed_range_mps == (0.0, 2.0)


def test_default_height_accepts_every_building_height() -> None:
    # the same bound as a building's own height: a 1,500 m default is a tall tower, not an error
    site = "site.geojson"  # (a built-in city refuses GeoJSON settings)
    assert EnvConfig(city=site, geojson_default_height_m=1500.0).geojson_default_height_m == 1500.0
    assert EnvConfig(city=site, geojson_default_height_m=2000.0).geojson_default_height_m == 2000.0


def test_scene_errors() -> None:
    with pytest.raises(GatetraceError, match="below the ceiling"):
        UrbanDroneEnv("small", altitude_m=70.0)
    with pytest.raises(GatetraceError, match="inside a building"):
        UrbanDroneEnv("small", altitude_m=10.0, corner_margin_m=110.0)  # sw point in a low block
    with pytest.raises(GatetraceError, match="preset"):
        env_preset("huge")
    with pytest.raises(GatetraceError, match="unknown env setting"):
        EnvConfig.from_dict({"speed": 3})


def test_random_corner_pairs_cover_all_corners_and_differ() -> None:
    env = UrbanDroneEnv("small", random_corners=True)
    starts, pairs = set(), set()
    for ep in range(40):
        _, info = env.reset(seed=ep)
        s = tuple(np.round(info["position"][:2]))
        t = tuple(np.round(info["target"][:2]))
        assert s != t
        starts.add(s)
        pairs.add((s, t))
    assert len(starts) == 4 and len(pairs) >= 9  # 12 ordered pairs possible


@pytest.mark.parametrize("bound", [float("nan"), float("inf"), -1.0])
def test_a_wind_model_without_a_finite_speed_bound_is_refused(monkeypatch, bound) -> None:
    # a field library or surrogate prediction holding a NaN has a NaN bound: every wind
    # observation was NaN (x / NaN), or 0 with an infinite one, without a word
    import gatetrace.env.core as core

    make = core.make_wind_model

    def broken(*args, **kwargs):
        model = make(*args, **kwargs)
        model.max_speed = bound
        return model

    monkeypatch.setattr(core, "make_wind_model", broken)
    with pytest.raises(GatetraceError, match="wind model's max_speed"):
        UrbanDroneEnv("small")


@pytest.mark.filterwarnings("ignore:.*out of date")
def test_the_old_env_id_names_the_current_version() -> None:
    # v1: the path's collision check follows every cell it crosses (v0 missed corner cuts)
    with pytest.raises(gym.error.DeprecatedEnv, match="UrbanDrone-v1"):
        gym.make("gatetrace/UrbanDrone-v0")


@pytest.mark.parametrize(
    ("time_limit_s", "dt_s", "steps"),
    [
        (1.25, 0.5, 3),  # 2.5 steps: a half is rounded up (Python's round gave 2, to even)
        (2.25, 0.5, 5),  # (4.5: round gave 4)
        (0.75, 0.5, 2),
        (0.35, 0.1, 4),  # 3.5 as written (the float quotient 3.4999999999999996 gave 3)
        (0.3, 0.1, 3),  # (the float quotient is 2.9999999999999996)
        (1.1, 0.1, 11),  # (11.000000000000002)
        (1.24, 0.5, 2),
        (300.0, 0.5, 600),
    ],
)
def test_max_steps_rounds_the_written_quotient_half_up(time_limit_s, dt_s, steps) -> None:
    assert EnvConfig(time_limit_s=time_limit_s, dt_s=dt_s).max_steps == steps


@given(
    st.integers(1, 100_000),
    st.sampled_from([0.01, 0.02, 0.05, 0.1, 0.2, 0.25, 0.3, 0.5, 0.7, 1.0, 1.5, 3.3, 10.0]),
)
def test_max_steps_of_k_steps_of_time_is_k(k, dt_s) -> None:
    # (the vector env turns max_episode_steps=k into time_limit_s = k × dt_s)
    from decimal import Decimal

    if k * dt_s <= 1e6:
        assert EnvConfig(time_limit_s=k * dt_s, dt_s=dt_s).max_steps == k
        half = float(Decimal(2 * k + 1) / 2 * Decimal(repr(dt_s)))  # k + ½ steps, as written
        assert EnvConfig(time_limit_s=half, dt_s=dt_s).max_steps == k + 1


def test_an_episode_of_a_half_step_more_lasts_the_rounded_up_steps() -> None:
    env = UrbanDroneEnv("small", wind_schedule=CALM, time_limit_s=1.25)  # 2.5 steps of 0.5 s
    env.reset(seed=0)
    ends = [env.step(np.ones(3, np.int64))[3] for _ in range(3)]
    assert ends == [False, False, True]


@settings(max_examples=12, deadline=None)
@given(
    st.sampled_from([1.0, 0.3, 0.02, 0.005, 0.001]),
    st.floats(0.5, 127.0),
    st.booleans(),
    st.sampled_from([(15.0, 0.5), (200.0, 10.0), (0.1, 0.01), (40.0, 2.0)]),
    st.floats(0.0, 20.0),
)
def test_rewards_lie_in_the_reward_space_for_every_config(
    reach, margin, random_corners, speed_dt, wind_mps
) -> None:
    # a start within a step of the target (a start curriculum at a low reach, adjacent random
    # corners near the middle) made the distance term −1,185 … +1,145 for a space of ±100
    from hypothesis import assume

    v_max, dt = speed_dt
    wind = WindScheduleConfig(mode="fixed", speed_mps=wind_mps, random_initial=False)
    try:
        venv = genv.UrbanDroneVectorEnv(
            64,
            config="small",
            reward_mode="vector",
            autoreset_mode="SameStep",
            start_reach=reach if not random_corners else 1.0,
            random_corners=random_corners,
            corner_margin_m=margin,
            v_max_mps=v_max,
            dt_s=dt,
            time_limit_s=max(60.0, dt),
            wind_schedule=wind,
        )
    except GatetraceError:  # (a corner inside a building, no free route)
        assume(False)
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(30):
        _, r, *_ = venv.step(rng.integers(0, 3, (64, 3)))
        assert venv.reward_space.contains(r), r[~np.all(np.abs(r) <= 100.0, axis=1)]


def test_the_step_limit_is_read_once_per_env_not_at_every_step(monkeypatch) -> None:
    # every step's finish read EnvConfig.max_steps, an exact decimal quotient of ~0.1 ms
    calls = []
    exact = EnvConfig.max_steps

    def counted(self):
        calls.append(1)
        return exact.fget(self)

    monkeypatch.setattr(EnvConfig, "max_steps", property(counted))
    env = UrbanDroneEnv("small", wind_schedule=CALM, time_limit_s=5.0)
    venv = genv.UrbanDroneVectorEnv(2, config="small", wind_schedule=CALM, time_limit_s=5.0)
    env.reset(seed=0)
    venv.reset(seed=0)
    before = len(calls)
    for k in range(10):
        truncated = env.step(HOVER)[3]
        assert truncated == (k == 9)  # (the 10-step limit holds)
        venv.step(np.ones((2, 3), np.int64))
    assert len(calls) == before


@pytest.mark.parametrize(
    "changes",
    [
        {"geojson_crs": "EPSG:2263"},
        {"geojson_repair": True},
        {"geojson_fit": "scale", "geojson_height_unit": "ft"},
        {"geojson_default_height_m": 12.0},
    ],
)
def test_geojson_settings_for_a_built_in_city_are_refused(changes) -> None:
    # they were ignored without a word (`--env-set geojson_crs=EPSG:2263` on the built-in
    # city), where `gatetrace city` refuses the same options for a built-in city
    for city in ("manhattan", "small"):
        with pytest.raises(
            GatetraceError, match=f"to a GeoJSON city only, not to the built-in {city!r}"
        ):
            EnvConfig(city=city, **changes)
    with pytest.raises(GatetraceError, match=next(iter(changes))):
        env_preset("small", **changes)
    with pytest.raises(GatetraceError, match="GeoJSON city only"):
        EnvConfig.from_dict({**EnvConfig().to_dict(), **changes})
    site = EnvConfig(city="site.geojson", **changes)  # (a site's: as given)
    assert all(getattr(site, k) == v for k, v in changes.items())
    assert EnvConfig.from_dict(site.to_dict()) == site


# -- SPEC §2–§4 quantities, each on a hand-made situation worked out by hand -----------------


def _placed(env: UrbanDroneEnv, pos, action=HOVER):
    """One step of ``env`` from ``pos`` (set on the drone just before the step)."""
    env.batch.pos[0] = pos
    return env.step(np.array(action))


def test_the_default_task_is_the_papers_scene() -> None:
    # SPEC §2/§4: a 914.4 m square (3,000 ft) under a 60.96 m (200 ft) ceiling, two towers of
    # 250 m coverage, opposite corners (sw → ne, 15 m inside, at 30 m), v_max 15 m/s, dt 0.5 s
    # (a second is 2 steps), a 10 m target radius held 20 steps, a 300 s limit (600 steps)
    env = UrbanDroneEnv(EnvConfig(), wind_schedule=CALM)  # (the default preset, uniform wind)
    city, cfg = env.batch.city, env.config
    assert (city.size_m, city.ceiling_m) == (914.4, 60.96)
    assert len(city.towers) == 2 and city.coverage_radius_m == 250.0
    _, info = env.reset(seed=0)
    np.testing.assert_array_equal(info["position"], [15.0, 15.0, 30.0])
    np.testing.assert_array_equal(info["target"], [899.4, 899.4, 30.0])
    assert (cfg.v_max_mps, cfg.dt_s, cfg.steps_per_second) == (15.0, 0.5, 2.0)
    assert (cfg.target_radius_m, cfg.hold_steps, cfg.max_steps) == (10.0, 20, 600)
    assert env.action_space == gym.spaces.MultiDiscrete([3, 3, 3])
    assert env.observation_space.shape == (16,) and env.reward_space.shape == (6,)


def test_kinematics_and_wind_entries_are_scaled_by_the_wind_bound() -> None:
    # a fixed 2 m/s wind towards the north (max wind 2 m/s) and one step east: actual velocity
    # (15, 2, 0) / (15 + 2) and local wind (0, 2, 0) / 2; the goal's z is scaled by the ceiling
    # (a drone 20 m below the target: 20 / 60.96), its x and y by the square
    north = WindScheduleConfig(
        mode="fixed", speed_mps=2.0, direction_deg=90.0, random_initial=False,
        random_direction=False,
    )  # fmt: skip
    env = UrbanDroneEnv("small", wind_schedule=north)
    env.reset(seed=0)
    assert env.batch.max_wind == 2.0
    obs, *_ = _placed(env, [100.0, 30.0, 10.0], [2, 1, 1])
    np.testing.assert_allclose(obs[3:6], [15.0 / 17.0, 2.0 / 17.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(obs[6:9], [0.0, 1.0, 0.0], atol=1e-7)
    # after the step at (107.5, 31, 10); the target is (208, 208, 30)
    np.testing.assert_allclose(obs[0:3], [100.5 / 256.0, 177.0 / 256.0, 20.0 / 60.96], atol=1e-6)
    np.testing.assert_allclose(obs[9:12], [107.5 / 256.0, 31.0 / 256.0, 10.0 / 60.96], atol=1e-6)


def test_the_wind_of_a_step_is_the_one_observed_at_its_start() -> None:
    # scripted global wind: 2 m/s east, then from t = 1 s a 0.5 s blend to 4 m/s north. The
    # wind is looked up at each step's episode time (steps × 0.5 s) and moves the drone over
    # the next step: three steps drift 1 m east each (the third ends in the new wind), the
    # fourth 2 m north
    script = WindScheduleConfig(
        mode="scripted", script=((2.0, 0.0), (4.0, 90.0)), interval_s=1.0, blend_s=0.5,
        random_initial=False, random_direction=False,
    )  # fmt: skip
    env = UrbanDroneEnv("small", wind_schedule=script)
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(obs[6:9], [0.5, 0.0, 0.0], atol=1e-7)  # 2 of at most 4 m/s
    drift, seen = [], []
    for _ in range(4):
        p = info["position"]
        _, _, _, _, info = env.step(HOVER)
        drift.append(info["position"] - p)
        seen.append(info["global_wind"])
    np.testing.assert_allclose(drift, [[1, 0, 0]] * 3 + [[0, 2, 0]], atol=1e-12)
    np.testing.assert_allclose(seen, [[2, 0, 0]] * 2 + [[0, 4, 0]] * 2, atol=1e-12)


def test_coverage_is_a_horizontal_distance_below_the_tower_radius() -> None:
    # the small city's tower at (40, 128) covers 90 m around it, whatever the height: 89 m
    # north of it is covered at 5 m and at 55 m up, 90 m and 91 m are not (ω1 = 0.6 there:
    # −0.006 per step)
    env = UrbanDroneEnv("small", wind_schedule=CALM, preference=0.4)
    env.reset(seed=0)
    assert env.batch.city.coverage_radius_m == 90.0
    cov = REWARD_COMPONENTS.index("coverage")
    for pos, covered in [
        ([40.0, 217.0, 5.0], True),
        ([40.0, 217.0, 55.0], True),
        ([40.0, 218.0, 30.0], False),
        ([40.0, 219.0, 30.0], False),
    ]:
        obs, _, _, _, info = _placed(env, pos)
        assert obs[12] == info["coverage"] == float(covered), pos
        assert info["reward_components"][cov] == (0.0 if covered else pytest.approx(-0.006))


def test_clearance_is_the_distance_to_the_ground_boundary_or_building_over_the_range() -> None:
    # in the open south of the south-east tower (y from 60): 4 m up the ground is nearest,
    # at 30 m up 10 m south of the wall the wall is; the range (here 10 m) clips the entry
    env = UrbanDroneEnv("small", wind_schedule=CALM, sensor_range_m=10.0)
    env.reset(seed=0)
    for pos, clearance, entry in [
        ([150.0, 30.0, 4.0], 4.0, 0.4),
        ([150.0, 52.0, 30.0], 8.0, 0.8),
        ([150.0, 30.0, 30.0], 30.0, 1.0),
    ]:
        obs, *_, info = _placed(env, pos)
        assert info["clearance"] == pytest.approx(clearance, abs=1e-9), pos
        assert obs[15] == pytest.approx(entry, abs=1e-7), pos


def test_success_needs_the_hold_steps_in_a_row_inside_the_radius() -> None:
    # SPEC's 10 m radius and 20-step hold: a step 10.1 m away from the target restarts the
    # count, and the 20th step in a row 9.9 m away ends the episode with +10
    env = UrbanDroneEnv("small", wind_schedule=CALM, target_radius_m=10.0, hold_steps=20)
    _, info = env.reset(seed=0)
    near = info["target"] + [9.9, 0.0, 0.0]
    for _ in range(12):
        _, _, te, _, info = _placed(env, near)
    assert info["hold"] == 12 and not te
    _, _, te, _, info = _placed(env, info["target"] + [0.0, 10.1, 0.0])
    assert info["hold"] == 0 and not te
    for k in range(1, 21):
        _, _, te, tr, info = _placed(env, near)
        assert (te, info["hold"]) == (k == 20, k)
    assert not tr and info["outcome"] == OUTCOME_SUCCESS
    assert info["reward_components"][REWARD_COMPONENTS.index("success")] == 10.0


def test_an_end_on_the_last_step_is_a_termination_not_a_timeout() -> None:
    # one-step episodes: a collision or a success on the step that reaches the time limit
    # terminates the episode (its outcome and reward), it is not also a truncation
    env = UrbanDroneEnv("small", wind_schedule=CALM, time_limit_s=0.5, hold_steps=1)
    env.reset(seed=0)
    coll, succ = REWARD_COMPONENTS.index("collision"), REWARD_COMPONENTS.index("success")
    _, _, te, tr, info = _placed(env, [80.0, 139.0, 30.0], [1, 2, 1])  # into the NW tower
    assert (te, tr, int(info["outcome"])) == (True, False, OUTCOME_COLLISION)
    assert info["reward_components"][[coll, succ]].tolist() == [-10.0, 0.0]
    # stopped at the wall, 1 m on, but its velocity is still the step's (0, 15, 0) m/s
    assert info["position"][1] < 141.0 and info["velocity"].tolist() == [0.0, 15.0, 0.0]
    _, info = env.reset()
    _, _, te, tr, info = _placed(env, info["target"])
    assert (te, tr, int(info["outcome"])) == (True, False, OUTCOME_SUCCESS)
    assert info["reward_components"][[coll, succ]].tolist() == [0.0, 10.0]
    env.reset()
    _, _, te, tr, info = env.step(HOVER)
    assert (te, tr, int(info["outcome"])) == (False, True, OUTCOME_TIMEOUT)
    assert info["reward_components"][[coll, succ]].tolist() == [0.0, 0.0]


def test_the_detour_penalty_is_a_tenth_of_the_depth_in_the_zone_over_20_m() -> None:
    # a zone disc of radius 30 m at (128, 128): 5 m inside its edge the closeness is 5 / 20,
    # 25 m inside (deeper than 20 m) it is 1
    env = _zone_env((128.0, 128.0, 30.0))
    env.reset(seed=0)
    det = REWARD_COMPONENTS.index("detour")
    for pos, paid in [([153.0, 128.0, 30.0], -0.025), ([133.0, 128.0, 30.0], -0.1)]:
        _, _, te, _, info = _placed(env, pos)
        assert info["zone"] == 0 and not te
        assert info["reward_components"][det] == pytest.approx(paid, abs=1e-12), pos


@settings(max_examples=40, deadline=None)
@given(st.floats(1.0, 255.0), st.floats(1.0, 255.0), st.floats(0.5, 60.0))
def test_coverage_and_clearance_entries_hold_their_definitions_anywhere(x, y, z) -> None:
    # wherever the drone hovers in the open: C_t = 1 iff some tower is horizontally nearer than
    # the radius, and the clearance is at most the distance to the volume's boundary (so at
    # most half the ceiling), entered as min(clearance, range) / range
    env = UrbanDroneEnv("small", wind_schedule=CALM)
    env.reset(seed=0)
    b = env.batch
    if b.grid.collides(np.array([x, y, z]))[0]:
        return
    obs, *_, info = _placed(env, [x, y, z])
    d = np.hypot(*(np.array(b.city.towers) - [x, y]).T)
    assert obs[12] == info["coverage"] == float((d < b.city.coverage_radius_m).any())
    size, ceiling = b.city.size_m, b.city.ceiling_m
    assert 0.0 <= info["clearance"] <= min(x, size - x, y, size - y, z, ceiling - z) + 1e-9
    assert info["clearance"] <= ceiling / 2
    r = env.config.sensor_range_m
    assert obs[15] == pytest.approx(min(info["clearance"], r) / r, abs=1e-7)


def test_the_observation_table_of_docs_env_is_the_envs_observation() -> None:
    # docs/env.md's table of the 16 entries: its groups are URBAN_DRONE_GROUPS, its ranges the
    # space's bounds, and each entry the info value it names, scaled as the table says
    import re
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "env.md").read_text("utf-8")
    table = page.split("### Observation (", 1)[1].split("\n\n", 2)[1]
    rows = re.findall(r"^\| (\d+)(?:–(\d+))? \| `(\w+)` \|.*\| \[(−?\d), 1\] \|$", table, re.M)
    venv = UrbanDroneVectorEnv(8, config="small", seed=0)
    space = venv.single_observation_space
    seen = []
    for first, last, name, low in rows:
        lo, hi = int(first), int(last or first) + 1
        g = URBAN_DRONE_GROUPS.groups[len(seen)]
        assert (g.name, g.start, g.stop) == (name, lo, hi)
        assert (space.low[lo:hi] == float(low.replace("−", "-"))).all()
        assert (space.high[lo:hi] == 1).all()
        seen.append(name)
    assert len(seen) == len(URBAN_DRONE_GROUPS.groups)
    venv.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(3):
        obs, _, _, _, info = venv.step(rng.integers(0, 3, (8, 3)))
    b = venv.batch
    scale = np.array([b.city.size_m, b.city.size_m, b.city.ceiling_m])
    assert b.v_norm == venv.config.v_max_mps + b.wind.max_speed and b.w_norm == b.wind.max_speed
    want = np.concatenate(
        [
            (info["target"] - info["position"]) / scale,
            info["velocity"] / b.v_norm,
            info["wind"] / b.w_norm,
            info["position"] / scale,
            info["coverage"][:, None],
            info["preference"],
            np.minimum(info["clearance"], venv.config.sensor_range_m)[:, None]
            / venv.config.sensor_range_m,
        ],
        axis=1,
    )
    np.testing.assert_allclose(obs, np.clip(want, space.low, space.high), atol=1e-6)
