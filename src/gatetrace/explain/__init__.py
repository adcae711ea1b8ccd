"""Faithfulness of the gates (SPEC §9): group ablation and grouped integrated gradients of a
recorded trace, compared with the gates (docs/explain.md). Pure PyTorch and NumPy: a trace
file and its run's policy, no environment."""

from gatetrace.explain.ablation import Ablation, baseline, distribution_shift, group_ablation
from gatetrace.explain.attribution import Attribution, grouped_integrated_gradients
from gatetrace.explain.compare import compare_with_gates, group_table
from gatetrace.explain.replay import Replay, check_trace_of, replay
from gatetrace.explain.run import (
    ExplainConfig,
    Explanation,
    explain,
    explain_run,
    explanation_is_of,
    load_explanation,
    load_run,
    write_explanation,
)

__all__ = [
    "Ablation",
    "Attribution",
    "ExplainConfig",
    "Explanation",
    "Replay",
    "baseline",
    "check_trace_of",
    "compare_with_gates",
    "distribution_shift",
    "explain",
    "explain_run",
    "explanation_is_of",
    "group_ablation",
    "group_table",
    "grouped_integrated_gradients",
    "load_explanation",
    "load_run",
    "replay",
    "write_explanation",
]
