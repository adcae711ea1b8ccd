"""Speed of the analysis protocol on 10 trajectories × 5,000 steps, raw and delta.

Runs, in one process: (1) the whole protocol of :func:`gatetrace.analysis.analyze_traces`
(band statistics, correlation structure, DTW and Spearman for every category and trajectory, raw
and one-second delta, aggregation, the example trajectory's warping paths) on synthetic traces;
(2) the same DTW pairs through gatetrace's numba DTW and through dtaidistance's C DTW
(``dtw.distance_fast``, no pruning), with the squared local cost that both define the same way,
checking that the distances agree.

    NUMBA_NUM_THREADS=2 OMP_NUM_THREADS=1 python benchmarks/analysis_speed.py [--window R]

JIT compilation is timed separately (numba caches it on disk after the first run). Times are the
best of ``--repeat`` runs, for gatetrace and dtaidistance alike.
"""

from __future__ import annotations

import os
import platform
import time

import numba as nb
import numpy as np

from _args import count, parser_of, require_baseline
from _timing import best
from gatetrace.analysis import AnalysisConfig, analyze_traces
from gatetrace.analysis.alignment import pair_series, znorm
from gatetrace.analysis.dtw import dtw_batch
from gatetrace.errors import GatetraceError
from gatetrace.trace.synthetic import synthetic_traces


def main(argv: list[str] | None = None) -> None:
    ap = parser_of(__doc__)
    ap.add_argument("--trajectories", type=count, default=10)
    ap.add_argument("--steps", type=count, default=5000)
    ap.add_argument("--window", type=int, default=None, help="Sakoe–Chiba radius (steps)")
    ap.add_argument("--delta", default=None, help="comma-separated delta categories (default all)")
    ap.add_argument("--repeat", type=count, default=3)
    args = ap.parse_args(argv)
    require_baseline(ap, "dtaidistance", "dtaidistance")  # (it was an ImportError traceback)
    from dtaidistance import dtw as dtai

    cats = tuple(args.delta.split(",")) if args.delta else None
    try:
        cfg = AnalysisConfig(window=args.window, delta_categories=cats)
    except GatetraceError as exc:  # a negative --window: one error, not a traceback
        ap.error(f"argument --window: {exc}")

    tr = synthetic_traces(
        args.trajectories, args.steps, seed=0, lags={"wind": 5, "distance": 2}, common_mode=0.5
    )
    bad = [c for c in cats or () if c not in tr.meta.groups.names]
    if bad:
        ap.error(f"argument --delta: {', '.join(bad)} not of {', '.join(tr.meta.groups.names)}")
    t0 = time.perf_counter()
    analyze_traces(synthetic_traces(2, 50, seed=1))  # compile (or load the cache)
    jit = time.perf_counter() - t0
    t_proto, res = best(lambda: analyze_traces(tr, cfg), args.repeat)
    n_dtw = sum(1 for r in res.alignment if not r["undefined"])

    pairs = []
    lag = tr.meta.steps_per_second
    for s in tr.slices().values():
        for k, g in enumerate(tr.meta.groups):
            for mode in ("raw", "delta"):
                if mode == "delta" and cats is not None and g.name not in cats:
                    continue
                ps = pair_series(
                    tr.shares[s, k], tr.obs[s, g.slice], mode=mode, lag=lag, category=g.name
                )
                if ps.undefined is None:
                    pairs.append((znorm(ps.priority), znorm(ps.observation)))
    t_nb, (d_nb, _) = best(
        lambda: dtw_batch(pairs, window=args.window, cost="sq", normalize=False), args.repeat
    )
    win = {} if args.window is None else {"window": args.window + 1}  # dtaidistance: |i−j| < window
    t_c, d_c = best(
        lambda: np.array([dtai.distance_fast(a, b, use_pruning=False, **win) for a, b in pairs]),
        args.repeat,
    )
    err = float(np.max(np.abs(d_nb - d_c) / np.maximum(d_c, 1e-12)))
    cells = sum(
        len(a) * (len(b) if args.window is None else min(len(b), 2 * args.window + 1))
        for a, b in pairs
    )

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs, "
          f"numba threads {nb.get_num_threads()}, python {platform.python_version()}")  # fmt: skip
    print(f"input: {args.trajectories} trajectories × {args.steps} steps, window {args.window}, "
          f"delta categories {cats or 'all'}")  # fmt: skip
    print(f"JIT compile or cache load: {jit:.2f} s")
    print(
        f"full protocol (raw + delta, {n_dtw} DTW/Spearman pairs, example paths): {t_proto:.2f} s"
    )
    print(f"DTW only, {len(pairs)} pairs, {cells / 1e6:.0f} M cells:")
    print(
        f"  gatetrace numba ({nb.get_num_threads()} threads): {t_nb:.2f} s "
        f"({t_nb / cells * 1e9:.2f} ns/cell)"
    )
    print(f"  dtaidistance C (1 thread, sequential): {t_c:.2f} s ({t_c / cells * 1e9:.2f} ns/cell)")
    ratio, threads = t_c / t_nb, nb.get_num_threads()
    print(f"  speed-up over dtaidistance: {ratio:.2f}× ({ratio / threads:.2f}× per thread)")
    print(f"  max relative difference of the distances: {err:.1e}")


if __name__ == "__main__":
    main()
