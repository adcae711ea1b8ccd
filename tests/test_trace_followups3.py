"""Follow-ups of the trace recording's review: the evaluations' refusals, …"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gatetrace.errors import GatetraceError
from gatetrace.policy import GroupGatedPolicy, policy_preset
from gatetrace.trace.evaluate import evaluate_policy, fly_episodes
from gatetrace.trace.preferences import evaluate_preferences
from gatetrace.trace.rollout import RolloutConfig, rollout


@pytest.fixture(scope="module")
def policy() -> GroupGatedPolicy:
    torch.manual_seed(0)
    return GroupGatedPolicy(policy_preset("cpu"))


@pytest.mark.parametrize("policy", ["runs/quick/train/unconstrained", None])
@pytest.mark.parametrize("evaluate", ["plain", "preferences"])
def test_an_evaluation_of_what_is_no_policy_is_one_error(policy, evaluate) -> None:
    # (a run folder's path was an AttributeError of policy.eval(), where rollout names it)
    with pytest.raises(GatetraceError, match="the policy must be a GroupGatedPolicy"):
        if evaluate == "plain":
            evaluate_policy(policy, "small", 2)
        else:
            evaluate_preferences(policy, "small", 3, 2)


def test_synthetic_traces_name_the_reward_components_as_a_rollout_does() -> None:
    from gatetrace.env import REWARD_COMPONENTS
    from gatetrace.trace.synthetic import synthetic_traces

    tr = synthetic_traces(2, 30)
    # (the first was "progress", where the urban drone's traces hold reward_distance)
    assert tr.meta.reward_components == tuple(REWARD_COMPONENTS)
    assert set(tr.reward_components) == set(REWARD_COMPONENTS)
    assert tr.reward_components["distance"].std() > 0  # (the progress signal moved with it)


@pytest.mark.parametrize("deterministic", [True, False])
def test_the_evaluations_fly_each_episode_as_the_rollout_of_its_seed(
    policy: GroupGatedPolicy, deterministic: bool
) -> None:
    # episode by episode: its outcome, its length and its return are those of the rollout's
    # trajectory of that seed, however the episodes are batched. (The outcome counts alone,
    # which tests/test_evaluate.py compares, are the same for episodes of shifted seeds: an
    # untrained policy's episodes all end in a collision.)
    from gatetrace.env import OUTCOME_NAMES

    cfg = RolloutConfig(trajectories=6, seed=3, deterministic=deterministic, wind_map=False)
    tr = rollout(policy, "small", cfg)
    lengths = [s.stop - s.start for s in tr.slices().values()]
    returns = [float(tr.reward[s].astype(np.float64).sum()) for s in tr.slices().values()]
    outcomes = list(tr.outcomes().values())
    assert len(set(lengths)) > 1  # (episodes that differ: a shift of seeds is seen)
    for batch in (6, 4, 1):
        flown = fly_episodes(
            policy, "small", 3 + np.arange(6), None, deterministic=deterministic, batch=batch
        )
        assert flown["lengths"].tolist() == lengths, batch
        assert [OUTCOME_NAMES[k] for k in flown["outcomes"]] == outcomes, batch
        np.testing.assert_allclose(flown["components"].sum(axis=1), returns, rtol=1e-5, atol=1e-5)


def test_a_step_of_no_whole_steps_per_second_is_refused_before_the_env_is_made(
    policy: GroupGatedPolicy, tmp_path, monkeypatch
) -> None:
    # (the env, which may first build its wind field library for minutes, was made first, and
    # gatetrace rollout said that it builds one before the refusal)
    import gatetrace.env.vector
    from gatetrace.env import env_preset
    from gatetrace.trace.rollout import record_traces
    from gatetrace.train.checkpoint import save_model

    def never(*a, **k):
        raise AssertionError("the env was made")

    monkeypatch.setattr(gatetrace.env.vector.UrbanDroneVectorEnv, "__init__", never)
    env = env_preset("small", dt_s=0.3)
    with pytest.raises(GatetraceError, match=r"whole number of steps per second; dt_s = 0\.3 s"):
        rollout(policy, env, RolloutConfig(trajectories=2, max_steps=3))
    model = tmp_path / "model.safetensors"
    save_model(model, policy)
    told = []
    with pytest.raises(GatetraceError, match="whole number of steps per second"):
        record_traces(model, tmp_path / "t.parquet", None, env, before_flying=told.append)
    assert told == [] and not (tmp_path / "t.parquet").exists()


def test_a_policy_of_another_env_is_refused_before_the_env_is_made(monkeypatch) -> None:
    # (a policy of another observation was refused once the env was made, which may first
    # build its wind field library for minutes)
    import gatetrace.env.vector
    from gatetrace.groups import GroupSpec

    def never(*a, **k):
        raise AssertionError("the env was made")

    monkeypatch.setattr(gatetrace.env.vector.UrbanDroneVectorEnv, "__init__", never)
    groups = GroupSpec.from_sizes(("a", "b"), (2, 2))
    four = GroupGatedPolicy(policy_preset("cpu", groups=groups))
    needle = "expects 4 observation entries, the urban drone's env gives 16"
    with pytest.raises(GatetraceError, match=needle):
        rollout(four, "small", RolloutConfig(trajectories=2, max_steps=3))
    with pytest.raises(GatetraceError, match=needle):
        evaluate_policy(four, "small", 2)
    with pytest.raises(GatetraceError, match=needle):
        evaluate_preferences(four, "small", 3, 2)


@pytest.mark.parametrize("spec", ["wind:stuck@20.1-20.4", "wind:offset@0.2-0.4,bias=1"])
def test_a_fault_whose_window_holds_no_step_is_refused(spec: str) -> None:
    # (steps of 0.5 s fall at 20 and 20.5 s: the fault never acted, and the rollout wrote a
    # file of a fault that was not there, the monitor a table of undefined detections)
    from gatetrace.env.urban_drone import make_config
    from gatetrace.trace.faults import check_faults_act, inject_faults, parse_fault
    from gatetrace.trace.rollout import check_before_env

    fault = parse_fault(spec)
    env = make_config("small", {})
    assert env.dt_s == 0.5
    obs = np.random.default_rng(0).normal(size=(60, 16)).astype(np.float32)
    from gatetrace.groups import URBAN_DRONE_GROUPS

    assert np.array_equal(inject_faults(obs, [fault], URBAN_DRONE_GROUPS, 0.5), obs)  # (none)
    with pytest.raises(GatetraceError, match=r"acts on no step: no step of 0\.5 s falls from"):
        check_faults_act([fault], 0.5, 600)
    cfg = RolloutConfig(trajectories=1, faults=(fault,))
    with pytest.raises(GatetraceError, match="acts on no step"):
        check_before_env(GroupGatedPolicy(policy_preset("cpu")), env, cfg, faults_act=True)
    check_faults_act([parse_fault("wind:stuck@20.1-20.6")], 0.5, 600)  # (step 41, at 20.5 s)
    check_faults_act([parse_fault("wind:stuck@20-20.2")], 0.5, 600)  # (step 40, at 20 s)


def test_each_recorded_step_is_the_policys_on_what_it_saw(policy: GroupGatedPolicy) -> None:
    # every row of every trajectory, replayed alone from the fresh state of its episode's
    # start: the gates, shares, probabilities, value and action recorded are the policy's on
    # the observation recorded, the one it saw under a fault (not the true one)
    faults = ("wind:noisy@1,std=0.3", "position:delayed@0.5-3,delay=1")
    cfg = RolloutConfig(trajectories=3, seed=5, deterministic=False, max_steps=25, faults=faults)
    tr = rollout(policy, "small", cfg)
    assert not np.array_equal(tr.obs, tr.obs_true)
    from gatetrace.trace.rollout import choose_actions

    for tid, s in tr.slices().items():
        state, start = policy.initial_state(1), torch.ones(1, dtype=torch.bool)
        for t in range(s.stop - s.start):
            with torch.no_grad():
                out = policy(torch.as_tensor(tr.obs[s][t : t + 1]), state, start)
            state, start = out.state, torch.zeros(1, dtype=torch.bool)
            row = s.start + t
            np.testing.assert_allclose(out.gates[0].numpy(), tr.gates[row], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(out.shares[0].numpy(), tr.shares[row], rtol=1e-5, atol=1e-6)
            probs = torch.softmax(out.logits, -1)[0].numpy()
            np.testing.assert_allclose(probs, tr.action_probs[row], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(float(out.value[0]), tr.value[row], rtol=1e-5, atol=1e-5)
            seed = np.array([cfg.seed + tid], dtype=np.uint64)
            a = choose_actions(out.logits, False, seed, t).numpy()[0]
            np.testing.assert_array_equal(a, tr.action[row])


def test_an_output_named_by_its_suffix_alone_is_told_to_have_a_name(
    policy: GroupGatedPolicy, tmp_path, monkeypatch
) -> None:
    # (".parquet" has no suffix but a hidden name: "must end in .parquet, got .parquet")
    from typer.testing import CliRunner

    from gatetrace.cli import app
    from gatetrace.trace.rollout import record_traces
    from gatetrace.train.checkpoint import save_model

    model = tmp_path / "model.safetensors"
    save_model(model, policy)
    with pytest.raises(GatetraceError, match=r"got \.parquet \(a name before the \.parquet"):
        record_traces(model, tmp_path / ".parquet", None, "small")
    monkeypatch.chdir(tmp_path)
    for more in ([], ["--preferences", "3"]):
        res = CliRunner().invoke(
            app, ["evaluate", str(model), "--env", "small", "--json", ".json", *more]
        )
        assert isinstance(res.exception, GatetraceError)
        assert "got .json (a name before the .json, e.g. traces.json)" in str(res.exception)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.safetensors"]


@pytest.mark.parametrize("sha", ["x", "A" * 64, 5, "0" * 63])
def test_a_model_checksum_that_is_no_sha256_is_refused_before_the_flights(
    policy: GroupGatedPolicy, sha, monkeypatch
) -> None:
    # (rollout_env refused one; rollout stored any text, which the report showed as the
    # model's checksum)
    import gatetrace.env.vector

    def never(*a, **k):
        raise AssertionError("the env was made")

    monkeypatch.setattr(gatetrace.env.vector.UrbanDroneVectorEnv, "__init__", never)
    with pytest.raises(GatetraceError, match="model_sha256 must be None or the model file's"):
        rollout(policy, "small", RolloutConfig(trajectories=1), model_sha256=sha)


@pytest.mark.parametrize("preferences", [[], ["--preferences", "2"]])
@pytest.mark.parametrize("case", ["missing model", "bad preference", "policy of another env"])
def test_evaluate_says_a_library_is_built_only_once_everything_is_checked(
    policy: GroupGatedPolicy, tmp_path, monkeypatch, capsys, case, preferences
) -> None:
    # (evaluate said that it first solves the wind field library, then refused the model or
    # the settings: the docs say once the settings are checked, as rollout says it)
    import gatetrace.env.vector
    import gatetrace.wind.field
    from gatetrace.cli import main
    from gatetrace.groups import GroupSpec
    from gatetrace.train.checkpoint import save_model

    def work(*args, **kwargs):
        raise GatetraceError("stopped here")

    monkeypatch.setattr(gatetrace.wind.field, "library_to_build", lambda city, options: 24)
    monkeypatch.setattr(gatetrace.env.vector.UrbanDroneVectorEnv, "__init__", work)
    model = tmp_path / "model.safetensors"
    four = GroupGatedPolicy(policy_preset("cpu", groups=GroupSpec.from_sizes(("a",), (4,))))
    save_model(model, four if case == "policy of another env" else policy)
    args = ["evaluate", str(model), "--env", "default", *preferences]
    if case == "missing model":
        args[1] = str(tmp_path / "nothing.safetensors")
    if case == "bad preference":
        args += ["--preference", "2"] if not preferences else ["--episodes", "0"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "no wind field library" not in err and "stopped here" not in err, err
