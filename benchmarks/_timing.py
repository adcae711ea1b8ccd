"""Timing shared by the benchmarks."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


def best(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    """(the least wall time of ``repeat`` calls of ``fn`` in seconds, the last call's result)."""
    out, times = None, []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def per_call(step: Callable[[], Any], seconds: float, warmup: int = 3) -> float:
    """Mean wall time in seconds of ``step`` called again and again for about ``seconds``,
    after ``warmup`` calls."""
    for _ in range(warmup):
        step()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += 1
    return (time.perf_counter() - t0) / n
