"""A seeded Manhattan-like city generator and the built-in cities.

Layout (SPEC §2): north–south avenues about 274 m apart and east–west streets about 80 m apart,
street widths 18–30 m, the square's edges are streets too (so every corner is an open
intersection). Each block is split into lots along x (and sometimes into two rows along y); each
lot gets a building whose height class is drawn: towers above the ceiling, mid-rise blocks that
reach close to it, and low blocks that can be overflown. All coordinates are rounded to 1 cm so
the same seed gives the same city on every machine.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import shapely

from gatetrace.city.model import CEILING_M, COVERAGE_RADIUS_M, SQUARE_M, Building, City
from gatetrace.errors import GatetraceError, check_kind

__all__ = ["ManhattanConfig", "builtin_city", "default_towers", "manhattan_city", "small_city"]


@dataclass(frozen=True)
class ManhattanConfig:
    """Parameters of the Manhattan-like generator (all lengths in metres)."""

    seed: int = 0
    """Generator seed: same seed, same city."""
    size_m: float = SQUARE_M
    """Side of the flight square."""
    ceiling_m: float = CEILING_M
    """Flight ceiling."""
    avenue_spacing_m: float = 274.0
    """Target distance between avenue centre lines (north–south)."""
    street_spacing_m: float = 80.0
    """Target distance between street centre lines (east–west)."""
    avenue_width_m: tuple[float, float] = (24.0, 30.0)
    """Range of avenue widths."""
    street_width_m: tuple[float, float] = (18.0, 24.0)
    """Range of street widths."""
    lot_width_m: tuple[float, float] = (22.0, 60.0)
    """Range of lot widths along a block."""
    tall_fraction: float = 0.5
    """Share of lots with a tower above the ceiling."""
    low_fraction: float = 0.25
    """Share of lots with a low block that can be overflown; the rest are mid-rise."""
    tall_height_m: tuple[float, float] = (70.0, 250.0)
    """Tower heights."""
    mid_height_m: tuple[float, float] = (36.0, 58.0)
    """Mid-rise heights (below the ceiling, above the default flight altitude)."""
    low_height_m: tuple[float, float] = (8.0, 24.0)
    """Low-block heights."""
    empty_fraction: float = 0.05
    """Share of lots left open (plazas)."""

    def __post_init__(self) -> None:
        if (
            isinstance(self.seed, bool)
            or not isinstance(self.seed, int | np.integer)
            or self.seed < 0
        ):
            raise GatetraceError(f"manhattan seed must be a whole number ≥ 0, got {self.seed!r}")
        for name in (
            "avenue_width_m",
            "street_width_m",
            "lot_width_m",
            "tall_height_m",
            "mid_height_m",
            "low_height_m",
        ):
            lo, hi = getattr(self, name)
            if not (0.0 < lo <= hi):
                raise GatetraceError(
                    f"manhattan {name} must be a range 0 < low ≤ high, got {(lo, hi)}"
                )
        for name in ("tall_fraction", "low_fraction", "empty_fraction"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise GatetraceError(f"manhattan {name} must be in [0, 1], got {v}")
        if self.tall_fraction + self.low_fraction > 1.0:
            raise GatetraceError("manhattan tall_fraction + low_fraction must be at most 1")
        if (
            self.avenue_spacing_m < 2 * self.avenue_width_m[1]
            or self.street_spacing_m < 2 * self.street_width_m[1]
        ):
            raise GatetraceError("manhattan spacings must be at least twice the widest street")


def _lines(rng: np.random.Generator, size: float, spacing: float, width: tuple[float, float]):
    """Street intervals [(a, b), ...] across [0, size], the two edges included."""
    n_blocks = max(1, round(size / spacing))
    step = size / n_blocks
    out = []
    for k in range(n_blocks + 1):
        w = float(rng.uniform(*width))
        c = k * step
        a, b = c - w / 2, c + w / 2
        if k == 0:
            a, b = 0.0, w
        elif k == n_blocks:
            a, b = size - w, size
        out.append((a, b))
    return out


def default_towers(size_m: float) -> tuple[tuple[float, float], ...]:
    """Two towers that cover the west avenue and the north street but not the middle of the city.

    So the shortest diagonal-ish route from the south-west to the north-east corner runs out of
    coverage and a coverage-minded route along the edges does not: coverage matters on the route.
    """
    return (
        (round(0.10 * size_m, 2), round(0.45 * size_m, 2)),
        (round(0.55 * size_m, 2), round(0.90 * size_m, 2)),
    )


def manhattan_city(config: ManhattanConfig | None = None) -> City:
    """Generate a Manhattan-like city from ``config`` (deterministic in ``config.seed``)."""
    check_kind(
        config, (ManhattanConfig, type(None)), "the Manhattan config", "ManhattanConfig(seed=1)"
    )
    c = config or ManhattanConfig()
    rng = np.random.default_rng(c.seed)
    avenues = _lines(rng, c.size_m, c.avenue_spacing_m, c.avenue_width_m)
    streets = _lines(rng, c.size_m, c.street_spacing_m, c.street_width_m)
    buildings = []
    for (_, xa), (xb, _) in itertools.pairwise(avenues):
        for (_, ya), (yb, _) in itertools.pairwise(streets):
            rows = [(ya, yb)]
            if yb - ya > 40.0 and rng.random() < 0.5:
                ym = float(rng.uniform(ya + 0.4 * (yb - ya), ya + 0.6 * (yb - ya)))
                rows = [(ya, ym), (ym, yb)]
            for y0, y1 in rows:
                x = xa
                while x < xb - 1e-6:
                    w = float(rng.uniform(*c.lot_width_m))
                    if xb - (x + w) < c.lot_width_m[0]:
                        w = xb - x
                    u = rng.random()
                    draw = rng.random()
                    if u >= c.empty_fraction:
                        if draw < c.tall_fraction:
                            h = rng.uniform(*c.tall_height_m)
                        elif draw < c.tall_fraction + c.low_fraction:
                            h = rng.uniform(*c.low_height_m)
                        else:
                            h = rng.uniform(*c.mid_height_m)
                        fp = shapely.box(round(x, 2), round(y0, 2), round(x + w, 2), round(y1, 2))
                        buildings.append(Building(fp, round(float(h), 2)))
                    x += w
    return City(
        buildings=tuple(buildings),
        size_m=c.size_m,
        ceiling_m=c.ceiling_m,
        towers=default_towers(c.size_m),
        coverage_radius_m=COVERAGE_RADIUS_M,
        name=f"manhattan-seed{c.seed}",
    )


def small_city() -> City:
    """An easy 256 m city for fast learning tests: six buildings, none across the diagonal
    above the default flight altitude (the low block on the diagonal can be overflown)."""
    boxes = [
        (60.0, 140.0, 105.0, 190.0, 120.0),  # tower, north-west
        (140.0, 60.0, 190.0, 105.0, 120.0),  # tower, south-east
        (20.0, 90.0, 55.0, 130.0, 80.0),  # tower near the west edge
        (195.0, 140.0, 230.0, 170.0, 45.0),  # mid-rise, east of the diagonal
        (100.0, 100.0, 130.0, 130.0, 15.0),  # low block on the diagonal
        (60.0, 40.0, 90.0, 55.0, 12.0),  # low block
    ]
    return City(
        buildings=tuple(Building(shapely.box(x0, y0, x1, y1), h) for x0, y0, x1, y1, h in boxes),
        size_m=256.0,
        ceiling_m=CEILING_M,
        towers=((40.0, 128.0), (200.0, 230.0)),
        coverage_radius_m=90.0,
        name="small",
    )


def builtin_city(name: str, seed: int = 0) -> City:
    """A built-in city by name: ``manhattan`` (seeded, the default) or ``small``."""
    if name == "manhattan":
        return manhattan_city(ManhattanConfig(seed=seed))
    if name == "small":
        return small_city()
    raise GatetraceError(f"built-in city must be 'manhattan' or 'small', got {name!r}")
