"""Compiled step loops of the masked LSTM layer for small layers on the CPU (numba).

With a small hidden size (the ``cpu`` preset's 64 units) every step of the recurrence is a few
microseconds of arithmetic, and PyTorch's per-step calls (a product, its add, three
activations, the state updates: about a dozen per step forward and backward) cost more than
the work they dispatch. These loops run the whole recurrence of one call in one compiled
function, one sequence per thread (``prange`` over the batch; a sequence's steps run in
order), with the state, the gates and every sum in float32. The products over all steps (the
input projection, the weight gradients) stay PyTorch's, in :mod:`gatetrace.policy._lstm`.

Each sequence is computed by one thread in a fixed order, so the results do not depend on the
thread count. The sigmoids and the tanh are computed from one ``exp`` written to vectorise
(``tanh(x) = 2 σ(2x) − 1``): libm's ``expf`` and ``tanhf``, one call per element, took most of
the forward pass. The results differ from PyTorch's layer by float32 rounding (tested against
it, with gradients).
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["backward_steps", "forward_steps"]

_ONE = np.float32(1.0)
_TWO = np.float32(2.0)
_HALF = np.float32(0.5)
# exp(x) = 2ⁿ · exp(r), n = round(x / ln 2), r = x − n ln 2 (ln 2 in two parts, Cody–Waite), with
# Cephes' degree-6 polynomial for exp(r) on |r| ≤ ln 2 / 2 (within about 1 float32 unit in the
# last place; tested against NumPy's float64 exp) and 2ⁿ built from its exponent bits
_LOG2E = np.float32(1.4426950408889634)
_LN2_HI = np.float32(0.693359375)
_LN2_LO = np.float32(-2.12194440e-4)
_P = tuple(
    np.float32(c)
    for c in (1.9875691500e-4, 1.3981999507e-3, 8.3334519073e-3, 4.1665795894e-2,
              1.6666665459e-1, 5.0000001201e-1)
)  # fmt: skip
_X_MIN = np.float32(-87.0)  # exp(−87) ≈ 1.6e-38, still a normal float32
_X_MAX = np.float32(88.0)  # exp(88) ≈ 1.7e38 < 3.4e38
_BIAS = np.int32(127)
_MANTISSA = np.int32(23)


@nb.njit(cache=True, inline="always")
def _exp_in_place(z, poly, bits, scale, n):  # type: ignore[no-untyped-def]
    """``z[:n] = exp(z[:n])`` in two loops that LLVM vectorises (libm's ``expf``, called once
    per element, does not vectorise; this ran about 4× faster per element). ``bits`` is an
    int32 scratch array and ``scale`` its float32 view; ``poly`` a float32 scratch array.
    Arguments below −87 give exp(−87) and above 88 give exp(88) (a sigmoid or tanh built on them
    is then 0, 1 or ±1 to float32 precision); NaN stays NaN."""
    p0, p1, p2, p3, p4, p5 = _P
    for j in range(n):
        x = min(max(z[j], _X_MIN), _X_MAX)  # (a NaN first argument is kept: NaN stays NaN)
        m = np.floor(x * _LOG2E + _HALF)
        r = x - m * _LN2_HI - m * _LN2_LO
        poly[j] = (((((p0 * r + p1) * r + p2) * r + p3) * r + p4) * r + p5) * (r * r) + r + _ONE
        bits[j] = (np.int32(m) + _BIAS) << _MANTISSA
    for j in range(n):
        z[j] = poly[j] * scale[j]


@nb.njit(cache=True, inline="always")
def _add_product(y, x, w, rows, cols):  # type: ignore[no-untyped-def]
    """``y[:cols] += x[:rows] @ w[:rows, :cols]``, four rows of ``w`` per pass over ``y`` (one
    load and store of ``y`` per four multiply-adds instead of per one: the loop is bound by
    those; about 1.5× faster), in a fixed order."""
    r = 0
    while r + 4 <= rows:
        x0, x1, x2, x3 = x[r], x[r + 1], x[r + 2], x[r + 3]
        for j in range(cols):
            y[j] += x0 * w[r, j] + x1 * w[r + 1, j] + x2 * w[r + 2, j] + x3 * w[r + 3, j]
        r += 4
    while r < rows:
        x0 = x[r]
        for j in range(cols):
            y[j] += x0 * w[r, j]
        r += 1


@nb.njit(cache=True, parallel=True)
def forward_steps(xw, w_hh_t, keep, h0, c0, acts, h_in, c_in, tanh_c, out, h_n, c_n):  # type: ignore[no-untyped-def]
    """The recurrence of one layer over ``T`` steps of ``B`` sequences (all float32, C order).

    ``xw [T, B, 4H]``: the input projection with both biases; ``w_hh_t [H, 4H]``: the recurrent
    weights transposed; ``keep [T, B]``: 0 resets the state before step t; ``h0``, ``c0``
    ``[B, H]``. Writes the gates after their nonlinearities (i, f, g, o) to ``acts [T, B, 4H]``,
    the (reset) states entering each step to ``h_in`` and ``c_in``, ``tanh(c_t)`` to ``tanh_c``,
    the outputs to ``out`` (all ``[T, B, H]``) and the last state to ``h_n``, ``c_n`` ``[B, H]``.
    """
    steps, batch, gates = xw.shape
    hidden = gates // 4
    for b in nb.prange(batch):
        h = h0[b].copy()
        c = c0[b].copy()
        a = np.empty(gates, np.float32)
        e = np.empty(gates, np.float32)  # exp(−a) for the sigmoids, exp(−2a) for the tanh
        poly = np.empty(gates, np.float32)
        bits = np.empty(gates, np.int32)
        scale = bits.view(np.float32)
        for t in range(steps):
            k_t = keep[t, b]
            for k in range(hidden):
                h[k] *= k_t
                c[k] *= k_t
                h_in[t, b, k] = h[k]
                c_in[t, b, k] = c[k]
            for j in range(gates):
                a[j] = xw[t, b, j]
            _add_product(a, h, w_hh_t, hidden, gates)
            for j in range(gates):
                e[j] = -a[j]
            for j in range(2 * hidden, 3 * hidden):
                e[j] = _TWO * e[j]
            _exp_in_place(e, poly, bits, scale, gates)
            for j in range(gates):
                a[j] = _ONE / (_ONE + e[j])  # sigmoid
            for j in range(2 * hidden, 3 * hidden):
                a[j] = _TWO * a[j] - _ONE  # tanh(x) = 2 sigmoid(2x) − 1
            for k in range(hidden):
                c[k] = a[hidden + k] * c[k] + a[k] * a[2 * hidden + k]
                e[k] = -_TWO * c[k]
            _exp_in_place(e, poly, bits, scale, hidden)
            for k in range(hidden):
                tc = _TWO / (_ONE + e[k]) - _ONE
                h[k] = a[3 * hidden + k] * tc
                tanh_c[t, b, k] = tc
                out[t, b, k] = h[k]
            for j in range(gates):
                acts[t, b, j] = a[j]
        for k in range(hidden):
            h_n[b, k] = h[k]
            c_n[b, k] = c[k]


@nb.njit(cache=True, parallel=True)
def backward_steps(d_out, d_hn, d_cn, keep, w_hh, acts, c_in, tanh_c, d_acts, d_h0, d_c0):  # type: ignore[no-untyped-def]
    """The backward recurrence of :func:`forward_steps` (all float32, C order).

    ``d_out [T, B, H]``, ``d_hn``, ``d_cn`` ``[B, H]``: the incoming gradients of the outputs and
    of the last state; ``w_hh [4H, H]``; ``acts``, ``c_in``, ``tanh_c``: what the forward saved.
    Writes the gradients at the gate pre-activations to ``d_acts [T, B, 4H]`` and those of the
    initial state to ``d_h0``, ``d_c0`` ``[B, H]``.
    """
    steps, batch, gates = acts.shape
    hidden = gates // 4
    for b in nb.prange(batch):
        dh = d_hn[b].copy()
        dc = d_cn[b].copy()
        for t in range(steps - 1, -1, -1):
            k_t = keep[t, b]
            for k in range(hidden):
                dh_t = d_out[t, b, k] + dh[k]
                i = acts[t, b, k]
                f = acts[t, b, hidden + k]
                g = acts[t, b, 2 * hidden + k]
                o = acts[t, b, 3 * hidden + k]
                tc = tanh_c[t, b, k]
                dc_t = dc[k] + dh_t * (o * (_ONE - tc * tc))
                d_acts[t, b, k] = dc_t * (g * (i * (_ONE - i)))
                d_acts[t, b, hidden + k] = dc_t * (c_in[t, b, k] * (f * (_ONE - f)))
                d_acts[t, b, 2 * hidden + k] = dc_t * (i * (_ONE - g * g))
                d_acts[t, b, 3 * hidden + k] = dh_t * (tc * (o * (_ONE - o)))
                dc[k] = dc_t * (f * k_t)
                dh[k] = 0.0
            _add_product(dh, d_acts[t, b], w_hh, gates, hidden)
            for k in range(hidden):
                dh[k] *= k_t
        for k in range(hidden):
            d_h0[b, k] = dh[k]
            d_c0[b, k] = dc[k]
