"""Inference rollouts with a real (small, untrained) policy in the real environment."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gatetrace.errors import GatetraceError
from gatetrace.policy import GroupGatedPolicy, policy_preset
from gatetrace.trace import read_traces
from gatetrace.trace.rollout import RolloutConfig, record_traces, rollout
from gatetrace.train.checkpoint import save_model


@pytest.fixture(scope="module")
def policy() -> GroupGatedPolicy:
    torch.manual_seed(0)
    return GroupGatedPolicy(policy_preset("cpu"))


def test_rollout_records_every_field_consistently(policy: GroupGatedPolicy) -> None:
    cfg = RolloutConfig(trajectories=3, max_steps=40, preference=0.25, seed=7)
    tr = rollout(policy, "small", cfg)
    sl = tr.slices()
    assert sorted(sl) == [0, 1, 2]
    for tid, s in sl.items():
        n = s.stop - s.start
        assert 1 <= n <= 40
        np.testing.assert_array_equal(tr.step[s], np.arange(n))
        # the outcome is a named end state; a cut-off trajectory is 'truncated'
        assert tr.outcomes()[tid] in {"success", "collision", "timeout", "truncated"}
        if tr.outcomes()[tid] == "truncated":
            assert n == 40
    np.testing.assert_allclose(
        tr.shares, tr.gates / (tr.gates.sum(axis=1, keepdims=True) + 1e-6), rtol=1e-5
    )
    np.testing.assert_allclose(tr.action_probs.sum(axis=2), 1.0, rtol=1e-5)
    np.testing.assert_allclose(tr.obs[:, 13], 0.25, rtol=1e-6)  # fixed ω0 is observed
    comps = np.stack([tr.reward_components[c] for c in tr.meta.reward_components], axis=1)
    np.testing.assert_allclose(comps.sum(axis=1), tr.reward, rtol=1e-4, atol=1e-5)
    assert tr.meta.steps_per_second == 2 and tr.meta.variant == "unconstrained"
    assert "buildings" in tr.meta.extra["city"] and tr.meta.config["env"]["city"] == "small"
    again = rollout(policy, "small", cfg)
    np.testing.assert_array_equal(again.gates, tr.gates)  # same seed, same trace
    np.testing.assert_array_equal(again.position, tr.position)


def test_record_traces_from_a_model_file(policy: GroupGatedPolicy, tmp_path: Path) -> None:
    model = tmp_path / "model.safetensors"
    save_model(model, policy)
    out = record_traces(
        model,
        tmp_path / "t.parquet",
        RolloutConfig(trajectories=2, max_steps=15, deterministic=False),
        "small",
    )
    tr = read_traces(out)
    assert tr.meta.model_sha256 and len(tr.meta.model_sha256) == 64
    assert tr.meta.config["rollout"]["deterministic"] is False
    with pytest.raises(GatetraceError, match="trajectories"):
        RolloutConfig(trajectories=0)
    with pytest.raises(GatetraceError, match="preference"):
        RolloutConfig(preference=1.5)
    with pytest.raises(GatetraceError):
        record_traces(tmp_path / "missing.safetensors", tmp_path / "x.parquet")
    assert not (tmp_path / "x.parquet").exists()


def test_env_settings_come_from_the_training_run(tmp_path: Path) -> None:
    import json

    from gatetrace.trace.rollout import run_env_config
    from gatetrace.train.envs import env_section

    (tmp_path / "config.json").write_text(json.dumps({"env": env_section("small", dt_s=0.25)}))
    env = run_env_config(tmp_path / "model.safetensors")
    assert env["dt_s"] == 0.25 and env["city"] == "small"
    (tmp_path / "config.json").write_text(json.dumps({"env": {"preset": "small", "overrides": {}}}))
    assert run_env_config(tmp_path).dt_s == 0.5
    assert run_env_config(tmp_path / "a" / "b" / "model.safetensors") is None
