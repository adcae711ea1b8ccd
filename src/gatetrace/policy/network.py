"""The group-gated recurrent actor-critic of paper §3.2 (Fig. 2, eq. 1–23).

Data flow for one step (shapes for a batch ``[B]``; K groups, D observation entries,
M = Σ m_k embedding units):

    o [B, D] ─ group encoders f_φk ──────────────→ Z [B, M]                  (eq. 3–5)
    [Z; o] [B, M+D] → 64 → K → sigmoid ──────────→ g [B, K]                  (eq. 6–9)
    β = g | g/(Σg+ε) | 1 ; Z' = β_k · z_k ───────→ Z' [B, M]                 (eq. 10–13)
    Z' → fusion_width × fusion_layers ─┐
    o  → raw_width ────────────────────┴ concat → fusion_width               (eq. 15–19)
    → trunk_depth × trunk_width → LSTM → policy head [B, A, n], value head [B] (eq. 20–23)

The group encoders are one block-diagonal masked linear map per encoder layer: block k of the
output reads only group k of the input, so it is exactly K separate MLPs, computed as one matmul
(and exported to ONNX as one). Embedding block k is ``Z[..., embed_slices[k]]``.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import numbers
import weakref
from collections.abc import Iterator
from typing import Any

import torch
from torch import nn

from gatetrace.errors import GatetraceError, check_kind, counted
from gatetrace.groups import GroupSpec
from gatetrace.policy._lstm import check_shapes, is_state_pair, reset_mask, run_masked
from gatetrace.policy.config import PolicyConfig
from gatetrace.policy.outputs import PolicyOutput

__all__ = ["GroupEncoder", "GroupGatedPolicy", "lstm_with_resets", "step_cache"]

# The weight copies of the LSTMs inside a GroupGatedPolicy.frozen_weights block, and how many
# such blocks are open on each: kept off the modules, so that a deep copy made inside a block
# does not carry the copies out of it, and nested blocks share one set.
_STEP_CACHES: weakref.WeakKeyDictionary[nn.LSTM, dict[Any, Any]] = weakref.WeakKeyDictionary()
_BLOCK_DEPTH: weakref.WeakKeyDictionary[nn.LSTM, int] = weakref.WeakKeyDictionary()


def step_cache(lstm: nn.LSTM) -> dict[Any, Any] | None:
    """The weight copies of ``lstm`` while a :meth:`GroupGatedPolicy.frozen_weights` block is
    open on it, else None."""
    return _STEP_CACHES.get(lstm)


State = tuple[torch.Tensor, torch.Tensor]


class _BlockLinear(nn.Module):
    """Linear map whose weight is masked to a block-diagonal pattern (in_blocks → out_blocks)."""

    def __init__(self, in_sizes: tuple[int, ...], out_sizes: tuple[int, ...]) -> None:
        super().__init__()
        n_in, n_out = sum(in_sizes), sum(out_sizes)
        mask = torch.zeros(n_out, n_in)
        i0 = o0 = 0
        for di, do in zip(in_sizes, out_sizes, strict=True):
            mask[o0 : o0 + do, i0 : i0 + di] = 1.0
            i0, o0 = i0 + di, o0 + do
        self.register_buffer("mask", mask, persistent=False)
        self.weight = nn.Parameter(torch.empty(n_out, n_in))
        self.bias = nn.Parameter(torch.zeros(n_out))
        # Each group's own block gets the He (fan-in, ReLU) initialisation of the other layers.
        with torch.no_grad():
            self.weight.zero_()
            i0 = o0 = 0
            for di, do in zip(in_sizes, out_sizes, strict=True):
                nn.init.normal_(self.weight[o0 : o0 + do, i0 : i0 + di], std=math.sqrt(2.0 / di))
                i0, o0 = i0 + di, o0 + do

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return nn.functional.linear(x, self.weight * self.mask, self.bias)


class GroupEncoder(nn.Module):
    """Per-group encoders and the gate: o ``[N, D]`` → (Z' ``[N, M]``, g, p, β each ``[N, K]``).

    Usable on its own (the SB3 features extractor wraps it). For ``ungated`` the gates are ones.
    On its own its input is checked as the full policy's is (:func:`check_observation`: a
    tensor ``[N, D]`` of finite entries, else one :class:`GatetraceError`; weights of another
    dtype than float32 named on a failed product); inside :class:`GroupGatedPolicy` and the
    SB3 extractor, whose forwards check the observation once, it is not checked again. So
    with the config's ``input_gain``: on its own the encoder applies it to its input, as the
    full policy's front does before its encoders, gate and raw branch (before, it read the
    observation ungained, and its gates were not the policy's for the same observation).
    """

    #: Whether the module it is part of checks the observation and applies the input gain
    #: before this one sees it (set by the front of :class:`GroupGatedPolicy` and the SB3
    #: extractor: the training's forward pays for one check, not two).
    checked_upstream: bool = False

    def __init__(self, config: PolicyConfig) -> None:
        check_kind(config, PolicyConfig, "the policy config", "policy_preset(name) makes one")
        super().__init__()
        self.config = config
        sizes, dims = config.groups.sizes, config.embed_dims
        layers: list[nn.Module] = [_BlockLinear(sizes, dims), nn.ReLU()]
        for _ in range(config.encoder_layers - 1):
            layers += [_BlockLinear(dims, dims), nn.ReLU()]
        self.encoders = nn.Sequential(*layers)
        self.embed_dim = sum(dims)
        self.register_buffer("input_gain", _entry_gain(config), persistent=False)
        self._gained = bool(config.input_gain)
        group_of_unit = torch.repeat_interleave(torch.arange(len(dims)), torch.tensor(dims))
        # one-hot [K, M]: weights @ spread gives every unit its group's weight. A product, not
        # an index: the backward of weights[:, group_of_unit] is a slow scatter-add (profiled).
        spread = nn.functional.one_hot(group_of_unit, len(dims)).t().to(torch.get_default_dtype())
        self.register_buffer("spread", spread, persistent=False)
        self.gate: nn.Module | None = None
        if config.variant != "ungated":
            self.gate = nn.Sequential(
                _linear(self.embed_dim + config.obs_dim, config.gate_hidden),
                nn.ReLU(),
                _linear(config.gate_hidden, config.num_groups, gain=0.1),  # g ≈ 0.5 at start
            )

    @property
    def embed_slices(self) -> tuple[slice, ...]:
        """Slice of Z holding embedding z_k of each group k."""
        out, start = [], 0
        for m in self.config.embed_dims:
            out.append(slice(start, start + m))
            start += m
        return tuple(out)

    def forward(
        self, obs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``obs [N, D]`` → gated embeddings ``[N, M]``; raw gates, shares, weights ``[N, K]``.

        Always in float32, also under bfloat16 autocast (with the raw-observation branch: 1 % of
        the paper network's products, 12 % of the cpu preset's). In bfloat16 the constrained
        gate's cloning gradient at a trained clone was off by more than its own size, and that
        variant's cloning was spoilt; with this block in float32 neither (docs/training.md,
        "bfloat16 and the gate")."""
        if not self.checked_upstream:
            check_observation(obs, self.config.obs_dim, self.config.groups)
            if obs.dim() != 2:
                raise GatetraceError(
                    f"observation of shape {tuple(obs.shape)}: the group encoder takes one row "
                    f"per sample, [N, {self.config.obs_dim}]"
                )
        x = obs.float()
        if self._gained and not self.checked_upstream:
            x = x * self.input_gain
        try:
            with torch.autocast(obs.device.type, enabled=False):
                return self._forward(x)
        except RuntimeError:
            # (weights of another dtype: a RuntimeError of mismatched products; upstream, the
            # caller checks its own weights)
            if not self.checked_upstream:
                check_float32(self, "the group encoder", "encoder")
            raise

    def _forward(
        self, obs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        z = self.encoders(obs)
        eps = self.config.gate_eps
        if self.gate is None:
            gates = obs.new_ones(obs.shape[0], self.config.num_groups)
            weights = gates
        else:
            gates = torch.sigmoid(self.gate(torch.cat([z, obs], dim=-1)).float())
            if self.config.variant == "constrained":
                weights = gates / (gates.sum(dim=-1, keepdim=True) + eps)
            else:
                weights = gates
        shares = gates / (gates.sum(dim=-1, keepdim=True) + eps)
        if self.gate is not None:
            z = z * (weights @ self.spread)
        return z, gates, shares, weights


def _entry_gain(config: PolicyConfig) -> torch.Tensor:
    """The fixed gain of each observation entry ``[D]``: its group's ``config.input_gain``,
    else 1."""
    gain = torch.ones(config.obs_dim)
    for g in config.groups:
        gain[g.start : g.stop] = float(config.input_gain.get(g.name, 1.0))
    return gain


def _linear(a: int, b: int, gain: float | None = None) -> nn.Linear:
    # Hidden layers: He (fan-in, ReLU) init keeps each unit's scale through the deep stack and
    # through the widening group encoders (PyTorch's default shrinks it about sixfold per ReLU
    # layer). Output layers (``gain`` given): orthogonal with that gain.
    layer = nn.Linear(a, b)
    if gain is None:
        nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")
    else:
        nn.init.orthogonal_(layer.weight, gain=gain)
    nn.init.zeros_(layer.bias)
    return layer


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(sizes):
        layers += [_linear(a, b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


def lstm_with_resets(
    lstm: nn.LSTM, x: torch.Tensor, state: State, episode_start: torch.Tensor
) -> tuple[torch.Tensor, State]:
    """Run ``lstm`` over ``x [T, B, F]`` from ``state`` (h, c ``[L, B, H]``), zeroing the state of
    sequence b before step t wherever ``episode_start[t, b]`` is 1 (a tensor of bools, or of
    0 and 1; anything else is one :class:`GatetraceError`, as in the policy's forward).

    Equal to a per-step loop with ``state *= (1 − start)``. Without resets after the first step
    (every inference step, many training sequences) it is one call of ``lstm`` itself (PyTorch's
    fused oneDNN kernel); otherwise :func:`gatetrace.policy._lstm.masked_lstm` runs the same
    weights with the reset mask, in one pass with a batched backward (its step loops compiled
    for small float32 layers on the CPU). Returns the outputs
    ``[T, B, H]`` and the state after step T−1. Other shapes (a reset mask of one column, a
    state of one sequence) are refused with a :class:`GatetraceError` on every path.
    """
    return _lstm_with_resets(lstm, x, state, reset_mask(episode_start))


def _lstm_with_resets(
    lstm: nn.LSTM, x: torch.Tensor, state: State, episode_start: torch.Tensor
) -> tuple[torch.Tensor, State]:
    """:func:`lstm_with_resets` for a caller that made the float32 reset mask
    (:func:`~gatetrace.policy._lstm.reset_mask`; the policy's forward checks it once)."""
    check_shapes(lstm, x, state, episode_start)  # once, on every path
    h, c = state
    steps = episode_start.shape[0]
    cache = step_cache(lstm)
    kind = x.device.type
    low = torch.get_autocast_dtype(kind) if torch.is_autocast_enabled(kind) else torch.float32
    if steps == 1 and cache is not None and not torch.is_grad_enabled():
        keep = (1.0 - episode_start[0]).view(1, -1, 1)
        return _inference_step(lstm, cache, x[0].float(), h * keep, c * keep, low)
    if low != torch.float32:
        # bfloat16 training: the masked layer casts its own products; nn.LSTM would refuse
        # bfloat16 inputs with float32 weights
        return run_masked(lstm, x.float(), state, episode_start)
    if steps == 1 or not bool(episode_start[1:].any()):
        keep = (1.0 - episode_start[0]).view(1, -1, 1)
        out, new_state = lstm(x, (h * keep, c * keep))
        return out, new_state
    return run_masked(lstm, x, state, episode_start)


def check_float32(module: nn.Module, what: str = "the policy", fix: str = "policy") -> None:
    """Refuse (one :class:`GatetraceError`) a weight of ``module`` (``what``, converted back by
    ``fix.float()``) of another dtype than float32, naming it (see
    :meth:`GroupGatedPolicy.check_float32`)."""
    for name, w in module.named_parameters():
        if w.dtype != torch.float32:
            raise GatetraceError(
                f"{what}'s weight {name} is {str(w.dtype).removeprefix('torch.')}: the "
                "network runs in float32 (bfloat16 products under torch.autocast, "
                f"docs/policy.md); convert it back with {fix}.float()"
            ) from None


def check_observation(obs: torch.Tensor, obs_dim: int, groups: GroupSpec | None = None) -> None:
    """Refuse (one :class:`GatetraceError`) an observation that is not ``[..., obs_dim]`` with
    finite entries: the network would return NaN for it, or fail deep inside a product. With
    ``groups`` the error names the first bad entry's group too."""
    if not isinstance(obs, torch.Tensor):
        raise GatetraceError(
            f"observation must be a torch.Tensor, got {type(obs).__module__}.{type(obs).__name__}"
            " (convert it with torch.as_tensor)"
        )
    if obs.is_complex():  # (the cast to float32 dropped the imaginary parts, with a warning)
        raise GatetraceError(
            f"observation of dtype {str(obs.dtype).removeprefix('torch.')}: the policy takes "
            "real-valued observations (it computes in float32)"
        )
    if obs.dim() < 2 or obs.shape[-1] != obs_dim:
        raise GatetraceError(
            f"observation of shape {tuple(obs.shape)}: the policy's grouping covers {obs_dim} "
            f"entries, so it takes [N, {obs_dim}] (or [T, N, {obs_dim}])"
        )
    finite = torch.isfinite(obs)
    if not bool(finite.all()):
        at = tuple(int(i) for i in (~finite).nonzero()[0])
        bad = counted(int((~finite).sum()), "NaN or infinite entry", "NaN or infinite entries")
        raise GatetraceError(
            f"observation holds {bad}, the first at index {at}{_group_text(at, groups)}; the "
            "policy needs finite inputs"
        )
    if obs.is_floating_point() and torch.finfo(obs.dtype).max > _FLOAT32_MAX:
        # (the network casts to float32: a float64 entry past its range became inf there, and
        # every output NaN without a word)
        over = obs.abs() > _FLOAT32_MAX
        if bool(over.any()):
            at = tuple(int(i) for i in over.nonzero()[0])
            bad = counted(int(over.sum()), "entry", "entries")
            raise GatetraceError(
                f"observation holds {bad} beyond float32's range (±3.4e38), which the policy "
                f"computes in, the first ({float(obs[at]):g}) at index {at}"
                f"{_group_text(at, groups)}"
            )


_FLOAT32_MAX = float(torch.finfo(torch.float32).max)


def _group_text(at: tuple[int, ...], groups: GroupSpec | None) -> str:
    """`` (entry j, group 'name', entries [start, stop))`` of the bad entry at index ``at``,
    with ``groups`` (an env of one's own: which of its parts gave it), else empty."""
    if groups is None:
        return ""
    g = groups.group_of(at[-1])
    return f" (entry {at[-1]}, group {g.name!r}, entries [{g.start}, {g.stop}))"


def _inference_step(
    lstm: nn.LSTM, cache: dict[Any, tuple[torch.Tensor, ...]], x: torch.Tensor,
    h: torch.Tensor, c: torch.Tensor, low: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, State]:  # fmt: skip
    """One step of ``lstm`` without gradients: ``x [B, F]``, ``h``, ``c`` ``[L, B, H]``.

    The same cell as PyTorch's (gate order i, f, g, o), on contiguous transposed copies of the
    weights (in bfloat16 the recurrent ones as they are, for :func:`masked_lstm`'s product
    W·hᵀ) made at the first step inside :meth:`GroupGatedPolicy.frozen_weights` and kept in
    ``cache`` until it ends. oneDNN's LSTM prepares its weights at every call, which for one
    step of 160 sequences of the paper's 512 units made it 1.0–1.6× slower than this cell
    (``benchmarks/lstm_inference_step.py``, docs/policy.md). ``low``: the dtype of the
    products (bfloat16 under autocast, with copies in it, the same arithmetic as
    :func:`masked_lstm`'s; the masked layer would cast both weight matrices again at every
    step); the state, the gates and the sums stay float32.
    """
    hidden = lstm.hidden_size
    hs, cs = [], []
    inp = x
    for k in range(lstm.num_layers):
        w_ih, w_hh = getattr(lstm, f"weight_ih_l{k}"), getattr(lstm, f"weight_hh_l{k}")
        b_ih, b_hh = getattr(lstm, f"bias_ih_l{k}"), getattr(lstm, f"bias_hh_l{k}")
        key = (k, low)
        # the copies are remade if a weight was written in place (load_state_dict, most
        # optimizers) or replaced since; PyTorch's fused Adam step bumps no version counter,
        # so an optimizer step inside a block is still the caller's promise not to make. A
        # weight made inside torch.inference_mode keeps no version counter (reading it was
        # torch's RuntimeError): its storage alone tells a replaced one
        stamp = tuple(
            (-1 if w.is_inference() else w._version, w.data_ptr()) for w in (w_ih, w_hh, b_ih, b_hh)
        )
        if key not in cache or cache[key][0] != stamp:
            # bfloat16: the recurrent weights as they are, for masked_lstm's product W·hᵀ
            w_hh_c = w_hh.t().contiguous() if low == torch.float32 else w_hh.to(low)
            cache[key] = (stamp, w_ih.t().contiguous().to(low), w_hh_c, b_ih + b_hh)
        _, w_ih_t, w_hh_c, bias = cache[key]
        if low == torch.float32:
            a = torch.addmm(bias, inp, w_ih_t).addmm_(h[k], w_hh_c)
        else:
            a = torch.mm(inp.to(low), w_ih_t).float().add_(bias)
            a = torch.add(a, torch.mm(w_hh_c, h[k].to(low).t()).t(), out=a)
        torch.sigmoid_(a[:, : 2 * hidden])
        torch.tanh_(a[:, 2 * hidden : 3 * hidden])
        torch.sigmoid_(a[:, 3 * hidden :])
        i, f, g, o = a.chunk(4, dim=1)
        c_new = torch.addcmul(f * c[k], i, g)
        inp = o * torch.tanh(c_new)
        hs.append(inp)
        cs.append(c_new)
    return inp.unsqueeze(0), (torch.stack(hs), torch.stack(cs))


class _FrontMixin:
    """The feed-forward front shared by :class:`GroupGatedPolicy` and the SB3 extractor: the
    input gain, the group encoders and gate (eq. 3–13), the gated-embedding and raw branches
    (eq. 15–17) and their fusion (eq. 18–19). Mixed into an ``nn.Module``, so the parameter
    names stay ``encoder.*``, ``group_branch.*``, ``raw_branch.*``, ``fusion.*``."""

    def _init_front(self, config: PolicyConfig) -> None:
        self.encoder = GroupEncoder(config)
        # (this module's forward checks the observation and applies the gain)
        self.encoder.checked_upstream = True
        self.group_branch = _mlp(
            [self.encoder.embed_dim] + [config.fusion_width] * config.fusion_layers
        )
        self.raw_branch = _mlp([config.obs_dim, config.raw_width])
        self.fusion = _mlp([config.fusion_width + config.raw_width, config.fusion_width])
        gain = _entry_gain(config)
        self.register_buffer("input_gain", gain, persistent=False)  # type: ignore[attr-defined]
        self._gained = bool(config.input_gain)

    def _front(self, obs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``obs [N, D]`` → (fused ``[N, fusion_width]``, g, p, β ``[N, K]``)."""
        obs = obs.float()
        if self._gained:
            obs = obs * self.input_gain
        z, gates, shares, weights = self.encoder(obs)
        with torch.autocast(obs.device.type, enabled=False):  # see GroupEncoder.forward
            raw = self.raw_branch(obs)
        fused = self.fusion(torch.cat([self.group_branch(z), raw], dim=-1))
        return fused, gates, shares, weights


class GroupGatedPolicy(_FrontMixin, nn.Module):
    """Recurrent actor-critic with group gates; every forward returns a :class:`PolicyOutput`.

    Call with a step ``obs [B, D]`` or a sequence ``obs [T, B, D]``; ``state`` is ``(h, c)``,
    each ``[lstm_layers, B, lstm_hidden]`` (zeros from :meth:`initial_state`);
    ``episode_start`` (``[B]`` or ``[T, B]``, 1 where the observation is an episode's first)
    zeroes the recurrent state before that step.
    """

    #: The MultiDiscrete ``start`` per action axis of the env the policy's run trained on (the
    #: env got each choice index plus it), as the loaders of a run's files set it
    #: (:func:`gatetrace.train.checkpoint.load_policy`: the run's recorded ``action_start``;
    #: for a run made before it was recorded, 0 on the urban drone env, else not known);
    #: ``rollout_env`` and the urban drone's rollouts refuse an env of another start. None: not
    #: known (a policy built here, an own env's run made before the record, or a model file
    #: saved without its run), and no env's start is refused.
    action_start: tuple[int, ...] | None = None
    #: The file the policy was loaded from (set by ``load_policy``), named in its errors.
    loaded_from: str | None = None

    def __init__(self, config: PolicyConfig) -> None:
        check_kind(config, PolicyConfig, "the policy config", "policy_preset(name) makes one")
        super().__init__()
        self.config = config
        self._init_front(config)
        self.trunk = _mlp([config.fusion_width] + [config.trunk_width] * config.trunk_depth)
        trunk_out = config.trunk_width if config.trunk_depth > 0 else config.fusion_width
        self.lstm = nn.LSTM(trunk_out, config.lstm_hidden, num_layers=config.lstm_layers)
        # LSTM: variance-preserving input weights, orthogonal recurrent weights, forget bias 1.
        h = config.lstm_hidden
        for name, param in self.lstm.named_parameters():
            if name.startswith("weight_ih"):
                nn.init.normal_(param, std=1.0 / math.sqrt(param.shape[1]))
            elif name.startswith("weight_hh"):
                nn.init.orthogonal_(param)
            else:
                nn.init.zeros_(param)
                if name.startswith("bias_ih"):
                    nn.init.ones_(param[h : 2 * h])
        self.n_axes = len(config.action_nvec)
        self.n_choices = config.action_nvec[0]
        head_in = [config.lstm_hidden, *config.head_hidden]
        # Near-uniform initial policy (gain 0.01) and unit-scale value, as in common PPO practice.
        self.policy_head = nn.Sequential(
            _mlp(head_in), _linear(head_in[-1], self.n_axes * self.n_choices, gain=0.01)
        )
        self.value_head = nn.Sequential(_mlp(head_in), _linear(head_in[-1], 1, gain=1.0))

    @contextlib.contextmanager
    def frozen_weights(self) -> Iterator[GroupGatedPolicy]:
        """A block in which the weights do not change (an inference loop: a rollout, an
        evaluation, the trainer's collection of a buffer). Inside it, single steps without
        gradients run the LSTM cell on transposed copies of its weights made once
        (:func:`_inference_step`), not PyTorch's LSTM, which prepares its weights at every call.
        The copies are dropped when the block ends; the results are the same to float rounding
        (tested). Blocks nest (the inner one shares the outer one's copies), and copies are
        remade when a weight is written in place or replaced, except by a fused optimizer step,
        which belongs outside the block."""
        lstm = self.lstm
        depth = _BLOCK_DEPTH.get(lstm, 0)
        if depth == 0:
            _STEP_CACHES[lstm] = {}
        _BLOCK_DEPTH[lstm] = depth + 1
        try:
            yield self
        finally:
            _BLOCK_DEPTH[lstm] = depth
            if depth == 0:
                del _STEP_CACHES[lstm], _BLOCK_DEPTH[lstm]

    @torch.no_grad()
    def scale_action_logits(self, factor: float) -> None:
        """Multiply every action logit by ``factor`` > 0 from now on (the policy head's last
        layer scaled in place): a temperature of 1 / ``factor`` built into the weights. The
        most likely action of every state stays; ``factor`` > 1 makes the policy sharper."""
        real = isinstance(factor, numbers.Real) and not isinstance(factor, bool)
        if not real or not factor > 0 or not math.isfinite(factor):  # (np.float32 is real)
            raise GatetraceError(f"the logit factor must be a positive number, got {factor!r}")
        factor = float(factor)
        last = self.policy_head[-1]
        last.weight.mul_(factor)
        last.bias.mul_(factor)

    def initial_state(self, batch: int) -> State:
        """Zero recurrent state ``(h, c)``, each ``[lstm_layers, batch, lstm_hidden]``."""
        if not (isinstance(batch, numbers.Integral) and not isinstance(batch, bool)) or batch < 0:
            raise GatetraceError(f"the batch must be a whole number ≥ 0, got {batch!r}")
        shape = (self.config.lstm_layers, int(batch), self.config.lstm_hidden)
        device = self.lstm.weight_hh_l0.device
        # float32, the state's dtype, whatever torch's default dtype is now (under a float64
        # default the forward refused the state initial_state gave it)
        zeros = torch.zeros(shape, device=device, dtype=torch.float32)
        return zeros, zeros.clone()

    def check_float32(self) -> None:
        """Refuse (one :class:`GatetraceError`) weights of another dtype than float32: the
        network casts its inputs and keeps its states in float32 (bfloat16 products come from
        ``torch.autocast``), so after ``policy.double()``, ``.half()`` or ``.to(bfloat16)``
        every forward was a RuntimeError of a product of mismatched dtypes."""
        check_float32(self)

    def features(self, obs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The feed-forward part: ``obs [N, D]`` → (x̄ ``[N, F]``, g, p, β ``[N, K]``); an
        observation the forward would refuse (NaN, another width) is refused here too."""
        check_observation(obs, self.config.obs_dim, self.config.groups)
        if obs.dim() != 2:
            raise GatetraceError(f"observation of shape {tuple(obs.shape)}: features takes [N, D]")
        return self._features(obs)

    def _features(self, obs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        # (unchecked: the forward has checked its observation, and the ONNX export traces this)
        fused, gates, shares, weights = self._front(obs)
        return self.trunk(fused), gates, shares, weights

    def forward(
        self,
        obs: torch.Tensor,
        state: State,
        episode_start: torch.Tensor | None = None,
    ) -> PolicyOutput:
        check_observation(obs, self.config.obs_dim, self.config.groups)
        if obs.dim() > 3:
            raise GatetraceError(f"observation of shape {tuple(obs.shape)}: at most [T, N, D]")
        single = obs.dim() == 2
        seq = obs.unsqueeze(0) if single else obs
        steps, batch = seq.shape[0], seq.shape[1]
        if steps == 0:  # (an IndexError of the reset mask; a batch of 0 is one of no rows)
            raise GatetraceError(
                f"observation of shape {tuple(obs.shape)}: a sequence [T, N, D] needs T ≥ 1 steps"
            )
        if not is_state_pair(state):
            kind = type(state).__name__
            if isinstance(state, tuple | list):
                kind += " of " + ", ".join(type(s).__name__ for s in state)
            raise GatetraceError(
                f"state must be the pair (h, c) of tensors from initial_state or from the "
                f"previous step's output, got {kind}"
            )
        if state[0].dtype != torch.float32 or state[1].dtype != torch.float32:
            raise GatetraceError(
                f"recurrent state of dtypes {state[0].dtype}, {state[1].dtype}: the network "
                "runs in float32 (initial_state gives it)"
            )
        # the reset mask in float32 (the state's dtype), whatever the observation's
        mask = None if episode_start is None else reset_mask(episode_start)
        want = (self.config.lstm_layers, batch, self.config.lstm_hidden)
        if tuple(state[0].shape) != want or tuple(state[1].shape) != want:
            raise GatetraceError(
                f"recurrent state of shapes {tuple(state[0].shape)}, {tuple(state[1].shape)}; "
                f"expected {want} for a batch of {batch}"
            )
        if mask is None:
            starts = torch.zeros(steps, batch, dtype=torch.float32, device=seq.device)
        else:
            starts = mask.unsqueeze(0) if single else mask
            if tuple(starts.shape) != (steps, batch):
                raise GatetraceError(
                    f"episode_start of shape {tuple(mask.shape)}; expected "
                    f"{(batch,) if single else (steps, batch)}"
                )
        try:
            logits, value, gates, shares, weights, new_state = self._steps(seq, state, starts)
        except (RuntimeError, GatetraceError):
            # (only on the way out, so no step pays for it: weights of another dtype were a
            # RuntimeError of mismatched products, or the LSTM's dtype refusal)
            self.check_float32()
            raise
        if single:
            logits, value, gates, shares, weights = (
                t.squeeze(0) for t in (logits, value, gates, shares, weights)
            )
        return PolicyOutput(logits, value, gates, shares, weights, new_state)

    def _steps(
        self, seq: torch.Tensor, state: State, starts: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, State]:
        """The pass of :meth:`forward` over its checked inputs ``seq [T, N, D]``: logits
        ``[T, N, A, n]``, value ``[T, N]``, gates, shares, weights ``[T, N, K]``, state."""
        steps, batch = seq.shape[0], seq.shape[1]
        x, gates, shares, weights = self._features(seq.reshape(steps * batch, seq.shape[-1]))
        out, new_state = _lstm_with_resets(
            self.lstm, x.view(steps, batch, x.shape[-1]), state, starts
        )
        flat = out.reshape(steps * batch, out.shape[-1]).float()
        with torch.autocast(flat.device.type, enabled=False):  # the small heads stay float32
            logits = self.policy_head(flat).view(steps, batch, self.n_axes, self.n_choices)
            critic_in = flat.detach() if self.config.detach_critic else flat
            value = self.value_head(critic_in).view(steps, batch)
        k = self.config.num_groups
        gates, shares, weights = (t.view(steps, batch, k) for t in (gates, shares, weights))
        return logits, value, gates, shares, weights, new_state
