"""Follow-ups of a review of the faithfulness check (gatetrace explain) and the streaming
monitor (gatetrace monitor): the replay's check of its policy argument, and the alarm rates of
groups whose detectors do not run."""

from __future__ import annotations

from typing import Any

import pytest

from gatetrace.errors import GatetraceError
from test_rollout_followups2 import _PolicyOnADevice


def test_the_replay_takes_any_policy_that_it_can_run_and_refuses_a_path() -> None:
    """The replay asked for a torch module, so a stand-in policy that has what it uses (called,
    a config, an initial state) was refused as no policy, as rollout does not refuse it."""
    from gatetrace.explain.replay import replay
    from gatetrace.trace.synthetic import flown_by, synthetic_traces

    policy = _PolicyOnADevice()
    tr = flown_by(policy, synthetic_traces(2, [5, 4], seed=0))
    rep = replay(policy, tr)
    assert rep.n_rows == 9 and rep.max_prob_error <= 1e-6

    class NotCallable:
        config = policy.config

        def initial_state(self, n: int) -> Any:
            return policy.initial_state(n)

    for bad in ("runs/quick/train/constrained", None, NotCallable()):
        with pytest.raises(GatetraceError, match=r"^the policy must be a GroupGatedPolicy \("):
            replay(bad, tr)
