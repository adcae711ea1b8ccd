"""Follow-ups on own Gymnasium envs: the normalising wrappers' statistics across a resume."""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.errors import GatetraceError
from gatetrace.policy import policy_preset
from gatetrace.train import checkpoint as ckpt
from gatetrace.train.config import PPOConfig, RunConfig, TrainConfig
from gatetrace.train.toy import TOY_GROUPS, ReachVectorEnv
from gatetrace.train.trainer import Trainer

torch.set_num_threads(1)

SMALL_POLICY = policy_preset("cpu", groups=TOY_GROUPS).replace(
    embed_large=8, embed_small=4, gate_hidden=8, fusion_width=16, raw_width=16, trunk_width=16,
    lstm_hidden=8,
)  # fmt: skip
SMALL_PPO = PPOConfig(buffer_size=64, batch_size=32, time_horizon=8, sequence_length=4)


class Reach(gym.Env):
    """One point drone of ReachVectorEnv's task, its observation on a scale far from 1 (so that
    a normalisation begun anew scales it otherwise); 12 steps at most."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (10,), np.float32)
    action_space = gym.spaces.MultiDiscrete([3, 3, 3])

    def reset(self, *, seed: int | None = None, options: Any = None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-0.8, 0.8, 3)
        self.target = self.np_random.uniform(-0.8, 0.8, 3)
        self.drift = self.np_random.uniform(-0.03, 0.03, 3)
        self.vel, self.t = np.zeros(3), 0
        return self._obs(), {}

    def _obs(self) -> np.ndarray:
        o = np.concatenate([self.target - self.pos, self.vel, self.drift, [self.t / 12]])
        return (40.0 * o + 3.0).astype(np.float32)

    def step(self, action: Any):
        before = np.linalg.norm(self.target - self.pos)
        self.vel = 0.1 * (np.asarray(action) - 1.0) + self.drift
        self.pos, self.t = self.pos + self.vel, self.t + 1
        dist = np.linalg.norm(self.target - self.pos)
        success = bool(dist < 0.15)
        reward = 10.0 * (before - dist) + 5.0 * success
        return self._obs(), reward, success, self.t >= 12, {"is_success": success}


class Interrupt(Exception):
    pass


class _Crashing:
    """A vector env that raises Interrupt at its ``crash_at``-th step (None: never)."""

    crash_at: int | None = None

    def step(self, actions):
        self.steps = getattr(self, "steps", 0) + 1
        if self.steps == self.crash_at:
            raise Interrupt
        return super().step(actions)


class _Sync(_Crashing, gym.vector.SyncVectorEnv):
    pass


class _Reach(_Crashing, ReachVectorEnv):
    pass


def _per_env(crash_at: int | None = None) -> gym.vector.VectorEnv:
    def make() -> gym.Env:
        return gym.wrappers.NormalizeReward(gym.wrappers.NormalizeObservation(Reach()))

    env = _Sync([make] * 8, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    env.crash_at = crash_at
    return env


def _vector(crash_at: int | None = None) -> gym.vector.VectorEnv:
    # (Gymnasium's vector observation wrappers refuse a SameStep env: their final_obs would
    # be left untransformed)
    env = _Reach(8)
    env.crash_at = crash_at
    return gym.wrappers.vector.NormalizeReward(env)


def _config(total_steps: int) -> RunConfig:
    train = TrainConfig(
        total_steps=total_steps, seed=3, summary_freq=64, checkpoint_interval=64,
        export_onnx=False,
    )  # fmt: skip
    return RunConfig(SMALL_POLICY, SMALL_PPO, train, preset="test")


def _stats(env: Any) -> list[np.ndarray]:
    from gatetrace.train.env_stats import env_statistics

    return [t.numpy() for t in env_statistics(env)[0].values()]


@pytest.mark.parametrize("make", [_per_env, _vector], ids=["per-env", "vector"])
def test_a_resumed_run_on_normalised_envs_is_the_uninterrupted_one(tmp_path, make) -> None:
    # a resume made the env again, its NormalizeObservation / NormalizeReward statistics from
    # none: the resumed run's next update was not the uninterrupted run's
    full = Trainer(make(), _config(64 * 2), tmp_path / "full")
    full.train()
    crashed = Trainer(make(crash_at=8 + 3), _config(64 * 2), tmp_path / "run")
    with pytest.raises(Interrupt):  # (in the 2nd update, after the checkpoint of the 1st)
        crashed.train()
    resumed = Trainer(make(), _config(64 * 2), tmp_path / "run")
    resumed.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "run"))
    resumed.train()
    pf, pr = full.policy.state_dict(), resumed.policy.state_dict()
    assert all(torch.equal(pf[k], pr[k]) for k in pf)
    stats = list(zip(_stats(full.env), _stats(resumed.env), strict=True))
    assert stats and all(np.array_equal(a, b) for a, b in stats)


def test_a_resume_on_an_env_wrapped_otherwise_is_refused_and_changes_nothing(tmp_path) -> None:
    Trainer(_vector(), _config(64), tmp_path / "run").train()
    last = ckpt.latest_checkpoint(tmp_path / "run")
    bare = Trainer(ReachVectorEnv(8), _config(128), tmp_path / "run")
    before = {k: v.clone() for k, v in bare.policy.state_dict().items()}
    want = r"statistics of NormalizeReward \(vector env, wrapper 0\), this env has no Normalize"
    with pytest.raises(GatetraceError, match=want):
        bare.load_checkpoint(last)
    assert bare.update_count == 0
    assert all(torch.equal(before[k], v) for k, v in bare.policy.state_dict().items())
    # and a run trained bare, resumed on a normalised env
    Trainer(ReachVectorEnv(8), _config(64), tmp_path / "bare").train()
    with pytest.raises(GatetraceError, match=r"holds the running statistics of no Normalize"):
        Trainer(_vector(), _config(128), tmp_path / "bare").load_checkpoint(
            ckpt.latest_checkpoint(tmp_path / "bare")
        )


def test_a_checkpoint_without_env_statistics_warns_on_a_normalised_env(tmp_path) -> None:
    Trainer(_vector(), _config(64), tmp_path / "run").train()
    last = ckpt.latest_checkpoint(tmp_path / "run")
    tensors, meta = ckpt.read_file(last, ckpt.CHECKPOINT_FORMAT)
    del meta["env_stats"]  # (as an earlier version wrote it)
    ckpt.write_file(last, tensors, ckpt.CHECKPOINT_FORMAT, meta)
    with pytest.warns(UserWarning, match=r"kept no env statistics.*start anew"):
        Trainer(_vector(), _config(128), tmp_path / "run").load_checkpoint(last)
    with warnings.catch_warnings():  # (an env without such wrappers: nothing to say)
        warnings.simplefilter("error")
        Trainer(ReachVectorEnv(8), _config(128), tmp_path / "run").load_checkpoint(last)


def test_a_resume_on_an_async_vector_env_warns_that_its_workers_start_anew(tmp_path) -> None:
    Trainer(ReachVectorEnv(8), _config(64), tmp_path / "run").train()
    env = gym.vector.AsyncVectorEnv(
        [Reach] * 8, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP, context="fork"
    )
    try:
        trainer = Trainer(env, _config(128), tmp_path / "run")
        with pytest.warns(UserWarning, match=r"AsyncVectorEnv, whose sub-envs run in worker"):
            trainer.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "run"))
    finally:
        env.close()


def _flown(env: gym.vector.VectorEnv) -> dict[str, Any]:
    from gatetrace.policy import GroupGatedPolicy
    from gatetrace.trace.env_rollout import rollout_env

    torch.manual_seed(0)
    policy = GroupGatedPolicy(SMALL_POLICY)
    try:
        return rollout_env(policy, env, dt_s=1.0, seed=0, max_steps=2).meta.config["env"]
    finally:
        env.close()


def test_the_traces_name_the_env_s_id_and_class_not_only_the_vector_env() -> None:
    # Table 3's env.type was SyncVectorEnv for every env of one's own (or the outermost
    # wrapper's name), which told the report's reader nothing of the env flown
    gym.register("gatetrace-test/Reach-v0", entry_point=Reach)
    try:
        made = gym.make_vec("gatetrace-test/Reach-v0", 2, vectorization_mode="sync")
        assert _flown(made) == {
            "type": "SyncVectorEnv", "id": "gatetrace-test/Reach-v0",
            "class": f"{__name__}.Reach", "num_envs": 2,
        }  # fmt: skip
        sync = gym.vector.SyncVectorEnv([lambda: gym.make("gatetrace-test/Reach-v0")] * 2)
        assert _flown(sync)["id"] == "gatetrace-test/Reach-v0"
        kwargs = {"context": "fork"}
        workers = gym.make_vec("gatetrace-test/Reach-v0", 2, "async", vector_kwargs=kwargs)
        assert _flown(workers) == {
            "type": "AsyncVectorEnv", "id": "gatetrace-test/Reach-v0",
            "class": f"{__name__}.Reach", "num_envs": 2,
        }  # fmt: skip
    finally:
        gym.registry.pop("gatetrace-test/Reach-v0")
    plain = gym.vector.SyncVectorEnv([lambda: gym.wrappers.TimeLimit(Reach(), 5)] * 2)
    assert _flown(plain) == {"type": "SyncVectorEnv", "class": f"{__name__}.Reach", "num_envs": 2}
    wrapped = gym.wrappers.vector.RecordEpisodeStatistics(ReachVectorEnv(2))
    assert _flown(wrapped) == {
        "type": "ReachVectorEnv", "class": "gatetrace.train.toy.ReachVectorEnv",
        "wrappers": ["RecordEpisodeStatistics"], "num_envs": 2,
    }  # fmt: skip


def test_a_fresh_env_for_the_traces_takes_the_training_s_statistics_frozen(tmp_path) -> None:
    # the rollout's warning said to give a fresh env the training's statistics, which a later
    # process had nowhere to take from: the checkpoints hold them now
    from gatetrace.train.env_stats import load_env_statistics

    trainer = Trainer(_per_env(), _config(64), tmp_path / "run")
    trainer.train()
    last = ckpt.latest_checkpoint(tmp_path / "run")

    def fresh(n: int) -> gym.vector.VectorEnv:
        def make() -> gym.Env:
            return gym.wrappers.NormalizeReward(gym.wrappers.NormalizeObservation(Reach()))

        return gym.vector.SyncVectorEnv([make] * n)

    env = fresh(3)
    load_env_statistics(last, env)
    for i in range(3):
        want, got = trainer.env.envs[i].env.obs_rms, env.envs[i].env.obs_rms
        assert np.array_equal(want.mean, got.mean) and np.array_equal(want.var, got.var)
        assert want.count == got.count and want.count > 5  # (8 steps and a reset)
        assert env.envs[i].env.update_running_mean is False
        assert env.envs[i].return_rms.var == trainer.env.envs[i].return_rms.var
    with warnings.catch_warnings():  # (frozen: the rollout has nothing to warn of)
        warnings.filterwarnings("error", message=".*normalises its observations")
        _flown(env)
    # the run folder gives its newest checkpoint's (it took a checkpoint file alone)
    from_run = fresh(3)
    load_env_statistics(tmp_path / "run", from_run)
    for a, b in zip(from_run.envs, trainer.env.envs[:3], strict=True):
        assert a.env.obs_rms.count == b.env.obs_rms.count
        assert np.array_equal(a.env.obs_rms.mean, b.env.obs_rms.mean)
        assert a.env.update_running_mean is False
    with pytest.raises(GatetraceError, match=r"this env has no NormalizeObservation or Norm"):
        load_env_statistics(last, gym.vector.SyncVectorEnv([Reach] * 2))
    with pytest.raises(GatetraceError, match=r"with as many sub-envs or fewer"):
        load_env_statistics(last, fresh(9))


def test_the_refusal_counts_the_sub_envs_wrappers_instead_of_listing_each() -> None:
    from gatetrace.train.env_stats import checked_statistics, env_statistics

    tensors, places = env_statistics(_per_env())
    with pytest.raises(GatetraceError) as err:
        checked_statistics(ReachVectorEnv(8), tensors, places, "ckpt")
    assert str(err.value).startswith(
        "ckpt holds the running statistics of NormalizeReward (each of 8 sub-envs, wrapper 0), "
        "NormalizeObservation (each of 8 sub-envs, wrapper 1), this env has no "
    )


def test_the_eval_env_s_statistics_are_kept_and_restored_too(tmp_path) -> None:
    # the eval env's NormalizeObservation learns from the evaluation episodes: a resume began
    # it anew, and the greedy success rates (and stop_at_eval) were another run's
    def config() -> RunConfig:
        c = _config(64)
        return RunConfig(c.policy, c.ppo, TrainConfig(**{**c.train.to_dict(), "eval_episodes": 2}))

    def eval_env() -> gym.vector.VectorEnv:
        return _Sync(
            [lambda: gym.wrappers.NormalizeObservation(Reach())] * 2,
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        )

    trainer = Trainer(_per_env(), config(), tmp_path / "run", eval_env=eval_env())
    trainer.train()
    resumed = Trainer(_per_env(), config(), tmp_path / "run", eval_env=eval_env())
    resumed.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "run"))
    for a, b in zip(trainer.eval_env.envs, resumed.eval_env.envs, strict=True):
        assert a.obs_rms.count > 5 and a.obs_rms.count == b.obs_rms.count
        assert np.array_equal(a.obs_rms.mean, b.obs_rms.mean)
    bare = Trainer(_per_env(), config(), tmp_path / "run", eval_env=_Sync([Reach] * 2))
    with pytest.raises(GatetraceError, match=r"this eval env has no NormalizeObservation"):
        bare.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "run"))


@pytest.mark.parametrize("places", [["x"], [{"at": 1}], "x", [None, 3]])
def test_malformed_places_of_a_checkpoint_are_one_error(places) -> None:
    from gatetrace.train.env_stats import checked_statistics

    with pytest.raises(GatetraceError, match=r"^ckpt holds the running statistics of "):
        checked_statistics(_per_env(), {}, places, "ckpt")


@pytest.mark.parametrize("make", [_per_env, _vector], ids=["per-env", "vector"])
def test_a_rollout_on_rewards_normalised_warns_that_the_traces_hold_them(make) -> None:
    # the traces' reward column held the wrapper's scaled rewards, unsaid
    with pytest.warns(UserWarning, match=r"scales its rewards with gymnasium's NormalizeReward"):
        _flown(make())
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*scales its rewards")
        _flown(gym.vector.SyncVectorEnv([Reach] * 2))


def test_a_rollout_on_rewards_normalised_by_a_subclass_of_the_wrapper_warns_too() -> None:
    # (the wrapper was told by its class name: a subclass of NormalizeReward went unsaid)
    class Scaled(gym.wrappers.vector.NormalizeReward):
        pass

    with pytest.warns(UserWarning, match=r"scales its rewards with gymnasium's NormalizeReward"):
        _flown(Scaled(_Reach(8)))


def test_the_next_step_refusal_of_a_vector_observation_wrapper_says_to_wrap_each_sub_env(
    tmp_path,
) -> None:
    # Gymnasium refuses its vector NormalizeObservation on a SameStep env and the trainer a
    # NextStep one: the refusal named no way out of the circle
    env = gym.wrappers.vector.NormalizeObservation(gym.vector.SyncVectorEnv([Reach] * 8))
    with pytest.raises(GatetraceError, match=r"vector env's NormalizeObservation, an observation"
                       r" wrapper .* wrap each sub-env instead \(gymnasium\.wrappers\.Normalize"
                       r"Observation"):  # fmt: skip
        Trainer(env, _config(64), tmp_path / "run")
    with pytest.raises(GatetraceError, match=r"Gymnasium's default is NextStep\)$"):
        Trainer(gym.vector.SyncVectorEnv([Reach] * 8), _config(64), tmp_path / "run")


def _wrapped_pair() -> gym.vector.VectorEnv:
    def make() -> gym.Env:
        return gym.wrappers.NormalizeReward(gym.wrappers.NormalizeObservation(Reach()))

    return gym.wrappers.vector.NormalizeReward(gym.vector.SyncVectorEnv([make] * 2))


@settings(max_examples=25, deadline=None)
@given(
    st.lists(st.floats(-1e6, 1e6, width=32), min_size=10, max_size=10),
    st.lists(st.floats(0.5, 1e6, width=32), min_size=10, max_size=10),
    st.floats(1e-4, 1e9),
    st.floats(-1e3, 1e3),
)
def test_the_statistics_come_back_as_they_were_stored(mean, var, count, running) -> None:
    from gatetrace.train.env_stats import (
        checked_statistics,
        env_statistics,
        restore_env_statistics,
    )

    env = _wrapped_pair()
    sub = env.env.envs[1]
    sub.env.obs_rms.mean = np.array(mean, np.float32)
    sub.env.obs_rms.var = np.array(var, np.float32)
    sub.env.obs_rms.count = count
    sub.discounted_reward = np.array([running])
    env.return_rms.var = np.float64(var[0])
    tensors, places = env_statistics(env)
    fresh = _wrapped_pair()
    restore_env_statistics(checked_statistics(fresh, tensors, places, "ckpt"))
    again, _ = env_statistics(fresh)
    assert again.keys() == tensors.keys()
    for k, v in tensors.items():
        assert again[k].dtype == v.dtype and torch.equal(again[k], v), k
    got = fresh.env.envs[1]
    assert got.env.obs_rms.mean.dtype == np.float32 and type(got.env.obs_rms.count) is float
