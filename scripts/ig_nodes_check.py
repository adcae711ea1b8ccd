"""Which node rule completes how many integrated-gradients steps, at what cost (docs/explain.md,
"IG convergence", why the default doubles the nodes of an incomplete step once).

For a run and a trace file it recorded (as ``gatetrace explain`` takes them), ``--rows`` steps
drawn at random (``--seed``, without replacement) are attributed by
``gatetrace.explain.attribution.grouped_integrated_gradients`` (mean baseline, the replay's
states) under each rule: every step at N nodes, for each N of ``--nodes`` (no doubling); and
``--start`` nodes with the incomplete steps (``is_complete``: |δ| ≤ 1 % of max(|f(o) − f(b)|,
1)) attributed again at twice the nodes, up to K times, for each K of ``--doublings`` (cap:
``--start`` × 2^K). The table gives the share of complete steps and the nodes a step cost on
average (a doubled step costs every pass it was given: 32 + 64 for one doubling from 32).

Usage: ``python scripts/ig_nodes_check.py RUN TRACES.parquet [--rows 300] [--seed 0]
[--nodes 32,64,128,256] [--start 32] [--doublings 1,2] [--threads 1]`` (a minute or two for
the quick pipeline's traces).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

from gatetrace._threads import set_compute_threads
from gatetrace.errors import GatetraceError
from gatetrace.explain.ablation import baseline
from gatetrace.explain.attribution import MAX_NODES, grouped_integrated_gradients, is_complete
from gatetrace.explain.replay import Replay, replay
from gatetrace.explain.run import check_explainable, load_run
from gatetrace.trace.schema import read_traces

COLUMNS = ("rule", "cap", "complete", "nodes per step")


def _counts(text: str, least: int) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not whole numbers: {text!r}") from None
    if any(v < least for v in values):
        raise argparse.ArgumentTypeError(f"each must be at least {least}, got {text}")
    return values


def subset(rep: Replay, rows: np.ndarray) -> Replay:
    """The replay's ``rows`` (what the attributions read: inputs, actions, entering states)."""
    idx = torch.as_tensor(rows)
    return dataclasses.replace(
        rep, obs=rep.obs[idx], actions=rep.actions[idx], state_h=rep.state_h[idx],
        state_c=rep.state_c[idx], logits=rep.logits[idx], value=rep.value[idx],
        gates=rep.gates[idx], shares=rep.shares[idx], slices={},
    )  # fmt: skip


def rule_row(policy, rep: Replay, base: np.ndarray, start: int, doublings: int) -> list[str]:
    att = grouped_integrated_gradients(policy, rep, base, start, doublings=doublings)
    done = is_complete(att.delta, att.f_input - att.f_baseline)
    spent = 2 * att.nodes - start  # start + 2 start + … + nodes
    rule = f"{start} nodes" if doublings == 0 else f"{start}, doubled up to {doublings}×"
    cap = start * 2**doublings
    return [rule, str(min(cap, MAX_NODES)), f"{done.mean():.1%}", f"{spent.mean():.0f}"]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a run folder or model file")
    ap.add_argument("traces", type=Path, help="a trace file the run recorded")
    ap.add_argument("--rows", type=int, default=300, help="steps drawn (at most all)")
    ap.add_argument("--seed", type=int, default=0, help="of the steps drawn")
    ap.add_argument("--nodes", type=lambda t: _counts(t, 2), default="32,64,128,256")
    ap.add_argument("--start", type=int, default=32, help="the doubling rules' first count")
    ap.add_argument("--doublings", type=lambda t: _counts(t, 1), default="1,2")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    args = ap.parse_args(argv)
    if args.rows < 1:
        ap.error(f"argument --rows: must be at least 1, got {args.rows}")
    if not 2 <= args.start <= MAX_NODES:
        ap.error(f"argument --start: must be in [2, {MAX_NODES}], got {args.start}")
    try:
        set_compute_threads(args.threads)
        policy, sha = load_run(args.run)
        tr = read_traces(args.traces)
        where = f"trace file {args.traces}"
        check_explainable(tr, policy, sha, where)
        rep = replay(policy, tr, where)
        rng = np.random.default_rng(args.seed)
        n = min(args.rows, rep.n_rows)
        rows = np.sort(rng.choice(rep.n_rows, n, replace=False))
        part, base = subset(rep, rows), baseline(tr.obs, "mean")
        table = [rule_row(policy, part, base, k, 0) for k in args.nodes]
        table += [rule_row(policy, part, base, args.start, k) for k in args.doublings]
    except GatetraceError as exc:
        ap.error(str(exc))
    print(f"{args.traces.name}: {n} of {rep.n_rows} steps (seed {args.seed}), mean baseline")
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for row in table:
        print("| " + " | ".join(row) + " |")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
