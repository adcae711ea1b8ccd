"""Is the one-point preference front of docs/traces.md the scene's or the policies'? The shipped
pretrained policies over a preference grid with the north tower moved nearer their route.

On the default scene the route the three shipped policies fly passes just outside the north
tower's coverage (about 250–252 m from it, radius 250 m; the west tower is about 300 m away), so
no ω buys coverage and the front is one point. No env setting places the towers (they are the
city's: ``default_towers``, docs/city.md), so this script moves them for the measurement only:
it flies :func:`gatetrace.trace.preferences.evaluate_preferences` with the north tower moved
``--shift`` metres towards the city's diagonal (direction (1, −1)/√2, across the route), by
setting the flights' ``DroneBatch.towers`` just after each reset (the starts are far outside
every tower's coverage, so the first observation's coverage flag is the same; checked). The
policies see coverage only through that flag (observation entry 12), never the towers.

For each shift and variant it prints the expected utility, the hypervolume with its bootstrap
interval, the ω0 of the non-dominated points, the range of the mean J_time and J_coverage over
the grid, Spearman's ρ of ω0 with each, and the share of steps in coverage at ω0 = 0 and 1.

Usage: ``python scripts/preference_front_towers.py [--shift 0,25,50,100] [--preferences 11]
[--episodes 50]`` (about 30 s per variant and shift at 11 × 50 episodes on the loaded 2-core
development VM).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

import gatetrace.trace.preferences as prefs
from gatetrace.trace.rollout import run_env_config
from gatetrace.train.checkpoint import load_policy

PRETRAINED = Path(prefs.__file__).resolve().parents[1] / "data" / "pretrained"
VARIANTS = ("ungated", "constrained", "unconstrained")
NORTH = 1  # (index of the north tower in default_towers)


def moved_towers(towers: np.ndarray, shift: float) -> np.ndarray:
    out = np.array(towers, dtype=np.float64)
    out[NORTH] += shift * np.array([1.0, -1.0]) / np.sqrt(2.0)
    return out


def evaluate(variant: str, shift: float, grid: list[float], episodes: int) -> dict:
    model = PRETRAINED / variant
    policy, _ = load_policy(model)
    real = prefs.fly_episodes

    def fly(*args, on_reset=None, **kwargs):
        def reset(batch) -> None:
            batch.towers = moved_towers(batch.city.towers, shift)
            d = np.linalg.norm(batch.pos[:, None, :2] - batch.towers[None], axis=2)
            if (d < batch.city.coverage_radius_m).any():
                raise SystemExit("a start is in a moved tower's coverage: pick another shift")
            if on_reset is not None:
                on_reset(batch)

        return real(*args, on_reset=reset, **kwargs)

    prefs.fly_episodes = fly
    try:
        return prefs.evaluate_preferences(policy, run_env_config(model), grid, episodes)
    finally:
        prefs.fly_episodes = real


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shift", default="0,25,50,100", help="metres, comma-separated")
    ap.add_argument("--preferences", type=int, default=11)
    ap.add_argument("--episodes", type=int, default=50)
    args = ap.parse_args()
    try:
        shifts = [float(s) for s in args.shift.split(",")]
    except ValueError:
        ap.error(f"argument --shift: comma-separated metres, got {args.shift!r}")
    grid = prefs.preference_grid(args.preferences)
    torch.set_num_threads(1)
    print(f"{args.episodes} episodes (seeds 1,000,000 …) at each of {len(grid)} ω0, most likely "
          "actions, default reference")  # fmt: skip
    print(
        "| north tower moved | variant | EU ± se | hypervolume (95 %) | front (ω0) | J_time range"
        " | J_coverage range | ρ(ω0, J_time) | ρ(ω0, J_cov) | covered ω0=0 / 1 |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for shift in shifts:
        for v in VARIANTS:
            r = evaluate(v, shift, grid, args.episodes)
            rows = r["per_preference"]
            jt = [row["objectives"]["time"]["mean"] for row in rows]
            jc = [row["objectives"]["coverage"]["mean"] for row in rows]
            front = ", ".join(f"{row['omega'][0]:g}" for row in rows if row["non_dominated"])
            # share of steps in coverage: 1 − (steps out of coverage) / steps
            cov = [1 - row["unweighted"]["coverage"]["mean"] / row["unweighted"]["time"]["mean"]
                   for row in (rows[0], rows[-1])]  # fmt: skip
            rho = [r["rank_correlation"][k]["rho"] for k in ("time", "coverage")]
            eu, ci = r["expected_utility"], r["hypervolume_ci95"]
            print(
                f"| {shift:g} m | {v} | {eu['mean']:.2f} ± {eu['se']:.2f} | "
                f"{r['hypervolume']:,.0f} ({ci[0]:,.0f}–{ci[1]:,.0f}) | {front} | "
                f"{min(jt):.2f} – {max(jt):.2f} | {min(jc):.2f} – {max(jc):.2f} | "
                + " | ".join("–" if x is None else f"{x:+.2f}" for x in rho)
                + f" | {cov[0]:.1%} / {cov[1]:.1%} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
