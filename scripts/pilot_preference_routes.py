"""The scripted pilot's routes over the preference simplex, shortest against preference-aware,
as quoted in docs/training.md ("Preference-aware demonstrations").

For each ω0 of a grid the same episodes (seeds ``--seed`` …) are flown with the preference fixed
at ω = (ω0, 1 − ω0), once by the pilot flying the shortest route and once by the pilot planning
for ω (``ScriptedPilot.plan(..., preference=ω)``). The table gives per ω0 and pilot the
successes, the mean steps, the mean steps out of radio coverage, the mean weighted cost the
reward's two preference terms charge, 0.01 · (ω0 · steps + ω1 · steps out of coverage), the
mean detour return (strong-wind zones passed or entered, which the planner does not weigh),
and the mean objectives J_time and J_coverage of ``gatetrace evaluate --preferences``
(docs/traces.md: the shared returns plus the unweighted time or coverage return).

Usage: ``python scripts/pilot_preference_routes.py [--env-preset default] [--episodes 10]
[--seed 0] [--preferences 0,0.25,0.5,0.75,0.9,1]`` (about a second per episode on one core of
the built-in city).
"""

from __future__ import annotations

import argparse

import numpy as np

from gatetrace.env import OUTCOME_SUCCESS, UrbanDroneEnv
from gatetrace.env.core import REWARD_COMPONENTS
from gatetrace.env.pilot import ScriptedPilot


def fly(env: UrbanDroneEnv, pilot: ScriptedPilot, seed: int, w0: float, aware: bool):
    """(success, steps, steps out of coverage, the summed reward components) of one episode at
    ω0 = ``w0``."""
    obs, info = env.reset(seed=seed, options={"preference": w0})
    cov = env.groups["signal"].slice
    pilot.plan(info["position"], info["target"], (w0, 1.0 - w0) if aware else None)
    steps = out = 0
    comp = np.zeros(len(REWARD_COMPONENTS))
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(pilot.act(info["position"], info["wind"]))
        steps += 1
        out += int(obs[cov][0] < 0.5)
        comp += info["reward_components"]
        done = bool(terminated or truncated)
    return int(info["outcome"]) == OUTCOME_SUCCESS, steps, out, comp


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env-preset", default="default")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preferences", default="0,0.25,0.5,0.75,0.9,1", help="ω0 values")
    args = ap.parse_args()
    env = UrbanDroneEnv(args.env_preset)
    pilot = ScriptedPilot(env.batch.grid, env.config.v_max_mps, env.config.dt_s, margin_m=8.0)
    print("| ω0 | pilot | successes | mean steps | mean steps out of coverage | mean weighted cost "
          "| mean detour return | mean J_time | mean J_coverage |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    k = {c: i for i, c in enumerate(REWARD_COMPONENTS)}
    for w0 in (float(x) for x in args.preferences.split(",")):
        for aware in (False, True):
            runs = [fly(env, pilot, args.seed + i, w0, aware) for i in range(args.episodes)]
            ok = sum(r[0] for r in runs)
            steps = np.mean([r[1] for r in runs])
            out = np.mean([r[2] for r in runs])
            cost = 0.01 * (w0 * steps + (1.0 - w0) * out)
            comp = np.mean([r[3] for r in runs], axis=0)
            shared = sum(comp[k[c]] for c in ("distance", "success", "collision", "detour"))
            j_time = shared - 0.01 * steps
            j_cov = shared - 0.01 * out
            name = "preference-aware" if aware else "shortest"
            print(f"| {w0:g} | {name} | {ok}/{len(runs)} | {steps:.1f} | {out:.1f} | {cost:.3f} "
                  f"| {comp[k['detour']]:.2f} | {j_time:.2f} | {j_cov:.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
