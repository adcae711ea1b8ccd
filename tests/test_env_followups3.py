"""Env core follow-ups: argument checks before the work, Gymnasium API details, invariants."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import gatetrace.env.vector as genv_vector
from gatetrace.env import UrbanDroneEnv, UrbanDroneVectorEnv
from gatetrace.errors import GatetraceError


@pytest.fixture(autouse=True)
def _tmp_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


@pytest.mark.parametrize(
    ("seed", "match"),
    [
        (-1, r"^UrbanDroneVectorEnv seeds must be ≥ 0, got -1"),
        ("3", r"^UrbanDroneVectorEnv seed must be None"),
        ([1, 2, 3], r"^UrbanDroneVectorEnv got 3 seeds for 2 drones"),
    ],
)
def test_a_bad_seed_of_the_vector_env_is_refused_before_the_scene_is_built(
    monkeypatch, seed, match
) -> None:
    # the constructor built the city's grid and its wind (minutes for a GeoJSON site whose
    # flow library is solved first) and only then refused the seed
    def no_build(*args, **kwargs):
        raise AssertionError("the scene was built before the seed was checked")

    monkeypatch.setattr(genv_vector, "DroneBatch", no_build)
    with pytest.raises(GatetraceError, match=match):
        UrbanDroneVectorEnv(2, config="small", seed=seed)


def test_the_vector_envs_np_random_seed_is_the_seed_of_its_reset() -> None:
    # Gymnasium's VectorEnv.reset seeds the env's np_random (its np_random_seed is the seed);
    # the batched env did not call it, so np_random_seed was a random number after reset(seed=5)
    env = UrbanDroneVectorEnv(2, config="small")
    env.reset(seed=5)
    assert env.np_random_seed == 5
    first = env.np_random.random()
    env.reset(seed=5)
    assert env.np_random.random() == first  # (the same generator again)
    made = UrbanDroneVectorEnv(2, config="small", seed=7)
    made.reset()  # (the constructor's seed is the first reset's)
    assert made.np_random_seed == 7
    made.reset()  # (a reset without a seed leaves it)
    assert made.np_random_seed == 7


class _GpuTensor:
    """Stands for a torch tensor on a GPU: NumPy cannot read it (torch's own TypeError)."""

    def __array__(self, *args, **kwargs):
        raise TypeError("can't convert cuda:0 device type tensor to numpy. Use Tensor.cpu()")

    def __repr__(self) -> str:
        return "tensor([2, 1, 1], device='cuda:0')"


def test_an_action_that_does_not_convert_to_an_array_is_one_error_saying_why() -> None:
    # a GPU tensor was refused as 'a ragged sequence', and a tensor that requires grad was
    # torch's RuntimeError; a ragged list is still called one
    import torch

    env = UrbanDroneEnv("small")
    venv = UrbanDroneVectorEnv(2, config="small")
    env.reset(seed=0)
    venv.reset(seed=0)
    grad = torch.tensor([2.0, 1.0, 1.0], requires_grad=True)
    for step, value, cause in [
        (env.step, _GpuTensor(), r"device='cuda:0'\), which .*: can't convert cuda:0"),
        (env.step, grad, r"which does not convert to a NumPy array: .*requires grad"),
        (venv.step, torch.stack([grad, grad]), r"^actions must have shape \(2, 3\), got .*grad"),
    ]:
        with pytest.raises(GatetraceError, match=cause) as err:
            step(value)
        assert "ragged" not in str(err.value)
    with pytest.raises(GatetraceError, match=r"got a ragged sequence \[\[2, 1, 1\], \[1\]\]"):
        venv.step([[2, 1, 1], [1]])
    _, _, _, _, info = env.step(torch.tensor([2, 1, 1]))  # (a CPU tensor is an action)
    assert info["elapsed_steps"] == 1


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"preference": [0.1, [0.2]]}, r"^options\['preference'\] \(ω0\) must be in \[0, 1\]"),
        ({"reset_mask": [True, [False]]}, r"^options\['reset_mask'\] must be 2 booleans"),
    ],
)
def test_a_ragged_reset_option_is_one_error_naming_the_option(options, match) -> None:
    # a list of rows of different lengths was numpy's ValueError ("setting an array element
    # with a sequence"), naming no option; the refused reset changes nothing
    venv = UrbanDroneVectorEnv(2, config="small")
    obs, _ = venv.reset(seed=0)
    with pytest.raises(GatetraceError, match=match):
        venv.reset(seed=1, options=options)
    np.testing.assert_array_equal(venv.reset(seed=0)[0], obs)
    if "preference" in options:
        env = UrbanDroneEnv("small")
        with pytest.raises(GatetraceError, match=match):
            env.reset(seed=0, options=options)


def test_the_scripted_pilot_refuses_a_point_that_is_no_finite_xyz() -> None:
    # a NaN start was Python's ValueError, a start of two numbers an IndexError, a wind of two
    # numbers numpy's broadcast error, and a NaN wind gave the action (0, 0, 0) (−v_max on
    # every axis, into the ground) without a word
    from gatetrace.env.pilot import ScriptedPilot

    env = UrbanDroneEnv("small")
    _, info = env.reset(seed=0)
    pilot = ScriptedPilot(env.batch.grid, 15.0, 0.5)
    nan = float("nan")
    for start, target, what in [
        ([nan, 48.0, 30.0], info["target"], "plan's start"),
        ([48.0, 48.0], info["target"], "plan's start"),
        (info["position"], [208.0, "x", 30.0], "plan's target"),
    ]:
        with pytest.raises(GatetraceError, match=f"^the scripted pilot's {what} must be three"):
            pilot.plan(start, target)
    pilot.plan(info["position"], info["target"])
    for pos, wind, what in [
        (info["position"], [nan, 0.0, 0.0], "act's wind"),
        (info["position"], [0.0, 0.0], "act's wind"),
        ([48.0, np.inf, 30.0], info["wind"], "act's position"),
    ]:
        with pytest.raises(GatetraceError, match=f"^the scripted pilot's {what} must be three"):
            pilot.act(pos, wind)
    a = pilot.act(list(info["position"]), tuple(info["wind"]))  # (any sequence of three)
    np.testing.assert_array_equal(a, pilot.act(info["position"], info["wind"]))
    assert a.dtype == np.int64 and a.shape == (3,)


@settings(max_examples=12, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    random_corners=st.booleans(),
    pref=st.one_of(st.none(), st.floats(0.0, 1.0)),
    zones=st.booleans(),
    dt_s=st.sampled_from([0.25, 0.5, 1.0]),
)
def test_the_single_envs_steps_keep_their_documented_form(
    seed, random_corners, pref, zones, dt_s
) -> None:
    # SPEC §4 invariants of the single env, scalar and vector reward side by side from one
    # seed: each observation finite and in its Box, the scalar reward the sum of the vector
    # one (its info components), every vector reward in the reward space, a termination
    # exactly on a success or a collision, a truncation exactly on the time limit, and the
    # same seed and actions flying the same steps again
    kw = dict(config="small", random_corners=random_corners, dt_s=dt_s, time_limit_s=15.0)
    if zones:
        kw["wind_options"] = {"zones": [(128.0, 128.0, 30.0), (70.0, 200.0, 25.0)]}
    opts = None if pref is None else {"preference": pref}

    def fly(reward_mode: str) -> list:
        env = UrbanDroneEnv(reward_mode=reward_mode, **kw)
        obs, info = env.reset(seed=seed, options=opts)
        rng = np.random.default_rng(seed)
        steps = [(obs, info)]
        for _ in range(60):
            a = rng.integers(0, 3, 3) if rng.random() < 0.5 else np.array([2, 2, 1])
            obs, r, te, tr, info = env.step(a)
            steps.append((obs, r, te, tr, info))
            assert np.isfinite(obs).all() and env.observation_space.contains(obs)
            assert (te, tr) == (info["outcome"] in (1, 2), info["outcome"] == 3)
            assert 1 <= info["elapsed_steps"] <= env.config.max_steps
            assert tr == (info["elapsed_steps"] == env.config.max_steps and not te)
            if te or tr:
                obs, info = env.reset(options=opts)
                assert env.observation_space.contains(obs)
                steps.append((obs, info))
        return steps

    scalar, vector = fly("scalar"), fly("vector")
    assert len(scalar) == len(vector)
    rspace = UrbanDroneEnv(config="small").reward_space
    for s, v in zip(scalar, vector, strict=True):
        np.testing.assert_array_equal(s[0], v[0])
        if len(s) == 2:
            continue
        assert isinstance(s[1], float) and s[2:4] == v[2:4]
        np.testing.assert_array_equal(v[1], v[-1]["reward_components"])
        assert rspace.contains(v[1])
        assert s[1] == pytest.approx(float(v[1].sum()), abs=1e-12)
    again = fly("scalar")
    for x, y in zip(scalar, again, strict=True):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1:-1] == y[1:-1]
        for k in x[-1]:
            np.testing.assert_array_equal(x[-1][k], y[-1][k])


@pytest.mark.parametrize("seed", [np.array(5), np.array([[1, 2]])])
def test_a_seed_array_that_is_no_row_of_seeds_is_one_error(seed) -> None:
    # a 0-d array was Python's TypeError ("iteration over a 0-d array"), at a reset and when
    # the env was made, and a [1, 2] array was '1 seed for 2 drones'; the single env refuses
    # a 0-d array as no whole number too
    venv = UrbanDroneVectorEnv(2, config="small")
    with pytest.raises(GatetraceError, match=r"^reset seed must be None, a whole number ≥ 0"):
        venv.reset(seed=seed)
    with pytest.raises(GatetraceError, match=r"^UrbanDroneVectorEnv seed must be None"):
        UrbanDroneVectorEnv(2, config="small", seed=seed)
    with pytest.raises(GatetraceError, match="reset seed must be None or a whole number"):
        UrbanDroneEnv("small").reset(seed=np.array(5))
    obs, _ = venv.reset(seed=np.array([3, 4], dtype=np.uint8))  # (a row of N: N seeds)
    np.testing.assert_array_equal(obs, venv.reset(seed=3)[0])
