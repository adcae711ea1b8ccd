"""The group-gated recurrent policy of paper §3.2: encoders, gates, fusion, LSTM and heads."""

from gatetrace.policy.config import GATE_VARIANTS, PRESETS, PolicyConfig, policy_preset
from gatetrace.policy.network import GroupEncoder, GroupGatedPolicy, lstm_with_resets
from gatetrace.policy.outputs import PolicyOutput

__all__ = [
    "GATE_VARIANTS",
    "PRESETS",
    "GroupEncoder",
    "GroupGatedPolicy",
    "PolicyConfig",
    "PolicyOutput",
    "lstm_with_resets",
    "policy_preset",
]
