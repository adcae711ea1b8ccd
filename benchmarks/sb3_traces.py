"""Recording priority traces of an SB3 RecurrentPPO model: rows per second of ``rollout_env``
with ``Sb3Policy``, which runs the model once per step, against the two passes per step it made
before (``get_distribution`` for the logits, then ``forward`` for the value and the LSTM states),
reproduced here as the baseline of the same run.

The model is an untrained RecurrentPPO with the group-gated extractor of a preset, on the small
city; ``rollout_env`` flies ``--envs`` sub-envs of ``UrbanDroneVectorEnv`` for ``--steps`` steps.

Usage: ``python benchmarks/sb3_traces.py [--presets cpu,paper] [--envs 64] [--steps 100]
[--repeat 3] [--threads 1]``
"""

from __future__ import annotations

import time

import torch

from _args import count, names, parser_of, require_baseline, threads
from gatetrace.policy.config import PRESETS


class _TwoPasses:
    """The earlier ``Sb3Policy.__call__``: the actor once for the logits, then the whole model
    again in ``forward`` for the value and the states (recurrent models only)."""

    def __init__(self, policy) -> None:
        self.p = policy

    def __getattr__(self, name):
        return getattr(self.p, name)

    def __call__(self, obs, state, start=None):
        from sb3_contrib.common.recurrent.type_aliases import RNNStates

        from gatetrace.policy.outputs import PolicyOutput

        p = self.p.policy
        starts = (torch.zeros(obs.shape[0]) if start is None else start).float()
        dist, _ = p.get_distribution(obs, state[0], starts)
        gates, shares, weights = self.p._gates()
        _, value, _, new = p.forward(obs, RNNStates(*state), starts, deterministic=True)
        logits = torch.stack([d.logits for d in dist.distribution], dim=1)
        return PolicyOutput(logits, value.reshape(-1), gates, shares, weights, (new.pi, new.vf))


def rows_per_second(policy, envs: int, steps: int, repeat: int) -> float:
    from gatetrace.env import UrbanDroneVectorEnv
    from gatetrace.trace.env_rollout import rollout_env

    # untimed, so that first-call costs (numba's compile or cache load, torch's first passes)
    # fall on neither side: the two sides run one after the other
    rollout_env(policy, UrbanDroneVectorEnv(envs, config="small", seed=0), dt_s=0.5, seed=4,
                max_steps=min(steps, 5))  # fmt: skip
    best, rows = float("inf"), 0
    for _ in range(repeat):
        env = UrbanDroneVectorEnv(envs, config="small", seed=0)
        t0 = time.perf_counter()
        tr = rollout_env(policy, env, dt_s=0.5, seed=4, max_steps=steps)
        best = min(best, time.perf_counter() - t0)
        rows = len(tr.gates)
    return rows / best


def main(argv: list[str] | None = None) -> None:
    ap = parser_of(__doc__)
    ap.add_argument("--presets", type=names(PRESETS), default="cpu,paper")
    ap.add_argument("--envs", type=count, default=64)
    ap.add_argument("--steps", type=count, default=100)
    ap.add_argument("--repeat", type=count, default=3)
    ap.add_argument("--threads", type=threads, default=1)
    a = ap.parse_args(argv)
    require_baseline(ap, "sb3_contrib", "sb3-contrib")
    import gymnasium as gym
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.env_util import make_vec_env

    import gatetrace.env  # noqa: F401  (registers the env ids)
    from gatetrace._threads import set_compute_threads
    from gatetrace.policy.config import policy_preset
    from gatetrace.policy.sb3 import GroupGatedExtractor, Sb3Policy

    set_compute_threads(a.threads)
    print(f"RecurrentPPO traces, {a.envs} sub-envs x {a.steps} steps, best of {a.repeat}, "
          f"{a.threads} thread(s)")  # fmt: skip
    print(f"{'extractor':10s} {'two passes rows/s':>18s} {'one pass rows/s':>16s} {'ratio':>6s}")
    for preset in a.presets:
        sb3_env = make_vec_env(
            lambda: gym.make("gatetrace/UrbanDrone-v1", config="small"), n_envs=2, seed=0
        )
        kwargs = {"features_extractor_class": GroupGatedExtractor,
                  "features_extractor_kwargs": {"config": policy_preset(preset)}}  # fmt: skip
        model = RecurrentPPO("MlpLstmPolicy", sb3_env, seed=0, device="cpu", policy_kwargs=kwargs)
        one = Sb3Policy(model)
        two = rows_per_second(_TwoPasses(one), a.envs, a.steps, a.repeat)
        fast = rows_per_second(one, a.envs, a.steps, a.repeat)
        print(f"{preset:10s} {two:18,.0f} {fast:16,.0f} {fast / two:5.2f}x")


if __name__ == "__main__":
    main()
