"""The trainer against SPEC §6: ML-Agents' PPO defaults and what ML-Agents does with them
(schedules, value clipping, advantage standardisation, no gradient clip), the logged tag
names and the paper's convergence criterion."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from gatetrace.errors import GatetraceError
from gatetrace.train.config import PPOConfig, RunConfig, TrainConfig, ppo_preset
from gatetrace.train.metrics import METRIC_COLUMNS, cumulative_convergence_episode
from gatetrace.train.toy import ReachVectorEnv
from gatetrace.train.trainer import Trainer
from test_train import SMALL_POLICY, SMALL_PPO

torch.set_num_threads(1)

# 8 envs × 8 steps; minibatches of 32 samples = 8 sequences of 4; 16 sequences per buffer
POLICY, PPO = SMALL_POLICY, SMALL_PPO


def _trainer(tmp_path, ppo: PPOConfig = PPO) -> Trainer:
    train = TrainConfig(total_steps=256, seed=1, export_onnx=False)
    config = RunConfig(POLICY, ppo, train, preset="test")
    trainer = Trainer(ReachVectorEnv(ppo.num_envs), config, tmp_path / "run")
    trainer._start_segment()
    return trainer


def test_the_paper_preset_is_mlagents_ppo() -> None:
    paper = ppo_preset("paper")
    assert paper == PPOConfig()
    # ML-Agents decays the learning rate, ε and β linearly, clips the value estimate by ε,
    # weighs the value loss by 0.5, standardises the advantages and clips no gradient
    assert (paper.learning_rate_schedule, paper.beta_schedule, paper.epsilon_schedule) == (
        "linear", "linear", "linear")  # fmt: skip
    assert paper.value_clip and paper.value_coef == 0.5 and paper.normalize_advantages
    assert paper.max_grad_norm is None and paper.critic_warmup_steps == 0
    # the cpu preset (the shipped pretrained policies') keeps its clip of the gradient norm
    assert ppo_preset("cpu").max_grad_norm == 0.5


def test_a_stored_gradient_clip_or_its_null_is_the_one_a_run_resumes_with() -> None:
    # a run's config.json keeps its clip: one of the paper preset from before it lost its
    # 0.5 resumes clipping at 0.5, one of null without a clip, through JSON both ways
    for clip in (0.5, None):
        stored = RunConfig(POLICY, ppo_preset("paper").replace(max_grad_norm=clip), TrainConfig())
        text = json.dumps(stored.to_dict())
        assert f'"max_grad_norm": {json.dumps(clip)}' in text
        assert RunConfig.from_dict(json.loads(text)).ppo.max_grad_norm == clip
    # 0 or infinity, as one might ask for no clip, is refused saying that null is how
    for bad in (0.0, math.inf):
        with pytest.raises(GatetraceError, match=r"max_grad_norm .* or be null for no clip"):
            PPOConfig(max_grad_norm=bad)


def test_an_update_uses_the_decayed_settings_over_num_epoch_passes_of_whole_sequences(
    tmp_path, monkeypatch
) -> None:
    t = _trainer(tmp_path)
    calls: list[tuple[list[int], float, float]] = []
    real = t.minibatch_loss

    def spy(seqs, mb, eps, beta):
        calls.append((mb.tolist(), eps, beta))
        return real(seqs, mb, eps, beta)

    monkeypatch.setattr(t, "minibatch_loss", spy)
    clips: list[float] = []
    real_clip = torch.nn.utils.clip_grad_norm_
    monkeypatch.setattr(
        torch.nn.utils, "clip_grad_norm_", lambda p, n: clips.append(n) or real_clip(p, n)
    )
    t.collect()
    t.update()
    # 3 epochs × 64 / 32 minibatches; every epoch draws each of the 16 sequences once
    assert len(calls) == 6 and all(len(mb) == 8 for mb, _, _ in calls)
    for e in range(3):
        assert sorted(calls[2 * e][0] + calls[2 * e + 1][0]) == list(range(16))
    # the first update decays at 64 of 256 steps: ε = 0.1 + 0.1·0.75 = 0.175 (the ratio's and
    # the value estimate's clip), β = 1e-5 + (5e-3 − 1e-5)·0.75 = 0.0037525,
    # learning rate 1e-10 + (3e-4 − 1e-10)·0.75
    assert all(
        eps == pytest.approx(0.175) and beta == pytest.approx(0.0037525) for _, eps, beta in calls
    )
    assert t.optimizer.param_groups[0]["lr"] == pytest.approx(2.25e-4 + 0.25e-10)
    assert clips == []  # ML-Agents clips no gradient
    clipped = _trainer(tmp_path / "b", PPO.replace(max_grad_norm=0.5))
    clipped.collect()
    clipped.update()
    assert clips == [0.5] * 6


def test_advantages_are_standardised_over_the_buffer_as_mlagents_does(tmp_path) -> None:
    # ML-Agents: (A − mean) / (std + 1e-10) over the whole buffer, NumPy's (population) std
    t = _trainer(tmp_path)
    t.collect()
    adv = t.sequences().adv
    assert adv.numel() == 64
    assert float(adv.mean()) == pytest.approx(0.0, abs=1e-6)
    assert float(adv.square().mean()) == pytest.approx(1.0, abs=1e-5)  # (63/64 with n − 1)


def test_the_metrics_columns_are_mlagents_tag_names() -> None:
    assert METRIC_COLUMNS == (
        "step", "episodes", "wall_time_s", "Environment/Cumulative Reward",
        "Environment/Episode Length", "Losses/Value Loss", "Losses/Policy Loss",
        "Policy/Entropy", "Policy/Learning Rate", "Success/Cumulative Rate",
        "Success/Rolling Rate", "Performance/Steps Per Second",
    )  # fmt: skip


def test_convergence_is_the_cumulative_rate_staying_above_95_percent() -> None:
    train = TrainConfig()
    assert (train.success_threshold, train.rolling_window) == (0.95, 100)
    # one failure, then successes: the cumulative rate (n − 1)/n is above 0.95 from n = 21 on
    # (19/20 at n = 20 is 0.95, not above)
    outcomes = np.array([False] + [True] * 20)
    assert cumulative_convergence_episode(outcomes, train.success_threshold) == 21
    assert cumulative_convergence_episode(outcomes[:20], train.success_threshold) is None
