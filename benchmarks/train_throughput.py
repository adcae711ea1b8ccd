"""End-to-end recurrent PPO throughput (env-steps/s) for the ``paper`` and ``cpu`` presets.

For each preset it measures, in the same run and with the same thread count:

1. gatetrace's trainer on ``UrbanDroneVectorEnv`` (the preset's num_envs, SameStep autoreset);
2. sb3-contrib's ``RecurrentPPO`` with an equivalent network (the same encoders, gate, fusion and
   deep stack as its features extractor, then its own LSTM of the same size and linear heads), the
   same PPO sizes (n_envs × n_steps = buffer, batch, epochs) and gradient clip, on the same env
   through a thin ``VecEnv`` adapter (so that both learners see the same batched env);
3. the FLOP floor: the float32 matmul rate of this machine (a large ``torch.mm``, timed just
   before and just after each measurement, their mean) divided by the network's matmul FLOPs
   per env step, counting 1 inference forward plus ``num_epoch`` training passes (forward +
   backward ≈ 3 forwards) per step.

It also counts the rows of RecurrentPPO's training passes per sample: sb3-contrib cuts each
minibatch's slice of the buffer into sequences at every episode start and pads them to the
longest, so with short episodes it runs several times the rows gatetrace does (which masks the
resets inside whole sequences instead); "per work" is the speed-up per FLOP actually run.

Usage: ``python benchmarks/train_throughput.py [--threads 2] [--updates 3] [--presets paper,cpu]
[--precision float32,bfloat16] [--repeat N] [--skip-sb3] [--json out.json]``. Times exclude the
first update (warm-up); ``--repeat`` keeps the best of N measurements of every rate (shared
machines are noisy). With ``bfloat16`` the floor is the bfloat16 matmul rate's, and sb3-contrib
(float32 only) is the same float32 baseline.
"""

from __future__ import annotations

import math
import tempfile
import time
from typing import Any

import numpy as np
import torch

from _args import count, name, names, parser_of, require_baseline, threads
from gatetrace._threads import set_compute_threads
from gatetrace.env.config import ENV_PRESETS
from gatetrace.policy.config import PRESETS, PolicyConfig, policy_preset
from gatetrace.policy.network import GroupGatedPolicy
from gatetrace.train.config import PPO_PRESETS, RunConfig, TrainConfig, ppo_preset
from gatetrace.train.envs import env_section, make_vector_env, urban_success
from gatetrace.train.trainer import Trainer


def forward_flops(config: PolicyConfig) -> float:
    """Multiply-add FLOPs (2 per MAC) of one forward of one sample through every matmul."""
    net = GroupGatedPolicy(config)
    flops = 0.0
    for module in net.modules():
        if isinstance(module, torch.nn.Linear):
            flops += 2.0 * module.in_features * module.out_features
    # group encoders: only the unmasked (block-diagonal) weights count
    for module in net.encoder.encoders:
        if hasattr(module, "mask"):
            flops += 2.0 * float(module.mask.sum())
    h, f = config.lstm_hidden, net.lstm.input_size
    flops += 2.0 * 4 * h * (f + h)  # the first layer reads the stack's output,
    flops += 2.0 * 4 * h * (h + h) * (config.lstm_layers - 1)  # the others the layer below's
    return flops


def matmul_rate(
    threads: int,
    size: int = 1024,
    seconds: float = 3.0,
    dtype: torch.dtype = torch.float32,
    device: str = "cpu",
) -> float:
    """Sustained ``torch.mm`` FLOP/s of ``dtype`` matrices with ``threads`` threads (on a GPU:
    of 4096² matrices, the size that fills it)."""
    set_compute_threads(threads)
    gpu = device.startswith("cuda")
    size = 4096 if gpu else size
    a = torch.randn(size, size, device=device).to(dtype)
    b = torch.randn(size, size, device=device).to(dtype)
    sync = torch.cuda.synchronize if gpu else (lambda: None)
    for _ in range(3):
        torch.mm(a, b)
    sync()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        torch.mm(a, b)
        n += 1
        if gpu and n % 16 == 0:
            sync()
    sync()
    return 2.0 * size**3 * n / (time.perf_counter() - t0)


def gatetrace_rate(
    preset: str,
    threads: int,
    updates: int,
    env_name: str,
    precision: str = "float32",
    device: str = "cpu",
) -> float:
    ppo = ppo_preset(preset)
    config = RunConfig(
        policy_preset(preset),
        ppo,
        TrainConfig(
            total_steps=10**9,
            summary_freq=10**9,
            checkpoint_interval=10**9,
            threads=threads,
            precision=precision,
            device=device,
            export_onnx=False,
        ),
        env=env_section(env_name),
    )
    env = make_vector_env(config.env, ppo.num_envs)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(env, config, tmp, success_fn=urban_success)
        trainer._start_segment()
        trainer.collect()
        trainer.update()  # warm-up
        t0 = time.perf_counter()
        for _ in range(updates):
            trainer.collect()
            trainer.update()
        return updates * ppo.buffer_size / (time.perf_counter() - t0)


def sb3_rate(
    preset: str, threads: int, updates: int, env_name: str, device: str = "cpu"
) -> tuple[float, float, float]:
    """RecurrentPPO's env-steps/s, the rows its training passes run per sample (sb3-contrib
    cuts each minibatch's slice of the buffer into sequences at every episode start and pads
    them to the longest, so it runs more rows than samples when episodes are short) and the mean
    length of the episodes that ended, all over the timed updates."""
    import gymnasium as gym
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
    from stable_baselines3.common.vec_env import VecEnv

    config, ppo = policy_preset(preset), ppo_preset(preset)
    venv = make_vector_env(env_section(env_name), ppo.num_envs)

    class Adapter(VecEnv):
        """SB3 VecEnv over the batched env (SameStep autoreset → SB3's terminal_observation)."""

        def __init__(self) -> None:
            super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
            self._seed = 0

        def reset(self):
            obs, _ = venv.reset(seed=self._seed)
            return obs

        ended = 0  # episodes ended while counting

        def step_async(self, actions):
            self._actions = np.asarray(actions)

        def step_wait(self):
            obs, rew, term, trunc, info = venv.step(self._actions)
            done = term | trunc
            Adapter.ended += int(done.sum())
            infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
            for i in np.nonzero(done)[0]:
                infos[i] = {"terminal_observation": info["final_obs"][i],
                            "TimeLimit.truncated": bool(trunc[i] and not term[i])}  # fmt: skip
            return obs, rew, done, infos

        def close(self): ...
        def get_attr(self, name, indices=None):
            return [getattr(venv, name, None)] * self.num_envs

        def set_attr(self, name, value, indices=None): ...
        def env_method(self, name, *args, indices=None, **kwargs):
            return [None] * self.num_envs

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * self.num_envs

        def seed(self, seed=None):
            self._seed = seed or 0

    class Features(BaseFeaturesExtractor):
        """gatetrace's feed-forward part (encoders, gate, fusion, deep stack) for SB3."""

        rows = 0  # rows of the training passes while counting

        def __init__(self, space: gym.spaces.Box) -> None:
            net = GroupGatedPolicy(config)
            del net.lstm, net.policy_head, net.value_head  # sb3 brings its own
            out = config.trunk_width if config.trunk_depth else config.fusion_width
            super().__init__(space, features_dim=out)
            self.net = net

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            if torch.is_grad_enabled():  # a training pass (the rollout runs without gradients)
                Features.rows += obs.shape[0]
            return self.net.features(obs)[0]

    set_compute_threads(threads)
    model = RecurrentPPO(
        "MlpLstmPolicy",
        Adapter(),
        n_steps=ppo.time_horizon,
        batch_size=ppo.batch_size,
        n_epochs=ppo.num_epoch,
        learning_rate=ppo.learning_rate,
        gamma=ppo.gamma,
        gae_lambda=ppo.lambd,
        clip_range=ppo.epsilon,
        ent_coef=ppo.beta,
        # the preset's clip; SB3 always clips, and an infinite bound leaves the gradient as it is
        max_grad_norm=math.inf if ppo.max_grad_norm is None else ppo.max_grad_norm,
        device=device,
        seed=0,
        policy_kwargs={
            "features_extractor_class": Features,
            "lstm_hidden_size": config.lstm_hidden,
            "n_lstm_layers": config.lstm_layers,
            "shared_lstm": True,
            "enable_critic_lstm": False,
            "net_arch": [],
        },
    )
    model.learn(total_timesteps=ppo.buffer_size)  # warm-up
    Features.rows = Adapter.ended = 0
    t0 = time.perf_counter()
    model.learn(total_timesteps=updates * ppo.buffer_size, reset_num_timesteps=False)
    rate = updates * ppo.buffer_size / (time.perf_counter() - t0)
    rows = Features.rows / (ppo.num_epoch * updates * ppo.buffer_size)
    return rate, rows, updates * ppo.buffer_size / max(Adapter.ended, 1)


def main(argv: list[str] | None = None) -> None:
    parser = parser_of(__doc__)
    both = [p for p in PRESETS if p in PPO_PRESETS]  # a policy and a PPO preset of that name
    parser.add_argument("--threads", type=threads, default=2)
    parser.add_argument("--updates", type=count, default=3)
    parser.add_argument("--presets", type=names(both), default="paper,cpu")
    parser.add_argument(
        "--env", type=name(ENV_PRESETS), default="default", help="env preset (default: the paper)"
    )
    parser.add_argument(
        "--precision",
        type=names(("float32", "bfloat16")),
        default="float32",
        help="float32, bfloat16, or both (comma-separated)",
    )
    parser.add_argument("--repeat", type=count, default=1, help="best of this many measurements")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (both learners)")
    parser.add_argument("--skip-sb3", action="store_true")
    parser.add_argument("--json", default=None, help="also write the results to this file")
    args = parser.parse_args(argv)
    if args.json is not None:  # (a folder or an unwritable path was a traceback after the work)
        from gatetrace._io import check_writable_file
        from gatetrace.errors import GatetraceError

        try:
            check_writable_file(args.json)
        except GatetraceError as exc:
            parser.error(f"argument --json: {exc}")
    if not args.skip_sb3:
        require_baseline(parser, "sb3_contrib", "sb3-contrib")
    if args.device != "cpu" and not args.device.startswith("cuda"):
        parser.error(f"argument --device: cpu or cuda, got {args.device!r}")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"argument --device: {args.device}, but torch sees no CUDA device here")
    precisions = args.precision  # (each once)
    dtypes = {"float32": torch.float32, "bfloat16": torch.bfloat16}
    if (
        "bfloat16" in precisions
        and args.device == "cpu"
        and not torch.ops.mkldnn._is_mkldnn_bf16_supported()
    ):  # the trainer refuses it there: measure the rest
        precisions.remove("bfloat16")
        skipped = ["bfloat16: this CPU has neither AVX-512 BF16 nor AMX"]
        print(f"({skipped[0]}; skipped)")
    else:
        skipped = []

    def best(measure: Any) -> Any:
        return max((measure() for _ in range(args.repeat)), key=lambda r: r[0])

    def rate_now(p: str) -> float:
        return matmul_rate(args.threads, dtype=dtypes[p], device=args.device)

    results: dict[str, Any] = {"threads": args.threads, "presets": {}, "skipped": skipped}
    if not precisions:
        if args.json:
            from gatetrace._io import atomic_write_json

            atomic_write_json(args.json, results)
        return
    header = (
        f"{'preset':<7} {'precision':<9} {'matmul GFLOP/s':>15} {'gatetrace':>10} {'floor':>9} "
        f"{'of floor':>8} {'RecurrentPPO':>12} {'speed-up':>8} {'sb3 rows':>8} {'per work':>8}"
    )
    print(header + "\n" + "-" * len(header))
    for preset in args.presets:
        cfg, ppo = policy_preset(preset), ppo_preset(preset)
        per_step = forward_flops(cfg) * (1 + 3 * ppo.num_epoch)
        theirs = None
        if not args.skip_sb3:  # sb3-contrib trains in float32 only
            theirs = best(
                lambda pr=preset: sb3_rate(pr, args.threads, args.updates, args.env, args.device)
            )
        for p in precisions:
            # the matmul rate just before and just after the measurement: the machine's speed
            # moves, and the floor should be that of the minutes it ran in
            before = rate_now(p)
            ours = best(
                lambda pr=preset, p=p: (
                    gatetrace_rate(pr, args.threads, args.updates, args.env, p, args.device),
                )
            )[0]
            after = rate_now(p)
            floor = (before + after) / 2 / per_step
            row = {
                "matmul_gflops_before_after": [before / 1e9, after / 1e9],
                "floor_steps_per_s": floor,
                "gatetrace_steps_per_s": ours,
                "fraction_of_floor": ours / floor,
                "forward_mflops": forward_flops(cfg) / 1e6,
            }
            sb3 = f"{'-':>12} {'-':>8} {'-':>8} {'-':>8}"
            if theirs is not None:
                rate, rows, ep_len = theirs
                # the FLOPs sb3 runs per env step against gatetrace's (padding in training)
                work = (1 + 3 * ppo.num_epoch * rows) / (1 + 3 * ppo.num_epoch)
                row.update(
                    recurrent_ppo_steps_per_s=rate,
                    speedup_vs_recurrent_ppo=ours / rate,
                    recurrent_ppo_training_rows_per_sample=rows,
                    recurrent_ppo_work_per_step=work,
                    speedup_per_work=ours / rate / work,
                    mean_episode_steps=ep_len,
                )
                sb3 = f"{rate:12.0f} {ours / rate:7.1f}x {rows:8.2f} {ours / rate / work:7.2f}x"
            results["presets"][f"{preset}/{p}"] = row
            mm = f"{before / 1e9:.0f}/{after / 1e9:.0f}"
            print(
                f"{preset:<7} {p:<9} {mm:>15} {ours:10.0f} {floor:9.0f} {ours / floor:8.1%} {sb3}"
            )
        if theirs is not None:
            print(f"  ({preset}: episodes of {theirs[2]:.1f} steps on average during the timing)")
    print(
        "(env-steps/s; floor = that precision's matmul rate, the mean of the two around the "
        "measurement, / matmul FLOPs per env step; sb3 rows = rows of RecurrentPPO's training "
        "passes per sample, its padding of the sequences it cuts at episode starts; per work = "
        "the speed-up per FLOP actually run, the speed-up divided by (1 + 3·epochs·rows) / "
        "(1 + 3·epochs))"
    )
    if args.json:
        from gatetrace._io import atomic_write_json

        atomic_write_json(args.json, results)


if __name__ == "__main__":
    main()
