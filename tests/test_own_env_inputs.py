"""The gating layer on a user's own Gymnasium env, fed what a real env can give: observations of
other dtypes, groupings of every shape, non-finite entries, spaces gatetrace does not take, the
old Gym API, one sub-env, episodes of one step and infos without the keys gatetrace reads. Each
either works, and its traces are checked, or is refused with one GatetraceError of one line."""

from __future__ import annotations

import re
import warnings
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from gatetrace.errors import GatetraceError
from gatetrace.groups import GroupSpec, ObservationGroup
from gatetrace.policy import GroupGatedPolicy, policy_preset
from gatetrace.trace import read_traces, write_traces
from gatetrace.trace.env_rollout import rollout_env
from gatetrace.train.config import PPOConfig, RunConfig, TrainConfig
from gatetrace.train.trainer import Trainer

GROUPS = GroupSpec.from_sizes(("goal", "speed", "clock"), (2, 3, 1))
SMALL = dict(  # a small network: the tests are about the inputs, not the learning
    embed_large=8, embed_small=4, gate_hidden=8, fusion_width=16, raw_width=16, trunk_width=16,
    lstm_hidden=8,
)  # fmt: skip


def policy(groups: GroupSpec = GROUPS, nvec: tuple[int, ...] = (3, 3)) -> GroupGatedPolicy:
    torch.manual_seed(0)
    return GroupGatedPolicy(policy_preset("cpu", groups=groups).replace(action_nvec=nvec, **SMALL))


def run_config(n: int, groups: GroupSpec = GROUPS, nvec: tuple[int, ...] = (3, 3)) -> RunConfig:
    ppo = PPOConfig(buffer_size=8 * n, batch_size=8, time_horizon=8, sequence_length=4)
    net = policy_preset("cpu", groups=groups).replace(action_nvec=nvec, **SMALL)
    train = TrainConfig(total_steps=8 * n, seed=0, threads=1, summary_freq=8 * n, export_onnx=False)
    return RunConfig(net, ppo, train)


class Own(gym.Env):
    """A user's env: an observation of ``space`` (default float32 [6]) drawn from the space,
    episodes of ``length`` steps ending with ``info`` (default a success); ``api="old_step"``
    steps as the old Gym API did (4 values), ``"old_reset"`` resets so (the observation alone);
    an action outside its space is refused."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self,
        space: gym.Space | None = None,
        action_space: gym.Space | None = None,
        length: int = 4,
        info: dict[str, Any] | None = None,
        api: str = "new",
    ) -> None:
        self.observation_space = gym.spaces.Box(-1, 1, (6,)) if space is None else space
        self.action_space = (
            gym.spaces.MultiDiscrete([3, 3]) if action_space is None else action_space
        )
        self.length, self.api = length, api
        self.info = {"is_success": True} if info is None else info

    def reset(self, *, seed: int | None = None, options: Any = None):
        super().reset(seed=seed)
        self.observation_space.seed(seed)
        self.t = 0
        obs = self.observation_space.sample()
        return obs if self.api == "old_reset" else (obs, {})

    def step(self, action):
        if not self.action_space.contains(action):  # (the policy's indices, a start not added)
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        self.t += 1
        obs, done = self.observation_space.sample(), self.t >= self.length
        if self.api == "old_step":
            return obs, 1.0, done, dict(self.info)
        return obs, 1.0, done, False, dict(self.info) if done else {}


def sync(n: int = 2, mode: str = "SameStep", **kw: Any) -> gym.vector.SyncVectorEnv:
    return gym.vector.SyncVectorEnv([lambda: Own(**kw)] * n, autoreset_mode=mode)


class OwnVector(gym.vector.VectorEnv):
    """A vector env of one's own of one-step episodes, written to the old Gym vector API as
    ``api`` says: ``old_step`` 4 values, ``old_reset`` the observation alone, ``list_infos`` a
    list of one dict per sub-env (``new``: Gymnasium's API)."""

    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}

    def __init__(self, api: str, n: int = 2) -> None:
        self.num_envs, self.api = n, api
        self.single_observation_space = gym.spaces.Box(-1, 1, (6,), np.float32)
        self.single_action_space = gym.spaces.MultiDiscrete([3, 3])
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, n)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, n)

    def reset(self, *, seed: int | None = None, options: Any = None):
        obs = np.zeros((self.num_envs, 6), np.float32)
        return obs if self.api == "old_reset" else (obs, {})

    def step(self, actions):
        n = self.num_envs
        obs, reward, done = np.zeros((n, 6), np.float32), np.ones(n), np.ones(n, bool)
        if self.api == "old_step":
            return obs, reward, done, {}
        infos = [{"is_success": True}] * n if self.api == "list_infos" else {}
        return obs, reward, done, np.zeros(n, bool), infos


def one_error(fn: Any, match: str) -> str:
    """The message of the one GatetraceError ``fn()`` raises: one line, matching ``match``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (Gymnasium's own warnings of such an env)
        with pytest.raises(GatetraceError, match=match) as err:
            fn()
    text = str(err.value)
    assert "\n" not in text, text
    return text


OLD_API = [
    pytest.param(lambda n: sync(n, api="old_step"), r"step returned 4 values in a sub-env",
                 id="sub-env-4-tuple"),
    pytest.param(lambda n: sync(n, api="old_reset"), r"reset returned more than 2 values in a sub",
                 id="sub-env-obs-only-reset"),
    pytest.param(lambda n: OwnVector("old_step", n), r"step returned 4 values at", id="4-tuple"),
    pytest.param(lambda n: OwnVector("old_reset", n), r"reset returned an object of type ndarray",
                 id="obs-only-reset"),
]  # fmt: skip


@pytest.mark.parametrize("n", [2, 3])  # (for 2 sub-envs an observation alone unpacked as one)
@pytest.mark.parametrize(("make", "got"), OLD_API)
def test_an_env_of_the_old_gym_api_is_one_error_saying_what_to_return(tmp_path, make, got, n):
    for who, fn in (
        ("the rollout", lambda: rollout_env(policy(), make(n))),
        ("the trainer", lambda: Trainer(make(n), run_config(n), tmp_path / f"r{n}").train()),
    ):
        text = one_error(fn, rf"^the env's {got}.*; {who} takes Gymnasium's")
        assert ("(obs, reward, terminated, truncated, info)" in text) == ("step" in got)


@pytest.mark.parametrize(("make", "got"), OLD_API)
def test_an_eval_env_of_the_old_gym_api_is_one_error_of_the_greedy_evaluation(tmp_path, make, got):
    config = run_config(2)
    config = RunConfig(config.policy, config.ppo, config.train.replace(eval_episodes=2))
    trainer = Trainer(sync(2), config, tmp_path, eval_env=make(2))
    one_error(trainer.evaluate, rf"^the env's {got}.* of the greedy evaluation; the trainer takes")


@pytest.mark.parametrize(("api", "got"), [("old_step", "step returned 4"), ("old_reset", "reset")])
def test_an_async_vector_env_of_old_api_sub_envs_is_one_error_too(api, got):
    # (the worker's unpacking error, raised again by Gymnasium's AsyncVectorEnv)
    env = gym.vector.AsyncVectorEnv([lambda: Own(api=api)] * 2, context="fork")
    try:
        one_error(lambda: rollout_env(policy(), env), rf"^the env's {got} .*in a sub-env")
    finally:
        env.close(terminate=True)


def test_the_old_vector_apis_list_of_infos_is_one_error(tmp_path):
    for who, fn in (
        ("the rollout", lambda: rollout_env(policy(), OwnVector("list_infos"))),
        ("the trainer", lambda: Trainer(OwnVector("list_infos"), run_config(2), tmp_path).train()),
    ):
        one_error(fn, rf"^the env's step returned infos of type list at .*; {who} reads one dict")


def test_a_sub_envs_own_unpacking_error_is_left_as_it_is():
    class Broken(Own):
        def step(self, action):
            obs, reward, terminated, truncated, info = (1, 2, 3, 4)  # the env's own bug
            return obs, reward, terminated, truncated, info

    env = gym.vector.SyncVectorEnv([Broken] * 2, autoreset_mode="SameStep")
    with pytest.raises(ValueError, match=r"^not enough values to unpack \(expected 5, got 4\)$"):
        rollout_env(policy(), env)


@pytest.mark.parametrize(
    "space",
    [
        gym.spaces.Box(-1, 1, (2,)),
        gym.spaces.MultiBinary(2),
        gym.spaces.Discrete(3),
        gym.spaces.Tuple([gym.spaces.Discrete(3)] * 2),
        gym.spaces.Dict({"x": gym.spaces.Discrete(3)}),
    ],
    ids=lambda s: type(s).__name__,
)
def test_an_action_space_other_than_multidiscrete_is_refused_up_front_naming_it(tmp_path, space):
    env = sync(action_space=space)
    named = re.escape(str(space))
    one_error(lambda: rollout_env(policy(), env), rf"^the env's action space must be .*{named}")
    one_error(  # before anything is built (not at the first step, deep in torch)
        lambda: Trainer(env, run_config(2), tmp_path), rf"^the env's action space must be .*{named}"
    )
    assert not (tmp_path / "config.json").exists()


@settings(max_examples=12, derandomize=True, deadline=None)
@given(st.lists(st.integers(1, 5), min_size=1, max_size=3))
@example([3, 5])
@example([2, 2, 1])
@example([4, 4])
def test_the_action_nvec_a_refusal_names_is_one_the_policy_takes(tmp_path_factory, nvec):
    """A MultiDiscrete space of other sizes than the policy's is refused; where the refusal says
    which action_nvec to set, a policy of that one takes the env, and where no policy can (sizes
    unequal, or an axis of one choice), the refusal says so instead."""
    env = sync(action_space=gym.spaces.MultiDiscrete(nvec))
    takes = len(set(nvec)) == 1 and nvec[0] >= 2
    if tuple(nvec) != (3, 3):
        text = one_error(lambda: Trainer(env, run_config(2), tmp_path_factory.mktemp("r")), ".")
        named = re.search(r"set the policy's action_nvec to \(([\d, ]+),?\)", text)
        assert (named is not None) == takes, text
        if not takes:
            assert "at least 2" in text if min(nvec) < 2 else "same number of choices" in text
            one_error(lambda: rollout_env(policy(), env), r"of equal sizes of at least 2, got Mul")
            return
        nvec = [int(v) for v in named.group(1).split(",") if v.strip()]
    traces = rollout_env(policy(nvec=tuple(nvec)), env)
    assert traces.meta.action_nvec == tuple(nvec)
    assert traces.action.shape == (len(traces.obs), len(nvec))
    assert ((traces.action >= 0) & (traces.action < nvec[0])).all()


@settings(max_examples=10, derandomize=True, deadline=None)
@given(st.integers(1, 5), st.integers(-2, 2))
@example(1, 0)
@example(3, -1)
def test_the_recipe_a_discrete_refusal_gives_flies_the_envs_actions(tmp_path_factory, n, start):
    """A Discrete(n, start) env is refused with a wrapper and an action_nvec to set: applied as
    given, the policy flies the env's own actions (its start added); a Discrete(1) is refused
    without a recipe the policy would refuse in turn."""
    space = gym.spaces.Discrete(n, start=start)
    text = one_error(
        lambda: Trainer(sync(action_space=space), run_config(2), tmp_path_factory.mktemp("r")),
        rf"^the env's action space must be .*got Discrete\({n}",
    )
    recipe = re.search(
        r"wrap each sub-env as (.*) and set PolicyConfig action_nvec=\((\d+),\)$", text
    )
    if n < 2:
        assert recipe is None and "at least 2 choices" in text, text
        return
    assert recipe is not None and "+ -" not in recipe.group(1), text
    nvec = (int(recipe.group(2)),)

    def wrapped() -> gym.Env:
        return eval(recipe.group(1), {"gymnasium": gym, "env": Own(action_space=space)})

    env = gym.vector.SyncVectorEnv([wrapped] * 2, autoreset_mode="SameStep")
    traces = rollout_env(policy(nvec=nvec), env)  # (Own refuses an action outside its space)
    assert traces.meta.action_nvec == nvec and set(traces.outcomes().values()) == {"success"}


@pytest.mark.parametrize("n", [1, 3])
def test_the_recipe_a_multibinary_refusal_gives_flies_the_envs_actions(tmp_path, n):
    """A MultiBinary(n) env was refused without a word of what to do: the refusal now gives a
    wrapper and an action_nvec, and applied as given, the policy flies the env's own actions."""
    space = gym.spaces.MultiBinary(n)
    text = one_error(
        lambda: Trainer(sync(action_space=space), run_config(2), tmp_path),
        rf"^the env's action space must be .*got MultiBinary\({n}\)",
    )
    recipe = re.search(r"wrap each sub-env as (.*) and set PolicyConfig action_nvec=(.*)$", text)
    assert recipe is not None, text
    nvec = eval(recipe.group(2))
    assert nvec == (2,) * n

    def wrapped() -> gym.Env:
        return eval(recipe.group(1), {"gymnasium": gym, "env": Own(action_space=space)})

    env = gym.vector.SyncVectorEnv([wrapped] * 2, autoreset_mode="SameStep")
    traces = rollout_env(policy(nvec=nvec), env)  # (Own refuses an action outside its space)
    assert traces.meta.action_nvec == nvec and set(traces.outcomes().values()) == {"success"}


@st.composite
def boxes(draw: Any) -> gym.spaces.Box:
    """A Box of 1 to 3 dimensions and of a dtype an env gives, bounded alike on every entry or
    entry by entry (NumPy prints those bounds as arrays, over several lines)."""
    shape = tuple(draw(st.lists(st.integers(1, 7), min_size=1, max_size=3)))
    dtype = draw(st.sampled_from([np.float32, np.float64, np.int64, np.uint8]))
    if draw(st.booleans()):
        return gym.spaces.Box(0, 9, shape, dtype)
    high = np.arange(1, int(np.prod(shape)) + 1).reshape(shape).astype(dtype)
    return gym.spaces.Box(np.zeros(shape, dtype), high, shape, dtype)


SPACES = st.one_of(
    boxes(),
    st.integers(2, 6).map(gym.spaces.Discrete),
    st.integers(2, 6).map(gym.spaces.MultiBinary),
    st.lists(st.integers(2, 4), min_size=4, max_size=4).map(
        lambda v: gym.spaces.MultiDiscrete(np.reshape(v, (2, 2)))
    ),
    boxes().map(lambda b: gym.spaces.Dict({"x": b, "y": gym.spaces.Discrete(3)})),
    boxes().map(lambda b: gym.spaces.Tuple([b, b])),
)


@settings(max_examples=15, derandomize=True, deadline=None)
@given(SPACES, st.booleans())
@example(gym.spaces.Discrete(6), False)  # (FlattenObservation makes it one-hot)
@example(gym.spaces.MultiBinary(2), True)
def test_a_space_the_policy_does_not_take_is_one_line_naming_it(tmp_path_factory, space, acting):
    """Any observation (or action) space but a flat Box of the grouping's 6 entries (and the
    policy's MultiDiscrete) is refused in one line that names the space, by its text or, where
    that is long, its type and shape (a Box of bounds per entry printed over several lines)."""
    kw = {"action_space": space} if acting else {"space": space}
    if not acting and isinstance(space, gym.spaces.Box) and space.shape == (6,):
        traces = rollout_env(policy(), sync(**kw))  # (this one fits: it is flown)
        assert traces.obs.shape == (8, 6) and traces.obs.dtype == np.float32
        return
    env = sync(**kw)
    name = type(space).__name__
    texts = [
        one_error(lambda: rollout_env(policy(), env), "."),
        one_error(lambda: Trainer(env, run_config(2), tmp_path_factory.mktemp("r")), "."),
    ]
    if not acting:
        sb3 = pytest.importorskip("gatetrace.policy.sb3")
        texts.append(one_error(lambda: sb3.GroupGatedExtractor(space, policy().config), "."))
    if not acting and isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
        # (a flat Box of another length: the rollout names the lengths)
        assert texts.pop(0).endswith(f"the env gives {space.shape[0]}")
    for text in texts:
        got = re.search(
            rf"(?:got|observation space) ({name}\b.*?)(?:;| \(flatten| \(shape|$)", text
        )
        assert got is not None, text
        shown = got.group(1)
        assert shown == " ".join(str(space).split()) or shown.startswith(f"{name} of "), text


class Seen(gym.vector.VectorWrapper):
    """The vector env, keeping a copy of every observation batch it returns, in order."""

    def __init__(self, env: gym.vector.VectorEnv) -> None:
        super().__init__(env)
        self.seen: list[np.ndarray] = []

    def reset(self, **kw: Any):
        obs, info = self.env.reset(**kw)
        self.seen.append(np.array(obs, copy=True))
        return obs, info

    def step(self, actions):
        out = self.env.step(actions)
        self.seen.append(np.array(out[0], copy=True))
        return out


DTYPES = [np.float64, np.float32, np.float16, np.int64, np.int32, np.uint8, np.bool_]
#: an info's success keys (or none) → the outcome of an episode that ends
ENDINGS = [({"is_success": True}, "success"), ({"is_success": False}, "failure"), ({}, "failure")]


@settings(max_examples=20, derandomize=True, deadline=None)
@given(
    sizes=st.lists(st.integers(1, 4), min_size=1, max_size=4),
    dtype=st.sampled_from(DTYPES),
    n=st.integers(1, 3),
    length=st.integers(1, 3),
    mode=st.sampled_from(["SameStep", "NextStep"]),
    ending=st.sampled_from(ENDINGS),
)
@example([6 * 8], np.uint8, 1, 1, "SameStep", ENDINGS[0])  # an 8 × 6 image, 1 sub-env, 1 step
@example([1], np.float64, 2, 1, "NextStep", ENDINGS[2])
def test_an_own_envs_traces_are_its_observations_and_the_policys_gates(
    sizes, dtype, n, length, mode, ending
):
    """Any grouping, an observation of any dtype a Box takes (a uint8 image flattened, ints,
    bools, float16 or float64), 1 to 3 sub-envs, episodes of 1 to 3 steps, either autoreset
    mode, and infos with or without the success key: each sub-env's one episode is recorded
    whole, its observations as the float32 of the env's, its gates the policy's on them, and
    its outcome as the ending step's info says."""
    groups = GroupSpec.from_sizes([f"g{k}" for k in range(len(sizes))], sizes)
    low, high = (0, 255) if dtype == np.uint8 else (0, 1) if dtype == np.bool_ else (-9, 9)
    space = gym.spaces.Box(low, high, (groups.obs_dim,), dtype)
    info, outcome = ending
    env = Seen(sync(n, mode, space=space, length=length, info=info))
    net = policy(groups)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        traces = rollout_env(net, env, seed=3)
    unread = [w for w in caught if "hold neither 'is_success'" in str(w.message)]
    assert bool(unread) == (not info)
    assert traces.meta.groups == groups and traces.gates.shape[1] == len(sizes)
    assert traces.outcomes() == dict.fromkeys(range(n), outcome)
    for i, rows in traces.slices().items():
        assert rows.stop - rows.start == length
        seen = np.stack([env.seen[t][i] for t in range(length)])  # (what the env returned)
        np.testing.assert_array_equal(traces.obs[rows], seen.astype(np.float32))
        state, start = net.initial_state(1), torch.ones(1)
        for t in range(length):  # replayed alone, from a fresh state
            with torch.no_grad():
                out = net(torch.as_tensor(traces.obs[rows][t : t + 1]), state, start)
            state, start = out.state, torch.zeros(1)
            np.testing.assert_allclose(out.gates[0], traces.gates[rows][t], rtol=1e-5, atol=1e-6)
    assert np.isnan(traces.position).all()  # (no info["position"]: no map, no error)


class Bad(Own):
    """An env whose observation entry ``entry`` is ``value`` at step ``at`` (0: the reset)."""

    def __init__(self, at: int, entry: int, value: float, **kw: Any) -> None:
        super().__init__(**kw)
        self.at, self.entry, self.value = at, entry, value

    def _bad(self, obs: np.ndarray) -> np.ndarray:
        if self.t == self.at:
            obs = obs.copy()
            obs[self.entry] = self.value
        return obs

    def reset(self, **kw: Any):
        obs, info = super().reset(**kw)
        return self._bad(obs), info

    def step(self, action):
        obs, *rest = super().step(action)
        return self._bad(obs), *rest


@settings(max_examples=15, derandomize=True, deadline=None)
@given(
    sizes=st.lists(st.integers(1, 4), min_size=1, max_size=4),
    n=st.integers(1, 3),
    data=st.data(),
)
def test_a_non_finite_observation_names_its_step_sub_env_entry_and_group(
    tmp_path_factory, sizes, n, data
):
    """A NaN, an infinity or (of a float64 observation) an entry beyond float32's range, at the
    reset or a later step of any sub-env, in any grouping: one error of the rollout and of the
    trainer, naming the step, the sub-env, the entry and its group."""
    groups = GroupSpec.from_sizes([f"g{k}" for k in range(len(sizes))], sizes)
    at, bad = data.draw(st.integers(0, 3)), data.draw(st.integers(0, n - 1))
    entry = data.draw(st.integers(0, groups.obs_dim - 1))
    value = data.draw(st.sampled_from([np.nan, np.inf, -np.inf, 1e39]))
    space = gym.spaces.Box(-1, 1, (groups.obs_dim,), np.float64)

    def make(i: int) -> Any:
        return lambda: Bad(at if i == bad else -1, entry, value, space=space)

    g = groups.group_of(entry)
    what = r"an observation entry \(1e\+39\) beyond" if value == 1e39 else "a non-finite"
    where = rf"in entry {entry} \(group '{g.name}', entries \[{g.start}, {g.stop}\)\)"
    env = gym.vector.SyncVectorEnv([make(i) for i in range(n)], autoreset_mode="SameStep")
    one_error(
        lambda: rollout_env(policy(groups), env),
        rf"^the env returned {what}.* at step {at} of trajectory {bad}, {where}",
    )
    step = "the reset" if at == 0 else f"env step {(at - 1) * n}"
    env = gym.vector.SyncVectorEnv([make(i) for i in range(n)], autoreset_mode="SameStep")
    run = tmp_path_factory.mktemp("run")
    one_error(
        lambda: Trainer(env, run_config(n, groups), run).train(),
        rf"^the env returned {what}.* at {step} of sub-env {bad}, {where}",
    )


@pytest.mark.parametrize(("info", "outcome"), ENDINGS)
def test_one_sub_env_of_one_step_episodes_trains_and_counts_them(tmp_path, info, outcome):
    """A vector env of one sub-env whose episodes end at their first step: every step is an
    episode, its success read from the ending step's info (Gymnasium's final_info in SameStep)
    or, without the key, none, with a warning."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = Trainer(sync(1, length=1, info=info), run_config(1), tmp_path).train()
    unread = [w for w in caught if "hold neither 'is_success'" in str(w.message)]
    assert bool(unread) == (not info)
    assert summary["env_steps"] == summary["episodes"] == 8
    assert summary["success_cumulative_rate"] == (1.0 if outcome == "success" else 0.0)


class Flags(OwnVector):
    """A vector env of one's own whose one-step episodes end with ``info``."""

    def __init__(self, info: dict[str, Any], n: int) -> None:
        super().__init__("new", n)
        self.info = info

    def step(self, actions):
        return (*super().step(actions)[:4], dict(self.info))


@settings(max_examples=10, derandomize=True, deadline=None)
@given(
    n=st.integers(1, 3),
    flags=st.one_of(
        st.booleans(),
        st.lists(st.booleans(), min_size=1, max_size=4),
        st.lists(st.booleans(), min_size=1, max_size=4).map(np.array),
    ),
    outcome_codes=st.booleans(),
)
@example(n=1, flags=True, outcome_codes=False)  # (one sub-env's flag, not stacked)
@example(n=2, flags=[True, False], outcome_codes=True)
def test_success_infos_of_another_shape_than_the_sub_envs_name_the_info(
    tmp_path_factory, n, flags, outcome_codes
):
    """An info whose success key holds one flag per sub-env is read; any other (a single flag,
    one per another number of sub-envs) is one error naming the info key, not the success_fn
    the user did not give, in the rollout and the trainer."""
    shape = np.shape(flags)
    if outcome_codes:  # (the urban-style codes: outcome == outcome_success)
        info = {"outcome": np.where(flags, 7, 3), "outcome_success": 7}
        key = r"info\['outcome'\] \(compared with info\['outcome_success'\]\)"
    else:
        info, key = {"is_success": flags}, r"info\['is_success'\]"
    flown = (
        lambda: rollout_env(policy(), Flags(info, n)).outcomes(),
        lambda: Trainer(Flags(info, n), run_config(n), tmp_path_factory.mktemp("r")).train(),
    )
    if shape != (n,):
        for fn in flown:
            one_error(fn, rf"^the env's {key} must hold one success flag per sub-env, \[{n}\], "
                          rf"got shape \({', '.join(map(str, shape))},?\)")  # fmt: skip
        return
    want = np.asarray(flags, dtype=bool)
    assert flown[0]() == {i: "success" if f else "failure" for i, f in enumerate(want)}
    # the trainer's success rate over its 8 × n one-step episodes
    assert flown[1]()["success_cumulative_rate"] == pytest.approx(want.mean())


@settings(max_examples=25, derandomize=True, deadline=None)
@given(
    sizes=st.lists(st.integers(1, 4), min_size=2, max_size=5),
    flaw=st.sampled_from(["overlap", "gap", "empty", "twice", "negative", "beyond", "short"]),
    data=st.data(),
)
def test_a_grouping_that_is_not_a_partition_of_the_envs_observation_is_one_error(
    tmp_path_factory, sizes, flaw, data
):
    """A user's grouping of an env's 6+ entries with one flaw: two groups overlapping, entries
    in no group, a group of no entries, a name given twice, a start before entry 0 (each refused
    by GroupSpec, naming the groups), or a grouping of more or fewer entries than the env gives
    (refused by the rollout and the trainer before anything is built, naming both lengths)."""
    bounds = np.cumsum([0, *sizes]).tolist()
    ranges = [[bounds[k], bounds[k + 1]] for k in range(len(sizes))]
    names = [f"g{k}" for k in range(len(sizes))]
    k = data.draw(st.integers(1, len(sizes) - 1))
    env_dim = bounds[-1]
    if flaw == "overlap":
        ranges[k][0] -= 1
    elif flaw == "gap":
        ranges[k][0] += 1
        ranges[k][1] += 1
    elif flaw == "empty":
        ranges[k][1] = ranges[k][0]
    elif flaw == "twice":
        names[k] = names[k - 1]
    elif flaw == "negative":
        ranges[0][0] = -1
    else:  # the env gives one entry more, or one fewer, than the grouping covers
        env_dim += 1 if flaw == "short" else -1
    groups = tuple(ObservationGroup(nm, a, b) for nm, (a, b) in zip(names, ranges, strict=True))
    if flaw not in ("beyond", "short"):
        said = {
            "overlap": rf"^observation group '{names[k]}' .* overlaps '{names[k - 1]}'",
            "gap": rf"^observation entries \[{bounds[k]}, {bounds[k] + 1}\) are in no group",
            "empty": rf"^observation group '{names[k]}' covers .*groups must be non-empty",
            "twice": rf"^observation group names must be unique, got .*'{names[k]}', '{names[k]}'",
            "negative": r"^observation group 'g0' \[-1, \d+\) starts before the observation's",
        }
        one_error(lambda: GroupSpec(groups), said[flaw])
        return
    spec = GroupSpec(groups)
    env = sync(space=gym.spaces.Box(-1, 1, (env_dim,)))
    one_error(
        lambda: rollout_env(policy(spec), env),
        rf"^the policy's groups cover {spec.obs_dim} observation entries, the env gives {env_dim}$",
    )
    run = tmp_path_factory.mktemp("run")
    one_error(
        lambda: Trainer(env, run_config(2, spec), run),
        rf"^the env's observation space must be a flat Box of {spec.obs_dim} entries",
    )
    assert not any(run.iterdir())  # (refused before anything is written)


def test_traces_of_a_flattened_image_observation_read_back_whole(tmp_path):
    """A uint8 84 × 84 image flattened into one group (7,056 observation columns in the trace
    file) beside a small group: its traces read back whole. (How fast, against the write:
    ``python benchmarks/trace_io.py``; the reader's check for duplicate columns was quadratic
    in their number.)"""
    image = 84 * 84
    groups = GroupSpec.from_sizes(("image", "speed"), (image, 3))
    env = sync(2, space=gym.spaces.Box(0, 255, (image + 3,), np.uint8), length=2)
    traces = rollout_env(policy(groups), env)
    back = read_traces(write_traces(tmp_path / "image.parquet", traces))
    np.testing.assert_array_equal(back.obs, traces.obs)
    assert back.obs.shape == (4, image + 3) and back.meta.groups == groups


def test_a_trace_file_with_a_column_given_twice_is_refused_naming_it(tmp_path):
    path = write_traces(tmp_path / "t.parquet", rollout_env(policy(), sync(2)))
    table = pq.read_table(path)
    twice = table.append_column("value", table.column("value"))
    pq.write_table(twice.replace_schema_metadata(table.schema.metadata), path)
    assert twice.schema.names.count("value") == 2
    one_error(lambda: read_traces(path), r"has the column value more than once$")


class FinalInfo(OwnVector):
    """A SameStep vector env of one's own whose one-step episodes succeed, reporting the ending
    steps' infos as ``form`` says: ``gymnasium`` as Gymnasium 1 does (a dict of arrays, rows
    marked by ``_final_info``), ``list`` as Gymnasium 0.29 did (an array of one dict per
    sub-env), ``unmarked`` a dict without ``_final_info``; the top-level info is the next
    episodes' reset info, which says no success."""

    def __init__(self, form: str, n: int = 2) -> None:
        super().__init__("new", n)
        self.form = form

    def step(self, actions):
        obs, reward, term, trunc, _ = super().step(actions)
        n, ended = self.num_envs, np.ones(self.num_envs, bool)
        info: dict[str, Any] = {"is_success": np.zeros(n, bool), "_is_success": ended}
        if self.form == "list":
            info["final_info"] = np.array([{"is_success": True}] * n, dtype=object)
        else:
            info["final_info"] = {"is_success": np.ones(n, bool), "_is_success": ended}
        if self.form != "unmarked":
            info["_final_info"] = ended
        return obs, reward, term, trunc, info


@pytest.mark.parametrize(
    ("form", "got"),
    [
        ("list", r"a ndarray, not a dict \(Gymnasium 0\.29"),
        ("unmarked", "no info\\['_final_info'\\]"),
    ],
)
def test_a_final_info_of_another_form_than_gymnasiums_is_one_error(tmp_path, form, got):
    """Gymnasium's own form is read (the episodes succeed); another (Gymnasium 0.29's, or one
    without the rows it marks) is one error in the rollout and the trainer, where before it was
    passed over and the reset infos read: every episode a failure, without a word."""
    assert rollout_env(policy(), FinalInfo("gymnasium")).outcomes() == {0: "success", 1: "success"}
    summary = Trainer(FinalInfo("gymnasium"), run_config(2), tmp_path / "ok").train()
    assert summary["success_cumulative_rate"] == 1.0
    for fn in (
        lambda: rollout_env(policy(), FinalInfo(form)),
        lambda: Trainer(FinalInfo(form), run_config(2), tmp_path / form).train(),
    ):
        one_error(fn, rf"^the env's info\['final_info'\] must be Gymnasium's dict .*got {got}")


def test_episodes_cut_by_a_time_limit_do_not_warn_that_success_is_unread(tmp_path):
    """An env that says is_success where its episodes terminate, and nothing where a time
    limit cuts them: the trainer, its greedy evaluation and the rollout read success where an
    episode terminates, so no warning that they never do (the trainer warned, once, at the
    first cut, that it would count no episode as a success)."""

    def cut() -> gym.vector.SyncVectorEnv:
        make = lambda: gym.wrappers.TimeLimit(Own(length=100), 3)  # noqa: E731
        return gym.vector.SyncVectorEnv([make] * 2, autoreset_mode="SameStep")

    config = run_config(2)
    config = RunConfig(config.policy, config.ppo, config.train.replace(eval_episodes=2))
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*hold neither 'is_success'")
        trainer = Trainer(cut(), config, tmp_path, eval_env=cut())
        assert trainer.train()["episodes"] == 4  # (8 steps of 2 sub-envs, cut at 3)
        assert trainer.evaluate() == 0.0
        assert rollout_env(policy(), cut()).outcomes() == {0: "timeout", 1: "timeout"}
    with pytest.warns(UserWarning, match="hold neither 'is_success'"):  # (one that terminates)
        Trainer(sync(2, info={}), run_config(2), tmp_path / "none").train()
