"""Whether a step can pass through a building without a collision (docs/env.md, "Dynamics").

Flies ``--drones`` drones of the urban env (``UrbanDroneVectorEnv``, ``--env-preset``, reset
with ``--seed``) for ``--steps`` steps. At each step a drone keeps its previous action, or with
probability ``--random-share`` takes a uniformly random one (one generator seeded with
``--seed``): straight stretches that meet buildings, and turns. Every step that neither starts an
episode (a reset row) nor ends in a collision is then checked independently of the env's own
test: ``--samples`` points evenly along its segment, from the position before the step to the
one after it, are looked up in the city's height map (a point inside a building cell lower
than the cell's height, or outside the flight volume, is a miss). The table counts the steps
checked and the misses among them: steps that pass through a building (or leave the flight
volume) without a collision; then, as the check's control, the collisions the env reported and
how many of them the same check sees (a colliding drone stops just past the first colliding
point, so all of them). A cut shorter than the samples' spacing
(segment length / (samples − 1)) can escape this check.

Usage: ``python scripts/collision_miss_check.py [--drones 2000] [--steps 100] [--seed 0]
[--random-share 0.5] [--samples 1000] [--env-preset default]`` (about a minute).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from gatetrace.errors import GatetraceError

COLUMNS = (
    "steps checked", "through a building", "out of the volume", "collisions",
    "collisions the check sees", "spacing m",
)  # fmt: skip


def misses(
    height: np.ndarray, res: float, size: float, ceiling: float, p0: np.ndarray, p1: np.ndarray,
    samples: int,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """``[M]`` bools each: whether the segment from ``p0`` to ``p1`` (``[M, 3]`` m) has a
    sampled point inside a building cell, and one outside the flight volume (0, size)² ×
    (0, ceiling)."""
    s = np.linspace(0.0, 1.0, samples)[None, :, None]
    pts = p0[:, None, :] + s * (p1 - p0)[:, None, :]  # [M, S, 3]
    x, y, z = pts[..., 0], pts[..., 1], pts[..., 2]
    inside = (x > 0) & (x < size) & (y > 0) & (y < size) & (z > 0) & (z < ceiling)
    nx, ny = height.shape
    i = np.clip(np.floor(x / res).astype(np.int64), 0, nx - 1)
    j = np.clip(np.floor(y / res).astype(np.int64), 0, ny - 1)
    building = inside & (z < height[i, j])
    return building.any(axis=1), (~inside).any(axis=1)


def run(args: argparse.Namespace) -> list[str]:
    from gatetrace.env import OUTCOME_NAMES, UrbanDroneVectorEnv

    venv = UrbanDroneVectorEnv(args.drones, config=args.env_preset)
    b = venv.batch
    grid, city = b.grid, b.city
    collision = OUTCOME_NAMES.index("collision")
    rng = np.random.default_rng(args.seed)
    venv.reset(seed=args.seed)
    nvec = venv.single_action_space.nvec
    action = rng.integers(0, nvec, size=(args.drones, len(nvec)))
    pending = np.zeros(args.drones, dtype=bool)
    checked = hits = seen = through = out = 0
    longest = 0.0
    for _ in range(args.steps):
        turn = rng.random(args.drones) < args.random_share
        action[turn] = rng.integers(0, nvec, size=(int(turn.sum()), len(nvec)))
        before = b.pos.copy()
        _, _, term, trunc, info = venv.step(action)
        ended_in_collision = (term & (info["outcome"] == collision)) & ~pending
        hits += int(ended_in_collision.sum())
        # (the control: a collision stops just past the first colliding point, which the
        # check must see too, else it could not see a miss either)
        a, c = misses(grid.height, grid.res, city.size_m, city.ceiling_m,
                      before[ended_in_collision], info["position"][ended_in_collision],
                      args.samples)  # fmt: skip
        seen += int((a | c).sum())
        rows = ~pending & ~ended_in_collision
        p0, p1 = before[rows], info["position"][rows]
        a, c = misses(grid.height, grid.res, city.size_m, city.ceiling_m, p0, p1, args.samples)
        checked += int(rows.sum())
        through += int(a.sum())
        out += int(c.sum())
        if rows.any():
            longest = max(longest, float(np.linalg.norm(p1 - p0, axis=1).max()))
        pending = term | trunc
    spacing = longest / (args.samples - 1)
    return [str(checked), str(through), str(out), str(hits), str(seen), f"≤ {spacing:.3g}"]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drones", type=int, default=2000)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="the resets and the actions")
    ap.add_argument("--random-share", type=float, default=0.5, help="of drones turning a step")
    ap.add_argument("--samples", type=int, default=1000, help="points per segment (≥ 2)")
    ap.add_argument("--env-preset", default="default")
    args = ap.parse_args(argv)
    for name, least in (("drones", 1), ("steps", 1), ("samples", 2)):
        if getattr(args, name) < least:
            ap.error(f"argument --{name}: must be at least {least}, got {getattr(args, name)}")
    if not 0.0 <= args.random_share <= 1.0:
        ap.error(f"argument --random-share: must be in [0, 1], got {args.random_share}")
    try:
        row = run(args)
    except GatetraceError as exc:
        ap.error(str(exc))
    print(
        f"{args.drones} drones × {args.steps} steps, {args.env_preset} env, seed {args.seed}, "
        f"random share {args.random_share:g}, {args.samples} samples per segment"
    )
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    print("| " + " | ".join(row) + " |")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
