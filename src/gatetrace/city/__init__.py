"""The city: buildings, height map, clearance field, towers, Manhattan generator, GeoJSON import."""

from gatetrace.city.grid import CityGrid, build_grid, cache_dir
from gatetrace.city.manhattan import ManhattanConfig, builtin_city, manhattan_city, small_city
from gatetrace.city.model import CEILING_M, CORNERS, COVERAGE_RADIUS_M, SQUARE_M, Building, City

__all__ = [
    "CEILING_M",
    "CORNERS",
    "COVERAGE_RADIUS_M",
    "SQUARE_M",
    "Building",
    "City",
    "CityGrid",
    "ManhattanConfig",
    "build_grid",
    "builtin_city",
    "cache_dir",
    "manhattan_city",
    "small_city",
]
