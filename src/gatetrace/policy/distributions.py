"""Independent categorical heads over MultiDiscrete axes, as pure functions of logits.

``logits [..., A, n]``: A action axes (3 for the drone), n choices each (3: −1, 0, +1).
The joint distribution is the product of the axes, so log-probabilities and entropies add.
"""

from __future__ import annotations

import torch

__all__ = ["entropy", "log_prob", "mode", "probabilities", "sample"]


def sample(logits: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Draw actions ``[..., A]`` (int64) by the Gumbel-max trick with an explicit generator."""
    u = torch.rand(logits.shape, generator=generator, dtype=logits.dtype, device=logits.device)
    gumbel = -torch.log(-torch.log(u.clamp_(min=1e-20, max=1.0 - 1e-7)))
    return torch.argmax(logits + gumbel, dim=-1)


def mode(logits: torch.Tensor) -> torch.Tensor:
    """Most likely action per axis ``[..., A]``."""
    return torch.argmax(logits, dim=-1)


def log_prob(logits: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """log π(a) ``[...]`` summed over the axes, for ``actions [..., A]``."""
    logp = torch.log_softmax(logits, dim=-1)
    return logp.gather(-1, actions.unsqueeze(-1)).squeeze(-1).sum(dim=-1)


def entropy(logits: torch.Tensor) -> torch.Tensor:
    """Entropy ``[...]`` of the joint distribution (sum over the axes), in nats."""
    logp = torch.log_softmax(logits, dim=-1)
    return -(logp.exp() * logp).sum(dim=(-1, -2))


def probabilities(logits: torch.Tensor) -> torch.Tensor:
    """Per-axis action probabilities ``[..., A, n]``."""
    return torch.softmax(logits, dim=-1)
