"""Strong-wind zones derived from the field library.

For each library direction, a node is *strong* when its mean local speed exceeds ``factor`` times
the global speed (the field is normalised by the global speed, so the test is
``|field| > factor``), in the flight layer (ground to ceiling) and outside buildings. Strong nodes
form zones by 3-D connectivity (6-neighbourhood); components smaller than ``min_cells`` (by
default :data:`MIN_ZONE_NODES`) are dropped.

Zone ids must be < 64 and stable while the wind turns (the environment remembers per drone which
zones it came near). An id is therefore *where* a zone is, not its rank: the city square is cut
into 8 × 8 tiles and a zone's id is the tile holding its centroid. A zone that drifts a little as
the global direction changes keeps its id; components whose centroids share a tile share the id.

Per node the module precomputes, for every direction: the zone id (−1 outside), the closeness
``clip(depth / 20 m, 0, 1)`` with ``depth`` the distance to the zone's edge, and the id of the
zone whose edge is nearest within ``approach_margin_m`` (inside counts as near; −1 if none), on
solid nodes as well (the runtime reports no near zone at a blocked position itself).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = [
    "MIN_ZONE_NODES",
    "TILES",
    "ZONE_DEPTH_SCALE_M",
    "ZoneGrids",
    "compute_zones",
    "zone_layers",
]

TILES = 8  # tiles per side: ids 0 .. 63
ZONE_DEPTH_SCALE_M = 20.0  # metres: depth inside a zone at which closeness reaches 1
MIN_ZONE_NODES = 3  # nodes: the smallest zone kept


def zone_layers(nz: int, dx: float, ceiling: float) -> np.ndarray:
    """``[nz]`` whether node layer k (at z = (k − 0.5) dx) is in the flight layer, ground to
    ceiling, the only layers that hold zones."""
    z_nodes = (np.arange(nz) - 0.5) * dx
    return (z_nodes > 0) & (z_nodes <= ceiling + 0.5 * dx)


class ZoneGrids:
    """Per-direction zone grids on the library nodes.

    Attributes:
        zone: ``[D, n, n, nz]`` int8 zone id or −1.
        closeness: ``[D, n, n, nz]`` float32 in [0, 1].
        near: ``[D, n, n, nz]`` int8 id of a zone within the approach margin, or −1.
        count: ``[D]`` number of distinct ids per direction.
    """

    def __init__(self, zone: np.ndarray, closeness: np.ndarray, near: np.ndarray) -> None:
        self.zone = zone
        self.closeness = closeness
        self.near = near
        self.count = np.array([len(np.unique(z[z >= 0])) for z in zone], dtype=np.int64)


def compute_zones(
    mean: np.ndarray,
    solid: np.ndarray,
    dx: float,
    city_size: float,
    ceiling: float,
    factor: float = 1.2,
    approach_margin_m: float = 20.0,
    min_cells: int = MIN_ZONE_NODES,
) -> ZoneGrids:
    """Zone grids for library fields.

    Args:
        mean: ``[D, 3, n, n, nz]`` mean field / global speed.
        solid: ``[n, n, nz]`` 1 for building or ground nodes.
        dx: node spacing in m (node k at z = (k − 0.5) dx).
        city_size: side of the square in m (for the tiles).
        ceiling: flight ceiling in m; nodes above it are never in a zone.
        factor: strong when the local speed exceeds ``factor`` × global speed.
        approach_margin_m: "near" distance from a zone's edge in m.
        min_cells: smallest zone kept, in nodes.
    """
    d_count, _, n, _, nz = mean.shape
    layer = zone_layers(nz, dx, ceiling)
    speed = np.sqrt(np.sum(mean.astype(np.float64) ** 2, axis=1))
    xy = (np.arange(n) + 0.5) * dx
    tile = np.clip((xy / city_size * TILES).astype(np.int64), 0, TILES - 1)
    zone = np.full((d_count, n, n, nz), -1, dtype=np.int8)
    close = np.zeros((d_count, n, n, nz), dtype=np.float32)
    near = np.full((d_count, n, n, nz), -1, dtype=np.int8)
    for d in range(d_count):
        strong = (speed[d] > factor) & (solid == 0) & layer[None, None, :]
        labels, count = ndimage.label(strong)
        if count == 0:
            continue
        sizes = ndimage.sum_labels(np.ones_like(labels), labels, index=np.arange(1, count + 1))
        centroids = ndimage.center_of_mass(strong, labels, index=np.arange(1, count + 1))
        lut = np.full(count + 1, -1, dtype=np.int64)
        for c in range(count):
            if sizes[c] < min_cells:
                continue
            ci, cj, _ = centroids[c]
            ti = tile[min(max(round(ci), 0), n - 1)]
            tj = tile[min(max(round(cj), 0), n - 1)]
            lut[c + 1] = ti * TILES + tj
        zid = lut[labels]
        inside = zid >= 0
        zone[d] = zid.astype(np.int8)
        if not inside.any():
            continue
        depth = ndimage.distance_transform_edt(inside, sampling=dx) - 0.5 * dx
        close[d] = np.where(inside, np.clip(depth / ZONE_DEPTH_SCALE_M, 0.0, 1.0), 0.0)
        dist_out, idx = ndimage.distance_transform_edt(~inside, sampling=dx, return_indices=True)
        nearest = zid[idx[0], idx[1], idx[2]]
        # solid nodes too: a drone in the open next to a wall can be nearest to a solid node,
        # and a −1 there would read as leaving the zone's vicinity
        within = dist_out - 0.5 * dx <= approach_margin_m
        near[d] = np.where(inside, zid, np.where(within, nearest, -1)).astype(np.int8)
    return ZoneGrids(zone, close, near)
