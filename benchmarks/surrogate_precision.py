"""The wind surrogate's training step in float32 and in bfloat16 (docs/wind.md, "Surrogate").

Trains the surrogate (``gatetrace.wind.surrogate.train_surrogate``, its own loop: the same
inputs, batches, loss and Adam step as ``gatetrace wind train-surrogate``) for ``--epochs``
epochs on the library, once in float32 and once with ``precision="bfloat16"`` (autocast,
channels-last tensors on the CPU), ``--rounds`` times, alternating, and prints the time per
optimiser step of each (the wall time from the end of the first epoch to the end of the last,
over the steps between, so that the first steps' warm-up is not in it; with one epoch, the
loop's time as the report rounds it, ``train_s``, over its steps): the median and the least of
the rounds, and bfloat16's speed-up (float32's median over bfloat16's). The speed-up depends
on the CPU: oneDNN runs bfloat16 convolutions natively on AVX-512 BF16 and AMX units and
emulates them elsewhere; the CPU's flags are printed.

Usage: ``python benchmarks/surrogate_precision.py [--library FILE] [--epochs 2] [--rounds 3]
[--threads 1] [--width 16] [--depth 3] [--batch 8] [--seed 0]`` (the shipped library by
default: 144 training samples, 18 steps an epoch; a few minutes on one core).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path
from time import perf_counter as clock

from _args import count, parser_of, threads
from gatetrace.errors import GatetraceError
from gatetrace.wind.library import FieldLibrary, shipped_library_path
from gatetrace.wind.surrogate import SurrogateConfig, train_surrogate

PRECISIONS = ("float32", "bfloat16")
COLUMNS = ("precision", "ms per step (median)", "least", "speed-up", "final loss")


def cpu_flags() -> str:
    """The bfloat16-related flags of the CPU (Linux), or what is known."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "unknown"
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines()
                  if line.startswith("flags")), [])  # fmt: skip
    wanted = [f for f in flags if f.startswith(("amx", "avx512_bf16", "avx512f", "avx2"))]
    return " ".join(sorted(set(wanted))) or "none of avx2, avx512f, avx512_bf16, amx"


def measure(lib: FieldLibrary, args: argparse.Namespace) -> list[list[str]]:
    times: dict[str, list[float]] = {p: [] for p in PRECISIONS}
    loss: dict[str, float] = {}
    for _ in range(args.rounds):
        for precision in PRECISIONS:  # alternating, so that a shared machine's drift hits both
            cfg = SurrogateConfig(  # (the plain network of the figures in docs/wind.md)
                width=args.width, depth=args.depth, epochs=args.epochs, batch=args.batch,
                seed=args.seed, precision=precision, threads=args.threads, norm=False,
                canonical=False,
            )  # fmt: skip
            ends: list[float] = []
            report = train_surrogate(lib, cfg, log=lambda e, v, ends=ends: ends.append(clock()))
            per_epoch = math.ceil(report["samples"] / args.batch)
            if len(ends) >= 2:  # from the first epoch's end to the last's: no warm-up in it
                times[precision].append((ends[-1] - ends[0]) / ((len(ends) - 1) * per_epoch))
            else:  # (the loop's time as the report rounds it, to 0.1 s)
                times[precision].append(report["train_s"] / per_epoch)
            loss[precision] = report["final_loss"]
    median = {p: statistics.median(t) for p, t in times.items()}
    rows = []
    for p in PRECISIONS:
        ratio = median["float32"] / median[p] if median[p] > 0 else math.nan
        rows.append([p, f"{median[p] * 1e3:.0f}", f"{min(times[p]) * 1e3:.0f}",
                     f"{ratio:.2f}", f"{loss[p]:.6g}"])  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = parser_of(__doc__)
    ap.add_argument("--library", default=None, help="library file (default: the shipped one)")
    ap.add_argument("--epochs", type=count, default=2)
    ap.add_argument("--rounds", type=count, default=3)
    ap.add_argument("--threads", type=threads, default=1)
    ap.add_argument("--width", type=count, default=16)
    ap.add_argument("--depth", type=count, default=3)
    ap.add_argument("--batch", type=count, default=8)
    ap.add_argument("--seed", type=int, default=0, help="initial weights and batch order")
    args = ap.parse_args(argv)
    try:
        SurrogateConfig(width=args.width, depth=args.depth, batch=args.batch).validate()
        lib = FieldLibrary.load(args.library or shipped_library_path("manhattan-seed0"))
        rows = measure(lib, args)
    except GatetraceError as exc:
        ap.error(str(exc))
    print(
        f"surrogate training step, width {args.width}, depth {args.depth}, batch {args.batch}, "
        f"{args.threads} thread(s), {args.epochs} epoch(s) each, {args.rounds} round(s)"
    )
    print(f"CPU flags: {cpu_flags()}")
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for row in rows:
        print("| " + " | ".join(row) + " |")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
