"""Grouped integrated gradients of the recorded action's log-probability (Captum).

f_t(x) = log π(a_t | x, s_{t−1}) = Σ_i log softmax(logits_i(x, s_{t−1}))[a_{t,i}]: the
log-probability the policy gives the recorded action a_t (the product of its heads) as a
function of the step's input x alone, the recurrent state s_{t−1} of the replay held fixed.
Integrated gradients (Sundararajan, Taly and Yan, 2017) from the baseline b to o_t,

    IG_j = (o_{t,j} − b_j) ∫_0^1 ∂f_t/∂x_j (b + α (o_t − b)) dα,

by Captum's ``IntegratedGradients`` (Gauss–Legendre quadrature of ``n_steps`` nodes), are
summed over each group's columns: IG_{t,k} = Σ_{j ∈ k} IG_j. Completeness: Σ_k IG_{t,k} =
f_t(o_t) − f_t(b) up to the quadrature error, which Captum returns as the convergence delta.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from gatetrace.errors import GatetraceError
from gatetrace.explain.replay import Replay
from gatetrace.groups import GroupSpec

__all__ = ["CHUNK_POINTS", "Attribution", "grouped_integrated_gradients"]

Progress = Callable[[int, int], None]

#: The points on the integration paths (rows × nodes) of one Captum call by default.
CHUNK_POINTS = 8192


@dataclass
class Attribution:
    """``ig`` ``[R, K]`` grouped attributions; ``delta`` ``[R]`` Captum's convergence delta
    (Σ_k IG_{t,k} − (f_t(o_t) − f_t(b))); ``f_input``, ``f_baseline`` ``[R]`` the
    log-probabilities of the recorded action at the input and at the baseline."""

    n_steps: int
    ig: np.ndarray
    delta: np.ndarray
    f_input: np.ndarray
    f_baseline: np.ndarray


def _log_prob_of_action(policy: torch.nn.Module) -> Callable[..., torch.Tensor]:
    def f(x: torch.Tensor, h: torch.Tensor, c: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        # Captum repeats the extra arguments along their first axis: the states come as
        # [B, L, H] and go to the LSTM as [L, B, H]
        out = policy(x, (h.transpose(0, 1).contiguous(), c.transpose(0, 1).contiguous()))
        logp = torch.log_softmax(out.logits, dim=-1)
        return logp.gather(-1, a.unsqueeze(-1)).squeeze(-1).sum(-1)

    return f


def grouped_integrated_gradients(
    policy: torch.nn.Module,
    rep: Replay,
    base: np.ndarray,
    n_steps: int = 32,
    *,
    chunk_rows: int | None = None,
    progress: Progress | None = None,
) -> Attribution:
    """Grouped IG of every row of ``rep`` (module docstring); ``chunk_rows`` rows (each of
    ``n_steps`` points, forward and backward at once) per Captum call, by default as many as
    make :data:`CHUNK_POINTS` points (256 rows at 32 nodes, 2 at 4,096), so that the memory
    a call takes does not grow with ``n_steps``; ``progress(done, total)`` after each."""
    from captum.attr import IntegratedGradients

    if isinstance(n_steps, bool) or not isinstance(n_steps, int) or not 2 <= n_steps <= 4096:
        raise GatetraceError(f"the IG steps must be a whole number in [2, 4096], got {n_steps!r}")
    if chunk_rows is None:
        chunk_rows = max(1, CHUNK_POINTS // n_steps)
    groups: GroupSpec = policy.config.groups
    policy.eval()
    f = _log_prob_of_action(policy)
    ig = IntegratedGradients(f)
    b = torch.as_tensor(np.asarray(base, dtype=np.float32))
    r, k = rep.n_rows, len(groups)
    out, delta = np.empty((r, k)), np.empty(r)
    f_in, f_base = np.empty(r), np.empty(r)
    chunks = range(0, r, chunk_rows)
    for n_done, lo in enumerate(chunks, 1):
        hi = min(r, lo + chunk_rows)
        x = rep.obs[lo:hi].clone()
        x0 = b.expand_as(x).contiguous()
        extra = (rep.state_h[lo:hi], rep.state_c[lo:hi], rep.actions[lo:hi])
        attr, d = ig.attribute(
            x, baselines=x0, additional_forward_args=extra, n_steps=n_steps,
            method="gausslegendre", return_convergence_delta=True,
        )  # fmt: skip
        a = attr.detach().double().numpy()
        for j, g in enumerate(groups):
            out[lo:hi, j] = a[:, g.start : g.stop].sum(axis=1)
        delta[lo:hi] = d.detach().double().numpy()
        with torch.no_grad():
            f_in[lo:hi] = f(x, *extra).double().numpy()
            f_base[lo:hi] = f(x0, *extra).double().numpy()
        if progress is not None:
            progress(n_done, len(chunks))
    return Attribution(n_steps, out, delta, f_in, f_base)
