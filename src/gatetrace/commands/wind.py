"""``gatetrace wind ...``: command group (thin wrappers over :mod:`gatetrace.wind`)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

app = typer.Typer(
    help="Wind: build the field library, show it, train the surrogate.", no_args_is_help=True
)

_CITY = typer.Option("manhattan", help="Built-in city: 'manhattan' (default) or 'small'.")
_SEED = typer.Option(0, help="Seed of the built-in Manhattan-like city.")
_CITY_FILE = typer.Option(
    None, help="A city description JSON (City.to_dict) instead of a built-in."
)


def _city(city: str, seed: int, city_file: Path | None):
    from gatetrace.city import City, builtin_city
    from gatetrace.errors import GatetraceError

    if city_file is not None:
        try:
            data = json.loads(Path(city_file).read_text())
        except (OSError, ValueError) as exc:
            raise GatetraceError(f"cannot read city file {city_file}: {exc}") from None
        return City.from_dict(data)
    return builtin_city(city, seed)


def _solver_cfg(resolution: float, u_top: float, max_flowthroughs: float | None):
    from gatetrace.wind.solver import SolverConfig

    kw = {"resolution": resolution, "u_top": u_top}
    if max_flowthroughs is not None:
        kw["max_flowthroughs"] = max_flowthroughs
    return SolverConfig(**kw)


@app.command()
def build(
    city: str = _CITY,
    seed: int = _SEED,
    city_file: Path = _CITY_FILE,
    directions: int = typer.Option(24, help="Number of global directions (every 360/D degrees)."),
    resolution: float = typer.Option(10.0, help="Lattice spacing in m."),
    u_top: float = typer.Option(0.057, help="Peak inflow speed in lattice units (Mach check)."),
    max_flowthroughs: float = typer.Option(None, help="Step limit in flow-through times."),
    out: Path = typer.Option(None, help="Library file (default: the cache)."),
) -> None:
    """Solve the flow for every direction and write the field library (resumable)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from gatetrace.wind.library import build_library

    c = _city(city, seed, city_file)
    cfg = _solver_cfg(resolution, u_top, max_flowthroughs)
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("step {task.completed:.0f}/{task.total:.0f} residual {task.fields[res]}"),
        TimeElapsedColumn(),
    ) as bar:
        task = bar.add_task(f"{c.name} direction 1/{directions}", total=1, res="-")
        state = {"d": 0}

        def progress(step: int, planned: int, residual: float) -> None:
            bar.update(task, completed=step, total=planned, res=f"{residual:.3g}")

        def on_direction(d: int, angle: float, st: dict) -> None:
            bar.console.print(
                f"direction {d + 1}/{directions} ({angle:g}°): {st['steps']} steps, "
                f"converged={st['converged']}, residual={st['residual']:.3g}, "
                f"{st['wall_s']} s, {st['mlups']} MLUPS"
            )
            state["d"] = d + 1
            bar.update(task, description=f"{c.name} direction {d + 2}/{directions}", completed=0)

        lib = build_library(c, cfg, directions, out, on_direction=on_direction, progress=progress)
    typer.echo(
        f"wrote wind library for {c.name}: {lib.num_directions} directions, dx={lib.dx:.3f} m, "
        f"{lib.meta['total_wall_s']} s of solver time"
    )


@app.command()
def show(
    city: str = _CITY,
    seed: int = _SEED,
    city_file: Path = _CITY_FILE,
    library: Path = typer.Option(None, help="Library file (default: shipped or cached one)."),
    direction: float = typer.Option(
        0.0, help="Global direction, degrees (towards, CCW from east)."
    ),
    altitude: float = typer.Option(30.0, help="Altitude of the slice in m."),
    zone_factor: float = typer.Option(1.2, help="Strong-wind threshold: local / global speed."),
    out: Path = typer.Option(Path("wind.png"), help="PNG to write."),
) -> None:
    """Speed map at an altitude with buildings, streamlines and strong-wind zones."""
    from gatetrace.city import build_grid
    from gatetrace.wind.library import load_library
    from gatetrace.wind.plot import plot_field

    c = _city(city, seed, city_file)
    lib = load_library(c, path=library, build_if_missing=False)
    grid = build_grid(c, 2.0)
    stats = plot_field(lib, direction, altitude, out, grid.height, grid.res, zone_factor)
    typer.echo(
        f"wrote {out}: mean speed {stats['mean_speed']:.2f}, max {stats['max_speed']:.2f} × global, "
        f"strong-wind zones cover {stats['zone_share']:.1%} of the open area"
    )
