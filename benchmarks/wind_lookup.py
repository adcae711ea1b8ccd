"""Field-wind lookup rate: batched ``FieldWind.sample`` calls per second, as the env makes them.

Each sample is one drone-step: the schedule, the blended trilinear lookup of two directions, the
building test, the zone grids and (with ``--gusts``) a Dryden update. Uses the shipped library
of the built-in city if it is there, else a random library of the same shape.

    python benchmarks/wind_lookup.py [--drones 4096] [--steps 200] [--threads 1 2] [--gusts]
                                     [--velocity] [--repeat 1]

With ``--velocity`` every call gets the drones' velocities (5 m/s east, as they move), as the env
passes them to a gusty wind: the gusts' time scales follow the airspeed.

With ``--repeat R`` each thread count and the SciPy baseline are timed R times; the figures are
the medians of the rounds (and ``_best`` the fastest), for a machine shared with other work.

Baseline in the same run: SciPy's ``RegularGridInterpolator`` (linear) over the same library
nodes, for the same positions — one direction's three components only, so it does less than a
``FieldWind`` sample (no blending, schedule, building test or zones).
"""

from __future__ import annotations

import json
import time

import numba
import numpy as np

from _args import count, numba_threads, parser_of
from gatetrace.city import build_grid, builtin_city
from gatetrace.wind.field import FieldWind
from gatetrace.wind.library import FieldLibrary, shipped_library_path
from gatetrace.wind.schedule import WindScheduleConfig
from gatetrace.wind.solver import SolverConfig


def _library(city) -> tuple[FieldLibrary, str]:
    path = shipped_library_path(city.name)
    if path.exists():
        return FieldLibrary.load(path), "shipped"
    rng = np.random.default_rng(0)
    n, nz, d = 91, 10, 24
    meta = {"dx": city.size_m / n, "city_size_m": city.size_m, "ceiling_m": city.ceiling_m,
            "solver": SolverConfig().to_dict()}  # fmt: skip
    mean = rng.normal(0.3, 0.3, (d, 3, n, n, nz)).astype(np.float32)
    solid = np.zeros((n, n, nz), np.uint8)
    solid[:, :, 0] = 1
    angles = np.arange(d) * 15.0
    return FieldLibrary(mean, np.abs(mean[:, 0]), solid, angles, meta), "random"


def main() -> None:
    ap = parser_of(__doc__)
    ap.add_argument("--drones", type=count, default=4096)
    ap.add_argument("--steps", type=count, default=200)
    ap.add_argument("--threads", type=numba_threads, nargs="+", default=[1, 2])
    ap.add_argument("--gusts", action="store_true")
    ap.add_argument("--velocity", action="store_true")
    ap.add_argument("--repeat", type=count, default=1)
    args = ap.parse_args()
    city = builtin_city("manhattan")
    grid = build_grid(city, 2.0)
    lib, source = _library(city)
    n = args.drones
    model = FieldWind(lib, grid.height, grid.res, n, WindScheduleConfig(), 600.0, gusts=args.gusts)
    model.reset(np.arange(n), np.arange(n, dtype=np.uint64))
    rng = np.random.default_rng(1)
    pos = np.column_stack(
        [rng.uniform(0, city.size_m, n), rng.uniform(0, city.size_m, n), rng.uniform(1, 60, n)]
    )
    out = (np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, np.int64), np.zeros(n),
           np.zeros(n, np.int64))  # fmt: skip
    vel = np.tile([5.0, 0.0, 0.0], (n, 1)) if args.velocity else None  # (0.5 m per 0.1 s)
    rows: dict[str, object] = {
        "library": source,
        "drones": n,
        "gusts": args.gusts,
        "velocity": args.velocity,
    }
    for threads in args.threads:
        numba.set_num_threads(threads)
        rates = []
        for _ in range(args.repeat):
            t = np.zeros(n)
            model.sample(pos, t, *out, vel=vel)
            t0 = time.perf_counter()
            for k in range(args.steps):
                t[:] = 0.1 * (k + 1)
                pos[:, 0] += 0.5
                pos[:, 0] %= city.size_m
                model.sample(pos, t, *out, vel=vel)
            rates.append(n * args.steps / (time.perf_counter() - t0))
        rows[f"lookups_per_s_{threads}thread"] = round(float(np.median(rates)))
        if args.repeat > 1:
            rows[f"lookups_per_s_{threads}thread_best"] = round(max(rates))
    # one thread (SciPy's lookup is serial); the median of as many rounds as gatetrace's rates
    scipy_rate = float(np.median([_scipy_rate(lib, pos, args.steps) for _ in range(args.repeat)]))
    rows["scipy_regular_grid_lookups_per_s"] = round(scipy_rate)
    for threads in args.threads:  # against the same median rate, thread count by thread count
        rows[f"speedup_vs_scipy_{threads}thread"] = round(
            rows[f"lookups_per_s_{threads}thread"] / scipy_rate, 1
        )
    print(json.dumps(rows, indent=2))


def _scipy_rate(lib: FieldLibrary, pos: np.ndarray, steps: int) -> float:
    """Lookups/s of SciPy's linear RegularGridInterpolator on direction 0 of ``lib``."""
    from scipy.interpolate import RegularGridInterpolator

    values = np.moveaxis(np.asarray(lib.mean[0], dtype=np.float64), 0, -1)  # [nx, ny, nz, 3]
    xy, z = lib.xy_nodes(), lib.z_levels()
    interp = RegularGridInterpolator((xy, xy, z), values, bounds_error=False, fill_value=None)
    q = pos.copy()
    rounds = max(1, steps // 10)
    interp(q)
    t0 = time.perf_counter()
    for _ in range(rounds):
        q[:, 0] = (q[:, 0] + 0.5) % xy[-1]
        interp(q)
    return len(q) * rounds / (time.perf_counter() - t0)


if __name__ == "__main__":
    main()
