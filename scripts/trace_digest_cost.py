"""What the data digest of a trace file costs (docs/traces.md): the least of ``--repeat``
reads and writes of a trace file, and of the digest of its data alone
(``gatetrace.trace.schema.traces_data_sha256``), which each write computes and the pipeline's
check computes again after a read.

Usage: ``python scripts/trace_digest_cost.py TRACES.parquet [--repeat 10]`` (for instance
``runs/quick/traces/constrained.parquet`` of ``gatetrace run --budget quick``).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from gatetrace.trace import read_traces, write_traces
from gatetrace.trace.schema import traces_data_sha256


def least_ms(f: Callable[[], object], repeat: int) -> float:
    """The least of ``repeat`` wall times of ``f()`` in ms."""
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return min(times) * 1e3


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("traces", type=Path)
    ap.add_argument("--repeat", type=int, default=10)
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error("--repeat must be at least 1")
    tr = read_traces(args.traces)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "t.parquet"
        write = least_ms(lambda: write_traces(out, tr), args.repeat)
    read = least_ms(lambda: read_traces(args.traces), args.repeat)
    digest = least_ms(lambda: traces_data_sha256(tr), args.repeat)
    size = args.traces.stat().st_size / 1e6
    print(
        f"{tr.n_rows:,} rows ({size:.2f} MB): write {write:.1f} ms, read {read:.1f} ms, "
        f"digest {digest:.1f} ms (least of {args.repeat})"
    )


if __name__ == "__main__":
    main()
