"""The detour-bonus figures of docs/env.md, measured on the default preset (seed 0).

1. Starts: the share of episodes that start inside or beside a strong-wind zone, and how many of
   those are paid the +10 while flying the scripted pilot's path for ``--steps`` steps (the
   bonus must not pay for leaving the start corner).
2. Drifting: the bonuses per episode of drones commanding zero velocity, or flying east only,
   for whole episodes (a zone the wind moves past a drone is not one it passed).

Usage: ``python scripts/detour_bonus_check.py [--drones 1000] [--steps 12] [--seed 0]``
(a few minutes on one core). Run it on an older commit to get that code's figures.
"""

from __future__ import annotations

import argparse
import copy

import numpy as np

from gatetrace.env import REWARD_COMPONENTS, UrbanDroneVectorEnv, env_preset
from gatetrace.env.pilot import ScriptedPilot

DET = REWARD_COMPONENTS.index("detour")


def starts(n: int, steps: int, seed: int) -> None:
    venv = UrbanDroneVectorEnv(n, config=env_preset("default"), autoreset_mode="SameStep")
    venv.reset(seed=seed)
    b = venv.batch
    inside, beside = b.zone >= 0, (b.zone < 0) & (b.near >= 0)
    base = ScriptedPilot(b.grid, venv.config.v_max_mps, venv.config.dt_s)
    base.plan(b.pos[0], b.target[0])  # fixed corners: one plan for every drone
    pilots = [copy.copy(base) for _ in range(n)]
    paid, alive = np.zeros(n, bool), np.ones(n, bool)
    for _ in range(steps):
        acts = np.stack([p.act(b.pos[i], b.wind_local[i]) for i, p in enumerate(pilots)])
        _, _, term, trunc, info = venv.step(acts)
        paid |= alive & (info["reward_components"][:, DET] > 5.0)
        alive &= ~(term | trunc)
    print(
        f"starts: inside a zone {inside.mean():.1%} (paid in the first {steps} pilot steps: "
        f"{paid[inside].mean():.1%}), beside one {beside.mean():.1%} (paid: "
        f"{paid[beside].mean():.1%})"
    )


def drifting(n: int, seed: int) -> None:
    for name, act in (("zero velocity", [1, 1, 1]), ("east only", [2, 1, 1])):
        venv = UrbanDroneVectorEnv(n, config=env_preset("default"), autoreset_mode="SameStep")
        venv.reset(seed=seed)
        pays, alive = np.zeros(n), np.ones(n, bool)
        while alive.any():
            _, _, term, trunc, info = venv.step(np.tile(act, (n, 1)))
            pays += alive & (info["reward_components"][:, DET] > 5.0)
            alive &= ~(term | trunc)
        print(
            f"{name}: {pays.mean():.3f} bonuses per episode, {np.mean(pays > 0):.1%} of "
            f"episodes with any, at most {pays.max():.0f}"
        )


def _positive(text: str) -> int:
    """A whole number ≥ 1 (one argparse error otherwise)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drones", type=_positive, default=1000)
    ap.add_argument("--steps", type=_positive, default=12)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    starts(args.drones, args.steps, args.seed)
    drifting(args.drones, args.seed)


if __name__ == "__main__":
    main()
