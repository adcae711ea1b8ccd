"""Follow-ups on own Gymnasium envs: the traces' env description without an AsyncVectorEnv's
workers, the one wrapper walk, and the normalising wrappers' statistics read back."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from gatetrace.errors import GatetraceError
from gatetrace.train import checkpoint as ckpt
from test_own_env_followups4 import Reach, _flown, _wrapped_pair


class Shaped(Reach):
    """Reach with a reward shaping function, given to ``gymnasium.make`` (so its spec's kwargs
    hold it: a lambda there cannot be pickled)."""

    def __init__(self, shaping: Any = None) -> None:
        self.shaping = shaping


def test_an_async_env_is_described_without_asking_its_workers(monkeypatch) -> None:
    # the description asked the workers for their spec, which each pickled back: one holding
    # a lambda made the worker raise, Gymnasium closed the env, and the traces were lost
    gym.register("gatetrace-test/Shaped-v0", entry_point=Shaped)
    try:

        def make() -> gym.Env:
            return gym.make("gatetrace-test/Shaped-v0", shaping=lambda r: 2 * r)

        env = gym.vector.AsyncVectorEnv([make] * 2, context="fork")
        assert _flown(env) == {"type": "AsyncVectorEnv", "num_envs": 2}

        def refused(self: Any, name: str) -> Any:
            raise AssertionError(f"the workers were asked for {name!r}")

        monkeypatch.setattr(gym.vector.AsyncVectorEnv, "get_attr", refused)
        wrapped = gym.wrappers.vector.RecordEpisodeStatistics(
            gym.vector.AsyncVectorEnv([Reach] * 2, context="fork")
        )
        assert _flown(wrapped) == {
            "type": "AsyncVectorEnv", "wrappers": ["RecordEpisodeStatistics"], "num_envs": 2,
        }  # fmt: skip
        # make_vec gives the vector env its own spec: the id and class are told from it
        kwargs = {"context": "fork"}
        made = gym.make_vec("gatetrace-test/Shaped-v0", 2, "async", vector_kwargs=kwargs)
        assert _flown(made) == {
            "type": "AsyncVectorEnv", "id": "gatetrace-test/Shaped-v0",
            "class": f"{__name__}.Shaped", "num_envs": 2,
        }  # fmt: skip
    finally:
        gym.registry.pop("gatetrace-test/Shaped-v0")


def test_the_wrapper_chain_is_every_layer_outermost_first() -> None:
    from gatetrace.train.env_stats import wrapper_chain

    sub = gym.wrappers.NormalizeReward(gym.wrappers.TimeLimit(Reach(), 5))
    assert [type(w) for w in wrapper_chain(sub)] == [
        gym.wrappers.NormalizeReward, gym.wrappers.TimeLimit, Reach,
    ]  # fmt: skip
    inner = gym.vector.SyncVectorEnv([Reach] * 2)
    env = gym.wrappers.vector.RecordEpisodeStatistics(gym.wrappers.vector.NormalizeReward(inner))
    chain = wrapper_chain(env)
    assert chain[0] is env and chain[-1] is inner and len(chain) == 3
    assert wrapper_chain(inner) == [inner]  # (no wrappers: the env alone)


def _flown_a_little(env: gym.vector.VectorEnv, steps: int = 6) -> gym.vector.VectorEnv:
    """``env`` reset and stepped ``steps`` times (its wrappers' statistics updated)."""
    env.reset(seed=0)
    for _ in range(steps):
        env.step(np.ones((env.num_envs, 3), dtype=np.int64))
    return env


def _checkpoint_of(env: gym.vector.VectorEnv, path: Path) -> Path:
    """A checkpoint file holding ``env``'s statistics as the trainer writes them."""
    from gatetrace.train.env_stats import env_statistics

    tensors, places = env_statistics(env)
    ckpt.write_file(path, tensors, ckpt.CHECKPOINT_FORMAT, {"env_stats": places})
    return path


@pytest.mark.parametrize("how", ["load", "resume"])
def test_the_statistics_come_back_of_the_types_the_wrappers_hold(tmp_path, how) -> None:
    # a value that was no ndarray came back a float: np.float64 is a float, so the vector
    # NormalizeReward's NumPy-scalar mean and variance came back as Python floats, on a
    # resume (checked_statistics) and in load_env_statistics alike
    from gatetrace.train.env_stats import (
        checked_statistics,
        env_statistics,
        load_env_statistics,
        restore_env_statistics,
    )

    trained = _flown_a_little(_wrapped_pair())
    fresh = _flown_a_little(_wrapped_pair(), 2)
    assert isinstance(fresh.return_rms.var, np.float64)  # (an update made it a scalar)
    if how == "load":
        load_env_statistics(_checkpoint_of(trained, tmp_path / "ckpt.safetensors"), fresh)
    else:
        tensors, places = env_statistics(trained)
        restore_env_statistics(checked_statistics(fresh, tensors, places, "ckpt"))
    pairs = [
        (fresh.return_rms, trained.return_rms),
        (fresh.env.envs[1].return_rms, trained.env.envs[1].return_rms),
        (fresh.env.envs[1].env.obs_rms, trained.env.envs[1].env.obs_rms),
    ]
    for got, want in pairs:
        for f in ("mean", "var", "count"):
            a, b = getattr(got, f), getattr(want, f)
            assert type(a) is type(b) and np.array_equal(a, b), f


def test_a_stored_tensor_of_another_shape_is_named_as_the_resume_names_it(tmp_path) -> None:
    from gatetrace.train.env_stats import env_statistics, load_env_statistics

    tensors, places = env_statistics(_flown_a_little(_wrapped_pair()))
    tensors["env_stats.2.obs_rms.mean"] = torch.zeros(3)
    path = tmp_path / "ckpt.safetensors"
    ckpt.write_file(path, tensors, ckpt.CHECKPOINT_FORMAT, {"env_stats": places})
    fresh = _wrapped_pair()
    want = (
        rf"^{path}: its 'env_stats.2.obs_rms.mean' tensor \(the obs_rms.mean of "
        r"NormalizeObservation, sub-env 0\) must have shape \(10,\), got \(3,\)$"
    )
    with pytest.raises(GatetraceError, match=want):
        load_env_statistics(path, fresh)
    assert fresh.env.envs[0].env.obs_rms.count < 1  # (nothing set)


def test_the_vector_reward_wrapper_keeps_its_running_statistics_alone(tmp_path) -> None:
    # its accumulated_reward and _prev_dones were kept and restored, though the reset that
    # follows every checkpoint, and begins every resume, zeroes them: only return_rms counts
    from gatetrace.train.env_stats import checked_statistics, env_statistics

    env = _flown_a_little(_wrapped_pair())
    tensors, places = env_statistics(env)
    assert places[0]["wrapper"] == "NormalizeReward" and places[0]["at"] == "vector env"
    assert sorted(k for k in tensors if k.startswith("env_stats.0.")) == [
        "env_stats.0.return_rms.count", "env_stats.0.return_rms.mean",
        "env_stats.0.return_rms.var",
    ]  # fmt: skip
    # why: Gymnasium's vector NormalizeReward zeroes them at a reset (if a version did not,
    # they would carry over in the uninterrupted run and a resume would have to restore them)
    sub = env.env.envs[0]
    assert env.accumulated_reward.any() and sub.discounted_reward.any()
    carried = sub.discounted_reward.copy()
    env.reset(seed=1)
    assert not env.accumulated_reward.any() and not env._prev_dones.any()
    # while a sub-env's NormalizeReward keeps its discounted sum across the reset: kept
    assert np.array_equal(sub.discounted_reward, carried)
    assert "env_stats.1.discounted_reward" in tensors
    # a checkpoint of an earlier version, which holds them too, still resumes
    old = {
        **tensors,
        "env_stats.0.accumulated_reward": torch.ones(2),
        "env_stats.0._prev_dones": torch.zeros(2),
    }
    fresh = _wrapped_pair()
    fields = [f for w, f, _ in checked_statistics(fresh, old, places, "ckpt") if w is fresh]
    assert fields == ["return_rms.mean", "return_rms.var", "return_rms.count"]


def test_a_run_folder_gives_its_newest_checkpoint_s_statistics(tmp_path) -> None:
    from gatetrace.train.env_stats import load_env_statistics

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    older = _flown_a_little(_wrapped_pair(), 2)
    newer = _flown_a_little(_wrapped_pair(), 7)
    # (by update number, as the trainer numbers them: not by the time a file was written)
    _checkpoint_of(newer, run / "checkpoints" / "ckpt_0000010.safetensors")
    _checkpoint_of(older, run / "checkpoints" / "ckpt_0000009.safetensors")
    fresh = _wrapped_pair()
    load_env_statistics(run, fresh)
    got, want = fresh.env.envs[0].env.obs_rms, newer.env.envs[0].env.obs_rms
    assert got.count == want.count != older.env.envs[0].env.obs_rms.count
    assert np.array_equal(got.mean, want.mean) and fresh.return_rms.var == newer.return_rms.var
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(GatetraceError, match=rf"^{empty} holds no checkpoint \(checkpoints/ckpt_"):
        load_env_statistics(empty, _wrapped_pair())
    with pytest.raises(GatetraceError, match=r"takes a checkpoint file or a run folder, got 3$"):
        load_env_statistics(3, _wrapped_pair())
