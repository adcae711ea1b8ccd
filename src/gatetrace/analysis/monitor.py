"""Streaming alignment monitoring: causal statistics a drone could compute on board (SPEC §9).

Everything here is causal: the value at step t reads steps 0 … t only (a test changes the
future and checks that the past stays). For one trajectory of T steps of Δt seconds, group k
with share p_{t,k} and observation series x_t (what the policy *saw*, reduced as the
alignment analysis reduces it: the value, or the Euclidean norm of a vector group,
:func:`gatetrace.analysis.alignment.observation_series`):

- rolling alignment: ρ_t = Spearman's ρ of (p_{s,k}, x_s) over the last W = ``window_s`` / Δt
  steps s = t − W + 1 … t (average-tie ranks, as :func:`~gatetrace.analysis.alignment.spearman`).
  NaN for t < W − 1 (warm-up) and for a window holding NaN or a constant series (no ranks:
  :class:`~gatetrace.analysis.undefined.Undefined` where it decides a result). Computed for all
  windows at once (a strided view, ranked along the window), each window of past steps only.
- drift detector, on ρ_t and on p_{t,k} each: the reference is the trajectory's first
  R = ``reference_s`` seconds (the statistic's defined values there), mean μ and population
  std σ, floored at σ_min (a near-constant reference would make any wobble an alarm);
  z_t = (s_t − μ) / σ; two one-sided CUSUMs (Page, 1954),
  S⁺_t = max(0, S⁺_{t−1} + z_t − k), S⁻_t = max(0, S⁻_{t−1} − z_t − k), run from the first
  step after the reference (a step whose statistic is undefined adds nothing: S is held).
  The group's alarm is the first t with S⁺_t > h or S⁻_t > h of either statistic (h one
  number, ``cusum_h``, or per group and statistic, calibrated on clean flights of other
  seeds: :func:`calibrate_thresholds`, which ``gatetrace monitor`` does by default). The
  recursion is evaluated in its closed form (Lindley's): S_t = C_t − min(0, min_{u ≤ t} C_u),
  C the cumulative sum of the increments, one pass of NumPy over the steps.
- reward drop: the rolling mean reward r̄_t over the last ``reward_window_s`` (fewer steps at
  the start) falls below L − m·|L| at some t ≥ t_f, with L the mean reward of the steps before
  the fault's start t_f and m = ``reward_margin``; or the episode fails (an outcome other than
  success and truncated) at its last step, whichever is first. A window holding a NaN or
  infinite reward has no mean; such a reward from t_f on, before any drop, leaves the drop
  :class:`~gatetrace.analysis.undefined.Undefined` (as one before t_f, which leaves no L).

The defaults (W = 10 s, R = 20 s, k = 0.5, h = 8, σ_min 0.05 for ρ and 0.005 for the share)
and why h is calibrated are in docs/monitor.md. Written by hand (about 200 lines of NumPy):
the change-point libraries (ruptures) are offline, looking at the whole series, and the
streaming detectors of river work one value at a time in Python.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.stats import rankdata

from gatetrace._fields import is_number
from gatetrace.analysis.alignment import observation_series
from gatetrace.analysis.undefined import Stat, Undefined
from gatetrace.errors import GatetraceError, counted
from gatetrace.groups import GroupSpec
from gatetrace.trace.faults import first_step
from gatetrace.trace.schema import Traces, check_row_order

__all__ = [
    "FAILED_OUTCOMES",
    "GroupMonitor",
    "MonitorConfig",
    "TrajectoryMonitor",
    "calibrate_thresholds",
    "compare_traces",
    "cusum",
    "cusum_alarms",
    "detectors_that_cannot_run",
    "drift_statistic",
    "monitor_trajectory",
    "reward_drop",
    "rolling_mean",
    "rolling_spearman",
]

#: Episode outcomes that count as a reward drop at the episode's last step.
FAILED_OUTCOMES = ("collision", "timeout", "failure")


@dataclass(frozen=True)
class MonitorConfig:
    """Settings of the streaming monitor (see the module docstring)."""

    window_s: float = 10.0
    """Rolling Spearman window W, s (a whole number of steps ≥ 3)."""
    reference_s: float = 20.0
    """The trajectory's first seconds that are the detector's reference, s."""
    cusum_k: float = 0.5
    """CUSUM allowance k, in reference standard deviations (detects shifts of about 2k)."""
    cusum_h: float = 8.0
    """CUSUM threshold h, in reference standard deviations."""
    min_sigma_rho: float = 0.05
    """Floor of the reference std of the rolling ρ."""
    min_sigma_share: float = 0.005
    """Floor of the reference std of the share."""
    reward_window_s: float = 10.0
    """Window of the rolling mean reward, s."""
    reward_margin: float = 1.0
    """The reward has dropped when its rolling mean falls below L − margin·|L| (L: pre-fault;
    1: below 0, the drone lost ground towards the goal over the window)."""

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            if not (is_number(v) and math.isfinite(v)):
                raise GatetraceError(f"monitor {name} must be a finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        for name in ("window_s", "reference_s", "reward_window_s", "cusum_h"):
            if getattr(self, name) <= 0:
                raise GatetraceError(f"monitor {name} must be > 0, got {getattr(self, name):g}")
        for name in ("cusum_k", "min_sigma_rho", "min_sigma_share", "reward_margin"):
            if getattr(self, name) < 0:
                raise GatetraceError(f"monitor {name} must be ≥ 0, got {getattr(self, name):g}")
        if self.window_s > self.reference_s:  # (every ρ detector Undefined, and said nowhere)
            raise GatetraceError(
                f"the monitor's window ({self.window_s:g} s) is longer than its reference "
                f"period ({self.reference_s:g} s), which then holds no rolling ρ; shorten the "
                "window or lengthen the reference"
            )

    def steps(self, seconds: float, dt_s: float, what: str, least: int = 1) -> int:
        """``seconds`` as whole steps of ``dt_s``; one error naming ``what`` if it is not."""
        n = seconds / dt_s
        if abs(n - round(n)) > 1e-6 or round(n) < least:
            raise GatetraceError(
                f"the monitor's {what} ({seconds:g} s) must be a whole number of at least "
                f"{least} steps of {dt_s:g} s"
            )
        return round(n)

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def rolling_spearman(x: np.ndarray, y: np.ndarray, window: int) -> np.ndarray:
    """``[T]`` Spearman ρ of ``x``, ``y`` (``[T]`` each) over each window of the last
    ``window`` steps: value t from steps t − window + 1 … t; NaN for t < window − 1 and for a
    window holding NaN or in which either series is constant."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"rolling_spearman needs two [T] series, got {x.shape} and {y.shape}")
    if window < 3:
        raise ValueError(f"a rolling Spearman window needs at least 3 steps, got {window}")
    out = np.full(x.shape, np.nan)
    if x.size < window:
        return out
    wx, wy = sliding_window_view(x, window), sliding_window_view(y, window)  # [T−W+1, W]
    bad = ~(np.isfinite(wx).all(axis=1) & np.isfinite(wy).all(axis=1))
    bad |= (np.ptp(wx, axis=1) == 0) | (np.ptp(wy, axis=1) == 0)
    rx = rankdata(np.where(bad[:, None], 0.0, wx), axis=1)
    ry = rankdata(np.where(bad[:, None], 0.0, wy), axis=1)
    rx -= rx.mean(axis=1, keepdims=True)
    ry -= ry.mean(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = (rx * ry).sum(axis=1) / np.sqrt((rx * rx).sum(axis=1) * (ry * ry).sum(axis=1))
    out[window - 1 :] = np.where(bad, np.nan, np.clip(rho, -1.0, 1.0))
    return out


def cusum(z: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
    """The two one-sided CUSUMs of ``z`` (``[T]``) with allowance ``k``: S⁺, S⁻ ``[T]``
    (S_{−1} = 0; a NaN z adds nothing). S_t = C_t − min(0, min_{u ≤ t} C_u), C the running sum
    of the increments z_t − k (S⁺) or −z_t − k (S⁻): the recursion max(0, S_{t−1} + a_t)."""
    z = np.asarray(z, dtype=np.float64)
    out = []
    for a in (z - k, -z - k):
        a = np.where(np.isfinite(a), a, 0.0)
        c = np.cumsum(a)
        out.append(c - np.minimum(np.minimum.accumulate(c), 0.0))
    return out[0], out[1]


def drift_statistic(
    s: np.ndarray, start: int, *, k: float, min_sigma: float, name: str
) -> tuple[Undefined | None, np.ndarray, np.ndarray]:
    """The two-sided CUSUM of ``s`` (``[T]``) from step ``start`` on, standardized by its
    reference steps 0 … start − 1: None, max(S⁺_t, S⁻_t) ``[T]`` without restarts (0 before
    ``start``) and the standardized series z ``[T]`` (NaN before ``start``); or
    :class:`Undefined` (with the reason), zeros and NaN if the reference holds no defined
    value."""
    s = np.asarray(s, dtype=np.float64)
    stat = np.zeros(s.shape)
    z = np.full(s.shape, np.nan)
    ref = s[:start]
    ref = ref[np.isfinite(ref)]
    if ref.size == 0:
        return Undefined(f"{name} is undefined on every step of the reference period"), stat, z
    mu, sigma = float(ref.mean()), max(float(ref.std()), min_sigma)
    if sigma == 0.0:
        return Undefined(f"{name} is constant in the reference period, and σ_min is 0"), stat, z
    if start < s.size:
        z[start:] = (s[start:] - mu) / sigma
        up, down = cusum(z[start:], k)
        stat[start:] = np.maximum(up, down)
    return None, stat, z


def cusum_alarms(z: np.ndarray, k: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """The two-sided CUSUM of ``z`` (``[T]``, NaN adds nothing) restarted after each alarm:
    max(S⁺_t, S⁻_t) ``[T]`` and the alarm steps (``[a]`` int, where it first exceeds ``h``;
    both sums start again from 0 on the next step), as a detector that raises an alarm and is
    reset runs. Up to the first alarm the statistic is :func:`cusum`'s."""
    z = np.asarray(z, dtype=np.float64)
    stat = np.zeros(z.shape)
    alarms = []
    at = 0
    while at < z.size:
        up, down = cusum(z[at:], k)
        m = np.maximum(up, down)
        hit = np.flatnonzero(m > h)
        if not hit.size:
            stat[at:] = m
            break
        stat[at : at + hit[0] + 1] = m[: hit[0] + 1]
        alarms.append(at + int(hit[0]))
        at += int(hit[0]) + 1
    return stat, np.array(alarms, dtype=np.int64)


def _alarms(z: np.ndarray, k: float, h: Stat) -> tuple[np.ndarray, np.ndarray]:
    """:func:`cusum_alarms`, or for an undefined threshold the statistic without restarts
    and no alarm."""
    if isinstance(h, Undefined):
        up, down = cusum(z, k)
        return np.maximum(up, down), np.zeros(0, dtype=np.int64)
    return cusum_alarms(z, k, h)


def calibrate_thresholds(
    monitors: list[TrajectoryMonitor], margin: float = 1.0
) -> dict[str, tuple[Stat, Stat]]:
    """Per group, (h of ρ, h of the share): ``margin`` × the largest CUSUM statistic that
    each detector reached on ``monitors`` (clean flights, not those it is then tested on), at
    least 1: with n calibration flights, a new clean flight of the same kind exceeds the
    largest of them with chance about 1 / (n + 1). A detector that ran on no calibration
    flight (its reference undefined on every one: a frozen channel, the constant preference)
    or whose statistic was defined on no step after any flight's reference period (flights
    too short) has no threshold: :class:`Undefined` with the reason
    (:func:`detectors_that_cannot_run`), never a number that would read as one."""
    if not monitors:
        raise GatetraceError("calibrating the monitor's thresholds needs clean trajectories")
    # (a NaN margin made every h NaN, which no statistic exceeds: detectors that never alarm;
    # one ≤ 0 made every h the floor, 1; gatetrace monitor --margin refused both, this not)
    if not (is_number(margin) and math.isfinite(margin) and margin > 0):
        raise GatetraceError(f"the calibration margin must be a number > 0, got {margin!r}")
    out: dict[str, tuple[Stat, Stat]] = {}
    for name, why_not in detectors_that_cannot_run(monitors).items():
        hs: list[Stat] = []
        for stat, undefined, cannot in zip(
            ("rho_cusum", "share_cusum"), ("undefined_rho", "undefined_share"), why_not,
            strict=True,
        ):  # fmt: skip
            if cannot is not None:
                hs.append(cannot)
                continue
            ran = [m.groups[name] for m in monitors if getattr(m.groups[name], undefined) is None]
            top = max(float(getattr(g, stat).max()) for g in ran)
            hs.append(max(margin * top, 1.0))
        out[name] = (hs[0], hs[1])
    return out


def detectors_that_cannot_run(
    monitors: list[TrajectoryMonitor],
    flights: str = "calibration flight",
    prefix: str = "no threshold",
) -> dict[str, tuple[Undefined | None, Undefined | None]]:
    """Per group, for its detector of ρ and of the share: :class:`Undefined` (``prefix``, then
    the reason) where it ran on none of ``monitors`` (its reference undefined on every one) or
    its statistic was defined on no step after any one's reference period, else None.
    ``flights`` names the monitored flights in the reason (``calibration flight``; ``gatetrace
    monitor --threshold`` names the clean and faulty flights its fixed h did not run on)."""
    if not monitors:
        raise GatetraceError("the monitor's detectors need trajectories to run on")
    n = counted(len(monitors), flights)
    out: dict[str, tuple[Undefined | None, Undefined | None]] = {}
    for name in monitors[0].groups:
        why: list[Undefined | None] = []
        for undefined, z, what in (
            ("undefined_rho", "z_rho", "rolling ρ"),
            ("undefined_share", "z_share", "share"),
        ):
            ran = [m.groups[name] for m in monitors if getattr(m.groups[name], undefined) is None]
            if not ran:
                reason = getattr(monitors[0].groups[name], undefined).reason
                why.append(Undefined(f"{prefix}: {reason} on every {flights} ({n})"))
            elif not any(getattr(g, z) is not None and np.isfinite(getattr(g, z)).any()
                         for g in ran):  # fmt: skip
                longest = max(m.steps for m in monitors)
                why.append(Undefined(
                    f"{prefix}: the {what} of {name!r} is defined on no step after the "
                    f"reference period in the {n} (the longest has {counted(longest, 'step')})"
                ))  # fmt: skip
            else:
                why.append(None)
        out[name] = (why[0], why[1])
    return out


def rolling_mean(x: np.ndarray, window: int) -> np.ndarray:
    """``[T]`` mean of the last ``window`` values of ``x`` (fewer at the start), causal; NaN
    for a window that holds a NaN or infinite value, and only there (one NaN in the running
    sum made every later mean NaN, the windows past it too)."""
    x = np.asarray(x, dtype=np.float64)
    bad = ~np.isfinite(x)
    c = np.concatenate([[0.0], np.cumsum(np.where(bad, 0.0, x))])
    n_bad = np.concatenate([[0], np.cumsum(bad)])
    t = np.arange(1, x.size + 1)
    lo = np.maximum(t - window, 0)
    return np.where(n_bad[t] > n_bad[lo], np.nan, (c[t] - c[lo]) / (t - lo))


def reward_drop(
    reward: np.ndarray, fault_step: int, window: int, margin: float, outcome: str
) -> tuple[Stat | None, np.ndarray]:
    """The first step ≥ ``fault_step`` at which the rolling mean reward (``window`` steps)
    falls below L − ``margin`` · |L|, L the mean reward before ``fault_step``, or the last step
    if the episode failed (``outcome`` in :data:`FAILED_OUTCOMES`), whichever is first; None if
    neither; :class:`Undefined` if the trajectory has no step before the fault or ends before
    it, or if a reward from the fault's start on is NaN or infinite before any drop (the
    windows that hold it have no mean, and a drop in them cannot be told from none). Also
    returns the rolling mean ``[T]``."""
    r = np.asarray(reward, dtype=np.float64)
    roll = rolling_mean(r, window)
    if fault_step <= 0:
        return Undefined("the fault starts at the first step: there is no pre-fault reward"), roll
    if r.size <= fault_step:
        return Undefined("the trajectory ends before the fault starts"), roll
    level = float(r[:fault_step].mean())
    if not math.isfinite(level):
        return Undefined("the pre-fault reward holds NaN or infinite values"), roll
    hit = np.flatnonzero(roll[fault_step:] < level - margin * abs(level))
    drop = float(fault_step + hit[0]) if hit.size else None
    if outcome in FAILED_OUTCOMES and (drop is None or drop > r.size - 1):
        drop = float(r.size - 1)
    bad = np.flatnonzero(~np.isfinite(r[fault_step:]))
    if bad.size and (drop is None or drop >= fault_step + bad[0]):
        return Undefined(
            f"the reward is NaN or infinite at step {fault_step + int(bad[0])}, after the "
            "fault's start and before any drop"
        ), roll
    return drop, roll


@dataclass
class GroupMonitor:
    """One group's streaming statistics over one trajectory: the rolling ρ, the two
    detectors' max(S⁺, S⁻) without restarts (``[T]`` each; what :func:`calibrate_thresholds`
    reads), their thresholds (:class:`Undefined` where calibration gave none: that detector
    raises no alarm), and where a detector could not run, why (its reference undefined: its
    statistic is then 0; or its threshold undefined); with the standardized series
    ``z_rho``, ``z_share`` (``[T]``) and the allowance ``k``, the alarms of the detectors
    restarted after each alarm (:func:`cusum_alarms`); ``window``: the rolling ρ's W in
    steps (its first value at step W − 1; None: the first defined value's step)."""

    rho: np.ndarray
    rho_cusum: np.ndarray
    share_cusum: np.ndarray
    h_rho: Stat
    h_share: Stat
    undefined_rho: Undefined | None = None
    undefined_share: Undefined | None = None
    z_rho: np.ndarray | None = None
    z_share: np.ndarray | None = None
    k: float = 0.5
    window: int | None = None

    def __post_init__(self) -> None:
        n = self.rho.shape[0]
        z_rho = np.full(n, np.nan) if self.z_rho is None else self.z_rho
        z_share = np.full(n, np.nan) if self.z_share is None else self.z_share
        # (a NaN threshold, which no statistic exceeds, made a detector that never alarms,
        # without a word, as an infinite one; one ≤ 0 an alarm at every step after the
        # reference)
        for h, what in ((self.h_rho, "ρ"), (self.h_share, "share")):
            if not isinstance(h, Undefined) and not (is_number(h) and math.isfinite(h) and h > 0):
                raise GatetraceError(
                    f"the threshold h of the {what} detector must be a number > 0 (or "
                    f"Undefined: it does not run), got {h!r}"
                )
        # (a detector without a threshold raises no alarm: it cannot run, and says why)
        for h, what in ((self.h_rho, "rho"), (self.h_share, "share")):
            if isinstance(h, Undefined) and getattr(self, f"undefined_{what}") is None:
                setattr(self, f"undefined_{what}", h)
        self.rho_restarted, self.alarms_rho = _alarms(z_rho, self.k, self.h_rho)
        self.share_restarted, self.alarms_share = _alarms(z_share, self.k, self.h_share)

    def runs_from(self, step: int) -> bool:
        """Whether either detector runs on some step ≥ ``step``: it has a threshold, its
        reference a defined value, and its statistic is defined there (a flight that ends
        within the reference period, or before ``step``, gives it no step to alarm on)."""
        return any(
            why is None and z is not None and bool(np.isfinite(z[step:]).any())
            for why, z in ((self.undefined_rho, self.z_rho), (self.undefined_share, self.z_share))
        )

    def alarm_from(self, step: int) -> float | None:
        """The first alarm at or after ``step`` of either detector (None if none): from 0, the
        group's first alarm; from a fault's start, its detection (an alarm before it, on the
        part of the flight that is the clean one, restarted the detector)."""
        later = [a for a in (*self.alarms_rho, *self.alarms_share) if a >= step]
        return float(min(later)) if later else None

    def undefined_from(self, step: int, reference: int) -> float | None:
        """The first step ≥ ``step`` (and ≥ ``reference``) at which the rolling ρ is undefined
        (a window holding a constant series: a frozen channel), where it was defined on every
        reference step from its first window on (steps W − 1 … ``reference`` − 1); None if
        none, or if it was not. Not an alarm of the drift detector (an undefined ρ adds nothing
        to its CUSUM): a separate signal, reported beside it."""
        ok = np.isfinite(self.rho)
        if not ok.any():
            return None
        # (from the first window, not from the first defined value: a ρ undefined at the
        # start of the reference, a constant stretch at take-off, passed for one defined on
        # every reference step)
        first = self.window - 1 if self.window is not None else int(np.argmax(ok))
        if first >= reference or not ok[first:reference].all():
            return None
        at = max(step, reference)
        hit = np.flatnonzero(~ok[at:])
        return float(at + hit[0]) if hit.size else None

    @property
    def alarm(self) -> Stat | None:
        """The group's first alarm, a step (None: none; Undefined if neither detector ran)."""
        if self.undefined_rho is not None and self.undefined_share is not None:
            return self.undefined_rho
        return self.alarm_from(0)


@dataclass
class TrajectoryMonitor:
    """The monitor over one trajectory: ``groups`` by name, the reward drop (a step, None, or
    Undefined) and the rolling mean reward ``[T]``; times are ``step × dt_s``."""

    dt_s: float
    steps: int
    groups: dict[str, GroupMonitor]
    reward_drop: Stat | None
    reward_rolling: np.ndarray
    outcome: str
    notes: list[str] = field(default_factory=list)

    def first_alarm(self, names: list[str] | None = None) -> Stat | None:
        """The first alarm among ``names`` (None: every group), a step."""
        fired = [g.alarm for n, g in self.groups.items() if names is None or n in names]
        steps = [a for a in fired if isinstance(a, float)]
        return min(steps) if steps else None


def monitor_trajectory(
    shares: np.ndarray,
    obs: np.ndarray,
    reward: np.ndarray,
    groups: GroupSpec,
    dt_s: float,
    *,
    fault_start_s: float,
    outcome: str = "success",
    config: MonitorConfig | None = None,
    thresholds: dict[str, tuple[Stat, Stat]] | None = None,
) -> TrajectoryMonitor:
    """Run the monitor over one trajectory: ``shares`` ``[T, K]``, ``obs`` ``[T, D]`` (what the
    policy saw), ``reward`` ``[T]``, ``dt_s`` s per step; ``fault_start_s`` is where the reward
    drop's pre-fault level ends (the detector does not know it: its reference is the first
    ``reference_s``). ``thresholds``: ``{group: (h of ρ, h of the share)}`` (calibrated,
    :func:`calibrate_thresholds`; an undefined one: that detector cannot run, with the
    reason); a group without one takes ``config.cusum_h`` for both."""
    cfg = config or MonitorConfig()
    p = np.asarray(shares, dtype=np.float64)
    o = np.asarray(obs, dtype=np.float64)
    t = p.shape[0]
    if p.shape != (t, len(groups)) or o.shape != (t, groups.obs_dim) or np.shape(reward) != (t,):
        raise ValueError(
            f"monitor_trajectory needs shares [T, {len(groups)}], obs [T, {groups.obs_dim}] and "
            f"reward [T]; got {p.shape}, {o.shape}, {np.shape(reward)}"
        )
    w = cfg.steps(cfg.window_s, dt_s, "window", least=3)
    ref = cfg.steps(cfg.reference_s, dt_s, "reference period")
    fault_step = first_step(fault_start_s, dt_s)
    out: dict[str, GroupMonitor] = {}
    for k, g in enumerate(groups):
        x = observation_series(o[:, g.slice])
        rho = rolling_spearman(p[:, k], x, w)
        u_rho, s_rho, z_rho = drift_statistic(
            rho,
            ref,
            k=cfg.cusum_k,
            min_sigma=cfg.min_sigma_rho,
            name=f"the rolling ρ of {g.name!r}",
        )
        u_share, s_share, z_share = drift_statistic(
            p[:, k],
            ref,
            k=cfg.cusum_k,
            min_sigma=cfg.min_sigma_share,
            name=f"the share of {g.name!r}",
        )
        h_rho, h_share = (thresholds or {}).get(g.name, (cfg.cusum_h, cfg.cusum_h))
        out[g.name] = GroupMonitor(
            rho, s_rho, s_share, h_rho, h_share, u_rho, u_share, z_rho, z_share, cfg.cusum_k, w
        )
    rw = cfg.steps(cfg.reward_window_s, dt_s, "reward window")
    drop, roll = reward_drop(reward, fault_step, rw, cfg.reward_margin, outcome)
    notes = []
    if t <= ref:
        notes.append(f"the trajectory ({t} steps) ends within the reference period ({ref} steps)")
    return TrajectoryMonitor(float(dt_s), t, out, drop, roll, str(outcome), notes)


def to_seconds(step: Any, dt_s: float) -> Any:
    """A step index as seconds (None and Undefined as they are)."""
    return step * dt_s if isinstance(step, float) else step


#: The per-group figures of :func:`compare_traces` (one CSV column each).
SUMMARY_KEYS = (
    "targeted",
    "trajectories",
    "reached",
    "false_alarm_rate",
    "clean_alarm_after_start_rate",
    "detection_rate",
    "median_delay_s",
    "reward_drop_rate",
    "clean_reward_drop_rate",
    "alarm_before_drop_rate",
    "rho_undefined_rate",
    "clean_rho_undefined_rate",
)


def _rate(hits: int, of: int, what: str) -> Stat:
    return hits / of if of else Undefined(f"no trajectory {what}")


def compare_traces(
    clean: Traces,
    faulty: Traces,
    fault_start_s: float,
    targets: list[str],
    config: MonitorConfig | None = None,
    thresholds: dict[str, tuple[Stat, Stat]] | None = None,
) -> dict[str, Any]:
    """The monitor on clean and faulty traces flown by one policy from the same seeds (traces
    of other groups, variants, or model checksums or seeds where both record them, and those of
    the ungated variant, which has no gates to watch, are one :class:`GatetraceError`): per
    group (and ``any``: the first alarm of every group), over
    the trajectories:

    - ``false_alarm_rate``: clean trajectories with an alarm (any time after the reference);
      each alarm rate counts only the flights on which a detector of the group runs
      (:meth:`GroupMonitor.runs_from`; ``any``: of some group), a flight without one (no
      threshold, an undefined reference, no step after it) having no alarm to count: its
      alarm is Undefined, with the reason, in ``trajectories``;
    - ``clean_alarm_after_start_rate``: clean ones still flying at the fault's start with an
      alarm at or after it (the same rule as a detection, on traces without the fault, over
      the flights that a detection's rate counts: a clean flight that ended before the start,
      as its faulty one did, cannot alarm after it);
    - ``detection_rate``: faulty trajectories that reach the fault's start (``reached``) with
      an alarm at or after it; ``median_delay_s`` of those alarms after the start;
    - ``reward_drop_rate`` (faulty), ``clean_reward_drop_rate``; ``alarm_before_drop_rate``:
      of the faulty trajectories whose reward dropped, those alarmed (after the start) before
      the drop;
    - ``rho_undefined_rate``, ``clean_rho_undefined_rate``: trajectories whose rolling ρ
      turned undefined at or after the fault's start, having been defined through the
      reference (:meth:`GroupMonitor.undefined_from`; a frozen channel), faulty and clean,
      of those still flying at the fault's start.

    ``targets``: the names of the groups the fault acts on (marked ``targeted``; a name of
    no group is one error). Rates are Undefined (with the reason) where no trajectory counts.
    ``thresholds``: as :func:`monitor_trajectory`'s. Returns ``{"summary": {group: {key:
    value}}, "trajectories": [row], "monitors": (clean monitors, faulty monitors)}``.
    """
    cfg = config or MonitorConfig()
    dt = float(clean.meta.dt_s)
    if clean.trajectory_ids() != faulty.trajectory_ids() or faulty.meta.dt_s != dt:
        raise GatetraceError(
            "the clean and faulty traces must hold the same trajectories with the same Δt"
        )
    _check_one_policy(clean.meta, faulty.meta)
    if clean.meta.variant == "ungated":  # (every rate read 0 %, of detectors of nothing)
        raise GatetraceError(
            "the traces are of the ungated variant: its gates are all 1 and every share is "
            "1/K, so no share drifts, no share's rolling ρ is defined and no detector could "
            "raise an alarm; monitor the traces of a gated policy"
        )
    check_row_order(clean, "the clean traces")
    check_row_order(faulty, "the faulty traces")
    groups = clean.meta.groups
    # (a name of no group marked no group targeted, without a word; one text was searched as
    # a text, so that a group whose name is part of it counted as targeted)
    if isinstance(targets, str) or any(t not in groups.names for t in targets):
        raise GatetraceError(
            f"the fault's targets must be a list of the traces' group names "
            f"({', '.join(groups.names)}), got {targets!r}"
        )
    fault_step = first_step(fault_start_s, dt)
    ref = cfg.steps(cfg.reference_s, dt, "reference period")

    def run(tr: Traces) -> list[TrajectoryMonitor]:
        outcomes = tr.outcomes()
        return [
            monitor_trajectory(
                tr.shares[sl], tr.obs[sl], tr.reward[sl], groups, dt,
                fault_start_s=fault_start_s, outcome=outcomes[tid], config=cfg,
                thresholds=thresholds,
            )
            for tid, sl in tr.slices().items()
        ]  # fmt: skip

    mc, mf = run(clean), run(faulty)
    per_traj: list[dict[str, Any]] = []
    summary: dict[str, dict[str, Any]] = {}
    for name in [*groups.names, "any"]:
        rows = []
        for tid, c, f in zip(clean.trajectory_ids(), mc, mf, strict=True):
            pick = list(c.groups) if name == "any" else [name]
            reached = f.steps > fault_step
            # (a flight on which no detector of the group runs, for want of a threshold, of a
            # defined reference or of a step after it, has no alarm to count: it read as a
            # flight without one, and a group no detector watched as 0 % false alarms and
            # 0 % detections)
            after = "from the fault's start on"
            quiet = _unwatched(c, pick, 0, "after the reference period")
            det: Stat | None = None
            if reached:
                det = _unwatched(f, pick, fault_step, after) or _first(
                    [f.groups[n].alarm_from(fault_step) for n in pick]
                )
            clean_after: Stat | None = None
            if c.steps > fault_step:
                clean_after = _unwatched(c, pick, fault_step, after) or _first(
                    [c.groups[n].alarm_from(fault_step) for n in pick]
                )
            rows.append({
                "trajectory": tid, "group": name, "reached": reached,
                "clean_alarm_s": to_seconds(quiet or _first([c.groups[n].alarm for n in pick]), dt),
                "clean_alarm_after_start_s": to_seconds(clean_after, dt),
                "detection_s": to_seconds(det, dt),
                "delay_s": (det - fault_step) * dt if isinstance(det, float) else None,
                "rho_undefined_s": to_seconds(
                    _first([f.groups[n].undefined_from(fault_step, ref) for n in pick]), dt
                ),
                "clean_rho_undefined_s": to_seconds(
                    _first([c.groups[n].undefined_from(fault_step, ref) for n in pick]), dt
                ),
                "reward_drop_s": to_seconds(f.reward_drop, dt),
                "clean_reward_drop_s": to_seconds(c.reward_drop, dt),
                "clean_steps": c.steps, "faulty_steps": f.steps,
                "clean_outcome": c.outcome, "faulty_outcome": f.outcome,
            })  # fmt: skip
        per_traj += rows
        n = len(rows)
        reached = [r for r in rows if r["reached"]]
        # (the clean flights flying at the fault's start: those a clean rate of what happens
        # after it counts, as the faulty rates count the reached ones)
        clean_reached = [r for r in rows if r["clean_steps"] > fault_step]
        # (of those, the flights a detector of the group ran on: the alarm rates count them)
        clean_ran = [r for r in rows if not isinstance(r["clean_alarm_s"], Undefined)]
        clean_ran_after = [
            r for r in clean_reached if not isinstance(r["clean_alarm_after_start_s"], Undefined)
        ]
        ran = [r for r in reached if not isinstance(r["detection_s"], Undefined)]
        detected = [r for r in ran if r["detection_s"] is not None]
        dropped = [r for r in reached if isinstance(r["reward_drop_s"], float)]
        dropped_ran = [r for r in dropped if not isinstance(r["detection_s"], Undefined)]
        running = "a detector of " + ("any group" if name == "any" else "the group")
        false_what = f"of the clean ones has {running} running after the reference period"
        after_what = (
            "of the clean ones reaches the fault's start"
            if not clean_reached
            else f"of the clean ones that reach the fault's start has {running} running from it on"
        )
        det_what = (
            "reaches the fault's start"
            if not reached
            else f"that reaches the fault's start has {running} running from it on"
        )
        early_what = (
            "had a reward drop"
            if not dropped
            else f"that had a reward drop has {running} running from the fault's start on"
        )
        # (a drop that is undefined, a NaN or infinite reward before any, is neither a drop
        # nor none: such trajectories are left out of the rate's count, not counted as none)
        known = [r for r in reached if not isinstance(r["reward_drop_s"], Undefined)]
        clean_known = [r for r in rows if not isinstance(r["clean_reward_drop_s"], Undefined)]
        drop_what = (
            "reaches the fault's start"
            if not reached
            else ("that reaches the fault's start has a defined reward drop")
        )
        clean_what = "has a defined reward drop" if rows else ""
        early = [r for r in dropped_ran if r["detection_s"] is not None
                 and r["detection_s"] < r["reward_drop_s"]]  # fmt: skip
        delays = [r["delay_s"] for r in detected]

        def count(key: str, among: list[dict[str, Any]]) -> int:
            return sum(isinstance(r[key], float) for r in among)

        summary[name] = {
            "targeted": name in targets,
            "trajectories": n,
            "reached": len(reached),
            "false_alarm_rate": _rate(
                count("clean_alarm_s", clean_ran), len(clean_ran), false_what if rows else ""
            ),
            "clean_alarm_after_start_rate": _rate(
                count("clean_alarm_after_start_s", clean_ran_after),
                len(clean_ran_after),
                after_what,
            ),
            "detection_rate": _rate(len(detected), len(ran), det_what),
            "median_delay_s": float(np.median(delays))
            if delays
            else (
                Undefined("no trajectory raised an alarm after the fault's start")
                if ran
                else Undefined(f"no trajectory {det_what}")
            ),
            "reward_drop_rate": _rate(len(dropped), len(known), drop_what),
            "clean_reward_drop_rate": _rate(
                count("clean_reward_drop_s", clean_known), len(clean_known), clean_what
            ),
            "alarm_before_drop_rate": _rate(len(early), len(dropped_ran), early_what),
            "rho_undefined_rate": _rate(
                count("rho_undefined_s", reached), len(reached), "reaches the fault's start"
            ),
            "clean_rho_undefined_rate": _rate(
                count("clean_rho_undefined_s", clean_reached),
                len(clean_reached),
                "of the clean ones reaches the fault's start",
            ),
        }
    return {"summary": summary, "trajectories": per_traj, "monitors": (mc, mf)}


def _check_one_policy(clean: Any, faulty: Any) -> None:
    """One :class:`GatetraceError` where the clean and faulty traces' metadata (``TraceMeta``)
    say they were not flown by one policy from the same seeds: other observation groups (a
    ValueError about the shares' shape before, or the clean grouping read on the faulty
    shares), another variant, or another model or seed where both record one (a detection
    rate of another policy's flights against this one's false alarms, without a word)."""
    pairs = [
        ("observation groups", clean.groups.to_dict(), faulty.groups.to_dict()),
        ("variants", clean.variant, faulty.variant),
    ]
    if clean.model_sha256 is not None and faulty.model_sha256 is not None:
        pairs.append(("model checksums", clean.model_sha256, faulty.model_sha256))
    if clean.seed is not None and faulty.seed is not None:
        pairs.append(("seeds", clean.seed, faulty.seed))
    for what, a, b in pairs:
        if a != b:
            shown = [f"{v[:12]}…" if what == "model checksums" else repr(v) for v in (a, b)]
            raise GatetraceError(
                f"the clean and faulty traces must be flown by one policy from the same seeds; "
                f"their {what} differ ({shown[0]} and {shown[1]})"
            )


def _unwatched(
    monitor: TrajectoryMonitor, names: list[str], step: int, when: str
) -> Undefined | None:
    """None where a detector of the groups ``names`` runs on ``monitor``'s flight on some
    step ≥ ``step`` (:meth:`GroupMonitor.runs_from`), else why none does (``when``: the
    steps, in words), an :class:`Undefined` that the alarm rates leave out of their count."""
    if any(monitor.groups[n].runs_from(step) for n in names):
        return None
    if len(names) != 1:
        return Undefined(f"no detector of any group runs on this flight {when}")
    g, name = monitor.groups[names[0]], names[0]
    whys = [
        why.reason if why is not None else f"the {what} of {name!r} is defined on no step {when}"
        for why, what in ((g.undefined_rho, "rolling ρ"), (g.undefined_share, "share"))
    ]
    return Undefined(
        f"no detector of {name!r} runs on this flight {when} ({'; '.join(dict.fromkeys(whys))}; "
        f"the flight has {counted(monitor.steps, 'step')})"
    )


def _first(alarms: list[Any]) -> float | None:
    steps = [a for a in alarms if isinstance(a, float)]
    return min(steps) if steps else None
