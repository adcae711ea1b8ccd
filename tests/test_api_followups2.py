"""The Python API as a notebook uses it: an argument of the wrong kind to a public function is
one GatetraceError naming it, not an AttributeError from deep inside; nothing is written."""

from __future__ import annotations

from pathlib import Path

import pytest

from gatetrace.errors import GatetraceError
from gatetrace.trace.synthetic import synthetic_traces

PRETRAINED = Path(__file__).resolve().parents[1] / "src/gatetrace/data/pretrained"


@pytest.mark.parametrize("config", [None, "cpu", {"variant": "constrained"}])
def test_a_policy_of_no_policy_config_names_the_config(config) -> None:
    # (each was "AttributeError: 'str' object has no attribute 'groups'")
    from gatetrace.policy import GroupEncoder, GroupGatedPolicy

    for cls in (GroupGatedPolicy, GroupEncoder):
        with pytest.raises(GatetraceError, match=r"^the policy config must be a PolicyConfig "):
            cls(config)


def test_a_rollout_of_a_path_or_a_dict_config_names_the_argument(tmp_path: Path) -> None:
    # (an AttributeError: 'str' object has no attribute 'eval' / no attribute 'trajectories')
    from gatetrace.policy import GroupGatedPolicy, policy_preset
    from gatetrace.trace.rollout import record_traces, rollout

    with pytest.raises(GatetraceError, match=r"^the policy must be a GroupGatedPolicy .*got str$"):
        rollout(str(PRETRAINED / "unconstrained"), "small")
    policy = GroupGatedPolicy(policy_preset("cpu"))
    with pytest.raises(GatetraceError, match=r"^the rollout config must be a RolloutConfig or "):
        rollout(policy, "small", {"trajectories": 1})
    out = tmp_path / "t.parquet"
    with pytest.raises(GatetraceError, match=r"^the rollout config must be .*, got dict$"):
        record_traces(PRETRAINED / "unconstrained", out, {"trajectories": 1})
    assert list(tmp_path.iterdir()) == []


def test_traces_analysis_and_explanation_of_the_wrong_kind_are_named(tmp_path: Path) -> None:
    # (AttributeErrors: no attribute 'meta', 'n_rows', 'delta_categories', 'to_dict',
    # 'baseline', 'table'; write_report's config a TypeError of dataclasses.asdict)
    from gatetrace.analysis import analyze_traces, write_results
    from gatetrace.explain import explain_run, write_explanation
    from gatetrace.explain.run import explain
    from gatetrace.policy import GroupGatedPolicy, policy_preset
    from gatetrace.report import write_report
    from gatetrace.trace import write_traces

    tr = synthetic_traces(2, 20)
    cases = [
        (lambda: write_traces(tmp_path / "t.parquet", {"gates": []}), "the traces to write"),
        (lambda: analyze_traces("t.parquet"), "the traces to analyse must be a Traces "),
        (lambda: analyze_traces(tr, {"window": 5}), "the analysis config must be an "),
        (lambda: write_results({"a": 1}, tmp_path / "a"), "the results to write must be an "),
        (lambda: write_report(tmp_path, config={"window": 5}), "the analysis config must be an "),
        (lambda: explain_run(PRETRAINED / "constrained", "t.parquet", {}), "the explain config "),
        (
            lambda: explain(GroupGatedPolicy(policy_preset("cpu")), "t.parquet"),
            "the traces to explain must be a Traces ",
        ),
        (lambda: write_explanation({}, tmp_path / "e"), "the explanation to write must be an "),
    ]
    for call, message in cases:
        with pytest.raises(GatetraceError, match=f"^{message}"):
            call()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("seed", "message"),
    [
        ("a", r"seed must be None, a whole number ≥ 0 or a list of 2 of them \(or None\), got 'a'"),
        (-1, r"seeds must be ≥ 0, got -1"),
        ([1, 2, 3], r"got 3 seeds for 2 drones"),
    ],
)
def test_a_vector_env_of_a_bad_seed_is_refused_when_made(seed, message: str) -> None:
    # (it was taken, and the first reset refused it as "reset seed must be …", a seed that the
    # call to reset had not given)
    from gatetrace.env import UrbanDroneVectorEnv

    with pytest.raises(GatetraceError, match=f"^UrbanDroneVectorEnv {message}$"):
        UrbanDroneVectorEnv(2, config="small", seed=seed)
    env = UrbanDroneVectorEnv(2, config="small", seed=[5, None])  # (a list of N is a seed too)
    obs, _ = env.reset()
    assert obs.shape == (2, 16)


def test_a_preset_name_of_another_type_is_refused_naming_the_presets() -> None:
    # (a list was Python's "TypeError: unhashable type: 'list'"; ppo_preset had no docstring)
    from gatetrace.env import env_preset
    from gatetrace.policy import policy_preset
    from gatetrace.train import ppo_preset

    for make, kind in ((env_preset, "env"), (policy_preset, "policy"), (ppo_preset, "ppo")):
        with pytest.raises(
            GatetraceError, match=rf"^{kind} preset must be one of .*, got \['cpu'\]$"
        ):
            make(["cpu"])
    assert "paper" in ppo_preset.__doc__ and ppo_preset("cpu").buffer_size == 4096


def test_the_grids_point_queries_refuse_points_of_another_shape() -> None:
    # (a [M, 2] array was read past its rows by the kernels, an answer for each row without a
    # word; check_route's pair a ValueError of unpacking; build_grid of a name an AttributeError)
    import numpy as np

    from gatetrace.city import build_grid, manhattan_city, small_city

    grid = build_grid(small_city(), res=4.0)
    for query in (grid.collides, grid.clearance_many):
        name = query.__name__
        with pytest.raises(
            GatetraceError, match=rf"^{name} takes points \[M, 3\] .*got shape \(2, 2\)$"
        ):
            query(np.zeros((2, 2)))
        with pytest.raises(GatetraceError, match=rf"^{name} takes points"):
            query("a")
        assert query([10.0, 10.0, 20.0]).shape == query([[10.0, 10.0, 20.0]]).shape == (1,)
    assert grid.collides([[np.nan, 10.0, 20.0]])[0]  # (a NaN point is outside the volume)
    with pytest.raises(GatetraceError, match=r"^check_route's start takes a point \(x, y, z\)"):
        grid.check_route((10.0, 20.0), (100.0, 100.0, 20.0), "pair")
    with pytest.raises(GatetraceError, match=r"^build_grid takes a City \(builtin_city\(name\)"):
        build_grid("small")
    with pytest.raises(GatetraceError, match=r"^grid resolution must be in .*, got 2 m$"):
        build_grid(small_city(), res="2")
    assert build_grid(small_city(), res=np.float32(4.0)).res == 4.0
    with pytest.raises(GatetraceError, match=r"^the Manhattan config must be a ManhattanConfig "):
        manhattan_city(3)


def test_save_model_names_its_arguments_order_and_kind(tmp_path: Path) -> None:
    # (save_model(policy, path), export_onnx's order, and save_model(path, "x") were each an
    # AttributeError: 'str' object has no attribute 'config')
    from gatetrace.policy import GroupGatedPolicy, policy_preset
    from gatetrace.train import load_policy, save_model

    policy = GroupGatedPolicy(policy_preset("cpu"))
    out = tmp_path / "m.safetensors"
    with pytest.raises(GatetraceError, match=r"^save_model takes \(path, policy\), got the policy"):
        save_model(policy, out)
    with pytest.raises(GatetraceError, match=r"^the policy to save must be a GroupGatedPolicy "):
        save_model(out, "policy")
    assert list(tmp_path.iterdir()) == []
    save_model(out, policy)
    assert load_policy(out)[0].config == policy.config


def test_distribution_shift_names_logits_of_another_kind_or_shape() -> None:
    # (a NumPy array was an AttributeError: no attribute 'double'; two shapes torch's
    # RuntimeError of broadcasting)
    import numpy as np
    import torch

    from gatetrace.explain import distribution_shift

    with pytest.raises(GatetraceError, match=r"^distribution_shift's p_logits must be a tensor"):
        distribution_shift(np.zeros((2, 3, 3)), torch.zeros(2, 3, 3))
    with pytest.raises(GatetraceError, match=r"^distribution_shift's q_logits .*got shape \(3,\)$"):
        distribution_shift(torch.zeros(2, 3), torch.zeros(3))
    with pytest.raises(GatetraceError, match=r"one shape, got \(2, 3, 3\) and \(2, 3, 2\)$"):
        distribution_shift(torch.zeros(2, 3, 3), torch.zeros(2, 3, 2))
    tv, kl = distribution_shift(torch.zeros(2, 3, 3), torch.zeros(2, 3, 3))
    assert tv.tolist() == kl.tolist() == [0.0, 0.0]


def test_a_replay_of_a_path_names_the_policy_or_the_traces() -> None:
    # (each was an AttributeError: 'str' object has no attribute 'config' / 'eval' / 'meta')
    from gatetrace.explain import check_trace_of, explain, replay
    from gatetrace.policy import GroupGatedPolicy, policy_preset

    tr = synthetic_traces(1, 5)
    run = str(PRETRAINED / "unconstrained")
    for call in (lambda: explain(run, tr), lambda: replay(run, tr),
                 lambda: check_trace_of(tr, None, None, "t")):  # fmt: skip
        with pytest.raises(GatetraceError, match=r"^the policy must be a GroupGatedPolicy \("):
            call()
    with pytest.raises(GatetraceError, match=r"^the traces to replay must be a Traces "):
        replay(GroupGatedPolicy(policy_preset("cpu")), "t.parquet")
