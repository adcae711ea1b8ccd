"""One inference step of the policy's LSTM alone: ``nn.LSTM`` against the cell that
``frozen_weights`` runs (docs/policy.md, "Inference loops").

For each preset it builds the policy (``--seed``, also of the inputs) and times, for a batch
of drones (the preset's ``num_envs`` by default), one step of its LSTM without gradients, in
the same run and interleaved: the baseline, the module's ``nn.LSTM`` (oneDNN, which prepares
its weights at every call), and the LSTM cell that ``policy.frozen_weights()`` runs (PyTorch's
gate order on transposed weight copies made once for the block,
``gatetrace.policy.network._inference_step``, the copies made before the timing). Both must
give the same output and state to float32 rounding. Prints the median time per step of each
over ``--rounds`` and their ratio, then the least of the rounds and theirs (on a shared
machine the least is the less disturbed).

Usage: ``python benchmarks/lstm_inference_step.py [--threads 1] [--presets paper,cpu]
[--batch N] [--seconds 1] [--rounds 5]``.
"""

from __future__ import annotations

import statistics

import torch

from _args import count, names, parser_of, seconds, threads
from _timing import per_call
from gatetrace._threads import set_compute_threads
from gatetrace.policy import GroupGatedPolicy, policy_preset
from gatetrace.policy.config import PRESETS
from gatetrace.policy.network import _inference_step
from gatetrace.train.config import PPO_PRESETS, ppo_preset

COLUMNS = (
    "preset", "batch", "hidden", "nn.LSTM µs", "frozen cell µs", "speed-up",
    "least: nn.LSTM", "frozen cell", "speed-up",
)  # fmt: skip


def measure(
    preset: str, batch: int | None, seconds: float, rounds: int, seed: int = 0
) -> dict[str, float]:
    torch.manual_seed(seed)
    lstm = GroupGatedPolicy(policy_preset(preset)).eval().lstm
    n = batch or ppo_preset(preset).num_envs
    x = torch.randn(1, n, lstm.input_size)
    h = torch.randn(lstm.num_layers, n, lstm.hidden_size)
    c = torch.randn_like(h)
    cache: dict = {}
    with torch.no_grad():
        ref, (rh, rc) = lstm(x, (h, c))
        out, (fh, fc) = _inference_step(lstm, cache, x[0], h, c)  # (makes the copies)
        for a, b in ((out, ref), (fh, rh), (fc, rc)):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
        plain_t, frozen_t = [], []
        for _ in range(rounds):  # interleaved, so that a shared machine's drift hits both
            plain_t.append(per_call(lambda: lstm(x, (h, c)), seconds))
            frozen_t.append(per_call(lambda: _inference_step(lstm, cache, x[0], h, c), seconds))
    plain, frozen = statistics.median(plain_t), statistics.median(frozen_t)
    return {"batch": n, "hidden": lstm.hidden_size, "plain_us": plain * 1e6,
            "frozen_us": frozen * 1e6, "ratio": plain / frozen, "least_plain_us":
            min(plain_t) * 1e6, "least_frozen_us": min(frozen_t) * 1e6,
            "least_ratio": min(plain_t) / min(frozen_t)}  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    ap = parser_of(__doc__)
    both = [p for p in PRESETS if p in PPO_PRESETS]  # (the batch is the PPO preset's num_envs)
    ap.add_argument("--threads", type=threads, default=1)
    ap.add_argument("--presets", type=names(both), default="paper,cpu")
    ap.add_argument("--batch", type=count, default=None, help="drones (default: num_envs)")
    ap.add_argument("--seconds", type=seconds, default=1.0, help="per measurement")
    ap.add_argument("--rounds", type=count, default=5, help="interleaved measurements each")
    ap.add_argument("--seed", type=int, default=0, help="weights and inputs")
    args = ap.parse_args(argv)
    set_compute_threads(args.threads)
    print(f"one LSTM step without gradients, {args.threads} thread(s), median of {args.rounds}")
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for preset in args.presets:
        r = measure(preset, args.batch, args.seconds, args.rounds, args.seed)
        print(
            f"| {preset} | {r['batch']} | {r['hidden']} | {r['plain_us']:.0f} "
            f"| {r['frozen_us']:.0f} | {r['ratio']:.2f} | {r['least_plain_us']:.0f} "
            f"| {r['least_frozen_us']:.0f} | {r['least_ratio']:.2f} |"
        )


if __name__ == "__main__":
    main()
