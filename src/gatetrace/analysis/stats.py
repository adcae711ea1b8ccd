"""Share band and uplift statistics (SPEC §8, paper §4.2, Figs. 6–7).

For raw gates ``g`` of shape ``[T, K]`` (T steps, K categories):

- share (paper eq. 14):  p_{t,k} = g_{t,k} / (Σ_j g_{t,j} + ε),  ε = 1e-8 by default here (the
  protocol reads the shares that the policy wrote into the trace, with its ``gate_eps``);
- uplift over the 0.5 baseline:  u_{t,k} = (g_{t,k} − 0.5) / 0.5 × 100 %.

Band statistics of a series x_{·,k} over time: mean, std (population, ddof = 0), coefficient of
variation CV = std / |mean| × 100 %, min, max and range = max − min. Shares are reported in percent
(p × 100) so that the numbers read like the paper's "12.45 %–15.44 %".
"""

from __future__ import annotations

import numpy as np

from gatetrace.analysis.undefined import Stat, Undefined
from gatetrace.errors import counted

__all__ = ["SHARE_EPS", "UPLIFT_CV_NOTE", "band_stats", "shares", "uplift", "uplift_cv_note"]

SHARE_EPS = 1e-8

#: The note on an uplift row whose |mean| is below its std (:func:`uplift_cv_note`).
UPLIFT_CV_NOTE = (
    "|mean| below the std: the CV measures how near the mean is to the 0.5 baseline, not the spread"
)


def shares(gates: np.ndarray, eps: float = SHARE_EPS) -> np.ndarray:
    """``[T, K]`` gates → ``[T, K]`` shares p = g / (Σg + ε); each row sums to at most 1."""
    g = np.asarray(gates, dtype=np.float64)
    return g / (g.sum(axis=-1, keepdims=True) + eps)


def uplift(gates: np.ndarray) -> np.ndarray:
    """``[T, K]`` gates → ``[T, K]`` uplift (g − 0.5) / 0.5 × 100, in percent."""
    return (np.asarray(gates, dtype=np.float64) - 0.5) / 0.5 * 100.0


def band_stats(x: np.ndarray, names: tuple[str, ...] | list[str]) -> dict[str, dict[str, Stat]]:
    """Per-category band statistics of ``x`` (``[T, K]``) over time.

    Returns ``{name: {"mean", "std", "cv_pct", "min", "max", "range"}}``. Every statistic is
    :class:`Undefined` when the column is empty or holds a NaN or an infinity; CV alone is
    undefined when the mean is zero (it divides by the mean). CV uses |mean| so that a
    negative-mean uplift series still gets a positive relative spread. A constant column has
    its value as mean and std 0 exactly (not the rounding of the mean's sum), and every
    column's mean lies in [min, max] (the sum's rounding may not move it out).
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != len(names):
        raise ValueError(f"band_stats expects [T, {len(names)}], got {x.shape}")
    out: dict[str, dict[str, Stat]] = {}
    for k, name in enumerate(names):
        col = x[:, k]
        keys = ("mean", "std", "cv_pct", "min", "max", "range")
        if col.size == 0:
            out[name] = dict.fromkeys(keys, Undefined(f"{name} has no samples"))
            continue
        if not np.all(np.isfinite(col)):
            bad = int(np.count_nonzero(~np.isfinite(col)))
            why = Undefined(f"{name} holds {counted(bad, 'NaN or infinite value')}")
            out[name] = dict.fromkeys(keys, why)
            continue
        lo, hi = float(col.min()), float(col.max())
        # a constant series: its own value and no spread (rounding in the mean left a std of
        # 7e-15 for 4,155 steps of 30.05…, and a CV of 2e-14 % for a constant gate); else the
        # mean within [min, max] (the rounding of the sum put that of 202.2,
        # 202.20000000000002, 202.2 at 202.19999999999996, below the minimum)
        if lo == hi:
            mean, std = lo, 0.0
        else:
            mean, std = min(max(float(col.mean()), lo), hi), float(col.std())
        cv: Stat = (
            std / abs(mean) * 100.0
            if mean != 0.0
            else Undefined(f"{name} has mean 0, CV divides by it")
        )
        out[name] = {"mean": mean, "std": std, "cv_pct": cv, "min": lo, "max": hi, "range": hi - lo}
    return out


def uplift_cv_note(row: dict[str, Stat]) -> str:
    """:data:`UPLIFT_CV_NOTE` for a row of uplift band statistics whose |mean| is below its
    std, else "". The uplift's zero is the 0.5 baseline, not a zero of the gate, so its CV
    grows without bound as the mean gate nears 0.5 whatever the spread (2,218 % for a gate
    averaging 0.51): read as a large spread, it is not one."""
    mean, std = row.get("mean"), row.get("std")
    if isinstance(mean, float) and isinstance(std, float) and abs(mean) < std:
        return UPLIFT_CV_NOTE
    return ""
