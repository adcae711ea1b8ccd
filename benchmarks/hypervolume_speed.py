"""The hand-written hypervolume (``gatetrace.trace.preferences.hypervolume``) against moocore's,
in one run (docs/traces.md, "Written by hand").

For each size (N points in D objectives) it draws N points on a concave front, all
non-dominated (the positive part of the unit sphere: |z| / ‖z‖ of standard normal z, one
generator seeded once for all sizes in their order), and times the package's hypervolume
(maximisation, reference 0) and the baseline, ``moocore.hypervolume`` of the negated points
(minimisation, reference 0), the least of ``--repeat`` calls each, and prints their ratio and
the relative difference of the two volumes. moocore is in the ``test`` and ``bench`` extras.

Usage: ``python benchmarks/hypervolume_speed.py [--sizes 11x2,1001x2,11x6,30x4,400x3]
[--repeat 5] [--seed 0]`` (seconds).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from _args import count, parser_of, require_baseline
from _timing import best

COLUMNS = ("points", "objectives", "gatetrace ms", "moocore ms", "× moocore", "relative difference")


def size(text: str) -> tuple[int, int]:
    """``NxD``: N ≥ 1 points in D ≥ 2 objectives."""
    parts = text.split("x")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"a size is POINTSxOBJECTIVES, got {text!r}")
    n, d = count(parts[0]), count(parts[1])
    if d < 2:
        raise argparse.ArgumentTypeError(f"a front needs at least 2 objectives, got {text!r}")
    return n, d


def sizes(text: str) -> list[tuple[int, int]]:
    return [size(part) for part in text.split(",")]


def front(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    """``[n, d]`` points on the positive part of the unit sphere (none dominates another)."""
    z = np.abs(rng.standard_normal((n, d))) + 1e-9
    return z / np.linalg.norm(z, axis=1, keepdims=True)


def main(argv: list[str] | None = None) -> None:
    ap = parser_of(__doc__)
    ap.add_argument("--sizes", type=sizes, default="11x2,1001x2,11x6,30x4,400x3")
    ap.add_argument("--repeat", type=count, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    require_baseline(ap, "moocore", "moocore")
    import moocore

    from gatetrace.trace.preferences import hypervolume

    rng = np.random.default_rng(args.seed)
    print(f"hypervolume of points on a concave front, least of {args.repeat} call(s) each")
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for n, d in args.sizes:
        p = front(rng, n, d)
        ref = np.zeros(d)
        ours_s, ours = best(lambda p=p, ref=ref: hypervolume(p, ref), args.repeat)
        base_s, base = best(
            lambda p=p, ref=ref: float(moocore.hypervolume(-p, ref=-ref)), args.repeat
        )
        diff = abs(ours - base) / abs(base) if base else abs(ours)
        print(
            f"| {n} | {d} | {ours_s * 1e3:.3g} | {base_s * 1e3:.3g} | {ours_s / base_s:.3g} "
            f"| {diff:.2g} |"
        )
    sys.stdout.flush()


if __name__ == "__main__":
    main()
