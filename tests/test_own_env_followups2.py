"""Follow-ups on own Gymnasium envs: success flags that hold text."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.errors import GatetraceError
from gatetrace.groups import GroupSpec
from gatetrace.policy import GroupGatedPolicy, policy_preset
from gatetrace.trace.env_rollout import rollout_env
from gatetrace.train.config import PPOConfig, RunConfig, TrainConfig
from gatetrace.train.toy import TOY_GROUPS, ReachVectorEnv
from gatetrace.train.trainer import Trainer

GROUPS = GroupSpec.from_sizes(("a", "b"), (2, 1))


class Ends(gym.vector.VectorEnv):
    """Two sub-envs, each terminating at step 2 with ``info["is_success"] = flags``."""

    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, flags: Any) -> None:
        self.num_envs, self.flags = 2, flags
        self.single_observation_space = gym.spaces.Box(-1, 1, (3,), np.float32)
        self.single_action_space = gym.spaces.MultiDiscrete([3, 3, 3])
        self.t = 0

    def reset(self, *, seed: int | None = None, options: Any = None):
        self.t = 0
        return np.zeros((2, 3), np.float32), {}

    def step(self, actions):
        self.t += 1
        end = np.full(2, self.t == 2)
        info = {"is_success": self.flags} if end.all() else {}
        return np.zeros((2, 3), np.float32), np.zeros(2), end, np.zeros(2, bool), info


def _policy() -> GroupGatedPolicy:
    torch.manual_seed(0)
    return GroupGatedPolicy(dataclasses.replace(policy_preset("cpu"), groups=GROUPS))


@pytest.mark.parametrize(
    "flags",
    [np.array(["no", "no"]), np.array(["False", "True"], dtype=object), ["yes", "no"]],
)
def test_an_is_success_of_text_is_one_error_not_every_episode_a_success(flags) -> None:
    # (NumPy reads any non-empty text as true: 'no' and 'False' were recorded as successes)
    with pytest.raises(GatetraceError, match=r"info\['is_success'\] must hold success flags"):
        rollout_env(_policy(), Ends(flags))


def test_flags_of_bools_numbers_and_none_still_read() -> None:
    tr = rollout_env(_policy(), Ends(np.array([None, True], dtype=object)))
    assert tr.outcomes() == {0: "failure", 1: "success"}
    tr = rollout_env(_policy(), Ends(np.array([1, 0])))
    assert tr.outcomes() == {0: "success", 1: "failure"}


def test_a_success_fn_returning_text_is_one_error() -> None:
    with pytest.raises(GatetraceError, match=r"what success_fn returned at step 1 must hold"):
        rollout_env(_policy(), Ends([True, True]), success_fn=lambda i, te, tr: ["no", "no"])


def test_the_trainer_refuses_an_is_success_of_text(tmp_path) -> None:
    class TextReach(ReachVectorEnv):
        def step(self, actions):
            obs, reward, term, trunc, infos = super().step(actions)
            infos["is_success"] = np.where(infos["is_success"], "yes", "no")
            return obs, reward, term, trunc, infos

    policy = policy_preset("cpu", groups=TOY_GROUPS).replace(
        embed_large=8, embed_small=4, gate_hidden=8, fusion_width=8, raw_width=8,
        trunk_width=8, lstm_hidden=8,
    )  # fmt: skip
    ppo = PPOConfig(buffer_size=64 * 8, batch_size=64, time_horizon=64, sequence_length=4)
    train = TrainConfig(total_steps=64 * 8, seed=0, export_onnx=False)
    trainer = Trainer(TextReach(8), RunConfig(policy, ppo, train), tmp_path / "run")
    with pytest.raises(GatetraceError, match=r"info\['is_success'\] must hold success flags"):
        trainer.train()


@pytest.mark.parametrize("value", [2.0, 0.5, -1.0, float("nan")])
def test_an_episode_start_other_than_0_or_1_is_one_error(value) -> None:
    # (the state is multiplied by 1 − episode_start: a 2, terminated + truncated as numbers,
    # negated it, and 0.5 halved it, without a word)
    policy = _policy()
    state = policy.initial_state(2)
    with pytest.raises(GatetraceError, match=r"episode_start must hold 1 .* or 0, got"):
        policy(torch.zeros(2, 3), state, torch.tensor([0.0, value]))
    with pytest.raises(GatetraceError, match=r"episode_start must hold 1 .* or 0, got"):
        policy(torch.zeros(4, 2, 3), state, torch.tensor([[1.0, 0.0]] * 3 + [[0.0, value]]))


_POLICY: dict[str, GroupGatedPolicy] = {}


@settings(max_examples=60, deadline=None)
@given(st.floats(width=32))
def test_an_episode_start_is_refused_exactly_when_it_is_not_0_or_1(value) -> None:
    policy = _POLICY.get("p") or _POLICY.setdefault("p", _policy())  # (one for all examples)
    start = torch.tensor([1.0, value], dtype=torch.float32)
    if value in (0.0, 1.0):
        policy(torch.zeros(2, 3), policy.initial_state(2), start)
    else:
        with pytest.raises(GatetraceError, match=r"episode_start must hold 1 .* or 0, got"):
            policy(torch.zeros(2, 3), policy.initial_state(2), start)


def test_episode_starts_of_bools_ints_and_floats_give_the_same_outputs() -> None:
    policy = _policy()
    state = policy.initial_state(2)
    obs = torch.randn(3, 2, 3, generator=torch.Generator().manual_seed(1))
    flags = torch.tensor([[True, True], [False, True], [True, False]])
    outs = [policy(obs, state, flags.to(t)) for t in (torch.bool, torch.int64, torch.float32)]
    for out in outs[1:]:
        assert torch.equal(out.logits, outs[0].logits) and torch.equal(out.value, outs[0].value)


def _run_config() -> RunConfig:
    policy = policy_preset("cpu", groups=TOY_GROUPS)
    return RunConfig(policy, PPOConfig(), TrainConfig(total_steps=64, export_onnx=False))


def test_a_run_config_takes_its_sections_to_dict_forms_and_refuses_other_kinds() -> None:
    # (a dict section was an AttributeError inside the trainer, after the env was made)
    c = _run_config()
    assert RunConfig(**c.to_dict()) == c
    assert RunConfig(c.policy.to_dict(), c.ppo, c.train) == c
    for field, value, needle in [
        ("policy", None, r"RunConfig policy must be a PolicyConfig .* got NoneType"),
        ("ppo", "cpu", r"RunConfig ppo must be a PPOConfig .* got str"),
        ("train", 5, r"RunConfig train must be a TrainConfig .* got int"),
        ("env", [1], r"RunConfig env must be a map"),
        ("preset", 3, r"RunConfig preset must be a name"),
        ("recipe", 1, r"RunConfig recipe must be a name or None"),
    ]:
        with pytest.raises(GatetraceError, match=needle):
            dataclasses.replace(c, **{field: value})


@pytest.mark.parametrize(
    ("config", "run_dir", "needle"),
    [
        (None, "run", r"the trainer's config must be a RunConfig.* got NoneType"),
        ("dict", "run", r"the trainer's config must be a RunConfig.* got dict"),
        ("ok", None, r"the trainer's run_dir must be a folder path, got None"),
        ("ok", "", r"the trainer's run_dir must be a folder path, got ''"),
    ],
)
def test_a_trainer_of_another_config_or_run_dir_is_one_error(
    tmp_path, monkeypatch, config, run_dir, needle
) -> None:
    monkeypatch.chdir(tmp_path)
    c = _run_config()
    config = {"ok": c, "dict": c.to_dict()}.get(config, config)
    with pytest.raises(GatetraceError, match=needle):
        Trainer(ReachVectorEnv(8), config, run_dir)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("nvec", [(1025,), (3,) * 65])
def test_a_policy_of_more_actions_than_a_trace_file_holds_is_refused_up_front(nvec) -> None:
    # (it trained and flew, and then write_traces refused its traces)
    with pytest.raises(GatetraceError, match=r"a trace file holds at most 64 axes of at most 1024"):
        policy_preset("cpu", groups=GROUPS).replace(action_nvec=nvec)


def test_the_largest_action_space_a_trace_holds_is_written_and_read(tmp_path) -> None:
    from gatetrace.trace import read_traces, write_traces

    class Wide(Ends):
        def __init__(self) -> None:
            super().__init__([True, False])
            self.single_action_space = gym.spaces.MultiDiscrete([1024])

    torch.manual_seed(0)
    config = policy_preset("cpu", groups=GROUPS).replace(action_nvec=(1024,))
    tr = rollout_env(GroupGatedPolicy(config), Wide())
    back = read_traces(write_traces(tmp_path / "wide.parquet", tr))
    assert back.meta.action_nvec == (1024,) and back.action_probs.shape == (4, 1, 1024)


def test_success_flags_of_nan_are_one_error_not_successes() -> None:
    # (NumPy reads NaN as true: every episode whose flag was NaN was counted a success)
    with pytest.raises(GatetraceError, match=r"info\['is_success'\] must hold .* got NaN"):
        rollout_env(_policy(), Ends(np.array([np.nan, 1.0])))
    with pytest.raises(GatetraceError, match=r"what success_fn returned .* got NaN"):
        rollout_env(_policy(), Ends([True, True]), success_fn=lambda i, te, tr: te * np.nan)
    tr = rollout_env(_policy(), Ends(np.array([0.0, 1.0])))
    assert tr.outcomes() == {0: "failure", 1: "success"}


@pytest.mark.parametrize("grad", [False, True])
def test_a_batch_of_no_rows_gives_outputs_of_no_rows(grad) -> None:
    # (a reshape of 0 elements to [0, -1] was torch's RuntimeError)
    policy = _policy()
    with torch.set_grad_enabled(grad):
        out = policy(torch.zeros(0, 3), policy.initial_state(0))
        seq = policy(torch.zeros(2, 0, 3), policy.initial_state(0), torch.zeros(2, 0))
    assert out.logits.shape == (0, 3, 3) and out.value.shape == (0,) and out.gates.shape == (0, 2)
    assert seq.logits.shape == (2, 0, 3, 3) and seq.state[0].shape == (1, 0, 64)


def test_a_sequence_of_no_steps_is_one_error() -> None:
    policy = _policy()
    with pytest.raises(GatetraceError, match=r"shape \(0, 2, 3\): .* needs T ≥ 1 steps"):
        policy(torch.zeros(0, 2, 3), policy.initial_state(2))


class _SomeComponents(gym.Env):
    """A reach of 3 steps whose step infos hold a reward component, except (``skip``) at step 2
    of the episodes seeded odd (a Gymnasium vector env fills those rows with zeros)."""

    observation_space = gym.spaces.Box(-1, 1, (3,), np.float32)
    action_space = gym.spaces.MultiDiscrete([3, 3, 3])
    skip = True

    def reset(self, *, seed: int | None = None, options: Any = None):
        super().reset(seed=seed)
        self.t, self.odd = 0, bool((seed or 0) % 2)
        return np.zeros(3, np.float32), {}

    def step(self, action):
        self.t += 1
        gap = self.skip and self.odd and self.t == 2
        info: dict[str, Any] = {"is_success": self.t == 3}
        if not gap:
            info["reward_components"] = np.array([1.5])
        return np.zeros(3, np.float32), 1.5, self.t == 3, False, info


class _AllComponents(_SomeComponents):
    skip = False


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_a_reward_component_missing_from_a_recording_row_is_one_error(mode) -> None:
    # (Gymnasium's zeros in the rows of the sub-envs that gave none were recorded as the env's)
    autoreset = gym.vector.AutoresetMode(mode)
    env = gym.vector.SyncVectorEnv([_SomeComponents] * 2, autoreset_mode=autoreset)
    with pytest.raises(
        GatetraceError,
        match=r"gave no info\['reward_components'\] for trajectory 1 at step 1 ",
    ):
        rollout_env(_policy(), env, seed=0, component_names=("bonus",))
    env = gym.vector.SyncVectorEnv([_AllComponents] * 2, autoreset_mode=autoreset)
    tr = rollout_env(_policy(), env, seed=0, component_names=("bonus",))
    assert tr.n_rows == 6 and (tr.reward_components["bonus"] == 1.5).all()


class TextEnds(Ends):
    """Ends whose terminated (or truncated) flags are ``flags`` at every step (SameStep, as
    the trainer takes; the flags are refused before anything reads the ending rows)."""

    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}

    def __init__(self, flags: Any, which: str) -> None:
        super().__init__([True, True])
        self.end_flags, self.which = flags, which

    def step(self, actions):
        obs, reward, term, trunc, info = super().step(actions)
        if self.which == "terminated":
            return obs, reward, self.end_flags, trunc, info
        return obs, reward, term, self.end_flags, info


@pytest.mark.parametrize("which", ["terminated", "truncated"])
@pytest.mark.parametrize(
    "flags", [np.array(["False", "False"]), np.array([float("nan"), 0.0])], ids=["text", "nan"]
)
def test_end_flags_of_text_or_nan_are_one_error_not_every_episode_ended(
    tmp_path, which, flags
) -> None:
    # (NumPy reads 'False' and NaN as true: every sub-env's episode was taken for ended at the
    # first step, in the rollout as in the trainer)
    match = rf"the env's {which} at step 0 must hold episode-end flags"
    with pytest.raises(GatetraceError, match=match):
        rollout_env(_policy(), TextEnds(flags, which))
    ppo = PPOConfig(buffer_size=16, batch_size=8, time_horizon=8, sequence_length=4)
    net = dataclasses.replace(policy_preset("cpu"), groups=GROUPS)
    train = TrainConfig(total_steps=16, seed=0, export_onnx=False)
    trainer = Trainer(TextEnds(flags, which), RunConfig(net, ppo, train), tmp_path / "run")
    with pytest.raises(GatetraceError, match=r"the env's \w+ .*must hold episode-end flags"):
        trainer.train()


def test_end_flags_of_numbers_still_read() -> None:
    with pytest.warns(UserWarning, match="counts no episode as a success"):
        tr = rollout_env(_policy(), TextEnds(np.array([0.0, 1.0]), "terminated"), max_steps=5)
    assert tr.outcomes()[1] == "failure" and len(range(*tr.slices()[1].indices(10**9))) == 1
