"""Speed of the hypervolume's bootstrap interval (``evaluate --preferences``), batched vs a loop.

For each size (preferences P × episodes E × resamples B) it times, in one process, on the same
synthetic episode returns ``[P, E, 2]`` and the same seed: (1) the baseline, the loop the
package ran first (one ``rng.integers(0, E, E)`` draw, one gather and mean and one
``hypervolume`` sweep per resample, kept here as it was); (2) the package's
:func:`gatetrace.trace.preferences.bootstrap_hypervolumes` (a block of resamples drawn at once,
their means added draw position by draw position, one batched 2-D sweep). It checks that the two
give the same hypervolumes bit for bit and prints the speed-up.

    python benchmarks/preference_bootstrap.py [--sizes 11x50x1000,11x200x1000,101x200x1000]
                                              [--repeat 3]

Times are the best of ``--repeat`` runs of each, for a machine shared with other work.
"""

from __future__ import annotations

import argparse
import os
import platform

import numpy as np

from _args import count, parser_of
from _timing import best

REFERENCE = (-78.0, -78.0)  # (the default env's default reference)


def loop_bootstrap(e: np.ndarray, reference, resamples: int, seed: int) -> np.ndarray:
    """The baseline: the package's first bootstrap, one resample after another."""
    from gatetrace.trace.preferences import hypervolume

    rng = np.random.default_rng(seed)
    n = e.shape[1]
    hvs = np.empty(resamples)
    for b in range(resamples):
        idx = rng.integers(0, n, n)
        hvs[b] = hypervolume(e[:, idx].mean(axis=1), reference)
    return hvs


def sizes(text: str) -> list[tuple[int, int, int]]:
    """Comma-separated PxExB sizes, each a whole number ≥ 1 (P ≥ 1, E ≥ 1, B ≥ 1)."""
    out = []
    for part in text.split(","):
        bits = part.lower().split("x")
        if len(bits) != 3:
            raise argparse.ArgumentTypeError(f"a size is PxExB (e.g. 11x200x1000), got {part!r}")
        p, e, b = (count(v) for v in bits)
        out.append((p, e, b))
    return out


def main() -> None:
    ap = parser_of(__doc__)
    ap.add_argument("--sizes", type=sizes, default=sizes("11x50x1000,11x200x1000,101x200x1000"))
    ap.add_argument("--repeat", type=count, default=3)
    ap.add_argument("--seed", type=int, default=1_000_000)
    args = ap.parse_args()
    # (after the arguments: a bad one is an error at once, not after torch is imported)
    from gatetrace.trace.preferences import bootstrap_hypervolumes

    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs, "
        f"python {platform.python_version()}, numpy {np.__version__}; best of {args.repeat}"
    )
    print(
        f"{'P':>5} {'E':>6} {'B':>6}  {'loop (s)':>9}  {'batched (s)':>11}  {'speed-up':>8}  same"
    )
    for p, n, b in args.sizes:
        rng = np.random.default_rng(p * 1_000_003 + n)
        # returns like the evaluation's: a success near +110, a crash or timeout far below
        e = rng.normal(110.0, 8.0, (p, n, 2))
        e[rng.uniform(size=(p, n)) < 0.03] -= 60.0
        t_loop, h_loop = best(lambda e=e, b=b: loop_bootstrap(e, REFERENCE, b, args.seed),
                              args.repeat)  # fmt: skip
        t_new, h_new = best(lambda e=e, b=b: bootstrap_hypervolumes(e, REFERENCE, b, args.seed),
                            args.repeat)  # fmt: skip
        same = h_loop.tobytes() == h_new.tobytes()
        print(f"{p:5d} {n:6d} {b:6d}  {t_loop:9.4f}  {t_new:11.4f}  {t_loop / t_new:7.1f}×  "
              f"{'bit for bit' if same else 'DIFFERENT'}")  # fmt: skip
        if not same:
            raise SystemExit("the batched bootstrap differs from the loop")


if __name__ == "__main__":
    main()
