"""How much a library's mean wind depends on when the solver starts averaging (docs/wind.md,
"Convergence").

Solves directions of a field library again with its own solver settings but for the spin-up
(the flow-through times discarded before the averaging starts, ``--start``, repeatable) and
the step limit (raised to leave the same room for averaging after the later start, and the
spin-up no more than half of it, where the solver would cut it short), and prints
per direction and run: when the averaging started and stopped, the windows averaged, the
run's batch-means standard error (the convergence test's estimate of its own error), and the
relative L2 difference over the fluid nodes of the flight layer (the nodes the surrogate's and
blending's errors are over, ``wind.surrogate``) from the library's field and from the previous
run of the list. A start equal to the library's own reproduces its field (a difference of 0:
the solver is deterministic). Runs that start after the library's last averaged step average
a stretch of the flow disjoint from the library's: their differences from it are what the
library's field would change by, were its averaging moved later. No randomness.

Usage: ``python scripts/solver_spinup_check.py [--library FILE] [--city manhattan] [--seed 0]
[--direction 0 ...] [--start 2.25 ...] [--threads 1]`` (the shipped library of the built-in
city by default; a minute or two per run and thread on the built-in city).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

import numpy as np
from library_summary import flight_mask, print_table, rel_diff  # (its neighbour in scripts/)

from gatetrace.city import builtin_city
from gatetrace.errors import GatetraceError
from gatetrace.wind.library import FieldLibrary, _as_stored, _heightmap, shipped_library_path
from gatetrace.wind.solver import SolverConfig, build_lattice, solve_direction

COLUMNS = (
    "direction (°)", "averaged (flow-throughs)", "windows", "standard error",
    "Δ from the library", "Δ from the previous run",
)  # fmt: skip


def measure(
    lib: FieldLibrary, city, directions: list[float], starts: list[float]
) -> list[list[str]]:
    """The table's rows: per direction, the library's own averaging, then one run per start."""
    if city.digest() != lib.meta.get("city_digest"):
        raise GatetraceError(f"the library is not of city {city.name!r} (another city digest)")
    cfg = SolverConfig(**lib.meta["solver"])
    stats = {float(s["angle_deg"]): s for s in lib.meta.get("directions", [])}
    hm, res = _heightmap(city)
    mask = flight_mask(lib)
    rows = []
    for angle in directions:
        hits = np.flatnonzero(np.isclose(lib.angles_deg, angle % 360.0))
        if not hits.size:
            have = ", ".join(f"{a:g}" for a in lib.angles_deg)
            raise GatetraceError(f"direction {angle:g}° is not in the library ({have})")
        d = int(hits[0])
        own = lib.mean[d][:, mask]
        lat = build_lattice(hm, res, cfg, ceiling=city.ceiling_m, size=city.size_m)
        ft = lat.flowthrough_steps()
        st = stats.get(float(lib.angles_deg[d]), {})
        span = _span(cfg.spinup_flowthroughs, st.get("steps"), ft)
        rows.append([f"{lib.angles_deg[d]:g}", f"{span} (library)", str(st.get("windows", "?")),
                     _num(st.get("residual")), "0", ""])  # fmt: skip
        before = own
        for start in starts:
            # (the room for averaging of the library's settings after the later start, and at
            # least as many steps again: the solver caps the spin-up at half of the limit)
            room = max(cfg.max_flowthroughs - cfg.spinup_flowthroughs, start)
            run_cfg = replace(cfg, spinup_flowthroughs=start, max_flowthroughs=start + room)
            run_cfg.validate()
            run = solve_direction(
                build_lattice(hm, res, run_cfg, ceiling=city.ceiling_m, size=city.size_m),
                float(lib.angles_deg[d]),
            )
            mean = _as_stored(run.mean)[:, mask]  # (rounded as the library stores it)
            rows.append([
                f"{lib.angles_deg[d]:g}", _span(start, run.steps, ft), str(run.windows),
                _num(run.residual), f"{rel_diff(mean, own):.3f}", f"{rel_diff(mean, before):.3f}",
            ])  # fmt: skip
            before = mean
    return rows


def _span(start: float, steps: int | None, ft: float) -> str:
    end = "?" if steps is None else f"{steps / ft:.2f}"
    return f"{start:g}–{end}"


def _num(v) -> str:
    return "?" if v is None else f"{v:.3f}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", default=None, help="library file (default: the shipped one)")
    ap.add_argument("--city", default="manhattan", help="the built-in city of the library")
    ap.add_argument("--seed", type=int, default=0, help="the built-in city's seed")
    ap.add_argument("--direction", type=float, action="append", help="° (default: 0)")
    ap.add_argument("--start", type=float, action="append", help="spin-up (default: 2.25)")
    ap.add_argument("--threads", type=int, default=1, help="numba threads of the solver")
    args = ap.parse_args(argv)
    if args.threads < 1:
        ap.error(f"--threads must be at least 1, got {args.threads}")
    import numba

    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    try:
        city = builtin_city(args.city, args.seed)
        lib = FieldLibrary.load(args.library or shipped_library_path(city.name))
        rows = measure(lib, city, args.direction or [0.0], args.start or [2.25])
    except GatetraceError as exc:
        ap.error(str(exc))
    print(
        "relative L2 differences over the fluid nodes of the flight layer; standard error: "
        "the batch-means estimate each run stopped on"
    )
    print_table(COLUMNS, rows)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
