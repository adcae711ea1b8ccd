"""Follow-ups on the PPO maths as the trainer runs it: the time-limit bootstrap inside GAE, the
stored LSTM states of the sequences, and the checks of the PPO settings."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gatetrace.errors import GatetraceError
from gatetrace.policy import PolicyConfig
from gatetrace.policy import distributions as dist
from gatetrace.train.config import PPOConfig, RunConfig, TrainConfig
from gatetrace.train.toy import ReachVectorEnv
from gatetrace.train.trainer import Trainer
from test_train import SMALL_POLICY

torch.set_num_threads(1)

# 4 envs × 16 steps, sequences of 4: 16 sequences, 4 chunks per env
PPO = PPOConfig(buffer_size=64, batch_size=32, time_horizon=16, sequence_length=4)


class _Logged(ReachVectorEnv):
    """The reach task that keeps each step's reward, end flags and final_obs."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.log: list[tuple[np.ndarray, ...]] = []

    def step(self, actions):
        obs, reward, terminated, truncated, infos = super().step(actions)
        final = np.array(infos["final_obs"], dtype=np.float32)
        self.log.append((reward.copy(), terminated.copy(), truncated.copy(), final))
        return obs, reward, terminated, truncated, infos


def _trainer(
    tmp_path, env: ReachVectorEnv, ppo: PPOConfig = PPO, policy: PolicyConfig = SMALL_POLICY
) -> Trainer:
    train = TrainConfig(total_steps=256, seed=5, export_onnx=False)
    trainer = Trainer(env, RunConfig(policy, ppo, train, preset="test"), tmp_path / "run")
    trainer._start_segment()
    return trainer


def test_a_time_limit_bootstraps_from_the_final_observation_and_a_termination_does_not(
    tmp_path,
) -> None:
    # episodes of 5 steps: time limits inside the rollout of 16, and (rarely) reached targets
    env = _Logged(4, max_steps=5)
    t = _trainer(tmp_path, env)
    t.collect()
    b = t.buf
    cuts = ends = 0
    state = (b.h0[0].clone(), b.c0[0].clone())
    with torch.no_grad():
        for s, (reward, terminated, truncated, final) in enumerate(env.log):
            # the LSTM state after the step's observation, by stepping the stored rollout again
            state = t.policy(b.obs[s], state, b.starts[s]).state
            cut = truncated & ~terminated
            want = torch.from_numpy(reward.astype(np.float32))
            if cut.any():
                v = t.policy(torch.from_numpy(final), state).value
                want = want + PPO.gamma * v * torch.from_numpy(cut.astype(np.float32))
            torch.testing.assert_close(b.rewards[s], want, rtol=0, atol=1e-6)
            assert torch.equal(b.dones[s], torch.from_numpy((terminated | truncated) * 1.0).float())
            cuts += int(cut.sum())
            ends += int((terminated | truncated).sum())
    assert cuts >= 8 and ends >= cuts  # (3 cuts per env in 16 steps of 5-step episodes)


def test_gae_of_the_rollout_stops_at_every_ending_and_bootstraps_its_last_step(tmp_path) -> None:
    env = _Logged(4, max_steps=5)
    t = _trainer(tmp_path, env, PPO.replace(normalize_advantages=False))
    t.collect()
    b, g, lam = t.buf, PPO.gamma, PPO.lambd
    # by hand, one env and step at a time (the buffer's rewards hold the time limits' bootstrap)
    want = np.zeros((16, 4))
    for e in range(4):
        next_adv, next_v = 0.0, float(t.last_value[e])
        for s in range(15, -1, -1):
            keep = 1.0 - float(b.dones[s, e])
            delta = float(b.rewards[s, e]) + g * keep * next_v - float(b.values[s, e])
            next_adv = delta + g * lam * keep * next_adv
            want[s, e], next_v = next_adv, float(b.values[s, e])
    seqs = t.sequences()
    # sequence chunk · N + env holds the chunk's 4 steps of that env
    for chunk in range(4):
        for e in range(4):
            got = seqs.adv[:, chunk * 4 + e].double().numpy()
            np.testing.assert_allclose(got, want[chunk * 4 : chunk * 4 + 4, e], atol=1e-5)
            np.testing.assert_allclose(
                seqs.ret[:, chunk * 4 + e].double().numpy(),
                want[chunk * 4 : chunk * 4 + 4, e] + b.values[chunk * 4 : chunk * 4 + 4, e].numpy(),
                atol=1e-5,
            )


@pytest.mark.parametrize("layers", [1, 2])
def test_the_sequences_replay_the_rollout_from_their_stored_states(tmp_path, layers) -> None:
    # before any gradient step the update's forward over the stored sequences gives the
    # rollout's own log-probabilities and values: ratio 1, resets where episodes began (the
    # stored states of every layer in the sequences' order, chunk · N + env)
    t = _trainer(tmp_path, _Logged(4, max_steps=5), policy=SMALL_POLICY.replace(lstm_layers=layers))
    t.collect()
    seqs = t.sequences()
    assert bool(seqs.starts.any()) and not bool(seqs.starts.all())
    with torch.no_grad():
        out = t.policy(seqs.obs, (seqs.h0, seqs.c0), seqs.starts)
    torch.testing.assert_close(dist.log_prob(out.logits, seqs.actions), seqs.old_logp)
    torch.testing.assert_close(out.value, seqs.old_v)
    # a state that is not the stored one gives other log-probabilities where no episode began
    with torch.no_grad():
        cold = t.policy(seqs.obs, t.policy.initial_state(seqs.obs.shape[1]), seqs.starts)
    moved = (dist.log_prob(cold.logits, seqs.actions) - seqs.old_logp).abs()
    assert float(moved[0][~seqs.starts[0]].max()) > 1e-6


@pytest.mark.parametrize(("length", "horizon"), [(128, 64), (17, 16)])
def test_a_sequence_longer_than_the_time_horizon_names_the_time_horizon(length, horizon) -> None:
    # (it read "must be an integer in [1, 64]", the bound not named)
    with pytest.raises(GatetraceError) as info:
        PPOConfig(time_horizon=horizon, sequence_length=length, buffer_size=horizon * 16)
    assert str(info.value) == (
        f"ppo sequence_length ({length}) must be at most time_horizon ({horizon}) and divide "
        "it: a sequence is cut from one env's rollout"
    )
    for bad in (0, -1, 1.5, True):  # the rest as before
        with pytest.raises(GatetraceError, match="ppo sequence_length must be an integer"):
            PPOConfig(sequence_length=bad)


def test_each_schedule_is_its_own_setting_and_a_value_below_its_floor_rises_to_it(tmp_path) -> None:
    # the first update reads the schedules at 64 of 256 steps, a quarter of the way
    runs = [
        {"learning_rate_schedule": "constant"},
        {"epsilon_schedule": "constant", "beta_schedule": "constant"},
        {"epsilon": 0.05, "beta": 0.0},
    ]
    got = [_trainer(tmp_path / str(k), _Logged(4), PPO.replace(**c))._schedules()
           for k, c in enumerate(runs)]  # fmt: skip
    # a constant learning rate leaves ε and β linear (ML-Agents' follow the learning rate's
    # schedule unless given)
    lr, eps, beta = got[0]
    assert lr == 3e-4
    assert eps == pytest.approx(0.1 + 0.1 * 0.75) and beta == pytest.approx(1e-5 + 4.99e-3 * 0.75)
    assert got[1][1:] == (0.2, 5e-3)
    # below the floor (0.1, 1e-5) the linear schedule runs up to it, as ML-Agents' does
    _, eps, beta = got[2]
    assert eps == pytest.approx(0.05 * 0.75 + 0.1 * 0.25) and beta == pytest.approx(1e-5 * 0.25)


def test_a_critic_warmup_as_long_as_the_run_is_refused(tmp_path, capsys) -> None:
    """critic_warmup_steps ≥ total_steps was taken: every update trained the value alone and
    the run ended with the policy it started from, without a word."""
    from gatetrace.cli import main

    ppo = PPOConfig(critic_warmup_steps=256)
    with pytest.raises(GatetraceError, match=r"^ppo critic_warmup_steps \(256\) must be below "):
        RunConfig(SMALL_POLICY, ppo, TrainConfig(total_steps=256), preset="test")
    RunConfig(SMALL_POLICY, ppo, TrainConfig(total_steps=257), preset="test")
    out = tmp_path / "run"
    args = ["train", "--out", str(out), "--preset", "cpu", "--total-steps", "4096"]
    assert main([*args, "--ppo-set", "critic_warmup_steps=4096", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "critic_warmup_steps (4096) must be below" in err[0]
    assert not out.exists()
