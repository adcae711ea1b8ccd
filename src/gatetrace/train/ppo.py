"""PPO math as pure functions of tensors: GAE (Schulman et al. 2016), the standardisation of
the advantages and the clipped losses.

Shapes: ``T`` rollout steps, ``B`` environments, ``N`` samples of a minibatch (any shape works
for the losses as long as all arguments agree).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["LossTerms", "compute_gae", "ppo_loss", "standardize_advantages"]


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    dones: torch.Tensor,
    last_value: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimates and λ-returns.

    Args:
        rewards: ``[T, B]`` reward r_t received after the action at step t (where a time
            limit cut the episode, the trainer has added γ V of its final observation).
        values: ``[T, B]`` V(s_t) from the rollout.
        dones: ``[T, B]`` 1 where the episode ended at step t, by a termination or a time limit
            (s_{t+1} is a new episode's first observation, so nothing is bootstrapped across it).
        last_value: ``[B]`` V(s_T) of the observation after the last step.
        gamma: discount γ.
        lam: GAE λ.

    Returns:
        ``(advantages, returns)``, each ``[T, B]``, with
        δ_t = r_t + γ (1 − d_t) V_{t+1} − V_t,  A_t = δ_t + γ λ (1 − d_t) A_{t+1},  R_t = A_t + V_t.
    """
    steps = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    next_adv = torch.zeros_like(last_value)
    next_value = last_value
    for t in range(steps - 1, -1, -1):
        not_done = 1.0 - dones[t]
        delta = rewards[t] + gamma * not_done * next_value - values[t]
        next_adv = delta + gamma * lam * not_done * next_adv
        advantages[t] = next_adv
        next_value = values[t]
    return advantages, advantages + values


def standardize_advantages(advantages: torch.Tensor) -> torch.Tensor:
    """``(A − mean(A)) / (std(A) + 1e-10)`` over all entries, with the population standard
    deviation (NumPy's, which ML-Agents standardises a whole buffer's advantages with before
    its epochs; torch's default, with n − 1, gave a spread of √((n − 1)/n) instead of 1).
    Any shape. The mean and the spread are taken in double precision, so a constant float32
    input gives zeros (in float32 its mean was off by a rounding step for most constants, 0.1
    say, and that rounding noise came out standardised to about ±1)."""
    wide = advantages.double()
    centred = wide - wide.mean()
    return (centred / (centred.square().mean().sqrt() + 1e-10)).to(advantages.dtype)


class LossTerms(NamedTuple):
    """The PPO objective and its parts (scalars)."""

    total: torch.Tensor
    policy: torch.Tensor
    value: torch.Tensor
    entropy: torch.Tensor
    approx_kl: torch.Tensor
    clip_fraction: torch.Tensor


def ppo_loss(
    new_log_prob: torch.Tensor,
    old_log_prob: torch.Tensor,
    advantages: torch.Tensor,
    new_value: torch.Tensor,
    old_value: torch.Tensor,
    returns: torch.Tensor,
    entropy: torch.Tensor,
    clip_eps: float,
    entropy_coef: float,
    value_coef: float = 0.5,
    value_clip: bool = True,
) -> LossTerms:
    """Clipped-surrogate PPO loss (Schulman et al. 2017, eq. 7), with ML-Agents' value clipping.

    All tensor arguments have the same shape ``[N]``. ``new_log_prob`` and ``old_log_prob`` are
    the joint log-probabilities of the whole action (summed over the categorical heads), so one
    ratio is clipped per step; ML-Agents clips one ratio per discrete branch instead.

    - policy loss  = −mean(min(ρ A, clip(ρ, 1−ε, 1+ε) A)), ρ = exp(log π_new − log π_old);
    - value loss   = mean(max((R − V)², (R − V_clip)²)), V_clip = V_old + clip(V − V_old, −ε, ε)
      (or mean((R − V)²) when ``value_clip`` is off);
    - total        = policy + value_coef · value − entropy_coef · mean(entropy).
    """
    log_ratio = new_log_prob - old_log_prob
    ratio = torch.exp(log_ratio)
    surrogate = torch.min(
        ratio * advantages, ratio.clamp(1.0 - clip_eps, 1.0 + clip_eps) * advantages
    )
    policy = -surrogate.mean()
    value_err = (returns - new_value) ** 2
    if value_clip:
        clipped = old_value + (new_value - old_value).clamp(-clip_eps, clip_eps)
        value = torch.max(value_err, (returns - clipped) ** 2).mean()
    else:
        value = value_err.mean()
    ent = entropy.mean()
    total = policy + value_coef * value - entropy_coef * ent
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clip_fraction = ((ratio - 1.0).abs() > clip_eps).float().mean()
    return LossTerms(total, policy, value, ent, approx_kl, clip_fraction)
