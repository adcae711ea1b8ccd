"""The field library: one mean and one fluctuation-RMS field per global wind direction.

A library is a single compressed ``.npz`` file:

* ``mean``: ``[D, 3, n, n, nz]`` float16, mean velocity / reference speed (x east, y north, z up);
* ``rms``: ``[D, n, n, nz]`` float16, RMS of the velocity fluctuation / reference speed;
* ``solid``: ``[n, n, nz]`` uint8, building or ground cells of the lattice;
* ``angles_deg``: ``[D]`` float64, directions the wind blows towards (CCW from east), evenly
  spaced over 360°;
* ``meta``: a JSON string: format version, city name and digest, spacing ``dx`` (m), solver
  settings, package version, per-direction run statistics.

Node ``(i, j, k)`` lies at ``x = (i + 0.5) dx``, ``y = (j + 0.5) dx``, ``z = (k − 0.5) dx``;
``k = 0`` is the solid ground layer below the wall at ``z = 0``. The reference speed is the
inflow speed at ``z_ref`` (the flight ceiling by default), so ``global speed × field`` is the
local wind for any global speed.

Building is resumable: each finished direction is saved at once (atomically) in a parts folder
beside the target, the running direction checkpoints its state periodically and when Ctrl-C or
SIGTERM stops it (at the end of the lattice step the signal came in), and a rerun of the same
command picks up where the last one stopped. The final file is assembled when every
direction is done. Parts and state checkpoints record the package version that solved them: one
of another version (whose solver may differ) is solved again, so a library never mixes the
fields of two versions' solvers. The library key itself holds no package version: a finished
library records its version in its metadata and serves later versions (the shipped one too).

A build holds an exclusive lock (``flock``) on its parts folder from its start to its end, so
two builds of the same target never solve and write over each other: a second ``gatetrace wind
build`` of it is refused, naming the target; a build that a run starts for a missing cached
library (:func:`load_library`, ``wait=True``) waits for the first and then uses the library it
wrote, or resumes its parts where it stopped without finishing. The system releases the lock
when its holder ends, however it ends (Ctrl-C, kill -9, a crash), so no stale lock is left.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import numbers
import sys
import zipfile
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from gatetrace import __version__, _io
from gatetrace.errors import GatetraceError, counted
from gatetrace.wind.solver import SolverConfig, build_lattice, solve_direction

__all__ = [
    "FORMAT_VERSION",
    "FieldLibrary",
    "build_library",
    "default_library_path",
    "direction_angles",
    "finished_library",
    "library_cache_path",
    "library_key",
    "load_library",
    "option_number",
    "read_library_meta",
    "remove_leftover_parts",
    "shipped_library_path",
    "solved_directions",
    "what_a_build_would_lose",
]

FORMAT_VERSION = 1
HEIGHTMAP_RES_M = 2.0  # metres: the city height map the lattice samples
_DEFAULT_CEILING_M = 60.96  # metres (200 ft): the flight ceiling of a library that records none


@dataclass
class FieldLibrary:
    """A loaded field library (arrays as float32 in memory). See the module docstring."""

    mean: np.ndarray
    rms: np.ndarray
    solid: np.ndarray
    angles_deg: np.ndarray
    meta: dict[str, Any]

    @property
    def dx(self) -> float:
        """Node spacing in m."""
        return float(self.meta["dx"])

    @property
    def num_directions(self) -> int:
        return int(self.angles_deg.shape[0])

    @property
    def ceiling_m(self) -> float:
        """The flight ceiling in m of the library's city (zones end there)."""
        return float(self.meta.get("ceiling_m", _DEFAULT_CEILING_M))

    def z_levels(self) -> np.ndarray:
        """Heights of the node layers in m, ``[nz]``."""
        return (np.arange(self.mean.shape[-1]) - 0.5) * self.dx

    def xy_nodes(self) -> np.ndarray:
        """Horizontal node coordinates in m, ``[n]`` (the same along x and y)."""
        return (np.arange(self.mean.shape[2]) + 0.5) * self.dx

    def save(self, path: str | Path) -> None:
        """Write the library atomically as a compressed npz (float16 fields)."""
        with _io.atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez_compressed(
                fh,
                mean=self.mean.astype(np.float16),
                rms=self.rms.astype(np.float16),
                solid=self.solid.astype(np.uint8),
                angles_deg=self.angles_deg.astype(np.float64),
                meta=np.array(json.dumps(self.meta, sort_keys=True)),
            )

    @classmethod
    def load(cls, path: str | Path) -> FieldLibrary:
        """Read a library file; raise :class:`GatetraceError` if it is not one."""
        if isinstance(path, str) and not path.strip():  # (Path("") is the working folder)
            raise GatetraceError(
                f"wind field library path is empty ({path!r}); give the library file"
            )
        if Path(path).is_dir():  # (both read "not a readable wind field library ([Errno …])")
            raise GatetraceError(f"wind field library {path} is a folder, not a file")
        if not Path(path).exists():
            raise GatetraceError(f"wind field library {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                lib = cls(
                    mean=z["mean"].astype(np.float32),
                    rms=z["rms"].astype(np.float32),
                    solid=z["solid"].astype(np.uint8),
                    angles_deg=z["angles_deg"].astype(np.float64),
                    meta=meta,
                )
        except _UNREADABLE as exc:
            raise _unreadable(path, exc) from None
        if not isinstance(meta, dict):
            raise GatetraceError(f"{path} is not a wind field library (its meta is no object)")
        # (both said "rebuild it with `gatetrace wind build`", which builds the built-in city's
        # library into the cache, or finds the shipped one up to date: not this file)
        if meta.get("format_version") != FORMAT_VERSION:
            raise GatetraceError(
                f"{path} has wind library format {meta.get('format_version')}, "
                f"this version reads {FORMAT_VERSION}; rebuild it with {_rebuild_of(lib, path)}"
            )
        problem = _inconsistency(lib)
        if problem is not None:
            raise GatetraceError(
                f"{path} is not a usable wind field library: {problem}; rebuild it with "
                f"{_rebuild_of(lib, path)}"
            )
        return lib


def _rebuild_of(lib: FieldLibrary, path: str | Path) -> str:
    """The ``wind build`` that solves the library at ``path`` again, of the city, settings and
    direction count that ``lib`` records (24 directions where its own count is no count)."""
    d = lib.angles_deg.shape[0] if lib.angles_deg.ndim == 1 else 0
    return _rebuild_command(lib.meta, d if 1 <= d <= 360 else 24, out=path)


def _inconsistency(lib: FieldLibrary) -> str | None:
    """What makes a library's arrays disagree with each other or with its metadata (the
    runtime lookup reads them by the shapes and the spacing alone), or None."""
    d = lib.angles_deg.shape[0] if lib.angles_deg.ndim == 1 else -1
    if lib.mean.ndim != 5 or lib.mean.shape[1] != 3 or lib.mean.shape[2] != lib.mean.shape[3]:
        return f"mean has shape {lib.mean.shape}, not [D, 3, n, n, nz]"
    _, _, n, _, nz = lib.mean.shape
    if d < 1 or lib.mean.shape[0] != d:
        return f"{lib.mean.shape[0]} mean fields for {lib.angles_deg.shape} directions"
    if n < 2 or nz < 2:
        return f"a lattice of {n} × {n} × {nz} nodes is too small to interpolate"
    # (the lookup reads direction j at j × 360° / D: it was refused by the field wind only,
    # in words that named no file)
    if not np.allclose(lib.angles_deg, np.arange(d) * (360.0 / d), atol=1e-6):
        return f"its directions {lib.angles_deg.tolist()} are not evenly spaced from 0°"
    if lib.rms.shape != (d, n, n, nz) or lib.solid.shape != (n, n, nz):
        return f"rms {lib.rms.shape} or solid {lib.solid.shape} do not fit mean {lib.mean.shape}"
    dx, size = lib.meta.get("dx"), lib.meta.get("city_size_m")
    numbers = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (dx, size))
    if not numbers or not (math.isfinite(dx) and math.isfinite(size) and dx > 0 and size > 0):
        return f"its spacing dx {dx!r} or city_size_m {size!r} is not a positive number"
    if not math.isclose(n * dx, size, rel_tol=1e-6):
        return f"{n} nodes of {dx:g} m do not span its {size:g} m square"
    # (the field wind's zones and max_speed read it, and so does wind show: a string or null was
    # float()'s traceback there, a NaN or negative one a library without any zone)
    ceiling = lib.meta.get("ceiling_m", _DEFAULT_CEILING_M)
    if not (
        isinstance(ceiling, int | float)
        and not isinstance(ceiling, bool)
        and math.isfinite(ceiling)
        and ceiling > 0
    ):
        return f"its flight ceiling ceiling_m {ceiling!r} is not a positive number of metres"
    try:
        solver = SolverConfig(**lib.meta.get("solver", None))
    except TypeError:
        return f"its solver settings {lib.meta.get('solver')!r} are not this version's"
    try:  # (the field wind reads its inflow profile: a z_ref of 0 gave infinite gusts)
        solver.validate()
    except GatetraceError as exc:
        return f"its solver settings are refused ({exc})"
    if not (np.isfinite(lib.mean).all() and np.isfinite(lib.rms).all()):
        return "its fields hold NaN or infinite values"
    return None


def _builtin_words(name: Any, digest: Any) -> list[str] | None:
    """The ``--city``/``--seed`` options of the built-in city of ``name`` and ``digest``, or None
    where they are of no built-in city (a GeoJSON site, a city file, a city of a built-in's name
    but other buildings)."""
    import re

    from gatetrace.city.manhattan import builtin_city

    seeded = re.fullmatch(r"manhattan-seed(\d+)", name) if isinstance(name, str) else None
    try:
        if name == "small":
            words, city = ["--city", "small"], builtin_city("small")
        elif seeded is not None:
            seed = int(seeded[1])
            words = ["--city", "manhattan"] + (["--seed", str(seed)] if seed else [])
            city = builtin_city("manhattan", seed=seed)
        else:
            return None
    except (GatetraceError, ValueError, OverflowError):  # (a seed the generator refuses)
        return None
    return words if city.digest() == digest else None


def option_number(value: float) -> str:
    """A number as an option takes it back exactly, without a trailing ``.0`` (8, not 8.0)."""
    text = repr(float(value))
    return text[:-2] if text.endswith(".0") else text


def _rebuild_command(meta: dict[str, Any], directions: int, out: str | Path | None = None) -> str:
    """The ``gatetrace wind build`` command line that builds a library of ``directions`` of the
    city and solver settings of the library whose metadata is ``meta``: the error for a library
    of too few directions said ``gatetrace wind build --directions 24``, which builds the
    built-in city's library at 10 m, whatever the library's city and resolution. A city that is
    no built-in one is named by the options ``wind build`` recorded for it (``city_options``),
    else, where it recorded none (a library an env built), by ``--city-file CITY.json``, said as
    a city's ``City.to_dict`` JSON (or a GeoJSON site, ``--city``), with its name.
    With ``out``, the command solves it into that file again (``--out OUT --force``)."""
    import shlex

    words = ["gatetrace", "wind", "build"]
    city = _builtin_words(meta.get("city_name"), meta.get("city_digest"))
    recorded = meta.get("city_options")  # (the options of `wind build` that named its city)
    if (
        city is None
        and isinstance(recorded, list)
        and recorded
        and all(isinstance(w, str) for w in recorded)
    ):
        city = list(recorded)
    words += city or ["--city-file", "CITY.json"]
    words += ["--directions", str(directions)]
    solver, default = meta.get("solver"), SolverConfig()
    solver = solver if isinstance(solver, dict) else {}
    for flag, name in (("--resolution", "resolution"), ("--u-top", "u_top"),
                       ("--max-flowthroughs", "max_flowthroughs")):  # fmt: skip
        value = solver.get(name, getattr(default, name))
        if value != getattr(default, name) and isinstance(value, int | float):
            words += [flag, option_number(value)]
    words += [] if out is None else ["--out", str(out), "--force"]
    command = f"`{shlex.join(words)}`"
    if city is None:
        command += (
            f", CITY.json being city {meta.get('city_name')!r} as City.to_dict writes it (or "
            "--city SITE.geojson with the GeoJSON options it was read with, for a site)"
        )
    others = sorted(
        name for name, value in default.to_dict().items()
        if name not in ("resolution", "u_top", "max_flowthroughs") and name in solver
        and solver[name] != value
    )  # fmt: skip
    if others:
        command += (
            f"; its other solver settings, {', '.join(others)}, are no options of the command "
            "(build_library takes them)"
        )
    return command


def direction_angles(num_directions: int) -> np.ndarray:
    """The ``num_directions`` directions of a library (degrees, the wind blowing towards, CCW
    from east), evenly spaced over 360° from 0°; a count that is not a whole number in
    [1, 360] is one :class:`GatetraceError`."""
    # (2.5 gave 3 directions 144° apart, named as 2.5, and "24" was a TypeError)
    whole = isinstance(num_directions, numbers.Integral) and not isinstance(num_directions, bool)
    if not (whole and 1 <= num_directions <= 360):
        raise GatetraceError(
            f"number of wind directions must be a whole number in [1, 360], got {num_directions!r}"
        )
    return np.arange(num_directions) * (360.0 / num_directions)


def library_key(city_digest: str, cfg: SolverConfig, num_directions: int) -> str:
    """Cache key: a hash of the city, the solver settings and the directions."""
    # a NumPy count (np.int64(24), of an arange or an array of counts) is the key of the count
    # it holds: json.dumps of it was a TypeError out of build_library and load_library
    if isinstance(num_directions, numbers.Integral) and not isinstance(num_directions, bool):
        num_directions = int(num_directions)
    blob = json.dumps(
        {"city": city_digest, "cfg": cfg.to_dict(), "D": num_directions, "v": FORMAT_VERSION},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def shipped_library_path(city_name: str) -> Path:
    """Where the package ships the library of a built-in city (may not exist)."""
    return Path(str(resources.files("gatetrace") / "data" / f"wind_{city_name}.npz"))


def library_cache_path(key: str) -> Path:
    """Cache location of a library with key ``key``."""
    from gatetrace.city import cache_dir

    return cache_dir() / "wind" / f"{key}.npz"


def default_library_path(city: Any, cfg: SolverConfig, num_directions: int) -> Path:
    """The shipped file if it matches ``city`` and the settings, else the cache path."""
    key = library_key(city.digest(), cfg, num_directions)
    shipped = shipped_library_path(city.name)
    if shipped.exists():
        try:
            meta = read_library_meta(shipped)
            if meta.get("key") == key:
                return shipped
        except GatetraceError:
            pass
    return library_cache_path(key)


def read_library_meta(path: Path | str) -> dict[str, Any]:
    """The metadata of the library file at ``path`` (its ``meta`` JSON: key, city digest,
    solver settings, …) without its fields; a file that does not read as a library is one
    :class:`GatetraceError` naming it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["meta"]))
    except _UNREADABLE as exc:
        raise _unreadable(path, exc) from None


def what_a_build_would_lose(
    meta: dict[str, Any], city: Any, cfg: SolverConfig, num_directions: int
) -> str | None:
    """Why a build of ``city`` with ``cfg`` and ``num_directions`` must not replace the library
    whose metadata is ``meta`` (a library of another city, or of another form of the city, or
    of other solver settings, or of directions the build does not solve), or None where it
    loses nothing by it: a library of the same city and settings, with these directions or
    every k-th of them (a ``--partial`` assembly of the same build)."""
    digest = city.digest()
    held = meta.get("city_name")
    if meta.get("city_digest") != digest:
        if held == city.name:
            return (
                f"it holds the library of another form of city {held!r} (another digest: "
                f"other buildings) than the city {city.name!r} being built"
            )
        return f"it holds the library of city {held!r}, not of {city.name!r}, the city being built"
    divisors = [n for n in range(1, num_directions + 1) if num_directions % n == 0]
    if any(meta.get("key") == library_key(digest, cfg, n) for n in divisors):
        return None
    solver = meta.get("solver")
    if not isinstance(solver, dict):
        return f"it holds a library of city {held!r} that records no solver settings"
    differ = [
        f"{name} {solver[name]!r} there, {value!r} here"
        if name in solver
        else f"{name} not recorded there (a setting of a later version), {value!r} here"
        for name, value in cfg.to_dict().items()
        if solver.get(name) != value
    ]
    if differ:
        return (
            f"it holds the library of city {held!r}, as this build, but solved with other "
            f"settings: {', '.join(differ)}"
        )
    stats = meta.get("directions")
    if isinstance(stats, list) and len(stats) not in divisors:
        return (
            f"it holds the library of city {held!r}, as this build, with the same solver "
            f"settings but {len(stats)} directions, not all of which are among the "
            f"{num_directions} of this build"
        )
    return (
        f"it holds a library of city {held!r} of other settings (key {meta.get('key')!r}, not "
        f"{library_key(digest, cfg, num_directions)!r})"
    )


_UNREADABLE = (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)
"""What reading a damaged or foreign file raises (zlib.error: damaged compressed data)."""


def _unreadable(path: Path | str, exc: BaseException) -> GatetraceError:
    """The one error for a file that does not read as a library; a PyTorch file (a surrogate
    model, given where a library goes) is named as one, with where it goes instead (it read
    "not a readable wind field library (meta is not a file in the archive)")."""
    if _is_torch_file(path):
        return GatetraceError(
            f"{path} is a PyTorch file (a surrogate model?), not a wind field library: a "
            "surrogate is the env's wind='surrogate' with wind_options={'model': PATH}"
        )
    return GatetraceError(f"{path} is not a readable wind field library ({_io.npz_reason(exc)})")


def _is_torch_file(path: Path | str) -> bool:
    """Whether ``path`` is a zip archive as ``torch.save`` writes one (a ``data.pkl`` in it)."""
    try:
        with zipfile.ZipFile(path) as z:
            return any(n == "data.pkl" or n.endswith("/data.pkl") for n in z.namelist())
    except (OSError, zipfile.BadZipFile, ValueError):
        return False


def _heightmap(city: Any) -> tuple[np.ndarray, float]:
    from gatetrace.city import build_grid

    grid = build_grid(city, HEIGHTMAP_RES_M)
    return np.asarray(grid.height, dtype=np.float64), grid.res


def build_library(
    city: Any,
    cfg: SolverConfig | None = None,
    num_directions: int = 24,
    out: str | Path | None = None,
    *,
    heightmap: tuple[np.ndarray, float] | None = None,
    on_direction: Callable[[int, float, dict[str, Any]], None] | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    max_steps: int | None = None,
    keep_parts: bool = False,
    say: Callable[[str], None] | None = None,
    wait: bool = False,
    city_options: Sequence[str] | None = None,
) -> FieldLibrary:
    """Solve the flow for ``num_directions`` evenly spaced directions and save the library.

    Args:
        city: a :class:`gatetrace.city.City` (its digest and name go into the metadata).
        cfg: solver settings (default :class:`SolverConfig`).
        num_directions: D, directions every 360/D degrees.
        out: target file (default: the cache path of this city and settings).
        heightmap: optional ``(height [n, n] m, resolution m)`` instead of rasterising ``city``.
        on_direction: called after each direction as ``on_direction(d, angle_deg, stats)``.
        progress: passed to :func:`~gatetrace.wind.solver.solve_direction`.
        max_steps: step limit per direction (tests).
        keep_parts: keep the per-direction part files after assembling.
        say: called with a line for each part or state checkpoint of another package version
            that is solved again, and with the line that says it waits (below).
        wait: what to do while another process builds the same target (holds its lock):
            without it, refuse with a :class:`GatetraceError` naming the target (an explicit
            ``gatetrace wind build``); with it, wait for that process to end, saying so once
            (through ``say``, else on stderr), and then return the library of this city and
            these settings that it wrote, or resume its parts if it stopped first. With
            ``wait``, such a library already at the target is returned as it is (a build that
            finished just before this one took the lock is not solved again).
        city_options: the ``gatetrace wind build`` options that name ``city`` (``wind build``
            passes its own, files as absolute paths), recorded in the metadata so that an error
            that names the command to build the library again names its city as built.

    Returns:
        The library (also written to ``out``).
    """
    cfg = cfg or SolverConfig()
    angles = direction_angles(num_directions)
    key = library_key(city.digest(), cfg, num_directions)
    target = Path(out) if out is not None else library_cache_path(key)
    _io.check_writable_file(target)  # (a folder there was refused by the save, after the solver)
    parts = target.with_name(target.name + ".parts")
    with _building(target, wait=wait, say=say):
        if wait:
            lib = finished_library(target, key, city)
            if lib is not None:
                return lib
        lib = _build(city, cfg, angles, key, target, parts, heightmap, on_direction, progress,
                     max_steps, say, city_options)  # fmt: skip
        if not keep_parts:
            _remove_parts(parts, key, num_directions)
    return lib


def _build(city, cfg, angles, key, target, parts, heightmap, on_direction, progress, max_steps,
           say, city_options=None) -> FieldLibrary:  # fmt: skip
    """The build of :func:`build_library`, in its lock: solve the directions not finished in
    ``parts``, then assemble and save the library to ``target``."""
    num_directions = len(angles)
    hm, res = heightmap if heightmap is not None else _heightmap(city)
    lat = build_lattice(hm, res, cfg, ceiling=city.ceiling_m, size=city.size_m)
    # Every other direction first: if a build is cut short, the even half is a library at
    # twice the spacing (see ``assemble_parts``).
    order = list(range(0, num_directions, 2)) + list(range(1, num_directions, 2))
    done: dict[int, tuple[np.ndarray, np.ndarray, dict[str, Any]]] = {}
    for d in order:
        ang = angles[d]
        part = parts / f"dir{d:03d}_{key}.npz"
        finished = _read_part(part)
        if _of_another_version(finished):
            if say is not None:
                say(_stale_line(d, num_directions, ang, finished[3]) + "; solving it again")
            finished = None
        if finished is not None:
            done[d] = finished[:3]
        else:
            res_d = solve_direction(
                lat,
                float(ang),
                checkpoint=parts / f"state{d:03d}_{key}.npz",
                progress=progress,
                max_steps=max_steps,
                say=say,
            )
            st = {
                "angle_deg": float(ang),
                "steps": res_d.steps,
                "converged": res_d.converged,
                "residual": res_d.residual,
                "windows": res_d.windows,
                "wall_s": round(res_d.wall_s, 2),
                "mlups": round(res_d.mlups, 2),
            }
            with _io.atomic_path(part) as tmp, open(tmp, "wb") as fh:
                np.savez(
                    fh,
                    mean=res_d.mean,
                    rms=res_d.rms,
                    stats=np.array(json.dumps(st)),
                    package_version=np.array(__version__),
                )
            done[d] = (res_d.mean, res_d.rms, st)
        if on_direction is not None:
            on_direction(d, float(ang), done[d][2])
    lib = _assemble(city, cfg, lat, angles, done, key, res, city_options)
    lib.save(target)
    return lib


def finished_library(target: Path, key: str, city: Any) -> FieldLibrary | None:
    """The library at ``target`` if it is a finished one of ``key`` and of ``city`` (the one a
    build of them wrote), else None (none there, a damaged file, a partial assembly or a
    library of other settings or of an earlier form of the city)."""
    if not target.is_file():
        return None
    try:
        lib = FieldLibrary.load(target)
    except GatetraceError:
        return None
    if lib.meta.get("key") != key or lib.meta.get("city_digest") != city.digest():
        return None
    return lib


def _busy(target: Path, parts: Path, assemble: bool = False) -> GatetraceError:
    """The error for a build (or, ``assemble``, a ``--partial`` assembly) of ``target`` while
    another process builds it."""
    then = (
        "wait for it to end (it writes the whole library), or stop it and rerun this command "
        "to assemble the directions it finished"
        if assemble
        else "wait for it to end, or stop it and rerun this command, which resumes the "
        "directions it finished"
    )
    return GatetraceError(
        f"the wind field library {target} is being built by another process now (a gatetrace "
        f"wind build, or a train, run or demo building the library it needs; its parts are in "
        f"{parts}): {then}"
    )


@contextlib.contextmanager
def _building(
    target: Path,
    *,
    wait: bool,
    say: Callable[[str], None] | None = None,
    create: bool = True,
) -> Iterator[None]:
    """Hold the exclusive ``flock`` of a build of ``target`` (on its parts folder, made here
    unless ``create`` is off, where a missing folder is locked by nobody) until the block ends.
    The parts folder, if empty then (a build stopped before it saved anything, a failed one,
    the library of a build waited for taken: nothing to resume), goes at the end, and so do
    the folders made for it that are empty, all while the lock is held.

    Held by another process: refused (:func:`_busy`) unless ``wait``, else waited for, with one
    line (``say``, else stderr). The holder removes the folder when it ends with nothing left
    in it: a lock then taken on the removed folder locks nothing, so it is taken again on the
    folder at the path. The system releases a lock when its process ends, however it ends;
    where it offers none (Windows, a file system without locks) nothing is locked. The lock
    itself is :func:`gatetrace._io.exclusive_lock`.
    """
    parts = target.with_name(target.name + ".parts")
    said = False

    def busy(_fd: int) -> None:
        nonlocal said
        if not wait:
            raise _busy(target, parts, assemble=not create)
        if not said:
            (say or _stderr)(
                f"waiting for another process that is building the wind field library "
                f"{target} (its parts are in {parts}): this one uses it once it is "
                "written, or resumes the build if that process stops first"
            )
            said = True

    def cannot(exc: OSError) -> GatetraceError:  # (a folder made and not opened, or not made)
        if isinstance(exc, FileExistsError) and parts.exists() and not parts.is_dir():
            return GatetraceError(f"cannot build {target}: {parts}, its parts folder, is a file")
        what = "open" if parts.is_dir() or not create else "write"
        return GatetraceError(f"cannot {what} {parts} ({exc.strerror or exc})")

    with _io.exclusive_lock(
        parts, folder=True, busy=busy, create=create, remove=True, cannot=cannot
    ):
        yield


def being_built(target: str | Path) -> bool:
    """Whether another process is building ``target`` now (holds its build's lock); reads
    only (the lock taken, if free, is let go at once)."""
    target = Path(target)
    return _io.is_locked(target.with_name(target.name + ".parts"))


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def remove_leftover_parts(target: str | Path, key: str, num_directions: int) -> Path | None:
    """Remove the part and state files of ``key`` that a build stopped after it wrote the
    finished library at ``target`` left (Ctrl-C while it removed them, a kill: the library is
    whole, so they resume nothing; a later build found it up to date and left them for good).
    Not while a build of ``target`` runs (its end removes them). Returns the parts folder they
    were removed from, or None where there were none."""
    target = Path(target)
    parts = target.with_name(target.name + ".parts")
    if not any(parts.glob(f"*_{key}.npz")):
        return None
    try:
        with _building(target, wait=False, create=False):
            _remove_parts(parts, key, num_directions)
    except GatetraceError:  # (another build of it runs now, or the folder does not open)
        return None
    return parts


def _remove_parts(parts: Path, key: str, num_directions: int) -> None:
    """Remove a finished build's own part and state files (and their temporaries left by a
    killed build), and the folder once it is empty: the parts of other settings (a resolution
    or direction set built beside it into the same file) stay, so that their build can
    resume."""
    for d in range(num_directions):
        for name in (f"dir{d:03d}_{key}.npz", f"state{d:03d}_{key}.npz"):
            (parts / name).unlink(missing_ok=True)
            # and what a build killed while writing one left (an atomic write's temporary),
            # however new, but never one a live writer holds (a build of the same settings
            # beside this one)
            _io.sweep_stale_temporaries(parts, name, older_than_s=0.0)
    try:
        parts.rmdir()
    except OSError:  # not empty: another build's parts (or a file of the user's)
        pass


def _read_part(
    path: Path,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any], str | None] | None:
    """A finished direction's ``(mean, rms, stats, package version)`` (the version None for a
    part of a version that recorded none), or None when its part file is missing or does not
    read (damaged outside the build, whose writes are atomic: it is solved again)."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            version = str(z["package_version"]) if "package_version" in z.files else None
            return (z["mean"].astype(np.float32), z["rms"].astype(np.float32),
                    json.loads(str(z["stats"])), version)  # fmt: skip
    except _UNREADABLE:
        return None


def _of_another_version(part: tuple[Any, ...] | None) -> bool:
    """Whether a part :func:`_read_part` read was solved by another package version (or one
    that recorded none): a build solves it again, an assembly leaves it out."""
    return part is not None and part[3] != __version__


def solved_directions(target: str | Path, key: str, num_directions: int) -> list[int]:
    """The directions (indices) of a build of ``target`` with ``key`` whose parts the next
    build keeps: those that read (:func:`_read_part`) and were solved by this package version;
    one of another version, or a damaged one, is solved again (:func:`build_library`), so it is
    not counted as solved."""
    target = Path(target)
    parts = target.with_name(target.name + ".parts")
    kept = []
    for d in range(num_directions):
        part = _read_part(parts / f"dir{d:03d}_{key}.npz")
        if part is not None and not _of_another_version(part):
            kept.append(d)
    return kept


def _stale_line(d: int, num_directions: int, angle: float, version: str | None) -> str:
    """The line that says a finished direction's part is of another package version."""
    return (
        f"direction {d + 1}/{num_directions} ({angle:g}°): its part was solved by "
        f"{_version_words(version)}, this is gatetrace {__version__}"
    )


def _version_words(version: str | None) -> str:
    if version is None:
        return "a gatetrace version that recorded no version"
    return f"gatetrace {version}"


def _as_stored(field: np.ndarray) -> np.ndarray:
    """``field`` rounded as :meth:`FieldLibrary.save` stores it, float32 as loaded."""
    return field.astype(np.float16).astype(np.float32)


def _assemble(city, cfg, lat, angles, done, key, res, city_options=None) -> FieldLibrary:
    idx = sorted(done)
    stats = [done[d][2] for d in idx]
    meta = {
        "format_version": FORMAT_VERSION,
        "key": key,
        "city_name": city.name,
        "city_digest": city.digest(),
        "city_size_m": city.size_m,
        "ceiling_m": city.ceiling_m,
        "dx": lat.city_size / lat.city_cells,
        "lattice_shape": list(lat.shape),
        "solver": cfg.to_dict(),
        "u_ref_lattice": lat.u_ref,
        "package_version": __version__,
        "directions": stats,
        "total_wall_s": round(sum(s["wall_s"] for s in stats), 1),
        "heightmap_res_m": res,
        **{k: v for k, v in lat.extra.items() if isinstance(v, float | int)},
    }
    if city_options is not None:
        meta["city_options"] = [str(w) for w in city_options]
    # the fields as save() stores them (float16) and load() reads them back: the library a
    # build returns flew other winds than the same library loaded later, so the first env of
    # a fresh cache did not repeat its own seeded rollouts
    return FieldLibrary(
        mean=_as_stored(np.stack([done[d][0] for d in idx])),
        rms=_as_stored(np.stack([done[d][1] for d in idx])),
        solid=lat.solid[lat.city_slice()].copy(),
        angles_deg=np.asarray([angles[d] for d in idx], dtype=np.float64),
        meta=meta,
    )


def assemble_parts(
    city: Any,
    cfg: SolverConfig,
    num_directions: int,
    out: str | Path,
    *,
    heightmap: tuple[np.ndarray, float] | None = None,
    say: Callable[[str], None] | None = None,
    city_options: Sequence[str] | None = None,
) -> FieldLibrary:
    """Assemble a library from the finished parts of an unfinished build of ``out``.

    Takes the finest evenly spaced subset of the D directions whose parts all exist (every
    direction, else every second, third, ...), so that a build cut short still gives a valid
    library at a coarser direction spacing. Parts of another package version count as
    unfinished (``say`` is called with a line for each). The parts are kept (the build can
    resume). Refused while a build of ``out`` runs: that build writes the whole library at its
    end, which this would overwrite with fewer directions if it ended first.
    """
    angles = direction_angles(num_directions)
    key = library_key(city.digest(), cfg, num_directions)
    target = Path(out)
    with _building(target, wait=False, create=False):  # (a build's end would be overwritten)
        return _assemble_parts(city, cfg, angles, key, target, heightmap, say, city_options)


def _assemble_parts(
    city, cfg, angles, key, target, heightmap, say, city_options=None
) -> FieldLibrary:
    num_directions = len(angles)
    parts = target.with_name(target.name + ".parts")
    have = {d: _read_part(parts / f"dir{d:03d}_{key}.npz") for d in range(num_directions)}
    for d, part in have.items():  # another package version's count as unfinished, as in a build
        if _of_another_version(part):
            if say is not None:
                say(_stale_line(d, num_directions, angles[d], part[3]) + "; left out")
            have[d] = None
    for stride in range(1, num_directions + 1):
        if num_directions % stride == 0 and all(
            have[d] is not None for d in range(0, num_directions, stride)
        ):
            break
    else:
        if not parts.is_dir():  # (it named a folder that is not there)
            raise GatetraceError(
                f"--partial found no parts folder {parts}: no `gatetrace wind build` of these "
                f"options into {target} was stopped part-way (--partial assembles the "
                "directions such a build finished)"
            )
        finished = [d for d, part in have.items() if part is not None]
        if finished:  # (0° damaged or of another version: it said "no finished directions")
            which = ", ".join(f"{angles[d]:g}°" for d in finished)
            raise GatetraceError(
                f"{parts} holds {counted(len(finished), 'finished direction')} of this build "
                f"({which}) "
                "but not 0°, with which every evenly spaced set that --partial assembles "
                "starts; run the same command without --partial to finish the build"
            )
        # (a build stopped in its first direction: the state it saved is resumed by the build)
        state = any(parts.glob(f"state*_{key}.npz"))
        other = sum(1 for p in parts.glob("dir*_*.npz") if not p.name.endswith(f"_{key}.npz"))
        raise GatetraceError(
            f"no finished wind directions in {parts}; run the same command without --partial "
            + ("to resume the first one from the state saved there" if state else "to solve them")
            + (
                f" ({other:,} finished there {'is' if other == 1 else 'are'} of a build of other "
                "settings or directions, which --partial with that build's options assembles)"
                if other
                else ""
            )
        )
    done = {d: have[d][:3] for d in range(0, num_directions, stride)}
    hm, res = heightmap if heightmap is not None else _heightmap(city)
    lat = build_lattice(hm, res, cfg, ceiling=city.ceiling_m, size=city.size_m)
    sub_key = library_key(city.digest(), cfg, num_directions // stride)
    lib = _assemble(city, cfg, lat, angles, done, sub_key, res, city_options)
    lib.save(target)
    return lib


def load_library(
    city: Any,
    cfg: SolverConfig | None = None,
    num_directions: int = 24,
    path: str | Path | None = None,
    *,
    build_if_missing: bool = True,
    progress: Callable[[int, int, float], None] | None = None,
    build_command: str = "gatetrace wind build",
    say: Callable[[str], None] | None = None,
) -> FieldLibrary:
    """The library for ``city``: the shipped one, else the cache, else built (and cached).

    A library whose city digest differs from ``city`` is rebuilt (the city changed).
    ``build_command`` is the command that the error for a missing library, or for a named one
    of another city, names (a command line and the field wind pass the one that builds this
    city's library with these settings: ``gatetrace wind build`` alone built the built-in
    city's). A missing library
    that another process is building now is waited for and then used (``say``, else stderr,
    gets a line saying so; see :func:`build_library`'s ``wait``).

    Raises:
        GatetraceError: if the library is missing and ``build_if_missing`` is off, or if an
            explicit ``path`` holds a library of another city.
    """
    cfg = cfg or SolverConfig()
    if path is not None:
        lib = FieldLibrary.load(path)
        if "city_digest" not in lib.meta:  # (it said "built for an earlier form of" the city)
            raise GatetraceError(
                f"wind library {path} records no city (no city_digest in its metadata), so "
                f"it cannot be matched to city {city.name!r}; build one with `{build_command}`"
            )
        if lib.meta.get("city_digest") != city.digest():
            built_for = lib.meta.get("city_name")
            if built_for == city.name:  # the same name, other buildings
                # (it said "an earlier form" of the city, also of a GeoJSON site read with
                # another --fit or --height-unit than the build's, where rebuilding is not
                # the only way out)
                raise GatetraceError(
                    f"wind library {path} was built for another form of city {built_for!r} "
                    "(another digest: its buildings differ, as after an edit of the city or "
                    "when it is read with other import options, a GeoJSON site's fit, height "
                    "unit, CRS, default height or repair, than the build's); use it with the "
                    f"city as it was built, or build one for the city as it is with "
                    f"`{build_command}`"
                )
            raise GatetraceError(  # (it named the library's city only, not the one used)
                f"wind library {path} was built for city {built_for!r}, not for "
                f"{city.name!r}, the city it is used with (another digest); use it with its "
                f"own city, or build one for {city.name!r} with `{build_command}`"
            )
        return lib
    target = default_library_path(city, cfg, num_directions)
    key = library_key(city.digest(), cfg, num_directions)
    damaged = None
    if target.exists():
        try:
            lib = FieldLibrary.load(target)
        except GatetraceError as exc:  # a damaged cache entry is built again
            lib, damaged = None, exc
        # of this city and these settings: not a partial assembly (`wind build --partial`
        # stores fewer directions under its own key) nor a library of an older city
        if (
            lib is not None
            and lib.meta.get("key") == key
            and lib.meta.get("city_digest") == city.digest()
        ):
            return lib
    if not build_if_missing:
        # (it read "(all 1 directions)")
        which = "its one direction" if num_directions == 1 else f"all {num_directions} directions"
        if damaged is not None:  # (it said there was none, with a damaged file there)
            raise GatetraceError(
                f"the wind field library for city {city.name!r} with these settings ({which}) "
                f"does not read: {damaged}; run `{build_command}` first, which solves it again "
                "in its place"
            )
        raise GatetraceError(
            f"no wind field library for city {city.name!r} with these settings ({which}); run "
            f"`{build_command}` first"
        )
    return build_library(city, cfg, num_directions, target, progress=progress, say=say, wait=True)


def angle_spacing(angles_deg: np.ndarray) -> float:
    """Spacing of evenly spaced directions in degrees; raise if they are not evenly spaced."""
    d = len(angles_deg)
    step = 360.0 / d
    if not np.allclose(angles_deg, np.arange(d) * step, atol=1e-6):
        raise GatetraceError("wind library directions must be evenly spaced from 0°")
    return step if math.isfinite(step) else 360.0
