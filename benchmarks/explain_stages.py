"""The stages of `gatetrace explain`, timed one by one in one process (docs/explain.md, "Measured
on the shipped runs").

Given a run and a trace file it recorded (``RUN TRACES.parquet``, as ``gatetrace explain``
takes them), or ``--preset NAME`` (a randomly initialised policy of that preset, seeded, and
``--trajectories`` synthetic trajectories of ``--steps`` steps, ``synthetic_traces``, flown
through it by ``gatetrace.trace.synthetic.flown_by`` on ``--record-threads`` torch threads, as a
rollout records them: a random policy flown in the env crashes within a few steps), it times,
on ``--threads`` torch threads (the caller's count; 1 by default, as the command):

- ``replay``: ``gatetrace.explain.replay.replay`` on the caller's count, and the baseline
  ``replay (recorded)``: the same replay on the count the trace records (``extra.torch_threads``,
  what the replay ran on before version 6; left out where the trace records none or the same);
- ``step ablation``, ``sequence ablation``: ``group_ablation`` with the mean baseline;
- ``IG N``: ``grouped_integrated_gradients`` with ``--ig-steps`` nodes and no doubling, and
  ``IG N, doubled``: the command's default (the incomplete steps again at twice the nodes).

Each round runs every stage once, in that order (so that a shared machine's drift hits all of
them); the table gives the median and the least of ``--rounds`` rounds and each stage's median
as a ratio to its baseline's (``replay (recorded)`` to ``replay``, ``IG N, doubled`` to ``IG N``).
Also printed: each replay's largest probability error against the recording.

Usage: ``python benchmarks/explain_stages.py RUN TRACES.parquet [--threads 1] [--rounds 3]
[--ig-steps 32] [--stages replay,step,sequence,ig]`` or ``python benchmarks/explain_stages.py
--preset paper [--trajectories 10 --steps 200 --seed 0 --record-threads 2]`` (the paper preset:
a few minutes on one core, most of it the attributions).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from _args import count, names, parser_of, threads
from gatetrace._threads import set_compute_threads
from gatetrace.errors import GatetraceError
from gatetrace.explain.ablation import baseline, group_ablation
from gatetrace.explain.attribution import IG_DOUBLINGS, grouped_integrated_gradients
from gatetrace.explain.replay import recorded_threads, replay
from gatetrace.trace.schema import Traces

STAGES = ("replay", "step", "sequence", "ig")
COLUMNS = ("stage", "threads", "median s", "least s", "× baseline", "rows")


def _traces(args: argparse.Namespace) -> tuple[torch.nn.Module, Traces, str]:
    """The policy, its traces and a line that says what they are."""
    if args.preset is not None:
        from gatetrace.policy import GroupGatedPolicy, policy_preset
        from gatetrace.trace.synthetic import flown_by, synthetic_traces

        torch.manual_seed(args.seed)
        policy = GroupGatedPolicy(policy_preset(args.preset)).eval()
        tr = synthetic_traces(args.trajectories, args.steps, seed=args.seed)
        set_compute_threads(args.record_threads)
        flown_by(policy, tr)
        what = (
            f"the {args.preset} preset's network (randomly initialised, seed {args.seed}), "
            f"{args.trajectories} synthetic trajectories of {args.steps} steps, recorded on "
            f"{args.record_threads} thread(s)"
        )
        return policy, tr, what
    from gatetrace.explain.run import check_explainable, load_run
    from gatetrace.trace.schema import read_traces

    policy, sha = load_run(args.run)
    tr = read_traces(args.traces)
    check_explainable(tr, policy, sha, f"trace file {args.traces}")
    return policy, tr, f"{args.traces} replayed through {args.run}"


def measure(args: argparse.Namespace) -> tuple[str, list[tuple[str, int, list[float], str]]]:
    policy, tr, what = _traces(args)
    own, rec = args.threads, recorded_threads(tr)
    set_compute_threads(own)
    base = baseline(tr.obs, "mean")
    n = args.ig_steps
    jobs: list[tuple[str, int, Callable[[], Any]]] = []
    errors: dict[str, float] = {}

    def replay_on(count: int, label: str) -> Callable[[], Any]:
        def run() -> Any:
            torch.set_num_threads(count)
            try:
                rep = replay(policy, tr)
            finally:
                torch.set_num_threads(own)
            errors[label] = rep.max_prob_error
            return rep

        return run

    rep = replay_on(own, "replay")()  # (the ablations and attributions start from it)
    if "replay" in args.stages:
        jobs.append(("replay", own, replay_on(own, "replay")))
        if rec is not None and rec != own:
            jobs.append(("replay (recorded)", rec, replay_on(rec, "replay (recorded)")))
    for mode in ("step", "sequence"):
        if mode in args.stages:
            jobs.append(
                (f"{mode} ablation", own, lambda m=mode: group_ablation(policy, rep, base, m))
            )
    if "ig" in args.stages:
        for label, k in ((f"IG {n}", 0), (f"IG {n}, doubled", IG_DOUBLINGS)):
            jobs.append(
                (
                    label,
                    own,
                    lambda k=k: grouped_integrated_gradients(policy, rep, base, n, doublings=k),
                )
            )
    import captum.attr  # noqa: F401  (its import is not the first IG's time)

    for _label, count_, _ in jobs:  # (a thread pool's start is not the first replay's time)
        torch.set_num_threads(count_)
        torch.ones(64, 64) @ torch.ones(64, 64)
    torch.set_num_threads(own)
    times: dict[str, list[float]] = {label: [] for label, _, _ in jobs}
    for _ in range(args.rounds):
        for label, _, fn in jobs:
            t0 = time.perf_counter()
            fn()
            times[label].append(time.perf_counter() - t0)
    rows = []
    for label, count_, _ in jobs:
        note = f"{rep.n_rows}"
        if label in errors:
            note += f", max prob error {errors[label]:.3g}"
        rows.append((label, count_, times[label], note))
    return what, rows


def main(argv: list[str] | None = None) -> None:
    ap = parser_of(__doc__)
    ap.add_argument("run", nargs="?", type=Path, help="a run folder or model file")
    ap.add_argument("traces", nargs="?", type=Path, help="a trace file the run recorded")
    ap.add_argument("--preset", default=None, help="a policy preset instead of RUN TRACES")
    ap.add_argument("--trajectories", type=count, default=10, help="with --preset")
    ap.add_argument("--steps", type=count, default=200, help="with --preset: per trajectory")
    ap.add_argument("--seed", type=int, default=0, help="with --preset: weights and trajectories")
    ap.add_argument("--record-threads", type=threads, default=2, help="with --preset")
    ap.add_argument("--threads", type=threads, default=1, help="the caller's torch threads")
    ap.add_argument("--rounds", type=count, default=3)
    ap.add_argument("--ig-steps", type=count, default=32, help="IG nodes (at least 2)")
    ap.add_argument("--stages", type=names(STAGES), default=",".join(STAGES))
    args = ap.parse_args(argv)
    both = args.run is not None and args.traces is not None
    if (args.preset is None) != both or (args.preset is not None and args.run is not None):
        ap.error("give RUN and TRACES, or --preset NAME (not both)")
    if args.ig_steps < 2:
        ap.error(f"argument --ig-steps: must be at least 2, got {args.ig_steps}")
    try:
        what, rows = measure(args)
    except GatetraceError as exc:
        ap.error(str(exc))
    print(what)
    print(f"torch threads {args.threads} (the caller's), {args.rounds} round(s)")
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    median = {label: statistics.median(t) for label, _, t, _ in rows}
    n = args.ig_steps
    against = {"replay (recorded)": "replay", f"IG {n}, doubled": f"IG {n}"}
    for label, count_, t, note in rows:
        ratio = f"{median[label] / median[against[label]]:.2f}" if label in against else "—"
        print(f"| {label} | {count_} | {median[label]:.3f} | {min(t):.3f} | {ratio} | {note} |")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
