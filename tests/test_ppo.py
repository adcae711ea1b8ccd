"""GAE, the PPO loss and the categorical heads against values worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from gatetrace.policy import distributions as dist
from gatetrace.train.ppo import compute_gae, ppo_loss, standardize_advantages
from gatetrace.train.trainer import linear_schedule


def test_gae_by_hand() -> None:
    # T = 3, B = 1, γ = 0.9, λ = 0.8; the episode ends at t = 1 (d_1 = 1), V(s_3) = 2.0.
    #   t=2: δ = 3 + 0.9·2.0 − 1.5 = 3.3             A_2 = 3.3
    #   t=1: δ = 2 + 0 − 1.0 = 1.0 (no bootstrap)     A_1 = 1.0 (nothing carried over)
    #   t=0: δ = 1 + 0.9·1.0 − 0.5 = 1.4              A_0 = 1.4 + 0.9·0.8·1.0 = 2.12
    #   returns R = A + V = 2.62, 2.0, 4.8
    rewards = torch.tensor([[1.0], [2.0], [3.0]])
    values = torch.tensor([[0.5], [1.0], [1.5]])
    dones = torch.tensor([[0.0], [1.0], [0.0]])
    adv, ret = compute_gae(rewards, values, dones, torch.tensor([2.0]), gamma=0.9, lam=0.8)
    torch.testing.assert_close(adv.flatten(), torch.tensor([2.12, 1.0, 3.3]))
    torch.testing.assert_close(ret.flatten(), torch.tensor([2.62, 2.0, 4.8]))


def test_gae_batch_columns_are_independent() -> None:
    # Two envs; column 1 is column 0 with rewards doubled and values doubled, so A doubles.
    # λ = 1, γ = 1, no dones: A_t = Σ_{s≥t} r_s + V_T − V_t.
    #   column 0: r = (1, 1), V = (0, 0), V_T = 1  →  A = (3, 2)
    rewards = torch.tensor([[1.0, 2.0], [1.0, 2.0]])
    values = torch.zeros(2, 2)
    adv, _ = compute_gae(rewards, values, torch.zeros(2, 2), torch.tensor([1.0, 2.0]), 1.0, 1.0)
    torch.testing.assert_close(adv, torch.tensor([[3.0, 6.0], [2.0, 4.0]]))


def test_ppo_loss_by_hand() -> None:
    # ratios ρ = (1.5, 0.5), advantages (1, −1), ε = 0.2:
    #   sample 0: min(1.5·1, 1.2·1) = 1.2;  sample 1: min(0.5·(−1), 0.8·(−1)) = −0.8
    #   policy loss = −(1.2 − 0.8)/2 = −0.2
    # values V = (1, 0), V_old = (0.5, 0.5), R = (2, 0):
    #   unclipped (R−V)² = (1, 0); V_clip = (0.7, 0.3), (R−V_clip)² = (1.69, 0.09)
    #   value loss = mean(max) = (1.69 + 0.09)/2 = 0.89 (0.5 without clipping)
    # entropy (1, 2) → 1.5; total = −0.2 + 0.5·0.89 − 0.01·1.5 = 0.23
    # approx KL = mean((ρ−1) − log ρ) = ((0.5 − ln 1.5) + (−0.5 − ln 0.5))/2 = 0.143841
    new_logp = torch.log(torch.tensor([1.5, 0.5]))
    terms = ppo_loss(
        new_logp,
        torch.zeros(2),
        torch.tensor([1.0, -1.0]),
        torch.tensor([1.0, 0.0]),
        torch.tensor([0.5, 0.5]),
        torch.tensor([2.0, 0.0]),
        torch.tensor([1.0, 2.0]),
        clip_eps=0.2,
        entropy_coef=0.01,
    )
    assert terms.policy.item() == pytest.approx(-0.2)
    assert terms.value.item() == pytest.approx(0.89)
    assert terms.entropy.item() == pytest.approx(1.5)
    assert terms.total.item() == pytest.approx(0.23)
    assert terms.approx_kl.item() == pytest.approx(0.143841, abs=1e-6)
    assert terms.clip_fraction.item() == pytest.approx(1.0)
    unclipped = ppo_loss(
        new_logp, torch.zeros(2), torch.tensor([1.0, -1.0]), torch.tensor([1.0, 0.0]),
        torch.tensor([0.5, 0.5]), torch.tensor([2.0, 0.0]), torch.tensor([1.0, 2.0]),
        clip_eps=0.2, entropy_coef=0.01, value_clip=False,
    )  # fmt: skip
    assert unclipped.value.item() == pytest.approx(0.5)


def test_ppo_loss_gradient_raises_good_actions() -> None:
    # One gradient step on the surrogate must raise log π of a positive-advantage action.
    logits = torch.zeros(1, 3, 3, requires_grad=True)
    action = torch.tensor([[2, 0, 1]])
    logp = dist.log_prob(logits, action)
    terms = ppo_loss(
        logp, logp.detach(), torch.tensor([1.0]), torch.zeros(1), torch.zeros(1), torch.zeros(1),
        dist.entropy(logits), clip_eps=0.2, entropy_coef=0.0,
    )  # fmt: skip
    terms.total.backward()
    with torch.no_grad():
        stepped = logits - 0.1 * logits.grad
    assert dist.log_prob(stepped, action).item() > logp.item()


def test_categorical_heads_by_hand() -> None:
    # Uniform logits: log π(a) = 3·ln(1/3), entropy = 3·ln 3.
    logits = torch.zeros(2, 3, 3)
    actions = torch.tensor([[0, 1, 2], [2, 2, 2]])
    torch.testing.assert_close(
        dist.log_prob(logits, actions), torch.full((2,), 3 * math.log(1 / 3))
    )
    torch.testing.assert_close(dist.entropy(logits), torch.full((2,), 3 * math.log(3)))
    # A peaked axis: logits (ln 2, 0, 0) → p = (0.5, 0.25, 0.25).
    peaked = torch.zeros(1, 1, 3)
    peaked[0, 0, 0] = math.log(2.0)
    assert dist.log_prob(peaked, torch.tensor([[0]])).item() == pytest.approx(math.log(0.5))
    assert dist.entropy(peaked).item() == pytest.approx(
        -(0.5 * math.log(0.5) + 0.5 * math.log(0.25))
    )


def test_sampling_follows_the_probabilities() -> None:
    logits = torch.log(torch.tensor([0.6, 0.3, 0.1])).expand(20000, 1, 3)
    gen = torch.Generator().manual_seed(0)
    actions = dist.sample(logits, gen).flatten()
    freq = torch.bincount(actions, minlength=3).float() / actions.numel()
    torch.testing.assert_close(freq, torch.tensor([0.6, 0.3, 0.1]), atol=0.015, rtol=0)


def test_linear_schedule() -> None:
    # ML-Agents: (initial − min)·(1 − step/total) + min, clamped to [0, total].
    assert linear_schedule(3e-4, 1e-10, 0, 100) == pytest.approx(3e-4)
    assert linear_schedule(0.2, 0.1, 50, 100) == pytest.approx(0.15)
    assert linear_schedule(0.2, 0.1, 500, 100) == pytest.approx(0.1)


def test_advantages_standardised_by_hand() -> None:
    # A = (1, 2, 3, 6): mean 3, population std √((4 + 1 + 0 + 9)/4) = √3.5 (ML-Agents' NumPy
    # std; with n − 1 it would be √(14/3))
    got = standardize_advantages(torch.tensor([1.0, 2.0, 3.0, 6.0]))
    want = torch.tensor([-2.0, -1.0, 0.0, 3.0]) / math.sqrt(3.5)
    torch.testing.assert_close(got, want)
    assert torch.equal(standardize_advantages(torch.full((3,), 2.5)), torch.zeros(3))


@given(st.floats(-1e3, 1e3, width=32), st.integers(1, 5000))
def test_a_constant_buffers_advantages_standardise_to_zeros(value, n) -> None:
    # (in float32 the mean of 0.1 × 3 was off by a rounding step, and that noise came out
    # standardised to about ±1 instead of the zeros of no signal)
    assert torch.equal(standardize_advantages(torch.full((n,), value)), torch.zeros(n))


@given(st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=50).filter(lambda v: np.ptp(v) > 1e-2))
def test_standardised_advantages_have_mean_zero_spread_one_and_keep_their_order(values) -> None:
    a = torch.tensor(values, dtype=torch.float64)
    z = standardize_advantages(a)
    assert abs(float(z.mean())) < 1e-9
    assert float(z.square().mean()) == pytest.approx(1.0, rel=1e-6)
    assert bool((z[torch.argsort(a)].diff() >= 0).all())  # a larger A never gets less
