"""The masked LSTM layer's compiled step loops (gatetrace.policy._lstm_kernels)."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.errors import GatetraceError
from gatetrace.policy import _lstm
from gatetrace.policy._lstm_kernels import _exp_in_place


def _exp(z: np.ndarray) -> np.ndarray:
    z = np.array(z, dtype=np.float32)
    bits = np.empty(z.size, np.int32)
    _exp_in_place(z, np.empty_like(z), bits, bits.view(np.float32), z.size)
    return z


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-87.0, 88.0, width=32), min_size=1, max_size=70))
def test_exp_is_within_two_float32_units_of_the_exact_value(values) -> None:
    z = np.array(values, np.float32)
    exact = np.exp(z.astype(np.float64))
    got = _exp(z).astype(np.float64)
    assert np.all(np.abs(got - exact) <= 2 * np.spacing(exact.astype(np.float32)))


def test_exp_saturates_beyond_the_float32_range_and_keeps_nan() -> None:
    got = _exp([-1e4, -np.inf, 1e4, np.inf, np.nan, 0.0])
    lo, hi = np.exp(np.float32(-87.0)), np.exp(np.float32(88.0))
    np.testing.assert_allclose(got[:4], [lo, lo, hi, hi], rtol=1e-6)
    assert np.isnan(got[4]) and got[5] == 1.0
    # the sigmoid and tanh built on it reach their limits there
    sig = 1.0 / (1.0 + _exp([-1e4, 1e4]))
    assert sig[0] == 1.0 and sig[1] < 1e-37


def _layer(hidden: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    lstm = torch.nn.LSTM(6, hidden)
    steps, batch = 7, 9
    x = torch.randn(steps, batch, 6, generator=gen, requires_grad=True)
    state = tuple(torch.randn(1, batch, hidden, generator=gen) for _ in range(2))
    starts = (torch.rand(steps, batch, generator=gen) < 0.25).float()
    starts[3, 0] = 1.0
    return lstm, x, state, starts


def _run(lstm, x, state, starts):
    lstm.zero_grad()
    x.grad = None
    out, (h, c) = _lstm.masked_lstm(lstm, x, state, starts)
    (out.square().sum() + (h * c).sum()).backward()
    return [out, h, c, x.grad] + [p.grad for p in lstm.parameters()]


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs two numba threads")
def test_compiled_steps_give_the_same_bits_on_any_thread_count() -> None:
    layer = _layer(hidden=10)
    assert _lstm.compiled_steps(layer[1], 10, torch.float32)
    before = numba.get_num_threads()
    try:
        results = []
        for threads in (1, 2):
            numba.set_num_threads(threads)
            results.append([t.clone() for t in _run(*layer)])
    finally:
        numba.set_num_threads(before)
    for one, two in zip(*results, strict=True):
        assert torch.equal(one, two)


def test_a_nan_weight_gives_nan_outputs_in_both_step_loops(monkeypatch) -> None:
    # a diverged weight must show in the outputs (the exp's range clamp must not hide it)
    lstm, x, state, starts = _layer(hidden=4)
    with torch.no_grad():
        lstm.weight_hh_l0[5, 2] = float("nan")
    compiled, _ = _lstm.masked_lstm(lstm, x, state, starts)
    monkeypatch.setattr(_lstm, "KERNEL_MAX_HIDDEN", 0)
    plain, _ = _lstm.masked_lstm(lstm, x, state, starts)
    assert torch.equal(torch.isnan(compiled), torch.isnan(plain))
    assert bool(torch.isnan(compiled).any())


def test_only_small_float32_cpu_layers_run_compiled() -> None:
    x = torch.zeros(1)
    limit = _lstm.KERNEL_MAX_HIDDEN
    assert _lstm.compiled_steps(x, limit, torch.float32)
    assert not _lstm.compiled_steps(x, limit + 1, torch.float32)
    assert not _lstm.compiled_steps(x, 4, torch.bfloat16)
    assert not _lstm.compiled_steps(torch.zeros(1, device="meta"), 4, torch.float32)


@settings(max_examples=25, deadline=None)
@given(
    steps=st.integers(0, 6),
    batch=st.integers(1, 5),
    hidden=st.integers(1, 9),
    layers=st.integers(1, 2),
    reset=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**16),
)
def test_compiled_steps_equal_pytorchs_step_loop_for_any_shape(
    steps, batch, hidden, layers, reset, seed
) -> None:
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    lstm = torch.nn.LSTM(3, hidden, num_layers=layers)
    x = torch.randn(steps, batch, 3, generator=gen)
    state = tuple(torch.randn(layers, batch, hidden, generator=gen) for _ in range(2))
    starts = (torch.rand(steps, batch, generator=gen) < reset).float()
    weight = torch.randn(steps, batch, hidden, generator=gen)
    results = []
    for limit in (_lstm.KERNEL_MAX_HIDDEN, 0):  # compiled, then PyTorch's loop
        before, _lstm.KERNEL_MAX_HIDDEN = _lstm.KERNEL_MAX_HIDDEN, limit
        try:
            lstm.zero_grad()
            xg = x.clone().requires_grad_(True)
            s0 = tuple(s.clone().requires_grad_(True) for s in state)
            out, (h, c) = _lstm.masked_lstm(lstm, xg, s0, starts)
            ((out * weight).sum() + (h * c).sum()).backward()
        finally:
            _lstm.KERNEL_MAX_HIDDEN = before
        grads = [xg.grad, s0[0].grad, s0[1].grad] + [p.grad for p in lstm.parameters()]
        results.append([out, h, c] + [torch.zeros(()) if g is None else g for g in grads])
    for compiled, plain in zip(*results, strict=True):
        torch.testing.assert_close(compiled, plain, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("limit", [_lstm.KERNEL_MAX_HIDDEN, 0], ids=["compiled", "pytorch"])
def test_second_derivatives_through_the_layer_are_refused_not_wrong(monkeypatch, limit) -> None:
    # the backward pass is hand-written: a gradient taken with create_graph=True is right, and
    # differentiating it again raises (the compiled loop's gradient had no graph, so a loss
    # mixing it with other terms silently took it as a constant)
    monkeypatch.setattr(_lstm, "KERNEL_MAX_HIDDEN", limit)
    lstm, x, state, starts = _layer(hidden=4)
    out, _ = _lstm.masked_lstm(lstm, x, state, starts)
    (grad,) = torch.autograd.grad(out.square().sum(), x, create_graph=True)
    out, _ = _lstm.masked_lstm(lstm, x, state, starts)
    (plain,) = torch.autograd.grad(out.square().sum(), x)
    torch.testing.assert_close(grad, plain)
    with pytest.raises(RuntimeError, match="differentiate twice"):
        (grad.square().sum() + out.sum()).backward()


def test_compiled_steps_return_a_float32_contiguous_state_as_pytorchs_loop_does(
    monkeypatch,
) -> None:
    # the last state took the initial state's dtype and strides (float64 for a float64 state,
    # column-major for a transposed one, which also compiled the kernel again for that layout)
    lstm, x, _, starts = _layer(hidden=4)
    gen = torch.Generator().manual_seed(1)
    h0 = torch.randn(4, 9, generator=gen, dtype=torch.float64).t().unsqueeze(0)
    c0 = torch.randn(4, 9, generator=gen).t().unsqueeze(0)
    results = []
    for limit in (_lstm.KERNEL_MAX_HIDDEN, 0):
        monkeypatch.setattr(_lstm, "KERNEL_MAX_HIDDEN", limit)
        s0 = (h0.clone().requires_grad_(True), c0.clone().requires_grad_(True))
        lstm.zero_grad()
        out, (h, c) = _lstm.masked_lstm(lstm, x, s0, starts)
        assert h.dtype == c.dtype == torch.float32
        assert h.is_contiguous() and c.is_contiguous()
        (out.sum() + (h * c).sum()).backward()
        assert s0[0].grad.dtype == torch.float64
        results.append([out, h, c, s0[0].grad, s0[1].grad])
    for compiled, plain in zip(*results, strict=True):
        torch.testing.assert_close(compiled, plain, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("limit", [_lstm.KERNEL_MAX_HIDDEN, 0], ids=["compiled", "pytorch"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("part", ["input", "weights"])
def test_a_layer_not_in_float32_is_refused_with_one_clear_error(
    monkeypatch, limit, dtype, part
) -> None:
    # both loops failed deep inside (a dtype mismatch of a product's out=, NumPy's float16)
    monkeypatch.setattr(_lstm, "KERNEL_MAX_HIDDEN", limit)
    lstm, x, state, starts = _layer(hidden=4)
    if part == "input":
        x = x.detach().to(dtype)
    else:
        lstm = lstm.to(dtype)
    with pytest.raises(GatetraceError, match=rf"float32 inputs and weights only.*{dtype}"):
        _lstm.masked_lstm(lstm, x, state, starts)


def test_the_layer_runs_on_the_meta_device_for_shapes() -> None:
    # asking a device without autocast whether autocast is on raised before any step loop
    lstm = torch.nn.LSTM(3, 4, num_layers=2).to("meta")
    x = torch.empty(5, 2, 3, device="meta", requires_grad=True)
    state = tuple(torch.empty(2, 2, 4, device="meta") for _ in range(2))
    out, (h, c) = _lstm.masked_lstm(lstm, x, state, torch.zeros(5, 2, device="meta"))
    assert out.device.type == "meta" and out.shape == (5, 2, 4)
    assert h.shape == c.shape == (2, 2, 4)
    out.sum().backward()
    assert x.grad.shape == x.shape and lstm.weight_hh_l1.grad.shape == (16, 4)


@pytest.mark.parametrize("limit", [_lstm.KERNEL_MAX_HIDDEN, 0], ids=["compiled", "pytorch"])
@pytest.mark.parametrize(
    "case, pattern",
    [
        ("starts of one column", r"episode_start of shape \(7, 1\); expected \(7, 9\)"),
        ("starts of one step", r"episode_start of shape \(1, 9\); expected \(7, 9\)"),
        ("starts [T, B, 1]", r"episode_start of shape \(7, 9, 1\)"),
        ("state of one sequence", r"state of shapes \(\(1, 1, 4\), \(1, 1, 4\)\); expected"),
        ("state of too few sequences", r"state of shapes \(\(1, 8, 4\).*\(1, 9, 4\)"),
        ("state too wide", r"state of shapes \(\(1, 9, 5\)"),
        ("input too wide", r"input of shape \(7, 9, 7\); expected \[T, B, 6\]"),
    ],
)
def test_shapes_other_than_the_layers_are_refused_in_both_loops(
    monkeypatch, limit, case, pattern
) -> None:
    # the compiled loop read past its arrays for a state or reset mask of too few sequences or
    # steps (garbage outputs, no error), where PyTorch's loop broadcast or failed inside
    monkeypatch.setattr(_lstm, "KERNEL_MAX_HIDDEN", limit)
    lstm, x, (h, c), starts = _layer(hidden=4)
    if case == "starts of one column":
        starts = starts[:, :1]
    elif case == "starts of one step":
        starts = starts[:1]
    elif case == "starts [T, B, 1]":
        starts = starts.unsqueeze(-1)
    elif case == "state of one sequence":
        h, c = h[:, :1], c[:, :1]
    elif case == "state of too few sequences":
        h, c = h[:, :8], c[:, :8]
    elif case == "state too wide":
        h, c = torch.cat([h, h[..., :1]], -1), torch.cat([c, c[..., :1]], -1)
    else:
        x = torch.cat([x, x[..., :1]], -1)
    with pytest.raises(GatetraceError, match=pattern):
        _lstm.masked_lstm(lstm, x, (h, c), starts)


def _both_loops(monkeypatch, fn):
    results = []
    for limit in (_lstm.KERNEL_MAX_HIDDEN, 0):  # compiled, then PyTorch's loop
        monkeypatch.setattr(_lstm, "KERNEL_MAX_HIDDEN", limit)
        results.append([t.detach().clone() for t in fn()])
    return results


@pytest.mark.parametrize(
    "case",
    ["transposed x", "state columns", "no_grad", "inference_mode", "two calls", "saturated"],
)
def test_compiled_steps_equal_pytorchs_loop_for_the_inputs_the_layer_meets(
    monkeypatch, case
) -> None:
    lstm, x, (h, c), starts = _layer(hidden=5)
    if case == "transposed x":  # a [B, T, F] buffer seen as [T, B, F]
        x = x.detach().transpose(0, 1).contiguous().transpose(0, 1).requires_grad_(True)
    elif case == "state columns":  # the minibatch's initial states, as seqs.h0[:, mb]
        h, c = (torch.randn(9, 1, 5).transpose(0, 1)[:, torch.arange(8, -1, -1)] for _ in "hc")
        h, c = h.transpose(1, 2).contiguous().transpose(1, 2), c
    elif case == "saturated":  # pre-activations of about ±1e4
        with torch.no_grad():
            lstm.weight_ih_l0.mul_(1e4)

    def run():
        lstm.zero_grad()
        xg = x.detach().clone().requires_grad_(True)
        if case in ("no_grad", "inference_mode"):
            with torch.no_grad() if case == "no_grad" else torch.inference_mode():
                out, (hn, cn) = _lstm.masked_lstm(lstm, xg, (h, c), starts)
            return [out, hn, cn]
        out, (hn, cn) = _lstm.masked_lstm(lstm, xg, (h, c), starts)
        loss = out.square().sum() + (hn * cn).sum()
        if case == "two calls":  # the same weights twice in one graph, the state carried
            out2, _ = _lstm.masked_lstm(lstm, 2 * xg, (hn, cn), starts)
            loss = loss + out2.sum()
        loss.backward()
        return [out, hn, cn, xg.grad] + [p.grad for p in lstm.parameters()]

    compiled, plain = _both_loops(monkeypatch, run)
    for one, two in zip(compiled, plain, strict=True):
        torch.testing.assert_close(one, two, rtol=1e-5, atol=1e-5)


def test_an_infinite_input_gives_the_same_finite_outputs_in_both_loops(monkeypatch) -> None:
    # saturated gates: the outputs stay finite (and equal); the gradients are not finite at
    # the same places (NaN in PyTorch's loop, where its sigmoid rounds to exactly 0, ±inf or
    # NaN in the compiled one, whose sigmoid bottoms out at about 6e-39)
    lstm, x, state, starts = _layer(hidden=4)
    x = x.detach().clone()
    x[2, 1, 0] = float("inf")

    def run():
        lstm.zero_grad()
        out, _ = _lstm.masked_lstm(lstm, x, state, starts)
        out.square().sum().backward()
        return [out, lstm.weight_ih_l0.grad]

    (out, grad), (plain_out, plain_grad) = _both_loops(monkeypatch, run)
    assert bool(torch.isfinite(out).all())
    torch.testing.assert_close(out, plain_out, rtol=1e-5, atol=1e-5)
    assert torch.equal(torch.isfinite(grad), torch.isfinite(plain_grad))


@pytest.mark.parametrize("limit", [_lstm.KERNEL_MAX_HIDDEN, 0], ids=["compiled", "pytorch"])
def test_a_sequence_of_no_steps_passes_the_state_through_in_float32(monkeypatch, limit) -> None:
    # PyTorch's loop returned a float64 initial state of 0 steps as it was
    monkeypatch.setattr(_lstm, "KERNEL_MAX_HIDDEN", limit)
    lstm = torch.nn.LSTM(3, 4)
    h0 = torch.randn(1, 2, 4, dtype=torch.float64)
    c0 = torch.randn(1, 2, 4, dtype=torch.float64)
    out, (h, c) = _lstm.masked_lstm(lstm, torch.randn(0, 2, 3), (h0, c0), torch.zeros(0, 2))
    assert out.shape == (0, 2, 4)
    assert h.dtype == c.dtype == torch.float32
    assert torch.equal(h, h0.float()) and torch.equal(c, c0.float())


@pytest.mark.parametrize("forward_limit", [_lstm.KERNEL_MAX_HIDDEN, 0])
def test_the_backward_pass_runs_the_loop_of_its_forward_pass(monkeypatch, forward_limit) -> None:
    # the backward pass asked the dispatch again: a forward pass run with PyTorch's loop (as
    # benchmarks/lstm_layer.py's "PyTorch steps" did) had its backward pass compiled
    lstm, x, state, starts = _layer(hidden=4)
    monkeypatch.setattr(_lstm, "KERNEL_MAX_HIDDEN", forward_limit)
    out, _ = _lstm.masked_lstm(lstm, x, state, starts)
    monkeypatch.setattr(_lstm, "KERNEL_MAX_HIDDEN", _lstm.KERNEL_MAX_HIDDEN - forward_limit)
    calls = []
    kernel_backward = _lstm._kernel_backward
    monkeypatch.setattr(
        _lstm, "_kernel_backward", lambda *a: calls.append(1) or kernel_backward(*a)
    )
    out.sum().backward()
    assert len(calls) == (forward_limit > 0)


@pytest.mark.parametrize("hidden", [1, 64, 127, 128, 129])
@pytest.mark.parametrize("steps, batch", [(1, 1), (5, 1), (3, 4)])
def test_both_loops_agree_up_to_the_limit_and_beyond_it(monkeypatch, hidden, steps, batch) -> None:
    gen = torch.Generator().manual_seed(hidden)
    torch.manual_seed(hidden)
    lstm = torch.nn.LSTM(3, hidden)
    x = torch.randn(steps, batch, 3, generator=gen)
    state = tuple(torch.randn(1, batch, hidden, generator=gen) for _ in "hc")
    starts = torch.zeros(steps, batch)
    starts[steps // 2] = 1.0

    def run():
        lstm.zero_grad()
        xg = x.clone().requires_grad_(True)
        out, (h, c) = _lstm.masked_lstm(lstm, xg, state, starts)
        (out.square().sum() + (h * c).sum()).backward()
        return [out, h, c, xg.grad] + [p.grad for p in lstm.parameters()]

    assert _lstm.compiled_steps(x, hidden, torch.float32) == (hidden <= 128)
    compiled, plain = _both_loops(monkeypatch, run)
    for one, two in zip(compiled, plain, strict=True):
        torch.testing.assert_close(one, two, rtol=1e-5, atol=1e-5)


def test_calls_from_other_python_threads_give_the_same_bits() -> None:
    import threading

    layer = _layer(hidden=6)
    lstm, x, state, starts = layer
    with torch.no_grad():
        expected = _lstm.masked_lstm(lstm, x, state, starts)[0]
    got: list[torch.Tensor] = []

    def call() -> None:
        with torch.no_grad():
            for _ in range(20):
                got.append(_lstm.masked_lstm(lstm, x, state, starts)[0])

    threads = [threading.Thread(target=call) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(got) == 40 and all(torch.equal(g, expected) for g in got)
