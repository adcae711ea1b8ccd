"""Training follow-ups: the env's MultiDiscrete action start recorded and checked on resume."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from gatetrace.errors import GatetraceError
from gatetrace.train import checkpoint as ckpt
from gatetrace.train.config import RunConfig, TrainConfig
from gatetrace.train.toy import ReachVectorEnv
from gatetrace.train.trainer import Trainer
from test_train import SMALL_POLICY, SMALL_PPO

torch.set_num_threads(1)


def _config(total_steps: int = 64, onnx: bool = False) -> RunConfig:
    train = TrainConfig(
        total_steps=total_steps, seed=3, summary_freq=64, checkpoint_interval=64,
        export_onnx=onnx,
    )  # fmt: skip
    return RunConfig(SMALL_POLICY, SMALL_PPO, train, preset="test")


def _shifted(start: int):
    class Shifted(ReachVectorEnv):  # the same task, its actions written start … start + 2
        def __init__(self, n: int) -> None:
            super().__init__(n)
            self.single_action_space = gym.spaces.MultiDiscrete([3, 3, 3], start=[start] * 3)
            self.action_space = gym.vector.utils.batch_space(self.single_action_space, n)

        def step(self, actions):
            return super().step(np.asarray(actions) - start)

    return Shifted


def test_the_action_start_is_recorded_in_config_model_and_onnx(tmp_path) -> None:
    # (before, a run on an env whose actions start at −1 recorded nothing of it: an ONNX user
    # could not know that the env got the choices − 1)
    onnx = pytest.importorskip("onnx")
    Trainer(_shifted(-1)(8), _config(onnx=True), tmp_path / "run").train()
    run = tmp_path / "run"
    assert json.loads((run / "config.json").read_text())["action_start"] == [-1, -1, -1]
    assert ckpt.recorded_run(run / "model.safetensors")["action_start"] == [-1, -1, -1]
    props = {p.key: p.value for p in onnx.load(str(run / "model.onnx")).metadata_props}
    assert json.loads(props["action_start"]) == [-1, -1, -1]
    assert json.loads(props["action_nvec"]) == [3, 3, 3]


def test_a_resume_on_an_env_of_another_action_start_is_refused(tmp_path) -> None:
    # (before, it resumed: the policy's choices became other actions, with no word)
    Trainer(_shifted(-1)(8), _config(), tmp_path / "run").train()
    latest = ckpt.latest_checkpoint(tmp_path / "run")
    other = Trainer(ReachVectorEnv(8), _config(128), tmp_path / "run")
    before = {k: v.clone() for k, v in other.policy.state_dict().items()}
    with pytest.raises(
        GatetraceError, match=r"actions start at \[-1, -1, -1\], this env's start at \[0, 0, 0\]"
    ):
        other.load_checkpoint(latest)
    assert all(torch.equal(v, other.policy.state_dict()[k]) for k, v in before.items())
    same = Trainer(_shifted(-1)(8), _config(128), tmp_path / "run")
    same.load_checkpoint(latest)  # the same start resumes
    assert same.train()["env_steps"] == 128


def test_a_checkpoint_without_a_recorded_start_resumes_on_any_start(tmp_path) -> None:
    # checkpoints of versions that did not record the start, which added it all the same:
    # theirs is unknown, so not checked (a run of one on an env starting at −1 resumes)
    Trainer(_shifted(-1)(8), _config(), tmp_path / "run").train()
    latest = ckpt.latest_checkpoint(tmp_path / "run")
    tensors, meta = ckpt.read_file(latest, ckpt.CHECKPOINT_FORMAT)
    del meta["action_start"]
    ckpt.write_file(latest, tensors, ckpt.CHECKPOINT_FORMAT, meta)
    resumed = Trainer(_shifted(-1)(8), _config(128), tmp_path / "run")
    resumed.load_checkpoint(latest)
    assert resumed.env_steps == 64


@pytest.mark.parametrize("bad", [[-1, -1], "-1", [-1, -1, 0.5], [True, 0, 0]])
def test_export_onnx_refuses_an_action_start_of_another_length_or_kind(tmp_path, bad) -> None:
    from gatetrace.policy.export import export_onnx
    from gatetrace.policy.network import GroupGatedPolicy

    with pytest.raises(GatetraceError, match=r"^export_onnx action_start must be 3 whole numbers"):
        export_onnx(GroupGatedPolicy(SMALL_POLICY), tmp_path / "m.onnx", action_start=bad)
    assert not (tmp_path / "m.onnx").exists()


def test_a_resume_whose_end_is_below_the_checkpoints_steps_is_refused(tmp_path) -> None:
    # (the Python resume went on: it trained no further and wrote a config.json whose end,
    # 64, was before the 128 steps its model had done; gatetrace train --resume refused it)
    Trainer(ReachVectorEnv(8), _config(128), tmp_path / "run").train()
    latest = ckpt.latest_checkpoint(tmp_path / "run")
    before = (tmp_path / "run" / "config.json").read_text()
    short = Trainer(ReachVectorEnv(8), _config(64), tmp_path / "run")
    with pytest.raises(
        GatetraceError, match=r"^train total_steps 64 is below the 128 environment steps .*ckpt_"
    ):
        short.load_checkpoint(latest)
    assert short.env_steps == 0 and (tmp_path / "run" / "config.json").read_text() == before
    at_end = Trainer(ReachVectorEnv(8), _config(128), tmp_path / "run")
    at_end.load_checkpoint(latest)  # the end itself: the run finished at its checkpoint
    assert at_end.train()["env_steps"] == 128


def test_steps_per_second_leaves_the_greedy_evaluations_out(tmp_path, monkeypatch) -> None:
    # a clock that moves 1 s per rollout and 100 s per greedy evaluation, and not otherwise:
    # each period's rate is then 64 env steps / 1 s (before, a row's rate held the previous
    # row's evaluation, 64 / 101, but the first row's, which had none before it)
    import types

    from gatetrace.train import trainer as trainer_module

    clock = [0.0]
    monkeypatch.setattr(
        trainer_module, "time", types.SimpleNamespace(perf_counter=lambda: clock[0])
    )
    c = _config(192)
    config = RunConfig(c.policy, c.ppo, c.train.replace(eval_episodes=4), preset="test")
    t = Trainer(ReachVectorEnv(8), config, tmp_path / "run", eval_env=ReachVectorEnv(4))
    collect, evaluate = t.collect, t.evaluate

    def slow_collect() -> None:
        clock[0] += 1.0
        collect()

    def slow_evaluate(*args):
        clock[0] += 100.0
        return evaluate(*args)

    monkeypatch.setattr(t, "collect", slow_collect)
    monkeypatch.setattr(t, "evaluate", slow_evaluate)
    summary = t.train()
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    rate = header.index("Performance/Steps Per Second")
    wall = header.index("wall_time_s")
    assert [float(r.split(",")[rate]) for r in rows[1:]] == [64.0, 64.0, 64.0]
    # the wall time holds every evaluation: each row's own shows in the next row's
    assert [float(r.split(",")[wall]) for r in rows[1:]] == [1.0, 102.0, 203.0]
    assert summary["steps_per_second_last_piece"] == 64.0
    assert summary["wall_time_s"] == 303.0
