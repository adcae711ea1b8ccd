"""One inference step of the policy, with and without ``frozen_weights`` (docs/policy.md).

For each preset it times a forward of one step for a batch of drones (the preset's num_envs by
default: what the trainer's buffer collection runs 64 times per update), in the same run and
interleaved: plain (``nn.LSTM``, oneDNN, which prepares its weights at every call) and inside
``policy.frozen_weights()`` (the LSTM cell on weight copies made once). It also checks that both
give the same outputs to float rounding.

Usage: ``python benchmarks/policy_inference.py [--threads 1] [--presets paper,cpu]
[--batch N] [--seconds 2] [--rounds 5]``. Prints the median time per step of each and their
ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from gatetrace._threads import set_compute_threads
from gatetrace.policy import GroupGatedPolicy, policy_preset
from gatetrace.train.config import ppo_preset


def _time(step, seconds: float) -> float:
    for _ in range(5):
        step()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += 1
    return (time.perf_counter() - t0) / n


def measure(preset: str, batch: int | None, seconds: float, rounds: int) -> dict[str, float]:
    torch.manual_seed(0)
    net = GroupGatedPolicy(policy_preset(preset)).eval()
    n = batch or ppo_preset(preset).num_envs
    obs = torch.randn(n, net.config.obs_dim)
    state = net.initial_state(n)
    start = torch.zeros(n)
    plain_t, frozen_t = [], []
    with torch.no_grad():
        ref = net(obs, state, start)
        with net.frozen_weights():
            fast = net(obs, state, start)
        torch.testing.assert_close(fast.logits, ref.logits, rtol=1e-4, atol=1e-5)
        for _ in range(rounds):  # interleaved, so that drifts of a shared machine hit both
            plain_t.append(_time(lambda: net(obs, state, start), seconds))
            with net.frozen_weights():
                frozen_t.append(_time(lambda: net(obs, state, start), seconds))
    plain, frozen = statistics.median(plain_t), statistics.median(frozen_t)
    return {"batch": n, "plain_ms": plain * 1e3, "frozen_ms": frozen * 1e3, "ratio": plain / frozen}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--presets", default="paper,cpu")
    parser.add_argument("--batch", type=int, default=None, help="drones (default: num_envs)")
    parser.add_argument("--seconds", type=float, default=2.0, help="per measurement")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved measurements each")
    args = parser.parse_args()
    set_compute_threads(args.threads)
    print(f"one inference step, {args.threads} thread(s), median of {args.rounds} rounds")
    print(f"{'preset':7} {'batch':>6} {'nn.LSTM ms':>11} {'frozen ms':>10} {'speed-up':>9}")
    print("-" * 47)
    for preset in args.presets.split(","):
        r = measure(preset, args.batch, args.seconds, args.rounds)
        print(
            f"{preset:7} {r['batch']:6d} {r['plain_ms']:11.3f} {r['frozen_ms']:10.3f} "
            f"{r['ratio']:8.2f}x"
        )


if __name__ == "__main__":
    main()
