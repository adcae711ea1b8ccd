"""Lattice-Boltzmann speed: gatetrace's D3Q19 kernel against pylbm, in the same run.

Both run a D3Q19 BGK-type update on about the same number of cells; the figure is million
lattice-cell updates per second (MLUPS). gatetrace's step is timed as the library build runs it
(wall-link bounce-back, fused stream–collide with Smagorinsky and sponge, outflow boundary) on a
box city; pylbm runs its generated code (Cython if it compiles, else NumPy) on a periodic box.

    python benchmarks/wind_solver.py [--steps 40] [--threads 1 2]
"""

from __future__ import annotations

import json
import math
import platform
import time

import numba
import numpy as np

from _args import count, numba_threads, parser_of
from gatetrace.wind import _lbm_kernel as K
from gatetrace.wind.solver import (
    SolverConfig,
    _apply_boundary,
    _boundary_cells,
    _init_equilibrium,
    _wall_links,
    build_lattice,
)


def gatetrace_mlups(steps: int, threads: int) -> tuple[float, int]:
    numba.set_num_threads(threads)
    hm = np.zeros((400, 400))  # 800 m at 2 m
    rng = np.random.default_rng(0)
    for a in range(0, 400, 45):
        for b in range(0, 400, 30):
            hm[a + 6 : a + 40, b + 5 : b + 25] = rng.choice([15.0, 40.0, 90.0, 140.0])
    lat = build_lattice(hm, 2.0, SolverConfig(), ceiling=60.96)
    solid = lat.solid
    nz = solid.shape[2]
    up = lat.profile * math.cos(0.3)
    vp = lat.profile * math.sin(0.3)
    f = np.empty((19, *solid.shape), dtype=np.float32)
    _init_equilibrium(f, solid, up, vp)
    fn = f.copy()
    cells, nbs, kinds = _boundary_cells(solid, (math.cos(0.3), math.sin(0.3)))
    oc, on = cells[kinds == 1], nbs[kinds == 1]
    ok = np.ones(len(oc), dtype=np.int64)
    links = _wall_links(solid)
    fluid = (1 - solid).astype(np.float32)
    sx, sy, sz = (s.astype(np.float32) for s in (lat.sig_x, lat.sig_y, lat.sig_z))
    feq = np.zeros((19, nz), dtype=np.float32)
    tau0, smag = np.float32(0.5005), np.float32(18 * math.sqrt(2) * 0.17**2)

    def one() -> None:
        nonlocal f, fn
        K.fill_walls(f, links)
        K.step(f, fn, fluid, sx, sy, sz, feq, tau0, smag)
        _apply_boundary(fn, oc, on, ok, up, vp)
        f, fn = fn, f

    one()  # compile
    t0 = time.perf_counter()
    for _ in range(steps):
        one()
    dt = time.perf_counter() - t0
    return lat.cells * steps / dt / 1e6, lat.cells


def pylbm_mlups(steps: int, cells: int) -> tuple[float, str]:
    import pylbm
    import sympy as sp

    rho, qx, qy, qz = sp.symbols("rho, qx, qy, qz")
    X, Y, Z = sp.symbols("X, Y, Z")
    st = pylbm.Stencil({"dim": 3, "schemes": [{"velocities": list(range(19))}]})
    c = [(v.vx, v.vy, v.vz) for v in st.v[0]]
    w = [sp.Rational(1, {0: 3, 1: 18, 2: 36}[sum(map(abs, v))]) for v in c]
    polys = [1, X, Y, Z, X**2, Y**2, Z**2, X * Y, X * Z, Y * Z, X**2 * Y, X**2 * Z, Y**2 * X,
             Y**2 * Z, Z**2 * X, Z**2 * Y, X**2 * Y**2, X**2 * Z**2, Y**2 * Z**2]  # fmt: skip
    eq = []
    for p in polys:
        m = 0
        for (cx, cy, cz), wi in zip(c, w, strict=True):
            cq = cx * qx + cy * qy + cz * qz
            feq = wi * (
                rho
                + 3 * cq
                + sp.Rational(9, 2) * cq**2
                - sp.Rational(3, 2) * (qx**2 + qy**2 + qz**2)
            )
            m += sp.sympify(p).subs({X: cx, Y: cy, Z: cz}) * feq
        eq.append(sp.expand(m))
    s = 1 / 0.5005
    n = round(cells ** (1 / 3))
    last = None
    for gen in ("cython", "numpy"):
        try:
            sim = pylbm.Simulation(
                {
                    "box": {"x": [0, n], "y": [0, n], "z": [0, n], "label": -1},
                    "space_step": 1,
                    "scheme_velocity": 1,
                    "schemes": [
                        {
                            "velocities": list(range(19)),
                            "conserved_moments": [rho, qx, qy, qz],
                            "polynomials": polys,
                            "relaxation_parameters": [0, 0, 0, 0] + [s] * 15,
                            "equilibrium": eq,
                        }
                    ],
                    "init": {rho: 1.0, qx: 0.05, qy: 0.0, qz: 0.0},
                    "generator": gen,
                },
            )
            sim.one_time_step()
            t0 = time.perf_counter()
            for _ in range(steps):
                sim.one_time_step()
            dt = time.perf_counter() - t0
            return n**3 * steps / dt / 1e6, gen
        except (RuntimeError, OSError, ImportError) as exc:  # no compiler: NumPy generator
            last = exc
    raise RuntimeError(f"pylbm did not run: {last}")


def main() -> None:
    ap = parser_of(__doc__)
    ap.add_argument("--steps", type=count, default=40)
    ap.add_argument("--threads", type=numba_threads, nargs="+", default=[1, 2])
    args = ap.parse_args()
    rows: dict[str, object] = {}
    cells = 0
    for t in args.threads:
        rows[f"gatetrace_{t}thread"], cells = gatetrace_mlups(args.steps, t)
    try:
        rows["pylbm"], gen = pylbm_mlups(args.steps, cells)
        rows["pylbm_generator"] = gen
    except ImportError:
        rows["pylbm"] = "not installed (pip install -e '.[bench]')"
    except RuntimeError as exc:  # mpi4py, which pylbm imports, without an MPI library
        rows["pylbm"] = f"not runnable: {str(exc).splitlines()[0]} (pip install mpich)"
    rows["cells"] = cells
    rows["machine"] = (
        f"{platform.processor() or platform.machine()}, {numba.config.NUMBA_NUM_THREADS} threads"
    )
    base = rows["pylbm"] if isinstance(rows["pylbm"], float) else None
    print(f"{'solver':<24} {'MLUPS':>6} {'vs pylbm':>9}")
    for t in args.threads:
        v = rows[f"gatetrace_{t}thread"]
        ratio = f"{v / base:8.2f}x" if base else f"{'-':>9}"
        print(f"{f'gatetrace, {t} thread(s)':<24} {v:6.1f} {ratio}")
    if base:
        name = f"pylbm ({rows['pylbm_generator']})"
        print(f"{name:<24} {base:6.1f} {1:8.2f}x")
    else:
        print(f"pylbm: {rows['pylbm']}")
    print(json.dumps(rows, indent=2, default=str))


if __name__ == "__main__":
    main()
