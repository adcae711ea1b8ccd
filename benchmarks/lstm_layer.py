"""The training LSTM layer and its per-step recurrent products (docs/policy.md, docs/training.md).

In one run, interleaved, median of ``--rounds``:

1. forward + backward of one minibatch of the paper preset's LSTM (``--sequences`` 16 of
   ``--steps`` 64, 512 units, episode starts at 2 % of the steps): ``nn.LSTM`` itself (oneDNN's
   fused kernel, no resets: the baseline), gatetrace's masked layer in float32, and the masked
   layer under bfloat16 autocast; for a layer of up to ``KERNEL_MAX_HIDDEN`` units (128) the
   float32 masked layer runs its compiled step loops, and is timed with PyTorch's step loop
   too (``--hidden 64 --sequences 32 --steps 16``: the ``cpu`` preset's minibatch);
2. the recurrent product of one step (16 rows × 512 → 2,048) written both ways, h·Wᵀ and the
   transposed W·hᵀ, in float32 and bfloat16 (the masked layer uses h·Wᵀ in float32 and W·hᵀ in
   bfloat16), and a 1,024-row product per ``--sequences`` rows for scale.

Usage: ``python benchmarks/lstm_layer.py [--threads 2] [--rounds 5] [--steps 64]
[--sequences 16] [--hidden 512]``.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch

from _args import count, parser_of, threads
from gatetrace._threads import set_compute_threads
from gatetrace.policy import _lstm
from gatetrace.policy._lstm import masked_lstm


def _time(fn: Callable[[], object], repeat: int) -> float:
    for _ in range(3):
        fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def main() -> None:
    p = parser_of(__doc__)
    p.add_argument("--threads", type=threads, default=2)
    p.add_argument("--rounds", type=count, default=5)
    p.add_argument("--steps", type=count, default=64)
    p.add_argument("--sequences", type=count, default=16)
    p.add_argument("--hidden", type=count, default=512)
    a = p.parse_args()
    set_compute_threads(a.threads)
    bf16 = torch.ops.mkldnn._is_mkldnn_bf16_supported()
    T, B, H = a.steps, a.sequences, a.hidden
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(H, H)
    x = torch.randn(T, B, H, requires_grad=True)
    state = (torch.zeros(1, B, H), torch.zeros(1, B, H))
    starts = (torch.rand(T, B) < 0.02).float()
    starts[0] = 1.0

    compiled = _lstm.compiled_steps(x, H, torch.float32)

    def layer(kind: str) -> Callable[[], None]:
        def run() -> None:
            if kind == "nn.LSTM":
                out, _ = lstm(x, state)
            else:
                limit = _lstm.KERNEL_MAX_HIDDEN
                if kind.endswith("PyTorch steps"):  # the same layer with PyTorch's step loop
                    _lstm.KERNEL_MAX_HIDDEN = 0
                try:
                    with torch.autocast("cpu", dtype=torch.bfloat16, enabled="bf16" in kind):
                        out, _ = masked_lstm(lstm, x, state, starts)
                finally:
                    _lstm.KERNEL_MAX_HIDDEN = limit
            out.float().square().sum().backward()

        return run

    w = torch.randn(4 * H, H)
    products: dict[str, Callable[[], object]] = {}
    for name, dtype in [("float32", torch.float32)] + ([("bfloat16", torch.bfloat16)] * bf16):
        wd, h = w.to(dtype), torch.randn(B, H).to(dtype)
        wt, big = wd.t().contiguous(), torch.randn(1024, H).to(dtype)
        products[f"{name} h·Wᵀ"] = lambda h=h, wt=wt: torch.mm(h, wt)
        products[f"{name} W·hᵀ"] = lambda h=h, wd=wd: torch.mm(wd, h.t())
        products[f"{name} 1,024 rows, per {B}"] = lambda big=big, wt=wt: torch.mm(big, wt)
    kinds = ["nn.LSTM"]
    if compiled:  # a small layer: compiled step loops, and PyTorch's for comparison
        kinds += ["masked float32, compiled", "masked float32, PyTorch steps"]
    else:
        kinds += ["masked float32"]
    kinds += ["masked bf16"] if bf16 else []
    layer_t: dict[str, list[float]] = {k: [] for k in kinds}
    prod_t: dict[str, list[float]] = {k: [] for k in products}
    for _ in range(a.rounds):
        for k in kinds:
            layer_t[k].append(_time(layer(k), 5))
        for k, fn in products.items():
            scale = B / 1024 if "1,024" in k else 1.0  # per B rows, as the flops below
            prod_t[k].append(_time(fn, 200) * scale)
    print(f"{a.threads} threads, {B} sequences × {T} steps, {H} units; median of {a.rounds}")
    base = statistics.median(layer_t["nn.LSTM"])
    print(f"{'forward + backward':<30} {'ms':>8} {'vs nn.LSTM':>11}")
    for k, ts in layer_t.items():
        m = statistics.median(ts)
        print(f"{k:<30} {m * 1e3:>8.2f} {m / base:>10.2f}×")
    print(f"{'one recurrent product':<30} {'µs':>8} {'GFLOP/s':>11}")
    flops = 2.0 * B * H * 4 * H
    for k, ts in prod_t.items():
        m = statistics.median(ts)
        print(f"{k:<30} {m * 1e6:>8.1f} {flops / m / 1e9:>11.1f}")
    if not bf16:
        print("(no bfloat16 rows: this CPU has no bfloat16 matrix instructions)")


if __name__ == "__main__":
    main()
