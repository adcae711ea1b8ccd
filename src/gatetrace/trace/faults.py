"""Sensor faults injected into the observation the policy sees (SPEC §9, monitoring).

A :class:`Fault` names observation channels (groups such as ``wind``, or columns such as
``obs_06``), a kind, the time it starts and, optionally, the time it ends (seconds since the
trajectory started; active at step t when ``start_s ≤ t·Δt < end_s``, to rounding:
:func:`first_step`, which the monitor counts from too). The kinds, for the
faulted channels x_t (the observation as the earlier faults in the list left it):

- ``stuck``: y_t = x_{t0}, the value at the fault's first step t0, held;
- ``noisy``: y_t = x_t + σ ε_t, ε_t standard normal, drawn counter-based from the episode's
  seed, the fault's place in the list, the step and the column (a SplitMix64 hash and
  Box–Muller, as the wind's gusts and the sampled actions draw theirs), so a trajectory's
  noise is the same however many trajectories fly beside it;
- ``delayed``: y_t = x_{t−d}, d = delay / Δt whole steps, from a ring buffer of the last d + 1
  readings (x_0 where t − d < 0), which holds no more readings than the steps flown (a delay
  longer than the flight costs no memory);
- ``offset``: y_t = x_t + b, a constant bias.

Values are not clipped to the observation space's bounds: a faulty sensor reports what it
reports. Faults apply in the order given; each step of all drones is one array operation (the
noise is drawn in one compiled loop over the drones and columns). The env's own state is not
touched: the injector maps the true observation to the one the policy sees.

Compact syntax (``gatetrace rollout --fault``, :func:`parse_fault`)::

    TARGETS:KIND@START[-END][,KEY=VALUE]...

    wind:stuck@20                 the wind group held from 20 s on
    distance:noisy@30,std=0.2     clearance with N(0, 0.2²) noise from 30 s on
    position:delayed@20-60,delay=2  position 2 s late between 20 s and 60 s
    wind+obs_15:offset@10,bias=0.3  two targets (joined by +), a bias of 0.3
    obs[3]:stuck@5                column 3 (obs_03) held from 5 s on

A column is ``obs_NN`` or ``obs[N]``; a group named like a column of other entries (a
grouping's ``obs_03`` of columns 5 and 6) makes ``obs_03`` ambiguous, which is refused naming
both meanings: ``obs[3]`` is always the column, and the group is its columns joined by ``+``.

``std`` (noisy), ``delay`` in s (delayed) and ``bias`` (offset) are required by their kind and
refused by the others; values are in the observation's normalized units.
"""

from __future__ import annotations

import math
import re
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numba as nb
import numpy as np

from gatetrace._fields import is_number
from gatetrace.errors import GatetraceError, counted
from gatetrace.groups import GroupSpec
from gatetrace.wind.base import hash_normal, stream_seed

# numba's cache knows this file's text only: the digest of the gatetrace modules its
# cached kernels take code or values from (scripts/numba_stamps.py --write renews it)
_NUMBA_DEPENDS = "gatetrace.wind.base 241e0e5959ed1188"

__all__ = [
    "FAULT_KINDS",
    "STREAM_FAULT",
    "Fault",
    "FaultInjector",
    "as_faults",
    "check_faults_act",
    "fault_columns",
    "first_step",
    "inject_faults",
    "parse_fault",
]

FAULT_KINDS = ("stuck", "noisy", "delayed", "offset")
#: The parameter each kind needs (the compact syntax's key, the :class:`Fault` field).
_PARAMS = {
    "stuck": None,
    "noisy": ("std", "std"),
    "delayed": ("delay", "delay_s"),
    "offset": ("bias", "bias"),
}
#: The counter-based random stream of the noisy faults' draws (gatetrace.wind.base numbers its
#: streams 1 … 5; a draw of this one never coincides with theirs).
STREAM_FAULT = 6
_COLUMN = re.compile(r"obs_(\d+)")
#: A column named by its index, ``obs[3]``: never a group's name (not an identifier), so it
#: names the column also where a group is called like one (``obs_03``).
_INDEXED = re.compile(r"obs\[(\d+)\]")
_STEP_TOL = 1e-9  # s/Δt rounding: 20 s at Δt = 0.1 is step 200, not 201


@dataclass(frozen=True)
class Fault:
    """One sensor fault (see the module docstring)."""

    targets: tuple[str, ...]
    """Observation groups (``wind``) or columns (``obs_06``) that the fault affects."""
    kind: str
    """``stuck``, ``noisy``, ``delayed`` or ``offset``."""
    start_s: float
    """Time since the trajectory started at which the fault begins, s."""
    end_s: float | None = None
    """Time at which it ends, s (None: never)."""
    std: float | None = None
    """Standard deviation of the added noise (``noisy``), observation units."""
    delay_s: float | None = None
    """Lag of the readings (``delayed``), s: a whole number of steps."""
    bias: float | None = None
    """Constant added to the readings (``offset``), observation units."""

    def __post_init__(self) -> None:
        targets = self.targets
        if isinstance(targets, str):
            targets = (targets,)
        if not isinstance(targets, Sequence) or not targets:
            raise GatetraceError(f"a fault needs at least one target, got {self.targets!r}")
        if not all(isinstance(t, str) and t for t in targets):
            raise GatetraceError(f"fault targets must be group or column names, got {targets!r}")
        object.__setattr__(self, "targets", tuple(targets))
        if self.kind not in FAULT_KINDS:
            raise GatetraceError(
                f"fault kind must be one of {', '.join(FAULT_KINDS)}, got {self.kind!r}"
            )
        for name in ("start_s", "end_s", "std", "delay_s", "bias"):
            v = getattr(self, name)
            if v is not None and not (is_number(v) and math.isfinite(v)):
                raise GatetraceError(f"fault {name} must be a finite number, got {v!r}")
            if v is not None:
                object.__setattr__(self, name, float(v))
        if self.start_s is None or self.start_s < 0:
            raise GatetraceError(f"a fault's start must be ≥ 0 s, got {self.start_s!r}")
        if self.end_s is not None and self.end_s <= self.start_s:
            raise GatetraceError(
                f"a fault's end ({self.end_s:g} s) must come after its start ({self.start_s:g} s)"
            )
        need = _PARAMS[self.kind]
        a = f"{'an' if self.kind[0] in 'aeiou' else 'a'} {self.kind}"  # ("a offset fault")
        for key, field in (p for p in _PARAMS.values() if p is not None):
            given = getattr(self, field) is not None
            if need is not None and field == need[1] and not given:
                raise GatetraceError(f"{a} fault needs {key}=VALUE ({_WHAT[key]})")
            if given and (need is None or field != need[1]):
                raise GatetraceError(f"{a} fault takes no {key}")
        if self.std is not None and self.std <= 0:
            raise GatetraceError(f"a noisy fault's std must be > 0, got {self.std:g}")
        if self.delay_s is not None and self.delay_s <= 0:
            raise GatetraceError(f"a delayed fault's delay must be > 0 s, got {self.delay_s:g}")

    def spec(self) -> str:
        """The fault in the compact syntax (:func:`parse_fault` reads it back)."""
        # (every digit, without an exponent: :g kept 6 digits, 1234567 read back as 1234570,
        # and wrote 1e-05, whose '-' read as the start's end)
        when = _seconds(self.start_s) + ("" if self.end_s is None else f"-{_seconds(self.end_s)}")
        need = _PARAMS[self.kind]
        param = "" if need is None else f",{need[0]}={getattr(self, need[1])!r}"
        return f"{'+'.join(self.targets)}:{self.kind}@{when}{param}"

    def to_dict(self) -> dict[str, Any]:
        """The fault as JSON (the trace metadata's ``config.rollout.faults`` entries)."""
        d: dict[str, Any] = {"spec": self.spec(), "targets": list(self.targets)}
        d.update(kind=self.kind, start_s=self.start_s, end_s=self.end_s)
        need = _PARAMS[self.kind]
        if need is not None:
            d[need[1]] = getattr(self, need[1])
        return d

    @classmethod
    def from_dict(cls, d: Any) -> Fault:
        if not isinstance(d, dict):
            raise GatetraceError(f"a fault must be an object, got {d!r}")
        known = {"targets", "kind", "start_s", "end_s", "std", "delay_s", "bias"}
        try:
            return cls(**{k: v for k, v in d.items() if k in known})
        except TypeError as exc:  # (a missing targets, kind or start_s)
            raise GatetraceError(f"a fault lacks a field: {exc}") from None

    def acts_at(self, step: int, dt_s: float) -> bool:
        """Whether the fault acts at ``step`` of ``dt_s`` s (start ≤ step·Δt < end, the two
        times counted in steps by :func:`first_step`)."""
        if step < first_step(self.start_s, dt_s):
            return False
        return self.end_s is None or step < first_step(self.end_s, dt_s)


def first_step(t_s: float, dt_s: float) -> int:
    """The first step t with t·Δt ≥ ``t_s`` (to rounding: 20 s at Δt = 0.1 is step 200, not
    201): where a fault that starts (or ends) at ``t_s`` starts (ends). The injector and the
    monitor's pre-fault period both count from it (their two roundings differed, so a fault
    could act on a step that the monitor counted before its start)."""
    return max(math.ceil(t_s / dt_s - _STEP_TOL), 0)


def check_faults_act(faults: Sequence[Fault], dt_s: float, steps: int, cap: str = "") -> None:
    """Refuse (one :class:`GatetraceError`) a fault that starts after a flight's last step
    (``steps`` steps of ``dt_s``; ``cap`` names what sets it, e.g. ", --max-steps"): it would
    never act, and the rollout wrote a file of faults that were not there, the monitor a table
    of undefined detections (a start given in steps, or in ms, say); and one whose start and
    end hold no step between them (``@30.1-30.4`` at Δt = 0.5 s: it acts from step 61 and ends
    at step 61), which never acted either, without a word."""
    for f in as_faults(faults):
        first = first_step(f.start_s, dt_s)
        if f.end_s is not None and first_step(f.end_s, dt_s) <= first:
            raise GatetraceError(
                f"fault {f.spec()!r} lasts from {_seconds(f.start_s)} s to {_seconds(f.end_s)} "
                f"s, which holds no step of {dt_s:g} s (a step t acts where start ≤ t·Δt < "
                "end): it would never act; make it last at least one step"
            )
        if first >= steps:
            raise GatetraceError(
                f"fault {f.spec()!r} starts at {_seconds(f.start_s)} s, after a flight's end "
                f"(at most {counted(steps, 'step')} of {dt_s:g} s, {steps * dt_s:g} s{cap}): it "
                "would never act; start it earlier"
            )


def _seconds(v: float) -> str:
    """A time as the compact syntax writes it: the shortest digits that read back as ``v``,
    without an exponent (20.0 as ``20``, 1e-05 as ``0.00001``)."""
    return np.format_float_positional(v, trim="-")


#: The dash between START and END (not one of an exponent: 1e-3 is a number).
_RANGE_DASH = re.compile(r"(?<![eE])-")

_WHAT = {
    "std": "the noise's standard deviation",
    "delay": "the lag in seconds",
    "bias": "the constant added",
}


def _number(text: str, what: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise GatetraceError(f"fault {spec!r}: {what} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise GatetraceError(f"fault {spec!r}: {what} {text!r} is not a finite number")
    return v


def parse_fault(spec: str) -> Fault:
    """A :class:`Fault` from the compact syntax ``TARGETS:KIND@START[-END][,KEY=VALUE]...``
    (the module docstring); one :class:`GatetraceError` naming the part that is wrong."""
    text = str(spec).strip()
    head, _, params = text.partition(",")
    targets, colon, rest = head.partition(":")
    if not colon or not targets.strip():
        raise GatetraceError(
            f"fault {text!r} must read TARGETS:KIND@START[-END][,KEY=VALUE] (e.g. wind:stuck@20)"
        )
    kind, at, when = rest.partition("@")
    kind = kind.strip()
    if kind not in FAULT_KINDS:
        raise GatetraceError(
            f"fault {text!r}: kind {kind!r} is not one of {', '.join(FAULT_KINDS)}"
        )
    if not at or not when.strip():
        raise GatetraceError(f"fault {text!r}: the start time is missing (KIND@START, in s)")
    if when.strip().startswith("-"):
        raise GatetraceError(f"fault {text!r}: the start time must be ≥ 0 s")
    times = _RANGE_DASH.split(when.strip(), maxsplit=1)
    start = _number(times[0], "the start time", text)
    end = _number(times[1], "the end time", text) if len(times) > 1 else None
    names = tuple(t.strip() for t in targets.split("+"))
    if not all(names):
        raise GatetraceError(f"fault {text!r}: an empty target (targets are joined by +)")
    values: dict[str, float] = {}
    keys = {p[0]: p[1] for p in _PARAMS.values() if p is not None}
    for part in params.split(",") if params else ():
        key, eq, value = part.partition("=")
        key = key.strip()
        if not eq:
            raise GatetraceError(f"fault {text!r}: {part!r} is not KEY=VALUE")
        if key not in keys:
            raise GatetraceError(f"fault {text!r}: unknown parameter {key!r} (std, delay or bias)")
        if keys[key] in values:
            raise GatetraceError(f"fault {text!r}: {key} is given twice")
        values[keys[key]] = _number(value.strip(), key, text)
    try:
        return Fault(names, kind, start, end, **values)
    except GatetraceError as exc:
        raise GatetraceError(f"fault {text!r}: {exc}") from None


def as_faults(faults: Iterable[Any] | None) -> tuple[Fault, ...]:
    """Faults given as :class:`Fault`, compact text or :meth:`Fault.to_dict` objects."""
    if faults is None:
        return ()
    if isinstance(faults, str | Fault | dict):
        faults = (faults,)
    if not isinstance(faults, Iterable):  # (a TypeError of the for loop before)
        raise GatetraceError(
            f"faults must be a list of faults (Fault, compact text or objects), got {faults!r}"
        )
    out = []
    for f in faults:
        if isinstance(f, Fault):
            out.append(f)
        elif isinstance(f, str):
            out.append(parse_fault(f))
        else:
            out.append(Fault.from_dict(f))
    return tuple(out)


def fault_columns(fault: Fault, groups: GroupSpec) -> np.ndarray:
    """The observation columns (sorted, ``[c]`` int64) that ``fault``'s targets name in
    ``groups``; one error naming a target that is neither a group nor a column."""
    cols: set[int] = set()
    names = groups.names
    for t in fault.targets:
        m = _COLUMN.fullmatch(t) or _INDEXED.fullmatch(t)
        column = int(m.group(1)) if m is not None and int(m.group(1)) < groups.obs_dim else None
        if t in names:
            g = groups.groups[names.index(t)]
            if column is not None and (g.start, g.stop) != (column, column + 1):
                # (the group won without a word: a fault meant for the column hit the group)
                raise GatetraceError(
                    f"fault {fault.spec()!r}: target {t!r} names both the group {t!r} "
                    f"({_span(g.start, g.stop)}) and the column obs_{column:02d}: write "
                    f"obs[{column}] for the column, or the group's columns joined by + "
                    f"({'+'.join(f'obs[{c}]' for c in range(g.start, g.stop))}) for the group"
                )
            cols.update(range(g.start, g.stop))
        elif column is not None:
            cols.add(column)
        else:
            last = groups.obs_dim - 1
            raise GatetraceError(
                f"fault {fault.spec()!r}: target {t!r} is neither an observation group "
                f"({', '.join(names)}) nor a column obs_00 … obs_{last:02d} (obs[0] … "
                f"obs[{last}])"
            )
    return np.array(sorted(cols), dtype=np.int64)


def _span(start: int, stop: int) -> str:
    """The columns ``[start, stop)`` as an error names them: ``obs_05`` or ``obs_05 … obs_06``."""
    return f"obs_{start:02d}" + (f" … obs_{stop - 1:02d}" if stop - start > 1 else "")


@nb.njit(cache=True)
def _normal_draws(
    seeds: np.ndarray, place: int, step: int, cols: np.ndarray, d: int, out: np.ndarray
) -> None:
    """``out[i, j]``: the standard normal draw of column ``cols[j]`` at ``step`` for the
    fault at ``place`` in the list, of the episode of seed ``seeds[i]`` (of ``d`` columns)."""
    for i in range(seeds.size):
        s = stream_seed(stream_seed(np.uint64(seeds[i]), STREAM_FAULT), place)
        for j in range(cols.size):
            out[i, j] = hash_normal(s, step * d + cols[j])


class FaultInjector:
    """Maps the true observations ``[n, D]`` of n drones, step by step, to those the policy
    sees under ``faults``; call :meth:`apply` once for each step 0, 1, 2, … (every drone at
    the same step, as a rollout flies them).

    Args:
        faults: the faults, applied in this order.
        groups: the observation's grouping (names the targets).
        dt_s: seconds per step.
        seeds: ``[n]`` episode seeds (the noise's draws).
    """

    def __init__(
        self, faults: Sequence[Fault], groups: GroupSpec, dt_s: float, seeds: np.ndarray
    ) -> None:
        self.faults = as_faults(faults)
        self.dt_s = float(dt_s)
        self.seeds = np.asarray(seeds, dtype=np.uint64).reshape(-1)
        self.obs_dim = groups.obs_dim
        self.columns = [fault_columns(f, groups) for f in self.faults]
        self.lags: list[int] = []
        for f in self.faults:
            lag = 0
            if f.delay_s is not None:
                steps = f.delay_s / self.dt_s
                lag = round(steps)
                if abs(steps - lag) > 1e-6 or lag < 1:
                    raise GatetraceError(
                        f"fault {f.spec()!r}: the delay {f.delay_s:g} s is not a whole number "
                        f"of steps of {self.dt_s:g} s"
                    )
            self.lags.append(lag)
        self._held: list[np.ndarray | None] = [None] * len(self.faults)
        # the last lag + 1 readings, as they come (an array of lag + 1 readings made up front
        # asked for terabytes at delay=1e12 and failed with a MemoryError before any flight)
        self._past: list[deque[np.ndarray] | None] = [
            deque(maxlen=lag + 1) if lag else None for lag in self.lags
        ]
        self._step = 0

    def apply(self, obs: np.ndarray, step: int) -> np.ndarray:
        """The observation ``[n, D]`` the policy sees at ``step`` (a new float32 array), of the
        true one ``obs``; ``step`` must follow the previous call's."""
        if step != self._step:
            raise ValueError(f"steps must come in order: expected {self._step}, got {step}")
        self._step += 1
        y = np.array(obs, dtype=np.float32, copy=True)
        if y.shape != (self.seeds.size, self.obs_dim):
            raise ValueError(f"obs must be [{self.seeds.size}, {self.obs_dim}], got {y.shape}")
        for k, (f, cols) in enumerate(zip(self.faults, self.columns, strict=True)):
            past = self._past[k]
            if past is not None:  # every reading kept, before the fault too
                past.append(y[:, cols])  # (a copy: cols is an index array)
            if not f.acts_at(step, self.dt_s):
                continue
            if f.kind == "stuck":
                if self._held[k] is None:
                    self._held[k] = y[:, cols].copy()
                y[:, cols] = self._held[k]
            elif f.kind == "delayed":
                assert past is not None  # its oldest: reading t − d, or x_0 while t < d
                y[:, cols] = past[0]
            else:
                x = y[:, cols]  # (a copy: cols is an index array)
                with np.errstate(over="ignore", invalid="ignore"):
                    if f.kind == "noisy":
                        z = np.empty((self.seeds.size, cols.size), dtype=np.float64)
                        _normal_draws(self.seeds, k, step, cols, self.obs_dim, z)
                        new = x + (f.std * z).astype(np.float32)
                    else:
                        new = x + np.float32(f.bias)
                # (checked before it is written, and not gathered from y a second time)
                _check_finite(f, x, new, step, cols)
                y[:, cols] = new
        return y


def _check_finite(fault: Fault, before: np.ndarray, after: np.ndarray, step: int,
                  cols: np.ndarray) -> None:  # fmt: skip
    """Refuse (one :class:`GatetraceError`, naming the fault) a noise or bias that made a
    finite reading ``before`` infinite ``after`` (beyond float32's range, which the
    observation is held in): it was a RuntimeWarning of NumPy's cast, and then the policy's
    refusal of a NaN or infinite observation, which did not say that a fault made it."""
    made = np.isfinite(before) & ~np.isfinite(after)
    if made.any():
        i, j = (int(v) for v in np.argwhere(made)[0])
        key = "std" if fault.kind == "noisy" else "bias"
        raise GatetraceError(
            f"fault {fault.spec()!r} made obs_{int(cols[j]):02d} of trajectory {i} infinite at "
            f"step {step} (beyond float32's range, ±3.4e38, which the observation is held in): "
            f"give it a smaller {key}"
        )


def inject_faults(
    obs: np.ndarray,
    faults: Sequence[Fault | str],
    groups: GroupSpec,
    dt_s: float,
    seeds: np.ndarray | int = 0,
) -> np.ndarray:
    """What the policy would see of the true observations ``obs`` (``[T, D]`` of one
    trajectory, or ``[T, n, D]`` of n) under ``faults``: ``[T, D]`` (``[T, n, D]``) float32.
    ``seeds``: the episode seed of the noise's draws, or ``[n]`` seeds; one seed s for n
    trajectories gives trajectory i the seed s + i, as a rollout of seed s does."""
    x = np.asarray(obs, dtype=np.float32)
    one = x.ndim == 2
    if one:
        x = x[:, None, :]
    if x.ndim != 3:
        raise ValueError(f"obs must be [T, D] or [T, n, D], got {x.shape}")
    s = np.asarray(seeds)
    if s.ndim == 0:  # (one seed for n trajectories was refused as obs of the wrong shape)
        s = s.astype(np.uint64) + np.arange(x.shape[1], dtype=np.uint64)
    inj = FaultInjector(as_faults(faults), groups, dt_s, s)
    y = np.stack([inj.apply(x[t], t) for t in range(x.shape[0])]) if x.shape[0] else x.copy()
    return y[:, 0] if one else y
