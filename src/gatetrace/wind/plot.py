"""Picture of a wind field at one altitude: speed, buildings, streamlines, strong-wind zones."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from gatetrace import _io
from gatetrace.city.plot import picture_format
from gatetrace.errors import GatetraceError
from gatetrace.wind.field import ZONE_FACTOR_RANGE, _check_covers_square, lookup_field
from gatetrace.wind.library import FieldLibrary, angle_spacing
from gatetrace.wind.schedule import _real
from gatetrace.wind.zones import compute_zones, zone_layers

__all__ = ["plot_field"]


def plot_field(
    lib: FieldLibrary,
    direction_deg: float,
    altitude_m: float,
    out: str | Path,
    height: np.ndarray | None = None,
    height_res: float = 2.0,
    zone_factor: float = 1.2,
    pixel_m: float = 4.0,
) -> dict[str, float]:
    """Render the normalised wind at ``altitude_m`` for a global direction into a PNG.

    Args:
        lib: the field library.
        direction_deg: global wind direction (towards, CCW from east) in degrees.
        altitude_m: height of the slice in m.
        out: picture path, its format by its suffix (written atomically).
        height: optional ``[hx, hy]`` city height map in m for the building outlines, of the
            library's square (default: the library's own lattice solids).
        height_res: its cell size in m.
        zone_factor: strong-wind threshold (local speed / global speed).
        pixel_m: sampling step of the picture in m.

    Returns:
        Summary numbers of the slice: mean and max speed / global speed (``mean_speed``,
        ``max_speed``); of the node layer whose zones are drawn (the field wind's at
        ``altitude_m``: ``zone_level_m`` high), the share of its open nodes in a zone
        (``zone_share``) and with a speed above ``zone_factor`` (``strong_share``: more where
        strong nodes are in components too small for a zone, or above ``zone_top_m``, the top
        node layer that holds zones, NaN where none does).
    """
    from matplotlib.figure import Figure  # outside pyplot: the user's backend is left alone

    size = float(lib.meta["city_size_m"])
    ceiling = lib.ceiling_m
    # (a NaN direction was math.floor's ValueError, a cell size or pixel of 0 a division by
    # zero or numpy's cast of an infinity, a negative pixel an empty picture)
    for name, value, positive in (
        ("direction_deg", direction_deg, False),
        ("height_res", height_res, True),
        ("pixel_m", pixel_m, True),
    ):
        if not (_real(value) and math.isfinite(value) and (value > 0 or not positive)):
            want = "a finite number of metres > 0" if positive else "a finite number of degrees"
            raise GatetraceError(f"wind picture {name} must be {want}, got {value!r}")
    lo, hi = ZONE_FACTOR_RANGE
    if not (_real(zone_factor) and lo <= zone_factor <= hi):
        raise GatetraceError(
            f"wind picture zone_factor must be in [{lo:g}, {hi:g}], got {zone_factor!r}"
        )
    if height is not None:
        try:  # (a nested list passed the shape check, and was an AttributeError where read)
            height = np.asarray(height, dtype=np.float64)
        except (TypeError, ValueError):
            raise GatetraceError(
                "wind picture height must be a [hx, hy] height map of numbers of metres"
            ) from None
        if height.ndim != 2:
            raise GatetraceError(
                f"wind picture height must be a [hx, hy] height map, got shape {height.shape}"
            )
        # (another city's map outlined its buildings over this library)
        _check_covers_square(height.shape, float(height_res), lib, "wind picture")
    if not (_real(altitude_m) and 0 < altitude_m <= lib.z_levels()[-1]):
        raise GatetraceError(
            f"altitude must be in (0, {lib.z_levels()[-1]:.1f}] m for this library, "
            f"got {altitude_m}"
        )
    step = angle_spacing(lib.angles_deg)
    if lib.num_directions == 1 and direction_deg % 360.0 != lib.angles_deg[0]:
        # (its one field was drawn for every direction, under an arrow pointing elsewhere)
        raise GatetraceError(
            f"this wind library holds one direction, {lib.angles_deg[0]:g}°, and no field for "
            f"{direction_deg:g}°; show it at {lib.angles_deg[0]:g}° or build one with more "
            "directions"
        )
    a = (direction_deg % 360.0) / step
    # the zones' direction and level as the field wind picks them: the nearest, a tie going up
    # (Python's round() sends half of the ties down: 7.5° showed the zones of 0°, not of 15°)
    jn = math.floor(a + 0.5) % lib.num_directions
    kz = int(np.clip(math.floor(altitude_m / lib.dx + 1.0), 0, lib.solid.shape[2] - 1))
    field = np.ascontiguousarray(np.moveaxis(lib.mean, 1, -1))
    xs = np.arange(0.5 * pixel_m, size, pixel_m)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    pos = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, altitude_m)])
    vel = lookup_field(field, lib.dx, a, pos).reshape(len(xs), len(xs), 3)
    if height is not None:
        hi = np.clip((gx / height_res).astype(np.int64), 0, height.shape[0] - 1)
        hj = np.clip((gy / height_res).astype(np.int64), 0, height.shape[1] - 1)
        blocked = height[hi, hj] > altitude_m
    else:
        ii = np.clip((gx / lib.dx).astype(np.int64), 0, lib.solid.shape[0] - 1)
        jj = np.clip((gy / lib.dx).astype(np.int64), 0, lib.solid.shape[1] - 1)
        blocked = lib.solid[ii, jj, kz] == 1
    vel[blocked] = 0.0
    speed = np.sqrt((vel**2).sum(-1))
    zones = compute_zones(lib.mean, lib.solid, lib.dx, size, ceiling, factor=zone_factor)
    zmask = zones.zone[jn][:, :, kz] >= 0

    fig = Figure(figsize=(8.2, 7), dpi=110)
    ax = fig.subplots()
    vmax = max(float(np.percentile(speed[~blocked], 99.5)) if (~blocked).any() else 1.0, 1e-3)
    # The scale ends at the 99.5th percentile, so that a few jets do not wash out the map: the
    # colour bar says so with an arrow where faster wind is drawn in its top colour (it ended
    # below the printed maximum, and below the zone factor, without a sign)
    clipped = bool((~blocked).any() and speed[~blocked].max() > vmax)
    im = ax.imshow(
        np.ma.masked_where(blocked, speed).T, origin="lower", extent=(0, size, 0, size),
        cmap="viridis", vmin=0, vmax=vmax, interpolation="nearest",
    )  # fmt: skip
    ax.imshow(
        np.ma.masked_where(~blocked, blocked.astype(float)).T, origin="lower",
        extent=(0, size, 0, size), cmap="Greys", vmin=0, vmax=1.6, interpolation="nearest",
    )  # fmt: skip
    fig.colorbar(
        im, ax=ax, label="local speed / global speed", extend="max" if clipped else "neither"
    )
    u = np.where(blocked, np.nan, vel[..., 0]).T
    v = np.where(blocked, np.nan, vel[..., 1]).T
    ax.streamplot(xs, xs, u, v, color="white", linewidth=0.5, density=1.6, arrowsize=0.7)
    if zmask.any():
        nodes = lib.xy_nodes()
        ax.contour(nodes, nodes, zmask.T.astype(float), levels=[0.5], colors="red",
                   linewidths=1.2)  # fmt: skip
    th = math.radians(direction_deg % 360.0)  # (exactly: the radians of 1e17° are 4.4° off)
    ax.annotate(
        "", xy=(0.93 * size + 0.05 * size * math.cos(th), 0.93 * size + 0.05 * size * math.sin(th)),
        xytext=(0.93 * size, 0.93 * size), arrowprops={"color": "orange", "width": 2.5},
    )  # fmt: skip
    ax.set_xlim(0, size)
    ax.set_ylim(0, size)
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    # the zones are those the field wind reports here: of the nearest node layer and library
    # direction, which the title names where they are not the slice's (at 10 m the picture drew
    # zones "> 1.2× global" of the 14.8 m layer over a slice whose wind stayed below 1×)
    zone_of = []
    level = float(lib.z_levels()[kz])
    if abs(level - altitude_m) > 0.05 * lib.dx:  # (15 m on a layer at 15.07 m is its own)
        zone_of.append(f"the {level:.1f} m node layer")
    if a != math.floor(a):
        zone_of.append(f"the {lib.angles_deg[jn]:g}° field")
    ax.set_title(
        f"{lib.meta.get('city_name', 'city')}: wind towards {direction_deg:g}° "
        f"(CCW from east: orange arrow) at {altitude_m:g} m"
        f"\nbuildings grey, strong-wind zones (> {zone_factor:g}× global) red, dx={lib.dx:.2f} m"
        + (f"\nzones of {' and '.join(zone_of)}, as the field wind reports them here"
           if zone_of else ""),
        fontsize=10,
    )  # fmt: skip
    fig.tight_layout()
    with _io.atomic_path(out) as tmp:
        fig.savefig(tmp, format=picture_format(out))
    free = ~blocked
    open_nodes = lib.solid[:, :, kz] == 0
    node_speed = np.sqrt(np.sum(lib.mean[jn, :, :, :, kz].astype(np.float64) ** 2, axis=0))
    layers = lib.z_levels()[zone_layers(lib.solid.shape[2], lib.dx, ceiling)]
    return {
        "mean_speed": float(speed[free].mean()) if free.any() else 0.0,
        "max_speed": float(speed[free].max()) if free.any() else 0.0,
        # (NaN where the layer has no open node: a share of nothing, not a NumPy warning)
        "zone_share": float(zmask[open_nodes].mean()) if open_nodes.any() else math.nan,
        "zone_level_m": float(lib.z_levels()[kz]),
        "strong_share": (
            float((node_speed[open_nodes] > zone_factor).mean()) if open_nodes.any() else math.nan
        ),
        "zone_top_m": float(layers[-1]) if layers.size else math.nan,
    }
