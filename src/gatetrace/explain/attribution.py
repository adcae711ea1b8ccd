"""Grouped integrated gradients of the recorded action's log-probability (Captum).

f_t(x) = log π(a_t | x, s_{t−1}) = Σ_i log softmax(logits_i(x, s_{t−1}))[a_{t,i}]: the
log-probability the policy gives the recorded action a_t (the product of its heads) as a
function of the step's input x alone, the recurrent state s_{t−1} of the replay held fixed.
Integrated gradients (Sundararajan, Taly and Yan, 2017) from the baseline b to o_t,

    IG_j = (o_{t,j} − b_j) ∫_0^1 ∂f_t/∂x_j (b + α (o_t − b)) dα,

by Captum's ``IntegratedGradients`` (Gauss–Legendre quadrature of ``n_steps`` nodes), are
summed over each group's columns: IG_{t,k} = Σ_{j ∈ k} IG_j. Completeness: Σ_k IG_{t,k} =
f_t(o_t) − f_t(b) up to the quadrature error, which Captum returns as the convergence delta δ_t.

Adaptive node count (written here: Captum takes one ``n_steps`` per call): a row whose
|δ_t| exceeds :data:`COMPLETE_TO` of max(|f_t(o_t) − f_t(b)|, 1) (:func:`is_complete`) is
attributed again with twice the nodes, up to ``doublings`` times, and keeps the result of the
most nodes it was given; :attr:`Attribution.nodes` records each row's count. On the shipped
trained runs the quadrature converges slowly (the log-probability dips far along the path), and
spending the extra nodes on the incomplete rows only is cheaper than more nodes for every row.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from gatetrace.errors import GatetraceError
from gatetrace.explain.ablation import check_chunk_rows
from gatetrace.explain.replay import Replay
from gatetrace.groups import GroupSpec

__all__ = [
    "CHUNK_POINTS",
    "COMPLETE_TO",
    "IG_DOUBLINGS",
    "MAX_NODES",
    "Attribution",
    "grouped_integrated_gradients",
    "is_complete",
]

Progress = Callable[[int, int], None]

#: The points on the integration paths (rows × nodes) of one Captum call by default.
CHUNK_POINTS = 8192
#: A row is complete where |δ_t| ≤ COMPLETE_TO · max(|f_t(o_t) − f_t(b)|, 1).
COMPLETE_TO = 0.01
#: The doublings of the node count an incomplete row gets by default (32 nodes, then 64).
IG_DOUBLINGS = 1
#: The most nodes of one row's quadrature (a doubling past it is not made).
MAX_NODES = 4096


def is_complete(delta: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """Rows whose completeness error |δ| is at most :data:`COMPLETE_TO` of
    max(|gap|, 1), ``gap`` = f(o_t) − f(b)."""
    return np.abs(delta) <= COMPLETE_TO * np.maximum(np.abs(gap), 1.0)


@dataclass
class Attribution:
    """``ig`` ``[R, K]`` grouped attributions; ``delta`` ``[R]`` Captum's convergence delta
    (Σ_k IG_{t,k} − (f_t(o_t) − f_t(b))); ``f_input``, ``f_baseline`` ``[R]`` the
    log-probabilities of the recorded action at the input and at the baseline; ``nodes``
    ``[R]`` the node count of each row's result (``n_steps`` times a power of 2);
    ``delta_first`` ``[R]`` the delta of every row at ``n_steps`` nodes, before any doubling."""

    n_steps: int
    ig: np.ndarray
    delta: np.ndarray
    f_input: np.ndarray
    f_baseline: np.ndarray
    nodes: np.ndarray
    delta_first: np.ndarray
    doublings: int = 0


def _log_prob_of_action(policy: torch.nn.Module) -> Callable[..., torch.Tensor]:
    def f(x: torch.Tensor, h: torch.Tensor, c: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        # Captum repeats the extra arguments along their first axis: the states come as
        # [B, L, H] and go to the LSTM as [L, B, H]
        out = policy(x, (h.transpose(0, 1).contiguous(), c.transpose(0, 1).contiguous()))
        logp = torch.log_softmax(out.logits, dim=-1)
        return logp.gather(-1, a.to(logp.device).unsqueeze(-1)).squeeze(-1).sum(-1)

    return f


def grouped_integrated_gradients(
    policy: torch.nn.Module,
    rep: Replay,
    base: np.ndarray,
    n_steps: int = 32,
    *,
    doublings: int = IG_DOUBLINGS,
    chunk_rows: int | None = None,
    progress: Progress | None = None,
) -> Attribution:
    """Grouped IG of every row of ``rep`` (module docstring) with ``n_steps`` nodes, then for
    the rows still incomplete (:func:`is_complete`) with twice as many, up to ``doublings``
    times (none past :data:`MAX_NODES`); ``chunk_rows`` rows (each of its count of points,
    forward and backward at once) per Captum call, by default as many as make
    :data:`CHUNK_POINTS` points (256 rows at 32 nodes, 2 at 4,096), so that the memory a call
    takes does not grow with the nodes; ``progress(done, total)`` after each call (the total
    grows by each doubling's calls)."""
    from captum.attr import IntegratedGradients

    if isinstance(n_steps, bool) or not isinstance(n_steps, int) or not 2 <= n_steps <= MAX_NODES:
        raise GatetraceError(
            f"the IG steps must be a whole number in [2, {MAX_NODES}], got {n_steps!r}"
        )
    if isinstance(doublings, bool) or not isinstance(doublings, int) or not 0 <= doublings <= 12:
        raise GatetraceError(
            f"the IG doublings must be a whole number in [0, 12], got {doublings!r}"
        )
    if chunk_rows is not None:
        check_chunk_rows(chunk_rows)
    from gatetrace.trace.rollout import policy_device

    groups: GroupSpec = policy.config.groups
    policy.eval()
    f = _log_prob_of_action(policy)
    ig = IntegratedGradients(f)
    # (the inputs go to the policy's device, where the replay's states are; the attributions
    # come back to the CPU)
    device = policy_device(policy)
    b = torch.as_tensor(np.asarray(base, dtype=np.float32)).to(device)
    r, k = rep.n_rows, len(groups)
    out, delta = np.empty((r, k)), np.empty(r)
    f_in, f_base = np.empty(r), np.empty(r)
    nodes = np.full(r, n_steps, dtype=np.int64)
    calls = [0, 0]  # done, total

    def attribute(rows: np.ndarray, n: int, first: bool) -> None:
        per = chunk_rows if chunk_rows is not None else max(1, CHUNK_POINTS // n)
        chunks = range(0, rows.size, per)
        calls[1] += len(chunks)
        for lo in chunks:
            idx = torch.as_tensor(rows[lo : lo + per])
            x = rep.obs[idx].to(device, copy=True)
            x0 = b.expand_as(x).contiguous()
            on = idx.to(rep.state_h.device)
            # (the recorded actions stay on the CPU: f takes them to its logits' device)
            extra = (rep.state_h[on], rep.state_c[on], rep.actions[idx])
            attr, d = ig.attribute(
                x, baselines=x0, additional_forward_args=extra, n_steps=n,
                method="gausslegendre", return_convergence_delta=True,
            )  # fmt: skip
            a = attr.detach().cpu().double().numpy()
            at = idx.numpy()
            for j, g in enumerate(groups):
                out[at, j] = a[:, g.start : g.stop].sum(axis=1)
            delta[at] = d.detach().cpu().double().numpy()
            nodes[at] = n
            if first:
                with torch.no_grad():
                    f_in[at] = f(x, *extra).cpu().double().numpy()
                    f_base[at] = f(x0, *extra).cpu().double().numpy()
            calls[0] += 1
            if progress is not None:
                progress(calls[0], calls[1])

    attribute(np.arange(r), n_steps, True)
    first = delta.copy()
    n = n_steps
    for _ in range(doublings):
        todo = np.flatnonzero(~is_complete(delta, f_in - f_base))
        if todo.size == 0 or 2 * n > MAX_NODES:
            break
        n *= 2
        attribute(todo, n, False)
    return Attribution(n_steps, out, delta, f_in, f_base, nodes, first, doublings)
