"""Shared test settings.

Hypothesis runs derandomized (the same examples on every machine) and without per-example
deadlines, because CI machines are shared and JIT compilation makes first examples slow.
"""

from __future__ import annotations

from hypothesis import settings

settings.register_profile("gatetrace", deadline=None, derandomize=True, max_examples=50)
settings.load_profile("gatetrace")
