"""Counterfactual group ablation: how far the action distribution moves when a group is masked.

For step t and group k the counterfactual observation õ^{(k)}_t is o_t with group k's columns
replaced by a baseline b (:func:`baseline`: the trace's mean of those columns over every step,
or zeros). Two modes:

* ``step`` (default): õ^{(k)}_t is fed with the real recurrent state s_{t−1} of the replay, so
  the effect is that of group k at step t alone. The states are known, so all T × K
  counterfactuals of a trace (and the originals, in the same batch) are one batched single-step
  forward per chunk of rows, no loop over steps.
* ``sequence``: group k is replaced at every step and the counterfactual state is carried
  (the whole trajectory replayed with õ^{(k)}), so the effect at t includes what masking k
  earlier did to the memory. Batched sequence forwards of the K + 1 inputs of as many
  trajectories as fit in ``chunk_rows`` rows (at least one).

Effects at each (t, k), with P the policy's joint action distribution (the product of its A
categorical heads: 27 actions for 3 axes of 3) on the real input and Q on the counterfactual:
total variation TV = ½ Σ_a |P(a) − Q(a)| ∈ [0, 1], KL(P ‖ Q) = Σ_a P(a) log(P(a)/Q(a)) (for a
product, the sum of the heads' KLs) and the value change Δv = v(õ) − v(o).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from gatetrace.errors import GatetraceError
from gatetrace.explain.replay import Replay
from gatetrace.groups import GroupSpec

__all__ = [
    "ABLATION_MODES",
    "BASELINES",
    "Ablation",
    "baseline",
    "distribution_shift",
    "group_ablation",
    "masked",
]

BASELINES = ("mean", "zero")
ABLATION_MODES = ("step", "sequence")
#: The largest joint action space whose distribution :func:`distribution_shift` builds.
MAX_JOINT = 1 << 16

Progress = Callable[[int, int], None]


@dataclass
class Ablation:
    """Effects ``[R, K]`` (rows in the trace's order): ``tv``, ``kl``, ``dvalue``."""

    mode: str
    tv: np.ndarray
    kl: np.ndarray
    dvalue: np.ndarray


def baseline(obs: np.ndarray, kind: str) -> np.ndarray:
    """The baseline observation ``[D]`` (float32): the mean of every column over all rows of
    ``obs`` ``[R, D]`` (``mean``) or zeros (``zero``)."""
    if kind not in BASELINES:
        raise GatetraceError(f"the baseline must be one of {', '.join(BASELINES)}, got {kind!r}")
    obs = np.asarray(obs, dtype=np.float64)
    if kind == "zero":
        return np.zeros(obs.shape[1], dtype=np.float32)
    return obs.mean(axis=0).astype(np.float32)


def masked(obs: torch.Tensor, base: torch.Tensor, groups: GroupSpec) -> torch.Tensor:
    """``[K + 1, ..., D]``: ``obs`` (``[..., D]``) itself, then for each group k ``obs`` with
    group k's columns replaced by ``base`` (``[D]``)."""
    out = obs.unsqueeze(0).repeat(len(groups) + 1, *([1] * obs.dim())).contiguous()
    for k, g in enumerate(groups):
        out[k + 1, ..., g.start : g.stop] = base[g.start : g.stop]
    return out


def distribution_shift(p_logits: torch.Tensor, q_logits: torch.Tensor) -> tuple[np.ndarray, ...]:
    """TV and KL(P ‖ Q) (``[...]`` each, float64) between the joint action distributions of
    logits ``[..., A, C]`` (one categorical head per axis, independent).

    TV from the C^A joint probabilities; KL as the sum of the heads' KLs (equal for a product),
    clipped at 0 from below (it is ≥ 0; rounding can leave −1e-17). Logits that are no
    tensors, of fewer than two dimensions or of two shapes are one error (they were an
    ``AttributeError`` and torch's ``RuntimeError`` of broadcasting)."""
    for name, x in (("p_logits", p_logits), ("q_logits", q_logits)):
        if not isinstance(x, torch.Tensor) or x.dim() < 2:
            got = f"shape {tuple(x.shape)}" if isinstance(x, torch.Tensor) else type(x).__name__
            raise GatetraceError(
                f"distribution_shift's {name} must be a tensor [..., A, C], got {got}"
            )
    if p_logits.shape != q_logits.shape:
        raise GatetraceError(
            f"distribution_shift's logits must have one shape, got {tuple(p_logits.shape)} and "
            f"{tuple(q_logits.shape)}"
        )
    lp = torch.log_softmax(p_logits.double(), dim=-1)
    lq = torch.log_softmax(q_logits.double(), dim=-1)
    axes, choices = lp.shape[-2], lp.shape[-1]
    if choices**axes > MAX_JOINT:
        raise GatetraceError(
            f"the joint action space of {axes} axes of {choices} choices has more than "
            f"{MAX_JOINT:,} actions; its total variation is not built"
        )
    kl = (lp.exp() * (lp - lq)).sum(dim=(-1, -2)).clamp_min(0.0)
    jp, jq = _joint(lp), _joint(lq)
    tv = 0.5 * (jp.exp() - jq.exp()).abs().sum(dim=-1)
    return tv.clamp(0.0, 1.0).numpy(), kl.numpy()


def _joint(logp: torch.Tensor) -> torch.Tensor:
    """Joint log-probabilities ``[..., C^A]`` of independent heads ``[..., A, C]``."""
    out = logp[..., 0, :]
    for a in range(1, logp.shape[-2]):
        out = (out.unsqueeze(-1) + logp[..., a, :].unsqueeze(-2)).flatten(-2)
    return out


def check_chunk_rows(chunk_rows: Any) -> None:
    """Refuse (one :class:`GatetraceError`) rows per batched call that are no whole number
    ≥ 1 (0 was Python's ValueError of a range's step, or a loop that never ended)."""
    if isinstance(chunk_rows, bool) or not isinstance(chunk_rows, int) or chunk_rows < 1:
        raise GatetraceError(f"chunk_rows must be a whole number ≥ 1, got {chunk_rows!r}")


def group_ablation(
    policy: torch.nn.Module,
    rep: Replay,
    base: np.ndarray,
    mode: str = "step",
    *,
    chunk_rows: int = 2048,
    progress: Progress | None = None,
) -> Ablation:
    """The effects of masking each group of ``policy`` at each row of ``rep`` (module
    docstring). ``chunk_rows``: rows per batched forward (× (K + 1) counterfactuals) in the step
    mode, (K + 1) × trajectories × their longest one's steps in the sequence mode (at least
    one trajectory); ``progress(done, total)`` after each."""
    if mode not in ABLATION_MODES:
        raise GatetraceError(
            f"the ablation mode must be one of {', '.join(ABLATION_MODES)}, got {mode!r}"
        )
    check_chunk_rows(chunk_rows)
    from gatetrace.trace.rollout import policy_device

    groups: GroupSpec = policy.config.groups
    b = torch.as_tensor(np.asarray(base, dtype=np.float32))
    policy.eval()
    # (the inputs go to the policy's device, where the replay's states are; the outputs come
    # back to the CPU)
    device = policy_device(policy)
    if mode == "step":
        return _step(policy, rep, b, groups, chunk_rows, progress, device)
    return _sequence(policy, rep, b, groups, chunk_rows, progress, device)


def _effects(logits: torch.Tensor, value: torch.Tensor) -> tuple[np.ndarray, ...]:
    """From ``[K + 1, ...]`` outputs (the original first, on any device): TV, KL, Δv
    ``[..., K]``."""
    logits, value = logits.cpu(), value.cpu()
    tv, kl = distribution_shift(logits[:1].expand_as(logits[1:]), logits[1:])
    dv = (value[1:].double() - value[:1].double()).numpy()
    return tuple(np.moveaxis(e, 0, -1) for e in (tv, kl, dv))


def _loop(
    rep: Replay, groups: GroupSpec, mode: str, batches: Sequence[Any],
    fill: Callable[[Any, tuple[np.ndarray, ...]], None], progress: Progress | None,
) -> Ablation:  # fmt: skip
    """The set-up and loop both modes share: the effects ``[R, K]`` (TV, KL, Δv) to fill,
    ``fill(batch, effects)`` for each batch without gradients, ``progress(done, total)``
    after each."""
    effects = tuple(np.empty((rep.n_rows, len(groups))) for _ in range(3))
    with torch.no_grad():
        for n_done, batch in enumerate(batches, 1):
            fill(batch, effects)
            if progress is not None:
                progress(n_done, len(batches))
    return Ablation(mode, *effects)


def _step(
    policy: torch.nn.Module, rep: Replay, base: torch.Tensor, groups: GroupSpec,
    chunk_rows: int, progress: Progress | None, device: torch.device,
) -> Ablation:  # fmt: skip
    k1, r = len(groups) + 1, rep.n_rows

    def fill(lo: int, effects: tuple[np.ndarray, ...]) -> None:
        tv, kl, dv = effects
        hi = min(r, lo + chunk_rows)
        x = masked(rep.obs[lo:hi], base, groups)  # [K + 1, B, D]
        bsz = hi - lo
        # [B, L, H] → [L, (K + 1) B, H], the counterfactuals of one row sharing its state
        h = rep.state_h[lo:hi].transpose(0, 1).repeat(1, k1, 1)
        c = rep.state_c[lo:hi].transpose(0, 1).repeat(1, k1, 1)
        out = policy(x.view(k1 * bsz, -1).to(device), (h, c))
        a, n = out.logits.shape[-2:]
        tv[lo:hi], kl[lo:hi], dv[lo:hi] = _effects(
            out.logits.view(k1, bsz, a, n), out.value.view(k1, bsz)
        )

    return _loop(rep, groups, "step", range(0, r, chunk_rows), fill, progress)


def _sequence(
    policy: torch.nn.Module, rep: Replay, base: torch.Tensor, groups: GroupSpec,
    chunk_rows: int, progress: Progress | None, device: torch.device,
) -> Ablation:  # fmt: skip
    k1 = len(groups) + 1
    ids = list(rep.slices)
    lengths = [rep.slices[i].stop - rep.slices[i].start for i in ids]
    t_max = max(lengths)
    per = max(1, chunk_rows // (t_max * k1))  # trajectories per batched sequence forward

    def fill(lo: int, effects: tuple[np.ndarray, ...]) -> None:
        tv, kl, dv = effects
        part = ids[lo : lo + per]
        seq = torch.empty(t_max, len(part), rep.obs.shape[1])
        for j, i in enumerate(part):
            s = rep.slices[i]
            m = s.stop - s.start
            seq[:m, j] = rep.obs[s]
            seq[m:, j] = rep.obs[s.stop - 1]  # (after the end: dropped)
        x = masked(seq, base, groups)  # [K + 1, T, n, D]
        n = len(part)
        x = x.permute(1, 0, 2, 3).reshape(t_max, k1 * n, -1)
        starts = torch.zeros(t_max, k1 * n)
        starts[0] = 1.0
        out = policy(x.to(device), policy.initial_state(k1 * n), starts.to(device))
        a, c = out.logits.shape[-2:]
        lg = out.logits.view(t_max, k1, n, a, c).permute(1, 0, 2, 3, 4)
        val = out.value.view(t_max, k1, n).permute(1, 0, 2)
        e_tv, e_kl, e_dv = _effects(lg, val)  # [T, n, K] each
        for j, i in enumerate(part):
            s = rep.slices[i]
            m = s.stop - s.start
            tv[s], kl[s], dv[s] = e_tv[:m, j], e_kl[:m, j], e_dv[:m, j]

    return _loop(rep, groups, "sequence", range(0, len(ids), per), fill, progress)
