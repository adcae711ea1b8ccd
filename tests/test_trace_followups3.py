"""Follow-ups of the trace recording's review: the evaluations' refusals, …"""

from __future__ import annotations

import pytest

from gatetrace.errors import GatetraceError
from gatetrace.trace.evaluate import evaluate_policy
from gatetrace.trace.preferences import evaluate_preferences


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
