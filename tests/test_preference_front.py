"""Multi-objective evaluation over the preference simplex: hypervolume, Pareto front, expected
utility, the paired batched flights and ``gatetrace evaluate --preferences``."""

from __future__ import annotations

import csv
import json
import re
from itertools import pairwise, permutations
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.env import env_preset
from gatetrace.errors import GatetraceError
from gatetrace.policy import GroupGatedPolicy, policy_preset
from gatetrace.trace.preferences import (
    PAST_BOUNDARY_M,
    default_reference,
    distance_floor,
    dominated_outline,
    evaluate_preferences,
    expected_utility,
    fly_preferences,
    front_measures,
    hypervolume,
    pareto_front,
    preference_grid,
)
from gatetrace.train.checkpoint import save_model

# 10 steps of 0.5 s; random corners, so that some episodes start out of coverage (the south-east
# corner) and some in it: the coverage term is paid on some steps and not on others
TINY = env_preset("small", time_limit_s=5.0, random_corners=True)


@pytest.fixture(scope="module")
def policy() -> GroupGatedPolicy:
    torch.manual_seed(0)
    return GroupGatedPolicy(policy_preset("cpu"))


class _Blind(torch.nn.Module):
    """The policy with its preference entries (13–14) fixed at 0.5: blind to ω."""

    def __init__(self, inner: GroupGatedPolicy) -> None:
        super().__init__()
        self.inner, self.config = inner, inner.config

    def initial_state(self, n: int):
        return self.inner.initial_state(n)

    def forward(self, obs, state, start):
        obs = obs.clone()
        obs[:, 13:15] = 0.5
        return self.inner(obs, state, start)


# ---------------------------------------------------------------- hypervolume, by hand


def test_hypervolume_of_hand_worked_sets() -> None:
    # a staircase: [0,3]×[0,1] ∪ [0,2]×[0,2] ∪ [0,1]×[0,3] = 3 + 2 + 1
    assert hypervolume([[3, 1], [2, 2], [1, 3]], [0, 0]) == 6.0
    assert hypervolume([[2, 3]], [-1, 1]) == 6.0  # one box: 3 × 2
    assert hypervolume([[5.0]], [1.5]) == 3.5  # 1-D: a length
    # 3-D, by inclusion–exclusion: three boxes of 2, pairwise overlaps of 1, a common 1
    assert hypervolume([[2, 1, 1], [1, 2, 1], [1, 1, 2]], [0, 0, 0]) == 4.0
    # 3-D: a box of 2×2×1 and one of 1×1×3 overlapping in 1×1×1: 4 + 3 − 1
    assert hypervolume([[2, 2, 1], [1, 1, 3]], [0, 0, 0]) == 6.0
    assert hypervolume(np.empty((0, 2)), [0, 0]) == 0.0


def test_a_dominated_point_or_one_not_beyond_the_reference_adds_nothing() -> None:
    base = [[3, 1], [2, 2], [1, 3]]
    for extra in ([1, 1], [2, 2], [0, 5], [5, 0], [-1, 9]):  # dominated, equal, on/below ref
        assert hypervolume([*base, extra], [0, 0]) == 6.0, extra
    assert hypervolume([*base, [2.5, 2.5]], [0, 0]) > 6.0  # (a point beyond the front adds)
    assert hypervolume([[-1, 5], [5, -1]], [0, 0]) == 0.0  # none exceeds it in both


def test_the_slicing_filters_the_front_once(monkeypatch: pytest.MonkeyPatch) -> None:
    # O(n^(d−1) log n) as documented: the quadratic Pareto filter ran in every slice (O(n^d):
    # 400 points in 3-D took 18 times as long as 200, not 4)
    import gatetrace.trace.preferences as prefs

    calls: list[int] = []
    real = prefs.pareto_front

    def counted_front(points):
        calls.append(len(points))
        return real(points)

    monkeypatch.setattr(prefs, "pareto_front", counted_front)
    x = np.abs(np.random.default_rng(0).normal(size=(40, 4)))
    p = x / np.linalg.norm(x, axis=1, keepdims=True)  # a concave front, all non-dominated
    hv = hypervolume(p, np.zeros(4))
    assert calls == [40]
    moocore = pytest.importorskip("moocore")
    assert hv == pytest.approx(float(moocore.hypervolume(-p, ref=np.zeros(4))), rel=1e-12)


def test_pareto_front_by_hand() -> None:
    pts = [[3, 1], [2, 2], [1, 1], [1, 3], [2, 2], [3, 0]]
    assert pareto_front(pts).tolist() == [True, True, False, True, True, False]
    assert pareto_front([[1, 1]]).tolist() == [True]


def test_bad_points_are_one_error() -> None:
    with pytest.raises(GatetraceError, match="points"):
        hypervolume([[1, 2, 3]], [0, 0])
    with pytest.raises(GatetraceError, match="finite"):
        hypervolume([[1, np.nan]], [0, 0])
    # a NaN compares false with everything: it was kept on the front (and dominated nothing)
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(GatetraceError, match=r"Pareto front needs finite points.*point 0"):
            pareto_front([[bad, 1.0], [0.0, 0.0], [1.0, 1.0]])


# ---------------------------------------------------------------- hypervolume, properties

_coord = st.floats(0.0, 1.0, allow_nan=False, width=32)


def _sets(d: int, min_size: int = 1):
    return st.lists(st.lists(_coord, min_size=d, max_size=d), min_size=min_size, max_size=7)


@given(st.sampled_from([2, 3, 4]).flatmap(lambda d: st.tuples(_sets(d), _sets(d))))
def test_hypervolume_grows_with_added_points_and_ignores_their_order(sets) -> None:
    a, b = sets
    ref = np.zeros(len(a[0]))
    hv_a = hypervolume(a, ref)
    assert hv_a >= 0.0
    assert hypervolume(a + b, ref) >= hv_a - 1e-12
    assert hypervolume(a + b, ref) >= hypervolume(b, ref) - 1e-12
    for perm in list(permutations(range(len(a))))[:6]:
        assert hypervolume([a[i] for i in perm], ref) == pytest.approx(hv_a, abs=1e-12)
    # never above the box of the coordinate-wise best point
    assert hv_a <= np.prod(np.max(a, axis=0)) + 1e-12


@given(st.sampled_from([2, 3, 4]).flatmap(_sets))
def test_the_front_holds_the_whole_hypervolume_and_dominates_the_rest(points) -> None:
    p = np.asarray(points)
    front = pareto_front(p)
    ref = np.zeros(p.shape[1])
    assert front.any()
    assert hypervolume(p[front], ref) == pytest.approx(hypervolume(p, ref), abs=1e-12)
    q = p[front]
    for x in p[~front]:  # every point left out is dominated by one on the front
        assert ((q >= x).all(axis=1) & (q > x).any(axis=1)).any()
    for i, x in enumerate(q):  # and none on it by another
        others = np.delete(q, i, axis=0)
        assert not ((others >= x).all(axis=1) & (others > x).any(axis=1)).any()


@given(_sets(2, min_size=0), st.tuples(_coord, _coord))
def test_the_drawn_dominated_region_has_the_hypervolume_as_its_area(points, ref) -> None:
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2) * 2 - 0.5  # (some below ref)
    poly = dominated_outline(p, ref)
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))  # shoelace
    assert area == pytest.approx(hypervolume(p, ref), abs=1e-9)


@given(st.sampled_from([2, 3]).flatmap(_sets), st.integers(0, 2**31))
def test_hypervolume_equals_a_monte_carlo_estimate(points, seed: int) -> None:
    p = np.asarray(points)
    box = p.max(axis=0)
    if (box <= 0).any():
        assert hypervolume(p, np.zeros(p.shape[1])) == 0.0
        return
    n = 20_000
    u = np.random.default_rng(seed).uniform(size=(n, p.shape[1])) * box
    hit = (u[:, None, :] < p[None, :, :]).all(axis=2).any(axis=1)
    frac = hit.mean()
    se = np.sqrt(max(frac * (1 - frac), 1.0 / n) / n)
    assert abs(hypervolume(p, np.zeros(p.shape[1])) / np.prod(box) - frac) <= 5 * se


@given(st.sampled_from([2, 3, 5]).flatmap(_sets))
def test_hypervolume_equals_moocore(points) -> None:
    moocore = pytest.importorskip("moocore")
    p = np.asarray(points) - 0.25  # (some points below the reference in some objective)
    ref = np.zeros(p.shape[1])
    keep = (p > ref).all(axis=1)
    want = float(moocore.hypervolume(-p[keep], ref=-ref)) if keep.any() else 0.0
    assert hypervolume(p, ref) == pytest.approx(want, rel=1e-9, abs=1e-12)


# ---------------------------------------------------------------- expected utility, measures


def test_expected_utility_by_hand() -> None:
    # u = ω0·J_time + ω1·J_coverage: 0·1 + 1·2 = 2, 0.5·3 + 0.5·5 = 4, 1·7 + 0·0 = 7
    assert expected_utility([0.0, 0.5, 1.0], [[1, 2], [3, 5], [7, 0]]) == pytest.approx(13 / 3)
    with pytest.raises(GatetraceError, match="objectives"):
        expected_utility([0.0, 1.0], [[1, 2]])
    # (ω0 = 2 gave 2·J_time − J_coverage, a NaN a NaN utility, without a word)
    for w, needle in [([2.0, 0.0], r"ω0 must be in \[0, 1\], got 2.0"),
                      ([np.nan, 0.0], r"ω0 must be in \[0, 1\], got nan"),
                      ([-0.5, 0.0], r"ω0 must be in \[0, 1\], got -0.5")]:  # fmt: skip
        with pytest.raises(GatetraceError, match=needle):
            expected_utility(w, [[1, 2], [3, 4]])
    with pytest.raises(GatetraceError, match="finite objectives"):
        expected_utility([0.0, 1.0], [[np.nan, 2], [3, 4]])


def test_front_measures_by_hand() -> None:
    w = [0.0, 0.5, 1.0]
    j = [[1.0, 3.0], [2.0, 2.0], [1.5, 1.5]]  # the last is dominated by the middle one
    m = front_measures(w, j, (0.0, 0.0))
    assert m["non_dominated"] == [True, True, False]
    assert m["hypervolume"] == pytest.approx(1 * 3 + 1 * 2)  # [0,1]×[0,3] ∪ [0,2]×[0,2]
    assert m["expected_utility"]["mean"] == pytest.approx((3.0 + 2.0 + 1.5) / 3)
    assert m["rank_correlation"]["time"]["rho"] == pytest.approx(0.5)
    assert m["rank_correlation"]["coverage"]["rho"] == pytest.approx(-1.0)
    two = front_measures([0.0, 1.0], [[1.0, 2.0], [2.0, 1.0]], (0.0, 0.0))
    assert two["rank_correlation"]["time"] == {"rho": None, "p": None}  # (2 points give ±1)
    # episodes paired across ω: the utility's standard error is of the episodes' grid means
    e = np.array([[[0, 2], [2, 4]], [[1, 1], [3, 3]], [[1, 1], [2, 2]]], dtype=float)
    m = front_measures(w, e.mean(axis=1), (0.0, 0.0), episode_objectives=e, bootstrap=200)
    per_episode = [(2 + 1 + 1) / 3, (4 + 3 + 2) / 3]
    assert m["expected_utility"]["se"] == pytest.approx(np.std(per_episode, ddof=1) / np.sqrt(2))
    lo, hi = m["hypervolume_ci95"]
    assert lo <= m["hypervolume"] <= hi and m["bootstrap"] == 200


def test_a_reference_that_no_point_exceeds_is_refused() -> None:
    with pytest.raises(GatetraceError, match=r"hypervolume is 0.*lower reference"):
        front_measures([0.0, 1.0], [[1, 2], [2, 1]], (1.0, 5.0))
    with pytest.raises(GatetraceError, match="at least 2 preferences"):
        front_measures([0.5], [[1, 2]], (0.0, 0.0))
    # one so far below that the area overflows: it gave an infinite hypervolume, a nan interval
    with pytest.raises(GatetraceError, match=r"\(-1e\+200, -1e\+200\) is too large"):
        front_measures([0.0, 1.0], [[1, 2], [2, 1]], (-1e200, -1e200))
    # the means' hypervolume is 1e308, finite; that of the resample of the first episode twice
    # is 2.25e308, too large
    e = np.array([[[5e153, 5e153], [-5e153, -5e153]]] * 2)
    with pytest.raises(GatetraceError, match="overflows"):
        front_measures([0.0, 1.0], e.mean(axis=1), (-1e154, -1e154), episode_objectives=e)


def test_front_measures_refuses_bad_settings() -> None:
    j, ref = [[1.0, 2.0], [2.0, 1.0]], (0.0, 0.0)
    e = np.ones((2, 3, 2))
    for kwargs, needle in [
        ({"preferences": [0.0, 2.0]}, r"ω0 must be in \[0, 1\], got 2.0"),  # (U: 2·J_t − J_c)
        ({"preferences": [0.0, float("nan")]}, r"ω0 must be in \[0, 1\]"),
        ({"bootstrap": -1}, r"bootstrap must be an integer in \[0, 100000\], got -1"),
        ({"bootstrap": 2.5}, "bootstrap must be an integer"),
        ({"seed": -1}, "seed must be an integer ≥ 0, got -1"),
    ]:  # fmt: skip
        args = {"preferences": [0.0, 1.0], "episode_objectives": e, **kwargs}
        with pytest.raises(GatetraceError, match=needle):
            front_measures(objectives=j, reference=ref, **args)
    # (episodes whose means are j: those of other means are refused, below)
    e = np.repeat(np.asarray(j)[:, None, :], 3, axis=1)
    assert front_measures([0, 1], j, ref, episode_objectives=e, bootstrap=np.int64(5))["bootstrap"]


def test_front_measures_refuses_episodes_that_are_not_those_of_the_means() -> None:
    j, ref = [[1.0, 2.0], [2.0, 1.0]], (0.0, 0.0)
    e = np.array([[[0.0, 2.0], [2.0, 2.0]], [[2.0, 0.0], [2.0, 2.0]]])  # means (1, 2), (2, 1)
    assert front_measures([0, 1], j, ref, episode_objectives=e, bootstrap=20)["bootstrap"] == 20
    nan = e.copy()
    nan[0, 0, 0] = np.nan
    for bad, kwargs, needle in [
        # (a NaN gave a NaN standard error; no episodes, no word; the episodes of other means
        # an interval, [2500, 2500], around another hypervolume than the means' 3)
        (nan, {"bootstrap": 0}, "episode objectives must be finite"),
        (np.ones((2, 0, 2)), {}, r"\[P, E, 2\] with E ≥ 1, got \(2, 0, 2\)"),
        (e * 50, {}, r"means are not the objectives \(at ω0 = 0: \[50.0, 100.0\] against"),
    ]:  # fmt: skip
        with pytest.raises(GatetraceError, match=needle):
            front_measures([0, 1], j, ref, episode_objectives=bad, **kwargs)


def test_preference_grid_and_its_errors() -> None:
    assert preference_grid(None) == [round(0.1 * i, 12) for i in range(11)]
    assert preference_grid(3) == [0.0, 0.5, 1.0]
    assert preference_grid(np.array([0.2, 0.2])) == [0.2, 0.2]
    for bad, needle in [
        (1, "2 to 1001 values"), ([0.5], "2 to 1001 values"), ([0.1, 1.5], r"\[0, 1\], got 1.5"),
        ([0.1, -0.0001], r"\[0, 1\]"), ([0.1, float("nan")], r"\[0, 1\]"), ("0,1", "count"),
        ([True, 0.5], r"\[0, 1\], got True"),
    ]:  # fmt: skip
        with pytest.raises(GatetraceError, match=needle):
            preference_grid(bad)


def test_the_docs_give_the_grid_sizes_the_code_takes() -> None:
    """docs/traces.md said "a count n ≥ 2" of `--preferences`, and named no upper bound,
    which a grid of 1,002 meets as one error."""
    from gatetrace.trace.preferences import MAX_PREFERENCES

    page = (Path(__file__).resolve().parents[1] / "docs" / "traces.md").read_text("utf-8")
    sizes = re.findall(r"`--preferences` \(a count n from (\d+) to ([\d,]+):", page)
    assert [(int(lo), int(hi.replace(",", ""))) for lo, hi in sizes] == [(2, MAX_PREFERENCES)]
    preference_grid(MAX_PREFERENCES)
    with pytest.raises(GatetraceError, match=f"2 to {MAX_PREFERENCES} values"):
        preference_grid(MAX_PREFERENCES + 1)


def test_default_reference_from_the_reward_bounds() -> None:
    # collide (−10) after paying the objective's 0.01 and the full detour 0.1 on every step,
    # the least distance progress added, rounded down to a whole number
    assert default_reference(600) == (-76.0, -76.0)
    assert default_reference(10) == (-12.0, -12.0)  # (−11.1)
    assert default_reference(600, -1.73) == (-78.0, -78.0)  # (−77.73)
    assert default_reference(np.int64(10), np.float64(-0.5)) == (-12.0, -12.0)
    # (NaN was a ValueError from math.floor; 0 steps or a positive floor no bound)
    for args, needle in [
        ((600, float("nan")), r"distance floor must be a finite number ≤ 0 .*got nan"),
        ((600, 3.0), r"distance floor must be a finite number ≤ 0"),
        ((0,), r"max_steps must be a whole number ≥ 1, got 0"),
        ((2.5,), "max_steps must be a whole number"),
        ((True,), "max_steps must be a whole number"),
    ]:  # fmt: skip
        with pytest.raises(GatetraceError, match=needle):
            default_reference(*args)


def test_distance_floor_by_hand() -> None:
    from types import SimpleNamespace

    city = SimpleNamespace(size_m=100.0, ceiling_m=50.0)
    # target (90, 90, 25): the farthest corner is (90, 90, 25) away on the axes, each widened by
    # the most a drone can end past the boundary (δ)
    d = PAST_BOUNDARY_M
    far = np.sqrt(2 * (90 + d) ** 2 + (25 + d) ** 2)
    one = SimpleNamespace(city=city, target=[[90.0, 90.0, 25.0]], dprev=[80.0], d0=[80.0])
    assert distance_floor(one) == pytest.approx(100 * (80 - far) / 80, rel=1e-14)
    # a start within a step of the target: d0 is the longest step, 7.5 m
    two = SimpleNamespace(city=city, target=[[90, 90, 25], [10, 10, 25]], dprev=[80, 5],
                          d0=[80, 7.5])  # fmt: skip
    assert distance_floor(two) == pytest.approx(100 * (5 - far) / 7.5, rel=1e-14)


@pytest.mark.parametrize("start", ["se", "ne"])
def test_a_drone_leaving_at_the_farthest_corner_scores_no_less_than_the_floor(start) -> None:
    # a drone that leaves the flight volume stops 1 µm past its boundary (the move kernel), so
    # one leaving at the corner farthest from its target ends farther than that corner: it
    # scored 5.5e-7 (start se) below the floor, which only the default reference's rounding to
    # a whole number (0.27 on the default env) absorbed; the floor itself now bounds it
    from gatetrace.env.core import DroneBatch

    cfg = env_preset("small", start_corner=start, target_corner="sw")
    b = DroneBatch(1, cfg)
    b.reset_rows(np.arange(1), pref=np.array([0.5]))
    floor = distance_floor(b)
    size, ceiling, t = b.city.size_m, b.city.ceiling_m, b.target[0]
    far = np.array([size, size, ceiling if t[2] < ceiling / 2 else 0.0])  # (target: south-west)
    sign = np.sign(far - t)
    # half a step short of the corner on every axis, no wind: the step leaves at the corner
    b.pos[0] = far - sign * cfg.v_max_mps * cfg.dt_s / 2
    b.wind_local[:] = 0.0
    b.step_all((1 + sign).astype(np.int64)[None])
    assert b.collided[0]
    # the episode's whole distance return (the step telescopes from the start) is above the floor
    assert b.comps[0, 0] >= floor
    assert b.comps[0, 0] - floor < 1e-6  # (and the floor is tight: this drone nearly meets it)
    past = sign * (b.pos[0] - far)
    assert (past > 0).all() and (past <= PAST_BOUNDARY_M).all()  # (the kernel's 1 µm, per axis)


def test_no_episode_scores_below_the_default_reference(policy: GroupGatedPolicy) -> None:
    # sampled actions of an untrained policy: crashes, flights away from the target
    f = fly_preferences(policy, env_preset("small", time_limit_s=20.0, random_corners=True),
                        [0.0, 0.5, 1.0], 24, deterministic=False, seed=5, batch=1024,
                        progress=None)  # fmt: skip
    ref = default_reference(f["max_steps"], f["distance_floor"])
    assert f["distance_floor"] < 0
    assert (f["objectives"] > np.asarray(ref)).all()
    assert (f["components"][:, :, 0] >= f["distance_floor"]).all()


# ---------------------------------------------------------------- flights


class _North(torch.nn.Module):
    """Flies north (action (0, +1, 0)) whatever it sees."""

    def initial_state(self, n: int) -> torch.Tensor:
        return torch.zeros(n)

    def forward(self, obs, state, start):
        from types import SimpleNamespace

        logits = torch.zeros(len(obs), 3, 3)
        logits[:, 0, 1] = logits[:, 1, 2] = logits[:, 2, 1] = 1.0
        return SimpleNamespace(state=state, logits=logits)


def test_on_the_default_scene_the_west_edge_is_covered_and_counted() -> None:
    # the docs' one-point front (no coverage on the policies' diagonal route) is the route's, not
    # the evaluation's: flown north from the south-west start along the west edge, a drone is
    # in the west tower's coverage, and J_coverage is spared those steps
    f = fly_preferences(_North(), None, [0.0, 1.0], 1, deterministic=True, seed=1_000_000,
                        batch=8, progress=None)  # fmt: skip
    steps, out_of_coverage = -f["unweighted"][..., 0] / 0.01, -f["unweighted"][..., 1] / 0.01
    assert (out_of_coverage < steps - 10).all()  # (49 steps, 34 of them covered)
    assert (f["objectives"][..., 1] > f["objectives"][..., 0]).all()


def test_evaluation_is_paired_deterministic_and_consistent(policy: GroupGatedPolicy) -> None:
    seen: list[tuple[int, int]] = []
    kw = {"seed": 7, "bootstrap": 50, "progress": lambda d, t: seen.append((d, t))}
    res = evaluate_preferences(policy, TINY, [0.0, 0.3, 1.0, 0.3], 4, **kw)
    assert seen[-1] == (16, 16) and all(a[0] <= b[0] for a, b in pairwise(seen))
    rows = res["per_preference"]
    assert rows[1] == rows[3]  # the same ω0 twice: the same episodes, the same results
    assert res == evaluate_preferences(policy, TINY, [0.0, 0.3, 1.0, 0.3], 4, **kw)
    # batched otherwise (a batch of 3 splits a preference's episodes): the same episodes
    assert res == evaluate_preferences(policy, TINY, [0.0, 0.3, 1.0, 0.3], 4, batch=3, **kw)
    for row in rows:
        w0, w1 = row["omega"]
        j = row["objectives"]
        # the scalarized return is ω·J, and the paid time term ω0 × the unweighted one
        assert row["scalarized"]["mean"] == pytest.approx(
            w0 * j["time"]["mean"] + w1 * j["coverage"]["mean"], abs=1e-9
        )
        assert row["components"]["time"]["mean"] == pytest.approx(
            w0 * row["unweighted"]["time"]["mean"], abs=1e-12
        )
        assert row["components"]["coverage"]["mean"] == pytest.approx(
            w1 * row["unweighted"]["coverage"]["mean"], abs=1e-12
        )
        assert row["unweighted"]["time"]["mean"] <= -0.01  # (at least one step)
        assert sum(row["outcomes"].values()) == 4
        # the paired difference from the first ω0: the difference of the means
        for k in ("time", "coverage"):
            assert row["paired_difference"][k]["mean"] == pytest.approx(
                j[k]["mean"] - rows[0]["objectives"][k]["mean"], abs=1e-9
            )
    # (the test flies steps in coverage and out of it)
    assert any(
        row["unweighted"]["time"]["mean"] < row["unweighted"]["coverage"]["mean"] < 0
        for row in rows
    )
    assert rows[0]["episodes_changed"] == 0
    assert 0 < max(r["episodes_changed"] for r in rows) <= 4  # this policy does follow ω
    eu = np.mean([r["scalarized"]["mean"] for r in rows])
    assert res["expected_utility"]["mean"] == pytest.approx(eu)
    assert res["reference"] == list(default_reference(10, res["distance_floor"]))
    assert res["reference_source"] == "default"
    assert json.loads(json.dumps(res)) == res


def test_an_omega_blind_policy_flies_the_same_episodes_at_every_omega(
    policy: GroupGatedPolicy,
) -> None:
    # the episodes are paired: only ω differs, so a policy that does not see ω flies each
    # episode the same at every ω0, and its objectives do not move with ω
    res = evaluate_preferences(_Blind(policy), TINY, 3, 5, seed=11, bootstrap=0)
    rows = res["per_preference"]
    for row in rows[1:]:
        for part in ("objectives", "unweighted"):
            assert row[part] == rows[0][part]
        assert row["outcomes"] == rows[0]["outcomes"]
        assert row["episodes_changed"] == 0
        assert row["paired_difference"]["time"] == {"mean": 0.0, "se": 0.0}
        for k in ("distance", "success", "collision", "detour"):
            assert row["components"][k] == rows[0]["components"][k]
    assert res["rank_correlation"]["time"] == {"rho": None, "p": None}  # constant: undefined
    # another seed flies other episodes
    other = evaluate_preferences(_Blind(policy), TINY, 3, 5, seed=12, bootstrap=0)
    assert other["per_preference"][0]["objectives"] != rows[0]["objectives"]


def test_the_plain_evaluation_flies_the_same_episodes_and_reports_progress(
    policy: GroupGatedPolicy, capsys: pytest.CaptureFixture[str]
) -> None:
    from gatetrace.commands.analysis import _progress_printer
    from gatetrace.trace.evaluate import evaluate_policy

    # one flight loop for both: `evaluate --preference 0.3` counts the outcomes of the grid's
    # ω0 = 0.3 on the same seeds, and reports its progress as --preferences does
    for greedy in (True, False):
        seen: list[tuple[int, int]] = []
        kw = {"seed": 7, "deterministic": greedy}
        grid = evaluate_preferences(policy, TINY, [0.0, 0.3], 6, bootstrap=0, **kw)

        def note(done: int, total: int, seen=seen) -> None:
            seen.append((done, total))

        one = evaluate_policy(policy, TINY, 6, preference=0.3, batch=4, progress=note, **kw)
        assert one["outcomes"] == grid["per_preference"][1]["outcomes"]
        assert seen[-1] == (6, 6) and all(a[0] <= b[0] for a, b in pairwise(seen))
    progress = _progress_printer(every_s=0.0)
    progress(3, 10)
    progress(10, 10)  # (not at the end)
    err = capsys.readouterr().err
    assert err.startswith("flown 3 of 10 episodes (") and err.count("flown") == 1


def test_sampled_actions_are_paired_and_reproducible(policy: GroupGatedPolicy) -> None:
    a = evaluate_preferences(policy, TINY, [0.4, 0.4], 3, deterministic=False, bootstrap=0)
    assert a["per_preference"][0] == a["per_preference"][1]
    assert a == evaluate_preferences(policy, TINY, [0.4, 0.4], 3, deterministic=False, bootstrap=0)
    assert a["actions"] == "sampled"


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"episodes": 0}, r"episodes must be an integer in \[1, 1000000\], got 0"),
        ({"episodes": True}, "episodes must be an integer"),
        ({"batch": 0}, "batch must be a positive integer"),
        ({"bootstrap": -1}, "bootstrap must be an integer"),
        ({"reference": (1.0,)}, "reference point must be 2 finite numbers"),
        ({"reference": (1.0, float("inf"))}, "reference point must be 2 finite numbers"),
        ({"reference": "1,2"}, "reference point must be 2 finite numbers"),
        ({"reference": b"\x01\x02"}, "reference point must be 2 finite numbers"),
        ({"preferences": [0.0, 2.0]}, r"ω0 must be in \[0, 1\], got 2.0"),
        ({"seed": -1}, "seed must be an integer ≥ 0"),
        ({"preferences": 11, "episodes": 100_000}, "more than 1,000,000 episodes in all"),
    ],
)
def test_bad_settings_are_one_error(policy: GroupGatedPolicy, kwargs, needle) -> None:
    args = {"preferences": 2, "episodes": 1, **kwargs}
    with pytest.raises(GatetraceError, match=needle):
        evaluate_preferences(policy, TINY, **args)


# ---------------------------------------------------------------- the command


@pytest.fixture()
def model(policy: GroupGatedPolicy, tmp_path: Path) -> Path:
    """A run folder whose env is the tiny one (what the command flies without --env)."""
    run = tmp_path / "run"
    save_model(run / "model.safetensors", policy)
    env = {"preset": "small", "overrides": {"time_limit_s": 5.0, "random_corners": True}}
    (run / "config.json").write_text(json.dumps({"env": env}))
    return run


def test_cli_prints_the_table_and_writes_json_csv_and_figure(model: Path, tmp_path: Path) -> None:
    from gatetrace.cli import main

    out, fig = tmp_path / "front.json", tmp_path / "front.png"
    args = ["evaluate", str(model), "--preferences", "0,0.5,1", "--episodes",
            "2", "--json", str(out), "--plot", str(fig), "--reference", "-30,-30"]  # fmt: skip
    assert main(args) == 0
    res = json.loads(out.read_text())
    assert res["kind"] == "preference_front" and res["preferences"] == [0.0, 0.5, 1.0]
    assert res["reference"] == [-30.0, -30.0] and res["reference_source"] == "given"
    with open(tmp_path / "front.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [float(r["omega0"]) for r in table] == [0.0, 0.5, 1.0]
    for r, row in zip(table, res["per_preference"], strict=True):
        assert float(r["J_time"]) == row["objectives"]["time"]["mean"]
        assert int(r["non_dominated"]) == row["non_dominated"]
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(args) == 0  # an earlier result is replaced
    # a plain evaluation over it removes the preference table it replaces (it stayed, stale)
    assert main(["evaluate", str(model), "--episodes", "2", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["episodes"] == 2
    assert not (tmp_path / "front.csv").exists()
    # … but not a CSV of other content beside a preference result
    assert main(args) == 0 and (tmp_path / "front.csv").is_file()
    (tmp_path / "front.csv").write_text("mine\n")
    assert main(["evaluate", str(model), "--episodes", "2", "--json", str(out)]) == 0
    assert (tmp_path / "front.csv").read_text() == "mine\n"


@pytest.mark.parametrize("fails", ["the second file's temporary", "the third file's rename"])
def test_cli_writes_the_json_csv_and_figure_as_one_set_or_none(
    model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fails: str
) -> None:
    # each file was written atomically, but one after another: a failure after the JSON left
    # the new JSON beside the old CSV and figure (of another run)
    import contextlib

    import gatetrace._io
    from gatetrace.cli import main

    out, fig = tmp_path / "out" / "front.json", tmp_path / "out" / "front.png"
    args = ["evaluate", str(model), "--preferences", "0,1", "--episodes", "1", "--json",
            str(out), "--plot", str(fig), "--reference", "-30,-30"]  # fmt: skip
    assert main(args) == 0
    files = (out, out.with_suffix(".csv"), fig)
    old = [p.read_bytes() for p in files]
    calls = []
    atomic_path = gatetrace._io.atomic_path

    @contextlib.contextmanager
    def failing(target):  # every file goes through atomic_path; one of them fails
        calls.append(target)
        if fails.startswith("the second") and len(calls) == 2:
            raise OSError("injected: no temporary")
        with atomic_path(target) as tmp:
            yield tmp
            if len(calls) == 3:  # (written, not yet renamed)
                raise OSError("injected: no rename")

    monkeypatch.setattr(gatetrace._io, "atomic_path", failing)
    assert main([*args[:3], "0,0.5,1", *args[4:]]) != 0  # another grid: other contents
    assert len(calls) == (2 if fails.startswith("the second") else 3)
    assert [p.read_bytes() for p in files] == old  # the old set, whole
    assert sorted(p.name for p in out.parent.iterdir()) == sorted(p.name for p in files)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.one_of(st.none(), st.binary(max_size=20)), min_size=1, max_size=4),
    st.integers(0, 9),
    st.sampled_from(["temporary", "write", "rename"]),
)
def test_a_set_of_files_is_written_whole_or_not_at_all(
    old: list[bytes | None], at: int, where: str
) -> None:
    # whatever file of the set fails, and wherever: every target holds its old bytes (or is
    # still absent), no temporary remains; without a failure every target holds its new bytes
    import contextlib
    import tempfile

    import gatetrace._io
    import gatetrace.commands.analysis as commands

    with tempfile.TemporaryDirectory() as folder, pytest.MonkeyPatch.context() as mp:
        targets = [Path(folder) / f"f{i}.out" for i in range(len(old))]
        for t, data in zip(targets, old, strict=True):
            if data is not None:
                t.write_bytes(data)
        new = [b"new %d" % i for i in range(len(old))]
        calls: list[Path] = []
        atomic_path, write = gatetrace._io.atomic_path, commands._write_file

        @contextlib.contextmanager
        def failing(target):
            calls.append(target)
            if where == "temporary" and len(calls) == at + 1:
                raise OSError("injected")
            with atomic_path(target) as tmp:
                yield tmp
                if where == "rename" and len(calls) == at + 1:
                    raise OSError("injected")

        writes: list[Path] = []

        def failing_write(path: Path, data: bytes) -> None:
            writes.append(path)
            if where == "write" and len(writes) == at + 1:
                raise OSError("injected")
            write(path, data)

        mp.setattr(gatetrace._io, "atomic_path", failing)
        mp.setattr(commands, "_write_file", failing_write)
        fails = at < len(old)
        if fails:
            with pytest.raises(OSError, match="injected"):
                commands._write_together(list(zip(targets, new, strict=True)))
        else:
            commands._write_together(list(zip(targets, new, strict=True)))
        got = [t.read_bytes() if t.exists() else None for t in targets]
        assert got == (old if fails else new)
        assert sorted(p.name for p in Path(folder).iterdir()) == sorted(
            t.name for t, g in zip(targets, got, strict=True) if g is not None
        )


def test_cli_output_lists_the_measures(model: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from gatetrace.cli import main

    base = ["evaluate", str(model), "--episodes", "2"]
    assert main([*base, "--preferences", "2"]) == 0
    out = capsys.readouterr().out
    assert "2 episodes at each of 2 preferences" in out
    assert "expected utility" in out and "hypervolume" in out and "ρ(ω0, J_time)" in out
    assert main(base) == 0  # without --preferences: the success rate, as before
    assert "success" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--preferences", "1"], "2 to 1001 values"),
        (["--preferences", "0.5"], "2 to 1001 values"),
        (["--preferences", "0,1.5"], r"ω0 must be in \[0, 1\], got 1.5"),
        (["--preferences", "a,b"], "--preferences must be a count"),
        (["--preferences", "²"], "--preferences must be a count"),  # (a digit int() refuses)
        (["--preferences", "3", "--episodes", "0"], "episodes must be an integer"),
        (["--preferences", "3", "--reference", "1,2,3"], "--reference must be two finite"),
        (["--preferences", "3", "--reference", "x,1"], "--reference must be two finite"),
        (["--preferences", "3", "--preference", "0.5"], "--preference fixes one ω0"),
        (["--reference", "0,0"], "--reference needs --preferences"),
        (["--plot", "f.png"], "--plot needs --preferences"),
        (["--preferences", "3", "--plot", "f.nope"], "not a picture format"),
        (["--preferences", "3", "--json", "f.txt"], "--json must name a .json file"),
    ],
)
def test_cli_refuses_bad_input_before_flying(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra, needle
) -> None:
    from gatetrace.cli import main

    extra = [str(tmp_path / e) if e.startswith("f.") else e for e in extra]
    assert main(["evaluate", str(model), *extra]) == 2
    err = capsys.readouterr()
    assert err.err.count("error:") == 1 and re.search(needle, err.err), err.err
    assert "expected utility" not in err.out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_cli_a_reference_above_every_point_is_one_error_and_writes_nothing(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from gatetrace.cli import main

    args = ["evaluate", str(model), "--preferences", "2", "--episodes", "1",
            "--reference", "500,500", "--json", str(tmp_path / "r.json"),
            "--plot", str(tmp_path / "r.png")]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "the hypervolume is 0" in err and "(500, 500)" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_cli_a_reference_far_below_every_point_is_one_error_and_writes_nothing(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from gatetrace.cli import main

    args = ["evaluate", str(model), "--preferences", "2", "--episodes", "1",
            "--reference", "-1e200,-1e200", "--json", str(tmp_path / "r.json")]  # fmt: skip
    assert main(args) == 2  # (it wrote "hypervolume": Infinity, not JSON, and a nan interval)
    err = capsys.readouterr().err
    assert err.count("error:") == 1 and "overflows to infinity" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_cli_refuses_to_replace_other_files(model: Path, tmp_path: Path) -> None:
    from gatetrace.cli import main

    (tmp_path / "summary.json").write_text('{"steps": 1}')
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    base = ["evaluate", str(model), "--preferences", "2", "--episodes", "1"]
    assert main([*base, "--json", str(tmp_path / "summary.json")]) == 2
    assert main([*base, "--json", str(tmp_path / "other.json")]) == 2  # its CSV is in the way
    assert (tmp_path / "summary.json").read_text() == '{"steps": 1}'
    assert (tmp_path / "other.csv").read_text() == "a,b\n1,2\n"
    assert not (tmp_path / "other.json").exists()


# ---------------------------------------------------------------- the bootstrap, batched


def _bootstrap_loop(e: np.ndarray, ref, resamples: int, seed: int) -> np.ndarray:
    """The bootstrap as it was written first: one resample after another."""
    rng = np.random.default_rng(seed)
    n = e.shape[1]
    out = np.empty(resamples)
    for b in range(resamples):
        idx = rng.integers(0, n, n)
        out[b] = hypervolume(e[:, idx].mean(axis=1), ref)
    return out


_returns = st.floats(-50.0, 50.0, allow_nan=False, width=32)


@given(
    st.integers(1, 12), st.integers(1, 40), st.integers(1, 90), st.integers(0, 2**31),
    st.booleans(), st.sampled_from(["positions", "one at a time", "small blocks"]),
)  # fmt: skip
def test_the_batched_bootstrap_is_the_loop_bit_for_bit(
    p: int, n: int, resamples: int, seed: int, ties: bool, path: str
) -> None:
    import gatetrace.trace.preferences as prefs

    e = np.random.default_rng(seed).normal(size=(p, n, 2)) * 20
    if ties:  # (equal means, equal x with other y: the sweep's tie order)
        e = np.round(e / 10)
    ref = (-15.0, -12.0)  # (some means below it in one objective)
    block, rows = {"positions": (1 << 21, 1), "one at a time": (1 << 21, 10**9),
                   "small blocks": (2 * max(n, 2 * p), 2)}[path]  # fmt: skip
    mp = pytest.MonkeyPatch()
    with mp.context() as m:
        m.setattr(prefs, "_BOOTSTRAP_BLOCK", block)
        m.setattr(prefs, "_BOOTSTRAP_ROWS", rows)
        got = prefs.bootstrap_hypervolumes(e, ref, resamples, seed)
    want = _bootstrap_loop(e, ref, resamples, seed)
    assert got.tobytes() == want.tobytes()


@given(st.lists(_sets(2, min_size=0), min_size=1, max_size=6), st.tuples(_coord, _coord))
def test_batched_2d_hypervolumes_are_hypervolume_bit_for_bit(sets, ref) -> None:
    from gatetrace.trace.preferences import hypervolumes_2d

    n = max(len(s) for s in sets)
    if n == 0:
        assert hypervolumes_2d(np.empty((len(sets), 0, 2)), ref).tolist() == [0.0] * len(sets)
        return
    # pad every set to n points with copies of its own first point or, when empty, a point
    # below the reference (neither adds anything)
    pts = np.array([(s + [s[0]] * (n - len(s))) if s else [[-1.0, -1.0]] * n for s in sets])
    got = hypervolumes_2d(pts, ref)
    assert [float(v) for v in got] == [hypervolume(q, ref) for q in pts]


def test_a_bootstrap_block_holds_at_most_its_share_of_means(monkeypatch) -> None:
    # a block of resamples was sized by the episodes alone: 1,001 preferences × 50 episodes
    # held 41,943 resamples' means at once (670 MB at 100,000 resamples), not 16 MiB
    import gatetrace.trace.preferences as prefs

    seen: list[tuple[int, ...]] = []
    real = prefs.hypervolumes_2d

    def note(points, reference):
        seen.append(np.shape(points))
        return real(points, reference)

    monkeypatch.setattr(prefs, "_BOOTSTRAP_BLOCK", 160)
    monkeypatch.setattr(prefs, "hypervolumes_2d", note)
    e = np.random.default_rng(0).normal(size=(40, 2, 2))
    got = prefs.bootstrap_hypervolumes(e, (-9.0, -9.0), 100, 3)
    assert seen and all(k * p * d <= 160 for k, p, d in seen)
    assert got.tobytes() == _bootstrap_loop(e, (-9.0, -9.0), 100, 3).tobytes()


def test_the_bootstrap_interval_is_that_of_the_first_implementation() -> None:
    # the interval front_measures reports is the quantiles of the loop's resamples
    e = np.random.default_rng(3).normal(size=(5, 30, 2)) * 4 + [[[20.0, 10.0]]]
    m = front_measures(np.linspace(0, 1, 5), e.mean(axis=1), (0.0, 0.0),
                       episode_objectives=e, bootstrap=300, seed=9)  # fmt: skip
    want = np.quantile(_bootstrap_loop(e, (0.0, 0.0), 300, 9), [0.025, 0.975])
    assert m["hypervolume_ci95"] == [float(want[0]), float(want[1])]


def test_bootstrap_hypervolumes_refuses_bad_input() -> None:
    from gatetrace.trace.preferences import bootstrap_hypervolumes, hypervolumes_2d

    e = np.ones((2, 3, 2))
    for args, needle in [
        ((np.ones((2, 3)), (0, 0), 5, 0), r"\[P, E, 2\].*\(2, 3\)"),
        ((np.ones((2, 0, 2)), (0, 0), 5, 0), r"P, E ≥ 1, got \(2, 0, 2\)"),
        ((e, (0, 0), -1, 0), "bootstrap must be an integer"),
        ((e, (0, 0), 5, -1), "seed must be an integer ≥ 0"),
    ]:  # fmt: skip
        with pytest.raises(GatetraceError, match=needle):
            bootstrap_hypervolumes(*args)
    with pytest.raises(GatetraceError, match="finite"):
        bootstrap_hypervolumes(np.full((2, 3, 2), np.nan), (0, 0), 5, 0)
    with pytest.raises(GatetraceError, match=r"\[k, n, 2\]"):
        hypervolumes_2d(np.ones((3, 2)), (0, 0))
