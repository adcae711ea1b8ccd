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

``--clone RUN_DIR`` instead takes the run's pretrained clone (its first checkpoint) and its
demonstrations, and compares the cloning loss's gradient there (``--sequences`` random
demonstration sequences of the run's sequence length), in total and for the parameter tensors
with the largest errors. ``--bf16-front`` runs the group encoders and the gate under autocast
too, as before they were kept in float32, for comparison.
"""

from __future__ import annotations

import argparse
import json
import tempfile

import torch

from gatetrace.policy import distributions as dist
from gatetrace.policy.config import policy_preset
from gatetrace.policy.network import GroupEncoder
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
    p.add_argument("--clone", metavar="RUN_DIR", help="the cloning gradient at this run's clone")
    p.add_argument("--sequences", type=int, default=256)
    p.add_argument("--bf16-front", action="store_true", help="encoders and gate under autocast")
    a = p.parse_args()
    if not torch.ops.mkldnn._is_mkldnn_bf16_supported():
        raise SystemExit("this CPU has no bfloat16 matrix instructions")
    if a.bf16_front:
        GroupEncoder.forward = GroupEncoder._forward  # type: ignore[method-assign]
    if a.clone:
        clone_check(a.clone, a.sequences, a.threads, a.seed)
        return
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


def clone_check(run: str, count: int, threads: int, seed: int) -> None:
    from pathlib import Path

    from gatetrace._threads import set_compute_threads
    from gatetrace.train.checkpoint import load_policy
    from gatetrace.train.demos import demo_sequences, load_demos
    from gatetrace.train.run import DEMO_FILE

    set_compute_threads(threads)
    folder = Path(run)
    net, _ = load_policy(folder / "checkpoints" / "ckpt_0000000.safetensors")
    stored = json.loads((folder / "config.json").read_text())
    length = RunConfig.from_dict(stored).ppo.sequence_length
    demos = load_demos(folder / DEMO_FILE)
    obs, act, starts = (torch.from_numpy(x) for x in demo_sequences(demos, length))
    idx = torch.randint(obs.shape[1], (count,), generator=torch.Generator().manual_seed(seed))
    net.train()

    def grad(low: bool) -> dict[str, torch.Tensor]:
        net.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=low):
            out = net(obs[:, idx].float(), net.initial_state(count), starts[:, idx].float())
        (-dist.log_prob(out.logits, act[:, idx]).mean()).backward()
        return {n: q.grad.clone() for n, q in net.named_parameters() if q.grad is not None}

    g, g_low = grad(False), grad(True)
    flat = torch.cat([g[n].flatten() for n in g])
    err = torch.cat([(g_low[n] - g[n]).flatten() for n in g])
    rel = sorted(((float((g_low[n] - g[n]).norm() / g[n].norm()), n) for n in g), reverse=True)
    print(f"cloning gradient at {folder.name}'s clone ({count} sequences of {length}):")
    print(f"bf16 error relative to the float32 gradient: {float(err.norm() / flat.norm()):.3f}")
    for r, n in rel[:5]:
        print(f"  {n:<32} {r:.3f}")


if __name__ == "__main__":
    main()
