"""How far `gatetrace explain`'s baselines lie from the recorded data (docs/explain.md, "The
measures", Baseline).

For each trace file and each observation group (the groups its metadata records), in the
observation's units, Euclidean distances:

- ``mean→data``: from the group's mean (the ``mean`` baseline's values for its columns,
  ``gatetrace.explain.ablation.baseline``) to the nearest value of that group recorded at any
  step; ``spacing``: the median, over the group's distinct recorded values, of the distance from
  one to its nearest other one; ``×``: their ratio (above 1: the mean is a value the flights did
  not come near);
- ``masked (mean)`` and ``masked (zero)``: the median, over the rows, of the distance from the
  masked observation the ablation feeds the policy (the row with the group's columns replaced by
  the baseline's, ``gatetrace.explain.ablation.masked``) to the nearest recorded observation, and
  its ratio to the median distance from a distinct recorded observation to its nearest other
  one (printed under the table).

Nearest neighbours by ``scipy.spatial.cKDTree`` (exact). ``--rows N`` measures the masked
observations of N rows drawn without replacement (``--seed``) instead of every row (for large
trace files; the nearest neighbours are still searched among all of them); by default every row
is measured and the result does not depend on the seed.

Usage: ``python scripts/explain_baseline_distance.py TRACES.parquet [...] [--rows N]
[--seed 0]`` (a second or two for the quick pipeline's traces).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from gatetrace.errors import GatetraceError
from gatetrace.explain.ablation import baseline, masked
from gatetrace.trace.schema import Traces, read_traces, refuse_non_finite

COLUMNS = (
    "group", "cols", "mean→data", "spacing", "×", "masked (mean)", "×", "masked (zero)", "×",
)  # fmt: skip


def _spacing(values: np.ndarray) -> float:
    """The median distance from a distinct row of ``values`` to its nearest other one (0 where
    there is one distinct row only)."""
    distinct = np.unique(values, axis=0)
    if len(distinct) < 2:
        return 0.0
    d, _ = cKDTree(distinct).query(distinct, k=2)
    return float(np.median(d[:, 1]))


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.3g}" if b > 0 else "—"


def measure(tr: Traces, rows: int | None, seed: int) -> tuple[list[list[str]], float]:
    """The table's rows for one trace file and the recorded observations' spacing."""
    obs = np.asarray(tr.obs, dtype=np.float32)
    pick = np.arange(len(obs))
    if rows is not None and rows < len(obs):
        pick = np.sort(np.random.default_rng(seed).choice(len(obs), rows, replace=False))
    tree = cKDTree(obs)
    spacing = _spacing(obs)
    groups = tr.meta.groups
    base = {kind: torch.as_tensor(baseline(obs, kind)) for kind in ("mean", "zero")}
    fed = {kind: masked(torch.as_tensor(obs[pick]), b, groups).numpy() for kind, b in base.items()}
    out = []
    for k, g in enumerate(groups):
        values = obs[:, g.start : g.stop]
        mean = base["mean"].numpy()[g.start : g.stop]
        near = float(np.min(np.linalg.norm(values - mean, axis=1)))
        own = _spacing(values)
        row = [g.name, str(g.stop - g.start), f"{near:.3g}", f"{own:.3g}", _ratio(near, own)]
        for kind in ("mean", "zero"):
            d, _ = tree.query(fed[kind][k + 1])
            row += [f"{float(np.median(d)):.3g}", _ratio(float(np.median(d)), spacing)]
        out.append(row)
    return out, spacing


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("traces", nargs="+", type=Path, help="trace files (gatetrace rollout's)")
    ap.add_argument("--rows", type=int, default=None, help="rows measured (default: all)")
    ap.add_argument("--seed", type=int, default=0, help="of the rows drawn with --rows")
    args = ap.parse_args(argv)
    if args.rows is not None and args.rows < 1:
        ap.error(f"argument --rows: must be at least 1, got {args.rows}")
    read = []
    for path in args.traces:
        try:
            tr = read_traces(path)
            columns = [f"obs_{i:02d}" for i in range(np.shape(tr.obs)[1])]
            refuse_non_finite(tr, tr.obs, columns, f"trace file {path}",
                              "in the observations, whose distances are measured")  # fmt: skip
        except GatetraceError as exc:
            ap.error(str(exc))
        read.append((path, tr))
    for path, tr in read:
        table, spacing = measure(tr, args.rows, args.seed)
        n = len(tr.obs) if args.rows is None else min(args.rows, len(tr.obs))
        print(f"{path.name}: {len(tr.obs)} rows, {len(tr.slices())} trajectories, {n} measured")
        print("| " + " | ".join(COLUMNS) + " |")
        print("|" + "---|" * len(COLUMNS))
        for row in table:
            print("| " + " | ".join(row) + " |")
        print(f"a recorded observation's nearest other one: median {spacing:.3g}")
        print()
    sys.stdout.flush()


if __name__ == "__main__":
    main()
