"""A scripted baseline pilot: a shortest street path at flight altitude, followed greedily.

Planning: 8-connected shortest path (Dijkstra, :func:`scipy.sparse.csgraph.dijkstra`) over the
plan-view cells at the flight altitude whose clearance is at least ``margin_m``. Flying: the
action (of 27) whose predicted next position ``p + (a·v_max + w)·dt`` is closest to a look-ahead
point on the path while keeping 2 m clearance (the observed local wind ``w`` is compensated); at
the end of the path the look-ahead point is the target, so the pilot also holds there.

With a preference ω = (ω0, ω1) (:meth:`ScriptedPilot.plan`'s ``preference``), the path minimises
the episode's cost of the two weighted reward terms instead of its length: each step costs
ω0 (the time term) plus ω1 where it is out of radio coverage (the coverage term), so a pilot
that weighs coverage takes a longer route that stays near the towers where that pays. A step
is an edge of the planning grid whichever its direction (a diagonal action moves √2 as far in
the same time), and a length term of 1e-3 per metre breaks ties toward the shorter route.

It is a baseline and a solvability check, not an optimal controller.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from gatetrace.city.grid import CityGrid
from gatetrace.errors import GatetraceError

__all__ = ["ScriptedPilot", "altitude_note"]


class ScriptedPilot:
    """Plans once per (start, target) and returns actions for one drone.

    Args:
        grid: the rasterised city.
        v_max: commanded speed per axis in m/s.
        dt: decision interval in s.
        margin_m: least clearance of the planned path in m.
        plan_res_m: cell size of the planning grid in m (a multiple of the grid's is best).
        lookahead_m: how far ahead on the path the pilot aims, in m.
    """

    def __init__(
        self,
        grid: CityGrid,
        v_max: float,
        dt: float,
        margin_m: float = 6.0,
        plan_res_m: float = 4.0,
        lookahead_m: float = 8.0,
    ) -> None:
        for name, value, low in (
            ("v_max", v_max, 0.0),
            ("dt", dt, 0.0),
            ("plan_res_m", plan_res_m, 0.0),
        ):  # (a planning cell of 0 m was Python's OverflowError, a NaN one found no path)
            if not (_real(value) and math.isfinite(value) and value > low):
                raise GatetraceError(f"the scripted pilot's {name} must be above 0, got {value!r}")
        for name, value in (("margin_m", margin_m), ("lookahead_m", lookahead_m)):
            if not (_real(value) and math.isfinite(value) and value >= 0.0):
                raise GatetraceError(f"the scripted pilot's {name} must be ≥ 0, got {value!r}")
        self.grid = grid
        self.v_max = float(v_max)
        self.dt = float(dt)
        self.margin_m = float(margin_m)
        self.plan_res_m = float(plan_res_m)
        self.lookahead_m = float(lookahead_m)
        self.path = np.zeros((0, 3))
        self._idx = 0
        self._target = np.zeros(3)

    def plan(self, start: np.ndarray, target: np.ndarray, preference: Any = None) -> np.ndarray:
        """Plan a path ``[P, 3]`` (m) from ``start`` to ``target`` at the start altitude: the
        shortest, or with ``preference`` (ω0, ω1), both in [0, 1], the one of least weighted
        time and out-of-coverage cost (module docstring)."""
        omega = _check_preference(preference)
        start, target = _point(start, "plan's start"), _point(target, "plan's target")
        size = self.grid.city.size_m
        r = self.plan_res_m
        n = int(np.ceil(size / r))
        c = (np.arange(n) + 0.5) * r
        xx, yy = np.meshgrid(c, c, indexing="ij")
        z = float(start[2])
        pts = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], axis=1)
        free = (self.grid.clearance_many(pts) >= self.margin_m).reshape(n, n)

        def cell(p: np.ndarray) -> tuple[int, int]:
            return (min(max(int(p[0] // r), 0), n - 1), min(max(int(p[1] // r), 0), n - 1))

        s, t = cell(start), cell(target)
        free[s] = free[t] = True
        if omega is not None:  # out of coverage: 1 where no tower is within the radius
            city = self.grid.city
            towers = np.asarray(city.towers, dtype=np.float64).reshape(-1, 2)
            near = np.zeros((n, n), dtype=bool)
            for tx, ty in towers:
                near |= np.hypot(xx - tx, yy - ty) < city.coverage_radius_m
            out = (~near).astype(np.float64)
        idx = np.arange(n * n).reshape(n, n)
        rows, cols, wts = [], [], []
        for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
            si = slice(max(0, -di), n - max(0, di))
            sj = slice(max(0, -dj), n - max(0, dj))
            ti = slice(max(0, di), n - max(0, -di))
            tj = slice(max(0, dj), n - max(0, -dj))
            ok = free[si, sj] & free[ti, tj]
            rows.append(idx[si, sj][ok])
            cols.append(idx[ti, tj][ok])
            length = np.hypot(di, dj) * r
            if omega is None:
                wts.append(np.full(int(ok.sum()), length))
            else:  # a step's weighted cost (the edge's two ends half each), plus the tie-break
                uncovered = 0.5 * (out[si, sj][ok] + out[ti, tj][ok])
                wts.append(r * (omega[0] + omega[1] * uncovered) + _TIE_PER_M * length)
        graph = coo_matrix(
            (np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))),
            shape=(n * n, n * n),
        ).tocsr()
        dist, pred = dijkstra(graph, directed=False, indices=idx[s], return_predecessors=True)
        if not np.isfinite(dist[idx[t]]):
            # (it named neither the points nor what to change: a site of streets narrower
            # than twice the margin, whose own route check passes, left a user with nothing)
            where = (
                f"the scripted pilot found no path with {self.margin_m:g} m clearance at "
                f"{z:.1f} m from ({start[0]:.1f}, {start[1]:.1f}) m to ({target[0]:.1f}, "
                f"{target[1]:.1f}) m of city {self.grid.city.name!r}"
            )
            near = altitude_note(z, self.margin_m, self.grid.city.ceiling_m)
            if near is not None:  # (it blamed the streets, which no width would have helped)
                raise GatetraceError(
                    f"{where}: {near}; set altitude_m in that range (an env setting: --env-set "
                    "altitude_m=…)"
                )
            raise GatetraceError(
                f"{where}: its streets or gaps there "
                f"are narrower than {2 * self.margin_m:g} m (a drone may still fly through them); "
                "another flight altitude or other corners may give one (env settings "
                "altitude_m, corner_margin_m, start_corner, target_corner: --env-set "
                "altitude_m=…, which `gatetrace city show --altitude` checks first)"
            )
        chain = [idx[t]]
        while chain[-1] != idx[s]:
            chain.append(pred[chain[-1]])
        chain.reverse()
        ij = np.array([(k // n, k % n) for k in chain], dtype=np.float64)
        path = np.column_stack([(ij + 0.5) * r, np.full(len(ij), z)])
        path[0] = start
        path = np.vstack([path, target])
        self.path = path
        self._idx = 0
        self._target = np.asarray(target, dtype=np.float64)
        return path

    def act(self, pos: np.ndarray, wind: np.ndarray) -> np.ndarray:
        """Action ``[3]`` in {0, 1, 2} for a drone at ``pos`` (m) in local wind ``wind`` (m/s)."""
        if self.path.shape[0] == 0:
            raise GatetraceError("the scripted pilot has no plan; call plan() first")
        pos, wind = _point(pos, "act's position"), _point(wind, "act's wind")
        window = self.path[self._idx : self._idx + 40]
        self._idx += int(np.argmin(np.linalg.norm(window - pos, axis=1)))
        k = self._idx
        travelled = 0.0
        while k + 1 < len(self.path) and travelled < self.lookahead_m:
            travelled += float(np.linalg.norm(self.path[k + 1] - self.path[k]))
            k += 1
        aim = self.path[k]
        vel = (_ACTIONS - 1.0) * self.v_max + wind[None, :]
        mid = pos[None, :] + 0.5 * vel * self.dt
        nxt = pos[None, :] + vel * self.dt
        cost = np.linalg.norm(nxt - aim[None, :], axis=1)
        unsafe = np.minimum(self.grid.clearance_many(mid), self.grid.clearance_many(nxt)) < 2.0
        cost[unsafe] += 1e6
        return _ACTIONS[int(np.argmin(cost))].astype(np.int64)


def _point(value: Any, what: str) -> np.ndarray:
    """``value`` as a finite ``[3]`` float64 vector (x, y, z); anything else is one error naming
    ``what`` (a NaN start was Python's ValueError, a point of two numbers an IndexError, and a
    NaN wind gave the action (0, 0, 0) without a word)."""
    try:
        p = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        p = np.zeros(0)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise GatetraceError(
            f"the scripted pilot's {what} must be three finite numbers (x, y, z), got {value!r}"
        )
    return p


def _real(v: Any) -> bool:
    """A real number (Python's or NumPy's), not a bool."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_)


def altitude_note(z: float, margin_m: float, ceiling_m: float) -> str | None:
    """Why no point at altitude ``z`` (m) has ``margin_m`` of clearance, which counts the ground
    and the ceiling too, where that is the reason (None where the altitude leaves room)."""
    if margin_m <= z <= ceiling_m - margin_m:
        return None
    return (
        f"the clearance counts the ground and the ceiling ({ceiling_m:g} m), so no point at "
        f"{z:g} m has {margin_m:g} m of it, whatever the buildings: that needs an altitude "
        f"between {margin_m:g} m and {ceiling_m - margin_m:g} m"
    )


#: The planning cost per metre added to a preference's step costs: among routes of equal
#: weighted cost the shorter wins (and a step is never free, even at ω0 = 0 in coverage).
_TIE_PER_M = 1e-3


def _check_preference(preference: Any) -> tuple[float, float] | None:
    """``preference`` as (ω0, ω1), or None; anything but two finite numbers in [0, 1] is one
    error."""
    if preference is None:
        return None
    try:
        w = np.asarray(preference, dtype=np.float64)
    except (TypeError, ValueError):
        w = np.zeros(0)
    if w.shape != (2,) or not np.all(np.isfinite(w)) or np.any(w < 0.0) or np.any(w > 1.0):
        raise GatetraceError(
            f"the scripted pilot's preference must be two weights (ω0, ω1) in [0, 1], got "
            f"{preference!r}"
        )
    return float(w[0]), float(w[1])


#: All 27 actions of MultiDiscrete([3, 3, 3]).
_ACTIONS = np.array(
    [(i, j, k) for i in range(3) for j in range(3) for k in range(3)], dtype=np.float64
)
