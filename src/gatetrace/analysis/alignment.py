"""Alignment of a category's priority series with its observation series (SPEC §8, Table 3).

For category k of a trajectory with T steps:

- priority series: the share p_{t,k} (paper eq. 14), t = 0 … T − 1;
- observation series: the group's observation o_t^k ∈ R^{d_k} reduced to one number per step,
  x_t = o_t^k when d_k = 1 and the Euclidean norm x_t = ‖o_t^k‖₂ when d_k > 1. For the default
  grouping this is: goal → normalized distance to the target, kinematics → normalized speed,
  wind → normalized local wind speed, position → norm of the normalized position, signal → the
  coverage indicator, penalty → ‖(ω0, ω1)‖ (constant within an episode, so undefined), distance →
  normalized clearance;
- delta series (the one-second delta): y_t = ‖o_t^k − o_{t−n}^k‖₂ for t = n … T − 1 with
  n = steps per second, paired with p_{t,k} over the same t (for d_k = 1, y_t = |x_t − x_{t−n}|);
  with ``delta_of="series"`` y_t = |x_t − x_{t−n}| of the reduced series for every group (the
  change of the norm, not the norm of the change: for the wind, a turn at constant speed is 0);
- z-normalization: z(x) = (x − mean x) / std x with the population std (ddof = 0);
- DTW distance d between z(p) and z(x): :mod:`gatetrace.analysis.dtw` (local cost |·|, symmetric1
  steps, divided by the path length, optional Sakoe–Chiba window);
- Spearman ρ between p_t and x_t at matched indices (the same t), with a two-sided p-value:
  for N ≤ :data:`EXACT_P_MAX_N` the exact permutation p = P(|ρ_π| ≥ |ρ|) over all N! orderings
  of one series' ranks (ties kept), since the t approximation below gave p = 0 at |ρ| = 1 with
  N = 3, where one ordering in three is as monotone (p = 1/3); above it, the p of the t
  statistic t = ρ √((N − 2)/(1 − ρ²)) on N − 2 degrees of freedom (as scipy's ``spearmanr``),
  except at |ρ| = 1 (t infinite, p = 0 there), where it is the exact chance of so perfect an
  ordering, 2 · Π tᵢ! / N! (tᵢ the sizes of the ties; Π tᵢ! / N! where the tie sizes, in the
  order of the values, do not read the same reversed, since then only one sign is perfect).

- the same p allowing for autocorrelation, p*: consecutive steps of a share and an
  observation are not independent samples, so the p above is too small. Bartlett's effective
  number of independent pairs (as Pyper and Peterman, 1998, use it for correlations of
  autocorrelated series), on the two series' ranks,

      1 / N* = 1/N + (2/N) Σ_{j=1}^{J} ((N − j)/N) r_x(j) r_y(j),   J = N // 5,

  with r(j) the sample autocorrelation at lag j (Σ_t (a_t − ā)(a_{t+j} − ā) / Σ_t (a_t − ā)²),
  N* at most N; then p* = max(p, p_t(N*)), with p_t(N*) the Student's t p above on N* − 2
  degrees of freedom (a non-whole number) and, at |ρ| = 1, the chance 2 / Γ(N* + 1) of so
  perfect an ordering of N* independent samples. So p* ≥ p, and p* = p where the series show
  no common autocorrelation (N* = N): for N ≤ :data:`EXACT_P_MAX_N` the exact p, not the t p
  on N − 2 degrees of freedom that it replaces, which exceeds it for some ties (0.859 against
  0.733 for 0, 0, 1, 1, 2 and 1, 1, 0, 0, 2). Undefined, with the reason, when N* ≤ 2.

A series shorter than 3 samples, holding NaN, or constant gives :class:`Undefined` DTW and ρ with
the reason; so does a delta when T ≤ n + 2.
"""

from __future__ import annotations

import functools
import itertools
import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.fft import next_fast_len
from scipy.stats import false_discovery_control, norm, rankdata
from scipy.stats import t as student_t

from gatetrace.analysis.undefined import Stat, Undefined, check_series
from gatetrace.errors import counted

__all__ = [
    "ACF_LAG_DIVISOR",
    "DELTA_OF",
    "EXACT_P_MAX_N",
    "FDR_METHODS",
    "MAX_TREND_DEGREE",
    "MIN_SAMPLES",
    "P_FLOOR",
    "P_LEVELS",
    "PairSeries",
    "add_q_values",
    "delta_magnitude",
    "effective_pairs",
    "false_discovery_q",
    "format_p",
    "observation_series",
    "pair_series",
    "spearman",
    "spearman_all",
    "spearman_effective",
    "spearman_net_of_time",
    "spearman_net_of_time_all",
    "spearman_with_net_of_time",
    "stouffer_signed",
    "znorm",
]

MIN_SAMPLES = 3
#: Up to this many samples, Spearman's p is the exact permutation p (8! = 40,320 orderings,
#: about 3 ms a series; 9! took 38 ms, which many short trajectories would add up).
EXACT_P_MAX_N = 8


#: Autocorrelations up to lag N // this enter the effective sample size (Pyper and Peterman's
#: cut-off: the sample autocorrelation at longer lags is mostly noise).
ACF_LAG_DIVISOR = 5

#: The highest degree of the trend in time that ρ net of time can take out.
MAX_TREND_DEGREE = 5

#: The corrections for testing many alignments at once: Benjamini–Hochberg, Benjamini–Yekutieli.
FDR_METHODS = ("bh", "by")

#: The significance levels a printed p-value is read against (besides the analysis's α).
P_LEVELS = (0.05, 0.01, 0.001)

#: The smallest p the analysis gives: the smallest positive normal double (2.2e-308). A p
#: whose value lies below it (a long, near-monotone pair: Student's t p of ρ 0.9994 over
#: 3,000 steps underflowed to 0.0) is this bound, an upper bound of the true p, and prints
#: "≤ 2.2e-308" (:func:`format_p`), never a bare 0.
P_FLOOR = float(np.finfo(np.float64).tiny)


def _floored(p: float) -> float:
    """``p`` no smaller than :data:`P_FLOOR` (a p that underflowed is that upper bound)."""
    return max(float(p), P_FLOOR)


def format_p(p: Any, alpha: float | None = None) -> str:
    """A p-value as text that reads on the same side of every level it is read against
    (:data:`P_LEVELS` and ``alpha``) as ``p`` itself: 3 decimals (3 significant digits below
    0.001), or the fewest more that keep that side: 0.04999 prints "0.04999", not "0.050", and
    0.0009996 "0.0009996", not "0.001". A p at or below :data:`P_FLOOR` (one that underflowed)
    prints "≤ 2.2e-308", not "0.000". Not a number: "undefined". (The CSVs write p as the
    number itself, :func:`gatetrace._io.csv_float`.)"""
    if isinstance(p, bool) or not isinstance(p, (int, float)) or not math.isfinite(p):
        return "undefined"
    p = float(p)
    if 0.0 <= p <= P_FLOOR:
        return f"≤ {P_FLOOR:.2g}"
    levels = (*P_LEVELS, *(() if alpha is None else (float(alpha),)))
    first, spec = 3, ("f" if abs(p) >= 1e-3 else "g")
    for digits in range(first, 18):
        text = f"{p:.{digits}{spec}}"
        if all((float(text) < t) == (p < t) for t in levels):
            return text
    return repr(p)  # (17 significant digits always read back as p itself)


@functools.cache
def _orderings(n: int) -> np.ndarray:
    """``[n!, n]`` every ordering of ``range(n)`` (int8; n ≤ :data:`EXACT_P_MAX_N`)."""
    return np.array(list(itertools.permutations(range(n))), dtype=np.int8)


def _exact_p(rx: np.ndarray, ry: np.ndarray, rho: float) -> float:
    """P(|ρ_π| ≥ |ρ|) over all orderings π of the centred ranks ``ry`` against ``rx``."""
    rho_pi = ry[_orderings(rx.size)] @ rx / np.sqrt(np.dot(rx, rx) * np.dot(ry, ry))
    return float(np.mean(np.abs(rho_pi) >= abs(rho) * (1.0 - 1e-12)))


def _perfect_p(ranks: np.ndarray) -> float:
    """The chance of |ρ| = 1 among all orderings: s · Π tᵢ! / N! (tᵢ the tie sizes in the
    order of the values), s = 2 where the tie sizes read the same reversed and 1 where not:
    then only one sign can be perfect (ties 2, 1, …, 1 ascending have no perfect ordering of
    the other sign, and 2 · Π tᵢ! / N! was twice the permutation p)."""
    _, ties = np.unique(ranks, return_counts=True)
    logs = sum(math.lgamma(t + 1.0) for t in ties) - math.lgamma(ranks.size + 1.0)
    signs = 2.0 if np.array_equal(ties, ties[::-1]) else 1.0
    return min(1.0, _floored(signs * math.exp(logs)))


def observation_series(obs_group: np.ndarray) -> np.ndarray:
    """``[T, d]`` group observation → ``[T]``: the value if d = 1, else the Euclidean norm."""
    o = np.asarray(obs_group, dtype=np.float64)
    if o.ndim == 1:
        return o.copy()
    return o[:, 0].copy() if o.shape[1] == 1 else np.sqrt((o * o).sum(axis=1))


DELTA_OF = ("vector", "series")
"""What the one-second delta is taken of: the group's observation vector, or its reduced series."""


def delta_magnitude(obs_group: np.ndarray, n: int, of: str = "vector") -> np.ndarray:
    """``[T, d]`` → ``[T − n]``: y_t = ‖o_t − o_{t−n}‖₂ for t = n … T − 1 (empty if T ≤ n);
    ``of="series"``: y_t = |x_t − x_{t−n}| with x = :func:`observation_series` (obs_group)."""
    if n < 1:
        raise ValueError(f"delta lag must be ≥ 1 step, got {n}")
    if of not in DELTA_OF:
        raise ValueError(f"delta_of must be one of {DELTA_OF}, got {of!r}")
    o = np.asarray(obs_group, dtype=np.float64)
    if o.ndim == 1 or of == "series":
        o = observation_series(o)[:, None]
    if o.shape[0] <= n:
        return np.zeros(0)
    with np.errstate(invalid="ignore", over="ignore"):  # inf − inf is NaN: undefined later
        d = o[n:] - o[:-n]
        return np.sqrt((d * d).sum(axis=1))


def znorm(x: np.ndarray) -> np.ndarray:
    """(x − mean) / std with the population std; the caller checks the series is not constant."""
    x = np.asarray(x, dtype=np.float64)
    return (x - x.mean()) / x.std()


def _centred_ranks(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray] | Undefined:
    """The average-tie ranks of ``x`` and ``y`` less their mean, or why there is no ρ."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape:
        raise ValueError(f"spearman needs equal lengths, got {x.shape} and {y.shape}")
    for s, name in ((x, "first series"), (y, "second series")):
        bad = check_series(s, name, MIN_SAMPLES)
        if bad is not None:
            return bad
    rx = rankdata(x)
    ry = rankdata(y)
    rx -= rx.mean()
    ry -= ry.mean()
    return rx, ry


def _rho_p(rx: np.ndarray, ry: np.ndarray) -> tuple[float, float]:
    """Spearman's ρ and p of centred ranks (see :func:`spearman`)."""
    rho = float(np.dot(rx, ry) / np.sqrt(np.dot(rx, rx) * np.dot(ry, ry)))
    rho = min(1.0, max(-1.0, rho))
    if rx.size <= EXACT_P_MAX_N:
        return rho, _exact_p(rx, ry, rho)
    if abs(rho) >= 1.0:
        return rho, _perfect_p(ry)
    return rho, _t_p(rho, float(rx.size))


def spearman(x: np.ndarray, y: np.ndarray) -> tuple[Stat, Stat]:
    """Spearman ρ and two-sided p-value of ``x``, ``y`` (``[N]`` each) at matched indices.

    ρ = Pearson correlation of the average-tie ranks; p exact by permutation for
    N ≤ :data:`EXACT_P_MAX_N`, else from Student's t with N − 2 degrees of freedom, and at
    |ρ| = 1 the exact 2 · Π tᵢ! / N! (Π tᵢ! / N! for ties that are not symmetric; see the
    module docstring). Undefined when N < 3, either
    series holds NaN or is constant.
    """
    ranks = _centred_ranks(x, y)
    if isinstance(ranks, Undefined):
        return ranks, ranks
    return _rho_p(*ranks)


def _autocorrelation(a: np.ndarray, lags: int) -> np.ndarray:
    """``[lags]`` sample autocorrelation r(1) … r(lags) of ``a`` (``[N]``, not constant)."""
    c = a - a.mean()
    size = next_fast_len(2 * c.size)  # (zero-padded past 2N − 1: no wrap-around)
    f = np.fft.rfft(c, size)
    full = np.fft.irfft(f * np.conj(f), size)
    return full[1 : lags + 1] / full[0]


def effective_pairs(x: np.ndarray, y: np.ndarray) -> float:
    """Bartlett's effective number N* of independent pairs of ``x``, ``y`` (``[N]`` each, not
    constant): 1/N* = 1/N + (2/N) Σ_{j ≤ N // 5} ((N − j)/N) r_x(j) r_y(j), N* ≤ N."""
    n = x.size
    lags = n // ACF_LAG_DIVISOR
    if lags == 0:
        return float(n)
    j = np.arange(1, lags + 1)
    shared = float(np.sum((n - j) / n * _autocorrelation(x, lags) * _autocorrelation(y, lags)))
    inverse = (1.0 + 2.0 * shared) / n
    return float(n) if inverse <= 1.0 / n else 1.0 / inverse


def spearman_all(x: np.ndarray, y: np.ndarray) -> tuple[Stat, Stat, Stat, Stat]:
    """ρ, p, N* and p* of ``x``, ``y`` (``[N]`` each), ranking each series once: the values of
    :func:`spearman` and :func:`spearman_effective`."""
    ranks = _centred_ranks(x, y)
    if isinstance(ranks, Undefined):
        return ranks, ranks, ranks, ranks
    return _spearman_of_ranks(*ranks)


def _spearman_of_ranks(rx: np.ndarray, ry: np.ndarray) -> tuple[Stat, Stat, Stat, Stat]:
    """:func:`spearman_all` of the centred ranks ``rx``, ``ry``."""
    rho, p = _rho_p(rx, ry)
    n_eff = effective_pairs(rx, ry)
    if n_eff >= rx.size:  # (no autocorrelation to allow for: p itself, for N ≤ EXACT_P_MAX_N the
        return rho, p, n_eff, p  # exact p, which Student's t on N − 2 exceeded for some ties)
    if n_eff <= 2.0:
        why = Undefined(
            f"the series' autocorrelation leaves {n_eff:.2f} effective independent pairs of "
            f"{rx.size}; a p needs more than 2"
        )
        return rho, p, n_eff, why
    return rho, p, n_eff, max(p, _t_p(rho, n_eff))


def _t_p(rho: float, samples: float) -> float:
    """The two-sided p of a correlation ``rho`` of ``samples`` independent pairs (a non-whole
    number where it is an effective one): Student's t on ``samples`` − 2 degrees of freedom
    and, at |ρ| = 1 (t infinite), the chance 2 / Γ(samples + 1) of so perfect an ordering."""
    if abs(rho) >= 1.0:
        return min(1.0, _floored(2.0 * math.exp(-math.lgamma(samples + 1.0))))
    dof = samples - 2.0
    tstat = rho * math.sqrt(dof / ((1.0 - rho) * (1.0 + rho)))
    return _floored(2.0 * student_t.sf(abs(tstat), dof))


def spearman_effective(x: np.ndarray, y: np.ndarray) -> tuple[Stat, Stat]:
    """N* and p*: Spearman's two-sided p allowing for the series' autocorrelation.

    N* = :func:`effective_pairs` of the two series' ranks; p* = max(p, p_t(N*)), p the p of
    :func:`spearman` and p_t(N*) Student's t p on N* − 2 degrees of freedom (at |ρ| = 1:
    2 / Γ(N* + 1)). Undefined where :func:`spearman` is, or when N* ≤ 2.
    """
    return spearman_all(x, y)[2:]


def false_discovery_q(p: Any, method: str = "bh") -> np.ndarray:
    """The q-values of a family of p-values: the smallest false discovery rate at which each
    test is a discovery, so that rejecting every q < α keeps the expected share of false
    discoveries among the rejections at most α.

    ``method`` "bh": Benjamini and Hochberg (1995), q_(i) = min_{j ≥ i} m p_(j) / j over the
    ascending p_(1) ≤ … ≤ p_(m), capped at 1; valid for independent or positively dependent
    tests. "by": Benjamini and Yekutieli (2001), the same times Σ_{k ≤ m} 1/k; valid under any
    dependence. SciPy's :func:`scipy.stats.false_discovery_control` computes them. An empty
    family gives an empty array.
    """
    if method not in FDR_METHODS:
        raise ValueError(f"method must be one of {FDR_METHODS}, got {method!r}")
    a = np.asarray(p, dtype=np.float64)
    if a.ndim != 1 or not np.all((a >= 0.0) & (a <= 1.0)):
        raise ValueError("p must be a 1-D array of p-values in [0, 1]")
    if a.size == 0:
        return a.copy()
    return np.asarray(false_discovery_control(a, method=method), dtype=np.float64)


def spearman_net_of_time_all(
    x: np.ndarray, y: np.ndarray, t: np.ndarray, degree: int = 1
) -> tuple[Stat, Stat]:
    """ρ net of time and its p*: Spearman's partial rank correlation of ``x`` and ``y`` given
    ``t`` (``[N]`` each; the steps), ρ_xy·t = (ρ_xy − ρ_xt ρ_yt) / √((1 − ρ_xt²)(1 − ρ_yt²)), and
    its two-sided p allowing for autocorrelation.

    A share and an observation that both drift over a flight correlate whatever links them;
    ρ_xy·t is what is left of their ρ once each one's rank correlation with time is taken out.
    It equals the correlation of the residuals e_x, e_y of the two series' centred ranks after
    a least-squares line in the rank of time, and its p* is that of :func:`spearman_all` on
    them, with one degree of freedom fewer for the line: N* = :func:`effective_pairs` of e_x
    and e_y (their autocorrelation, not that of the trend), p = the t p on N − 3 degrees of
    freedom, p* = max(p, the t p on N* − 3); at |ρ_xy·t| = 1, where t is infinite, the chance
    2 / Γ(N) (2 / Γ(N*) for p*) of a perfect ordering of N − 1 independent samples.

    ``degree`` d > 1 takes out a polynomial of degree d in the rank of time instead of the
    line (a trend that rises and falls, which the line leaves in): the residuals are those of
    that least-squares fit, and each of the d terms costs a degree of freedom (N − 2 − d and
    N* − 2 − d; 2 / Γ(N − d + 1) at |ρ| = 1). Undefined where :func:`spearman` is, with fewer
    than d + 3 samples, when the times take fewer than d + 1 distinct values (no trend of
    degree d fits them), when either series is fitted exactly by the trend (d = 1: monotone in
    time; nothing of it is left net of time), and (p* only) when N* ≤ d + 2. A ValueError when
    ``t`` is not of the series' length or holds NaN."""
    d = _checked_degree(degree)
    ranks = _centred_ranks(x, y)
    if isinstance(ranks, Undefined):
        return ranks, ranks
    return _net_of_time(*ranks, t, d)


def _checked_degree(degree: Any) -> int:
    """``degree`` as an int, or a ValueError naming it."""
    if not (isinstance(degree, numbers.Integral) and not isinstance(degree, bool)) or not (
        1 <= degree <= MAX_TREND_DEGREE
    ):
        raise ValueError(
            f"degree must be a whole number in [1, {MAX_TREND_DEGREE}], got {degree!r}"
        )
    return int(degree)


def _time_ranks(t: np.ndarray) -> tuple[np.ndarray, int]:
    """The average-tie ranks of the times ``t``, less their mean (the steps of a series run
    strictly upward, whose ranks are 1 … N without a sort), and how many distinct times there
    are; a ValueError if a time is NaN (which has no rank)."""
    t = np.asarray(t, dtype=np.float64)
    if t.size > 1 and bool(np.all(t[1:] > t[:-1])):
        rt = np.arange(1.0, t.size + 1.0)
        return rt - rt.mean(), t.size
    if np.isnan(t).any():
        raise ValueError("the times must not hold NaN")
    rt = rankdata(t)
    return rt - rt.mean(), int(np.unique(rt).size)


def _net_of_time(rx: np.ndarray, ry: np.ndarray, t: np.ndarray, d: int) -> tuple[Stat, Stat]:
    """:func:`spearman_net_of_time_all` of the centred ranks ``rx``, ``ry``."""
    n = rx.size
    if np.shape(t) != rx.shape:
        raise ValueError(f"the times must be of the series' length {n}, got {np.shape(t)}")
    if n < d + 3:
        why = Undefined(
            f"{n} samples: a correlation net of a degree-{d} trend in time needs at least {d + 3}"
            if d > 1
            else f"{n} samples: a correlation net of time needs at least 4"
        )
        return why, why
    rt, distinct = _time_ranks(t)
    if distinct <= d:  # (a degree-d trend in fewer than d + 1 times is no fit: its terms repeat)
        why = Undefined(
            f"the times take {distinct} distinct values; a correlation net of a degree-{d} "
            f"trend in time needs at least {d + 1}"
        )
        return why, why
    if d == 1:
        tt = float(np.dot(rt, rt))
        ex = rx - (float(np.dot(rx, rt)) / tt) * rt
        ey = ry - (float(np.dot(ry, rt)) / tt) * rt
    else:  # (the powers of the time rank scaled to [−1, 1], orthonormalised: well conditioned)
        u = rt / float(np.max(np.abs(rt)))
        basis, _ = np.linalg.qr(np.vander(u, d + 1))
        ex = rx - basis @ (basis.T @ rx)
        ey = ry - basis @ (basis.T @ ry)
    # (d = 1: 1 − ρ_xt² = ‖e‖² / ‖r‖²) nothing, to rounding, is left of a series on the trend:
    # the rounding of e is about √N ε ‖r‖ (‖e‖²/‖r‖² 6e-29 at N = 10⁵), while a series one swap
    # off the trend keeps ‖e‖²/‖r‖² ≈ 24 / N³ (2.4e-14 there, under a fixed 1e-12)
    tol = (1e3 * n * np.finfo(np.float64).eps) ** 2
    for e, r, name in ((ex, rx, "first series"), (ey, ry, "second series")):
        if float(np.dot(e, e)) <= tol * float(np.dot(r, r)):
            why = Undefined(
                f"the {name} follows a degree-{d} trend in time: nothing of it is left net of time"
                if d > 1
                else f"the {name} is monotone in time: nothing of it is left net of time"
            )
            return why, why
    rho = float(np.dot(ex, ey) / math.sqrt(float(np.dot(ex, ex)) * float(np.dot(ey, ey))))
    if abs(rho) >= 1.0 - 1e-12:  # (residuals that match, to rounding: 0.9999999999999998 took
        rho = math.copysign(1.0, rho)  # the t p, 1.9e-8, for the 1/12 of a perfect ordering)

    # (the samples less the trend's d terms: N − d, then N* − d)
    p = _t_p(rho, float(n - d))
    n_eff = effective_pairs(ex, ey)
    if n_eff <= d + 2.0:
        return rho, Undefined(
            f"the residuals' autocorrelation leaves {n_eff:.2f} effective independent pairs "
            f"of {n}; a p net of time needs more than {d + 2}"
        )
    return rho, max(p, _t_p(rho, n_eff - d))


def spearman_with_net_of_time(
    x: np.ndarray, y: np.ndarray, t: np.ndarray, degree: int = 1
) -> tuple[Stat, Stat, Stat, Stat, Stat, Stat]:
    """ρ, p, N*, p* (:func:`spearman_all`) and ρ net of time and its p*
    (:func:`spearman_net_of_time_all`) of ``x``, ``y`` at the times ``t``, ranking each series
    once: the same values as the two functions."""
    d = _checked_degree(degree)
    ranks = _centred_ranks(x, y)
    if isinstance(ranks, Undefined):
        return (ranks,) * 6
    return (*_spearman_of_ranks(*ranks), *_net_of_time(*ranks, t, d))


def spearman_net_of_time(x: np.ndarray, y: np.ndarray, t: np.ndarray, degree: int = 1) -> Stat:
    """Spearman's ρ of ``x`` and ``y`` net of time (``[N]`` each, ``t`` the steps): the partial
    rank correlation of :func:`spearman_net_of_time_all`, without its p."""
    return spearman_net_of_time_all(x, y, t, degree)[0]


def add_q_values(items: list[dict[str, Any]], p_key: str, q_key: str, method: str) -> int:
    """Write into each of ``items`` (dicts) under ``q_key`` the q-value of its ``p_key`` among
    the defined p of all of them, one family (:func:`false_discovery_q`); where the p is
    undefined, the q is that same :class:`Undefined`. Returns the family's size."""
    tested = [x for x in items if not isinstance(x[p_key], Undefined)]
    for x in items:
        x[q_key] = x[p_key]
    for x, q in zip(tested, false_discovery_q([x[p_key] for x in tested], method), strict=True):
        x[q_key] = float(q)
    return len(tested)


def stouffer_signed(rho: Any, p: Any, what: str = "p*") -> tuple[Stat, Stat]:
    """(Z, p) pooling independent two-sided tests of one relation, keeping their signs: each
    test's z_i = sign(ρ_i) Φ⁻¹(1 − p_i / 2), Z = Σ z_i / √n, and the two-sided p = 2 Φ(−|Z|)
    (Stouffer's method on signed z; Whitlock 2005). Correlations of one sign in every test pool
    to a small p; of opposite signs they cancel, as they should for a relation said to hold
    across trajectories. The tests must be independent (separate episodes are) and each p
    valid (p* is, and conservative, so the pooled p is conservative too). Undefined with no
    test; a p of 1 or a ρ of 0 adds z = 0; a p of 0 (one that underflowed: 2/Γ(N* + 1) at
    |ρ| = 1 is 0 in floating point from N* ≈ 171) counts as the smallest positive normal
    double, :data:`P_FLOOR`."""
    r = np.asarray(rho, dtype=np.float64)
    q = np.asarray(p, dtype=np.float64)
    if r.shape != q.shape or r.ndim != 1:
        raise ValueError("rho and p must be 1-D arrays of one length")
    if not np.all((q >= 0.0) & (q <= 1.0)) or not np.all(np.isfinite(r)):
        raise ValueError("p must lie in [0, 1] and rho be finite")
    if r.size == 0:
        why = Undefined(f"no trajectory has a defined {what} to pool")
        return why, why
    z = np.sign(r) * norm.isf(np.maximum(q, P_FLOOR) / 2.0)
    big = float(np.sum(z) / math.sqrt(r.size))
    return big, float(min(1.0, _floored(2.0 * norm.sf(abs(big)))))


@dataclass(frozen=True)
class PairSeries:
    """A priority series and its observation series over the same steps, or why not usable.

    Attributes:
        priority: ``[N]`` shares p_t.
        observation: ``[N]`` observation (raw reduction or one-second delta).
        steps: ``[N]`` step indices within the trajectory.
        undefined: None if both series are usable, else the reason.
    """

    priority: np.ndarray
    observation: np.ndarray
    steps: np.ndarray
    undefined: Undefined | None


def pair_series(
    share_k: np.ndarray, obs_group: np.ndarray, *, mode: str, lag: int, category: str,
    delta_of: str = "vector",
) -> PairSeries:  # fmt: skip
    """Build the (priority, observation) pair of one category of one trajectory.

    Args:
        share_k: ``[T]`` shares of category k.
        obs_group: ``[T, d_k]`` the group's observation columns.
        mode: "raw" (x_t) or "delta" (‖o_t − o_{t−lag}‖).
        lag: n, steps per second (used by "delta").
        category: the group name, for the reasons.
        delta_of: "vector" (‖o_t − o_{t−lag}‖) or "series" (|x_t − x_{t−lag}|).
    """
    p = np.asarray(share_k, dtype=np.float64)
    t = p.shape[0]
    if mode == "delta" and t <= lag + 2:
        # the trajectory, not one of its series, is too short: say so
        why = Undefined(
            f"the trajectory has {counted(t, 'step')}; the one-second delta (n = {lag}) needs more "
            f"than {lag + 2}"
        )
        steps = np.arange(lag, t) if t > lag else np.zeros(0, dtype=np.int64)
        return PairSeries(p[lag:] if t > lag else np.zeros(0), np.zeros(steps.size), steps, why)
    if mode == "raw":
        x = observation_series(obs_group)
        steps = np.arange(t)
    elif mode == "delta":
        x = delta_magnitude(obs_group, lag, delta_of)
        steps = np.arange(lag, t) if t > lag else np.zeros(0, dtype=np.int64)
        p = p[lag:] if t > lag else np.zeros(0)
    else:
        raise ValueError(f"mode must be 'raw' or 'delta', got {mode!r}")
    what = "one-second delta of the observation" if mode == "delta" else "observation"
    bad = check_series(p, f"priority share of {category!r}", MIN_SAMPLES) or check_series(
        x, f"{what} of {category!r}", MIN_SAMPLES
    )
    return PairSeries(p, x, steps, bad)
