"""A user's own Gymnasium env and grouping through the trainer and rollout_env: a single
``gym.Env`` vectorised by Gymnasium, and each of the mistakes a user plausibly makes on the way
(a single env, NextStep autoreset, a Discrete action space, the default grouping, a wrong
observation shape, a NaN), each refused with one error that says what to change."""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gatetrace.analysis import analyze_traces
from gatetrace.errors import GatetraceError
from gatetrace.groups import GroupSpec
from gatetrace.policy import GroupGatedPolicy, policy_preset
from gatetrace.trace import read_traces, write_traces
from gatetrace.trace.env_rollout import rollout_env
from gatetrace.train.config import PPOConfig, RunConfig, TrainConfig
from gatetrace.train.trainer import Trainer, checked_observation, ending_infos, fitting_sizes

#: unequal sizes, one of size 1, not the toy's
GROUPS = GroupSpec.from_sizes(("goal", "velocity", "clock", "wind"), (2, 3, 1, 2))
PPO = PPOConfig(buffer_size=32, batch_size=16, time_horizon=8, sequence_length=4)  # 4 sub-envs
POLICY = policy_preset("cpu", groups=GROUPS).replace(
    embed_large=8, embed_small=4, gate_hidden=8, fusion_width=16, raw_width=16, trunk_width=16,
    lstm_hidden=8, action_nvec=(3, 3),
)  # fmt: skip


class Point(gym.Env):
    """A 2-D point mass reaching a goal against a wind: float64 observation of 8 entries,
    MultiDiscrete([3, 3]) actions starting at −1 (or Discrete(5)), ``is_success``.

    ``nan_at``: the observation's entry 3 is NaN from that step on."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, discrete: bool = False, nan_at: int | None = None):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (8,), np.float64)
        self.action_space = (
            gym.spaces.Discrete(5) if discrete else gym.spaces.MultiDiscrete([3, 3], start=[-1, -1])
        )
        self.discrete, self.nan_at = discrete, nan_at

    def _obs(self) -> np.ndarray:
        d = self.goal - self.pos
        speed = [np.linalg.norm(self.vel)]
        o = np.concatenate([d, self.vel, speed, [self.t / 20], self.wind * 10])
        if self.nan_at is not None and self.t >= self.nan_at:
            o[3] = np.nan
        return o

    def reset(self, *, seed: int | None = None, options: Any = None):
        super().reset(seed=seed)
        self.pos, self.goal = self.np_random.uniform(-0.5, 0.5, (2, 2))
        self.wind = self.np_random.uniform(-0.03, 0.03, 2)
        self.vel, self.t = np.zeros(2), 0
        return self._obs(), {}

    def step(self, action):
        if self.discrete:
            a = np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]][int(action)], float)
        else:
            a = np.asarray(action, float)
            if a.min() < -1 or a.max() > 1:  # (the policy's indices, not the env's actions)
                raise ValueError(f"action {a} outside [-1, 1]")
        before = np.linalg.norm(self.goal - self.pos)
        self.vel = 0.15 * a + self.wind
        self.pos = self.pos + self.vel
        self.t += 1
        dist = np.linalg.norm(self.goal - self.pos)
        success = bool(dist < 0.2)
        terminated = success or bool(np.abs(self.pos).max() > 1.0)
        truncated = self.t >= 20 and not terminated
        info = {"is_success": success, "position": self.pos.copy(), "wind": self.wind}
        return self._obs(), float(before - dist), terminated, truncated, info


def vec(n: int, mode: str = "SameStep", **kw: Any) -> gym.vector.SyncVectorEnv:
    return gym.vector.SyncVectorEnv([lambda: Point(**kw)] * n, autoreset_mode=mode)


def config(policy=POLICY, steps: int = 64) -> RunConfig:
    train = TrainConfig(total_steps=steps, seed=0, threads=1, summary_freq=32, export_onnx=False)
    return RunConfig(policy, PPO, train)


def test_a_gymnasium_vectorised_env_of_ones_own_trains_records_and_analyses(tmp_path):
    trainer = Trainer(vec(PPO.num_envs), config(), tmp_path / "run")
    summary = trainer.train()
    assert summary["env_steps"] == 64
    traces = rollout_env(trainer.policy, vec(3), dt_s=0.5, seed=7)
    assert traces.meta.groups == GROUPS and traces.meta.action_nvec == (3, 3)
    assert set(traces.action.ravel().tolist()) <= {0, 1, 2}  # (the env got them − 1: no error)
    back = read_traces(write_traces(tmp_path / "point.parquet", traces))
    # the float64 observation as the float32 the policy saw
    np.testing.assert_array_equal(back.obs, back.obs.astype(np.float32))
    result = analyze_traces(back)
    assert set(result.share_stats) == set(GROUPS.names)  # one gate per group, by name


def test_a_single_env_is_refused_with_how_to_vectorise_it(tmp_path):
    # (an AttributeError on num_envs before)
    with pytest.raises(GatetraceError, match=r"got a single gym.Env, Point; .*SyncVectorEnv"):
        Trainer(Point(), config(), tmp_path / "a")
    assert not (tmp_path / "a").exists()


def test_gymnasiums_default_next_step_autoreset_is_refused_with_the_setting_to_give(tmp_path):
    with pytest.raises(GatetraceError, match=r"SameStep.*autoreset_mode=gymnasium\.vector\."):
        Trainer(vec(PPO.num_envs, mode="NextStep"), config(), tmp_path / "a")


def test_a_discrete_action_space_is_refused_with_a_recipe_that_works(tmp_path):
    with pytest.raises(GatetraceError, match=r"Discrete\(5\).*TransformAction.*action_nvec=\(5,\)"):
        Trainer(vec(PPO.num_envs, discrete=True), config(), tmp_path / "a")
    with pytest.raises(GatetraceError, match=r"Discrete\(5\).*TransformAction"):
        rollout_env(GroupGatedPolicy(POLICY), vec(2, discrete=True))

    def wrapped():  # the recipe of the message
        env = Point(discrete=True)
        return gym.wrappers.TransformAction(env, lambda a: int(a[0]), gym.spaces.MultiDiscrete([5]))

    env = gym.vector.SyncVectorEnv([wrapped] * PPO.num_envs, autoreset_mode="SameStep")
    policy = POLICY.replace(action_nvec=(5,))
    assert Trainer(env, config(policy, steps=32), tmp_path / "b").train()["env_steps"] == 32


def test_spaces_the_policy_does_not_fit_name_the_setting_to_change(tmp_path):
    with pytest.raises(GatetraceError, match=r"flat Box of 16 entries.*PolicyConfig\.groups"):
        urban = policy_preset("cpu").replace(action_nvec=(3, 3))  # (the default grouping)
        Trainer(vec(PPO.num_envs), config(urban), tmp_path / "a")
    with pytest.raises(GatetraceError, match=r"set the policy's action_nvec to \(3, 3\)"):
        Trainer(vec(PPO.num_envs), config(POLICY.replace(action_nvec=(3, 3, 3))), tmp_path / "b")


class Reshaped(gym.vector.VectorWrapper):
    """``env`` whose observations at ``when`` (reset or step) are passed through ``fn``."""

    def __init__(self, env: gym.vector.VectorEnv, when: str, fn: Any) -> None:
        super().__init__(env)
        self.when, self.fn = when, fn

    def reset(self, **kw: Any):
        obs, info = self.env.reset(**kw)
        return (self.fn(obs) if self.when == "reset" else obs), info

    def step(self, actions):
        obs, *rest = self.env.step(actions)
        return (self.fn(obs) if self.when == "step" else obs), *rest


@pytest.mark.parametrize(("when", "text"), [("reset", "at the reset"), ("step", "at env step 0")])
def test_an_observation_of_another_shape_than_the_space_is_one_error(tmp_path, when, text):
    # (before: a RuntimeError from a tensor copy inside the step loop)
    env = Reshaped(vec(PPO.num_envs), when, lambda o: o[:, :6])
    with pytest.raises(GatetraceError, match=rf"shape \(4, 6\) {text}; the policy takes \[4, 8\]"):
        Trainer(env, config(), tmp_path / "a").train()
    env = Reshaped(vec(2), when, lambda o: o[:, :6])
    step = "0" if when == "reset" else "1"
    with pytest.raises(GatetraceError, match=rf"shape \(2, 6\) at step {step}; .* \[2, 8\]"):
        rollout_env(GroupGatedPolicy(POLICY), env)


def test_one_envs_observation_from_a_vector_env_is_named_so():
    # (an IndexError of rollout_env's NaN check before)
    env = Reshaped(vec(1), "reset", lambda o: o[0])
    with pytest.raises(GatetraceError, match=r"shape \(8,\) at step 0.*one env's observation"):
        rollout_env(GroupGatedPolicy(POLICY), env)


def test_a_nan_in_the_observation_is_named_by_its_sub_env_entry_and_group(tmp_path):
    group = r"in entry 3 \(group 'velocity', entries \[2, 5\)\)"
    # (the policy's error before, which did not say that the observation was the env's)
    with pytest.raises(GatetraceError, match=rf"\(nan\) at env step 4 of sub-env 0, {group}"):
        Trainer(vec(PPO.num_envs, nan_at=2), config(), tmp_path / "a").train()
    with pytest.raises(GatetraceError, match=rf"\(nan\) at step 2 of trajectory 0, {group}"):
        rollout_env(GroupGatedPolicy(POLICY), vec(2, nan_at=2))


class InfAtEnd(Point):
    """Every episode's last observation has an infinite entry 3 (a crash's, say)."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        if terminated or truncated:
            obs = obs.copy()
            obs[3] = np.inf
        return obs, reward, terminated, truncated, info


def test_a_finished_episodes_non_finite_observation_is_not_refused(tmp_path):
    # a NextStep env returns an episode's last observation at its end, and the policy sees it
    # once more beside the others; that row is not recorded, nor its evaluation counted (the
    # policy's own check refused it, though the NaN check left it out)
    def nextstep(n):
        return gym.vector.SyncVectorEnv([InfAtEnd] * n, autoreset_mode="NextStep")

    traces = rollout_env(GroupGatedPolicy(POLICY), nextstep(3), seed=5)
    assert len(traces.outcomes()) == 3 and np.isfinite(traces.obs).all()
    c = config()
    c = RunConfig(c.policy, c.ppo, c.train.replace(eval_episodes=3))
    trainer = Trainer(vec(4), c, tmp_path / "b", eval_env=nextstep(3))
    assert 0.0 <= trainer.evaluate() <= 1.0


def test_a_success_fn_of_one_flag_is_one_error_in_training_and_evaluation(tmp_path):
    def one_flag(infos, terminated, truncated):
        return bool(np.any(infos["is_success"]))  # (one flag for all sub-envs)

    # (an IndexError deep in the trainer's episode count before)
    with pytest.raises(GatetraceError, match=r"success_fn must return \[4\] booleans.*env step"):
        Trainer(vec(4), config(steps=96), tmp_path / "a", success_fn=one_flag).train()
    c = config()
    c = RunConfig(c.policy, c.ppo, c.train.replace(eval_episodes=3))
    trainer = Trainer(vec(4), c, tmp_path / "b", success_fn=one_flag, eval_env=vec(3))
    with pytest.raises(GatetraceError, match=r"\[3\] booleans.*in the greedy evaluation"):
        trainer.evaluate()


def test_an_observation_that_is_not_flat_is_refused_with_the_wrapper_to_flatten_it(tmp_path):
    def square():
        return gym.wrappers.ReshapeObservation(Point(), (2, 4))

    env = gym.vector.SyncVectorEnv([square] * PPO.num_envs, autoreset_mode="SameStep")
    with pytest.raises(GatetraceError, match=r"\(2, 4\).*FlattenObservation"):
        Trainer(env, config(), tmp_path / "a")
    with pytest.raises(GatetraceError, match=r"\(2, 4\).*FlattenObservation"):
        rollout_env(GroupGatedPolicy(POLICY), env)


def test_another_number_of_sub_envs_says_which_buffer_size_fits_it(tmp_path):
    with pytest.raises(GatetraceError, match=r"has 3 environments .* = 4: make it with 4 sub-envs"):
        Trainer(vec(3), config(), tmp_path / "a")
    fits = PPO.replace(buffer_size=3 * PPO.time_horizon, batch_size=12)  # (the sizes it names)
    # (with the batch_size of 16, which does not divide 24, the next refusal was PPOConfig's)
    with pytest.raises(GatetraceError, match=r"= 24 and batch_size to 12, which divides it$"):
        Trainer(vec(3), config(), tmp_path / "b")
    with pytest.raises(GatetraceError, match=r"set ppo buffer_size to 2 × time_horizon = 16$"):
        Trainer(vec(2), config(), tmp_path / "b")  # (16 divides 16: only the buffer_size)
    c = config()
    assert Trainer(vec(3), RunConfig(c.policy, fits, c.train), tmp_path / "c").env.num_envs == 3


@given(st.integers(1, 6), st.integers(1, 8), st.integers(1, 8), st.integers(1, 8), st.data())
def test_the_sizes_named_for_another_number_of_sub_envs_make_a_valid_config(seq, k, m, n, data):
    # time_horizon = k sequences; buffer_size m sub-envs; batch_size any whole number of
    # sequences that divides the buffer; the env has n sub-envs
    ppo_seqs = k * m
    b = data.draw(st.sampled_from([d for d in range(1, ppo_seqs + 1) if ppo_seqs % d == 0]))
    ppo = PPOConfig(buffer_size=seq * ppo_seqs, batch_size=seq * b, time_horizon=seq * k,
                    sequence_length=seq)  # fmt: skip
    buffer, batch = fitting_sizes(ppo, n)
    fitted = ppo.replace(buffer_size=buffer, batch_size=batch)  # (valid: no error)
    assert fitted.num_envs == n and batch <= max(ppo.batch_size, seq)
    assert (batch == ppo.batch_size) == (buffer % ppo.batch_size == 0)


def test_an_eval_env_that_is_a_single_env_or_gives_a_nan_is_one_error(tmp_path):
    c = config()
    c = RunConfig(c.policy, c.ppo, c.train.replace(eval_episodes=3))
    # (an AttributeError on num_envs before)
    with pytest.raises(GatetraceError, match=r"needs an eval env of .* got a single gym.Env"):
        Trainer(vec(4), c, tmp_path / "a", eval_env=Point())
    # without eval episodes none is needed, of whatever kind (it said one of 0 was needed)
    with pytest.raises(
        GatetraceError, match=r"^an eval_env was given but train eval_episodes is 0"
    ):
        Trainer(vec(4), config(), tmp_path / "a", eval_env=Point())
    trainer = Trainer(vec(4), c, tmp_path / "b", eval_env=vec(3, nan_at=1))
    # (the network's error before, which did not say that the eval env gave it)
    with pytest.raises(
        GatetraceError, match=r"at step 1 of the greedy evaluation of eval sub-env 0"
    ):
        trainer.evaluate()


def test_an_eval_env_that_does_not_reset_finished_sub_envs_is_refused_at_the_start(tmp_path):
    c = config()
    c = RunConfig(c.policy, c.ppo, c.train.replace(eval_episodes=3))
    # (Gymnasium's own AssertionError at the first metrics row before, when a sub-env whose
    # episode had ended was stepped again beside the others)
    unknown = vec(3)
    unknown.metadata = {**unknown.metadata, "autoreset_mode": "not-a-mode"}
    for mode, env in (("Disabled", vec(3, mode="Disabled")), ("not-a-mode", unknown)):
        with pytest.raises(
            GatetraceError, match=rf"resets its finished sub-envs .* got '{mode}'; e\.g\. "
        ):
            Trainer(vec(4), c, tmp_path / "a", eval_env=env)
    assert not (tmp_path / "a").exists()
    # both resetting modes evaluate (each sub-env's first episode only)
    rates = [
        Trainer(vec(4), c, tmp_path / m, eval_env=vec(3, mode=m)).evaluate()
        for m in ("NextStep", "SameStep")
    ]
    assert rates[0] == rates[1]


class Reused(gym.vector.VectorWrapper):
    """``env`` that returns its float32 observation, reward, position and reward components in
    arrays of its own, overwritten at every step (as a SyncVectorEnv(..., copy=False) does)."""

    def __init__(self, env: gym.vector.VectorEnv) -> None:
        super().__init__(env)
        n, d = env.num_envs, env.single_observation_space.shape[0]
        self.obs, self.rew = np.zeros((n, d), np.float32), np.zeros(n)
        self.pos, self.comps = np.zeros((n, 2)), np.zeros((n, 1), np.float32)

    def reset(self, **kw: Any):
        obs, info = self.env.reset(**kw)
        self.obs[:] = obs
        return self.obs, info

    def step(self, actions):
        obs, rew, term, trunc, info = self.env.step(actions)
        info = ending_infos(info, self.num_envs)  # (the ending rows' own, at the top level)
        self.obs[:], self.rew[:], self.pos[:] = obs, rew, info["position"]
        self.comps[:, 0] = rew
        info = {k: v for k, v in info.items() if not k.lstrip("_").startswith("final_")}
        return self.obs, self.rew, term, trunc, {
            **info, "position": self.pos, "reward_components": self.comps,
        }  # fmt: skip


def test_an_env_that_reuses_its_arrays_is_recorded_step_by_step():
    # (rollout_env kept the env's own float32 arrays: every step was recorded as the last)
    policy = GroupGatedPolicy(POLICY)
    reused = rollout_env(policy, Reused(vec(2)), seed=3, component_names=("progress",))
    fresh = rollout_env(policy, vec(2), seed=3)
    assert len(np.unique(reused.obs, axis=0)) == len(reused.obs) > 2
    np.testing.assert_array_equal(reused.obs, fresh.obs.astype(np.float32))
    np.testing.assert_array_equal(reused.position, fresh.position)
    np.testing.assert_array_equal(reused.reward, fresh.reward)
    np.testing.assert_array_equal(reused.reward_components["progress"], reused.reward)


def test_a_planar_envs_position_and_wind_are_recorded_in_its_plane():
    # (an [n, 2] position was left NaN, and the report drew no trajectory map)
    env = vec(3)
    tr = rollout_env(GroupGatedPolicy(POLICY), env, seed=5)
    assert np.isfinite(tr.position).all() and np.isfinite(tr.wind_local).all()
    assert (tr.position[:, 2] == 0).all() and (tr.wind_local[:, 2] == 0).all()
    assert np.isnan(tr.wind_global).all()  # (not given)
    # the first step's position is where the first action took each sub-env from its start
    first = [s.start for s in tr.slices().values()]
    seen = [Point() for _ in range(3)]
    for i, p in enumerate(seen):
        p.reset(seed=5 + i)
        p.step(tr.action[first[i]] - 1)
    np.testing.assert_allclose(tr.position[first, :2], [p.pos for p in seen])


@pytest.mark.filterwarnings("error::RuntimeWarning")  # (1e39: one error, no overflow warning)
@given(
    st.lists(st.integers(1, 4), min_size=1, max_size=6),
    st.integers(1, 5),
    st.data(),
)
def test_a_bad_entry_is_named_by_its_row_index_and_group_in_any_grouping(sizes, n, data):
    groups = GroupSpec.from_sizes([f"g{k}" for k in range(len(sizes))], sizes)
    obs = np.zeros((n, groups.obs_dim))
    assert checked_observation(obs, n, groups, "at the reset").dtype == np.float32
    i = data.draw(st.integers(0, n - 1))
    j = data.draw(st.integers(0, groups.obs_dim - 1))
    obs[i, j] = data.draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    g = groups.group_of(j)
    with pytest.raises(GatetraceError) as err:
        checked_observation(obs, n, groups, "at the reset")
    assert f"of sub-env {i}, in entry {j} (group {g.name!r}, entries [{g.start}, {g.stop}))" in (
        str(err.value)
    )
    big = obs.copy()
    big[i, j] = 1e39 * data.draw(st.sampled_from([1, -1]))  # (float64: finite, beyond float32)
    with pytest.raises(
        GatetraceError, match=rf"entry \(-?1e\+39\) beyond float32's range .* {i}, in"
    ):
        checked_observation(big, n, groups, "at the reset")
    rows = np.ones(n, dtype=bool)
    rows[i] = False  # (a finished trajectory's row is not looked at)
    got = checked_observation(obs, n, groups, "at step 3", rows, "trajectory")
    checked_observation(big, n, groups, "at step 3", rows, "trajectory")  # (no warning either)
    # and goes to the policy, which refuses a non-finite entry, with 0 in its place
    want = obs.astype(np.float32)
    want[i, j] = 0
    np.testing.assert_array_equal(got, want)
