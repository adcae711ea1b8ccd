"""Own envs: success at a time limit, Gymnasium's info masks, an unwrapped SB3 model given to
``rollout_env``, and the run folder of a trainer that fails at its first step."""

from __future__ import annotations

import warnings
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch

from gatetrace.errors import GatetraceError
from gatetrace.groups import GroupSpec
from gatetrace.policy import GroupGatedPolicy, policy_preset
from gatetrace.trace.env_rollout import rollout_env
from gatetrace.train import checkpoint as ckpt
from gatetrace.train.config import PPOConfig, RunConfig, TrainConfig
from gatetrace.train.trainer import Trainer

GROUPS = GroupSpec.from_sizes(("goal", "speed", "clock"), (2, 3, 1))
SMALL = dict(  # a small network: the tests are about the env's outputs, not the learning
    embed_large=8, embed_small=4, gate_hidden=8, fusion_width=16, raw_width=16, trunk_width=16,
    lstm_hidden=8,
)  # fmt: skip


def policy() -> GroupGatedPolicy:
    torch.manual_seed(0)
    return GroupGatedPolicy(
        policy_preset("cpu", groups=GROUPS).replace(action_nvec=(3, 3), **SMALL)
    )


def run_config(n: int, updates: int = 1, **train: Any) -> RunConfig:
    ppo = PPOConfig(buffer_size=8 * n, batch_size=8, time_horizon=8, sequence_length=4)
    net = policy_preset("cpu", groups=GROUPS).replace(action_nvec=(3, 3), **SMALL)
    steps = 8 * n * updates
    cfg = TrainConfig(
        total_steps=steps, seed=0, threads=1, summary_freq=8 * n, export_onnx=False, **train
    )
    return RunConfig(net, ppo, cfg)


def one_error(fn: Any, match: str) -> str:
    """The message of the one GatetraceError ``fn()`` raises: one line, matching ``match``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (Gymnasium's own warnings of such an env)
        with pytest.raises(GatetraceError, match=match) as err:
            fn()
    text = str(err.value)
    assert "\n" not in text, text
    return text


class Task(gym.Env):
    """Episodes of ``length`` steps that terminate (``cut=False``) or run on until a time limit
    cuts them; every step's info says ``is_success`` (``success``)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}
    observation_space = gym.spaces.Box(-1, 1, (6,), np.float32)
    action_space = gym.spaces.MultiDiscrete([3, 3])

    def __init__(self, success: bool, cut: bool, length: int = 3) -> None:
        self.success, self.cut, self.length = success, cut, length

    def reset(self, *, seed: int | None = None, options: Any = None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(6, np.float32), {}

    def step(self, action):
        self.t += 1
        ended = self.t >= self.length and not self.cut
        return np.full(6, 0.1 * self.t, np.float32), 1.0, ended, False, {"is_success": self.success}


#: (success, cut by a time limit) of each sub-env, and the outcome its episodes get
KINDS = [((True, True), "success"), ((False, True), "timeout"), ((True, False), "success"),
         ((False, False), "failure")]  # fmt: skip


def tasks(mode: str = "SameStep") -> gym.vector.SyncVectorEnv:
    def make(success: bool, cut: bool):
        return lambda: gym.wrappers.TimeLimit(Task(success, cut), 3)

    return gym.vector.SyncVectorEnv([make(*k) for k, _ in KINDS], autoreset_mode=mode)


@pytest.mark.parametrize("mode", ["SameStep", "NextStep"])
def test_is_success_at_a_time_limit_is_a_success_in_the_trainer_its_evaluation_and_traces(
    tmp_path, mode
):
    """One rule, SB3's (its Monitor reads is_success at the episode's end, whatever ended it):
    an episode whose ending step says is_success succeeds, cut by a time limit or not; one cut
    otherwise is a timeout. The trainer counted such an episode a success, while rollout_env
    recorded it as a timeout."""
    want = {i: outcome for i, (_, outcome) in enumerate(KINDS)}
    assert rollout_env(policy(), tasks(mode)).outcomes() == want
    rate = np.mean([o == "success" for o in want.values()])
    if mode == "SameStep":  # (the trainer's mode)
        config = run_config(4, eval_episodes=4)
        trainer = Trainer(tasks(), config, tmp_path, eval_env=tasks())
        summary = trainer.train()
        assert summary["episodes"] == 8  # (2 × 3 steps of each sub-env's 8)
        assert summary["success_cumulative_rate"] == pytest.approx(rate)
        assert trainer.evaluate() == pytest.approx(rate)


class Spotty(gym.Env):
    """Sub-env ``k``: episodes of ``3 + k`` steps whose step ``t``'s info gives a position
    ``[k, t, 0.5]`` and a wind ``[t, -k, 0]`` only where ``t + k`` is even (the wind also at the
    ending step); the reset's info gives a position too, the next episode's start."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}
    observation_space = gym.spaces.Box(-1, 1, (6,), np.float32)
    action_space = gym.spaces.MultiDiscrete([3, 3])

    def __init__(self, k: int) -> None:
        self.k = k

    def reset(self, *, seed: int | None = None, options: Any = None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(6, np.float32), {"position": np.array([9.0, 9.0, 9.0])}

    def step(self, action):
        self.t += 1
        end = self.t >= 3 + self.k
        info: dict[str, Any] = {"is_success": True}
        if (self.t + self.k) % 2 == 0:
            info["position"] = np.array([self.k, self.t, 0.5])
        if (self.t + self.k) % 2 == 0 or end:
            info["wind"] = np.array([self.t, -self.k, 0.0])
        return np.zeros(6, np.float32), 0.0, end, False, info


@pytest.mark.parametrize("mode", ["SameStep", "NextStep"])
def test_the_rows_a_sub_env_left_out_of_its_info_are_nan_as_gymnasiums_masks_say(mode):
    """A vector env stacks its sub-envs' infos with zeros where one gave no such key, marking
    the rows that hold it in info['_position'] (info['_wind']): those rows are NaN in the
    traces, in both autoreset modes (before, the zeros were recorded as a position, and in
    SameStep an ending step without a position took the next episode's start)."""
    n = 3
    env = gym.vector.SyncVectorEnv([lambda k=k: Spotty(k) for k in range(n)], autoreset_mode=mode)
    tr = rollout_env(policy(), env)
    for k, rows in tr.slices().items():
        t = np.arange(1, 3 + k + 1)  # (the steps of sub-env k's episode)
        given = (t + k) % 2 == 0
        pos = np.where(given[:, None], np.stack([np.full(t.size, k), t, np.full(t.size, 0.5)], 1),
                       np.nan)  # fmt: skip
        np.testing.assert_array_equal(tr.position[rows], pos)
        given_wind = given | (t == t[-1])
        wind = np.stack([t, np.full(t.size, -k), np.zeros(t.size)], 1).astype(float)
        wind[~given_wind] = np.nan
        np.testing.assert_array_equal(tr.wind_local[rows], wind)
        assert np.isnan(tr.wind_global[rows]).all()


class Masked(gym.vector.VectorEnv):
    """A vector env of one's own of one-step episodes whose info gives a position and the mask
    ``mask`` of its rows."""

    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, mask: Any, n: int = 2) -> None:
        self.num_envs, self.mask = n, mask
        self.single_observation_space = gym.spaces.Box(-1, 1, (6,), np.float32)
        self.single_action_space = gym.spaces.MultiDiscrete([3, 3])
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, n)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, n)

    def reset(self, *, seed: int | None = None, options: Any = None):
        return np.zeros((self.num_envs, 6), np.float32), {}

    def step(self, actions):
        n = self.num_envs
        info = {"position": np.ones((n, 3)), "_position": self.mask, "is_success": np.ones(n, bool)}
        return np.zeros((n, 6), np.float32), np.zeros(n), np.ones(n, bool), np.zeros(n, bool), info


@pytest.mark.parametrize(
    ("mask", "got"),
    [(np.array([True]), r"shape \(1,\) of bool"), (np.array([1, 0]), r"shape \(2,\) of int64"),
     ("yes", r"shape \(\) of <U3")],
)  # fmt: skip
def test_a_mask_of_another_form_than_gymnasiums_is_one_error(mask, got):
    """A mask that is not one flag per sub-env does not say which rows hold the key: one error
    naming it, not a guess."""
    position = rollout_env(policy(), Masked(np.array([True, False]))).position  # (1 row each)
    assert (position[0] == 1.0).all() and np.isnan(position[1]).all()
    one_error(
        lambda: rollout_env(policy(), Masked(mask)),
        rf"^the env's info\['_position'\] must be Gymnasium's mask .*\[2\] flags, got {got}$",
    )


def test_an_unwrapped_sb3_model_is_named_with_the_wrapper_that_records_it():
    """An SB3 model (or its policy) given as the policy is named, with Sb3Policy, the wrapper
    that records it (it said the policy "has no config.groups")."""
    sb3 = pytest.importorskip("stable_baselines3")
    contrib = pytest.importorskip("sb3_contrib")
    from gatetrace.policy.sb3 import GroupGatedExtractor, Sb3Policy

    env = gym.vector.SyncVectorEnv([lambda: Task(True, False)] * 2)
    config = policy_preset("cpu", groups=GROUPS)
    kwargs = {"features_extractor_class": GroupGatedExtractor,
              "features_extractor_kwargs": {"config": config}}  # fmt: skip
    for algo, name in ((sb3.PPO, "PPO"), (contrib.RecurrentPPO, "RecurrentPPO")):
        kind = "MlpLstmPolicy" if name == "RecurrentPPO" else "MlpPolicy"
        model = algo(kind, Task(True, False), n_steps=8, batch_size=8, policy_kwargs=kwargs,
                     device="cpu")  # fmt: skip
        for given, what in ((model, "a Stable-Baselines3 model"),
                            (model.policy, "the policy of a Stable-Baselines3 model")):  # fmt: skip
            one_error(
                lambda given=given: rollout_env(given, env),
                rf"^the policy is {what} \({type(given).__name__}\), not a gatetrace policy: "
                r"pass gatetrace\.policy\.sb3\.Sb3Policy\(model\)",
            )
        assert rollout_env(Sb3Policy(model), env).n_rows == 6  # (what it says to do works)


class Broken(gym.Env):
    """Episodes of 3 steps whose observations turn NaN from env step ``at`` on (counted over
    all episodes)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}
    observation_space = gym.spaces.Box(-1, 1, (6,), np.float32)
    action_space = gym.spaces.MultiDiscrete([3, 3])

    def __init__(self, at: int) -> None:
        self.at, self.steps = at, 0

    def reset(self, *, seed: int | None = None, options: Any = None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(6, np.float32), {}

    def step(self, action):
        self.t += 1
        self.steps += 1
        obs = np.full(6, np.nan if self.steps >= self.at else 0.0, np.float32)
        return obs, 0.0, self.t >= 3, False, {"is_success": False}


def broken(at: int) -> gym.vector.SyncVectorEnv:
    return gym.vector.SyncVectorEnv([lambda: Broken(at)] * 2, autoreset_mode="SameStep")


def test_a_run_that_fails_at_its_first_step_leaves_no_folder_it_made(tmp_path):
    """Bad env output at the first step: the run folder the trainer made (with the folders
    above it) goes, since it holds nothing to resume (before, its config.json and TensorBoard
    events stayed); a folder that was there before stays, and so does a run with checkpoints."""
    new = tmp_path / "new" / "run"
    one_error(lambda: Trainer(broken(1), run_config(2), new).train(), "at env step 0 of sub-env")
    assert not (tmp_path / "new").exists()
    there = tmp_path / "there"
    there.mkdir()
    (there / "notes.txt").write_text("mine")
    one_error(lambda: Trainer(broken(1), run_config(2), there).train(), "at env step 0 of sub")
    assert (there / "notes.txt").read_text() == "mine"
    # two updates with a checkpoint after the first; the env breaks in the second
    saved = tmp_path / "saved"
    config = run_config(2, updates=2, checkpoint_interval=16)
    one_error(lambda: Trainer(broken(9), config, saved).train(), "at env step 16 of sub-env")
    assert len(ckpt.checkpoint_files(saved)) == 1 and (saved / "config.json").is_file()
    # no checkpoint yet, but an update made: its metrics tell what happened, and stay
    logged = tmp_path / "logged"
    config = run_config(2, updates=2, checkpoint_interval=10_000)
    one_error(lambda: Trainer(broken(9), config, logged).train(), r"at env step 1\d of sub-env")
    assert not ckpt.checkpoint_files(logged) and (logged / "metrics.csv").is_file()


class NanUrban(gym.vector.VectorEnv):
    """The urban drone's spaces (16 entries, MultiDiscrete([3, 3, 3])), SameStep, whose first
    step gives sub-env 1 a NaN observation: bad env output at the first step, without the
    minutes of an urban env's wind solve."""

    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}

    def __init__(self, n: int) -> None:
        self.num_envs = n
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (16,), np.float32)
        self.single_action_space = gym.spaces.MultiDiscrete([3, 3, 3])
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, n)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, n)

    def reset(self, *, seed: int | None = None, options: Any = None):
        return np.zeros((self.num_envs, 16), np.float32), {}

    def step(self, actions):
        n = self.num_envs
        obs = np.zeros((n, 16), np.float32)
        obs[1, 2] = np.nan
        return obs, np.zeros(n), np.zeros(n, bool), np.zeros(n, bool), {}


def test_gatetrace_train_that_fails_at_its_first_step_leaves_no_run_folder(
    tmp_path, capsys, monkeypatch
):
    """The CLI makes the run folder before the trainer: on an error at the first step it goes
    too (before, a folder of config.json and tb/ stayed), with exit status 2 and one line."""
    from gatetrace.cli import main

    monkeypatch.setattr("gatetrace.train.run.make_vector_env", lambda _cfg, n: NanUrban(n))
    out = tmp_path / "runs" / "r"
    args = ["--env-preset", "small", "--total-steps", "4096", "--no-progress"]
    assert main(["train", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert "at env step 0 of sub-env 1" in err and "Traceback" not in err
    assert err.count("\n") == 1, err
    assert not (tmp_path / "runs").exists()
