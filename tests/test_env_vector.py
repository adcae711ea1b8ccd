"""The batched vector env: equality with N single envs, autoreset modes, seeding, spaces."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.env import OUTCOME_RUNNING, UrbanDroneEnv, UrbanDroneVectorEnv
from gatetrace.errors import GatetraceError

#: Short episodes so that timeouts, collisions and successes all happen in a short test.
KW = {"config": "small", "time_limit_s": 12.0}
INFO_KEYS = (
    "reward_components",
    "outcome",
    "position",
    "velocity",
    "wind",
    "global_wind",
    "coverage",
    "clearance",
    "preference",
    "target",
    "zone",
    "hold",
    "elapsed_steps",
)


@pytest.fixture(autouse=True)
def _tmp_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


def _actions(rng: np.random.Generator, n: int) -> np.ndarray:
    # mostly towards the north-east (so some episodes get far), sometimes random
    a = np.where(rng.random((n, 3)) < 0.6, np.array([2, 2, 1]), rng.integers(0, 3, (n, 3)))
    return a.astype(np.int64)


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_batched_env_equals_sync_vector_of_single_envs(mode) -> None:
    n, steps = 6, 70
    ours = UrbanDroneVectorEnv(n, autoreset_mode=mode, **KW)
    ref = SyncVectorEnv([lambda: UrbanDroneEnv(**KW) for _ in range(n)], autoreset_mode=mode)
    o1, i1 = ours.reset(seed=21)
    o2, i2 = ref.reset(seed=21)
    np.testing.assert_array_equal(o1, o2)
    for k in INFO_KEYS:
        np.testing.assert_array_equal(i1[k], i2[k], err_msg=k)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(steps):
        a = _actions(rng, n)
        o1, r1, te1, tr1, i1 = ours.step(a)
        o2, r2, te2, tr2, i2 = ref.step(a)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(te1, te2)
        np.testing.assert_array_equal(tr1, tr2)
        if mode == AutoresetMode.SAME_STEP:
            done = te1 | tr1
            assert ("final_obs" in i1) == done.any() == ("final_obs" in i2)
            if done.any():
                np.testing.assert_array_equal(i1["_final_obs"], i2["_final_obs"])
                np.testing.assert_array_equal(
                    i1["final_obs"][done], np.stack(i2["final_obs"][done])
                )
                for k in ("reward_components", "outcome", "position"):
                    fin = i2["final_info"]
                    np.testing.assert_array_equal(i1[k][done], fin[k][fin["_" + k]], err_msg=k)
            else:
                for k in INFO_KEYS:
                    np.testing.assert_array_equal(i1[k], i2[k], err_msg=k)
        else:
            for k in INFO_KEYS:
                np.testing.assert_array_equal(i1[k], i2[k], err_msg=k)
        ends += int((te1 | tr1).sum())
    outcomes = set(np.unique(i1["outcome"]))
    assert ends >= 6 and outcomes  # episodes ended, so autoreset was exercised
    ref.close()


def _policy(obs: np.ndarray) -> np.ndarray:
    """Deterministic in the observation: towards the goal, with obs-derived jitter."""
    a = 1 + np.sign(np.round(obs[:, 0:3] * 20)).astype(np.int64)
    jitter = (np.floor(obs[:, 15] * 997 + obs[:, 9] * 7919) % 5).astype(np.int64)
    a[jitter == 0, 2] = 2  # sometimes climb, so ceiling collisions happen too
    return a


def _reset_against_sync_vector_env(n: int, **reset) -> UrbanDroneVectorEnv:
    """Step ``n`` drones and SyncVectorEnv's ``n`` single envs alike, reset both with ``reset``
    after the first step, and check that every step after equals; returns the batched env."""
    kw = dict(config="small", time_limit_s=2.0)  # 4-step episodes
    ours = UrbanDroneVectorEnv(n, autoreset_mode="SameStep", **kw)
    ref = SyncVectorEnv([lambda: UrbanDroneEnv(**kw) for _ in range(n)], autoreset_mode="SameStep")
    ours.reset(seed=0)
    ref.reset(seed=0)
    a = np.ones((n, 3), dtype=np.int64)
    ours.step(a)
    ref.step(a)
    o1, _ = ours.reset(**reset)
    o2, _ = ref.reset(**reset)
    np.testing.assert_array_equal(o1, o2)
    for _ in range(8):  # the drones not reset end their episodes and start their next ones
        o1, r1, *_ = ours.step(a)
        o2, r2, *_ = ref.step(a)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_allclose(r1, r2, rtol=1e-6)
    return ours


def test_a_seeded_masked_reset_reseeds_only_the_masked_drones() -> None:
    # as SyncVectorEnv: the drones outside the mask keep their streams, so their next episodes
    # are the same as there
    _reset_against_sync_vector_env(2, seed=100, options={"reset_mask": np.array([True, False])})


def test_a_seed_list_holding_none_leaves_those_drones_unseeded_as_sync_vector_env() -> None:
    """Gymnasium's vector envs take a list of ``int | None`` seeds (None: that sub-env is not
    reseeded, its generator goes on); the env refused one ("must be whole numbers")."""
    ours = _reset_against_sync_vector_env(3, seed=[None, 40, None])
    kw = dict(config="small", time_limit_s=2.0)
    # before any reset, an unseeded drone gets a random stream and the others their seeds
    fresh = UrbanDroneVectorEnv(2, **kw)
    obs, _ = fresh.reset(seed=[None, 7])
    np.testing.assert_array_equal(obs[1], UrbanDroneEnv(**kw).reset(seed=7)[0])
    assert fresh.observation_space.contains(obs)
    for bad, match in (([None, 2.5, 1], "whole numbers or None"), ([None, -1, 1], "≥ 0")):
        with pytest.raises(GatetraceError, match=match):
            ours.reset(seed=bad)


def test_boolean_actions_are_actions_as_the_action_space_holds_them() -> None:
    """MultiDiscrete.contains takes a boolean array (it casts to the space's integers), and
    Gymnasium's vector envs pass it on: False, True are the actions 0, 1, as there."""
    ours = UrbanDroneVectorEnv(2, **KW)
    twin = UrbanDroneVectorEnv(2, **KW)
    ours.reset(seed=3)
    twin.reset(seed=3)
    acts = np.array([[True, False, True], [False, False, True]])
    assert ours.action_space.contains(acts)
    o1, r1, *_ = ours.step(acts)
    o2, r2, *_ = twin.step(acts.astype(np.int64))
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(r1, r2)


def test_a_masked_reset_marks_only_the_reset_drones_in_the_info() -> None:
    # the _key masks said every row was reset; as SyncVectorEnv, they are the reset mask, and
    # the rows of the reset drones are those of their single envs
    mask = np.array([True, False, True])
    ours = UrbanDroneVectorEnv(3, **KW)
    ref = SyncVectorEnv([lambda: UrbanDroneEnv(**KW) for _ in range(3)])
    ours.reset(seed=5)
    ref.reset(seed=5)
    a = np.full((3, 3), 2, dtype=np.int64)
    ours.step(a)
    ref.step(a)
    _, i1 = ours.reset(options={"reset_mask": mask})
    _, i2 = ref.reset(options={"reset_mask": mask})
    for k in INFO_KEYS:
        np.testing.assert_array_equal(i1["_" + k], i2["_" + k], err_msg=k)
        np.testing.assert_array_equal(i1[k][mask], i2[k][mask], err_msg=k)
    *_, i1 = ours.step(a)  # a step describes every drone again
    assert all(i1["_" + k].all() for k in INFO_KEYS)


def test_a_reset_mask_without_a_true_is_refused_as_gymnasium_does() -> None:
    # it reset no drone and returned quietly, where SyncVectorEnv and AsyncVectorEnv refuse it
    # (a ValueError: "at least one True value"); a refused reset changes nothing
    ours = UrbanDroneVectorEnv(3, **KW)
    ref = SyncVectorEnv([lambda: UrbanDroneEnv(**KW) for _ in range(3)])
    ours.reset(seed=5)
    ref.reset(seed=5)
    none = np.zeros(3, bool)
    with pytest.raises(ValueError, match="at least one True"):
        ref.reset(seed=9, options={"reset_mask": none})
    before = ours.batch.keys.copy(), ours.batch.episode.copy()
    with pytest.raises(GatetraceError, match=r"options\['reset_mask'\] resets no drone"):
        ours.reset(seed=9, options={"reset_mask": none, "preference": 0.5})
    np.testing.assert_array_equal(ours.batch.keys, before[0])
    np.testing.assert_array_equal(ours.batch.episode, before[1])


def test_bad_actions_and_preferences_are_refused() -> None:
    venv = UrbanDroneVectorEnv(2, config="small", autoreset_mode="SameStep")
    venv.reset(seed=0)
    with pytest.raises(GatetraceError, match="whole numbers"):
        venv.step(np.full((2, 3), 1.9))
    with pytest.raises(GatetraceError, match="whole numbers"):
        venv.step(np.full((2, 3), np.nan))
    venv.step(np.full((2, 3), 1.0))  # whole floats are fine
    for ragged in ([[1, 1, 1], [1, 1]], [[1, 1, 1], [1, [1], 1]]):  # (numpy's ValueError before)
        with pytest.raises(GatetraceError, match=r"actions must have shape \(2, 3\)"):
            venv.step(ragged)
    with pytest.raises(GatetraceError, match="ragged") as err:  # a long one is cut short
        venv.step([[1, 1, 1]] * 1000 + [[1]])
    assert len(str(err.value)) < 200
    with pytest.raises(GatetraceError, match="preference"):
        venv.reset(seed=0, options={"preference": np.nan})


def test_numpy_integer_seeds_are_seeds_and_bad_seeds_one_error() -> None:
    venv = UrbanDroneVectorEnv(2, config="small")
    o_np, _ = venv.reset(seed=np.int64(3))  # (a TypeError "not iterable" before)
    o_int, _ = venv.reset(seed=3)
    np.testing.assert_array_equal(o_np, o_int)
    o_arr, _ = venv.reset(seed=np.array([3, 4]))
    np.testing.assert_array_equal(o_arr, o_int)
    for bad, match in [
        (2.5, "whole number"),
        ("x", "whole number"),  # (was "got 1 seeds for 2 drones")
        (True, "whole number"),
        ([1, 2.5], "whole numbers"),
        ([1], "got 1 seed for 2 drones"),
        (-1, "≥ 0"),
        ([1, -2], "≥ 0"),
    ]:
        with pytest.raises(GatetraceError, match=match):
            venv.reset(seed=bad)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"num_envs": 2.5}, "num_envs"),  # (was 2 drones)
        ({"num_envs": "3"}, "num_envs"),  # (was 3 drones)
        ({"num_envs": 0}, "num_envs"),
        ({"num_threads": "a"}, "num_threads"),  # (a ValueError from int())
        ({"num_threads": None}, "num_threads"),
        ({"num_threads": 1.5}, "num_threads"),
    ],
)
def test_vector_env_sizes_must_be_whole_numbers(kw, match) -> None:
    with pytest.raises(GatetraceError, match=match):
        UrbanDroneVectorEnv(**{"num_envs": 2, "config": "small", **kw})


@pytest.mark.parametrize(
    "bad", [None, "abc", "0.5", [], [0.2, 0.3, 0.4], np.nan, -0.1, 1.5, True, [[0.5, 0.5]]]
)
def test_a_bad_preference_option_is_one_error_in_both_envs(bad) -> None:
    # before: TypeError, ValueError or IndexError, or (single env) a list silently cut to its
    # first value
    for env in (UrbanDroneEnv("small"), UrbanDroneVectorEnv(2, config="small")):
        with pytest.raises(GatetraceError, match=r"options\['preference'\] \(ω0\)"):
            env.reset(seed=0, options={"preference": bad})
    with pytest.raises(GatetraceError, match="a number, got"):  # ω0 of one drone, not (ω0, ω1)
        UrbanDroneEnv("small").reset(seed=0, options={"preference": [0.3, 0.7]})
    o, _ = UrbanDroneVectorEnv(2, config="small").reset(seed=0, options={"preference": [0.3, 0.7]})
    np.testing.assert_allclose(o[:, 13], [0.3, 0.7])
    o1, _ = UrbanDroneEnv("small").reset(seed=0, options={"preference": np.float32(0.25)})
    assert o1[13] == 0.25


def test_autoreset_modes_give_the_same_episodes() -> None:
    n, steps = 6, 150
    per_mode = {}
    for mode in ("NextStep", "SameStep"):
        env = UrbanDroneVectorEnv(n, autoreset_mode=mode, config="small", time_limit_s=13.0)
        obs, _ = env.reset(seed=3)
        seqs = [[] for _ in range(n)]
        was_done = np.zeros(n, bool)
        for _ in range(steps):
            obs, r, te, tr, info = env.step(_policy(obs))
            for i in range(n):
                if mode == "NextStep" and was_done[i]:
                    continue  # the NextStep reset step: no transition
                seqs[i].append((r[i], bool(te[i]), bool(tr[i]), int(info["outcome"][i])))
            was_done = te | tr
        per_mode[mode] = seqs
    outcomes = set()
    for a, b in zip(per_mode["NextStep"], per_mode["SameStep"], strict=True):
        m = min(len(a), len(b))
        assert m > 60 and a[:m] == b[:m]
        outcomes |= {t[3] for t in a}
    assert {1, 2, 3} <= outcomes  # success, collision and timeout all happened


def test_seeding_matches_single_env_with_seed_plus_i_and_batch_position() -> None:
    big = UrbanDroneVectorEnv(5, **KW)
    obs, _ = big.reset(seed=100)
    for i in range(5):
        o, _ = UrbanDroneEnv(**KW).reset(seed=100 + i)
        np.testing.assert_array_equal(obs[i], o)
    # a list of seeds works too
    obs2, _ = UrbanDroneVectorEnv(2, **KW).reset(seed=[103, 101])
    np.testing.assert_array_equal(obs2, obs[[3, 1]])
    with pytest.raises(GatetraceError, match="seeds for"):
        big.reset(seed=[1, 2])


def test_same_seed_same_rollout() -> None:
    def run():
        env = UrbanDroneVectorEnv(16, autoreset_mode="SameStep", seed=7, **KW)
        obs, _ = env.reset()
        rng = np.random.default_rng(2)
        total = np.zeros(16)
        for _ in range(50):
            obs, r, *_ = env.step(_actions(rng, 16))
            total += r
        return obs, total

    (o1, t1), (o2, t2) = run(), run()
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(t1, t2)


def test_gusty_field_wind_episodes_do_not_depend_on_the_batch_size() -> None:
    """The paper's scene (field wind) with Dryden gusts: drones 0 and 1 of a batch of 2 and of
    5 fly the same steps, wind and gusts included, through the autoresets of their episodes."""
    kw = {"config": "default", "time_limit_s": 10.0, "wind_options": {"gusts": True}}
    runs = []
    for n in (2, 5):
        env = UrbanDroneVectorEnv(n, autoreset_mode="SameStep", **kw)
        obs, _ = env.reset(seed=11)
        steps, ends = [], 0
        for k in range(60):
            a = np.ones((n, 3), dtype=np.int64)
            a[:, 0] = (k // 4) % 3  # west, hold, east by turns: some episodes end early
            obs, r, te, tr, info = env.step(a)
            steps.append([np.copy(x[:2]) for x in (obs, r, te, tr, info["wind"], info["outcome"])])
            ends += int((te | tr)[:2].sum())
        runs.append(steps)
    assert ends >= 4  # the drones compared started new episodes
    assert np.ptp([s[4][0, 2] for s in runs[0]]) > 0  # the vertical wind moves: gusts
    for a, b in zip(*runs, strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)


@settings(max_examples=10)
@given(st.integers(0, 10_000), st.sampled_from(["NextStep", "SameStep"]))
def test_observations_in_space_and_components_sum(seed, mode) -> None:
    env = UrbanDroneVectorEnv(8, autoreset_mode=mode, **KW)
    obs, _ = env.reset(seed=seed)
    assert env.observation_space.contains(obs)
    rng = np.random.default_rng(seed)
    for _ in range(30):
        a = rng.integers(0, 3, (8, 3))
        obs, r, te, tr, info = env.step(a)
        assert env.observation_space.contains(obs)
        np.testing.assert_allclose(r, info["reward_components"].sum(axis=1), rtol=0, atol=1e-12)
        assert not (te & tr).any()
        assert np.isin(info["outcome"], [0, 1, 2, 3]).all()


def test_reset_mask_preference_options_and_vector_reward() -> None:
    env = UrbanDroneVectorEnv(4, reward_mode="vector", **KW)
    obs, _ = env.reset(seed=0, options={"preference": [0.1, 0.2, 0.3, 0.4]})
    np.testing.assert_allclose(obs[:, 13], [0.1, 0.2, 0.3, 0.4], atol=1e-7)
    obs_a, r, *_ = env.step(np.full((4, 3), 2))
    assert r.shape == (4, 6)
    obs_b, info = env.reset(options={"reset_mask": np.array([True, False, False, False])})
    np.testing.assert_array_equal(obs_b[1:], obs_a[1:])  # untouched drones keep their state
    assert info["elapsed_steps"][0] == 0 and info["outcome"][0] == OUTCOME_RUNNING
    assert (info["elapsed_steps"][1:] == 1).all()
    with pytest.raises(GatetraceError, match="actions must have shape"):
        env.step(np.zeros((3, 3), np.int64))
    with pytest.raises(GatetraceError, match=r"actions must be in \{0, 1, 2\}"):
        env.step(np.full((4, 3), 3))
    with pytest.raises(GatetraceError, match="autoreset_mode"):
        UrbanDroneVectorEnv(2, autoreset_mode="Sometimes", **KW)


def test_make_vec_uses_the_batched_entry_point() -> None:
    env = gym.make_vec(
        "gatetrace/UrbanDrone-v1",
        num_envs=3,
        vectorization_mode="vector_entry_point",
        config="small",
        autoreset_mode="SameStep",
    )
    assert isinstance(env.unwrapped, UrbanDroneVectorEnv)
    assert env.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    obs, _ = env.reset(seed=1)
    assert obs.shape == (3, 16) and env.single_action_space.nvec.tolist() == [3, 3, 3]
    env.close()
    # the module-prefixed id works without importing gatetrace.env first; the batched entry
    # point is Gymnasium's default for this id
    env = gym.make_vec("gatetrace.env:gatetrace/UrbanDrone-v1", num_envs=2, config="small")
    assert isinstance(env.unwrapped, UrbanDroneVectorEnv)


def test_make_vec_honours_max_episode_steps_as_the_single_envs_do() -> None:
    # gymnasium.make wraps each single env in TimeLimit(7); the batched env ignored the limit
    # and ran its own 120 steps
    kw = {"config": "small", "max_episode_steps": 7}
    ours = gym.make_vec("gatetrace/UrbanDrone-v1", num_envs=3, **kw)
    ref = gym.make_vec("gatetrace/UrbanDrone-v1", num_envs=3, vectorization_mode="sync", **kw)
    assert isinstance(ours.unwrapped, UrbanDroneVectorEnv)
    np.testing.assert_array_equal(ours.reset(seed=5)[0], ref.reset(seed=5)[0])
    truncated = 0
    for _ in range(16):
        a = np.ones((3, 3), np.int64)  # hover: only the limit ends the episodes
        r1, r2 = ours.step(a), ref.step(a)
        for x, y in zip(r1[:4], r2[:4], strict=True):
            np.testing.assert_array_equal(x, y)
        truncated += int(r1[3].sum())
    assert truncated == 6  # at steps 7 and 15 (the NextStep reset takes one)
    # a limit above the env's own changes nothing; -1 (no TimeLimit) neither; nonsense is refused
    assert UrbanDroneVectorEnv(2, config="small", max_episode_steps=500).config.max_steps == 120
    assert UrbanDroneVectorEnv(2, config="small", max_episode_steps=-1).config.max_steps == 120
    for bad in (0, 2.5, "7"):
        with pytest.raises(GatetraceError, match="max_episode_steps"):
            UrbanDroneVectorEnv(2, config="small", max_episode_steps=bad)
    with pytest.raises(GatetraceError, match="no render modes"):
        UrbanDroneVectorEnv(2, config="small", render_mode="human")


def test_results_do_not_depend_on_threads_and_info_arrays_are_copies() -> None:
    # With NUMBA_NUM_THREADS ≥ 2 (the default on a multi-core CI machine) num_threads=0 runs
    # the kernels in parallel; the rollout must be bit-identical to the one-thread rollout.
    runs = []
    for threads in (1, 0):
        env = UrbanDroneVectorEnv(64, autoreset_mode="SameStep", num_threads=threads, **KW)
        obs, _ = env.reset(seed=5)
        rng = np.random.default_rng(3)
        for _ in range(25):
            obs, r, _, _, info = env.step(_actions(rng, 64))
        runs.append((obs, r, info["position"]))
    for a, b in zip(runs[0], runs[1], strict=True):
        np.testing.assert_array_equal(a, b)
    env = UrbanDroneVectorEnv(2, **KW)
    env.reset(seed=0)
    _, _, _, _, info1 = env.step(np.full((2, 3), 2))
    kept = info1["position"].copy()
    env.step(np.full((2, 3), 2))
    np.testing.assert_array_equal(info1["position"], kept)  # not overwritten by the next step


@settings(max_examples=10, deadline=None)
@given(reach=st.floats(0.05, 0.95), seed=st.integers(0, 2**31 - 1))
def test_start_curriculum_starts_on_the_route_within_the_reach(reach: float, seed: int) -> None:
    from gatetrace.env import env_preset

    env = UrbanDroneVectorEnv(16, config=env_preset("small"), autoreset_mode="SameStep")
    env.set_start_reach(reach)
    env.reset(seed=seed)
    b = env.batch
    _, to_go = b._route
    assert to_go[0] == pytest.approx(b.route_length_m) and to_go[-1] == 0.0
    assert np.all(np.diff(to_go) <= 0)
    # every start is free, at the flight altitude, and no farther (straight) than its reach
    assert not b.grid.collides(b.pos).any()
    assert np.allclose(b.pos[:, 2], b.config.altitude_m)
    straight = np.linalg.norm(b.pos - b.target, axis=1)
    assert np.all(straight <= reach * b.route_length_m + 1e-6)
    # the same seed gives the same starts; reach 1 is the start corner again
    first = b.pos.copy()
    env.reset(seed=seed)
    np.testing.assert_array_equal(b.pos, first)
    env.set_start_reach(1.0)
    env.reset(seed=seed)
    assert np.allclose(b.pos, b.corners[b.start_idx])


def test_start_reach_is_checked() -> None:
    from gatetrace.env import env_preset

    with pytest.raises(GatetraceError, match="start_reach must be in"):
        env_preset("small", start_reach=0.0)
    with pytest.raises(GatetraceError, match="needs fixed corners"):
        env_preset("small", start_reach=0.5, random_corners=True)
    env = UrbanDroneVectorEnv(2, config=env_preset("small"))
    with pytest.raises(GatetraceError, match="start_reach must be in"):
        env.set_start_reach(1.5)


def test_a_start_curriculum_without_a_wide_enough_route_is_one_error_naming_it(tmp_path) -> None:
    # a 5 m gap in a wall of towers: the task has a route (the env is made), the start
    # curriculum's route of 8 m clearance has none (its error spoke of a scripted pilot)
    import json

    wall = [(450.0, -5.0, 470.0, 455.0), (450.0, 460.0, 470.0, 919.4)]  # (clipped to the square)
    feats = [
        {
            "type": "Feature",
            "properties": {"height": 200},
            "geometry": {"type": "Polygon", "coordinates": [[[x0, y0], [x1, y0], [x1, y1],
                                                             [x0, y1], [x0, y0]]]},
        }
        for x0, y0, x1, y1 in wall
    ]  # fmt: skip
    site = tmp_path / "gap.geojson"
    site.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    kw = dict(city=str(site), geojson_crs="local", resolution_m=4.0, wind="uniform")
    env = UrbanDroneVectorEnv(2, **kw)
    with pytest.raises(GatetraceError, match=r"^start_reach below 1 .* no route with 8 m"):
        env.set_start_reach(0.5)
    assert env.start_reach == 1.0
    with pytest.raises(GatetraceError, match=r"^start_reach below 1 .* corner sw .* corner ne"):
        UrbanDroneVectorEnv(2, start_reach=0.5, **kw)


@pytest.mark.parametrize(
    "bad",
    [
        [0, 2, 5],  # indices, not a mask: read as [False, True, True] before
        [0.5, 0.0, 1.0],
        ["a", "b", "c"],
        [np.nan, 0.0, 1.0],
        None,
        [True, False],
        [[True, False, True]],
    ],
)
def test_a_reset_mask_that_is_not_n_booleans_is_one_error(bad) -> None:
    env = UrbanDroneVectorEnv(3, **KW)
    env.reset(seed=0)
    with pytest.raises(GatetraceError, match=r"options\['reset_mask'\] must be 3 booleans"):
        env.reset(options={"reset_mask": bad})
    one = UrbanDroneVectorEnv(1, **KW)  # (None read as [False] there: nothing was reset)
    one.reset(seed=0)
    with pytest.raises(GatetraceError, match=r"options\['reset_mask'\] must be 1 boolean"):
        one.reset(options={"reset_mask": None})
    obs, _ = env.reset(options={"reset_mask": [True, False, np.True_]})  # a list of booleans
    assert obs.shape == (3, 16)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"prefrence": 0.2}, r"unknown reset option 'prefrence'"),  # (ω0 drawn silently)
        ({"preference": 0.2, "seed": 1}, r"unknown reset option 'seed'"),
        ([("preference", 0.2)], "reset options must be a dict"),
        ("preference", "reset options must be a dict"),  # (a TypeError before)
    ],
)
def test_unknown_reset_options_are_one_error_in_both_envs(options, match) -> None:
    for env in (UrbanDroneEnv("small"), UrbanDroneVectorEnv(2, config="small")):
        with pytest.raises(GatetraceError, match=match):
            env.reset(seed=0, options=options)
    with pytest.raises(GatetraceError, match=r"the options are preference$"):
        UrbanDroneEnv("small").reset(options={"reset_mask": [True]})
    o, _ = UrbanDroneVectorEnv(2, config="small").reset(seed=0, options={})
    assert o.shape == (2, 16)


def test_a_step_before_every_drone_was_reset_is_one_error() -> None:
    # it flew the zero state: a collision at (0, 0, 0) with -10 for every drone, silently
    # (the single env and Gymnasium's SyncVectorEnv refuse it)
    env = UrbanDroneVectorEnv(3, **KW)
    a = np.ones((3, 3), np.int64)
    with pytest.raises(GatetraceError, match=r"call reset\(\) first"):
        env.step(a)
    env.reset(seed=0, options={"reset_mask": np.array([True, False, True])})
    with pytest.raises(
        GatetraceError, match=r"before drone \[1\] was ever reset; call reset\(\) first"
    ):
        env.step(a)
    env.reset(options={"reset_mask": np.array([False, True, False])})
    _, r, te, *_ = env.step(a)  # every drone has started an episode now
    assert not te.any() and (r > -10).all()


def test_a_refused_reset_changes_nothing_in_both_envs() -> None:
    # a bad preference was refused after the seed had been applied: the next reset() flew the
    # refused seed's episodes instead of going on with the env's own
    for make in (lambda: UrbanDroneEnv("small"), lambda: UrbanDroneVectorEnv(2, config="small")):
        ref, env = make(), make()
        ref.reset(seed=0)
        env.reset(seed=0)
        with pytest.raises(GatetraceError, match="preference"):
            env.reset(seed=99, options={"preference": 5.0})
        np.testing.assert_array_equal(env.reset()[0], ref.reset()[0])


@settings(max_examples=8, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    mode=st.sampled_from(["NextStep", "SameStep"]),
    random_corners=st.booleans(),
)
def test_batched_env_equals_single_envs_under_random_resets(seed, mode, random_corners) -> None:
    # random actions, masked resets with and without seeds and preferences, both autoreset
    # modes: every return of the batched env, final observations and info rows included, is
    # that of N single envs, and reversing the drones' seeds reverses its rows
    n = 4
    kw = dict(KW, random_corners=random_corners)
    ours = UrbanDroneVectorEnv(n, autoreset_mode=mode, **kw)
    back = UrbanDroneVectorEnv(n, autoreset_mode=mode, **kw)
    ref = SyncVectorEnv([lambda: UrbanDroneEnv(**kw) for _ in range(n)], autoreset_mode=mode)
    o1, _ = ours.reset(seed=seed)
    ob, _ = back.reset(seed=[seed + n - 1 - i for i in range(n)])
    o2, _ = ref.reset(seed=seed)
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(ob, o1[::-1])
    rng = np.random.default_rng(seed)
    for _ in range(40):
        if rng.random() < 0.1:
            mask = rng.random(n) < 0.5
            mask[rng.integers(n)] = True
            opts = {"reset_mask": mask, "preference": float(rng.random())}
            s = int(rng.integers(0, 1000)) if rng.random() < 0.5 else None
            o1, i1 = ours.reset(seed=s, options=opts)
            o2, i2 = ref.reset(seed=s, options=opts)
            np.testing.assert_array_equal(o1, o2)
            for k in INFO_KEYS:
                np.testing.assert_array_equal(i1[k][mask], i2[k][mask], err_msg=k)
            sb = None if s is None else [s + n - 1 - i for i in range(n)]
            ob, _ = back.reset(seed=sb, options={**opts, "reset_mask": mask[::-1].copy()})
            np.testing.assert_array_equal(ob, o1[::-1])
            continue
        a = rng.integers(0, 3, (n, 3))
        o1, r1, te1, tr1, i1 = ours.step(a)
        o2, r2, te2, tr2, i2 = ref.step(a)
        ob, rb, *_ = back.step(a[::-1])
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(te1, te2)
        np.testing.assert_array_equal(tr1, tr2)
        np.testing.assert_array_equal(ob, o1[::-1])
        np.testing.assert_array_equal(rb, r1[::-1])
        done = te1 | tr1
        for k in INFO_KEYS:
            want = np.array(i2[k], copy=True)
            if mode == "SameStep" and done.any():  # (SyncVectorEnv: the step's in final_info)
                want[done] = np.asarray(i2["final_info"][k])[done]
            np.testing.assert_array_equal(i1[k], want, err_msg=k)
        if mode == "SameStep" and done.any():
            np.testing.assert_array_equal(i1["_final_obs"], done)
            np.testing.assert_array_equal(i1["final_obs"][done], np.stack(i2["final_obs"][done]))
            assert ours.single_observation_space.contains(i1["final_obs"][done][0])


@settings(max_examples=8, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    wind=st.sampled_from(["field", "zones", "calm"]),
    pref=st.one_of(st.none(), st.floats(0.0, 1.0)),
)
def test_observations_and_rewards_keep_their_documented_form(seed, wind, pref) -> None:
    # for random actions, any wind and preference: every observation (the final ones and the
    # first ones after an autoreset included) finite and in the space, and each vector reward
    # its info components, in the reward space, each as documented
    calm = {"mode": "fixed", "speed_mps": 0.0, "random_initial": False}
    kw = {
        "field": dict(config="default", time_limit_s=10.0),
        "zones": dict(KW, wind_options={"zones": [(128.0, 128.0, 30.0), (70.0, 200.0, 25.0)]}),
        "calm": dict(KW, wind_schedule=calm),
    }[wind]
    n = 16
    env = UrbanDroneVectorEnv(n, autoreset_mode="SameStep", reward_mode="vector", **kw)
    opts = None if pref is None else {"preference": pref}
    obs, _ = env.reset(seed=seed, options=opts)
    rng = np.random.default_rng(seed)
    space, rspace = env.single_observation_space, env.single_reward_space
    for _ in range(30):
        a = np.where(rng.random((n, 3)) < 0.5, np.array([2, 2, 1]), rng.integers(0, 3, (n, 3)))
        obs, r, te, tr, info = env.step(a)
        rows = list(obs) + list(info.get("final_obs", obs)[te | tr])
        assert all(np.isfinite(o).all() and space.contains(o) for o in rows)
        assert all(rspace.contains(c) for c in r)
        np.testing.assert_array_equal(r, info["reward_components"])
        w0, w1 = info["preference"].T
        np.testing.assert_allclose(w0 + w1, 1.0, rtol=0, atol=1e-15)
        np.testing.assert_allclose(r[:, 1], -0.01 * w0, rtol=1e-12)
        np.testing.assert_allclose(r[:, 2], np.where(info["coverage"] == 0, -0.01 * w1, 0.0))
        np.testing.assert_array_equal(r[:, 3], np.where(info["outcome"] == 1, 10.0, 0.0))
        np.testing.assert_array_equal(r[:, 4], np.where(info["outcome"] == 2, -10.0, 0.0))
        np.testing.assert_array_equal(te, np.isin(info["outcome"], [1, 2]))
        np.testing.assert_array_equal(tr, info["outcome"] == 3)


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), speed=st.floats(0.0, 8.0))
def test_no_drone_is_inside_a_building_after_a_step_it_did_not_collide_in(seed, speed) -> None:
    # against the buildings' own footprints and heights, not the grid that the kinematics use:
    # every drone that a step leaves running (or timed out) is in the flight volume and in no
    # building, in wind that pushes it across cell corners; a colliding one is stopped in one
    import shapely

    wind = {"mode": "fixed", "speed_mps": speed, "random_initial": False}
    n = 16
    env = UrbanDroneVectorEnv(n, autoreset_mode="SameStep", wind_schedule=wind, **KW)
    city = env.batch.city
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    collisions = 0
    for _ in range(24):
        a = np.where(rng.random((n, 3)) < 0.5, np.array([2, 2, 1]), rng.integers(0, 3, (n, 3)))
        *_, info = env.step(a)
        x, y, z = info["position"].T
        inside = np.zeros(n, dtype=bool)
        for b in city.buildings:
            inside |= shapely.contains_xy(b.footprint, x, y) & (z < b.height_m)
        volume = (x > 0) & (x < city.size_m) & (y > 0) & (y < city.size_m)
        volume &= (z > 0) & (z < city.ceiling_m)
        crashed = info["outcome"] == 2
        assert not inside[~crashed].any() and volume[~crashed].all()
        collisions += int(crashed.sum())
    assert collisions > 0  # (the check met drones that flew into something)


def test_the_preference_is_drawn_uniformly_at_every_episode_start() -> None:
    # SPEC §4 (eq. 32): ω0 ~ U(0, 1) and ω1 = 1 − ω0, drawn anew at each episode start (an
    # autoreset too); one-step episodes, 2,000 drones
    from scipy.stats import kstest

    n = 2000
    env = UrbanDroneVectorEnv(n, config="small", time_limit_s=0.5, autoreset_mode="SameStep")
    obs, info = env.reset(seed=0)
    first = info["preference"].copy()
    np.testing.assert_array_equal(obs[:, 13:15], first.astype(np.float32))
    obs, _, _, trunc, _ = env.step(np.ones((n, 3), np.int64))
    assert trunc.all()
    second = env.batch.pref.copy()  # (the new episodes': info describes the ended ones)
    np.testing.assert_array_equal(obs[:, 13:15], second.astype(np.float32))
    for w in (first, second):
        np.testing.assert_array_equal(w[:, 1], 1.0 - w[:, 0])
        assert kstest(w[:, 0], "uniform").pvalue > 0.01
    assert np.all(first[:, 0] != second[:, 0])
