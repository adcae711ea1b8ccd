"""An LSTM layer with per-step state resets and a hand-written backward pass, for training.

PyTorch's LSTM cannot reset the state of single sequences in the middle of a call. Splitting
the sequences at their episode starts into a packed batch makes it run a generic per-step cell
on the CPU, whose backward pass accumulates every weight gradient once per step (a full
``[4H, H]`` read-modify-write per step); padding the segments densely instead wastes most of the
work when episodes are short. This layer takes the reset mask directly and computes what
cuDNN-style kernels compute: the input projection for all steps in one matrix product, the
recurrence step by step, and in the backward pass the weight gradients as one matrix product
over all steps. It is written by hand because no library offers it on the CPU.

Gate order and weights are PyTorch's (``weight_ih_l{k}`` rows i, f, g, o), so it runs on the
parameters of an ``nn.LSTM`` and its results equal the per-step loop with
``state *= (1 − start)`` (tested, with gradients). It has first derivatives only: its
backward pass runs outside autograd, so differentiating through it again (a gradient taken
with ``create_graph=True`` and then differentiated) raises PyTorch's "differentiate twice"
error instead of giving wrong second derivatives.
"""

from __future__ import annotations

from typing import Any

import torch
from torch.autograd.function import once_differentiable

from gatetrace._threads import launch_numba_pool
from gatetrace.errors import GatetraceError

__all__ = [
    "KERNEL_MAX_HIDDEN",
    "check_shapes",
    "compiled_steps",
    "is_state_pair",
    "masked_lstm",
    "reset_mask",
    "run_masked",
]


class _MaskedLSTMLayer(torch.autograd.Function):
    """One layer: ``x [T, B, F]``, ``keep [T, B, 1]`` (0 resets the state before step t)."""

    @staticmethod
    def forward(ctx, x, h0, c0, keep, w_ih, w_hh, b_ih, b_hh, low):  # type: ignore[override]
        # ``low``: the dtype of the matrix products (float32, or bfloat16 under CPU autocast);
        # the state, the gates and every sum stay float32
        steps, batch, feat = x.shape
        hidden = w_hh.shape[1]
        # the inputs and the states entering each step are kept in the products' dtype for the
        # backward pass's weight gradients (in bfloat16: cast once, not again there)
        x_low = x.reshape(steps * batch, feat).to(low)
        xw = torch.mm(x_low, w_ih.t().to(low)).float()
        xw = xw.add_(b_ih + b_hh).view(steps, batch, 4 * hidden)
        acts = x.new_empty(steps, batch, 4 * hidden)  # i, f, g, o after their nonlinearities
        h_in = x.new_empty(steps, batch, hidden, dtype=low)  # the (reset) state entering step t
        c_in = x.new_empty(steps, batch, hidden)
        tanh_c = x.new_empty(steps, batch, hidden)
        out = x.new_empty(steps, batch, hidden)
        # the backward pass runs the loop the forward pass ran, whatever the dispatch says then
        ctx.compiled = compiled_steps(x, hidden, low)
        if ctx.compiled:
            from gatetrace.policy._lstm_kernels import forward_steps

            launch_numba_pool()  # (its first parallel kernel reset torch's thread count)
            # float32 and C-ordered whatever the initial state is, as the step loop's
            h_n, c_n = out.new_empty(batch, hidden), out.new_empty(batch, hidden)
            forward_steps(
                xw.numpy(), w_hh.detach().t().contiguous().numpy(), _numpy(keep.squeeze(-1)),
                _numpy(h0), _numpy(c0), acts.numpy(), h_in.numpy(), c_in.numpy(),
                tanh_c.numpy(), out.numpy(), h_n.numpy(), c_n.numpy(),
            )  # fmt: skip
            ctx.save_for_backward(x_low, keep, w_ih, w_hh, acts, h_in, c_in, tanh_c)
            ctx.low = low
            return out, h_n, c_n
        # float32 from the start, as the compiled loop's (a state of 0 steps passes through)
        h, c = h0.float(), c0.float()
        # float32: a contiguous transposed copy; a small-batch product with it ran about twice
        # as fast as with the transposed view, and addmm(out=) was slower than mm and an add.
        # bfloat16: the transposed product W·hᵀ, which ran 1.4–1.6× faster than h·Wᵀ with its
        # add (measured once while profiling; the same numbers there)
        w_hh_t = w_hh.t().contiguous() if low == torch.float32 else w_hh.to(low)
        for t in range(steps):
            hm = torch.mul(h, keep[t], out=h_in[t])
            cm = torch.mul(c, keep[t], out=c_in[t])
            if low == torch.float32:
                a = torch.mm(hm, w_hh_t, out=acts[t]).add_(xw[t])
            else:
                a = torch.add(xw[t], torch.mm(w_hh_t, hm.t()).t(), out=acts[t])
            torch.sigmoid_(a[:, : 2 * hidden])
            torch.tanh_(a[:, 2 * hidden : 3 * hidden])
            torch.sigmoid_(a[:, 3 * hidden :])
            i, f, g, o = a.chunk(4, dim=1)
            c = torch.addcmul(f * cm, i, g)
            tc = torch.tanh(c, out=tanh_c[t])
            h = torch.mul(o, tc, out=out[t])
        ctx.save_for_backward(x_low, keep, w_ih, w_hh, acts, h_in, c_in, tanh_c)
        ctx.low = low
        return out, h.clone(), c

    @staticmethod
    @once_differentiable  # no second derivatives: differentiating this backward pass raises
    def backward(ctx, d_out, d_hn, d_cn):  # type: ignore[override]
        if ctx.compiled:
            return _kernel_backward(ctx, d_out, d_hn, d_cn)
        x_low, keep, w_ih, w_hh, acts, h_in, c_in, tanh_c = ctx.saved_tensors
        low = ctx.low
        f32 = low == torch.float32
        # bfloat16: dhᵀ = Wᵀ·dᵀ on a contiguous copy of Wᵀ ran 2–2.5× faster than d·W
        w_hh_low = w_hh if f32 else w_hh.t().contiguous().to(low)
        steps, batch = acts.shape[:2]
        feat, hidden = x_low.shape[1], w_hh.shape[1]
        d_acts = torch.empty_like(acts)  # gradients at the gate pre-activations
        # their copies in the products' dtype, made step by step for the recurrent product and
        # used again for the weight gradients
        d_low = d_acts if f32 else torch.empty_like(acts, dtype=low)
        dh = d_hn if d_hn is not None else acts.new_zeros(batch, hidden)
        dc = d_cn if d_cn is not None else acts.new_zeros(batch, hidden)
        if d_out is None:
            d_out = acts.new_zeros(steps, batch, hidden)
        # Every factor that does not depend on the incoming gradients, for all steps at once
        # (a few large element-wise kernels instead of a dozen tiny ones per step):
        #   d_acts = dc_t · (g i(1−i), c_in f(1−f), i (1−g²)) for i, f, g and dh_t · tanh c o(1−o)
        #   for o;  dc_t = dc + dh_t · o (1 − tanh² c);  dc ← dc_t · f · keep
        i, f, g, o = acts.chunk(4, dim=2)
        coef = torch.empty_like(acts).view(steps, batch, 4, hidden)
        torch.mul(i, 1 - i, out=coef[:, :, 0]).mul_(g)
        torch.mul(f, 1 - f, out=coef[:, :, 1]).mul_(c_in)
        torch.mul(g, g, out=coef[:, :, 2]).neg_().add_(1).mul_(i)
        torch.mul(o, 1 - o, out=coef[:, :, 3]).mul_(tanh_c)
        dc_from_dh = (tanh_c * tanh_c).neg_().add_(1).mul_(o)
        carry = f * keep
        coef3 = coef[:, :, :3]
        d_view = d_acts.view(steps, batch, 4, hidden)
        for t in range(steps - 1, -1, -1):
            dh_t = d_out[t] + dh
            dc_t = torch.addcmul(dc, dh_t, dc_from_dh[t])
            torch.mul(dc_t.unsqueeze(1), coef3[t], out=d_view[t, :, :3])
            torch.mul(dh_t, coef[t, :, 3], out=d_view[t, :, 3])
            if f32:
                dh = torch.mm(d_acts[t], w_hh_low).mul_(keep[t])
            else:
                d_t = d_low[t].copy_(d_acts[t])
                dh = torch.mm(w_hh_low, d_t.t()).t().float().mul_(keep[t])
            dc = dc_t.mul_(carry[t])
        flat = d_acts.view(steps * batch, 4 * hidden)
        flat_low = d_low.view(steps * batch, 4 * hidden)
        d_x = torch.mm(flat_low, w_ih.to(low)).float().view(steps, batch, feat)
        d_w_ih = torch.mm(flat_low.t(), x_low).float()
        d_w_hh = torch.mm(flat_low.t(), h_in.view(steps * batch, hidden)).float()
        d_b = flat.sum(0)
        return d_x, dh, dc, None, d_w_ih, d_w_hh, d_b, d_b, None


#: Largest hidden size whose step loops run compiled (:mod:`gatetrace.policy._lstm_kernels`);
#: above it a step's products are large enough for PyTorch's per-call cost not to matter, and
#: the kernels' one-sequence-per-thread products, which read the recurrent weights once per
#: sequence, lose to a matrix product that reads them once per step (measured with
#: ``benchmarks/lstm_layer.py --hidden H``; docs/policy.md).
KERNEL_MAX_HIDDEN = 128


def compiled_steps(x: torch.Tensor, hidden: int, low: torch.dtype) -> bool:
    """Whether a layer of ``hidden`` units on ``x``'s device, with products in ``low``, runs
    the compiled step loops: float32 on the CPU, up to :data:`KERNEL_MAX_HIDDEN` units."""
    return x.device.type == "cpu" and low == torch.float32 and hidden <= KERNEL_MAX_HIDDEN


def _numpy(t: torch.Tensor) -> Any:
    """A float32, C-ordered NumPy view (or copy) of ``t`` for the kernels."""
    return t.detach().to(torch.float32).contiguous().numpy()


def _kernel_backward(ctx: Any, d_out: Any, d_hn: Any, d_cn: Any) -> tuple[Any, ...]:
    from gatetrace.policy._lstm_kernels import backward_steps

    x_low, keep, w_ih, w_hh, acts, h_in, c_in, tanh_c = ctx.saved_tensors
    steps, batch, gates = acts.shape
    hidden = gates // 4
    zeros = acts.new_zeros
    d_out = zeros(steps, batch, hidden) if d_out is None else d_out
    d_hn = zeros(batch, hidden) if d_hn is None else d_hn
    d_cn = zeros(batch, hidden) if d_cn is None else d_cn
    d_acts = torch.empty_like(acts)
    d_h0, d_c0 = zeros(batch, hidden), zeros(batch, hidden)
    backward_steps(
        _numpy(d_out), _numpy(d_hn), _numpy(d_cn), _numpy(keep.squeeze(-1)), _numpy(w_hh),
        acts.numpy(), c_in.numpy(), tanh_c.numpy(), d_acts.numpy(), d_h0.numpy(), d_c0.numpy(),
    )  # fmt: skip
    flat = d_acts.view(steps * batch, gates)
    d_x = torch.mm(flat, w_ih.detach()).view(steps, batch, x_low.shape[1])
    d_w_ih = torch.mm(flat.t(), x_low)
    d_w_hh = torch.mm(flat.t(), h_in.view(steps * batch, hidden))
    d_b = flat.sum(0)
    return d_x, d_h0, d_c0, None, d_w_ih, d_w_hh, d_b, d_b, None


def masked_lstm(
    lstm: torch.nn.LSTM,
    x: torch.Tensor,
    state: tuple[torch.Tensor, torch.Tensor],
    episode_start: torch.Tensor,
) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """Run the layers of ``lstm`` over ``x [T, B, F]`` from ``state`` (h, c ``[L, B, H]``),
    zeroing the state of sequence b before step t wherever ``episode_start[t, b]`` is 1
    (bools, or 0 and 1: :func:`reset_mask`).

    Returns the outputs ``[T, B, H]`` and the state after step T−1 (float32), like ``lstm``
    itself. ``x`` and the weights must be float32 and the shapes exactly these, as ``lstm``
    asks (no broadcasting; a :class:`GatetraceError` otherwise); under CPU autocast to bfloat16
    the products run in bfloat16.
    """
    starts = reset_mask(episode_start)
    check_shapes(lstm, x, state, starts)
    return run_masked(lstm, x, state, starts)


def reset_mask(episode_start: Any) -> torch.Tensor:
    """``episode_start`` as the float32 reset mask the layers multiply the state by (1 − it):
    a tensor of bools, or of 0 and 1 (1 where the observation is an episode's first). Anything
    else is one :class:`GatetraceError`: a bool mask was torch's ``RuntimeError`` of a bool
    subtraction, and a 2 (``terminated + truncated`` as numbers) negated the state, 0.5 halved
    it, without a word."""
    if not isinstance(episode_start, torch.Tensor):
        raise GatetraceError(
            "episode_start must be a torch.Tensor, got "
            f"{type(episode_start).__module__}.{type(episode_start).__name__} (convert it "
            "with torch.as_tensor)"
        )
    starts = episode_start.to(torch.float32)
    # s − s² is 0 for s in {0, 1} alone (NaN and ±inf give NaN): one kernel, a few µs (a
    # meta tensor, for shapes, holds no values to look at)
    if (
        episode_start.dtype != torch.bool
        and starts.device.type != "meta"
        and bool(torch.addcmul(starts, starts, starts, value=-1).any())
    ):
        bad = float(starts[(starts != 0) & (starts != 1)].reshape(-1)[0])
        raise GatetraceError(
            f"episode_start must hold 1 (an episode's first observation) or 0, got {bad:g}; "
            "give it as bools (terminated | truncated) or 0 and 1"
        )
    return starts


def run_masked(
    lstm: torch.nn.LSTM,
    x: torch.Tensor,
    state: tuple[torch.Tensor, torch.Tensor],
    episode_start: torch.Tensor,
) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """:func:`masked_lstm` for a caller that has checked the shapes (:func:`check_shapes`)."""
    dtypes = {x.dtype} | {p.dtype for p in lstm.parameters()}
    if dtypes != {torch.float32}:
        # the layer keeps its state, gates and sums in float32 (under CPU autocast only its
        # products run in bfloat16): another dtype failed deep inside either step loop
        names = ", ".join(sorted(str(d) for d in dtypes))
        raise GatetraceError(
            f"masked_lstm runs float32 inputs and weights only, got dtypes {names} "
            "(cast the LSTM and the input with .float())"
        )
    keep = (1.0 - episode_start).to(x.dtype).unsqueeze(-1)
    kind = x.device.type
    # a device without autocast (meta) cannot be asked whether it is on
    autocast = torch.amp.is_autocast_available(kind) and torch.is_autocast_enabled(kind)
    low = torch.get_autocast_dtype(kind) if autocast else torch.float32
    h0, c0 = state
    hs, cs = [], []
    inp = x
    for k in range(lstm.num_layers):
        inp, hn, cn = _MaskedLSTMLayer.apply(
            inp, h0[k], c0[k], keep,
            getattr(lstm, f"weight_ih_l{k}"), getattr(lstm, f"weight_hh_l{k}"),
            getattr(lstm, f"bias_ih_l{k}"), getattr(lstm, f"bias_hh_l{k}"), low,
        )  # fmt: skip
        hs.append(hn)
        cs.append(cn)
    return inp, (torch.stack(hs), torch.stack(cs))


def is_state_pair(state: Any) -> bool:
    """Whether ``state`` is a pair ``(h, c)`` (tuple or list) of tensors."""
    return (
        isinstance(state, tuple | list)
        and len(state) == 2
        and all(isinstance(s, torch.Tensor) for s in state)
    )


def check_shapes(
    lstm: torch.nn.LSTM,
    x: torch.Tensor,
    state: tuple[torch.Tensor, torch.Tensor],
    episode_start: torch.Tensor,
) -> None:
    """Refuse shapes that are not exactly ``x [T, B, F]``, ``episode_start [T, B]`` and ``h``,
    ``c`` ``[L, B, H]`` for ``lstm``: PyTorch's loop broadcast some of them (a state of one
    sequence, a reset mask of one column) and the compiled loop read past the arrays there.
    An LSTM the masked layer does not run (batch-first, bidirectional, projected, without
    biases) is refused too, whether the call has resets inside or not: without them
    ``nn.LSTM`` itself ran it, a batch-first one reading ``x`` as ``[B, T, F]`` without a word
    where T = B, and with them the same call was a ``ValueError``."""
    # (each was an AttributeError of a missing .batch_first, .dim() or .shape)
    if not isinstance(lstm, torch.nn.LSTM):
        raise GatetraceError(f"the LSTM must be a torch.nn.LSTM, got {type(lstm).__name__}")
    if not isinstance(x, torch.Tensor):
        raise GatetraceError(
            f"the LSTM input must be a torch.Tensor [T, B, F], got {type(x).__name__}"
        )
    if not is_state_pair(state):
        raise GatetraceError(
            f"the LSTM state must be the pair (h, c) of tensors, got {type(state).__name__}"
        )
    unsupported = [
        setting
        for setting, on in (
            ("batch_first=True", lstm.batch_first),
            ("bidirectional=True", lstm.bidirectional),
            (f"proj_size={lstm.proj_size}", bool(lstm.proj_size)),
            ("bias=False", not lstm.bias),
        )
        if on
    ]
    if unsupported:
        raise GatetraceError(
            f"an LSTM of {', '.join(unsupported)}: the reset-masked LSTM runs LSTMs of "
            "batch_first=False (inputs [T, B, F]), bidirectional=False, proj_size=0 and bias=True"
        )
    feat = lstm.input_size
    if x.dim() != 3 or x.shape[2] != feat:
        raise GatetraceError(f"LSTM input of shape {tuple(x.shape)}; expected [T, B, {feat}]")
    steps, batch = x.shape[:2]
    if tuple(episode_start.shape) != (steps, batch):
        raise GatetraceError(
            f"LSTM episode_start of shape {tuple(episode_start.shape)}; expected "
            f"{(steps, batch)} for an input of shape {tuple(x.shape)}"
        )
    want = (lstm.num_layers, batch, lstm.hidden_size)
    shapes = tuple(tuple(s.shape) for s in state)
    if len(shapes) != 2 or any(s != want for s in shapes):
        raise GatetraceError(f"LSTM state of shapes {shapes}; expected h and c of {want}")
