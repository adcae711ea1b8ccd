"""One inference step of the policy, with and without ``frozen_weights`` (docs/policy.md).

For each preset it times a forward of one step for a batch of drones (the preset's num_envs by
default: what the trainer's buffer collection runs 64 times per update), in the same run and
interleaved: plain (``nn.LSTM``, oneDNN, which prepares its weights at every call) and inside
``policy.frozen_weights()`` (the LSTM cell on weight copies made once). It also checks that both
give the same outputs to float rounding.

Usage: ``python benchmarks/policy_inference.py [--threads 1] [--presets paper,cpu]
[--batch N] [--seconds 2] [--rounds 5] [--precision {float32,bfloat16}]``. Prints the median
time per step of each and their ratio.

``--precision bfloat16`` times what the trainer's bfloat16 collection runs: plain is each step in
its own autocast block (autocast casts every weight again at each step, and the LSTM runs the
masked layer, which casts its two weight matrices too); frozen is all steps inside one autocast
block and ``frozen_weights()`` (autocast's cast cache lasts the block, and the LSTM cell runs on
bfloat16 copies made once). The outputs of both must agree exactly.
"""

from __future__ import annotations

import contextlib
import statistics

import torch

from _args import count, names, parser_of, seconds, threads
from _timing import per_call
from gatetrace._threads import set_compute_threads
from gatetrace.policy import GroupGatedPolicy, policy_preset
from gatetrace.policy.config import PRESETS
from gatetrace.train.config import PPO_PRESETS, ppo_preset


def measure(
    preset: str, batch: int | None, seconds: float, rounds: int, precision: str = "float32"
) -> dict[str, float]:
    torch.manual_seed(0)
    net = GroupGatedPolicy(policy_preset(preset)).eval()
    n = batch or ppo_preset(preset).num_envs
    obs = torch.randn(n, net.config.obs_dim)
    state = net.initial_state(n)
    start = torch.zeros(n)
    low = precision == "bfloat16"

    def cast() -> contextlib.AbstractContextManager:
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=low)

    def step():
        with cast():
            return net(obs, state, start)

    plain_t, frozen_t = [], []
    with torch.no_grad():
        ref = step()
        with net.frozen_weights(), cast():
            fast = step()
        if low:
            torch.testing.assert_close(fast.logits, ref.logits, rtol=0, atol=0)
        else:
            torch.testing.assert_close(fast.logits, ref.logits, rtol=1e-4, atol=1e-5)
        for _ in range(rounds):  # interleaved, so that drifts of a shared machine hit both
            plain_t.append(per_call(step, seconds, warmup=5))
            with net.frozen_weights(), cast():
                frozen_t.append(per_call(step, seconds, warmup=5))
    plain, frozen = statistics.median(plain_t), statistics.median(frozen_t)
    return {"batch": n, "plain_ms": plain * 1e3, "frozen_ms": frozen * 1e3, "ratio": plain / frozen}


def main() -> None:
    parser = parser_of(__doc__)
    both = [p for p in PRESETS if p in PPO_PRESETS]  # (the batch is the PPO preset's num_envs)
    parser.add_argument("--threads", type=threads, default=1)
    parser.add_argument("--presets", type=names(both), default="paper,cpu")
    parser.add_argument("--batch", type=count, default=None, help="drones (default: num_envs)")
    parser.add_argument("--seconds", type=seconds, default=2.0, help="per measurement")
    parser.add_argument("--rounds", type=count, default=5, help="interleaved measurements each")
    parser.add_argument("--precision", choices=("float32", "bfloat16"), default="float32")
    args = parser.parse_args()
    set_compute_threads(args.threads)
    print(
        f"one inference step, {args.precision}, {args.threads} thread(s), "
        f"median of {args.rounds} rounds"
    )
    print(f"{'preset':7} {'batch':>6} {'plain ms':>11} {'frozen ms':>10} {'speed-up':>9}")
    print("-" * 47)
    for preset in args.presets:
        r = measure(preset, args.batch, args.seconds, args.rounds, args.precision)
        print(
            f"{preset:7} {r['batch']:6d} {r['plain_ms']:11.3f} {r['frozen_ms']:10.3f} "
            f"{r['ratio']:8.2f}x"
        )


if __name__ == "__main__":
    main()
