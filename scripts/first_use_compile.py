"""What the numba kernels cost on first use, and what their cache saves (docs/policy.md,
"Compiled step loops for small layers").

The env's kernels and the LSTM's compiled step loops are compiled by numba on first use and
cached (``cache=True``) in ``NUMBA_CACHE_DIR``. For each of ``--runs`` runs this starts Python
twice with the same new, empty ``NUMBA_CACHE_DIR``: the first compiles (empty cache), the
second loads what the first cached (filled cache). Each times, in one process, after the
imports: building the urban env (``UrbanDroneVectorEnv``, the default preset, ``--drones``
drones), its first ``reset`` and ``step``, then one forward and backward of ``masked_lstm`` on
the cpu preset's minibatch (32 sequences of 16 steps, 64 units: the compiled step loops). The
table gives each stage's median over the runs, for the empty and the filled cache.

Usage: ``python scripts/first_use_compile.py [--runs 1] [--drones 4]`` (about a minute a run
on a loaded 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

STAGES = ("env built", "env first reset + step", "masked_lstm forward + backward")
COLUMNS = ("stage", "empty cache s", "filled cache s", "saved s")


def child(drones: int) -> dict[str, float]:
    """The stages' times in this process (its ``NUMBA_CACHE_DIR`` as the parent set it)."""
    import numpy as np
    import torch

    from gatetrace.env import UrbanDroneVectorEnv
    from gatetrace.policy._lstm import masked_lstm

    out = {}
    t0 = time.perf_counter()
    venv = UrbanDroneVectorEnv(drones, config="default")
    out[STAGES[0]] = time.perf_counter() - t0
    t0 = time.perf_counter()
    venv.reset(seed=0)
    venv.step(np.ones((drones, len(venv.single_action_space.nvec)), dtype=np.int64))
    out[STAGES[1]] = time.perf_counter() - t0
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(64, 64)
    x = torch.randn(16, 32, 64, requires_grad=True)
    state = (torch.zeros(1, 32, 64), torch.zeros(1, 32, 64))
    starts = torch.zeros(16, 32)
    t0 = time.perf_counter()
    y, _ = masked_lstm(lstm, x, state, starts)
    y.sum().backward()
    out[STAGES[2]] = time.perf_counter() - t0
    return out


def run_child(cache: str, drones: int) -> dict[str, float]:
    """:func:`child` in a new Python process with ``NUMBA_CACHE_DIR=cache``."""
    env = {**os.environ, "NUMBA_CACHE_DIR": cache}
    r = subprocess.run(
        [sys.executable, __file__, "--child", "--drones", str(drones)],
        capture_output=True, text=True, env=env, check=False,
    )  # fmt: skip
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"the measuring process failed (exit {r.returncode}): {last}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def rows(empty: list[dict[str, float]], filled: list[dict[str, float]]) -> list[list[str]]:
    """The table's rows: each stage's median over the runs, empty and filled cache."""
    out = []
    for stage in STAGES:
        a = statistics.median(r[stage] for r in empty)
        b = statistics.median(r[stage] for r in filled)
        out.append([stage, f"{a:.2f}", f"{b:.2f}", f"{a - b:.2f}"])
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1, help="pairs of processes (empty, filled)")
    ap.add_argument("--drones", type=int, default=4)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    for name in ("runs", "drones"):
        if getattr(args, name) < 1:
            ap.error(f"argument --{name}: must be at least 1, got {getattr(args, name)}")
    if args.child:
        print(json.dumps(child(args.drones)))
        return
    empty, filled = [], []
    for _ in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="numba-cache-") as cache:
            try:
                empty.append(run_child(cache, args.drones))
                filled.append(run_child(cache, args.drones))
            except RuntimeError as exc:
                ap.error(str(exc))
    print(f"first use of the numba kernels, median of {args.runs} run(s), {args.drones} drones")
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for row in rows(empty, filled):
        print("| " + " | ".join(row) + " |")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
