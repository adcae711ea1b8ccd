"""Multi-objective evaluation over the preference simplex (SPEC §9).

The policy is conditioned on its preference ω = (ω0, 1 − ω0) (observation entries 13–14), and
the env pays the time term ``−0.01·ω0`` per step and the coverage term ``−0.01·ω1`` per step out
of coverage; the other four terms (distance, success, collision, detour) carry the weight 1
under every ω. So the scalar return of an episode is exactly ``ω0·J_time + ω1·J_coverage`` with
the two **objectives**

- ``J_time`` = distance + success + collision + detour returns + the *unweighted* time return
  (``−0.01`` × steps): the return that ω = (1, 0) scalarizes;
- ``J_coverage`` = the same shared returns + the *unweighted* coverage return (``−0.01`` × steps
  out of coverage): the return that ω = (0, 1) scalarizes.

(J_time, J_coverage) is the vector return of the linear multi-objective problem the preference
spans: every linear utility on the simplex depends on an episode's six reward components only
through it. (The components as paid cannot be compared across ω: at ω0 = 0 the time term is 0
however long the flight.)

:func:`evaluate_preferences` flies ``episodes`` fresh episodes at each ω0 of a grid, the same
episode seeds at every ω0 (paired: the preference is all that differs), all drones of all
preferences batched in one vector env, and returns per ω0 the mean of each reward component and
of each objective with its standard error, the scalarized return and the success rate; and
over the grid the measures of :func:`front_measures`: the expected utility, the Pareto front of
the mean vector returns, their hypervolume with respect to a fixed reference point
(:func:`default_reference`) with a bootstrap interval, and Spearman's rank correlation of ω0
with each objective, which shows whether the policy follows its preference at all.

:func:`hypervolume` is exact in any dimension (a sweep in 2-D; slicing along the last
objective above it, for the small point sets of a preference grid), written here: the
well-kept library for it, moocore, is not a dependency of the package; the tests compare with
it where it is installed. The bootstrap's resamples are batched (:func:`bootstrap_hypervolumes`,
:func:`hypervolumes_2d`), with the hypervolumes of a loop over them bit for bit.
"""

from __future__ import annotations

import io
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gatetrace._fields import check_seed, is_int, is_number
from gatetrace._io import csv_text
from gatetrace.errors import GatetraceError, counted
from gatetrace.trace.evaluate import (
    EVAL_SEED,
    Progress,
    check_flights,
    fly_episodes,
    wilson_interval,
)
from gatetrace.trace.rollout import check_urban_action_start, model_name, plain, run_env_config

__all__ = [
    "OBJECTIVES",
    "PAST_BOUNDARY_M",
    "RESULT_KIND",
    "bootstrap_hypervolumes",
    "default_reference",
    "distance_floor",
    "dominated_outline",
    "evaluate_model_preferences",
    "evaluate_preferences",
    "expected_utility",
    "fly_preferences",
    "front_csv",
    "front_measures",
    "front_table",
    "hypervolume",
    "hypervolumes_2d",
    "pareto_front",
    "plot_front",
    "preference_grid",
]

#: The two objectives (see the module docstring): what ω0 = 1 and what ω1 = 1 scalarize.
OBJECTIVES = ("time", "coverage")
#: ``kind`` of a result, which tells an earlier result from another JSON file.
RESULT_KIND = "preference_front"
MAX_PREFERENCES = 1001
#: Most episodes of one evaluation, all preferences together (as ``evaluate_policy``'s).
MAX_EPISODES = 1_000_000


def preference_grid(preferences: int | Sequence[float] | None = None) -> list[float]:
    """The ω0 values: None gives the 11 values 0, 0.1, …, 1; a whole number n ≥ 2 gives n
    evenly spaced values from 0 to 1; a sequence gives its values (at least 2, each in
    [0, 1]; a value may repeat: its episodes are flown again, with the same seeds)."""
    preferences = plain(preferences)
    if preferences is None:
        preferences = 11
    if is_int(preferences):
        if not 2 <= preferences <= MAX_PREFERENCES:
            raise GatetraceError(
                f"the preference grid needs 2 to {MAX_PREFERENCES} values (a hypervolume needs "
                f"at least 2 points), got {preferences}"
            )
        return [round(float(v), 12) for v in np.linspace(0.0, 1.0, preferences)]
    if isinstance(preferences, str | bytes) or not isinstance(preferences, Sequence | np.ndarray):
        raise GatetraceError(
            f"preferences must be a count or a list of ω0 values, got {preferences!r}"
        )
    values = [plain(v) for v in preferences]
    bad = [v for v in values if not (is_number(v) and 0.0 <= v <= 1.0)]
    if bad:
        raise GatetraceError(f"a preference ω0 must be in [0, 1], got {bad[0]!r}")
    if not 2 <= len(values) <= MAX_PREFERENCES:
        raise GatetraceError(
            f"the preference grid needs 2 to {MAX_PREFERENCES} values (a hypervolume needs at "
            f"least 2 points), got {counted(len(values), 'value')}"
        )
    return [float(v) for v in values]


def default_reference(max_steps: int, distance_floor: float = 0.0) -> tuple[float, float]:
    """The default reference point (both objectives): the lowest return an episode of at most
    ``max_steps`` steps can score, ``distance_floor − 10 − (0.01 + 0.1) · max_steps``: the
    least distance progress (``distance_floor`` ≤ 0: ending at the point of the flight volume
    farthest from the target, :func:`distance_floor`), a collision (−10), and the objective's
    penalty (0.01) and the full detour penalty (0.1) on every step of the time limit, rounded
    down to a whole number. Every episode's J_time and J_coverage are at least this, so every
    mean return exceeds it (but in the degenerate worst case of every term at once); it
    depends on the env (its time limit and the episodes' starts and targets), not on the
    returns, so that the hypervolumes of policies on the same env compare. A ``max_steps``
    that is not a whole number ≥ 1 or a ``distance_floor`` that is not a finite number ≤ 0 is
    one :class:`GatetraceError` (NaN was a ValueError from ``math.floor``; 0 steps or a
    positive floor gave a reference that is no bound)."""
    from gatetrace.env.kernels import (
        COLLISION_REWARD,
        COVERAGE_PENALTY,
        DETOUR_PENALTY,
        TIME_PENALTY,
    )

    max_steps, distance_floor = plain(max_steps), plain(distance_floor)
    if not is_int(max_steps) or max_steps < 1:
        raise GatetraceError(f"max_steps must be a whole number ≥ 1, got {max_steps!r}")
    if not (is_number(distance_floor) and math.isfinite(distance_floor) and distance_floor <= 0):
        raise GatetraceError(
            f"the distance floor must be a finite number ≤ 0 (the least distance-progress "
            f"return), got {distance_floor!r}"
        )

    worst = [
        distance_floor + COLLISION_REWARD - (p + DETOUR_PENALTY) * max_steps
        for p in (TIME_PENALTY, COVERAGE_PENALTY)
    ]
    # rounded down to whole numbers: still a bound, and one that reads as a setting
    return (float(math.floor(worst[0] + 1e-9)), float(math.floor(worst[1] + 1e-9)))


#: How far past the flight volume's boundary a drone can end, in m: a drone that leaves the
#: volume stops 1 µm past the boundary along its step (the move kernel's ``_first_hit``), so at
#: most that far past on each axis; the 0.001 µm more is room for the rounding of positions
#: (about 10⁻¹³ m at 1 km). Without it, a drone that left at the corner farthest from its target
#: ended up to 1 µm farther than that corner and scored up to 100 µm / d_0 (10⁻⁵ at the shortest
#: d_0) below the floor.
PAST_BOUNDARY_M = 1.001e-6


def distance_floor(batch: Any) -> float:
    """The least distance-progress return of the episodes just started in the env's
    :class:`~gatetrace.env.core.DroneBatch` ``batch``: ``100 · (d_start − d_far) / d_0`` with
    ``d_far`` the distance from the target to the farthest point a drone can end at: the
    farthest corner of the flight volume (``[0, size]² × [0, ceiling]``) widened by
    :data:`PAST_BOUNDARY_M` on every side; the term telescopes to
    ``100 · (d_start − d_end) / d_0``."""
    from gatetrace.env.kernels import PROGRESS_SCALE

    size, ceiling = float(batch.city.size_m), float(batch.city.ceiling_m)
    target = np.asarray(batch.target, dtype=np.float64)
    far = np.stack([np.maximum(target[:, k], hi - target[:, k]) + PAST_BOUNDARY_M
                    for k, hi in enumerate((size, size, ceiling))], axis=1)  # fmt: skip
    d_far = np.linalg.norm(far, axis=1)
    start, d0 = np.asarray(batch.dprev, dtype=np.float64), np.asarray(batch.d0, dtype=np.float64)
    return float(min(0.0, np.min(PROGRESS_SCALE * (start - d_far) / d0)))


def _points(points: Any, reference: Any) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    if p.ndim == 1 and p.size == 0:
        p = p.reshape(0, r.size)
    if p.ndim != 2 or r.ndim != 1 or p.shape[1] != r.size or r.size < 1:
        raise GatetraceError(
            f"a hypervolume needs points [n, d] and a reference of d values, got points of shape "
            f"{p.shape} and a reference of shape {r.shape}"
        )
    if not (np.isfinite(p).all() and np.isfinite(r).all()):
        raise GatetraceError("a hypervolume needs finite points and a finite reference")
    return p, r


def pareto_front(points: Any) -> np.ndarray:
    """``[n]`` bool: the points ``[n, d]`` that no other point dominates (maximization: q
    dominates p if q ≥ p in every objective and q > p in one). Equal points are all kept.
    A point that is not finite is one :class:`GatetraceError` (a NaN compares false with
    everything, so it was kept as non-dominated, and dominated nothing)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2:
        raise GatetraceError(f"a Pareto front needs points [n, d], got shape {p.shape}")
    if not np.isfinite(p).all():
        bad = int(np.flatnonzero(~np.isfinite(p).all(axis=1))[0])
        raise GatetraceError(
            f"a Pareto front needs finite points, got {p[bad].tolist()} (point {bad})"
        )
    geq = (p[:, None, :] >= p[None, :, :]).all(axis=2)  # [q, p]: q ≥ p everywhere
    gt = (p[:, None, :] > p[None, :, :]).any(axis=2)
    return ~(geq & gt).any(axis=0)


def _hv_sorted(p: np.ndarray, r: np.ndarray) -> float:
    """Hypervolume of points ``p`` that all strictly dominate ``r`` (maximization). Dominated
    points may be among them: they add nothing (no quadratic Pareto filter here, which in each
    slice made the slicing O(n^d))."""
    n, d = p.shape
    if n == 0:
        return 0.0
    if d == 1:
        return float(p[:, 0].max() - r[0])
    if d == 2:  # sweep: by x descending, each point higher than all before adds a strip
        order = np.lexsort((-p[:, 1], -p[:, 0]))
        area, top = 0.0, r[1]
        for x, y in p[order]:
            if y > top:
                area += (x - r[0]) * (y - top)
                top = y
        return area
    # slice along the last objective: between consecutive levels (descending), the
    # cross-section is the (d−1)-D hypervolume of the points at or above the slab
    order = np.argsort(-p[:, -1], kind="stable")
    p = p[order]
    levels = np.append(p[:, -1], r[-1])
    vol = 0.0
    for i in range(len(p)):
        height = levels[i] - levels[i + 1]
        if height > 0:
            vol += height * _hv_sorted(p[: i + 1, :-1], r[:-1])
    return vol


def hypervolume(points: Any, reference: Any) -> float:
    """The hypervolume of ``points`` ``[n, d]`` with respect to ``reference`` ``[d]``
    (maximization): the volume of the union of the boxes between the reference and each point.
    A point that does not exceed the reference in every objective adds nothing. Exact: a sweep
    in 2-D (O(n log n)); above, one Pareto filter (O(n²)) and slices along the last objective
    (O(n^(d−1) log n), for the small sets of a preference grid)."""
    p, r = _points(points, reference)
    p = p[(p > r).all(axis=1)]
    if p.shape[1] > 2 and len(p):  # (once: the points that no other dominates, fewer slices)
        p = p[pareto_front(p)]
    with np.errstate(over="ignore"):  # (a volume too large for a float is inf, without a warning)
        return float(_hv_sorted(p, r))


def hypervolumes_2d(points: Any, reference: Any) -> np.ndarray:
    """``[k]``: the hypervolume of each of ``k`` sets of 2-D points ``[k, n, 2]`` with respect
    to ``reference`` ``[2]``, as :func:`hypervolume` of each set, bit for bit: the same sweep
    (by x descending, ties by y descending; each point higher than all before adds a strip),
    its running top and its strips' sum taken in the same order, over all sets at once."""
    p = np.asarray(points, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] != 2 or r.shape != (2,):
        raise GatetraceError(
            f"batched 2-D hypervolumes need points [k, n, 2] and a reference of 2 values, got "
            f"points of shape {p.shape} and a reference of shape {r.shape}"
        )
    if not (np.isfinite(p).all() and np.isfinite(r).all()):
        raise GatetraceError("a hypervolume needs finite points and a finite reference")
    if p.shape[1] == 0:
        return np.zeros(p.shape[0])
    order = np.lexsort((-p[:, :, 1], -p[:, :, 0]), axis=-1)
    x = np.take_along_axis(p[:, :, 0], order, axis=1)
    y = np.take_along_axis(p[:, :, 1], order, axis=1)
    inside = (x > r[0]) & (y > r[1])  # (the others add nothing and raise no top)
    reach = np.maximum.accumulate(np.where(inside, y, -np.inf), axis=1)
    top = np.maximum(np.concatenate([np.full((len(p), 1), -np.inf), reach[:, :-1]], axis=1), r[1])
    with np.errstate(over="ignore", invalid="ignore"):  # (too large for a float: inf)
        strip = np.where(inside & (y > top), (x - r[0]) * (y - top), 0.0)
        # cumsum adds left to right, as the sweep does (a sum of more than 8 goes pairwise)
        return np.cumsum(strip, axis=1)[:, -1]


#: Most episode indices drawn, and most resampled means held, at once by
#: :func:`bootstrap_hypervolumes` (8 bytes each: 16 MiB).
_BOOTSTRAP_BLOCK = 1 << 21
#: Fewest resamples in a block for which it sums over the draw positions (a Python loop of E
#: steps, each gathering the block's draws); fewer, and it gathers one resample at a time.
_BOOTSTRAP_ROWS = 64


def bootstrap_hypervolumes(
    episode_objectives: Any, reference: Any, resamples: int, seed: int
) -> np.ndarray:
    """``[resamples]``: the hypervolume of the mean vector returns of each bootstrap resample
    of the episodes: resample b draws E episode indices with replacement (the same ones at every
    ω0, which keeps the pairing) from ``numpy.random.default_rng(seed)``, resample after
    resample, and takes the means of ``episode_objectives`` ``[P, E, 2]`` over them.

    The draws, the means and the hypervolumes are those of a loop over the resamples
    (``idx = rng.integers(0, E, E)``, ``hypervolume(e[:, idx].mean(axis=1), reference)``), bit
    for bit (tested): a block of resamples' indices is drawn at once (the same draws, in the
    same order), their sums are added draw position by draw position in the order numpy's mean
    adds them, and :func:`hypervolumes_2d` sweeps them all at once. A hypervolume too large
    for a float is inf."""
    e = np.asarray(episode_objectives, dtype=np.float64)
    if e.ndim != 3 or e.shape[0] < 1 or e.shape[1] < 1 or e.shape[2] != 2:
        raise GatetraceError(
            f"bootstrap resamples need episode objectives [P, E, 2] with P, E ≥ 1, got {e.shape}"
        )
    resamples, seed = _check_bootstrap(resamples), check_seed(plain(seed))
    n = e.shape[1]
    rows = np.ascontiguousarray(e.transpose(1, 0, 2))  # [E, P, 2]: an episode at every ω0
    rng = np.random.default_rng(seed)
    out = np.empty(resamples)
    block = max(1, min(resamples, _BOOTSTRAP_BLOCK // max(n, 2 * e.shape[0])))
    for first in range(0, resamples, block):
        k = min(block, resamples - first)
        idx = rng.integers(0, n, (k, n))  # (the same draws as k draws of n, one after another)
        if k >= _BOOTSTRAP_ROWS:
            sums = rows[idx[:, 0]]  # [k, P, 2]
            for j in range(1, n):
                sums += rows[idx[:, j]]
        else:  # (tens of thousands of episodes per ω0: the position loop would be long)
            sums = np.stack([rows[i].sum(axis=0) for i in idx])
        out[first : first + k] = hypervolumes_2d(sums / n, reference)
    return out


def expected_utility(preferences: Any, objectives: Any) -> float:
    """Expected utility of a preference-conditioned policy under the linear utility
    ``u_ω(J) = ω0·J_time + ω1·J_coverage``, uniform over the grid: the mean over the P grid
    values ω0 of ``ω0·J[p, 0] + (1 − ω0)·J[p, 1]``, with ``J`` ``[P, 2]`` the mean vector
    returns of the policy given ω0 (preferences ``[P]``). A preference outside [0, 1] or an
    objective that is not finite is one :class:`GatetraceError` (ω0 = 2 weighted J_coverage by
    −1, and a NaN gave a NaN utility, without a word)."""
    w = np.asarray(preferences, dtype=np.float64)
    j = np.asarray(objectives, dtype=np.float64)
    if w.ndim != 1 or j.shape != (w.size, 2) or w.size < 1:
        raise GatetraceError(
            f"expected utility needs preferences [P] and objectives [P, 2], got {w.shape} and "
            f"{j.shape}"
        )
    bad = w[~((w >= 0.0) & (w <= 1.0))]
    if bad.size:
        raise GatetraceError(f"a preference ω0 must be in [0, 1], got {float(bad[0])!r}")
    if not np.isfinite(j).all():
        raise GatetraceError("expected utility needs finite objectives")
    return float(np.mean(w * j[:, 0] + (1.0 - w) * j[:, 1]))


def _check_reference(reference: Any) -> tuple[float, float] | None:
    reference = plain(reference)
    if reference is None:
        return None
    vals = [plain(v) for v in reference] if isinstance(reference, Sequence | np.ndarray) else None
    if (
        vals is None
        or isinstance(reference, str | bytes)  # (b"\x01\x02" was the point (1, 2))
        or len(vals) != len(OBJECTIVES)
        or not all(is_number(v) and math.isfinite(v) for v in vals)
    ):
        raise GatetraceError(
            f"the reference point must be {len(OBJECTIVES)} finite numbers (J_time, "
            f"J_coverage), got {reference!r}"
        )
    return (float(vals[0]), float(vals[1]))


def _check_bootstrap(bootstrap: Any) -> int:
    bootstrap = plain(bootstrap)
    if not is_int(bootstrap) or not 0 <= bootstrap <= 100_000:
        raise GatetraceError(f"bootstrap must be an integer in [0, 100000], got {bootstrap!r}")
    return bootstrap


def _spearman(x: np.ndarray, y: np.ndarray) -> dict[str, float | None]:
    """Spearman's ρ and its two-sided p (scipy) over the grid; None where one side is constant
    or there are fewer than 3 points (2 give ±1 whatever the returns)."""
    from scipy.stats import spearmanr

    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return {"rho": None, "p": None}
    res = spearmanr(x, y)
    return {"rho": float(res.statistic), "p": float(res.pvalue)}


def _mean_se(x: np.ndarray) -> dict[str, float | None]:
    """Mean and standard error (ddof 1) over the last axis of one row of episodes."""
    n = x.shape[-1]
    se = float(np.std(x, ddof=1) / math.sqrt(n)) if n > 1 else None
    return {"mean": float(np.mean(x)), "se": se}


def front_measures(
    preferences: Any,
    objectives: Any,
    reference: Any,
    *,
    episode_objectives: Any = None,
    bootstrap: int = 1000,
    seed: int = 0,
) -> dict[str, Any]:
    """The measures over the grid, from the mean vector returns ``objectives`` ``[P, 2]`` at
    the ``preferences`` ``[P]`` (ω0): expected utility (:func:`expected_utility`), the
    non-dominated points, the hypervolume with respect to ``reference`` and Spearman's ρ of ω0
    with each objective over the grid. With the episodes' own returns ``episode_objectives``
    ``[P, E, 2]`` (episode e flown with the same seed at every ω0; finite, and their means
    over E the ``objectives``), also the standard error of
    the expected utility (of the episodes' means over the grid, which keeps the pairing) and
    a 95 % bootstrap interval of the hypervolume (``bootstrap`` resamples of the E episodes,
    the same ones at every ω0, drawn from ``seed``). A reference that no point exceeds in every
    objective (hypervolume 0), or one so far below the points that the hypervolume (or a
    resample's) overflows to infinity, is one :class:`GatetraceError`, as are preferences
    outside [0, 1] (as :func:`preference_grid`'s) and a bad ``bootstrap`` or ``seed``."""
    w = np.asarray(preferences, dtype=np.float64)
    j = np.asarray(objectives, dtype=np.float64)
    ref = _check_reference(reference)
    if ref is None:
        raise GatetraceError("front_measures needs a reference point")
    if w.ndim != 1 or w.size < 2:
        raise GatetraceError(f"a hypervolume needs at least 2 preferences, got {w.size}")
    # (ω0 = 2 weighted J_coverage by −1 without a word; a bad bootstrap or seed was numpy's error)
    preference_grid(list(preferences))
    bootstrap, seed = _check_bootstrap(bootstrap), check_seed(plain(seed))
    hv = hypervolume(j, ref)
    if hv == 0.0:
        raise GatetraceError(
            f"no mean vector return exceeds the reference point ({ref[0]:g}, {ref[1]:g}) in "
            "both objectives, so the hypervolume is 0 and compares nothing; give a lower "
            "reference"
        )
    if not math.isfinite(hv):  # (a reference such as −1e200 overflowed: inf and a nan interval)
        raise GatetraceError(_overflow(ref))
    front = pareto_front(j)
    out: dict[str, Any] = {
        "expected_utility": {"mean": expected_utility(w, j), "se": None},
        "hypervolume": hv,
        "hypervolume_ci95": None,
        "bootstrap": 0,
        "reference": list(ref),
        "non_dominated": [bool(f) for f in front],
        "rank_correlation": {k: _spearman(w, j[:, i]) for i, k in enumerate(OBJECTIVES)},
    }
    if episode_objectives is not None:
        e = np.asarray(episode_objectives, dtype=np.float64)
        if e.shape[:1] != (w.size,) or e.ndim != 3 or e.shape[2] != 2 or e.shape[1] < 1:
            raise GatetraceError(f"episode objectives must be [P, E, 2] with E ≥ 1, got {e.shape}")
        if not np.isfinite(e).all():  # (a NaN gave a NaN standard error, written as NaN)
            raise GatetraceError("episode objectives must be finite")
        # (another set of episodes gave an interval around another hypervolume, without a word)
        if not np.allclose(e.mean(axis=1), j, rtol=1e-9, atol=1e-9):
            p = int(np.flatnonzero(~np.isclose(e.mean(axis=1), j, 1e-9, 1e-9).all(axis=1))[0])
            raise GatetraceError(
                f"the episode objectives' means are not the objectives (at ω0 = {w[p]:g}: "
                f"{e[p].mean(axis=0).tolist()} against {j[p].tolist()}); give the episodes the "
                "means are of"
            )
        n = e.shape[1]
        per_episode = (w[:, None] * e[:, :, 0] + (1 - w[:, None]) * e[:, :, 1]).mean(axis=0)
        if n > 1:
            out["expected_utility"]["se"] = float(np.std(per_episode, ddof=1) / math.sqrt(n))
        if bootstrap and n > 1:
            hvs = bootstrap_hypervolumes(e, ref, bootstrap, seed)
            if not np.isfinite(hvs).all():  # (a resample's best means can be above the means')
                raise GatetraceError(_overflow(ref))
            lo, hi = np.quantile(hvs, [0.025, 0.975])
            out["hypervolume_ci95"] = [float(lo), float(hi)]
            out["bootstrap"] = int(bootstrap)
    return out


def _overflow(ref: tuple[float, float]) -> str:
    return (
        f"the hypervolume with respect to the reference point ({ref[0]:g}, {ref[1]:g}) is too "
        "large for a float (it overflows to infinity); give a reference nearer the returns"
    )


def fly_preferences(
    policy: torch.nn.Module,
    env_config: Any,
    prefs: list[float],
    episodes: int,
    *,
    deterministic: bool,
    seed: int,
    batch: int,
    progress: Progress | None,
    before_flying: Callable[[Any], None] | None = None,
) -> dict[str, Any]:
    """Fly episode e (seed ``seed + e``) at every ω0 of ``prefs``, the P × E drones in batches
    of ``batch`` side by side (settings as :func:`evaluate_preferences`'s, unchecked;
    ``before_flying`` as :func:`~gatetrace.trace.evaluate.fly_episodes`').

    Returns the episodes' own returns: ``components`` ``[P, E, 6]`` (as paid, order
    ``REWARD_COMPONENTS``), ``unweighted`` ``[P, E, 2]`` (time, coverage), ``outcomes``
    ``[P, E]``, ``objectives`` ``[P, E, 2]`` (J_time, J_coverage), and the env's ``max_steps``
    and ``distance_floor`` (:func:`distance_floor` over all the episodes)."""
    pref_of = np.repeat(np.asarray(prefs, dtype=np.float64), episodes)
    seed_of = seed + np.tile(np.arange(episodes, dtype=np.int64), len(prefs))
    floors: list[float] = []
    flown = fly_episodes(
        policy, env_config, seed_of, pref_of, deterministic=deterministic, batch=batch,
        progress=progress, on_reset=lambda drones: floors.append(distance_floor(drones)),
        before_flying=before_flying,
    )  # fmt: skip
    comps, unweighted, outcomes = flown["components"], flown["unweighted"], flown["outcomes"]
    shape = (len(prefs), episodes)
    comps, unweighted = comps.reshape(*shape, 6), unweighted.reshape(*shape, 2)
    shared = comps[:, :, [0, 3, 4, 5]].sum(axis=2)  # distance, success, collision, detour
    return {
        "components": comps,
        "unweighted": unweighted,
        "objectives": shared[:, :, None] + unweighted,
        "outcomes": outcomes.reshape(shape),
        "max_steps": flown["max_steps"],
        "distance_floor": min(0.0, *floors),
    }


def evaluate_preferences(
    policy: torch.nn.Module,
    env_config: Any = None,
    preferences: int | Sequence[float] | None = None,
    episodes: int = 50,
    *,
    reference: Sequence[float] | None = None,
    deterministic: bool = True,
    seed: int = EVAL_SEED,
    batch: int = 1024,
    bootstrap: int = 1000,
    progress: Progress | None = None,
    before_flying: Callable[[Any], None] | None = None,
) -> dict[str, Any]:
    """Evaluate ``policy`` over the preference simplex.

    Args:
        policy: a :class:`gatetrace.policy.GroupGatedPolicy` (forward and ``initial_state``).
        env_config: an ``EnvConfig``, preset name or dict; None: the default.
        preferences: the ω0 grid (:func:`preference_grid`; None: 0, 0.1, …, 1).
        episodes: episodes per preference; episode e starts from seed ``seed + e`` at every ω0.
        reference: the hypervolume's reference point (J_time, J_coverage); None:
            :func:`default_reference` of the env (its time limit and the episodes' least
            distance progress, :func:`distance_floor`).
        deterministic: the most likely action on each axis (True) or a sampled one (False; the
            draws depend on the episode's seed and step only, so they are paired too).
        seed: seed of the first episode (and of the bootstrap's resampling).
        batch: drones flown side by side (all preferences' episodes in one flat batch).
        bootstrap: resamples of the episodes for the hypervolume's interval (0: none).
        progress: called as ``progress(episodes finished, episodes in all)`` while flying.
        before_flying: called with the ``EnvConfig`` flown once everything is checked and
            before the env is made (:func:`~gatetrace.trace.evaluate.fly_episodes`).

    Returns:
        A JSON-ready dict: the settings, ``per_preference`` (per ω0: the success rate with its
        95 % Wilson interval and the outcome counts; mean and standard error of the
        scalarized return, of each objective, of the unweighted time and coverage returns
        and of each reward component as paid; the paired difference of each objective from
        the grid's first ω0, episode by episode, and the count of episodes whose objectives
        it changed) and the measures of :func:`front_measures`.
    """
    from gatetrace.env import OUTCOME_NAMES, OUTCOME_SUCCESS, REWARD_COMPONENTS

    prefs = preference_grid(preferences)
    episodes, batch, seed, deterministic, bootstrap = (
        plain(v) for v in (episodes, batch, seed, deterministic, bootstrap)
    )
    check_flights(episodes, batch, deterministic)
    _check_bootstrap(bootstrap)
    if len(prefs) * episodes > MAX_EPISODES:
        raise GatetraceError(
            f"{counted(len(prefs), 'preference')} × {counted(episodes, 'episode')} are more than "
            f"{MAX_EPISODES:,} episodes in all; give fewer"
        )
    check_seed(seed, episodes)
    ref = _check_reference(reference)
    flown = fly_preferences(
        policy, env_config, prefs, episodes, deterministic=deterministic, seed=seed,
        batch=batch, progress=progress, before_flying=before_flying,
    )  # fmt: skip
    comps, unw, outcomes = flown["components"], flown["unweighted"], flown["outcomes"]
    objectives = flown["objectives"]  # [P, E, 2]
    scalar = comps.sum(axis=2)
    source = "given" if ref is not None else "default"
    if ref is None:
        ref = default_reference(flown["max_steps"], flown["distance_floor"])
    rows = []
    for p, w0 in enumerate(prefs):
        counts = {n: int(np.sum(outcomes[p] == k)) for k, n in enumerate(OUTCOME_NAMES) if k}
        wins = counts[OUTCOME_NAMES[OUTCOME_SUCCESS]]
        rows.append({
            "omega": [w0, round(1.0 - w0, 12)],
            "success_rate": wins / episodes,
            "success_ci95": list(wilson_interval(wins, episodes)),
            "outcomes": counts,
            "scalarized": _mean_se(scalar[p]),
            "objectives": {k: _mean_se(objectives[p, :, i]) for i, k in enumerate(OBJECTIVES)},
            "unweighted": {k: _mean_se(unw[p, :, i]) for i, k in enumerate(OBJECTIVES)},
            "components": {k: _mean_se(comps[p, :, i]) for i, k in enumerate(REWARD_COMPONENTS)},
            # paired with the grid's first ω0: the same episodes, so what ω changed, and by how
            # much, without the spread between episodes
            "paired_difference": {
                k: _mean_se(objectives[p, :, i] - objectives[0, :, i])
                for i, k in enumerate(OBJECTIVES)
            },
            "episodes_changed": int(np.sum(np.any(
                np.abs(objectives[p] - objectives[0]) > 1e-9, axis=1
            ))),
        })  # fmt: skip
    means = objectives.mean(axis=1)
    measures = front_measures(
        prefs, means, ref, episode_objectives=objectives, bootstrap=bootstrap, seed=seed
    )
    for row, nd in zip(rows, measures.pop("non_dominated"), strict=True):
        row["non_dominated"] = nd
    w = np.asarray(prefs)
    measures["rank_correlation"].update({
        f"unweighted_{k}": _spearman(w, unw[:, :, i].mean(axis=1))
        for i, k in enumerate(OBJECTIVES)
    })  # fmt: skip
    return {
        "kind": RESULT_KIND,
        "version": 1,
        "episodes": episodes,
        "preferences": prefs,
        "actions": "most likely" if deterministic else "sampled",
        "seed": seed,
        "max_steps": flown["max_steps"],
        "distance_floor": flown["distance_floor"],
        "objectives": list(OBJECTIVES),
        "reward_components": list(REWARD_COMPONENTS),
        "reference_source": source,
        "utility": "linear, uniform over the grid",
        **measures,
        "per_preference": rows,
    }


def evaluate_model_preferences(
    model: str | os.PathLike[str],
    preferences: int | Sequence[float] | None = None,
    episodes: int = 50,
    *,
    env_config: Any = None,
    **options: Any,
) -> dict[str, Any]:
    """Load ``model`` (a model file, checkpoint or run folder) and :func:`evaluate_preferences`
    it; ``env_config`` None flies the env of the model's training run (its config.json)."""
    from gatetrace.train.checkpoint import load_policy, model_file

    model = Path(model)
    prefs = preference_grid(preferences)  # (before the model is read)
    file = model_file(model)  # (chosen once: the file read is the one whose env is checked)
    policy, _ = load_policy(file)
    check_urban_action_start(policy)  # (before the env is made)
    if env_config is None:
        env_config = run_env_config(model, file)
    started = time.perf_counter()
    result = evaluate_preferences(policy, env_config, prefs, episodes, **options)
    result["wall_s"] = round(time.perf_counter() - started, 3)
    result["model"] = model_name(model)
    return result


def _pm(stat: dict[str, float | None], fmt: str = "8.2f") -> str:
    se = stat["se"]
    return (
        f"{stat['mean']:{fmt}} ± {se:5.2f}" if se is not None else f"{stat['mean']:{fmt}}   ± –  "
    )


def front_table(result: dict[str, Any]) -> str:
    """The result as a plain-text table, one line per ω0, then the measures."""
    lines = [
        "   ω0  success   scalarized U(ω)      J_time        J_coverage    changed  front",
    ]
    for row in result["per_preference"]:
        lines.append(
            f"{row['omega'][0]:5.2f}  {row['success_rate']:6.1%}  {_pm(row['scalarized'])}  "
            f"{_pm(row['objectives']['time'])}  {_pm(row['objectives']['coverage'])}  "
            f"{row['episodes_changed']:7d}  {'*' if row['non_dominated'] else ''}"
        )
    eu = result["expected_utility"]
    ci = result["hypervolume_ci95"]
    hv = f"{result['hypervolume']:.1f}"
    if ci is not None:
        hv += f" (95 % bootstrap interval {ci[0]:.1f}–{ci[1]:.1f})"
    ref = result["reference"]
    corr = []
    for k in OBJECTIVES:
        rho = result["rank_correlation"][k]["rho"]
        corr.append(f"ρ(ω0, J_{k}) = " + ("undefined" if rho is None else f"{rho:+.2f}"))
    se = "" if eu["se"] is None else f" ± {eu['se']:.2f}"
    lines += [
        f"expected utility {eu['mean']:.2f}{se} (linear, uniform over "
        f"{counted(len(result['preferences']), 'preference')}); hypervolume {hv} w.r.t. "
        f"({ref[0]:g}, {ref[1]:g}); Spearman {', '.join(corr)}",
    ]
    return "\n".join(lines)


CSV_HEADER = ["omega0", "omega1", "episodes", "success_rate", "success_lo", "success_hi",
              "non_dominated", "scalarized", "scalarized_se"]  # fmt: skip


def _csv_columns(result: dict[str, Any]) -> list[str]:
    cols = list(CSV_HEADER)
    cols += [f"J_{k}{s}" for k in OBJECTIVES for s in ("", "_se")]
    cols += [f"unweighted_{k}{s}" for k in OBJECTIVES for s in ("", "_se")]
    cols += ["episodes_changed"]
    cols += [f"paired_difference_{k}{s}" for k in OBJECTIVES for s in ("", "_se")]
    cols += [f"{k}{s}" for k in result["reward_components"] for s in ("", "_se")]
    return cols


def front_csv(result: dict[str, Any]) -> str:
    """One CSV row per ω0: the success rate and the means (and standard errors) of the
    scalarized return, the objectives, the unweighted terms and the reward components."""

    def pair(s: dict[str, float | None]) -> list[Any]:
        return [repr(s["mean"]), "" if s["se"] is None else repr(s["se"])]

    def cells_of(row: dict[str, Any]) -> list[Any]:
        cells: list[Any] = [
            repr(row["omega"][0]), repr(row["omega"][1]), result["episodes"],
            repr(row["success_rate"]), *(repr(v) for v in row["success_ci95"]),
            int(row["non_dominated"]), *pair(row["scalarized"]),
        ]  # fmt: skip
        for part in ("objectives", "unweighted"):
            for k in OBJECTIVES:
                cells += pair(row[part][k])
        cells.append(row["episodes_changed"])
        for k in OBJECTIVES:
            cells += pair(row["paired_difference"][k])
        for k in result["reward_components"]:
            cells += pair(row["components"][k])
        return cells

    return csv_text(
        _csv_columns(result), (cells_of(r) for r in result["per_preference"]), cell=lambda v: v
    )


def dominated_outline(points: Any, reference: Any) -> np.ndarray:
    """``[m, 2]``: the polygon of the region that 2-D ``points`` dominate above ``reference``
    (maximization), from the reference up to the leftmost non-dominated point, along the
    front's staircase and down to the reference's level: its area is the hypervolume."""
    p, r = _points(points, reference)
    if p.shape[1] != 2:
        raise GatetraceError(f"the dominated region is drawn in 2-D, got {p.shape[1]} objectives")
    p = p[(p > r).all(axis=1)]
    inside = p[pareto_front(p)] if len(p) else p
    inside = inside[np.lexsort((-inside[:, 1], inside[:, 0]))] if len(inside) else inside
    outline = [r, [r[0], inside[0, 1]]] if len(inside) else [r]
    for k, (x, y) in enumerate(inside):
        below = inside[k + 1, 1] if k + 1 < len(inside) else r[1]
        outline += [[x, y], [x, below]]
    return np.asarray(outline, dtype=np.float64)


def plot_front(result: dict[str, Any], fmt: str = "png") -> bytes:
    """The figure of the front, as the bytes of a ``fmt`` picture: left, the mean vector
    returns (J_time, J_coverage) per ω0 with their standard errors, coloured by ω0, the
    non-dominated ones joined; right, the same with the reference point and the dominated
    region whose area is the hypervolume."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure  # outside pyplot: the user's backend is left alone

    rows = result["per_preference"]
    w0 = np.array([r["omega"][0] for r in rows])
    j = np.array([[r["objectives"][k]["mean"] for k in OBJECTIVES] for r in rows])
    se = np.array([[r["objectives"][k]["se"] or 0.0 for k in OBJECTIVES] for r in rows])
    nd = np.array([r["non_dominated"] for r in rows])
    ref = np.asarray(result["reference"])
    cmap, norm = colormaps["viridis"], Normalize(0.0, 1.0)
    fig = Figure(figsize=(10.5, 4.4), layout="constrained")
    axes = fig.subplots(1, 2)
    front = j[nd][np.argsort(j[nd][:, 0])]
    outline = dominated_outline(j, ref)
    for ax, whole in zip(axes, (False, True), strict=True):
        ax.errorbar(j[:, 0], j[:, 1], xerr=se[:, 0], yerr=se[:, 1], fmt="none",
                    ecolor="0.6", lw=0.8, zorder=1)  # fmt: skip
        ax.plot(front[:, 0], front[:, 1], "-", color="0.25", lw=1.2, zorder=2)
        # rings mark the non-dominated points (a front of one point has no line to draw)
        ax.scatter(front[:, 0], front[:, 1], s=140, facecolors="none", edgecolors="0.15",
                   linewidths=1.2, zorder=4, label="non-dominated")  # fmt: skip
        ax.scatter(j[:, 0], j[:, 1], c=cmap(norm(w0)), s=36, edgecolors="k", linewidths=0.5,
                   zorder=3)  # fmt: skip
        ax.set_xlabel("J_time (shared terms + unweighted time)")
        ax.set_ylabel("J_coverage (shared terms + unweighted coverage)")
        if whole:
            ax.fill(outline[:, 0], outline[:, 1], color="tab:blue", alpha=0.15,
                    label=f"hypervolume {result['hypervolume']:.1f}")  # fmt: skip
            ax.plot(*ref, "x", color="tab:red", ms=9, mew=2, label="reference point")
            ax.set_title("with the reference point", fontsize=10)
        else:
            ax.set_title("mean vector return per ω0 (± standard error)", fontsize=10)
        ax.legend(fontsize=8, loc="best")
        ax.grid(alpha=0.3)
    fig.colorbar(ScalarMappable(norm, cmap), ax=axes, label="ω0 (weight of the time term)")
    model = result.get("model")
    fig.suptitle(
        f"{model + ': ' if model else ''}expected utility {result['expected_utility']['mean']:.2f}"
        f", {counted(result['episodes'], 'episode')} per ω0",
        fontsize=11,
    )
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=110)
    return buf.getvalue()


def parse_preferences(text: str) -> list[float]:
    """``--preferences``: a count (``11``: 0, 0.1, …, 1) or comma-separated ω0 values."""
    parts = [t.strip() for t in str(text).split(",")]
    # (isdecimal, not isdigit: "²" is a digit that int() refuses, which crashed)
    if len(parts) == 1 and parts[0].isdecimal():
        return preference_grid(int(parts[0]))
    try:
        values = [float(t) for t in parts]
    except ValueError:
        raise GatetraceError(
            f"--preferences must be a count (11: ω0 = 0, 0.1, …, 1) or comma-separated ω0 values "
            f"in [0, 1], got {text!r}"
        ) from None
    return preference_grid(values)


def parse_reference(text: str) -> tuple[float, float]:
    """``--reference A,B``: the reference point (J_time, J_coverage), two finite numbers."""
    try:
        ref = _check_reference([float(t) for t in str(text).split(",")])
    except (ValueError, GatetraceError):
        ref = None
    if ref is None:
        raise GatetraceError(
            f"--reference must be two finite numbers A,B (J_time, J_coverage), got {text!r}"
        )
    return ref


def check_earlier_csv(path: str | os.PathLike[str]) -> None:
    """Refuse an existing CSV file at ``path`` that is not an earlier result's table (another
    file, which writing the table would replace); creates nothing."""
    path = Path(path)
    if not path.is_file():
        return
    try:
        with open(path, encoding="utf-8") as f:
            first = f.readline()
    except (OSError, UnicodeDecodeError):
        first = ""
    if not first.startswith(",".join(CSV_HEADER)):
        raise GatetraceError(
            f"{path} exists and is not an earlier preference evaluation's table, which --json "
            "would replace (the CSV goes beside the JSON); remove it or name another file"
        )
