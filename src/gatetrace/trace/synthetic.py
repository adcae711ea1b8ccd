"""Synthetic priority traces with planted relations, for tests and the benchmark.

Every observation column is a smooth random signal (a random walk low-pass filtered with an
exponential moving average), except the penalty group, which holds the episode's preference
(ω0, 1 − ω0) and is constant within a trajectory as in the real environment, and the signal
group, which is a 0/1 coverage indicator. The gate of category k is

    g_{t,k} = σ( b_k + a · z(x^k)_{t − L_k} + c · m_t + s · ε_{t,k} ),

with σ the logistic function, x^k the category's observation series (its value, or its
Euclidean norm for a vector group, as the analysis reduces it), z the z-normalization, L_k the
planted lag of category k in steps (``lags``; the first L_k steps repeat the first value), m_t a
smooth common mode shared by every gate with amplitude c (``common_mode``), ε white noise of
amplitude s (``noise``) and b_k a per-category bias. Categories not in ``lags`` get a = 0 (no
relation to their observation).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gatetrace import __version__
from gatetrace.groups import URBAN_DRONE_GROUPS, GroupSpec
from gatetrace.trace.schema import TraceMeta, Traces

__all__ = ["flown_by", "smooth_noise", "synthetic_traces"]


def smooth_noise(rng: np.random.Generator, t: int, width: int, alpha: float = 0.05) -> np.ndarray:
    """``[t, width]`` random walk increments filtered by an EMA with factor ``alpha``, z-scored."""
    x = rng.normal(size=(t, width))
    y = np.empty_like(x)
    acc = x[0]
    for i in range(t):  # short Python loop; synthetic data only
        acc = (1 - alpha) * acc + alpha * x[i]
        y[i] = acc
    y -= y.mean(axis=0)
    sd = y.std(axis=0)
    return y / np.where(sd > 0, sd, 1.0)


def synthetic_traces(
    n_trajectories: int = 10,
    n_steps: int | list[int] = 500,
    *,
    seed: int = 0,
    lags: dict[str, int] | None = None,
    gain: float = 1.5,
    common_mode: float = 0.0,
    noise: float = 0.1,
    steps_per_second: int = 10,
    groups: GroupSpec = URBAN_DRONE_GROUPS,
    variant: str = "synthetic",
) -> Traces:
    """Build ``n_trajectories`` synthetic trajectories (``n_steps`` long, or one length each).

    Args:
        lags: ``{category: L}`` planted relations: that gate follows its observation L steps later.
        gain: a, the strength of a planted relation (logit units per standard deviation).
        common_mode: c, the amplitude of the common mode added to every gate's logit.
        noise: s, white-noise amplitude on every logit.
    """
    # the urban drone's reward components, named as its rollouts name them (a list of its own
    # here called the first "progress", where a rollout's trace holds reward_distance)
    from gatetrace.env.core import REWARD_COMPONENTS

    rng = np.random.default_rng(seed)
    lags = {"wind": 5} if lags is None else dict(lags)
    unknown = set(lags) - set(groups.names)
    if unknown:
        raise ValueError(f"planted lags for unknown categories {sorted(unknown)}")
    bad = {
        c: v
        for c, v in lags.items()
        if isinstance(v, bool) or not (isinstance(v, int | np.integer) and v >= 0)
    }
    if bad:
        raise ValueError(f"planted lags must be whole numbers ≥ 0, got {bad}")
    whole = lambda v: isinstance(v, int | np.integer) and not isinstance(v, bool)  # noqa: E731
    if not whole(n_trajectories) or n_trajectories < 1:
        raise ValueError(f"n_trajectories must be a whole number ≥ 1, got {n_trajectories!r}")
    lengths = [n_steps] * n_trajectories if whole(n_steps) else list(np.atleast_1d(n_steps))
    # (a list of another length was taken as it was: 2 trajectories of [300] gave one)
    if len(lengths) != n_trajectories or not all(whole(t) and t >= 1 for t in lengths):
        raise ValueError(
            f"n_steps must be a whole number ≥ 1 or {n_trajectories} of them (one per "
            f"trajectory), got {n_steps!r}"
        )
    for name, v in (("gain", gain), ("common_mode", common_mode), ("noise", noise)):
        if isinstance(v, bool) or not isinstance(v, int | float | np.number) or not np.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
    if not whole(steps_per_second) or steps_per_second < 1:
        raise ValueError(f"steps_per_second must be a whole number ≥ 1, got {steps_per_second!r}")
    k, d = len(groups), groups.obs_dim
    bias = np.linspace(-0.4, 0.6, k)
    cols: dict[str, list[np.ndarray]] = {
        name: [] for name in ("traj", "obs", "gates", "pos", "wl", "wg", "t")
    }
    dt = 1.0 / steps_per_second
    for tid, t in enumerate(lengths):
        obs = np.tanh(0.6 * smooth_noise(rng, t, d)).astype(np.float64)
        if "penalty" in groups.names:
            w0 = rng.uniform()
            obs[:, groups["penalty"].slice] = np.array([w0, 1.0 - w0])[: groups["penalty"].size]
        if "signal" in groups.names:
            obs[:, groups["signal"].slice] = (obs[:, groups["signal"].slice] > 0).astype(np.float64)
        common = smooth_noise(rng, t, 1)[:, 0]
        logits = np.empty((t, k))
        for j, grp in enumerate(groups):
            drive = np.zeros(t)
            if grp.name in lags:
                o = obs[:, grp.slice]
                x = o[:, 0] if grp.size == 1 else np.sqrt((o * o).sum(axis=1))
                sd = x.std()
                z = (x - x.mean()) / sd if sd > 0 else np.zeros(t)
                lag = min(int(lags[grp.name]), t)  # (a shorter trajectory: z[0] throughout)
                drive = gain * (np.concatenate([np.full(lag, z[0]), z[: t - lag]]) if lag else z)
            logits[:, j] = bias[j] + drive + common_mode * common + noise * rng.normal(size=t)
        cols["traj"].append(np.full(t, tid))
        cols["obs"].append(obs)
        cols["gates"].append(1.0 / (1.0 + np.exp(-logits)))
        frac = np.linspace(0.0, 1.0, t)[:, None]
        cols["pos"].append(
            np.hstack([frac * 900.0, frac * 900.0, np.full((t, 1), 30.0)])
            + rng.normal(0, 2, (t, 3))
        )
        w = obs[:, groups["wind"].slice] * 10.0 if "wind" in groups.names else np.zeros((t, 3))
        cols["wl"].append(w)
        cols["wg"].append(np.tile([6.0, 2.0, 0.0], (t, 1)))
        cols["t"].append(np.arange(t))
    n = int(sum(lengths))
    gates = np.concatenate(cols["gates"]).astype(np.float32)
    shares = (gates / (gates.sum(axis=1, keepdims=True) + 1e-8)).astype(np.float32)
    steps = np.concatenate(cols["t"])
    probs = rng.dirichlet(np.ones(3), size=(n, 3)).astype(np.float32)
    obs_all = np.concatenate(cols["obs"])
    comps = {c: np.zeros(n, dtype=np.float32) for c in REWARD_COMPONENTS}
    comps["distance"] = rng.normal(0.05, 0.01, n).astype(np.float32)
    comps["time"] = np.full(n, -0.005, dtype=np.float32)
    dist_col = groups["distance"].start if "distance" in groups.names else 0
    meta = TraceMeta(
        groups=groups,
        steps_per_second=steps_per_second,
        dt_s=dt,
        reward_components=REWARD_COMPONENTS,
        variant=variant,
        seed=seed,
        model_sha256=None,
        package_version=__version__,
        config={
            "synthetic": {"lags": lags, "gain": gain, "common_mode": common_mode, "noise": noise}
        },
    )
    return Traces(
        meta=meta,
        trajectory=np.concatenate(cols["traj"]).astype(np.int32),
        step=steps.astype(np.int32),
        time_s=steps * dt,
        obs=obs_all.astype(np.float32),
        gates=gates,
        shares=shares,
        action=probs.argmax(axis=2).astype(np.int16),
        action_probs=probs,
        value=rng.normal(size=n).astype(np.float32),
        reward=sum(comps.values()).astype(np.float32),
        reward_components=comps,
        position=np.concatenate(cols["pos"]),
        wind_local=np.concatenate(cols["wl"]).astype(np.float32),
        wind_global=np.concatenate(cols["wg"]).astype(np.float32),
        coverage=obs_all[:, groups["signal"].start].astype(np.float32)
        if "signal" in groups.names
        else np.zeros(n, np.float32),
        clearance_m=(np.abs(obs_all[:, dist_col]) * 50.0).astype(np.float32),
        outcome=np.array(["success"] * n, dtype=object),
    )


def flown_by(policy: Any, traces: Traces) -> Traces:
    """``traces`` (changed in place and returned) as if ``policy`` had flown them: its
    observations are fed to ``policy`` one step at a time for all trajectories at once, from the
    zero recurrent state, as ``gatetrace rollout`` flies them (no gradients, inside the policy's
    ``frozen_weights``), and the policy's gates, shares, action probabilities, values and most
    likely actions replace the synthetic ones; the torch thread count is recorded in the
    metadata's ``extra.torch_threads`` as a rollout records it. A trace that
    ``gatetrace.explain`` replays without an environment (the benchmark of its stages)."""
    import torch

    from gatetrace.trace.rollout import frozen_weights, policy_device

    sl = list(traces.slices().values())
    lengths = [s.stop - s.start for s in sl]
    n, t_max = len(sl), max(lengths)
    seq = np.zeros((t_max, n, traces.obs.shape[1]), dtype=np.float32)
    for j, s in enumerate(sl):
        seq[: lengths[j], j] = traces.obs[s]
    threads = torch.get_num_threads()
    outs = []
    policy.eval()
    device = policy_device(policy)  # (its inputs there, its outputs back to the CPU)
    state, start = policy.initial_state(n), torch.ones(n, dtype=torch.bool, device=device)
    with torch.no_grad(), frozen_weights(policy):
        for t in range(t_max):
            out = policy(torch.as_tensor(seq[t]).to(device), state, start)
            state, start = out.state, torch.zeros(n, dtype=torch.bool, device=device)
            outs.append(out)

    def rows(f: Any) -> np.ndarray:
        x = torch.stack([f(o) for o in outs]).cpu().numpy()  # [T, N, ...]
        return np.concatenate([x[: lengths[j], j] for j in range(n)])

    traces.gates = rows(lambda o: o.gates).astype(np.float32)
    traces.shares = rows(lambda o: o.shares).astype(np.float32)
    traces.action_probs = rows(lambda o: torch.softmax(o.logits, -1)).astype(np.float32)
    traces.value = rows(lambda o: o.value).astype(np.float32)
    traces.action = rows(lambda o: o.logits.argmax(-1)).astype(np.int16)
    traces.meta.variant = str(getattr(policy.config, "variant", traces.meta.variant))
    extra = {k: v for k, v in (traces.meta.extra or {}).items() if k != "torch_threads"}
    if device.type == "cpu":  # (as a rollout records it: the CPU's count, for a CPU policy)
        extra["torch_threads"] = threads
    traces.meta.extra = extra
    return traces
