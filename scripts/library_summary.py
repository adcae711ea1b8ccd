"""The figures docs/wind.md gives of a field library ("Shipped library"), and how far two
libraries of one city differ.

For each library: the solver's steps, averaging windows, standard errors and times per
direction (from its metadata), the mean and 99th percentile of the local speed over the open
nodes of the levels nearest 15, 35 and 55 m (units of the global speed), the strong-wind zones
(``wind.zones.compute_zones`` at its default factor 1.2: zone ids per direction) and the share
of the open nodes of the level nearest 25 m faster than 1.2, 1.0 and 0.8 × the global speed,
and the relative RMSE of blending each direction's two neighbours (what ``FieldWind`` does
between library directions) over the fluid nodes of the flight layer, for the directions the
surrogate holds out (every 4th from the second) and for all. With a second library (``--other``,
of the same city and lattice), the relative L2 difference of the two per direction over the
same nodes. No randomness: the same files give the same tables.

Usage: ``python scripts/library_summary.py [--library FILE] [--other FILE]`` (the shipped
library by default; a few seconds).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from gatetrace.errors import GatetraceError
from gatetrace.wind.library import FieldLibrary, shipped_library_path
from gatetrace.wind.zones import compute_zones

LEVELS_M = (15.0, 35.0, 55.0)
COVER_FACTORS = (1.2, 1.0, 0.8)


def flight_mask(lib: FieldLibrary) -> np.ndarray:
    """The fluid nodes of the flight layer, ``[n, n, nz]`` (those of ``wind.surrogate``'s
    errors)."""
    flight = lib.z_levels() <= float(lib.meta.get("ceiling_m", 60.96)) + lib.dx
    return (lib.solid == 0) & flight[None, None, :]


def rel_diff(a: np.ndarray, b: np.ndarray) -> float:
    """‖a − b‖ / ‖b‖ (float64)."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def blending_errors(lib: FieldLibrary) -> list[float]:
    """Per direction, the relative RMSE of the mean of its two neighbours (evenly spaced
    directions)."""
    mask = flight_mask(lib)
    f = lib.mean[:, :, mask]
    d = lib.num_directions
    return [rel_diff(0.5 * f[(i - 1) % d] + 0.5 * f[(i + 1) % d], f[i]) for i in range(d)]


def summary(lib: FieldLibrary) -> list[tuple[str, str]]:
    """The library's figures as (name, value) rows."""
    dirs = lib.meta.get("directions", [])
    if len(dirs) != lib.num_directions:
        raise GatetraceError("the library's metadata holds no solver statistics per direction")
    rows: list[tuple[str, str]] = []

    def span(key: str, fmt: str = "{:g}") -> str:
        vals = [d[key] for d in dirs]
        return f"{fmt.format(min(vals))}–{fmt.format(max(vals))}"

    late = [f"{d['angle_deg']:g}° ({d['residual']:.3f})" for d in dirs if not d["converged"]]
    rows += [
        ("directions", f"{lib.num_directions}"),
        ("steps per direction", span("steps")),
        ("averaging windows", span("windows")),
        ("converged", f"{lib.num_directions - len(late)} of {lib.num_directions}"),
        ("standard errors", span("residual", "{:.3f}")),
        ("not converged (standard error)", ", ".join(late) or "none"),
        ("solver time (s)", f"{sum(d['wall_s'] for d in dirs):.1f}"),
        ("per direction (s)", span("wall_s", "{:.1f}")),
        ("MLUPS", span("mlups", "{:.1f}")),
    ]
    z = lib.z_levels()
    speed = np.sqrt(np.sum(lib.mean.astype(np.float64) ** 2, axis=1))
    for h in LEVELS_M:
        k = int(np.argmin(np.abs(z - h)))
        v = speed[:, lib.solid[:, :, k] == 0, k]
        rows.append((f"speed at {z[k]:.0f} m: mean, 99th percentile",
                     f"{v.mean():.3f}, {np.percentile(v, 99):.3f}"))  # fmt: skip
    zones = compute_zones(
        lib.mean, lib.solid, lib.dx, float(lib.meta["city_size_m"]),
        float(lib.meta.get("ceiling_m", 60.96)),
    )  # fmt: skip
    ids = [np.unique(zones.zone[d][zones.zone[d] >= 0]).size for d in range(lib.num_directions)]
    rows.append(("zone ids per direction", f"{min(ids)}–{max(ids)} (mean {np.mean(ids):.1f})"))
    k = int(np.argmin(np.abs(z - 25.0)))
    v = speed[:, lib.solid[:, :, k] == 0, k]
    factors = " / ".join(f"{f:g}" for f in COVER_FACTORS)
    shares = " / ".join(f"{100 * np.mean(v > f):.1f} %" for f in COVER_FACTORS)
    rows.append((f"open nodes at {z[k]:.0f} m faster than {factors} × the global speed", shares))
    blend = blending_errors(lib)
    held = blend[1::4]
    rows.append(("blending, held-out directions: mean (range)",
                 f"{np.mean(held):.3f} ({min(held):.3f}–{max(held):.3f})"))  # fmt: skip
    rows.append(("blending, all directions: mean (range)",
                 f"{np.mean(blend):.3f} ({min(blend):.3f}–{max(blend):.3f})"))  # fmt: skip
    return rows


def differences(lib: FieldLibrary, other: FieldLibrary) -> list[float]:
    """Per direction, ‖other − lib‖ / ‖lib‖ over the fluid nodes of the flight layer."""
    if (
        other.mean.shape != lib.mean.shape
        or not np.array_equal(other.solid, lib.solid)
        or not np.allclose(other.angles_deg, lib.angles_deg)
    ):
        raise GatetraceError("the two libraries are not of one city, lattice and directions")
    mask = flight_mask(lib)
    return [rel_diff(other.mean[d][:, mask], lib.mean[d][:, mask]) for d in range(len(lib.mean))]


def print_table(columns: list[str] | tuple[str, ...], rows: list[list[str]]) -> None:
    """A Markdown table on stdout."""
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for row in rows:
        print("| " + " | ".join(row) + " |")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", default=None, help="library file (default: the shipped one)")
    ap.add_argument("--other", default=None, help="a second library of the same city")
    args = ap.parse_args(argv)
    try:
        lib = FieldLibrary.load(args.library or shipped_library_path("manhattan-seed0"))
        libs = [lib] + ([FieldLibrary.load(args.other)] if args.other else [])
        tables = [summary(x) for x in libs]
        diff = differences(lib, libs[1]) if args.other else None
    except GatetraceError as exc:
        ap.error(str(exc))
    names = ["library"] + (["other"] if args.other else [])
    print_table(
        ["figure", *names],
        [
            [name, value, *(t[i][1] for t in tables[1:])]
            for i, (name, value) in enumerate(tables[0])
        ],
    )
    if diff is not None:
        print()
        rows = [[f"{a:g}", f"{v:.3f}"] for a, v in zip(lib.angles_deg, diff, strict=True)]
        print_table(["direction (°)", "‖other − library‖ / ‖library‖"],
                    [*rows, ["mean", f"{np.mean(diff):.3f}"]])  # fmt: skip
    sys.stdout.flush()


if __name__ == "__main__":
    main()
