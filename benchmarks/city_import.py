"""The GeoJSON import of a site (``gatetrace.city.geojson.load_geojson``, as ``gatetrace city
show|info --city FILE.geojson`` and the env read it) against two baselines in the same run
(docs/city.md, "Import speed").

For each size N it writes a synthetic site of N buildings (seeded, the same file for the same
``--seed``): a lot grid of ceil(√N) × ceil(√N) lots over 900 m, one rectangular footprint in
each of the first N lots, every other one turned by up to ±30°, each tagged ``building=yes``
with a ``height`` of 6 to 120 m, its coordinates in longitude / latitude at 7 decimals (as an
OpenStreetMap export, projected by the import) or in metres (``--coordinates metres``: taken
as they are). It then times, the least of ``--repeat`` calls each:

- ``json.load`` of the file: reading and parsing it, the part of the import no faster code in
  the package can shorten (baseline);
- the whole import, file → ``City`` (``load_geojson``);
- the height map of that city alone at ``--resolution`` (the rasterisation that every command
  does next, before the clearance field): a second baseline, of the same buildings.

and prints the times, the import's ratio to each baseline, and the city's digest (the city
named after its file, site-N-COORDINATES; the same for the same site and seed with the same
shapely and PROJ: a change that speeds the import up must leave it as it is).

Usage: ``python benchmarks/city_import.py [--sizes 1000,5000] [--coordinates lonlat,metres]
[--repeat 3] [--seed 0] [--resolution 2]`` (milliseconds).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np
import shapely

from _args import count, counts, names, parser_of
from _timing import best

COLUMNS = (
    "buildings", "coordinates", "file MB", "json.load ms", "import ms", "× json.load",
    "height map ms", "× height map", "city digest",
)  # fmt: skip
COORDINATES = ("lonlat", "metres")
SITE_M = 900.0  # (inside the default 914.4 m square: nothing is clipped)
LAT0, LON0 = 40.75, -73.99  # (where the lon/lat site lies: any mid-latitude place would do)
M_PER_DEG_LAT = 111_320.0


def resolution(text: str) -> float:
    """A grid cell size in metres, as ``build_grid`` takes: [0.25, 50]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.25 <= value <= 50.0:
        raise argparse.ArgumentTypeError(f"must be in [0.25, 50] m, got {text}")
    return value


def site(n: int, coordinates: str, seed: int) -> dict:
    """A FeatureCollection of ``n`` buildings (see the module docstring)."""
    rng = np.random.default_rng(seed)
    side = math.ceil(math.sqrt(n))
    lot = SITE_M / side
    m_per_deg_lon = M_PER_DEG_LAT * math.cos(math.radians(LAT0))
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=float) / 2
    features = []
    for k in range(n):
        i, j = divmod(k, side)
        w, d = rng.uniform(0.35, 0.6, 2) * lot  # (turned by ≤ 30°: within 0.82 lot)
        turn = math.radians(rng.uniform(-30.0, 30.0)) if k % 2 else 0.0
        c, s = math.cos(turn), math.sin(turn)
        xy = corners * (w, d) @ np.array([[c, s], [-s, c]]) + ((i + 0.5) * lot, (j + 0.5) * lot)
        if coordinates == "lonlat":
            ring = [[round(LON0 + x / m_per_deg_lon, 7), round(LAT0 + y / M_PER_DEG_LAT, 7)]
                    for x, y in xy]  # fmt: skip
        else:
            ring = [[round(x, 2), round(y, 2)] for x, y in xy]
        features.append({
            "type": "Feature",
            "properties": {"building": "yes", "height": round(float(rng.uniform(6, 120)), 1)},
            "geometry": {"type": "Polygon", "coordinates": [ring]},
        })  # fmt: skip
    return {"type": "FeatureCollection", "features": features}


def main(argv: list[str] | None = None) -> None:
    ap = parser_of(__doc__)
    ap.add_argument("--sizes", type=counts, default="1000,5000", help="buildings per site")
    ap.add_argument("--coordinates", type=names(COORDINATES), default="lonlat,metres")
    ap.add_argument("--repeat", type=count, default=3)
    ap.add_argument("--seed", type=int, default=0, help="seeds the sites' footprints")
    ap.add_argument("--resolution", type=resolution, default=2.0, help="height map cell, m")
    args = ap.parse_args(argv)
    from gatetrace.city.geojson import load_geojson
    from gatetrace.city.grid import _rasterise

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"GeoJSON import of synthetic sites (seed {args.seed}), least of {args.repeat} call(s) "
        f"each; height map at {args.resolution:g} m; {platform.machine()}, {os.cpu_count()} "
        f"CPUs, load average {load:.1f} at start, shapely {shapely.__version__} (GEOS "
        f"{shapely.geos_version_string})"
    )
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            for coordinates in args.coordinates:
                path = Path(tmp, f"site-{n}-{coordinates}.geojson")
                path.write_text(json.dumps(site(n, coordinates, args.seed)), encoding="utf-8")

                def parse(path: Path = path) -> object:
                    with open(path, encoding="utf-8") as f:
                        return json.load(f)

                parse_s, _ = best(parse, args.repeat)
                import_s, city = best(lambda path=path: load_geojson(path), args.repeat)
                if len(city.buildings) != n:  # (the site is made to lose none)
                    sys.exit(f"error: the import gave {len(city.buildings)} buildings, not {n}")
                raster_s, _ = best(lambda c=city: _rasterise(c, args.resolution), args.repeat)
                print(
                    f"| {n:,} | {coordinates} | {os.path.getsize(path) / 1e6:.2f} "
                    f"| {parse_s * 1e3:.3g} | {import_s * 1e3:.4g} | {import_s / parse_s:.3g} "
                    f"| {raster_s * 1e3:.4g} | {import_s / raster_s:.3g} "
                    f"| {city.digest()[:12]} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
