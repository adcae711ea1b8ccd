"""Follow-ups on own Gymnasium envs: the traces' env description without an AsyncVectorEnv's
workers, the one wrapper walk, and the normalising wrappers' statistics read back."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from test_own_env_followups4 import Reach, _flown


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
