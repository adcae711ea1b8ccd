"""A 3-D lattice-Boltzmann flow solver over a city height map (D3Q19, BGK + Smagorinsky).

The solver computes the wind around the buildings for one global wind direction, normalised by the
reference speed (the inflow speed at ``z_ref``), so that one field per direction serves every global
speed (sharp-edged buildings: the flow pattern is Reynolds-number independent to first order).

Layout of the lattice along x and y (cells of size ``resolution``)::

    | sponge | margin | city square | margin | sponge |

and along z: one solid ground layer (k = 0, wall at z = 0), the fluid up to well above the tallest
building, then a top sponge. Cell (i, j, k) of the city part has its centre at
``x = (i + 0.5) dx``, ``y = (j + 0.5) dx``, ``z = (k - 0.5) dx``.

Why the inflow is rotated and not the city: rotating the height map would need a lattice that
covers the rotated square (up to √2 wider, about twice the cells at 45°) and would re-sample the
buildings differently for each direction, so the walls of the flow would not be the walls the
drone collides with. Keeping the city fixed on the lattice and imposing the inflow profile with the
wanted direction on the upwind faces (non-equilibrium extrapolation, velocity given) and a
pressure outflow (ρ = 1, velocity extrapolated) on the downwind faces keeps one geometry for all
directions and stores the fields directly on the runtime grid. Sponge layers on every side and on
top relax the flow towards the inflow profile, so reflections from the oblique boundaries do not
reach the city.

Boundaries: halfway bounce-back (no slip) on buildings and the ground; Smagorinsky eddy viscosity
(C_s = 0.17 by default) keeps BGK stable at the low molecular viscosity of air.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import numbers
import os
import signal
import subprocess
import sys
import threading
import time
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
from numba import njit

from gatetrace import __version__, _io
from gatetrace._memory import physical_memory as _physical_memory
from gatetrace._threads import launch_numba_pool
from gatetrace.errors import GatetraceError
from gatetrace.wind import _lbm_kernel as K

# numba's cache knows this file's text only: the digest of the gatetrace modules its
# cached kernels take code or values from (scripts/numba_stamps.py --write renews it)
_NUMBA_DEPENDS = "gatetrace.wind._lbm_kernel dff2f6d882d73654"

__all__ = [
    "DirectionResult",
    "Lattice",
    "SolverConfig",
    "build_lattice",
    "inflow_profile",
    "solve_direction",
]

CS = 1.0 / math.sqrt(3.0)  # lattice speed of sound
MACH_CEILING = 0.3  # the largest max_mach: the usual bound of the low-Mach (incompressible) regime


@dataclass(frozen=True)
class SolverConfig:
    """Settings of the flow solver. Lengths in metres; lattice quantities dimensionless."""

    resolution: float = 10.0
    """Lattice spacing in m (cells are cubes)."""
    u_top: float = 0.057
    """Peak inflow speed in lattice units (at the top of the fluid); sets the Mach number."""
    max_mach: float = 0.1
    """Largest allowed Mach number of the peak inflow speed, u_top / c_s."""
    tau0: float = 0.5005
    """BGK relaxation time of the molecular viscosity (lattice units, > 0.5)."""
    smagorinsky: float = 0.17
    """Smagorinsky constant C_s of the eddy viscosity."""
    profile: str = "power"
    """Inflow boundary-layer profile: 'power' (u ∝ z^alpha) or 'log' (u ∝ ln(z / z0))."""
    alpha: float = 0.3
    """Power-law exponent (about 0.3 over dense urban terrain)."""
    z0: float = 1.0
    """Roughness length in m for the log profile."""
    z_ref: float = 60.96
    """Reference height in m: the field is normalised by the inflow speed here."""
    margin: float = 50.0
    """Fluid margin in m between the city square and the lateral sponges."""
    sponge: float = 40.0
    """Thickness in m of the lateral and top sponge layers."""
    sponge_strength: float = 0.1
    """Largest per-step relaxation rate towards the inflow equilibrium in the sponges."""
    top_factor: float = 1.1
    """The fluid reaches at least this factor times the tallest building (before the top sponge)."""
    min_top: float = 160.0
    """The fluid reaches at least this height in m."""
    max_top: float = 150.0
    """The fluid reaches at most this height in m; taller buildings are cut here (their tops
    matter little for the flow in the flight layer, and the cells cost time)."""
    surround: str = "periodic"
    """What fills the margins and lateral sponges: 'periodic' (the city repeated, so the square
    sits inside an urban fabric as in a real downtown) or 'open' (flat ground: an island city)."""
    edge_street_max: float = 40.0
    """With ``surround='periodic'``: building-free bands along both edges of an axis at most this
    wide (m) are edge streets, and the copies overlap so that the two meet in one street (the
    narrower band's width of overlap) instead of a channel of twice the width. Wider bands are
    open ground and are repeated as they are; 0 turns the overlap off."""
    store_height: float = 80.0
    """Fields are stored from the ground up to this height in m (the flight layer and above),
    or up to the city's flight ceiling where that is higher."""
    spinup_flowthroughs: float = 2.0
    """Steps discarded before averaging starts (the start-up transient), in flow-through times
    of the city at the reference speed; at most half of the step limit. (1.0 averaged the
    built-in city's flow while it still settled: its fields then moved by 7–9 % when the
    averaging started later, twice what their standard errors allow; docs/wind.md.)"""
    window_flowthroughs: float = 0.25
    """Length of an averaging window (a batch of the batch-means estimate), in flow-through
    times."""
    min_windows: int = 4
    """Windows averaged before convergence is tested."""
    max_flowthroughs: float = 5.0
    """Hard limit on the steps, spin-up included, in flow-through times (the run then stops
    unconverged)."""
    tol: float = 0.03
    """Converged when the standard error of the mean field, estimated from the spread of the
    window means (batch means), falls below this fraction of the mean (relative L2 over the
    stored fluid nodes)."""
    sample_every: int = 10
    """Steps between samples of the velocity for the mean and RMS."""
    min_cells_ceiling: int = 4
    """The flight ceiling must span at least this many cells (else the resolution is too coarse)."""
    max_footprint_error: float = 0.2
    """Largest relative change of the built-up plan area when the city is put on the lattice."""

    def validate(self) -> None:
        """Raise :class:`GatetraceError` for settings the solver cannot run stably."""
        # the kinds first: a string or None was a TypeError from a comparison or the Mach
        # number's division, a step count of 2.5 a window that no step count reaches
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "str":  # (checked against their names below)
                continue
            if not isinstance(value, numbers.Real) or isinstance(value, bool | np.bool_):
                raise GatetraceError(f"wind solver {f.name} must be a number, got {value!r}")
            if f.type == "int" and not float(value).is_integer():
                raise GatetraceError(f"wind solver {f.name} must be a whole number, got {value!r}")
        if not (self.resolution > 0 and math.isfinite(self.resolution)):
            raise GatetraceError(
                f"wind resolution must be a finite number of metres > 0, got {self.resolution}"
            )
        # (a limit of 1 let u_top = 0.5 through, Mach 0.87, where the lattice-Boltzmann flow is
        # no longer the incompressible one; one of 0 or less refused every u_top, naming a
        # negative largest one)
        if not 0 < self.max_mach <= MACH_CEILING:
            raise GatetraceError(
                f"wind solver max_mach must be in (0, {MACH_CEILING:g}] (the lattice-Boltzmann "
                f"flow is the incompressible one only at low Mach numbers), got {self.max_mach}"
            )
        mach = self.u_top / CS
        if mach > self.max_mach:
            # (rounded down: to the nearest, a max_mach of 0.05 named 0.0289, itself refused)
            most = math.floor(self.max_mach * CS * 1e4) / 1e4
            raise GatetraceError(
                f"wind solver Mach number {mach:.3f} (u_top={self.u_top}) exceeds the limit "
                f"{self.max_mach}; lower u_top to at most {most:.4f}"
            )
        if not 0 < self.u_top:
            raise GatetraceError(f"wind solver u_top must be > 0, got {self.u_top}")
        if not self.tau0 > 0.5:
            raise GatetraceError(f"wind solver tau0 must be > 0.5, got {self.tau0}")
        if self.surround not in ("periodic", "open"):
            raise GatetraceError(
                f"wind surround must be 'periodic' or 'open', got {self.surround!r}"
            )
        if self.profile not in ("power", "log"):
            raise GatetraceError(f"wind profile must be 'power' or 'log', got {self.profile!r}")
        if not 0 <= self.alpha < 1:
            raise GatetraceError(f"wind profile alpha must be in [0, 1), got {self.alpha}")
        # the profile is normalised at z_ref: a height of 0 (or a log law's roughness at or
        # above it) divided by zero, and a roughness above it turned the profile's sign
        if not (self.z_ref > 0 and math.isfinite(self.z_ref)):
            raise GatetraceError(
                f"wind profile z_ref must be a finite height > 0 m, got {self.z_ref}"
            )
        if self.profile == "log" and not 0 < self.z0 < self.z_ref:
            raise GatetraceError(
                f"wind profile z0 must be in (0, z_ref = {self.z_ref:g}) m, got {self.z0}"
            )
        if not 0 <= self.sponge_strength <= 0.5:
            raise GatetraceError(
                f"wind sponge_strength must be in [0, 0.5], got {self.sponge_strength}"
            )
        for name, low, strict in (
            ("window_flowthroughs", 0, True),
            ("max_flowthroughs", 0, True),
            ("spinup_flowthroughs", 0, False),
            ("min_windows", 2, False),
            ("tol", 0, True),
            ("sample_every", 1, False),
            # (0 or less switched the resolution check off: any spacing passed)
            ("min_cells_ceiling", 1, False),
        ):
            value = getattr(self, name)
            # (NaN fails either test; infinity is no step count)
            if not (value > low if strict else value >= low) or not math.isfinite(value):
                need = f"> {low}" if strict else f">= {low}"
                raise GatetraceError(f"wind solver {name} must be finite and {need}, got {value}")
        if self.sponge < 2 * self.resolution:
            # (it read "wind sponge (40.0 m) must span at least two cells of 25.0 m", naming a
            # setting no command has, and not the --resolution that would pass)
            raise GatetraceError(
                f"wind resolution {self.resolution:g} m is too coarse for the solver's sponge "
                f"layers of {self.sponge:g} m, which must span two cells: use at most "
                f"{self.sponge / 2:g} m"
            )
        # (a negative max_footprint_error refused every city, the footprint unchanged or not)
        for name, low, strict in (("margin", 0, False), ("store_height", 0, True),
                                  ("smagorinsky", 0, False),
                                  ("max_footprint_error", 0, False)):  # fmt: skip
            value = getattr(self, name)
            if not (value > low if strict else value >= low):
                need = f"> {low}" if strict else f">= {low}"
                raise GatetraceError(f"wind solver {name} must be {need}, got {value}")
        # the rest: a NaN switched a check off (max_mach, the ceiling and footprint checks)
        # or was a ValueError, an infinite length an OverflowError, in the lattice
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type in ("float", "int") and not math.isfinite(value):
                raise GatetraceError(f"wind solver {f.name} must be a finite number, got {value}")

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def inflow_profile(z: np.ndarray, cfg: SolverConfig) -> np.ndarray:
    """Inflow speed at heights ``z`` (m, any shape), normalised to 1 at ``cfg.z_ref``."""
    z = np.maximum(np.asarray(z, dtype=np.float64), 1e-3)
    if cfg.profile == "power":
        return (z / cfg.z_ref) ** cfg.alpha
    zz = np.maximum(z, cfg.z0 * 1.01)
    return np.log(zz / cfg.z0) / math.log(cfg.z_ref / cfg.z0)


@dataclass
class Lattice:
    """The city put on the lattice, shared by all directions.

    Attributes:
        solid: ``[nx, ny, nz]`` uint8, 1 for building or ground cells.
        offset: lattice index of city cell 0 along x and y (sponge + margin cells).
        city_cells: number of lattice cells covering the city square along x and y.
        store_nz: number of z-levels stored (k = 0 .. store_nz - 1, k = 0 the ground).
        profile: ``[nz]`` inflow speed profile in lattice units (0 in the ground layer).
        u_ref: lattice speed at ``z_ref`` (the normalisation).
        sig_x, sig_y, sig_z: sponge strengths per index.
    """

    cfg: SolverConfig
    solid: np.ndarray
    offset: int
    city_cells: int
    store_nz: int
    profile: np.ndarray
    u_ref: float
    sig_x: np.ndarray
    sig_y: np.ndarray
    sig_z: np.ndarray
    city_size: float
    extra: dict[str, object] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.solid.shape)  # type: ignore[return-value]

    @property
    def cells(self) -> int:
        return int(np.prod(self.solid.shape))

    def city_slice(self) -> tuple[slice, slice, slice]:
        """Index of the stored region: the city square, ground to ``store_height`` (or the
        flight ceiling, where higher)."""
        o, n = self.offset, self.city_cells
        return slice(o, o + n), slice(o, o + n), slice(0, self.store_nz)

    def flowthrough_steps(self) -> int:
        """Steps for the reference-speed flow to cross the city square."""
        return math.ceil(self.city_cells / self.u_ref)


BYTES_PER_CELL = 2 * 19 * 4 + 3 * 8 + 4 + 1
"""Memory per lattice cell: the two population arrays of the pull scheme (float32), the
velocity (float64), the fluid mask (float32) and the solid flag. (It counted one population
array and the averaging sums as if they covered the whole lattice: 149 bytes, where a solve
holds about 250 a cell, so a lattice that did not fit in memory passed the check.)"""
BYTES_PER_STORED_CELL = 3 * 2 * 3 * 8 + 8 * 3 * 8
"""Memory per cell of the stored region: sums and squares of the three components in the
window, total and batch-means moments, and the mean and RMS fields with the temporaries
they are worked out in."""


def _sponge_ramp(n_total: int, n_sponge: int, strength: float, both: bool) -> np.ndarray:
    s = np.zeros(n_total)
    d = np.arange(n_sponge)
    ramp = strength * ((n_sponge - d) / n_sponge) ** 2
    s[n_total - 1 - d] = ramp
    if both:
        s[d] = ramp
    return s


def _on_lattice(hm: np.ndarray, resolution: float, size: float, nc: int) -> np.ndarray:
    """The height map ``hm`` (cells of ``resolution`` m) sampled at the centres of an
    ``nc`` × ``nc`` lattice over the square of side ``size``."""
    centres = (np.arange(nc) + 0.5) * (size / nc)
    idx = np.clip((centres / resolution).astype(np.int64), 0, hm.shape[0] - 1)
    return hm[np.ix_(idx, idx)]


def _coarsest_keeping_footprint(
    hm: np.ndarray, resolution: float, size: float, dx: float, limit: float
) -> float | None:
    """The coarsest lattice spacing below ``dx`` (in steps of 10 %, to two decimals, down to the
    height map's own ``resolution``, tried last) on which the built-up area of ``hm`` changes by
    at most ``limit``; None where none does. (The change is not monotonic in the spacing: this
    is a spacing that passes, the first one found going finer.)"""
    area = float(np.mean(hm > 0))

    def keeps(step: float) -> bool:
        on = _on_lattice(hm, resolution, size, round(size / step))
        return abs(float(np.mean(on > 0)) - area) <= limit * area

    step = dx
    while True:
        step = min(round(step * 0.9, 2), round(step - 0.01, 2))
        if step <= resolution or step <= 0:  # (the map's own cells, last)
            return float(resolution) if resolution < dx and keeps(resolution) else None
        if keeps(step):
            return step


def build_lattice(
    heightmap: np.ndarray,
    resolution: float,
    cfg: SolverConfig,
    ceiling: float = 60.96,
    size: float | None = None,
) -> Lattice:
    """Put a city on the lattice.

    Args:
        heightmap: ``[hx, hy]`` building heights in m over a square city; cell (a, b) covers
            ``[a r, (a+1) r] × [b r, (b+1) r]`` with ``r = resolution``.
        resolution: the height map's cell size in m.
        cfg: solver settings (``cfg.resolution`` is the lattice spacing).
        ceiling: flight ceiling in m (the lattice must resolve the flight layer).
        size: side of the city square in m (default: the height map's extent). The lattice
            spacing is adjusted slightly so that a whole number of cells spans the square.

    Raises:
        GatetraceError: for unstable settings or a lattice too coarse for the city.
    """
    cfg.validate()
    hm = np.asarray(heightmap, dtype=np.float64)
    if hm.ndim != 2 or hm.shape[0] != hm.shape[1] or hm.shape[0] < 2:
        raise GatetraceError(f"height map must be a square 2-D array, got shape {hm.shape}")
    if not np.all(np.isfinite(hm)) or hm.min() < 0:
        raise GatetraceError("height map must be finite and non-negative")
    dx = cfg.resolution
    size = float(size) if size is not None else hm.shape[0] * resolution
    if ceiling / dx < cfg.min_cells_ceiling:
        # (rounded down: to the nearest, a ceiling of 47.99 m named 12.00 m, itself refused)
        most = math.floor(ceiling / cfg.min_cells_ceiling * 100) / 100
        raise GatetraceError(
            f"wind resolution {dx} m is too coarse for the flight ceiling of {ceiling} m: "
            f"use at most {most:.2f} m"
        )
    # (a spacing of 1e-300 m was an OverflowError traceback, from the memory figure below or
    # from round() of an infinite count: a million cells across is far beyond any memory)
    if not size / dx < 1e6:
        raise GatetraceError(
            f"wind resolution {dx} m gives {size / dx:.3g} cells across the city of {size:g} m, "
            "a lattice far beyond any machine's memory; use a coarser resolution"
        )
    nc = round(size / dx)
    if nc < 4:
        raise GatetraceError(f"wind resolution {dx} m is too coarse for a city of {size} m")
    ns = max(2, round(cfg.sponge / dx))
    nm = max(2, round(cfg.margin / dx))
    off = ns + nm
    nxy = nc + 2 * off
    h_max = float(hm.max())
    top = min(max(cfg.top_factor * h_max, cfg.min_top), cfg.max_top)
    # the stored box reaches the flight ceiling at least: the field wind reads a position above
    # it at its top layer, so a ceiling above store_height (a city file's) gave the flight layer
    # above store_height the field of a lower level, without a word
    store = max(cfg.store_height, ceiling)
    top = max(top, store + 4 * dx)
    nz_fluid = math.ceil(top / dx)
    nz = 1 + nz_fluid + ns
    store_nz = min(nz - ns, 1 + math.ceil(store / dx) + 1)
    # refuse a lattice that cannot fit in memory before allocating any of it: per cell the
    # solver holds two sets of 19 float32 populations and the float64 velocity, per stored
    # cell the averaging sums
    need = nxy * nxy * nz * BYTES_PER_CELL + nc * nc * store_nz * BYTES_PER_STORED_CELL
    have = _physical_memory()
    if have is not None and need > have:
        raise GatetraceError(
            f"wind resolution {dx} m gives a lattice of {nxy} × {nxy} × {nz} cells, about "
            f"{need / 2**30:.0f} GiB, more than this machine's {have / 2**30:.0f} GiB; use a "
            "coarser resolution"
        )
    # Sample the height map at the lattice cell centres.
    h_lat = _on_lattice(hm, resolution, size, nc)
    area_fine = float(np.mean(hm > 0))
    area_lat = float(np.mean(h_lat > 0))
    if area_fine > 0 and abs(area_lat - area_fine) / area_fine > cfg.max_footprint_error:
        finer = _coarsest_keeping_footprint(hm, resolution, size, dx, cfg.max_footprint_error)
        advice = (
            f"; a lattice of {finer:g} m keeps it within the limit (the resolution of "
            "gatetrace wind build --resolution, or of the env's wind_options)"
            if finer is not None
            else f"; no lattice down to the height map's own {resolution:g} m keeps it within "
            "the limit"
        )
        raise GatetraceError(
            f"wind resolution {dx} m is too coarse for this city: the built-up area changes by "
            f"{abs(area_lat - area_fine) / area_fine:.0%} on the lattice "
            f"(limit {cfg.max_footprint_error:.0%}){advice}"
        )
    # Buildings thinner than one cell would vanish; require that most buildings survive.
    if area_fine > 0 and area_lat == 0:
        raise GatetraceError(f"wind resolution {dx} m is too coarse: every building vanishes")
    zc = (np.arange(nz) - 0.5) * dx
    solid = np.zeros((nxy, nxy, nz), dtype=np.uint8)
    solid[:, :, 0] = 1
    if cfg.surround == "periodic":
        # Margins and lateral sponges repeat the city (wrapped coordinates), so the inflow
        # reaches the square through an urban canopy and not as a jet over open ground.
        # Edge streets: a city whose square ends in a street on both sides of an axis would
        # meet its copy in a street of twice the width (a channel no real grid has), so the
        # copies overlap by the narrower of the two edge streets.
        ox, oy = _edge_street_overlap(hm, round(cfg.edge_street_max / resolution))
        lc = (np.arange(nxy) - off + 0.5) * (size / nc)
        wx = np.clip(((lc % (size - ox * resolution)) / resolution).astype(np.int64), 0,
                     hm.shape[0] - 1)  # fmt: skip
        wy = np.clip(((lc % (size - oy * resolution)) / resolution).astype(np.int64), 0,
                     hm.shape[1] - 1)  # fmt: skip
        h_all = hm[np.ix_(wx, wy)]
        h_all[off : off + nc, off : off + nc] = h_lat
        built = zc[None, None, :] < h_all[:, :, None]
        solid |= built.astype(np.uint8)
    else:
        built = zc[None, None, :] < h_lat[:, :, None]
        solid[off : off + nc, off : off + nc, :] |= built.astype(np.uint8)
    prof = inflow_profile(zc, cfg)
    prof[0] = 0.0
    # The profile is normalised at z_ref; u_top fixes its largest value in lattice units.
    prof_top = float(prof[1 : nz - ns].max())
    u_ref = cfg.u_top / prof_top
    profile = np.minimum(prof, prof_top) * u_ref
    sig_xy = _sponge_ramp(nxy, ns, cfg.sponge_strength, both=True)
    sig_z = _sponge_ramp(nz, ns, cfg.sponge_strength, both=False)
    return Lattice(
        cfg=cfg,
        solid=solid,
        offset=off,
        city_cells=nc,
        store_nz=store_nz,
        profile=profile,
        u_ref=u_ref,
        sig_x=sig_xy,
        sig_y=sig_xy.copy(),
        sig_z=sig_z,
        city_size=size,
        extra={"h_max": h_max, "plan_area_fine": area_fine, "plan_area_lattice": area_lat},
    )


def _edge_street_overlap(hm: np.ndarray, max_cells: int) -> tuple[int, int]:
    """Height-map cells by which the periodic copies overlap along x and y.

    Along each axis: the narrower of the two building-free bands at the square's edges when
    both are at most ``max_cells`` wide (edge streets), else 0 (a building touches an edge, or
    a band is open ground).
    """
    occ = hm > 0
    out = []
    for axis in (1, 0):  # columns along x: any building over y; then rows along y
        line = occ.any(axis=axis)
        lead = int(np.argmax(line))
        trail = int(np.argmax(line[::-1]))
        street = line.any() and max(lead, trail) <= max_cells
        out.append(min(lead, trail) if street else 0)
    return out[0], out[1]


@njit(cache=True)
def _apply_boundary(fn, cells, nbs, kinds, upx, upy):  # pragma: no cover - numba
    """Non-equilibrium extrapolation on the open faces.

    ``cells``/``nbs``: ``[M, 3]`` boundary cells and their inward neighbours; ``kinds[m]`` 0 for a
    velocity inlet (inflow profile, density extrapolated), 1 for a pressure outlet (ρ = 1,
    velocity extrapolated).
    """
    eq_b = np.empty(19)
    eq_n = np.empty(19)
    for m in range(cells.shape[0]):
        i, j, k = cells[m, 0], cells[m, 1], cells[m, 2]
        a, b, c = nbs[m, 0], nbs[m, 1], nbs[m, 2]
        rho = 0.0
        mx = 0.0
        my = 0.0
        mz = 0.0
        for q in range(19):
            g = fn[q, a, b, c]
            rho += g
            mx += K.CX[q] * g
            my += K.CY[q] * g
            mz += K.CZ[q] * g
        ux, uy, uz = mx / rho, my / rho, mz / rho
        K.equilibrium(rho, ux, uy, uz, eq_n)
        if kinds[m] == 0:
            K.equilibrium(rho, upx[k], upy[k], 0.0, eq_b)
        else:
            K.equilibrium(1.0, ux, uy, uz, eq_b)
        for q in range(19):
            fn[q, i, j, k] = eq_b[q] + (fn[q, a, b, c] - eq_n[q])


@njit(cache=True)
def _init_equilibrium(f, solid, upx, upy):  # pragma: no cover - numba
    eq = np.empty(19)
    nx, ny, nz = solid.shape
    for k in range(nz):
        K.equilibrium(1.0, upx[k], upy[k], 0.0, eq)
        for i in range(nx):
            for j in range(ny):
                if solid[i, j, k]:
                    for q in range(19):
                        f[q, i, j, k] = 0.0
                else:
                    for q in range(19):
                        f[q, i, j, k] = eq[q]


def _wall_links(solid: np.ndarray) -> np.ndarray:
    """``[M, 4]`` links ``(q, i, j, k)``: solid cell s whose neighbour s + c_q is interior fluid."""
    _nx, _ny, _nz = solid.shape
    interior = np.zeros_like(solid, dtype=bool)
    interior[1:-1, 1:-1, 1:-1] = solid[1:-1, 1:-1, 1:-1] == 0
    out = []
    for q in range(1, 19):
        cx, cy, cz = int(K.CX[q]), int(K.CY[q]), int(K.CZ[q])
        x = np.argwhere(interior)
        s = x - np.array([cx, cy, cz])
        keep = solid[s[:, 0], s[:, 1], s[:, 2]] == 1
        s = s[keep]
        out.append(np.column_stack([np.full(len(s), q), s]))
    return np.concatenate(out).astype(np.int64)


def _boundary_cells(
    solid: np.ndarray, direction: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Open-boundary cells ``[M, 3]``, their inward neighbours ``[M, 3]`` and kinds ``[M]``.

    Kind 0: upwind, lateral or top face, held at the inflow equilibrium; kind 1: downwind
    face, a pressure outlet (ρ = 1, velocity and non-equilibrium part extrapolated) updated
    every step.
    """
    nx, ny, nz = solid.shape
    ii, jj, kk = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(1, nz), indexing="ij")
    on = (ii == 0) | (ii == nx - 1) | (jj == 0) | (jj == ny - 1) | (kk == nz - 1)
    c = np.column_stack([ii[on], jj[on], kk[on]]).astype(np.int64)
    nb = c.copy()
    nb[:, 0] = np.clip(nb[:, 0], 1, nx - 2)
    nb[:, 1] = np.clip(nb[:, 1], 1, ny - 2)
    nb[:, 2] = np.clip(nb[:, 2], 1, nz - 2)
    normal = (c - nb).astype(np.float64)  # outward
    un = normal[:, 0] * direction[0] + normal[:, 1] * direction[1]
    # Buildings may reach the faces (periodic surroundings): solid boundary cells are walls;
    # a fluid face cell whose inward neighbour is solid has nothing to extrapolate from and is
    # held at the inflow equilibrium like an inlet.
    keep = solid[c[:, 0], c[:, 1], c[:, 2]] == 0
    c, nb, un, normal = c[keep], nb[keep], un[keep], normal[keep]
    nb_solid = solid[nb[:, 0], nb[:, 1], nb[:, 2]] == 1
    # Only faces the wind leaves through (angle to the outward normal below about 75°) are
    # outlets; faces along the wind hold the inflow state, so the flow blocked by a dense city
    # goes over it instead of escaping sideways through a lateral outlet.
    outlet = un > 0.25 * np.hypot(normal[:, 0], normal[:, 1])
    kinds = np.where(~outlet | (c[:, 2] == nz - 1) | nb_solid, 0, 1).astype(np.int64)
    return c, nb, kinds


@dataclass
class DirectionResult:
    """Solver output for one direction, on the stored region ``[3, n, n, store_nz]``.

    ``mean``: mean velocity / reference speed; ``rms``: RMS of the velocity fluctuation
    (per component, averaged over the three components) / reference speed, ``[n, n, store_nz]``.
    """

    mean: np.ndarray
    rms: np.ndarray
    steps: int
    converged: bool
    residual: float
    wall_s: float
    mlups: float
    windows: int = 0
    """Averaging windows behind the mean (the batch-means sample size)."""


def _state_key(lat: Lattice, angle_deg: float) -> str:
    """Key of a state checkpoint: the lattice, the direction and the package version (the state
    of another version's solver, which may differ, is not resumed)."""
    blob = json.dumps(
        {
            "version": __version__,
            "cfg": lat.cfg.to_dict(),
            "shape": lat.shape,
            "solid": hashlib.sha256(lat.solid).hexdigest(),
            "angle": round(angle_deg, 6),
        },
        sort_keys=True,
    )  # fmt: skip
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


#: Set in the child of :func:`_kernels_from_cache` (and once the child has run): no other.
_kernels_warmed = False

_WARM_CHILD = """
import numpy as np
import gatetrace.wind.solver as S
S._kernels_warmed = True
cfg = S.SolverConfig(resolution=8.0, margin=24.0, sponge=24.0, min_top=96.0, store_height=64.0,
                     u_top=0.05, surround="open")
hm = np.zeros((80, 80))
hm[30:50, 30:50] = 40.0
S.solve_direction(S.build_lattice(hm, 2.0, cfg), 30.0, max_steps=2)
"""


def _kernels_from_cache() -> None:
    """Compile the parallel LBM kernels in a child process, so that this one loads them from
    numba's cache. numba runs a parallel kernel it has just compiled from another build of its
    loop than the one it caches, and in the vectorised step they round differently in
    float32's last place: the first wind build on a fresh cache (a new install) solved other
    fields than every later build. Once per process, and only where the kernels are not loaded
    yet; a child that fails leaves the compilation to this process, as before."""
    global _kernels_warmed
    # (a kernel loaded or compiled here has signatures; under NUMBA_DISABLE_JIT it is plain)
    if _kernels_warmed or any(getattr(k, "signatures", True) for k in (K.step, K.velocity)):
        return
    _kernels_warmed = True
    root = str(Path(__file__).resolve().parents[2])  # (the gatetrace this process imported)
    path = os.environ.get("PYTHONPATH")
    env = {**os.environ, "PYTHONPATH": root if not path else os.pathsep.join((root, path))}
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        subprocess.run(
            [sys.executable, "-c", _WARM_CHILD], env=env, stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600, check=False,
        )  # fmt: skip


def solve_direction(
    lat: Lattice,
    angle_deg: float,
    checkpoint: Path | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    max_steps: int | None = None,
    checkpoint_every_s: float = 60.0,
    say: Callable[[str], None] | None = None,
) -> DirectionResult:
    """Run the solver to a statistically steady state for one flow direction.

    Args:
        lat: the lattice from :func:`build_lattice`.
        angle_deg: direction the wind blows *towards*, degrees counter-clockwise from +x (east).
        checkpoint: a file for periodic atomic state checkpoints (and one when SIGINT or
            SIGTERM stops the run: in the main thread the signal is held back to the end of
            the step it comes in, whose state is saved, and then acts as it came); an existing
            checkpoint of the same lattice and direction is resumed, one of another (or a
            damaged one) is replaced, and a file there that is no solver state is refused
            before the run. When the run ends it removes the file only if it is its own state
            or a damaged one.
        progress: called as ``progress(step, planned_steps, residual)`` after every window.
        max_steps: override of the hard step limit (tests).
        checkpoint_every_s: seconds of wall time between checkpoints.
        say: called with a line when the checkpoint is of another package version (the
            direction then starts over).

    Returns:
        The mean and RMS fields on the stored region, normalised by the reference speed.

    Raises:
        GatetraceError: if the run diverges (velocity beyond the stability limit or NaN), or
            if the checkpoint path holds a file that is no solver state.
    """
    _kernels_from_cache()
    launch_numba_pool()  # (its first parallel kernel reset torch's thread count)
    found, why, saved = (
        _state_file(checkpoint) if checkpoint is not None else ("missing", None, None)
    )
    if found == "foreign":
        # refused before the run: its checkpoints would replace the file (its end removed it)
        raise GatetraceError(
            f"wind solver checkpoint {checkpoint} holds a file that is no solver state ({why}); "
            "move it away or name another checkpoint file"
        )
    cfg = lat.cfg
    phi = math.radians(angle_deg)
    dvec = (math.cos(phi), math.sin(phi))
    upx = lat.profile * dvec[0]
    upy = lat.profile * dvec[1]
    nx, ny, nz = lat.shape
    solid = lat.solid
    cells, nbs, kinds = _boundary_cells(solid, dvec)
    out_cells, out_nbs = cells[kinds == 1], nbs[kinds == 1]
    out_kinds = np.ones(len(out_cells), dtype=np.int64)
    links = _wall_links(solid)
    fluid_f = (1 - solid).astype(np.float32)
    sig_x = lat.sig_x.astype(np.float32)
    sig_y = lat.sig_y.astype(np.float32)
    sig_z = lat.sig_z.astype(np.float32)
    feq_sp = np.empty((19, nz), dtype=np.float32)
    eq = np.empty(19)
    for k in range(nz):
        K.equilibrium(1.0, upx[k], upy[k], 0.0, eq)
        feq_sp[:, k] = eq
    smag = np.float32(18.0 * math.sqrt(2.0) * cfg.smagorinsky**2)
    tau0 = np.float32(cfg.tau0)
    ft = lat.flowthrough_steps()
    sample_every = cfg.sample_every
    window = max(
        sample_every * 4, round(cfg.window_flowthroughs * ft / sample_every) * sample_every
    )
    hard = int(cfg.max_flowthroughs * ft) if max_steps is None else int(max_steps)
    if hard < 1:  # (1e-9 stored the initial state, the inflow profile, as the solved field)
        unit = 10.0 ** (math.floor(math.log10(1 / ft)) - 1)  # (two digits, rounded up)
        least = math.ceil(1 / ft / unit) * unit
        least += unit if int(least * ft) < 1 else 0.0
        raise GatetraceError(
            f"wind solver max_flowthroughs {cfg.max_flowthroughs:g} gives no lattice step (a "
            f"flow-through is {ft} steps on this lattice); give at least {least:.2g}"
        )
    spin = min(int(cfg.spinup_flowthroughs * ft), hard // 2) // sample_every * sample_every
    sl = lat.city_slice()
    region_shape = (3, lat.city_cells, lat.city_cells, lat.store_nz)
    fluid = solid[sl] == 0

    f = np.empty((19, nx, ny, nz), dtype=np.float32)
    step = 0
    # acc: the current window's samples; tot: all averaged samples; bm: moments of the window
    # means (batch means), whose spread gives the standard error of the mean.
    acc = _Moments(region_shape)
    tot = _Moments(region_shape)
    bm = _Moments(region_shape)
    residual = float("inf")
    key = _state_key(lat, angle_deg)
    resumed = False
    if found == "state" and why == key:  # (the header read once, by _state_file)
        assert checkpoint is not None
        try:
            with np.load(checkpoint, allow_pickle=False) as z:
                f[...] = z["f"]
                step = int(z["step"])
                residual = float(z["residual"])
                for name, m in (("acc", acc), ("tot", tot), ("bm", bm)):
                    m.load(z, name)
                resumed = True
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
            # a damaged state (not one this solver wrote: its writes are atomic) only costs
            # the steps it held: the direction starts over, with the same result
            step, residual, resumed = 0, float("inf"), False
            acc, tot, bm = _Moments(region_shape), _Moments(region_shape), _Moments(region_shape)
    elif found == "state" and saved != __version__ and say is not None:
        assert checkpoint is not None
        by = "a version that recorded none" if saved is None else saved
        say(
            f"the saved state {checkpoint.name} of direction {angle_deg:g}° was written by "
            f"gatetrace {by}, this is gatetrace {__version__}; the direction starts over"
        )
    if not resumed:
        _init_equilibrium(f, solid, upx, upy)
    fn = f.copy()
    vel = np.empty((3, nx, ny, nz), dtype=np.float64)
    t0 = time.perf_counter()
    steps_run = 0
    last_ckpt = time.perf_counter()
    # a state saved on an interrupt in the step that converged (below) is converged: the
    # convergence test of that step is the one the run had not made yet (a periodic checkpoint
    # is saved after the test failed, so it fails here too)
    converged = resumed and bm.n >= cfg.min_windows and residual < cfg.tol
    limit = 0.35  # lattice speed beyond which BGK is unstable
    held = _HeldSignals()
    while True:
        with held:  # (Ctrl-C and SIGTERM wait for the end of the step they come in)
            while step < hard and not converged and held.signum is None:
                K.fill_walls(f, links)
                K.step(f, fn, fluid_f, sig_x, sig_y, sig_z, feq_sp, tau0, smag)
                _apply_boundary(fn, out_cells, out_nbs, out_kinds, upx, upy)
                f, fn = fn, f
                step += 1
                steps_run += 1
                if step <= spin:
                    if step % window == 0 or step == spin:
                        K.velocity(f, solid, vel)
                        _check_stable(vel, limit, step, angle_deg)
                        if progress is not None:
                            progress(step, hard, residual)
                        if (
                            checkpoint is not None
                            and time.perf_counter() - last_ckpt > checkpoint_every_s
                        ):
                            _save_checkpoint(checkpoint, key, f, step, residual, acc, tot, bm)
                            last_ckpt = time.perf_counter()
                    continue
                if step % sample_every:
                    continue
                K.velocity(f, solid, vel)
                u = vel[(slice(None), *sl)]
                acc.add(u)
                if acc.n * sample_every < window:
                    continue
                _check_stable(vel, limit, step, angle_deg)
                tot.merge(acc)
                bm.add(acc.total / acc.n)
                acc.clear()
                if bm.n >= 2:
                    mean = bm.total / bm.n
                    var = np.maximum(bm.squares / bm.n - mean**2, 0.0) * (bm.n / (bm.n - 1))
                    residual = float(
                        np.sqrt(
                            np.sum(var[:, fluid]) / bm.n / max(np.sum(mean[:, fluid] ** 2), 1e-30)
                        )
                    )
                if progress is not None:
                    progress(step, hard, residual)
                if bm.n >= cfg.min_windows and residual < cfg.tol:
                    converged = True
                    break
                due = time.perf_counter() - last_ckpt > checkpoint_every_s
                if checkpoint is not None and due:
                    _save_checkpoint(checkpoint, key, f, step, residual, acc, tot, bm)
                    last_ckpt = time.perf_counter()
        signum, held.signum = held.signum, None
        if signum is None:
            break
        # the signal came during a step and was held to its end: the state is whole, and it is
        # saved (the previous handlers back, so a second signal stops the save, whose write is
        # atomic) before the signal is delivered as it came
        if checkpoint is not None:
            _save_checkpoint(checkpoint, key, f, step, residual, acc, tot, bm)
            last_ckpt = time.perf_counter()
        signal.raise_signal(signum)  # (a handler that does not raise: the run goes on)
    wall = time.perf_counter() - t0
    tot.merge(acc)  # samples of an unfinished last window count towards the mean
    if tot.n == 0:  # a step limit shorter than one sample interval (tests): the last state
        K.velocity(f, solid, vel)
        tot.add(vel[(slice(None), *sl)])
    mean = tot.total / tot.n
    var = np.maximum(tot.squares / tot.n - mean**2, 0.0)
    rms = np.sqrt(var.mean(axis=0))
    if not np.all(np.isfinite(mean)):
        raise GatetraceError(f"wind solver produced NaN for direction {angle_deg:g}°")
    mean[:, ~fluid] = 0.0
    rms[~fluid] = 0.0
    if checkpoint is not None and _state_file(checkpoint)[:2] in (
        ("state", key),
        ("damaged", None),
    ):
        # its own state (resumed or written), or a damaged one it replaced; a state of another
        # direction, lattice or version that it never overwrote stays
        checkpoint.unlink()
    mlups = lat.cells * steps_run / max(wall, 1e-9) / 1e6
    return DirectionResult(
        mean=(mean / lat.u_ref).astype(np.float32),
        rms=(rms / lat.u_ref).astype(np.float32),
        steps=step,
        converged=converged,
        residual=residual,
        wall_s=wall,
        mlups=mlups,
        windows=bm.n,
    )


_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
"""How an npz archive (a state checkpoint, whole or cut short) begins."""


def _state_file(path: Path) -> tuple[str, str | None, str | None]:
    """What is at a state checkpoint's path, with the package version of a state (None
    otherwise, or where it recorded none): ``("missing", None, None)``; ``("state", its key,
    version)``, a solver state; ``("damaged", None, None)``, an empty file or an npz archive
    that does not read (a state damaged outside the solver, whose writes are atomic); else
    ``("foreign", why, None)``."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except FileNotFoundError:
        return "missing", None, None
    except IsADirectoryError:
        return "foreign", "a folder", None
    except OSError as exc:
        return "foreign", f"it does not read: {exc.strerror or exc}", None
    if head and head not in _ZIP_MAGIC:
        return "foreign", "not an npz archive", None
    try:
        with np.load(path, allow_pickle=False) as z:
            if "key" not in z.files:
                return "foreign", "an npz archive without a solver state's key", None
            key = str(z["key"])
            saved = None
            with contextlib.suppress(OSError, ValueError, EOFError, zipfile.BadZipFile):
                # (a version entry that does not read leaves the state one, as its key reads)
                saved = str(z["package_version"]) if "package_version" in z.files else None
            return "state", key, saved
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return "damaged", None, None


class _Moments:
    """Running count, sum and sum of squares of equally shaped samples."""

    def __init__(self, shape: tuple[int, ...]) -> None:
        self.total = np.zeros(shape)
        self.squares = np.zeros(shape)
        self.n = 0

    def add(self, x: np.ndarray) -> None:
        self.total += x
        self.squares += x * x
        self.n += 1

    def merge(self, other: _Moments) -> None:
        self.total += other.total
        self.squares += other.squares
        self.n += other.n

    def clear(self) -> None:
        self.total[...] = 0.0
        self.squares[...] = 0.0
        self.n = 0

    def save(self, arrays: dict[str, np.ndarray], name: str) -> None:
        arrays[f"{name}_sum"] = self.total
        arrays[f"{name}_sq"] = self.squares
        arrays[f"{name}_n"] = np.array(self.n)

    def load(self, z, name: str) -> None:
        self.total[...] = z[f"{name}_sum"]
        self.squares[...] = z[f"{name}_sq"]
        self.n = int(z[f"{name}_n"])


def _check_stable(vel: np.ndarray, limit: float, step: int, angle_deg: float) -> None:
    umax = float(np.max(np.abs(vel)))
    if not math.isfinite(umax) or umax > limit:
        raise GatetraceError(
            f"wind solver diverged at step {step} (|u| = {umax:.3g} in lattice units) "
            f"for direction {angle_deg:g}°; lower u_top or refine the resolution"
        )


class _HeldSignals:
    """In its block, SIGINT (Ctrl-C) and SIGTERM are held back: their arrival is recorded in
    ``signum`` (the first of them), for the solver to act on at the end of the step, where its
    state is whole; a KeyboardInterrupt raised mid-step (after the distributions were streamed,
    before the step was counted, or between a sum and its squares) would leave a state that is
    not one of any step. The previous handlers are back when the block ends. Only in the main
    thread (where handlers are set), and not for a signal that is ignored (SIG_IGN) or has a
    handler not set from Python."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    def _hold(self, signum: int, frame: object) -> None:
        if self.signum is None:
            self.signum = signum

    def __enter__(self) -> _HeldSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous = signal.getsignal(sig)
                if previous is None or previous == signal.SIG_IGN:
                    continue
                self._previous[sig] = signal.signal(sig, self._hold)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)  # type: ignore[arg-type]
        self._previous.clear()


def _save_checkpoint(path, key, f, step, residual, acc, tot, bm) -> None:
    arrays: dict[str, np.ndarray] = {
        "key": np.array(key),
        "package_version": np.array(__version__),
        "f": f,
        "step": np.array(step),
        "residual": np.array(residual),
    }
    for name, m in (("acc", acc), ("tot", tot), ("bm", bm)):
        m.save(arrays, name)
    with _io.atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
