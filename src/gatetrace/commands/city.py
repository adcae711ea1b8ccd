"""``gatetrace city ...``: command group (thin wrappers over :mod:`gatetrace.city`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(help="Build, check and picture the city.", no_args_is_help=True)

_City = Annotated[str, typer.Option("--city", help="manhattan, small, or a GeoJSON file.")]
_Seed = Annotated[int, typer.Option("--seed", help="Seed of the Manhattan generator.")]
_Res = Annotated[float, typer.Option("--resolution", help="Grid cell size in m.")]
_Unit = Annotated[str, typer.Option("--height-unit", help="Unit of bare GeoJSON heights: m, ft.")]
_Fit = Annotated[str, typer.Option("--fit", help="GeoJSON fit to the square: clip or scale.")]
_Crs = Annotated[
    str | None,
    typer.Option(
        "--crs",
        help="CRS of the GeoJSON coordinates (e.g. EPSG:2263; 'local': metres as they are); "
        "default: the file's crs member, else lon/lat detection.",
    ),
]
_DefH = Annotated[
    float | None,
    typer.Option("--default-height", help="Height (m) of GeoJSON buildings without one."),
]


def _config(
    city: str, seed: int, res: float, unit: str, fit: str, default_height: float | None,
    crs: str | None,
):  # fmt: skip
    from gatetrace.env.config import env_preset

    # the small city is shown with its own preset's corners; any other with the default ones
    return env_preset("small" if city == "small" else "default").replace(
        city=city,
        city_seed=seed,
        resolution_m=res,
        geojson_height_unit=unit,
        geojson_fit=fit,
        geojson_default_height_m=default_height,
        geojson_crs=crs,
    )


@app.command("show")
def show(
    out: Annotated[Path, typer.Option("--out", help="Picture file (png, svg, pdf).")] = Path(
        "city.png"
    ),
    city: _City = "manhattan",
    seed: _Seed = 0,
    resolution: _Res = 2.0,
    height_unit: _Unit = "m",
    fit: _Fit = "clip",
    default_height: _DefH = None,
    crs: _Crs = None,
) -> None:
    """Top view: height map, towers and coverage circles, start and target."""
    from gatetrace.city.plot import check_picture_path, save_city_picture
    from gatetrace.env.core import scene_for

    check_picture_path(out)  # before the city is built
    cfg = _config(city, seed, resolution, height_unit, fit, default_height, crs)
    c, grid, corners = scene_for(cfg)
    order = ("sw", "se", "ne", "nw")
    start = corners[order.index(cfg.start_corner)]
    target = corners[order.index(cfg.target_corner)]
    save_city_picture(grid, out, start, target)
    typer.echo(f"wrote {out} ({c.name}: {len(c.buildings)} buildings, grid {grid.shape})")


@app.command("info")
def info(
    city: _City = "manhattan",
    seed: _Seed = 0,
    resolution: _Res = 2.0,
    height_unit: _Unit = "m",
    fit: _Fit = "clip",
    default_height: _DefH = None,
    crs: _Crs = None,
) -> None:
    """Build (or load from the cache) and validate the city; print a JSON summary."""
    import json

    import numpy as np

    from gatetrace.city.grid import cache_dir
    from gatetrace.env.core import scene_for

    cfg = _config(city, seed, resolution, height_unit, fit, default_height, crs)
    c, grid, _ = scene_for(cfg)
    h = np.array([b.height_m for b in c.buildings])
    summary = {
        "name": c.name,
        "digest": c.digest(),
        "buildings": len(c.buildings),
        "above_ceiling": int((h >= c.ceiling_m).sum()),
        "size_m": c.size_m,
        "ceiling_m": c.ceiling_m,
        "towers": [list(t) for t in c.towers],
        "grid_shape": list(grid.shape),
        "resolution_m": grid.res,
        "cache_file": str(cache_dir() / "city" / f"{grid.key}.npz"),
        "route_check": f"{cfg.start_corner} → {cfg.target_corner}: free",
        "notes": list(c.notes),
    }
    typer.echo(json.dumps(summary, indent=2))
