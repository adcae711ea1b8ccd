"""Trace file write and read times for wide observations (docs/traces.md, "Traces of your own
env"), against the urban drone's 16 columns in the same run.

For each width W (observation entries: a flattened image of W − 3 pixels beside a group of 3,
or the urban drone's 16 entries as the baseline) it writes synthetic traces of ``--trajectories``
trajectories of ``--steps`` steps (``gatetrace.trace.synthetic.synthetic_traces``) with
``write_traces`` and reads them back with ``read_traces``, the least of ``--repeat`` calls
each, and prints both times and their ratio. A reader whose work grows faster than the columns
(before, its check for duplicate columns was quadratic in their number) shows as a read / write
ratio that grows with W.

Usage: ``python benchmarks/trace_io.py [--widths 784,7059] [--trajectories 2] [--steps 20]
[--repeat 3]`` (milliseconds).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from _args import count, parser_of
from _timing import best

COLUMNS = ("observation entries", "write ms", "read ms", "read / write")


def widths(text: str) -> list[int]:
    out = [count(part) for part in text.split(",")]
    if any(w < 4 for w in out):
        raise argparse.ArgumentTypeError(f"a width is at least 4 (an image beside 3), got {text}")
    return out


def main(argv: list[str] | None = None) -> None:
    ap = parser_of(__doc__)
    ap.add_argument("--widths", type=widths, default="784,7059")
    ap.add_argument("--trajectories", type=count, default=2)
    ap.add_argument("--steps", type=count, default=20)
    ap.add_argument("--repeat", type=count, default=3)
    args = ap.parse_args(argv)
    from gatetrace.groups import URBAN_DRONE_GROUPS, GroupSpec
    from gatetrace.trace.schema import read_traces, write_traces
    from gatetrace.trace.synthetic import synthetic_traces

    specs = [("16 (urban drone, baseline)", URBAN_DRONE_GROUPS, None)]
    specs += [
        (f"{w:,}", GroupSpec.from_sizes(("image", "speed"), (w - 3, 3)), {}) for w in args.widths
    ]
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp, "t.parquet")
        for name, groups, lags in specs:
            tr = synthetic_traces(args.trajectories, args.steps, seed=0, lags=lags, groups=groups)
            w, _ = best(lambda tr=tr: write_traces(path, tr), args.repeat)
            r, _ = best(lambda: read_traces(path), args.repeat)
            print(f"| {name} | {w * 1e3:.2f} | {r * 1e3:.2f} | {r / w:.2f} |")


if __name__ == "__main__":
    main()
