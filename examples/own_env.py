"""Your own Gymnasium environment, end to end: train the group-gated policy on it, record its
priority traces, analyse them and write the report, all with gatetrace's own parts.

The env here is ``gatetrace.train.toy.ReachVectorEnv`` (a point drone reaching a target against
a drift; observation groups goal, kinematics, wind, clock), standing in for yours: any Gymnasium
``VectorEnv`` with a flat Box observation, a MultiDiscrete action space, SameStep autoreset and
an ``info["is_success"]`` (or a ``success_fn``) works, given a ``GroupSpec`` of its observation
(and the policy's ``action_nvec`` set to its action sizes). A single ``gym.Env`` of yours takes
the place of ``ReachVectorEnv(n)`` as ``gymnasium.vector.SyncVectorEnv([MyEnv] * n,
autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP)`` (docs/policy.md, "Your own env and
grouping").

    python examples/own_env.py --out runs/own            # a few minutes on one core
    python examples/own_env.py --out runs/own --steps 2000000 --trajectories 20
    python examples/own_env.py --out runs/own --variant ungated --name reach_ungated

The output folder has the layout of a pipeline folder (``train/NAME/``, ``traces/NAME.parquet``,
``report/report.html``; NAME ``reach`` by default), so ``gatetrace report OUT`` draws the training
curves too; a second run into the same folder resumes or keeps the finished training run. Runs
of other names (the other variants) in one folder share its report, as a pipeline's do.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import signal
import sys
from pathlib import Path

from gatetrace.errors import GatetraceError
from gatetrace.policy import policy_preset
from gatetrace.report import write_report
from gatetrace.trace import write_traces
from gatetrace.trace.env_rollout import rollout_env
from gatetrace.train.checkpoint import latest_checkpoint, load_policy
from gatetrace.train.config import RunConfig, TrainConfig, ppo_preset
from gatetrace.train.toy import TOY_GROUPS, ReachVectorEnv
from gatetrace.train.trainer import Trainer


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/own", help="output folder")
    ap.add_argument("--steps", type=int, default=1_000_000,
                    help="training env steps (whole updates of 4,096: rounded up)")  # fmt: skip
    ap.add_argument("--trajectories", type=int, default=10, help="traces to record")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--variant", default="unconstrained",
                    choices=("unconstrained", "constrained", "ungated"))  # fmt: skip
    ap.add_argument("--name", default="reach",
                    help="the run's name: train/NAME/ and traces/NAME.parquet (another name per "
                         "variant puts them side by side in one report)")  # fmt: skip
    a = ap.parse_args(argv)
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", a.name):  # (a folder and a file name)
        print(f"error: --name {a.name!r} must be letters, digits, '_', '-' or '.', starting with "
              "a letter or digit", file=sys.stderr)  # fmt: skip
        return 2
    if a.steps < 1 or a.trajectories < 1:  # before any training
        print("error: --steps and --trajectories must be ≥ 1", file=sys.stderr)
        return 2
    if a.out == "":  # (it read as the current folder, and the run, traces and report went there)
        print("error: --out is an empty path; give it a folder name", file=sys.stderr)
        return 2
    a.out = Path(a.out)
    try:
        # 1. the network and the trainer: the cpu presets with the env's own grouping
        policy = policy_preset("cpu", variant=a.variant, groups=TOY_GROUPS)
        ppo = ppo_preset("cpu")
        train = TrainConfig(total_steps=a.steps, seed=a.seed, threads=a.threads,
                            summary_freq=max(ppo.buffer_size, a.steps // 20))  # fmt: skip
        run = a.out / "train" / a.name
        config = RunConfig(policy, ppo, train)
        if (run / "config.json").is_file():  # a folder of another run is not reused unasked
            try:
                stored = json.loads((run / "config.json").read_text(encoding="utf-8"))
            except (OSError, ValueError):  # (JSONDecodeError, UnicodeDecodeError)
                raise GatetraceError(
                    f"{run}/config.json does not read as JSON; use another --out or --name"
                ) from None
            had = RunConfig.from_dict(stored).to_dict()
            want = config.to_dict()
            had["train"].pop("threads"), want["train"].pop("threads")  # (any thread count)
            if had != want:
                raise GatetraceError(
                    f"{run} was trained with other settings (--variant, --steps, --seed); "
                    "use another --out or --name"
                )
        trainer = Trainer(ReachVectorEnv(ppo.num_envs), config, run)
        if (run / "model.safetensors").is_file():
            print(f"kept the finished training run {run}")
        else:
            last = latest_checkpoint(run)
            if last is not None:  # an interrupted run continues where it stopped
                trainer.load_checkpoint(last)
            summary = trainer.train()
            # (exit status 128 + the signal's number: 130 for Ctrl-C, 143 for SIGTERM)
            sig = trainer.stop_signal or signal.SIGINT
            word = "terminated" if sig == signal.SIGTERM else "interrupted"
            if summary["interrupted"]:  # Ctrl-C or SIGTERM: a checkpoint, no model yet
                print(f"{word}: run the example again with --out {a.out} to continue",
                      file=sys.stderr)  # fmt: skip
                return 128 + sig
            if trainer.stop_requested:  # the stop came in the last update: the model is written
                print(f"{word} after the training finished: run the example again with "
                      f"--out {a.out} for the traces and the report", file=sys.stderr)  # fmt: skip
                return 128 + sig
            rate = summary["success_rolling_rate"]  # (None before any episode ended)
            print(f"trained {summary['env_steps']:,} env steps in {summary['wall_time_s']:.0f} s: "
                  f"rolling success {'-' if rate is None else f'{rate:.2f}'}")  # fmt: skip
        # 2. priority traces of the trained policy on fresh episodes of the env
        net, _ = load_policy(run / "model.safetensors")
        # (the model file's SHA-256, in the traces and the report's Table 1 as `gatetrace
        # rollout` records its model's; without it the table showed "–")
        sha = hashlib.sha256((run / "model.safetensors").read_bytes()).hexdigest()
        traces = rollout_env(net, ReachVectorEnv(a.trajectories), dt_s=1.0,
                             seed=10**6 + a.seed, model_sha256=sha)  # fmt: skip
        path = write_traces(a.out / "traces" / f"{a.name}.parquet", traces)
        ok = sum(o == "success" for o in traces.outcomes().values())
        print(f"recorded {path}: {ok} of {a.trajectories} trajectories succeed")
        # 3. the analysis protocol and the report (training curves from train/NAME/), of
        # every run in the folder
        print(f"wrote {write_report(a.out)}")
    except KeyboardInterrupt:  # Ctrl-C after the training (it stops the training itself)
        # (a KeyboardInterrupt traceback; the trace file and the report are written whole or
        # not at all, so a second run records and reports again from the kept model)
        print(f"interrupted: run the example again with --out {a.out} to continue",
              file=sys.stderr)  # fmt: skip
        return 130
    except GatetraceError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a folder that cannot be made or written (as the gatetrace CLI)
        print(f"error: cannot use {exc.filename or a.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
