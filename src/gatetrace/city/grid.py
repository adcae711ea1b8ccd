"""Height map and clearance field of a city on a regular grid, cached on disk.

Grid: square cells of side ``res`` (metres); cell ``(i, j)`` covers ``[i·res, (i+1)·res) ×
[j·res, (j+1)·res)``, ``nx = ny = ceil(size / res)``; the 3-D grid adds layers ``k`` covering
``[k·res, (k+1)·res)`` up to the ceiling (``nz = ceil(ceiling / res)``).

* ``height[i, j]`` (float32, m): the tallest building whose footprint overlaps the cell with
  positive area (conservative: every point strictly inside a footprint lies in a cell at least
  that tall, so "inside a building" is always a collision; points up to one cell outside a wall
  may count as inside too).
* ``clearance[i, j, k]`` (float32, m): distance from the cell centre to the nearest building
  cell (Euclidean distance transform), minus half a cell for the distance from a cell centre to
  its face. Queries interpolate it trilinearly and take the minimum with the exact distance to
  the boundary of the flight volume (walls, ground, ceiling), so a query costs O(1).

Products are cached as ``.npz`` under ``$GATETRACE_CACHE/city`` (default ``~/.cache/gatetrace``),
keyed by a hash of the city description and the resolution.
"""

from __future__ import annotations

import math
import numbers
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numba as nb
import numpy as np
import shapely
from scipy import ndimage

from gatetrace._io import atomic_path
from gatetrace._memory import physical_memory as _physical_memory
from gatetrace.city.model import City
from gatetrace.errors import GatetraceError

__all__ = [
    "CityGrid",
    "build_grid",
    "cache_dir",
    "clearance_at",
    "collides_at",
    "height_at",
]

_FORMAT_VERSION = 1
#: Peak memory of building a grid, in bytes per 3-D cell (measured): scipy's distance transform
#: keeps a feature transform (3 × int32) and float64 distances beside the float32 field.
_PEAK_BYTES_PER_CELL = 50
_NO_OBSTACLE_M = 1.0e6  # metres: clearance stored when a city has no building at all
_MEMORY: dict[str, CityGrid] = {}  # grids shared within a process (read-only arrays)


def cache_dir() -> Path:
    """Root of the on-disk cache: ``$GATETRACE_CACHE`` or ``~/.cache/gatetrace``."""
    root = os.environ.get("GATETRACE_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "gatetrace"


@dataclass(frozen=True)
class CityGrid:
    """The rasterised city.

    Attributes:
        city: the source description.
        res: cell size in m.
        height: ``[nx, ny]`` float32 building height per cell in m (0: street).
        clearance: ``[nx, ny, nz]`` float32 distance to the nearest building in m.
        key: cache key (hash of city and resolution).
    """

    city: City
    res: float
    height: np.ndarray
    clearance: np.ndarray
    key: str
    _labels: list[np.ndarray] = field(default_factory=list, repr=False, compare=False)

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.clearance.shape  # type: ignore[return-value]

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Building height in m under points ``x``, ``y`` (``[M]`` m each; clamped to the grid)."""
        nx, ny = self.height.shape
        i = np.clip(np.floor(np.asarray(x) / self.res).astype(np.int64), 0, nx - 1)
        j = np.clip(np.floor(np.asarray(y) / self.res).astype(np.int64), 0, ny - 1)
        return self.height[i, j].astype(np.float64)

    def collides(self, pos: np.ndarray) -> np.ndarray:
        """``[M]`` bool: inside a building or outside the flight volume, ``pos`` ``[M, 3]`` m (or
        one point ``[3]``; a NaN coordinate is outside the volume)."""
        pos = _points(pos, "collides")
        out = np.empty(pos.shape[0], dtype=np.bool_)
        _collides_many(pos, self.height, self.res, self.city.size_m, self.city.ceiling_m, out)
        return out

    def clearance_many(self, pos: np.ndarray) -> np.ndarray:
        """``[M]`` clearance in m (to buildings and the volume boundary) at ``pos`` ``[M, 3]`` (or
        one point ``[3]``; NaN at a NaN coordinate)."""
        pos = _points(pos, "clearance_many")
        out = np.empty(pos.shape[0])
        _clearance_many(pos, self.clearance, self.res, self.city.size_m, self.city.ceiling_m, out)
        return out

    def free_mask(self, altitude_min: float = 0.0) -> np.ndarray:
        """``[nx, ny, nz]`` bool: cells whose centre is free and at or above ``altitude_min`` m,
        over no building that reaches the ceiling."""
        nz = self.clearance.shape[2]
        zc = (np.arange(nz) + 0.5) * self.res
        free = zc[None, None, :] >= self.height[:, :, None]
        # A building as tall as the ceiling cannot be overflown, but the top layer's centre lies
        # above the ceiling where the ceiling is no whole number of cells: a 62 m tower under
        # the 60.96 m ceiling was free at 62.5 m on a 5 m grid, and a route over it passed.
        free &= (self.height < self.city.ceiling_m)[:, :, None]
        free &= (zc >= altitude_min)[None, None, :]
        return free

    def cell_of(self, p: tuple[float, float, float]) -> tuple[int, int, int]:
        nx, ny, nz = self.clearance.shape
        return (
            min(max(int(p[0] // self.res), 0), nx - 1),
            min(max(int(p[1] // self.res), 0), ny - 1),
            min(max(int(p[2] // self.res), 0), nz - 1),
        )

    def check_route(
        self, start: tuple[float, float, float], target: tuple[float, float, float], label: str
    ) -> None:
        """Raise if ``start`` or ``target`` is blocked or no free route joins them.

        The route test is a 6-connected flood fill over free cells between 1 m above the ground
        and the ceiling. ``label`` names the pair in the error (e.g. "start sw / target ne").
        """
        for name, p in (("start", start), ("target", target)):
            x, y, z = _points(p, f"check_route's {name}", one=True)[0]
            if not (0.0 < x < self.city.size_m and 0.0 < y < self.city.size_m):
                raise GatetraceError(f"the {name} point ({x:.1f}, {y:.1f}) m is outside the square")
            if not (0.0 < z < self.city.ceiling_m):
                raise GatetraceError(
                    f"the {name} altitude {z:.1f} m must lie between the ground and the ceiling "
                    f"({self.city.ceiling_m:.2f} m)"
                )
            if bool(self.collides(np.array([p]))[0]):
                raise GatetraceError(
                    f"the {name} point ({x:.1f}, {y:.1f}, {z:.1f}) m of {label} is inside a "
                    "building"
                )
        if not self._labels:
            self._labels.append(ndimage.label(self.free_mask(altitude_min=1.0))[0])
        labels = self._labels[0]
        a = labels[self.cell_of(start)]
        b = labels[self.cell_of(target)]
        if a == 0 or b == 0 or a != b:
            raise GatetraceError(
                f"no free route below the ceiling joins the start and the target of {label}"
            )


@nb.njit(cache=True, inline="always")
def height_at(height: np.ndarray, res: float, x: float, y: float) -> float:
    """Building height (m) of the cell holding ``(x, y)``, clamped to the grid."""
    nx, ny = height.shape
    i = min(max(int(np.floor(x / res)), 0), nx - 1)
    j = min(max(int(np.floor(y / res)), 0), ny - 1)
    return height[i, j]


def _points(pos: object, what: str, one: bool = False) -> np.ndarray:
    """``pos`` as float64 ``[M, 3]`` (one point ``[3]`` as ``[1, 3]``; ``one``: that alone);
    another shape, or something that is no array of numbers, is one error naming ``what`` (the
    kernels read three columns: a ``[M, 2]`` array read past its rows without a word)."""
    try:
        arr = np.atleast_2d(np.asarray(pos, dtype=np.float64))
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.ndim != 2 or arr.shape[1] != 3 or (one and arr.shape[0] != 1):
        got = f"shape {np.shape(pos)}" if arr is not None else repr(pos)[:60]
        want = "a point (x, y, z) in m" if one else "points [M, 3] (x, y, z in m) or one [3]"
        raise GatetraceError(f"{what} takes {want}, got {got}")
    return arr


@nb.njit(cache=True, inline="always")
def collides_at(
    height: np.ndarray, res: float, size: float, ceiling: float, x: float, y: float, z: float
) -> bool:
    """True if ``(x, y, z)`` is outside the flight volume or inside a building."""
    if not (x > 0.0 and x < size and y > 0.0 and y < size and z > 0.0 and z < ceiling):
        return True
    return z < height_at(height, res, x, y)


@nb.njit(cache=True, inline="always")
def clearance_at(
    clear: np.ndarray, res: float, size: float, ceiling: float, x: float, y: float, z: float
) -> float:
    """Clearance (m): trilinear building distance, min the exact flight-volume boundary distance."""
    nx, ny, nz = clear.shape
    fx = min(max(x / res - 0.5, 0.0), nx - 1.0)
    fy = min(max(y / res - 0.5, 0.0), ny - 1.0)
    fz = min(max(z / res - 0.5, 0.0), nz - 1.0)
    i0 = min(int(fx), nx - 2) if nx > 1 else 0
    j0 = min(int(fy), ny - 2) if ny > 1 else 0
    k0 = min(int(fz), nz - 2) if nz > 1 else 0
    i1 = min(i0 + 1, nx - 1)
    j1 = min(j0 + 1, ny - 1)
    k1 = min(k0 + 1, nz - 1)
    tx = fx - i0
    ty = fy - j0
    tz = fz - k0
    c00 = clear[i0, j0, k0] * (1 - tx) + clear[i1, j0, k0] * tx
    c10 = clear[i0, j1, k0] * (1 - tx) + clear[i1, j1, k0] * tx
    c01 = clear[i0, j0, k1] * (1 - tx) + clear[i1, j0, k1] * tx
    c11 = clear[i0, j1, k1] * (1 - tx) + clear[i1, j1, k1] * tx
    c0 = c00 * (1 - ty) + c10 * ty
    c1 = c01 * (1 - ty) + c11 * ty
    c = c0 * (1 - tz) + c1 * tz
    b = min(x, size - x, y, size - y, z, ceiling - z)
    return max(min(c, b), 0.0)


@nb.njit(cache=True)
def _collides_many(pos, height, res, size, ceiling, out):
    for r in range(pos.shape[0]):
        out[r] = collides_at(height, res, size, ceiling, pos[r, 0], pos[r, 1], pos[r, 2])


@nb.njit(cache=True)
def _clearance_many(pos, clear, res, size, ceiling, out):
    for r in range(pos.shape[0]):
        out[r] = clearance_at(clear, res, size, ceiling, pos[r, 0], pos[r, 1], pos[r, 2])


def _rasterise(city: City, res: float) -> np.ndarray:
    n = math.ceil(city.size_m / res - 1e-9)
    height = np.zeros((n, n), dtype=np.float32)
    for b in city.buildings:
        x0, y0, x1, y1 = b.footprint.bounds
        i0 = max(math.floor(x0 / res), 0)
        j0 = max(math.floor(y0 / res), 0)
        i1 = min(math.ceil(x1 / res), n)
        j1 = min(math.ceil(y1 / res), n)
        if i1 <= i0 or j1 <= j0:
            continue
        if b.is_box:
            block = height[i0:i1, j0:j1]
            np.maximum(block, np.float32(b.height_m), out=block)
            continue
        ii, jj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
        boxes = shapely.box(ii * res, jj * res, (ii + 1) * res, (jj + 1) * res)
        hit = shapely.intersects(b.footprint, boxes) & ~shapely.touches(b.footprint, boxes)
        block = height[i0:i1, j0:j1]
        block[hit] = np.maximum(block[hit], np.float32(b.height_m))
    return height


def _clearance(height: np.ndarray, res: float, ceiling: float) -> np.ndarray:
    nz = max(math.ceil(ceiling / res - 1e-9), 1)
    zc = (np.arange(nz) + 0.5) * res
    occupied = zc[None, None, :] < height[:, :, None]
    if not occupied.any():
        return np.full((*height.shape, nz), _NO_OBSTACLE_M, dtype=np.float32)
    dist = ndimage.distance_transform_edt(~occupied, sampling=res)
    return np.maximum(dist - 0.5 * res, 0.0).astype(np.float32)


def grid_key(city: City, res: float) -> str:
    """Cache key of ``city`` rasterised at ``res``."""
    import hashlib

    return hashlib.sha256(f"v{_FORMAT_VERSION}|{res:.6f}|{city.digest()}".encode()).hexdigest()[:32]


def _grid_shape(city: City, res: float) -> tuple[int, int, int]:
    """``(nx, ny, nz)`` of ``city`` at ``res`` (as :func:`_rasterise` and :func:`_clearance`)."""
    n = math.ceil(city.size_m / res - 1e-9)
    return n, n, max(math.ceil(city.ceiling_m / res - 1e-9), 1)


def _load_cached(path: Path, city: City, res: float, key: str) -> CityGrid | None:
    """The cached grid at ``path``, or None if the entry is unreadable, truncated, corrupt or
    holds arrays of another shape or dtype than the grid of ``city`` at ``res``."""
    nx, ny, nz = _grid_shape(city, res)
    try:
        with np.load(path, allow_pickle=False) as data:
            height = data["height"]
            clearance = data["clearance"]
    except (OSError, ValueError, KeyError, EOFError, TypeError, AttributeError, zipfile.BadZipFile):
        return None
    if (
        not isinstance(height, np.ndarray)
        or not isinstance(clearance, np.ndarray)
        or height.dtype != np.float32
        or clearance.dtype != np.float32
        or height.shape != (nx, ny)
        or clearance.shape != (nx, ny, nz)
    ):
        return None
    return CityGrid(city, res, height, clearance, key)


def _too_big(city: City, res: float, have: int | None = None) -> GatetraceError | None:
    """The error for a grid whose building needs more memory than the machine has (an
    out-of-memory kill without a word otherwise), or None."""
    nx, ny, nz = _grid_shape(city, res)
    need = nx * ny * nz * _PEAK_BYTES_PER_CELL
    have = _physical_memory() if have is None else have
    if have is None or need <= have:
        return None
    # the resolution at which building takes at most half the memory (cells ∝ 1 / res³)
    coarser = math.ceil(res * (2 * need / have) ** (1 / 3) * 20) / 20
    return GatetraceError(
        f"a {res:g} m grid of city {city.name!r} ({nx} × {ny} × {nz} = {nx * ny * nz:,} cells) "
        f"needs about {need / 2**30:.1f} GiB of memory to build, more than this machine's "
        f"{have / 2**30:.1f} GiB; use a coarser resolution (about {coarser:g} m or more)"
    )


def build_grid(city: City, res: float = 2.0, *, use_cache: bool = True) -> CityGrid:
    """Rasterise ``city`` at ``res`` metres, reading or writing the on-disk cache.

    Raises:
        GatetraceError: if ``res`` is outside [0.25, 50] m or coarser than a tenth of the square,
            or building the grid needs more memory than the machine has.
    """
    if not isinstance(city, City):  # (a name was an AttributeError: no attribute 'size_m')
        raise GatetraceError(
            f"build_grid takes a City (builtin_city(name), manhattan_city(), small_city() or "
            f"gatetrace.city.geojson.load_geojson(path)), got {type(city).__name__}"
        )
    real = isinstance(res, numbers.Real) and not isinstance(res, bool)
    if not real or not (0.25 <= res <= 50.0) or res > city.size_m / 10.0:
        raise GatetraceError(
            "grid resolution must be in [0.25, 50] m and at most a tenth of the square, "
            f"got {res} m"
        )
    key = grid_key(city, res)
    if use_cache and key in _MEMORY:
        return _MEMORY[key]
    path = cache_dir() / "city" / f"{key}.npz"
    grid = None
    if use_cache and path.exists():
        grid = _load_cached(path, city, res, key)  # None: missing or damaged, rebuilt below
    if grid is None:
        err = _too_big(city, res)
        if err is not None:
            raise err
        try:
            height = _rasterise(city, res)
            clearance = _clearance(height, res, city.ceiling_m)
        except MemoryError:  # (within the machine's memory, but not free now)
            nx, ny, nz = _grid_shape(city, res)
            need = nx * ny * nz * _PEAK_BYTES_PER_CELL
            raise GatetraceError(
                f"out of memory building the {res:g} m grid of city {city.name!r} "
                f"({nx * ny * nz:,} cells, about {need / 2**30:.1f} GiB); use a coarser "
                "resolution or free memory"
            ) from None
        if use_cache:
            try:
                with atomic_path(path) as tmp, open(tmp, "wb") as f:
                    np.savez(f, height=height, clearance=clearance)
            except (OSError, GatetraceError):
                pass  # an unwritable cache only costs the rebuild next time
        grid = CityGrid(city, res, height, clearance, key)
    grid.height.flags.writeable = False
    grid.clearance.flags.writeable = False
    if use_cache:
        if len(_MEMORY) >= 4:
            _MEMORY.pop(next(iter(_MEMORY)))
        _MEMORY[key] = grid
    return grid
