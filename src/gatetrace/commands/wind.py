"""``gatetrace wind ...``: command group (thin wrappers over :mod:`gatetrace.wind`)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Annotated

import typer

from gatetrace.commands._site import (
    CityOpt,
    CrsOpt,
    DefaultHeightOpt,
    FitOpt,
    RepairOpt,
    SeedOpt,
    UnitOpt,
    geojson_options_given,
    site_config,
)
from gatetrace.errors import counted

app = typer.Typer(
    help="Wind: build the field library, show it, train and evaluate the surrogate.",
    no_args_is_help=True,
)

CityFile = Annotated[
    Path | None, typer.Option(help="A city description JSON (City.to_dict) instead of a built-in.")
]
LibraryPath = Annotated[
    Path | None, typer.Option(help="Library file (default: the shipped or cached one).")
]
# build_library's and SolverConfig's defaults, restated so that the CLI imports no numba before
# a command runs (tests/test_wind_solver.py keeps them equal)
DEFAULT_DIRECTIONS = 24
DEFAULT_RESOLUTION = 10.0
DEFAULT_U_TOP = 0.057


def _city(
    city: str, seed: int, city_file: Path | None, unit: str, fit: str,
    default_height: float | None, crs: str | None, repair: bool,
):  # fmt: skip
    """The city the options name: a ``City.to_dict`` JSON file, else a built-in or a GeoJSON
    site read as the env reads it (the same digest, so the same library)."""
    from gatetrace.city import City as CityModel
    from gatetrace.env.core import load_city
    from gatetrace.errors import GatetraceError

    if city_file is not None:
        given = geojson_options_given(unit, fit, default_height, crs, repair)
        if city != "manhattan" or seed != 0 or given:  # each would be ignored, silently
            raise GatetraceError(
                "--city-file names the whole city: --city, --seed and the GeoJSON options "
                "cannot be given with it"
            )
        if not city_file.exists():
            raise GatetraceError(f"city file {city_file} does not exist")
        try:
            data = json.loads(Path(city_file).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
            raise GatetraceError(f"cannot read city file {city_file}: {why}") from None
        if isinstance(data, dict) and data.get("type") in ("FeatureCollection", "Feature"):
            raise GatetraceError(  # (it was "a city description is malformed: KeyError(...)")
                f"city file {city_file} is GeoJSON, not a city description (City.to_dict): "
                "give it with --city"
            )
        try:
            c = CityModel.from_dict(data)
        except GatetraceError as exc:
            raise GatetraceError(f"city file {city_file}: {exc}") from None
        _refuse_unknown_keys(city_file, data, c.to_dict())
        return c
    return load_city(site_config(city, seed, 2.0, unit, fit, default_height, crs, repair))


def _refuse_unknown_keys(city_file: Path, data: dict, read: dict) -> None:
    """Refuse a key of the city file that ``City.from_dict`` does not read (``read``, the city
    as it read it, has every one): ``"tower"`` for ``"towers"`` gave a city without towers,
    ``"coverage_radius"`` one of the default radius, without a word."""
    from gatetrace.errors import GatetraceError

    fields = {"the city": (data, read)}
    if read["buildings"]:
        fields |= {f"building {k}": (b, read["buildings"][0]) for k, b in
                   enumerate(data["buildings"])}  # fmt: skip
    for what, (given, known) in fields.items():
        unknown = sorted(k for k in given if k not in known)
        if unknown:
            raise GatetraceError(
                f"city file {city_file}: {what} has the unknown "
                f"key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} (its keys "
                f"are {', '.join(known)})"
            )


def _say_notes(c) -> None:
    """Say how a GeoJSON site was read (the polygons its building tags skipped or kept, those
    clipped or repaired), as ``note:`` lines, as ``city show`` does."""
    for note in c.notes:
        typer.echo(f"note: {note}")


@app.command()
def build(
    city: CityOpt = "manhattan",
    seed: SeedOpt = 0,
    city_file: CityFile = None,
    height_unit: UnitOpt = "m",
    fit: FitOpt = "clip",
    default_height: DefaultHeightOpt = None,
    crs: CrsOpt = None,
    repair: RepairOpt = False,
    directions: Annotated[int, typer.Option(help="Number of global directions.")] = (
        DEFAULT_DIRECTIONS
    ),
    resolution: Annotated[float, typer.Option(help="Lattice spacing in m.")] = DEFAULT_RESOLUTION,
    u_top: Annotated[float, typer.Option(help="Peak inflow speed, lattice units.")] = (
        DEFAULT_U_TOP
    ),
    max_flowthroughs: Annotated[
        float | None, typer.Option(help="Step limit in flow-through times.")
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="Library file to write (.npz; default: the cache).")
    ] = None,
    partial: Annotated[
        bool, typer.Option(help="Only assemble the finished directions of an unfinished build.")
    ] = False,
    force: Annotated[
        bool,
        typer.Option(
            help="Solve again a library that is already there and finished, or replace an "
            "--out library of another city or other settings."
        ),
    ] = False,
) -> None:
    """Solve the flow for every direction and write the field library (resumable).

    A finished library of the same city and settings already there is left as it is (it cost
    minutes of solving), unless --force; an --out library of another city or of other settings
    is refused, unless --force."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from gatetrace._io import check_writable_file
    from gatetrace._progress import stderr_console
    from gatetrace._stop import resume_note
    from gatetrace.errors import GatetraceError
    from gatetrace.wind.library import (
        assemble_parts,
        build_library,
        default_library_path,
        finished_library,
        library_cache_path,
        library_key,
        remove_leftover_parts,
    )

    if force and partial:  # (--partial solves nothing: the flag would be ignored)
        raise GatetraceError(
            "--force solves the library again and --partial only assembles the finished "
            "directions of an unfinished build: give one or the other"
        )
    if out is not None:
        check_writable_file(out)  # before the solver runs, not after
        _check_suffix("--out", out, ".npz")  # (a trace file named here was replaced)
        _check_replaces_a_library(out)
    c = _city(city, seed, city_file, height_unit, fit, default_height, crs, repair)
    _say_notes(c)  # (before minutes of solving it)
    cfg = _solver_config(resolution, u_top, max_flowthroughs)
    if out is not None and not force:
        _check_replaces_its_own_library(out, c, cfg, directions, partial)
    key = library_key(c.digest(), cfg, directions)
    target = out or library_cache_path(key)
    # the one `wind show` and the env take: without --out, the shipped file where it is of them
    found = out or default_library_path(c, cfg, directions)
    if force and found != target:  # (the shipped file: it is read before the cache)
        raise GatetraceError(
            f"the wind library for {c.name} with these settings ships with the package "
            f"({found}) and is the one `wind show` and the env read, before the cache: --force "
            "without --out would solve it into a cache file nothing reads; give --out FILE to "
            "solve it again into a file of your own"
        )
    # (--partial of a finished library said "no finished wind directions in LIB.parts", the
    # build having removed its parts, or assembled parts a stopped build left over it)
    done = None if force else finished_library(found, key, c)
    if done is not None:  # (it was solved again, 20 minutes and more for the same file)
        typer.echo(
            f"the wind library for {c.name} at {found} is up to date "
            f"({counted(done.num_directions, 'direction')}, dx={done.dx:.3f} m); "
            + (
                "--partial has nothing to assemble"
                if partial
                # (the shipped file: --force alone is refused, below, as it named it)
                else "--force to solve it again"
                if found == target
                else "--force --out FILE to solve it again into a file of your own"
            )
        )
        left = remove_leftover_parts(found, key, directions)
        if left is not None:  # (of a build stopped after it wrote the library)
            typer.echo(f"removed the parts a stopped build left in {left}")
        return
    # (recorded in the library: an error that names its build names its city as given here)
    city_words = _city_words(city, seed, city_file, height_unit, fit, default_height, crs, repair,
                             absolute=True)  # fmt: skip
    if partial:
        lib = assemble_parts(c, cfg, directions, target, say=typer.echo, city_options=city_words)
        typer.echo(f"wrote {target}: {lib.num_directions} of {directions} directions")
        return
    bar = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("step {task.completed:.0f}/{task.total:.0f} residual {task.fields[res]}"),
        TimeElapsedColumn(),
        console=stderr_console(),  # (the bar and the lines per direction: stdout the result)
    )
    task = bar.add_task(f"{c.name}: first direction", total=1, res="-")

    def progress(step: int, planned: int, residual: float) -> None:
        bar.start()  # at the first step, so a setting refused before the solver shows no bar
        # (no estimate yet, in the spin-up and the first window, read "residual inf", as if
        # the run had diverged: it is "-", as before the first step)
        res = f"{residual:.3g}" if math.isfinite(residual) else "-"
        bar.update(task, completed=step, total=planned, res=res)

    solved = 0  # directions finished so far: they run even-first (0°, 30°, …, then 15°, …), so
    # the index of the one just finished ("direction 23/24" at half-time) is no count of them

    def on_direction(d: int, angle: float, st: dict) -> None:
        nonlocal solved
        solved += 1
        # (as on the bar: a run that averaged fewer than two windows has no estimate, and its
        # line read "residual=inf", as if it had diverged)
        res = st["residual"]
        res = f"{res:.3g}" if math.isfinite(res) else "-"
        bar.console.print(
            f"{solved}/{directions} directions: {angle:g}° (direction {d + 1}), "
            f"{st['steps']} steps, converged={st['converged']}, residual={res}, "
            f"{st['wall_s']} s, {st['mlups']} MLUPS",
            soft_wrap=True,  # (a log got the line broken at 80 columns)
        )
        if solved < directions:
            bar.update(task, description=f"{c.name}: next direction", completed=0)
        else:  # (full: its last frame, which a log keeps, read "… solved  step 0/1925")
            total = next(t.total for t in bar.tasks if t.id == task)
            bar.update(task, description=f"{c.name}: all directions solved", completed=total)

    # the library there before the build (a --force rebuild's): a finished library of these
    # settings at the target after a stop is the build's own only if it is another file
    before = _file_identity(target)

    def kept() -> str | None:  # (said after the CLI's "interrupted:" or "terminated:")
        parts = target.with_name(target.name + ".parts")
        if not any(parts.glob(f"*_{key}.npz")):  # (stopped before it saved anything)
            return None
        # (stopped removing its parts; a --force rebuild stopped midway was said to have
        # written the library, the old one, whose parts the next run would remove)
        if _file_identity(target) != before and finished_library(target, key, c) is not None:
            return (
                f"the library is written to {target}; the parts the build left in {parts} are "
                "removed by the next run of the same command"
            )
        state = "" if solved else ", the first one's state saved"
        # (--partial is refused with --force, and without it the old library is up to date)
        more = ", or with --partial to assemble the solved ones" if solved and not force else ""
        return (
            f"the build's parts ({solved} of {directions} directions solved{state}) are kept in "
            f"{parts}; run the same command again to resume it{more}"
        )

    try:
        with resume_note(kept):
            lib = build_library(
                c, cfg, directions, out, on_direction=on_direction, progress=progress,
                say=bar.console.print, city_options=city_words,
            )  # fmt: skip
    finally:
        if bar.live.is_started:
            bar.stop()
    # (said only in the lines per direction, which a long build has scrolled away)
    loose = [s for s in lib.meta.get("directions", []) if not s.get("converged", True)]
    if loose:
        angles = ", ".join(f"{s['angle_deg']:g}°" for s in loose)
        typer.echo(
            f"note: {len(loose)} of the {lib.num_directions} directions did not converge "
            f"within the step limit ({angles}): the standard error of their mean fields did "
            f"not fall below the tolerance of {cfg.tol:.0%}; a larger --max-flowthroughs "
            "solves them longer",
            err=True,
        )
    typer.echo(
        f"wrote wind library for {c.name}: {counted(lib.num_directions, 'direction')}, "
        f"dx={lib.dx:.3f} m, "
        f"{lib.meta['total_wall_s']} s of solver time, to {target}"
    )


def _file_identity(path: Path) -> tuple[int, int, int] | None:
    """The file at ``path`` as one of another (its inode, size and change time), or None where
    there is none: an atomic write replaces it by another."""
    try:
        st = path.stat()
    except OSError:
        return None
    return (st.st_ino, st.st_size, st.st_mtime_ns)


def _check_replaces_a_library(out: Path) -> None:
    """Refuse an existing ``--out`` file that is not a wind field library (demonstrations, a
    cut-short download): the build replaced it without a word."""
    from gatetrace.errors import GatetraceError
    from gatetrace.wind.library import read_library_meta

    if not out.is_file():
        return
    try:
        meta = read_library_meta(out)
    except GatetraceError:
        meta = None
    if not isinstance(meta, dict) or "key" not in meta or "city_digest" not in meta:
        raise GatetraceError(
            f"{out} exists and is not a wind field library, which the build would replace; "
            "remove it or name another file with --out"
        )


def _check_replaces_its_own_library(out: Path, c, cfg, directions: int, partial: bool) -> None:
    """Refuse an existing ``--out`` library that the build (or ``--partial`` assembly) would
    replace and lose by it (:func:`~gatetrace.wind.library.what_a_build_would_lose`: one of
    another city or of other settings); a rebuild of the same city and settings, or the full
    build over its own partial assembly, goes on. ``--force`` replaces it on purpose."""
    from gatetrace.errors import GatetraceError
    from gatetrace.wind.library import read_library_meta, what_a_build_would_lose

    if not out.is_file():
        return
    why = what_a_build_would_lose(read_library_meta(out), c, cfg, directions)
    if why is not None:
        how = "remove it or name another file with --out" + (
            "" if partial else ", or give --force to replace it"
        )
        raise GatetraceError(
            f"{out} is a wind field library that this {'assembly' if partial else 'build'} "
            f"of city {c.name!r} would replace: {why}; {how}"
        )


def _check_replaces_a_surrogate(out: Path) -> None:
    """Refuse an existing ``--out`` file that is not a wind surrogate (a training checkpoint, a
    policy's weights, any other file): the training replaced it without a word. A surrogate of
    an earlier version is one to replace, so only the file's kind is read, not its network."""
    from gatetrace.errors import GatetraceError
    from gatetrace.wind.surrogate import load_tensors

    if not out.is_file():
        return
    try:
        blob = load_tensors(out)
    except Exception:  # (what it is does not matter: it is not a surrogate)
        blob = None
    if not (isinstance(blob, dict) and {"info", "state", "solid"} <= set(blob)):
        raise GatetraceError(
            f"{out} exists and is not a wind surrogate, which the training would replace; "
            "remove it or name another file with --out"
        )


def _solver_config(resolution: float, u_top: float, max_flowthroughs: float | None):
    """The solver settings that ``wind build``'s options name (and its cache key holds)."""
    from gatetrace.wind.solver import SolverConfig

    kw: dict[str, float] = {"resolution": resolution, "u_top": u_top}
    if max_flowthroughs is not None:
        kw["max_flowthroughs"] = max_flowthroughs
    return SolverConfig(**kw)


def _build_command(
    city: str, seed: int, city_file: Path | None, unit: str, fit: str,
    default_height: float | None, crs: str | None, repair: bool,
    directions: int = DEFAULT_DIRECTIONS, resolution: float = DEFAULT_RESOLUTION,
    u_top: float = DEFAULT_U_TOP, max_flowthroughs: float | None = None,
) -> str:  # fmt: skip
    """The ``gatetrace wind build`` command line that caches the library these options name
    (the options other than their defaults), for the error that says none is there."""
    import shlex

    from gatetrace.wind.library import option_number

    words = ["gatetrace", "wind", "build"]
    words += _city_words(city, seed, city_file, unit, fit, default_height, crs, repair)
    for flag, value, default in (
        ("--directions", directions, DEFAULT_DIRECTIONS),
        ("--resolution", resolution, DEFAULT_RESOLUTION),
        ("--u-top", u_top, DEFAULT_U_TOP),
        ("--max-flowthroughs", max_flowthroughs, None),
    ):
        if value != default:
            words += [flag, option_number(value)]
    return shlex.join(words)


def _city_words(
    city: str, seed: int, city_file: Path | None, unit: str, fit: str,
    default_height: float | None, crs: str | None, repair: bool, absolute: bool = False,
) -> list[str]:  # fmt: skip
    """The options that name the city (those other than their defaults); ``absolute``: a file
    by its absolute path, as a build records them in its library (they then name it from any
    folder)."""
    from gatetrace.wind.library import option_number

    where = (lambda p: str(Path(p).expanduser().resolve())) if absolute else str
    if city_file is not None:
        return ["--city-file", where(city_file)]
    builtin = city in ("manhattan", "small")
    words = ["--city", city if builtin else where(city)]
    words += ["--seed", str(seed)] if seed != 0 else []
    for flag, value, default in (
        ("--height-unit", unit, "m"), ("--fit", fit, "clip"),
        ("--default-height", default_height, None), ("--crs", crs, None),
    ):  # fmt: skip
        if value != default:
            words += [flag, value if isinstance(value, str) else option_number(value)]
    return words + (["--repair"] if repair else [])


@app.command()
def show(
    city: CityOpt = "manhattan",
    seed: SeedOpt = 0,
    city_file: CityFile = None,
    height_unit: UnitOpt = "m",
    fit: FitOpt = "clip",
    default_height: DefaultHeightOpt = None,
    crs: CrsOpt = None,
    repair: RepairOpt = False,
    library: LibraryPath = None,
    directions: Annotated[
        int | None,
        typer.Option(help="Directions of the cached library, as built (default 24)."),
    ] = None,
    resolution: Annotated[
        float | None, typer.Option(help="Its lattice spacing in m, as built (default 10).")
    ] = None,
    u_top: Annotated[
        float | None, typer.Option(help="Its peak inflow speed, as built (default 0.057).")
    ] = None,
    max_flowthroughs: Annotated[
        float | None, typer.Option(help="Its step limit in flow-through times, as built.")
    ] = None,
    direction: Annotated[
        float,
        typer.Option(
            help="Global wind direction in degrees: where it blows towards, counter-clockwise "
            "from east (0 towards east, 90 towards north)."
        ),
    ] = 0.0,
    altitude: Annotated[float, typer.Option(help="Altitude of the slice in m.")] = 30.0,
    zone_factor: Annotated[float, typer.Option(help="Strong wind: local / global speed.")] = 1.2,
    out: Annotated[
        Path, typer.Option(help="Picture to write (png, pdf, svg, …: by its suffix).")
    ] = Path("wind.png"),
) -> None:
    """Speed map at an altitude with buildings, streamlines and strong-wind zones.

    Without --library: the library `gatetrace wind build` caches for the city with the same
    --directions, --resolution, --u-top and --max-flowthroughs (the shipped one where it is of
    them)."""
    from gatetrace.city import build_grid
    from gatetrace.city.plot import check_picture_path
    from gatetrace.errors import GatetraceError
    from gatetrace.wind.field import ZONE_FACTOR_RANGE
    from gatetrace.wind.library import direction_angles
    from gatetrace.wind.plot import plot_field

    check_picture_path(out)  # before the work
    settings = {"--directions": directions, "--resolution": resolution, "--u-top": u_top,
                "--max-flowthroughs": max_flowthroughs}  # fmt: skip
    given = [name for name, value in settings.items() if value is not None]
    if library is not None and given:  # they would be ignored: the file is the library
        raise GatetraceError(
            f"{', '.join(given)} name the cached library that `gatetrace wind build` wrote; "
            "--library names the file itself: give one or the other"
        )
    directions = DEFAULT_DIRECTIONS if directions is None else directions
    resolution = DEFAULT_RESOLUTION if resolution is None else resolution
    u_top = DEFAULT_U_TOP if u_top is None else u_top
    cfg = _solver_config(resolution, u_top, max_flowthroughs)
    cfg.validate()
    direction_angles(directions)  # (one error for a count out of range)
    if not math.isfinite(direction) or not math.isfinite(altitude):
        raise GatetraceError(f"direction and altitude must be finite, got {direction}, {altitude}")
    lo, hi = ZONE_FACTOR_RANGE
    if not lo <= zone_factor <= hi:
        raise GatetraceError(f"zone factor must be in [{lo:g}, {hi:g}], got {zone_factor}")
    c = _city(city, seed, city_file, height_unit, fit, default_height, crs, repair)
    _say_notes(c)
    command = _build_command(city, seed, city_file, height_unit, fit, default_height, crs,
                             repair, directions, resolution, u_top, max_flowthroughs)  # fmt: skip
    lib = _load(c, cfg, directions, library, command,
                _build_command(city, seed, city_file, height_unit, fit, default_height, crs,
                               repair).replace(" build", " show", 1))  # fmt: skip
    grid = build_grid(c, 2.0)
    stats = plot_field(lib, direction, altitude, out, grid.height, grid.res, zone_factor)
    typer.echo(
        f"wrote {out}: mean speed {stats['mean_speed']:.2f}, max {stats['max_speed']:.2f} × "
        f"global; {_zone_words(stats, altitude)}"
    )


def _zone_words(stats: dict[str, float], altitude: float) -> str:
    """What ``wind show`` says of the zones it drew: their share of the open nodes of the node
    layer they are on (the field wind's at ``altitude``), and why strong nodes there are in
    none (it read "cover 0.0%" where the map showed wind above the factor: the layer below
    had none, or the strong nodes were too few to make a zone, or above the flight layer)."""
    from gatetrace.wind.zones import MIN_ZONE_NODES

    share, strong, level = stats["zone_share"], stats["strong_share"], stats["zone_level_m"]
    if math.isnan(share):  # (it read "cover nan%")
        return (
            f"no strong-wind zone share at {level:.1f} m: the node layer nearest {altitude:g} m "
            "is inside buildings everywhere"
        )
    words = (
        f"strong-wind zones cover {_share(share)} of the open area at {level:.1f} m (the node "
        f"layer nearest {altitude:g} m, whose zones the field wind reports there)"
    )
    top = stats["zone_top_m"]
    if strong > share and not level <= top:  # (a NaN top: no layer holds zones)
        words += f"; {_share(strong)} of it is strong wind, but above the flight layer" + (
            "" if math.isnan(top) else f" (zones end at {top:.1f} m)"
        )
    elif strong > share:
        words += (
            f"; {_share(strong - share)} more is strong wind in components of fewer than "
            f"{MIN_ZONE_NODES} nodes, which are no zones"
        )
    return words


def _share(value: float) -> str:
    """A share as a percentage, one decimal, but one significant digit below 0.05 % (a zone
    of three nodes among the built-in city's 8 281 of a layer read "0.0%")."""
    return f"{value:.1%}" if value == 0 or value >= 0.0005 else f"{value * 100:.1g}%"


def _load(city, cfg, directions: int, library: Path | None, command: str, show: str = ""):
    """The library ``--library`` names, else the cached one of these settings; where that is
    missing but an unfinished build of it left a partial library (``wind build --partial``) or
    finished directions, the error names them (it said to run ``wind build`` first, as if
    nothing were there). ``show`` is the command line that would take the partial file."""
    import shlex

    from gatetrace.errors import GatetraceError
    from gatetrace.wind.library import (
        FieldLibrary,
        being_built,
        default_library_path,
        library_key,
        load_library,
    )
    from gatetrace.wind.solver import SolverConfig

    try:
        return load_library(city, cfg, directions, path=library, build_if_missing=False,
                            build_command=command)  # fmt: skip
    except GatetraceError:
        if library is not None:
            raise
        cfg = cfg or SolverConfig()
        target = default_library_path(city, cfg, directions)
        try:
            part = FieldLibrary.load(target) if target.is_file() else None
        except GatetraceError:  # a damaged entry: built again, as the error says
            part = None
        n = None if part is None else part.num_directions
        use = f"`{show} --library {shlex.quote(str(target))}`" if show else "--library"
        if (
            n is not None
            and n < directions
            and part.meta.get("key") == library_key(city.digest(), cfg, n)
        ):
            raise GatetraceError(
                f"the wind field library of city {city.name!r} with these settings is unfinished: "
                f"{target} holds {n} of its {directions} directions (assembled by `wind build "
                f"--partial`); pass that file with {use} to use it, or run `{command}` to "
                "finish the build"
            ) from None
        parts = target.with_name(target.name + ".parts")
        key = library_key(city.digest(), cfg, directions)
        if being_built(target):  # (it said the build had stopped, and to rerun it)
            done = len(list(parts.glob(f"dir*_{key}.npz")))
            raise GatetraceError(
                f"the wind field library of city {city.name!r} with these settings is being "
                f"built by another process now ({done} of its {directions} directions "
                f"finished, in {parts}): wait for it to end, or stop it and run `{command} "
                f"--partial` to assemble the finished ones into {target}"
            ) from None
        if parts.is_dir() and any(parts.glob(f"dir*_{key}.npz")):
            raise GatetraceError(
                f"the wind field library of city {city.name!r} with these settings is unfinished: "
                f"a build stopped midway, leaving its finished directions in {parts}; run "
                f"`{command}` to finish it, or `{command} --partial` to assemble them into "
                f"{target} and pass that file with {use}"
            ) from None
        raise


def _site_library(
    city: str, seed: int, city_file: Path | None, unit: str, fit: str,
    default_height: float | None, crs: str | None, repair: bool, library: Path | None,
):  # fmt: skip
    """The field library of the surrogate commands: the file ``--library`` names, else the
    cached one of the city the options name (its notes said first) with the default solver
    settings; where none is there, the error names the ``wind build`` that makes it."""
    c = _city(city, seed, city_file, unit, fit, default_height, crs, repair)
    _say_notes(c)
    command = _build_command(city, seed, city_file, unit, fit, default_height, crs, repair)
    return _load(c, None, DEFAULT_DIRECTIONS, library, command)


def _check_distinct(outputs: dict[str, Path | None], inputs: dict[str, Path | None]) -> None:
    """Refuse an output file that is an input or another output (it would be overwritten: a
    solver library by the model, the model by the report)."""
    from gatetrace.errors import GatetraceError

    seen: dict[Path, str] = {}
    for name, path in {**inputs, **outputs}.items():
        if path is None:
            continue
        where = Path(path).expanduser().resolve()
        if where in seen and (name in outputs or seen[where] in outputs):
            raise GatetraceError(
                f"{seen[where]} and {name} name the same file {path}; the one written would "
                "replace the other"
            )
        seen.setdefault(where, name)


def _check_suffix(option: str, path: Path, suffix: str) -> None:
    """Refuse an output file whose name does not end in ``suffix``: the command writes that kind
    of file whatever its name (a library over a trace file, JSON under a .txt name)."""
    from gatetrace.errors import GatetraceError

    if path.suffix.lower() != suffix:
        raise GatetraceError(f"{option} must name a {suffix} file, got {path.name}")


def _check_report(path: Path | None) -> None:
    """Refuse, before the work, a ``--report`` file that cannot be written, is not named .json,
    or exists and is not an earlier surrogate report (a run's summary.json, an evaluation),
    which the command replaced without a word."""
    from gatetrace._io import check_writable_file, existing_json
    from gatetrace.errors import GatetraceError

    if path is None:
        return
    check_writable_file(path)
    _check_suffix("--report", path, ".json")
    exists, data = existing_json(path)
    if exists and not (
        isinstance(data, dict) and {"held_out", "solver_s_one_direction"} <= set(data)
    ):
        raise GatetraceError(
            f"{path} exists and is not an earlier surrogate report, which --report would "
            "replace; remove it or name another file"
        )


def _seconds(value: float | None) -> str:
    """A time in seconds, with two significant digits below 10 s (a small library's solver
    time per direction, 0.17 s, read "0 s")."""
    if value is None:
        return "an unknown time"
    return f"{value:.0f} s" if value >= 9.5 else f"{value:.2g} s"


@app.command("train-surrogate")
def train_surrogate(
    city: CityOpt = "manhattan",
    seed: SeedOpt = 0,
    city_file: CityFile = None,
    height_unit: UnitOpt = "m",
    fit: FitOpt = "clip",
    default_height: DefaultHeightOpt = None,
    crs: CrsOpt = None,
    repair: RepairOpt = False,
    library: LibraryPath = None,
    out: Annotated[Path, typer.Option(help="Model file to write (.pt).")] = Path(
        "wind_surrogate.pt"
    ),
    steps: Annotated[
        int | None,
        typer.Option(help="Optimiser steps of the training (default 1800; or --epochs)."),
    ] = None,
    epochs: Annotated[
        int | None, typer.Option(help="Passes over the training set, instead of --steps.")
    ] = None,
    width: Annotated[int, typer.Option(help="Channels of the first stage.")] = 16,
    depth: Annotated[int, typer.Option(help="Down-sampling stages of the U-Net.")] = 4,
    norm: Annotated[bool, typer.Option(help="Group normalisation after every convolution.")] = True,
    precision: Annotated[
        str, typer.Option(help="Training arithmetic: float32 or bfloat16 (autocast).")
    ] = "float32",
    baseline: Annotated[
        bool, typer.Option(help="Predict the departure from the mean along-wind profile.")
    ] = True,
    canonical: Annotated[
        bool,
        typer.Option(
            help="Turn each sample by the square's rotation/mirror that brings its direction "
            "into 0–45° (and the prediction back)."
        ),
    ] = True,
    holdout_every: Annotated[int, typer.Option(help="Hold out every k-th direction.")] = 4,
    threads: Annotated[int, typer.Option(help="Torch CPU threads.")] = 1,
    device: Annotated[
        str, typer.Option(help="Where to train: cpu, cuda, cuda:N or auto (CUDA if present).")
    ] = "cpu",
    more_library: Annotated[
        list[Path] | None,
        typer.Option(
            help="A library of another city on the same lattice, all of whose directions join "
            "the training data (repeatable)."
        ),
    ] = None,
    report: Annotated[
        Path | None, typer.Option(help="Also write the report to this JSON file (.json).")
    ] = None,
) -> None:
    """Train the convolutional autoencoder on the solver's fields; report held-out errors.

    Resumable: the training state is saved to OUT.partial every minute, and the same command
    continues from it. A second training of the same OUT while one runs is refused (it holds a
    lock on OUT.lock)."""
    from gatetrace import _device, _io
    from gatetrace._device import resolve_device
    from gatetrace._stop import resume_note
    from gatetrace.wind.library import FieldLibrary
    from gatetrace.wind.surrogate import SurrogateConfig
    from gatetrace.wind.surrogate import train_surrogate as train

    more_in = {f"--more-library {p}": p for p in more_library or ()}
    _check_distinct({"--out": out, "--report": report}, {"--library": library, **more_in})
    _io.check_writable_file(out)  # before the training, not after it
    _check_suffix("--out", out, ".pt")
    _check_replaces_a_surrogate(out)
    _check_report(report)
    cfg = SurrogateConfig(
        steps=steps,
        epochs=epochs,
        width=width,
        depth=depth,
        holdout_every=holdout_every,
        precision=precision,
        baseline=baseline,
        threads=threads,
        norm=norm,
        canonical=canonical,
        device=device,
    )
    cfg.validate()  # before the library is read, and the device is there
    if resolve_device("surrogate", cfg.device).type == "cpu" and cfg.precision == "bfloat16":
        if not _device.cpu_has_bfloat16():  # (train refuses it; here it is a benchmark's case)
            typer.echo(
                "note: this CPU has no bfloat16 matrix instructions (AVX-512 BF16, AMX), so "
                "bfloat16 products are emulated, several times slower than float32 "
                "(benchmarks/surrogate_precision.py; docs/wind.md)",
                err=True,
            )
    # (read before the cached library is looked for: one not there was refused only after a
    # missing library had been said to need a build, whose end then met the refusal)
    more = [FieldLibrary.load(p) for p in more_library or ()]
    lib = _site_library(city, seed, city_file, height_unit, fit, default_height, crs, repair,
                        library)  # fmt: skip
    t0 = time.perf_counter()

    def log(epoch: int, loss: float) -> None:
        if epoch % 25 == 0:
            typer.echo(f"epoch {epoch + 1}: loss {loss:.3g} ({time.perf_counter() - t0:.0f} s)")

    def kept() -> str | None:  # (said after the CLI's "interrupted:" or "terminated:")
        partial = Path(f"{out}.partial")
        if not partial.is_file():  # (stopped before its first checkpoint: nothing to resume)
            return None
        epoch = _partial_epoch(partial)
        after = f" after epoch {epoch}" if epoch is not None else ""
        return (
            f"the training's state{after} (saved once a minute) is kept in {partial}; run the "
            "same command again to resume from it"
        )

    with resume_note(kept):
        rep = train(lib, cfg, out, log=log, say=typer.echo, more=more)
    typer.echo(f"trained {counted(rep['steps'], 'step')}: final loss {rep['final_loss']:.3g} "
               f"({rep['train_s']:.0f} s of training)")  # fmt: skip
    _echo_errors(rep)
    if rep["held_out"]:
        typer.echo(
            f"mean rel. RMSE: surrogate {rep['mean_surrogate_rel_rmse']:.1%}, blending "
            f"{rep['mean_blend_rel_rmse']:.1%}; inference "
            f"{rep['inference_s_one_direction'] * 1e3:.0f} ms per direction vs solver "
            f"{_seconds(rep['solver_s_one_direction'])}; wrote {out}"
        )
    else:
        typer.echo(f"no direction held out, so no held-out error; wrote {out}")
    if report is not None:
        _io.atomic_write_json(report, rep)


def _partial_epoch(partial: Path) -> int | None:
    """The epochs an unfinished surrogate training's ``OUT.partial`` has done, or None where it
    does not read (the resume's own error says why)."""
    from gatetrace.wind.surrogate import load_tensors

    try:
        epoch = load_tensors(partial)["epoch"]
    except Exception:
        return None
    return epoch if type(epoch) is int else None


def _echo_errors(rep: dict) -> None:
    """One line per evaluated direction: the surrogate's error, and blending's where known."""
    label = "new-city" if rep.get("new_city") else "held-out"
    for h in rep["held_out"]:
        blend = h["blend_rel_rmse"]
        typer.echo(
            f"{label} {h['angle_deg']:g}°: surrogate rel. RMSE {h['surrogate_rel_rmse']:.1%}"
            + ("" if blend is None else f", blending of neighbours {blend:.1%}")
        )


@app.command("evaluate-surrogate")
def evaluate_surrogate_cmd(
    model: Annotated[Path, typer.Option(help="A surrogate from `wind train-surrogate`.")],
    city: CityOpt = "manhattan",
    seed: SeedOpt = 0,
    city_file: CityFile = None,
    height_unit: UnitOpt = "m",
    fit: FitOpt = "clip",
    default_height: DefaultHeightOpt = None,
    crs: CrsOpt = None,
    repair: RepairOpt = False,
    library: LibraryPath = None,
    report: Annotated[
        Path | None, typer.Option(help="Also write the report to this JSON file (.json).")
    ] = None,
) -> None:
    """The surrogate's error against the solver's library (held-out directions, or a new city).

    On its own city, the directions it was not trained on; on another city of the same lattice,
    every direction (a new site)."""
    from gatetrace import _io
    from gatetrace.wind.surrogate import evaluate_surrogate, load_model

    _check_distinct({"--report": report}, {"--model": model, "--library": library})
    _check_report(report)
    # the model read before the cached library is looked for: a --model not there (or no
    # surrogate) was refused only after a missing library had been said to need a build (many
    # minutes), whose end then met the refusal; a --library file not there is said first
    if library is None:
        load_model(model)
    lib = _site_library(city, seed, city_file, height_unit, fit, default_height, crs, repair,
                        library)  # fmt: skip
    rep = evaluate_surrogate(model, lib)
    _echo_errors(rep)
    where = "a new city, none of whose fields it saw" if rep["new_city"] else "its own city"
    blend, prof = rep["mean_blend_rel_rmse"], rep.get("mean_profile_rel_rmse")
    typer.echo(
        f"mean rel. RMSE on {where}: surrogate {rep['mean_surrogate_rel_rmse']:.1%}"
        + ("" if blend is None else f", blending {blend:.1%}")
        + ("" if prof is None else f", its along-wind profile alone {prof:.1%}")
        + f" ({counted(len(rep['held_out']), 'direction')})"
    )
    if report is not None:
        _io.atomic_write_json(report, rep)
