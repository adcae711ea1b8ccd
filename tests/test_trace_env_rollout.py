"""Priority traces of a group-gated policy on an env other than the urban drone."""

from __future__ import annotations

import dataclasses
import functools
import json
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.analysis import analyze_traces
from gatetrace.errors import GatetraceError
from gatetrace.groups import GroupSpec
from gatetrace.policy import GroupGatedPolicy, policy_preset
from gatetrace.trace import read_traces, write_traces
from gatetrace.trace.env_rollout import rollout_env
from gatetrace.trace.rollout import flat_outcomes, trajectory_rows
from gatetrace.train.toy import TOY_GROUPS, ReachVectorEnv

GROUPS = GroupSpec.from_sizes(("a", "b"), (2, 3))


class Scripted(gym.vector.VectorEnv):
    """Sub-env i ends at step ``ends[i]`` as ``kinds[i]`` says (``s`` success, ``f`` failure,
    ``t`` truncated by the env); a random 5-D observation; two reward components."""

    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, ends: list[int], kinds: str, nan_at: int | None = None) -> None:
        self.num_envs = len(ends)
        self.ends, self.kinds, self.nan_at = np.array(ends), kinds, nan_at
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (5,), np.float32)
        self.single_action_space = gym.spaces.MultiDiscrete([3, 3, 3])
        self.t = np.zeros(self.num_envs, dtype=np.int64)

    def _obs(self) -> np.ndarray:
        o = self.rng.normal(size=(self.num_envs, 5)).astype(np.float32)
        if self.nan_at is not None and self.t[0] == self.nan_at:
            o[0, 1] = np.nan
        return o

    def reset(self, *, seed: int | None = None, options: Any = None):
        self.rng = np.random.default_rng(seed)
        self.t[:] = 0
        return self._obs(), {}

    def step(self, actions):
        self.t += 1
        end = self.t == self.ends
        kinds = np.array(list(self.kinds))
        term = end & (kinds != "t")
        trunc = end & (kinds == "t")
        info = {
            "is_success": end & (kinds == "s"),
            "reward_components": np.stack([self.t * 1.0, -self.t * 1.0], axis=1),
        }
        reward = np.asarray(actions).sum(axis=1).astype(np.float32)
        return self._obs(), reward, term, trunc, info


def _policy(groups: GroupSpec = GROUPS, seed: int = 0) -> GroupGatedPolicy:
    torch.manual_seed(seed)
    return GroupGatedPolicy(dataclasses.replace(policy_preset("cpu"), groups=groups))


def test_outcomes_steps_and_components_are_recorded() -> None:
    env = Scripted([3, 1, 4, 6], "sfts")
    tr = rollout_env(_policy(), env, dt_s=0.25, seed=7, max_steps=5,
                     component_names=("up", "down"))  # fmt: skip
    # the fourth would end at step 6: it is stopped at max_steps = 5
    assert [s.stop - s.start for s in tr.slices().values()] == [3, 1, 4, 5]
    assert [tr.outcome[s.start] for s in tr.slices().values()] == [
        "success", "failure", "timeout", "truncated"
    ]  # fmt: skip
    assert tr.meta.steps_per_second == 4 and tr.meta.reward_components == ("up", "down")
    np.testing.assert_array_equal(tr.time_s, tr.step * 0.25)
    np.testing.assert_array_equal(tr.reward_components["up"], tr.step + 1.0)
    np.testing.assert_array_equal(tr.reward_components["down"], -(tr.step + 1.0))
    np.testing.assert_array_equal(tr.reward, tr.action.sum(axis=1))
    assert np.isnan(tr.position).all() and np.isnan(tr.coverage).all()


def test_recorded_gates_are_the_policys_on_the_recorded_observations(tmp_path) -> None:
    policy = _policy(TOY_GROUPS, seed=1)
    tr = rollout_env(policy, ReachVectorEnv(5), dt_s=0.5, seed=3, deterministic=False)
    assert len(tr.slices()) == 5 and set(tr.outcome) <= {"success", "failure", "timeout"}
    # replay trajectory by trajectory from a fresh state: the same gates, values and actions
    for s in tr.slices().values():
        obs = torch.as_tensor(tr.obs[s], dtype=torch.float32)[:, None]
        state, start = policy.initial_state(1), torch.ones(1)
        for t in range(obs.shape[0]):
            with torch.no_grad():
                out = policy(obs[t], state, start)
            state, start = out.state, torch.zeros(1)
            np.testing.assert_allclose(out.gates[0].numpy(), tr.gates[s][t], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(float(out.value[0]), tr.value[s][t], rtol=1e-5, atol=1e-5)
    # written, read, analysed; and the same seed gives the same traces
    back = read_traces(write_traces(tmp_path / "own.parquet", tr))
    np.testing.assert_array_equal(back.gates, tr.gates)
    assert analyze_traces(back) is not None
    again = rollout_env(policy, ReachVectorEnv(5), dt_s=0.5, seed=3, deterministic=False)
    np.testing.assert_array_equal(again.action, tr.action)
    np.testing.assert_array_equal(again.obs, tr.obs)


def test_a_report_of_own_env_traces(tmp_path) -> None:
    from gatetrace.cli import main

    tr = rollout_env(_policy(TOY_GROUPS), ReachVectorEnv(4), dt_s=0.5, seed=0)
    write_traces(tmp_path / "reach.parquet", tr)
    assert main(["report", str(tmp_path / "reach.parquet"), "-o", str(tmp_path / "rep")]) == 0
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "Figure 5 (reach) is not drawn: the trace holds no positions." in md
    assert "## Variant: reach" in md and "Table 5" in md
    # no model file: its sha256 shown as none (an empty cell), one given recorded and shown
    row = next(line for line in md.splitlines() if line.startswith("| reach |"))
    assert row.split("|")[9].strip() == "–", row
    sha = "ab" * 32
    tr = rollout_env(_policy(TOY_GROUPS), ReachVectorEnv(4), dt_s=0.5, seed=0, model_sha256=sha)
    assert tr.meta.model_sha256 == sha
    for bad in ("AB" * 32, "ab" * 31, 5):
        with pytest.raises(GatetraceError, match="model_sha256 must be None or the model file"):
            rollout_env(_policy(TOY_GROUPS), ReachVectorEnv(4), dt_s=0.5, model_sha256=bad)


@pytest.mark.parametrize(
    ("env", "kwargs", "needle"),
    [
        (Scripted([2], "s", nan_at=1), {}, "non-finite observation .* at step 1 of trajectory 0"),
        (ReachVectorEnv(2), {}, "groups cover 5 observation entries, the env gives 10"),
        (Scripted([2], "s"), {"dt_s": 0.3}, "whole number of steps per second"),
        (Scripted([2], "s"), {"dt_s": float("nan")}, "dt_s must be a positive number"),
        (Scripted([2], "s"), {"dt_s": "0.5"}, "positive number of seconds, got '0.5'"),
        (Scripted([2], "s"), {"dt_s": None}, "dt_s must be a positive number of seconds, got None"),
        (Scripted([2], "s"), {"dt_s": True}, "dt_s must be a positive number of seconds, got True"),
        (Scripted([2], "s"), {"max_steps": 0}, "max_steps must be an integer ≥ 1"),
        (Scripted([2], "s"), {"max_steps": True}, "max_steps must be an integer ≥ 1, got True"),
        (Scripted([2], "s"), {"component_names": "xy"}, "component_names must be a sequence"),
        (Scripted([2], "s"), {"component_names": ("",)}, "component_names must be a sequence"),
        (Scripted([2], "s"), {"component_names": (5,)}, "component_names must be a sequence"),
        (Scripted([2], "s"), {"component_names": ("x",)}, r"reward_components.* \[1, 1\]"),
        (Scripted([2], "s"), {"component_names": ("x", "x")}, "must be distinct"),
        (Scripted([2], "s"), {"seed": -1}, "seed"),
        (Scripted([2], "s"), {"deterministic": "no"}, "deterministic must be true or false"),
        (Scripted([2], "s"), {"deterministic": None}, "deterministic must be true or false"),
    ],
)
def test_bad_input_is_one_error(env, kwargs, needle) -> None:
    with pytest.raises(GatetraceError, match=needle):
        rollout_env(_policy(), env, **kwargs)


def test_an_env_whose_actions_the_policy_cannot_take_is_refused() -> None:
    env = Scripted([2], "s")
    env.single_action_space = gym.spaces.MultiDiscrete([2, 2])
    with pytest.raises(GatetraceError, match=r"action_nvec is \[3, 3, 3\], the env's \[2, 2\]"):
        rollout_env(_policy(), env)
    env.single_action_space = gym.spaces.MultiDiscrete([3, 2])  # (no action_nvec takes it)
    with pytest.raises(GatetraceError, match=r"of equal sizes of at least 2, got MultiDiscrete"):
        rollout_env(_policy(), env)
    env.single_action_space = gym.spaces.Discrete(3)
    with pytest.raises(GatetraceError, match="flat MultiDiscrete"):
        rollout_env(_policy(), env)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.integers(1, 6), min_size=1, max_size=5))
def test_rows_are_trajectory_major_and_outcomes_follow_them(lengths) -> None:
    n, steps = len(lengths), max(lengths)
    alive = [np.array([t < k for k in lengths]) for t in range(steps)]
    rec = {"alive": alive, "x": [np.arange(n) * 100 + t for t in range(steps)]}
    flat, traj, step = trajectory_rows(rec)
    want_traj = np.repeat(np.arange(n), lengths)
    want_step = np.concatenate([np.arange(k) for k in lengths])
    np.testing.assert_array_equal(traj, want_traj)
    np.testing.assert_array_equal(step, want_step)
    np.testing.assert_array_equal(flat("x"), want_traj * 100 + want_step)
    names = np.array([f"o{i}" for i in range(n)], dtype=object)
    np.testing.assert_array_equal(flat_outcomes(names, step), names[want_traj])


class _Single(gym.Env):
    """One sub-env for Gymnasium's own vector envs: ends after ``length`` steps, succeeding;
    its info holds ``is_success`` and two reward components."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (5,), np.float32)

    def __init__(self, length: int, start: int = 0) -> None:
        self.length = length
        self.action_space = gym.spaces.MultiDiscrete([3, 3, 3], start=[start] * 3)
        self.t = 0
        self.seen: list[np.ndarray] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.normal(size=5).astype(np.float32), {}

    def step(self, action):
        assert self.action_space.contains(np.asarray(action)), action
        self.seen.append(np.asarray(action))
        self.t += 1
        end = self.t >= self.length
        info = {"is_success": end, "reward_components": np.array([self.t, 1.0])}
        return self.np_random.normal(size=5).astype(np.float32), 0.0, end, False, info


@pytest.mark.parametrize("mode", ["SameStep", "NextStep"])
def test_gymnasiums_own_vector_envs_in_either_autoreset_mode(mode) -> None:
    # SameStep: the ending step's info is in final_info, the top level holds the reset's
    env = gym.vector.SyncVectorEnv(
        [lambda k=k: _Single(k) for k in (1, 3)], autoreset_mode=gym.vector.AutoresetMode(mode)
    )
    tr = rollout_env(_policy(), env, component_names=("t", "one"))
    assert [tr.outcome[s.start] for s in tr.slices().values()] == ["success", "success"]
    np.testing.assert_array_equal(tr.reward_components["t"], [1, 1, 2, 3])
    np.testing.assert_array_equal(tr.reward_components["one"], [1, 1, 1, 1])


def test_a_multidiscrete_start_is_added_to_the_actions(tmp_path) -> None:
    env = gym.vector.SyncVectorEnv([lambda: _Single(4, start=-1)])
    tr = rollout_env(_policy(), env, deterministic=False)
    sent = np.stack(env.envs[0].seen)
    np.testing.assert_array_equal(sent, tr.action - 1)  # stored as indices 0, 1, 2
    assert tr.action.min() >= 0
    # the metadata says what the env got (action 0 of this env was its −1)
    back = read_traces(write_traces(tmp_path / "t.parquet", tr))
    assert back.meta.action_start == (-1, -1, -1)
    np.testing.assert_array_equal(sent, back.action + np.asarray(back.meta.action_start))
    # an env that starts at 0 writes no entry: the file is the one it was before
    plain = rollout_env(_policy(), gym.vector.SyncVectorEnv([lambda: _Single(4)]))
    assert plain.meta.action_start is None and "action_start" not in plain.meta.to_dict()


def test_disabled_autoreset_is_refused() -> None:
    env = gym.vector.SyncVectorEnv(
        [lambda: _Single(1), lambda: _Single(3)], autoreset_mode=gym.vector.AutoresetMode.DISABLED
    )
    with pytest.raises(GatetraceError, match=r"autoreset.*got Disabled"):
        rollout_env(_policy(), env)


def test_ending_infos_take_final_info_rows_only_where_marked() -> None:
    from gatetrace.train.trainer import ending_infos

    infos = {
        "is_success": np.array([False, False, True]),
        "final_info": {"is_success": np.array([True, False, False]),
                       "_is_success": np.array([True, False, False]),
                       "extra": np.array([7, 0, 0])},
        "_final_info": np.array([True, False, False]),
    }  # fmt: skip
    got = ending_infos(infos, 3)
    np.testing.assert_array_equal(got["is_success"], [True, False, True])
    np.testing.assert_array_equal(got["extra"], [7, 0, 0])
    assert ending_infos({"is_success": np.ones(3, bool)}, 3)["is_success"].all()


def test_on_the_urban_env_it_records_what_gatetrace_rollout_records() -> None:
    """The same policy, env and seed: the generic recorder gives the urban rollout's rows,
    positions and winds included (read from the env's info keys)."""
    from gatetrace.env import UrbanDroneVectorEnv
    from gatetrace.groups import URBAN_DRONE_GROUPS
    from gatetrace.trace.rollout import RolloutConfig, rollout

    policy = _policy(URBAN_DRONE_GROUPS)
    ref = rollout(policy, "small", RolloutConfig(trajectories=3, seed=4, max_steps=40,
                                                 wind_map=False))  # fmt: skip
    env = UrbanDroneVectorEnv(3, config="small", seed=4, autoreset_mode="NextStep")
    got = rollout_env(policy, env, dt_s=0.5, seed=4, max_steps=40)
    for name in ("trajectory", "step", "obs", "gates", "action", "value", "reward", "position",
                 "wind_local", "wind_global", "coverage", "clearance_m"):  # fmt: skip
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)


def test_extra_metadata_is_stored_and_checked(tmp_path) -> None:
    from gatetrace.city.manhattan import builtin_city

    city = builtin_city("small")
    tr = rollout_env(_policy(), Scripted([2, 3], "sf"), extra={"city": city.to_dict()})
    back = read_traces(write_traces(tmp_path / "t.parquet", tr))
    assert back.meta.extra["city"] == json.loads(json.dumps(city.to_dict()))
    with pytest.raises(GatetraceError, match="extra must be JSON"):
        rollout_env(_policy(), Scripted([2], "s"), extra={"x": object()})
    with pytest.raises(GatetraceError, match="extra must be JSON"):
        rollout_env(_policy(), Scripted([2], "s"), extra={"x": float("nan")})
    with pytest.raises(GatetraceError, match="extra must be a dict"):
        rollout_env(_policy(), Scripted([2], "s"), extra=[1])
    # extra_config too, before the flights (a list was a ValueError after them, a set stored
    # as its str)
    tr = rollout_env(_policy(), Scripted([2], "s"), extra_config={"site": {"n": [1, 2]}})
    assert read_traces(write_traces(tmp_path / "c.parquet", tr)).meta.config["site"] == {
        "n": [1, 2]
    }
    for bad, what in (([1], "a dict"), ({"x": float("nan")}, "JSON"), ({"x": {1}}, "JSON")):
        env = Scripted([2], "s")
        with pytest.raises(GatetraceError, match=f"extra_config must be {what}"):
            rollout_env(_policy(), env, extra_config=bad)
        assert not hasattr(env, "rng")  # (never reset: refused before the flights)
    # what the report draws is checked before the flights
    wind = {"x": [0.0, 100.0, 200.0], "y": [0.0, 150.0], "speed": [[1, 2, 3], [0, 4, 5]],
            "note": "a test field"}  # fmt: skip
    tr = rollout_env(
        _policy(), Scripted([2], "s"), extra={"city": city.to_dict(), "wind_map": wind}
    )
    from gatetrace.report.figures import trajectory_map

    _, shows = trajectory_map(tr, tmp_path / "map.png", "map")
    assert "wind speed field (a test field)" in shows and (tmp_path / "map.png").is_file()
    bad_maps = [
        {"x": [0, 1], "y": [0, 1]},  # no speed
        {"x": [0, 1], "y": [0, 1], "speed": [[1, 2, 3], [1, 2, 3]]},  # [ny, nx] is [2, 2]
        {"x": [1, 0], "y": [0, 1], "speed": [[1, 2], [1, 2]]},  # x decreasing
        {"x": [0, 1], "y": [0, 1], "speed": [[1, -2], [1, 2]]},  # a negative speed
        {"x": [0, 1], "y": [0, 1], "speed": [["fast", 2], [1, 2]]},
    ]
    for wm in bad_maps:
        with pytest.raises(GatetraceError, match=r"extra\['wind_map'\] must"):
            rollout_env(_policy(), Scripted([2], "s"), extra={"wind_map": wm})
    # a city that reads back is stored as it reads back, so that the report can draw it
    odd = json.loads(json.dumps(city.to_dict()))
    odd["coverage_radius_m"] = "250"
    odd["towers"] = [[str(a), str(b)] for a, b in odd["towers"]]
    odd["buildings"][0]["exterior"] = [[*p, 3.0] for p in odd["buildings"][0]["exterior"]]
    tr = rollout_env(_policy(), Scripted([2], "s"), extra={"city": odd})
    assert tr.meta.extra["city"]["coverage_radius_m"] == 250.0
    trajectory_map(tr, tmp_path / "map2.png", "map")
    with pytest.raises(GatetraceError, match=r"extra\['wind_map'\] must"):
        huge = {"x": [0, 10**400], "y": [0, 1], "speed": [[1, 1]] * 2}
        rollout_env(_policy(), Scripted([2], "s"), extra={"wind_map": huge})
    with pytest.raises(GatetraceError, match=r"extra\['city'\] is not a City.to_dict"):
        rollout_env(_policy(), Scripted([2], "s"), extra={"city": {"name": "x"}})


def test_the_urban_recorders_point_another_envs_policy_here() -> None:
    from gatetrace.trace.evaluate import evaluate_policy
    from gatetrace.trace.rollout import RolloutConfig, rollout

    toy = _policy(TOY_GROUPS)
    with pytest.raises(GatetraceError, match=r"urban drone's env gives 16; .*rollout_env"):
        rollout(toy, "small", RolloutConfig(trajectories=2))
    with pytest.raises(GatetraceError, match=r"urban drone's env gives 16; .*rollout_env"):
        evaluate_policy(toy, "small", episodes=2)


def test_numpy_numbers_are_taken_as_python_numbers() -> None:
    # (an np.int64 seed or max_steps and a np.float32 dt_s were refused)
    got = rollout_env(
        _policy(), Scripted([3, 2], "sf"), seed=np.int64(4), max_steps=np.int64(5),
        dt_s=np.float32(0.5), deterministic=np.False_,
    )  # fmt: skip
    want = rollout_env(
        _policy(), Scripted([3, 2], "sf"), seed=4, max_steps=5, dt_s=0.5, deterministic=False
    )
    assert got.meta == want.meta and type(got.meta.seed) is int
    assert (got.action == want.action).all() and (got.obs == want.obs).all()


class _Rewarded(Scripted):
    """Scripted, with the reward ``change`` makes of its own."""

    def __init__(self, change: Any, ends: list[int], kinds: str) -> None:
        super().__init__(ends, kinds)
        self.change = change

    def step(self, actions):
        obs, reward, term, trunc, info = super().step(actions)
        return obs, self.change(reward.astype(np.float64), self.t), term, trunc, info


def _nan_at(i: int, step: int) -> Any:
    def change(r: np.ndarray, t: np.ndarray) -> np.ndarray:
        r[i] = np.nan if t[i] == step else r[i]
        return r

    return change


def _big_at(i: int, step: int) -> Any:
    def change(r: np.ndarray, t: np.ndarray) -> np.ndarray:
        r[i] = 1e40 if t[i] == step else r[i]
        return r

    return change


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (_nan_at(1, 2), r"non-finite reward \(nan\) at step 1 of trajectory 1"),
        # (a finite float64 reward beyond float32's range was recorded as inf, without a word)
        (_big_at(1, 2), r"reward \(1e\+40\) beyond float32's range .* at step 1 of trajectory 1"),
        (
            lambda r, t: np.stack([r, r], axis=1),
            r"one number per sub-env, \[2\], got shape \(2, 2\)",
        ),
        (lambda r, t: ["a", "b"], r"one number per sub-env, \[2\], got not numbers at step 0"),
    ],
)
def test_a_reward_that_is_not_a_finite_number_per_sub_env_is_one_error(change, needle) -> None:
    # (a NaN reward went into the traces without a word, and a vector reward made traces of
    # [N, 2] rewards that write_traces refused only when they were written)
    with pytest.raises(GatetraceError, match=needle):
        rollout_env(_policy(), _Rewarded(change, [3, 3], "sf"))
    # a NaN reward after a trajectory ended (its sub-env reset) is not recorded: no error
    tr = rollout_env(_policy(), _Rewarded(_nan_at(1, 3), [3, 2], "sf"))
    assert np.isfinite(tr.reward).all() and tr.n_rows == 5


class _NanComponent(Scripted):
    """Scripted, with component 'down' of sub-env 1 NaN at step ``at``."""

    def __init__(self, at: int, ends: list[int]) -> None:
        super().__init__(ends, "sf")
        self.at = at

    def step(self, actions):
        obs, reward, term, trunc, info = super().step(actions)
        info["reward_components"][1, 1] = np.nan if self.t[1] == self.at else 0.0
        return obs, reward, term, trunc, info


def test_a_non_finite_reward_component_is_one_error_as_the_reward() -> None:
    # (a NaN component was recorded without a word, as a NaN reward was refused)
    with pytest.raises(
        GatetraceError,
        match=r"non-finite reward component 'down' \(nan\) at step 1 of trajectory 1",
    ):
        rollout_env(_policy(), _NanComponent(2, [3, 3]), component_names=("up", "down"))
    # after the trajectory ended, not recorded: no error
    tr = rollout_env(_policy(), _NanComponent(3, [3, 2]), component_names=("up", "down"))
    assert np.isfinite(tr.reward_components["down"]).all() and tr.n_rows == 5


class _BigComponent(Scripted):
    """Scripted, with component 'down' of sub-env 1 beyond float32's range at step ``at``."""

    def __init__(self, at: int, ends: list[int]) -> None:
        super().__init__(ends, "sf")
        self.at = at

    def step(self, actions):
        obs, reward, term, trunc, info = super().step(actions)
        info["reward_components"][1, 1] = 1e40 if self.t[1] == self.at else 0.0
        return obs, reward, term, trunc, info


def test_a_reward_component_beyond_float32_is_one_error_naming_its_value() -> None:
    # (it was cast to float32 first and named as the env's inf)
    with pytest.raises(
        GatetraceError,
        match=r"reward component 'down' \(1e\+40\) beyond float32's range .* at step 1 of "
        r"trajectory 1",
    ):
        rollout_env(_policy(), _BigComponent(2, [3, 3]), component_names=("up", "down"))
    tr = rollout_env(_policy(), _BigComponent(3, [3, 2]), component_names=("up", "down"))
    assert np.isfinite(tr.reward_components["down"]).all() and tr.n_rows == 5


@pytest.mark.parametrize("flags", [True, [True], [[True, False]]])
def test_a_success_fn_of_another_shape_is_one_error(flags) -> None:
    # (a single flag or a list of another length was numpy's IndexError)
    with pytest.raises(
        GatetraceError, match=r"success_fn must return \[2\] booleans, .* at step 1"
    ):
        rollout_env(_policy(), Scripted([2, 3], "sf"), success_fn=lambda i, te, tr: flags)
    tr = rollout_env(_policy(), Scripted([2, 3], "sf"), success_fn=lambda i, te, tr: [1, 0])
    assert tr.outcomes() == {0: "success", 1: "failure"}


def test_the_torch_thread_count_is_recorded_for_the_replay(tmp_path) -> None:
    # rollout records it (gatetrace explain replays on it), rollout_env did not
    from gatetrace.explain.replay import recorded_threads

    before, policy = torch.get_num_threads(), _policy()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            tr = rollout_env(policy, Scripted([3, 2], "sf"))
            back = read_traces(write_traces(tmp_path / "t.parquet", tr))
            assert tr.meta.extra["torch_threads"] == n == recorded_threads(back)
        # the caller's own value under the key is kept, beside the rest of its extra
        tr = rollout_env(policy, Scripted([2], "s"), extra={"torch_threads": 3, "run": "r"})
        assert tr.meta.extra == {"torch_threads": 3, "run": "r"}

        class Resetting(Scripted):  # an env that changes the count during the flight
            def step(self, actions):
                torch.set_num_threads(1 if torch.get_num_threads() > 1 else 2)
                return super().step(actions)

        tr = rollout_env(policy, Resetting([3], "s"), extra={"run": "r"})
        assert tr.meta.extra == {"run": "r"}  # (no count it ran on throughout)
    finally:
        torch.set_num_threads(before)


@functools.cache
def _shared_policy() -> GroupGatedPolicy:  # (one policy for every example)
    return _policy()


@settings(max_examples=25, deadline=None)
@given(
    st.one_of(st.integers(-3, 1030), st.booleans(), st.floats(0.5, 3.0), st.just("2"), st.none())
)
def test_a_callers_torch_threads_is_kept_if_the_replay_takes_it_else_refused(value) -> None:
    policy = _shared_policy()
    fits = isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= 1024
    env = Scripted([1], "s")
    if fits:
        tr = rollout_env(policy, env, extra={"torch_threads": value})
        assert tr.meta.extra["torch_threads"] == value
    else:
        with pytest.raises(GatetraceError, match=r"extra\['torch_threads'\] must be the torch"):
            rollout_env(policy, env, extra={"torch_threads": value})


def test_a_random_policy_succeeds_in_a_few_percent_of_the_toy_envs_episodes():
    # (the toy env's docstring said about 5 %: 2.6–2.7 % measured over 10,000 episodes)
    env = ReachVectorEnv(10_000)
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    done = np.zeros(env.num_envs, dtype=bool)
    success = np.zeros(env.num_envs, dtype=bool)
    for _ in range(env.max_steps):
        _, _, term, trunc, info = env.step(rng.integers(0, 3, (env.num_envs, 3)))
        first = (term | trunc) & ~done
        success[first] = info["is_success"][first]
        done |= term | trunc
    assert done.all() and 0.02 <= success.mean() <= 0.04


def test_the_reading_snippet_names_every_outcome_a_trace_holds() -> None:
    """docs/traces.md, "Reading": ``tr.outcomes()`` named the urban rollout's four outcomes
    only, while ``rollout_env`` writes ``failure`` for an episode that ends otherwise."""
    import re
    from pathlib import Path

    from gatetrace.env import OUTCOME_NAMES

    page = Path(__file__).resolve().parents[1] / "docs" / "traces.md"
    block = re.search(r"## Reading\n+```python\n(.*?)```", page.read_text("utf-8"), re.S)
    named = set(re.findall(r'"(\w+)"', block.group(1)))
    tr = rollout_env(_policy(), Scripted([3, 1, 4, 6], "sfts"), dt_s=0.25, seed=7, max_steps=5)
    urban = {*OUTCOME_NAMES[1:], "truncated"}
    assert set(tr.outcomes().values()) | urban <= named, named


def test_extra_config_may_not_replace_what_the_rollout_records() -> None:
    # ({"env": …} replaced the recorded env type and count without a word)
    for key in ("env", "rollout", "policy"):
        env = Scripted([2], "s")
        with pytest.raises(GatetraceError, match=f"extra_config may not hold '{key}'"):
            rollout_env(_policy(), env, extra_config={key: 1})
        assert not hasattr(env, "rng")  # (never reset: refused before the flights)

    class Described(GroupGatedPolicy):
        def trace_config(self) -> dict[str, Any]:
            return {"extractor": {"variant": "x"}}

    torch.manual_seed(0)
    wrapped = Described(dataclasses.replace(policy_preset("cpu"), groups=GROUPS))
    with pytest.raises(GatetraceError, match="extra_config may not hold 'extractor'"):
        rollout_env(wrapped, Scripted([2], "s"), extra_config={"extractor": 1})
    tr = rollout_env(wrapped, Scripted([2], "s"), extra_config={"policy": 1})
    assert tr.meta.config["extractor"] == {"variant": "x"} and tr.meta.config["policy"] == 1


class _Flags(Scripted):
    """Scripted, its terminated and truncated flags made by ``flags`` at step 2."""

    def __init__(self, flags: Any) -> None:
        super().__init__([5, 5, 5], "sfs")
        self.flags = flags

    def step(self, actions):
        obs, reward, term, trunc, info = super().step(actions)
        if self.t[0] == 2:
            term, trunc = self.flags(term, trunc)
        return obs, reward, term, trunc, info


@pytest.mark.parametrize(
    ("flags", "shapes"),
    [
        (lambda te, tr: (True, False), r"\(\) and \(\)"),
        (lambda te, tr: (te[:1], tr[:1]), r"\(1,\) and \(1,\)"),
        (lambda te, tr: (te[:2], tr), r"\(2,\) and \(3,\)"),
    ],
)
def test_end_flags_of_another_shape_are_one_error(flags, shapes) -> None:
    # (a single flag was broadcast over the sub-envs: every trajectory ended at step 1)
    with pytest.raises(GatetraceError, match=rf"flags of shapes {shapes} at step 1; the rollout "
                       r"needs one of each per sub-env, shape \(3,\)$"):  # fmt: skip
        rollout_env(_policy(), _Flags(flags))


class _NoSuccess(Scripted):
    """Scripted, its infos without ``is_success``."""

    def step(self, actions):
        obs, reward, term, trunc, info = super().step(actions)
        del info["is_success"]
        return obs, reward, term, trunc, info


def test_an_env_that_reports_no_success_is_warned_of() -> None:
    # (its every episode was a failure, in the traces and in training, without a word)
    with pytest.warns(UserWarning, match="neither 'is_success' nor 'outcome' .* the rollout "
                      "counts no episode as a success"):  # fmt: skip
        tr = rollout_env(_policy(), _NoSuccess([3, 2], "sf"))
    assert set(tr.outcomes().values()) == {"failure"}
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # none where success is read, or read another way
        rollout_env(_policy(), Scripted([3, 2], "sf"))
        rollout_env(_policy(), _NoSuccess([3, 2], "sf"), success_fn=lambda i, te, tr: te)


def test_the_urban_env_reports_success_as_is_success() -> None:
    from gatetrace.env import OUTCOME_SUCCESS, UrbanDroneEnv, UrbanDroneVectorEnv

    env = UrbanDroneVectorEnv(4, config="small", seed=0, autoreset_mode="NextStep")
    env.reset(seed=0)
    for _ in range(40):
        *_, info = env.step(np.full((4, 3), 2))
        assert info["is_success"].dtype == bool
        np.testing.assert_array_equal(info["is_success"], info["outcome"] == OUTCOME_SUCCESS)
    single = UrbanDroneEnv(config="small")
    assert single.reset(seed=0)[1]["is_success"] is np.False_


def test_the_urban_envs_ends_are_recorded_under_its_own_names() -> None:
    # (its collisions were recorded as `failure`: the generic recorder knew only terminated
    # and truncated, while gatetrace rollout records `collision`)
    import gymnasium as gym

    from gatetrace.env import UrbanDroneEnv, UrbanDroneVectorEnv
    from gatetrace.groups import URBAN_DRONE_GROUPS
    from gatetrace.trace.rollout import RolloutConfig, rollout

    policy = _policy(URBAN_DRONE_GROUPS)
    ref = rollout(policy, "small", RolloutConfig(trajectories=3, seed=0, max_steps=200,
                                                 wind_map=False))  # fmt: skip
    assert "collision" in ref.outcomes().values()
    native = UrbanDroneVectorEnv(3, config="small", seed=0, autoreset_mode="NextStep")
    got = rollout_env(policy, native, dt_s=0.5, seed=0, max_steps=200)
    np.testing.assert_array_equal(got.outcome, ref.outcome)
    # a Gymnasium vector env of single urban drones names them through its sub-envs
    sync = gym.vector.SyncVectorEnv([lambda: UrbanDroneEnv(config="small")] * 3)
    got = rollout_env(policy, sync, dt_s=0.5, seed=0, max_steps=200)
    np.testing.assert_array_equal(got.outcome, ref.outcome)


def test_an_ends_code_that_names_nothing_keeps_failure_or_timeout() -> None:
    from gatetrace.trace.env_rollout import _named_ends

    names = ("running", "success", "collision", "timeout")
    base = np.array(["failure", "timeout", "failure", "failure", "timeout"], dtype=object)
    info = {"outcome": np.array([2, 3, 0, 7, -1])}
    got = _named_ends(base, info, names, 5)
    assert got.tolist() == ["collision", "timeout", "failure", "failure", "timeout"]
    for odd in ({"outcome": np.array([2.0] * 5)}, {"outcome": np.array([2, 2])}, {}):
        assert _named_ends(base, odd, names, 5).tolist() == base.tolist()
    assert _named_ends(base, info, None, 5).tolist() == base.tolist()
