"""How far bfloat16 moves a PPO gradient, against how far the choice of minibatch moves it.

For a preset's network on the built-in city it trains ``--warm`` PPO updates in float32 (from
the seed's initial network), collects one more buffer and then, for ``--minibatches`` minibatches
of that buffer, computes the gradient of the PPO loss (the trainer's own ``minibatch_loss``) in
float32 and under bfloat16 autocast (``--precision bfloat16``). It prints, relative to the
float32 minibatch gradient g:

- ``bf16``: ‖g_bf16 − g‖, what the precision changes;
- ``other minibatch``: ‖g' − g‖ with g' the float32 gradient of the next minibatch, and
  ``whole buffer``: ‖ḡ − g‖ with ḡ the mean over all the buffer's minibatches: what PPO's own
  sampling changes at every step anyway.

A bfloat16 error far below the sampling spread means that the updates follow the same course
in either precision. Usage: ``python scripts/bf16_gradient_check.py [--preset paper]
[--warm 5] [--minibatches 4] [--threads 2] [--seed 0]``.
"""

from __future__ import annotations

import argparse
import tempfile

import torch

from gatetrace.policy.config import policy_preset
from gatetrace.train.config import RunConfig, TrainConfig, ppo_preset
from gatetrace.train.envs import env_section, make_vector_env, urban_success
from gatetrace.train.trainer import Trainer


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="paper", choices=["paper", "cpu"])
    p.add_argument("--warm", type=int, default=5, help="float32 PPO updates first")
    p.add_argument("--minibatches", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    if not torch.ops.mkldnn._is_mkldnn_bf16_supported():
        raise SystemExit("this CPU has no bfloat16 matrix instructions")
    ppo = ppo_preset(a.preset)
    train = TrainConfig(
        total_steps=10**8, summary_freq=10**9, checkpoint_interval=10**9, threads=a.threads,
        seed=a.seed, export_onnx=False,
    )  # fmt: skip
    config = RunConfig(policy_preset(a.preset), ppo, train, env=env_section("default"))
    with tempfile.TemporaryDirectory() as tmp:
        env = make_vector_env(config.env, ppo.num_envs)
        trainer = Trainer(env, config, tmp, success_fn=urban_success)
        trainer._start_segment()
        for _ in range(a.warm):
            trainer.collect()
            trainer.update()
        trainer.collect()
        _, eps, beta = trainer._schedules()
        seqs = trainer.sequences()
        per_batch = ppo.batch_size // ppo.sequence_length
        order = torch.randperm(seqs.obs.shape[1], generator=torch.Generator().manual_seed(a.seed))
        batches = order.split(per_batch)
        trainer.policy.train()

        def grad(mb: torch.Tensor, low: bool) -> torch.Tensor:
            trainer._bf16 = low
            trainer.policy.zero_grad()
            trainer.minibatch_loss(seqs, mb, eps, beta).total.backward()
            return torch.cat([q.grad.flatten() for q in trainer.policy.parameters()])

        mean = sum(grad(mb, False) for mb in batches) / len(batches)
        n = min(a.minibatches, len(batches))
        print(
            f"preset {a.preset}, after {a.warm} float32 updates; relative to the float32 "
            f"gradient of each minibatch ({per_batch} sequences of {ppo.sequence_length}):"
        )
        print(f"{'minibatch':>9} {'bf16':>8} {'other minibatch':>16} {'whole buffer':>13}")
        for k in range(n):
            g = grad(batches[k], False)
            g_low = grad(batches[k], True)
            g_other = grad(batches[(k + 1) % len(batches)], False)
            rel = [float((x - g).norm() / g.norm()) for x in (g_low, g_other, mean)]
            print(f"{k:>9} {rel[0]:>8.4f} {rel[1]:>16.3f} {rel[2]:>13.3f}")


if __name__ == "__main__":
    main()
