"""The analysis protocol: pure functions over arrays, and the protocol over a trace file.

Modules: :mod:`.stats` (shares, uplift, band statistics), :mod:`.correlation` (Spearman matrix,
MAC, DI, PC1 ratio, CAIR, residualized structure), :mod:`.dtw` (numba DTW with its path),
:mod:`.alignment` (series per category, delta, z-normalization, Spearman), :mod:`.protocol`
(:func:`analyze_traces`, :func:`analyze_file`, :func:`write_results`, :func:`load_results`).
"""

from gatetrace.analysis.protocol import (
    AnalysisConfig,
    AnalysisResults,
    analyze_file,
    analyze_traces,
    load_results,
    write_results,
)
from gatetrace.analysis.undefined import Undefined

__all__ = [
    "AnalysisConfig",
    "AnalysisResults",
    "Undefined",
    "analyze_file",
    "analyze_traces",
    "load_results",
    "write_results",
]
