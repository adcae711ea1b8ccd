"""The priority-trace file: a versioned Parquet schema (SPEC §7) with its writer and reader.

One row per step of one inference trajectory, rows sorted by (trajectory, step). Columns, for an
observation of D entries in K groups, an action of A axes with C choices each, and the reward
components named in the metadata (``{g}`` is a group name, ``{c}`` a component name):

| column | type | unit / meaning |
|---|---|---|
| ``trajectory`` | int32 | trajectory id, 0 … n − 1 as written (gaps are read) |
| ``step`` | int32 | decision step within the trajectory, 0 … T − 1, consecutive |
| ``time_s`` | float64 | seconds since the trajectory started (step × Δt, checked) |
| ``obs_00`` … ``obs_{D−1}`` | float32 | the observation the policy saw at this step |
| ``gate_{g}`` | float32 | raw gate g_{t,k} in (0, 1) (ones for the ungated variant) |
| ``share_{g}`` | float32 | share p_{t,k} = g_{t,k} / (Σ_j g_{t,j} + ε) |
| ``action_{i}`` | int16 | action index on axis i, 0 … C − 1 (0, 1, 2 ↔ −1, 0, +1) |
| ``prob_{i}_{j}`` | float32 | probability the policy gave to choice j on axis i |
| ``value`` | float32 | the critic's value estimate |
| ``reward`` | float32 | the scalar reward of the step (sum of the components) |
| ``reward_{c}`` | float32 | each reward component |
| ``pos_x``, ``pos_y``, ``pos_z`` | float64 | position after the step, m (x east, y north, z up) |
| ``wind_x``, ``wind_y``, ``wind_z`` | float32 | local wind at the drone, m/s |
| ``wind_global_x`` … ``_z`` | float32 | global (free-stream) wind, m/s |
| ``coverage`` | float32 | signal coverage indicator C_t (0 or 1) |
| ``clearance_m`` | float32 | distance to the nearest building or boundary, m |
| ``outcome`` | string | the trajectory's episode outcome (success, collision, timeout, …) |
| ``obs_true_{ii}`` | float32 | version 2 only: the true observation entry ii where a sensor
  fault made what the policy saw (``obs_{ii}``) differ from it on some row |

The Parquet key-value metadata holds key ``gatetrace`` with a JSON object: ``schema_version``,
``package_version``, ``groups`` (``GroupSpec.to_dict()``), ``steps_per_second`` (n, whole steps
in one second), ``dt_s`` (n × dt_s must be one second), ``reward_components``, ``action_nvec``,
``variant``, ``seed``, ``model_sha256``, ``config`` (the run's settings) and ``extra``
(free-form); and ``action_start``, one whole number per axis, where the env's MultiDiscrete
action space starts elsewhere than 0 on some axis: the env got ``action_i + action_start[i]``
(left out where it starts at 0 on every axis, as the urban drone's does).
``data_sha256``: the SHA-256 of the columns' values as written (their names, types and
values, not Parquet's encoding of them; :func:`traces_data_sha256`), so that data changed
after the file was written, its metadata kept, can be told from the data recorded (a file
written before this key has none; readers of earlier versions ignore it).

Version history: 1 — first version. 2 — the optional ``obs_true_{ii}`` columns of a rollout
with sensor faults (gatetrace.trace.faults). A file without the true observation (a rollout
without faults) is written as version 1, as before, so that it reads in every gatetrace; one
with it is version 2 even where no entry differed (it then has no ``obs_true`` column, and
reads back with the true observation equal to the one seen).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from gatetrace._fields import is_int, is_number
from gatetrace._io import atomic_path
from gatetrace.errors import GatetraceError, check_kind, counted, noun
from gatetrace.groups import GroupSpec
from gatetrace.policy.config import MAX_ACTION_AXES, MAX_ACTION_CHOICES

__all__ = [
    "META_KEY",
    "SCHEMA_VERSION",
    "SCHEMA_VERSIONS",
    "TRUE_OBS_SCHEMA_VERSION",
    "TraceMeta",
    "Traces",
    "check_finite_gates",
    "check_row_order",
    "check_traces",
    "checked_extra",
    "expected_columns",
    "read_traces",
    "read_traces_sha256",
    "refuse_non_finite",
    "traces_data_sha256",
    "write_traces",
]

#: The version of a trace file without the true observation (every file before faults).
SCHEMA_VERSION = 1
#: The version of one with the true observation of a faulty rollout (``obs_true_{ii}``).
TRUE_OBS_SCHEMA_VERSION = 2
SCHEMA_VERSIONS = (SCHEMA_VERSION, TRUE_OBS_SCHEMA_VERSION)
META_KEY = b"gatetrace"
_META_FIELDS = ("schema_version", "groups", "steps_per_second", "dt_s", "reward_components")
# action axes and choices per axis a trace file may declare (a damaged file must not ask for
# millions of columns); a policy's config is held to the same
_MAX_AXES, _MAX_CHOICES = MAX_ACTION_AXES, MAX_ACTION_CHOICES


@dataclass
class TraceMeta:
    """Run metadata stored with a trace file (see the module docstring)."""

    groups: GroupSpec
    steps_per_second: int
    dt_s: float
    reward_components: tuple[str, ...]
    action_nvec: tuple[int, ...] = (3, 3, 3)
    variant: str = "unconstrained"
    seed: int | None = None
    model_sha256: str | None = None
    package_version: str = ""
    config: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    schema_version: int = SCHEMA_VERSION
    action_start: tuple[int, ...] | None = None
    """The env's MultiDiscrete ``start`` per axis (the env got ``action + action_start``); None:
    0 on every axis, and not stored, so that such a file is the one it was before."""
    data_sha256: str | None = field(default=None, compare=False)
    """The digest of the file's data that its metadata holds, as read (None: a file written
    before traces carried one, or traces not read from a file); :func:`write_traces` stores
    the digest of the data it writes, whatever this holds, and :meth:`to_dict` leaves it out,
    as does the comparison of two metadata (it is the file's, not the run's).
    :func:`traces_data_sha256` computes it of the data read."""

    def to_dict(self) -> dict[str, Any]:
        d = {
            "schema_version": self.schema_version,
            "package_version": self.package_version,
            "groups": self.groups.to_dict(),
            "steps_per_second": self.steps_per_second,
            "dt_s": self.dt_s,
            "reward_components": list(self.reward_components),
            "action_nvec": list(self.action_nvec),
            "variant": self.variant,
            "seed": self.seed,
            "model_sha256": self.model_sha256,
            "config": self.config,
            "extra": self.extra,
        }
        if self.action_start is not None:
            d["action_start"] = list(self.action_start)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "trace metadata") -> TraceMeta:
        if not isinstance(d, dict):  # (a TypeError of the key lookups below)
            raise GatetraceError(f"{source}: the gatetrace metadata is not a JSON object")
        missing = [k for k in _META_FIELDS if k not in d]
        if missing:
            raise GatetraceError(
                f"{source} lacks the {noun(len(missing), 'field')} {', '.join(missing)}"
            )
        version = d["schema_version"]
        if not is_int(version) or version not in SCHEMA_VERSIONS:  # (true and 1.0 are not 1)
            raise GatetraceError(
                f"{source} has schema version {d['schema_version']!r}; this gatetrace reads "
                f"version {SCHEMA_VERSION}, or {TRUE_OBS_SCHEMA_VERSION} (traces with the true "
                "observation of a sensor fault)"
            )
        sps = d["steps_per_second"]
        if not isinstance(sps, int) or isinstance(sps, bool) or sps < 1:
            raise GatetraceError(
                f"{source}: steps_per_second must be a whole number ≥ 1, got {sps!r}"
            )
        try:
            # (GroupSpec.from_dict orders by start index once each entry is checked: a JSON
            # writer with sorted keys must not reorder the groups)
            groups = GroupSpec.from_dict(d["groups"])
        except (AttributeError, TypeError, ValueError, IndexError) as exc:
            raise GatetraceError(
                f"{source}: groups is not a {{name: [start, stop]}} map ({exc})"
            ) from None
        except GatetraceError as exc:
            raise GatetraceError(f"{source}: groups: {exc}") from None
        dt = d["dt_s"]
        if not is_number(dt) or not math.isfinite(dt) or dt <= 0:
            raise GatetraceError(f"{source}: dt_s must be a positive number of seconds, got {dt!r}")
        if abs(sps * dt - 1.0) > 1e-6:  # the one-second delta's lag is sps steps of dt_s
            raise GatetraceError(
                f"{source}: steps_per_second {sps} and dt_s {dt!r} disagree (their product must be "
                "one second)"
            )
        comps = d["reward_components"]
        if (
            not isinstance(comps, list)
            or not all(isinstance(c, str) and c for c in comps)
            or len(set(comps)) != len(comps)
        ):
            raise GatetraceError(
                f"{source}: reward_components must be a list of distinct names, got {comps!r}"
            )
        nvec = d.get("action_nvec", [3, 3, 3])
        if (
            not isinstance(nvec, list)
            or not 1 <= len(nvec) <= _MAX_AXES
            or not all(is_int(v) and 2 <= v <= _MAX_CHOICES for v in nvec)
        ):
            raise GatetraceError(
                f"{source}: action_nvec must be a list of 1 to {_MAX_AXES} choice counts, each an "
                f"integer in [2, {_MAX_CHOICES}], got {nvec!r}"
            )
        start = d.get("action_start")
        if start is not None and not (
            isinstance(start, list | tuple)
            and len(start) == len(nvec)
            and all(
                is_int(v) and -(2**63) <= v and v + c <= 2**63
                for v, c in zip(start, nvec, strict=True)
            )
        ):
            raise GatetraceError(
                f"{source}: action_start must be a list of {len(nvec)} whole numbers (an int64 "
                f"offset per action axis of action_nvec {list(nvec)}), got {start!r}"
            )
        seed = d.get("seed")
        if seed is not None and not is_int(seed):
            raise GatetraceError(f"{source}: seed must be an integer or null, got {seed!r}")
        sha = d.get("model_sha256")
        if sha is not None and not isinstance(sha, str):
            raise GatetraceError(f"{source}: model_sha256 must be text or null, got {sha!r}")
        digest = d.get("data_sha256")
        if digest is not None and not (
            isinstance(digest, str) and len(digest) == 64 and set(digest) <= set("0123456789abcdef")
        ):
            raise GatetraceError(
                f"{source}: data_sha256 must be 64 lowercase hex digits or null, got {digest!r}"
            )
        for key in ("config", "extra"):
            if d.get(key) is not None and not isinstance(d[key], dict):
                raise GatetraceError(f"{source}: {key} must be a JSON object, got {d[key]!r}")
        return cls(
            groups=groups,
            steps_per_second=sps,
            dt_s=float(dt),
            reward_components=tuple(comps),
            action_nvec=tuple(nvec),
            variant=str(d.get("variant", "unknown")),
            seed=seed,
            model_sha256=sha,
            package_version=str(d.get("package_version", "")),
            config=dict(d.get("config") or {}),
            extra=dict(d.get("extra") or {}),
            schema_version=int(d["schema_version"]),
            action_start=None if start is None else tuple(int(v) for v in start),
            data_sha256=digest,
        )


@dataclass
class Traces:
    """All trajectories of one trace file, as arrays over N rows (sorted by trajectory, step).

    Attributes (shapes): ``trajectory``, ``step`` ``[N]`` int; ``time_s`` ``[N]`` s; ``obs``
    ``[N, D]``; ``gates``, ``shares`` ``[N, K]``; ``action`` ``[N, A]`` int; ``action_probs``
    ``[N, A, C]``; ``value``, ``reward`` ``[N]``; ``reward_components`` ``{name: [N]}``;
    ``position``, ``wind_local``, ``wind_global`` ``[N, 3]``; ``coverage``, ``clearance_m`` ``[N]``;
    ``outcome`` ``[N]`` str; ``obs_true`` ``[N, D]`` the true observation of a rollout with
    sensor faults (None without: then ``obs`` is the true one).
    """

    meta: TraceMeta
    trajectory: np.ndarray
    step: np.ndarray
    time_s: np.ndarray
    obs: np.ndarray
    gates: np.ndarray
    shares: np.ndarray
    action: np.ndarray
    action_probs: np.ndarray
    value: np.ndarray
    reward: np.ndarray
    reward_components: dict[str, np.ndarray]
    position: np.ndarray
    wind_local: np.ndarray
    wind_global: np.ndarray
    coverage: np.ndarray
    clearance_m: np.ndarray
    outcome: np.ndarray
    obs_true: np.ndarray | None = None

    @property
    def n_rows(self) -> int:
        return int(self.trajectory.shape[0])

    def trajectory_ids(self) -> list[int]:
        """Trajectory ids in file order."""
        return [int(t) for t in np.unique(self.trajectory)]

    def slices(self) -> dict[int, slice]:
        """``{trajectory id: row slice}``; rows of one trajectory are contiguous."""
        ids, starts, counts = np.unique(self.trajectory, return_index=True, return_counts=True)
        return {
            int(i): slice(int(s), int(s + c)) for i, s, c in zip(ids, starts, counts, strict=True)
        }

    def outcomes(self) -> dict[int, str]:
        """``{trajectory id: episode outcome}``."""
        return {i: str(self.outcome[s.start]) for i, s in self.slices().items()}


def _columns(meta: TraceMeta) -> dict[str, pa.DataType]:
    d, names = meta.groups.obs_dim, meta.groups.names
    cols: dict[str, pa.DataType] = {
        "trajectory": pa.int32(),
        "step": pa.int32(),
        "time_s": pa.float64(),
    }
    cols.update({f"obs_{i:02d}": pa.float32() for i in range(d)})
    cols.update({f"gate_{g}": pa.float32() for g in names})
    cols.update({f"share_{g}": pa.float32() for g in names})
    cols.update({f"action_{i}": pa.int16() for i in range(len(meta.action_nvec))})
    nmax = max(meta.action_nvec)
    for i in range(len(meta.action_nvec)):
        cols.update({f"prob_{i}_{j}": pa.float32() for j in range(nmax)})
    cols.update({"value": pa.float32(), "reward": pa.float32()})
    cols.update({f"reward_{c}": pa.float32() for c in meta.reward_components})
    cols.update({f"pos_{a}": pa.float64() for a in "xyz"})
    cols.update({f"wind_{a}": pa.float32() for a in "xyz"})
    cols.update({f"wind_global_{a}": pa.float32() for a in "xyz"})
    cols.update({"coverage": pa.float32(), "clearance_m": pa.float32(), "outcome": pa.string()})
    return cols


def expected_columns(meta: TraceMeta) -> list[str]:
    """The column names a trace file with this metadata must hold, in order."""
    return list(_columns(meta))


def checked_extra(extra: dict[str, Any]) -> dict[str, Any]:
    """A copy of the metadata's ``extra`` (JSON) with what the report draws from it checked:
    ``city`` must be a ``City.to_dict()`` (stored as the city reads it back: numbers as
    numbers, rings in 2-D) and ``wind_map`` ``{"x": [nx], "y": [ny], "speed": [ny][nx], ...}``
    with increasing coordinates and speeds ≥ 0; else one :class:`GatetraceError` saying which."""
    out = dict(extra)
    if "city" in out:
        from gatetrace.city import City

        try:
            out["city"] = City.from_dict(out["city"]).to_dict()
        except (GatetraceError, KeyError, TypeError, ValueError, OverflowError) as exc:
            raise GatetraceError(f"extra['city'] is not a City.to_dict(): {exc}") from None
    if "wind_map" in out:
        w = out["wind_map"]
        try:
            x, y = (np.asarray(w[k], dtype=np.float64) for k in ("x", "y"))
            speed = np.asarray(w["speed"], dtype=np.float64)
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise GatetraceError(
                "extra['wind_map'] must be {'x': [nx], 'y': [ny], 'speed': [ny][nx]} of "
                f"numbers: {exc!r}"
            ) from None
        ok = (
            x.ndim == 1 and y.ndim == 1 and x.size >= 2 and y.size >= 2
            and speed.shape == (y.size, x.size) and bool(np.all(np.diff(x) > 0))
            and bool(np.all(np.diff(y) > 0)) and bool(np.all(speed >= 0))
        )  # fmt: skip
        if not ok:
            raise GatetraceError(
                "extra['wind_map'] must hold increasing x [nx] and y [ny] (2 or more each) and "
                f"speeds ≥ 0 shaped [ny, nx]; got x {x.shape}, y {y.shape}, speed {speed.shape}"
            )
    return out


def check_row_order(tr: Traces, where: str) -> None:
    """One :class:`GatetraceError` unless the rows of ``tr`` are sorted by trajectory and each
    trajectory's steps are 0, 1, 2, … in order: what :meth:`Traces.slices` and the one-second
    delta's lag in rows take them to be (traces made in memory step by step, every
    trajectory's step 0 first, were analysed with each "trajectory" a mix of all of them)."""
    if np.any(np.diff(np.asarray(tr.trajectory)) < 0):
        raise GatetraceError(f"{where}: rows are not sorted by trajectory")
    for tid, s in tr.slices().items():
        steps = np.asarray(tr.step[s])
        if not np.array_equal(steps, np.arange(steps.size)):
            raise GatetraceError(
                f"{where}: trajectory {tid} has steps that are not 0, 1, 2, … in order"
            )


def check_finite_gates(tr: Traces, where: str) -> None:
    """One :class:`GatetraceError` naming the column and row of the first NaN or infinite gate
    or share of ``tr`` (``[N, K]`` each, rows aligned with ``tr.trajectory``, ``tr.step``).

    A gate and its share are the policy's output, in [0, 1]: a NaN one is a damaged model, not
    a missing reading (NaN compared false and passed the range check, and the report took
    such gates for gated ones while every pooled statistic of them was undefined)."""
    for prefix, x in (("gate", tr.gates), ("share", tr.shares)):
        names = [f"{prefix}_{n}" for n in tr.meta.groups.names]
        refuse_non_finite(tr, x, names, where, f"in the {prefix}s, which a policy gives in [0, 1]")


def refuse_non_finite(tr: Traces, x: Any, columns: list[str], where: str, why: str) -> None:
    """One :class:`GatetraceError` naming the column (``columns[k]``), row, trajectory and step
    of the first NaN or infinite value of ``x`` (``[N, K]``, rows aligned with ``tr``), with
    how many there are and ``why`` (where they are and why they must be finite)."""
    bad = ~np.isfinite(np.asarray(x, dtype=np.float64))
    if bad.any():
        r, k = (int(i[0]) for i in np.nonzero(bad))
        raise GatetraceError(
            f"{where}: column {columns[k]} holds a NaN or infinite value at row {r} (trajectory "
            f"{int(tr.trajectory[r])}, step {int(tr.step[r])}); "
            f"{counted(int(bad.sum()), 'such value')} {why}"
        )


def check_traces(tr: Traces, where: str) -> None:
    """One :class:`GatetraceError` (starting with ``where``) unless ``tr`` is what a trace file
    holds: every array of the shape its metadata gives, rows in order, one outcome per
    trajectory, ``time_s`` = step × Δt, actions and probabilities in range, finite gates in
    [0, 1] and their shares. Reading and writing a file run it; so do the stages that take
    traces made in memory."""
    n = tr.n_rows
    k, d = len(tr.meta.groups), tr.meta.groups.obs_dim
    a, c = len(tr.meta.action_nvec), max(tr.meta.action_nvec)
    shapes = {
        "step": (n,), "time_s": (n,), "obs": (n, d), "gates": (n, k), "shares": (n, k),
        "action": (n, a), "action_probs": (n, a, c), "value": (n,), "reward": (n,),
        "position": (n, 3), "wind_local": (n, 3), "wind_global": (n, 3), "coverage": (n,),
        "clearance_m": (n,), "outcome": (n,),
    }  # fmt: skip
    if tr.obs_true is not None:
        shapes["obs_true"] = (n, d)
    for name, shape in shapes.items():
        got = np.shape(getattr(tr, name))
        if got != shape:
            raise GatetraceError(f"{where}: {name} has shape {got}, expected {shape}")
    for cname in tr.meta.reward_components:
        if np.shape(tr.reward_components.get(cname, ())) != (n,):
            raise GatetraceError(f"{where}: reward component {cname!r} is missing or not [{n}]")
    if n == 0:
        raise GatetraceError(f"{where} holds no steps")
    check_row_order(tr, where)
    outcome = np.asarray(tr.outcome)
    for tid, s in tr.slices().items():
        if len(set(outcome[s].tolist())) > 1:  # (as text: NumPy's drops a trailing NUL)
            raise GatetraceError(f"{where}: trajectory {tid} has more than one outcome")
    # the report's time axes read time_s, the analysis counts steps_per_second rows a second:
    # the two must agree (a column rewritten in another unit, or another Δt, is refused)
    want_t = np.asarray(tr.step, dtype=np.float64) * float(tr.meta.dt_s)
    bad_t = ~(np.abs(np.asarray(tr.time_s, dtype=np.float64) - want_t) <= 1e-6 + 1e-9 * want_t)
    if np.any(bad_t):
        r = int(np.flatnonzero(bad_t)[0])
        raise GatetraceError(
            f"{where}: time_s is not step × dt_s (dt_s {tr.meta.dt_s:g} s; row {r}, step "
            f"{int(tr.step[r])}, has {float(tr.time_s[r])!r} s)"
        )
    act = np.asarray(tr.action)
    nvec = np.asarray(tr.meta.action_nvec)
    if np.any((act < 0) | (act >= nvec[None, :])):
        raise GatetraceError(f"{where}: actions outside 0 … nvec − 1 ({list(tr.meta.action_nvec)})")
    probs = np.asarray(tr.action_probs, dtype=np.float64)
    probs = probs[np.isfinite(probs)]
    if np.any((probs < 0.0) | (probs > 1.0 + 1e-5)):
        raise GatetraceError(f"{where}: action probabilities outside [0, 1]")
    check_finite_gates(tr, where)
    g = np.asarray(tr.gates, dtype=np.float64)
    s = np.asarray(tr.shares, dtype=np.float64)
    if np.any((g < 0.0) | (g > 1.0)):
        raise GatetraceError(f"{where}: gate values outside [0, 1]")
    sums = s.sum(axis=1)
    if np.any(sums > 1.0 + 1e-4) or np.any(s < 0.0):
        raise GatetraceError(f"{where}: shares are negative or a step's shares sum above 1")
    _check_shares_of_gates(g, s, tr, where)


#: Largest ``gate_eps`` of a policy (``PolicyConfig``): a step's shares sum to at least
#: Σg / (Σg + this).
_MAX_GATE_EPS = 1e-2


def _check_shares_of_gates(g: np.ndarray, s: np.ndarray, tr: Traces, where: str) -> None:
    """Refuse shares that are not the gates' shares p = g / (Σg + ε) for one ε in (0, 0.01]
    per step: the protocol's share statistics read the shares, its correlations and alignments
    the gates, and shares written by hand from other numbers were analysed as they were. The
    shares must be proportional to the gates (to float32 rounding), with a step sum between
    Σg / (Σg + 0.01) and 1; ε itself need not be known."""
    gsum = g.sum(axis=1)
    ssum = s.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        want = g * (ssum / gsum)[:, None]  # the shares of these gates with this row's ε
        low = gsum / (gsum + _MAX_GATE_EPS)
    off = np.abs(s - np.where(gsum[:, None] > 0, want, 0.0)) > 1e-6 + 1e-4 * np.abs(s)
    off |= (gsum > 0)[:, None] & (ssum < low * (1.0 - 1e-4) - 1e-6)[:, None]
    if off.any():
        r = int(np.flatnonzero(off.any(axis=1))[0])

        def row(x: np.ndarray) -> str:
            return ", ".join(f"{n} {v:.4g}" for n, v in zip(tr.meta.groups.names, x, strict=True))

        raise GatetraceError(
            f"{where}: the shares at row {r} (trajectory {int(tr.trajectory[r])}, step "
            f"{int(tr.step[r])}) are not the gates' shares g / (Σg + ε): shares {row(s[r])}; "
            f"gates {row(g[r])}, whose shares are {row(g[r] / (gsum[r] + 1e-6))} (ε = 1e-6); "
            f"{counted(int(off.any(axis=1).sum()), 'row')} so"
        )


def _json_value(value: Any) -> Any:
    """``json.dumps``'s fallback: a NumPy scalar or array as the Python value it holds; any
    other object is not JSON."""
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} {value!r} is not JSON")


def _metadata_json(meta: TraceMeta, where: str) -> str:
    """``meta.to_dict()`` as strict JSON, or one error naming the entry that is not JSON (an
    object stored as its ``str``, np.float32(0.5) as '0.5', and NaN as a bare NaN before)."""
    d = meta.to_dict()
    for key, value in d.items():
        try:
            json.dumps(value, default=_json_value, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise GatetraceError(
                f"{where}: the metadata's {key} must be JSON (finite numbers, text, lists, "
                f"objects): {exc}"
            ) from None
    return json.dumps(d, default=_json_value, allow_nan=False)


def write_traces(path: str | os.PathLike[str], tr: Traces) -> Path:
    """Validate ``tr`` and write it to ``path`` atomically (Parquet, zstd); returns the path."""
    path = Path(path)
    check_kind(tr, Traces, "the traces to write", "read_traces or a rollout makes them")
    where = f"traces for {path.name}"
    meta = tr.meta
    # the metadata as the reader will see it, checked as it checks it (a file written here
    # must read back)
    md = json.loads(_metadata_json(meta, where))
    # (the version says whether the true observation is there; a file without is version 1)
    md["schema_version"] = SCHEMA_VERSION if tr.obs_true is None else TRUE_OBS_SCHEMA_VERSION
    TraceMeta.from_dict(md, where)
    try:  # (the report draws them: a file written here must draw)
        checked_extra(md["extra"] or {})
    except GatetraceError as exc:
        raise GatetraceError(f"{where}: {exc}") from None
    check_traces(tr, where)
    types, arrays = _arrays(tr, where)
    md["data_sha256"] = _digest(types, arrays)
    schema = pa.schema(list(types.items()), metadata={META_KEY: json.dumps(md)})
    table = pa.Table.from_arrays(arrays, schema=schema)
    with atomic_path(path) as tmp:
        # (each page with its CRC-32, which reading checks: a damaged page that still decodes
        # was read as other numbers, observations of 1e-27 in place of 0.39, without a word)
        pq.write_table(table, tmp, compression="zstd", write_page_checksum=True)
    return path


def _arrays(tr: Traces, where: str) -> tuple[dict[str, pa.DataType], list[pa.Array]]:
    """The file's columns of ``tr``: their types by name, and their Arrow arrays in that
    order (as :func:`write_traces` writes them, and :func:`traces_data_sha256` hashes them)."""
    meta = tr.meta
    types = _columns(meta)
    data: dict[str, Any] = {
        "trajectory": tr.trajectory, "step": tr.step, "time_s": tr.time_s,
        "value": tr.value, "reward": tr.reward, "coverage": tr.coverage,
        "clearance_m": tr.clearance_m,
        # (as Python text: pyarrow cuts NumPy text at its first NUL, 'a\x00b' read back 'a')
        "outcome": np.array([str(o) for o in tr.outcome], dtype=object),
    }  # fmt: skip
    for i in range(meta.groups.obs_dim):
        data[f"obs_{i:02d}"] = tr.obs[:, i]
    for k, g in enumerate(meta.groups.names):
        data[f"gate_{g}"] = tr.gates[:, k]
        data[f"share_{g}"] = tr.shares[:, k]
    for i in range(len(meta.action_nvec)):
        data[f"action_{i}"] = tr.action[:, i]
        for j in range(max(meta.action_nvec)):
            data[f"prob_{i}_{j}"] = tr.action_probs[:, i, j]
    for c in meta.reward_components:
        data[f"reward_{c}"] = tr.reward_components[c]
    for a, col in zip("xyz", range(3), strict=True):
        data[f"pos_{a}"] = tr.position[:, col]
        data[f"wind_{a}"] = tr.wind_local[:, col]
        data[f"wind_global_{a}"] = tr.wind_global[:, col]
    for i in _true_columns(tr):
        types[f"obs_true_{i:02d}"] = pa.float32()
        data[f"obs_true_{i:02d}"] = tr.obs_true[:, i]  # type: ignore[index]
    arrays = []
    for name, typ in types.items():
        try:  # (pyarrow refuses an id past int32, a fraction in an integer column, text)
            arrays.append(pa.array(np.asarray(data[name]), type=typ))
        except (pa.ArrowException, TypeError, ValueError, OverflowError) as exc:
            raise GatetraceError(
                f"{where}: column {name} does not fit its type {typ} ({_one_line(exc)})"
            ) from None
    return types, arrays


def _digest(types: dict[str, pa.DataType], arrays: list[pa.Array]) -> str:
    """SHA-256 over the columns ``arrays`` (named and typed by ``types``, in that order): each
    column's name, type and row count, then its values, little-endian (a NaN as one NaN),
    text as each value's UTF-8 length and bytes. Of the values alone, not of how Parquet
    encoded or compressed them."""
    h = hashlib.sha256()
    for (name, typ), arr in zip(types.items(), arrays, strict=True):
        h.update(f"{name}\x00{typ}\x00{len(arr)}\x00".encode())
        if pa.types.is_string(typ):
            for value in arr.to_pylist():
                b = value.encode("utf-8", "surrogatepass")
                h.update(len(b).to_bytes(8, "little") + b)
            continue
        x = arr.to_numpy(zero_copy_only=False)
        x = x.astype(x.dtype.newbyteorder("<"), copy=x.dtype.kind == "f")
        if x.dtype.kind == "f":
            x[np.isnan(x)] = np.nan
        h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()


def traces_data_sha256(tr: Traces) -> str:
    """The digest of the data of ``tr`` as a trace file stores it (the one :func:`write_traces`
    puts in the metadata, ``data_sha256``): traces read from a file whose data was changed
    after it was written, its metadata kept, have another one than ``tr.meta.data_sha256``."""
    return _digest(*_arrays(tr, "traces"))


def _true_columns(tr: Traces) -> list[int]:
    """The observation entries whose true value differs from what the policy saw on some row
    (NaN equals NaN), which the file stores as ``obs_true_{ii}``."""
    if tr.obs_true is None:
        return []
    seen = np.asarray(tr.obs, dtype=np.float32)
    true = np.asarray(tr.obs_true, dtype=np.float32)
    same = (seen == true) | (np.isnan(seen) & np.isnan(true))
    return [int(i) for i in np.flatnonzero(~same.all(axis=0))]


def read_traces(path: str | os.PathLike[str]) -> Traces:
    """Read and validate a trace file; any problem raises one :class:`GatetraceError` sentence."""
    path = Path(path)
    where = _check_trace_path(path)
    return _read(path, where)


def read_traces_sha256(path: str | os.PathLike[str]) -> tuple[Traces, str]:
    """:func:`read_traces` and the SHA-256 of the file, from one read of its bytes: the
    checksum is of the very bytes the traces were parsed from (hashing the file again after
    reading it was a second read, and named another file if it was replaced in between)."""
    path = Path(path)
    where = _check_trace_path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise GatetraceError(f"{where} is not readable ({exc.strerror or exc})") from None
    return _read(pa.BufferReader(data), where), hashlib.sha256(data).hexdigest()


def _one_line(exc: BaseException) -> str:
    """``exc``'s message on one line: pyarrow's run over several ("Couldn't deserialize thrift:
    …\nDeserializing page header failed.\n"), and the CLI prints an error as one line."""
    return " ".join(str(exc).split())


def _check_trace_path(path: Path) -> str:
    """The name errors give ``path``, once it is known to be a file."""
    where = f"trace file {path}"
    if path.is_dir():
        raise GatetraceError(f"{where} is a folder, not a trace file (.parquet)")
    if not path.is_file():
        raise GatetraceError(f"{where} does not exist")
    return where


def _read(source: Path | pa.BufferReader, where: str) -> Traces:
    """The traces of ``source`` (a trace file's path or its bytes), validated."""
    try:
        # (read on this thread: no Arrow thread pool, whose workers still running as the process
        # exits abort it, "terminate called without an active exception", exit 134, after a
        # command that had finished; apache/arrow#34314. Measured on 40,000 rows: 94 ms to
        # read, against the pool's 54 ms and the seconds of an analysis.)
        pf = pq.ParquetFile(source, pre_buffer=False, page_checksum_verification=True)
        schema = pf.schema_arrow
    except (pa.ArrowException, OSError, ValueError) as exc:  # (a name not UTF-8: ValueError)
        raise GatetraceError(f"{where} is not a readable Parquet file ({_one_line(exc)})") from None
    raw = (schema.metadata or {}).get(META_KEY)
    if raw is None:
        raise GatetraceError(
            f"{where} has no gatetrace metadata; write traces with gatetrace rollout"
        )
    try:
        md = json.loads(raw)
    except ValueError:  # (JSONDecodeError and UnicodeDecodeError)
        raise GatetraceError(f"{where}: the gatetrace metadata is not valid JSON") from None
    meta = TraceMeta.from_dict(md, where)
    # (once: each schema.names is a new list, and a count of each in it was quadratic in the
    # columns, seconds for a flattened image's thousands of observation columns)
    names = schema.names
    dup = sorted(n for n, k in Counter(names).items() if k > 1)
    if dup:
        raise GatetraceError(
            f"{where} has the {noun(len(dup), 'column')} {', '.join(dup)} more than once"
        )
    # (before listing the columns the metadata asks for: a damaged file may ask for millions)
    asked = meta.groups.obs_dim + 2 * len(meta.groups.names)
    if asked > len(names):
        raise GatetraceError(
            f"{where}: its metadata declares {meta.groups.obs_dim} observation entries in "
            f"{len(meta.groups.names)} groups, more than the file's {len(names)} columns"
        )
    want = _columns(meta)
    have = set(names)
    missing = [c for c in want if c not in have]
    if missing:
        shown = ", ".join(missing[:8]) + (
            f" and {len(missing) - 8} more" if len(missing) > 8 else ""
        )
        raise GatetraceError(f"{where} lacks the {noun(len(missing), 'column')} {shown}")
    for name, typ in want.items():
        got = schema.field(name).type
        numeric = pa.types.is_integer(got) or pa.types.is_floating(got) or pa.types.is_boolean(got)
        if typ == pa.string():
            if not (
                pa.types.is_string(got)
                or pa.types.is_large_string(got)
                or pa.types.is_dictionary(got)
            ):
                raise GatetraceError(f"{where}: column {name} has type {got}, expected text")
        elif not numeric:
            raise GatetraceError(f"{where}: column {name} has type {got}, expected a number")
    true_cols = []
    if meta.schema_version == TRUE_OBS_SCHEMA_VERSION:
        true_cols = [f"obs_true_{i:02d}" for i in range(meta.groups.obs_dim)
                     if f"obs_true_{i:02d}" in have]  # fmt: skip
        for name in true_cols:
            got = schema.field(name).type
            if not (pa.types.is_integer(got) or pa.types.is_floating(got)):
                raise GatetraceError(f"{where}: column {name} has type {got}, expected a number")
    try:
        table = pf.read(columns=list(want) + true_cols, use_threads=False)
    except (pa.ArrowException, OSError, ValueError) as exc:  # an intact footer, damaged pages
        raise GatetraceError(
            f"{where} is damaged: its data cannot be read ({_one_line(exc)})"
        ) from None

    def col(name: str, dtype: Any = np.float64) -> np.ndarray:
        c = table.column(name)
        if c.null_count:
            if dtype is not np.float64:
                raise GatetraceError(
                    f"{where}: column {name} has {counted(c.null_count, 'empty value')}"
                )
            return c.to_numpy(zero_copy_only=False).astype(np.float64)
        x = c.to_numpy()
        if dtype is not np.float64 and x.dtype.kind == "f":  # another tool wrote floats
            bad = ~(np.abs(x) <= 2.0**31) | (x != np.round(x))  # (NaN too; casting cuts)
            if bad.any():
                r = int(np.flatnonzero(bad)[0])
                raise GatetraceError(
                    f"{where}: column {name} holds {counted(int(bad.sum()), 'value')} that "
                    f"{'is not a whole number' if bad.sum() == 1 else 'are not whole numbers'} "
                    f"(row {r}: {float(x[r])!r})"
                )
        return x.astype(dtype, copy=False)

    try:
        outcomes = table.column("outcome").to_pylist()
    except (pa.ArrowException, ValueError) as exc:  # (bytes that are not UTF-8 text)
        raise GatetraceError(
            f"{where}: column outcome is not readable text ({_one_line(exc)})"
        ) from None
    g = meta.groups
    na, nc = len(meta.action_nvec), max(meta.action_nvec)
    tr = Traces(
        meta=meta,
        trajectory=col("trajectory", np.int64),
        step=col("step", np.int64),
        time_s=col("time_s"),
        obs=np.stack([col(f"obs_{i:02d}") for i in range(g.obs_dim)], axis=1),
        gates=np.stack([col(f"gate_{n}") for n in g.names], axis=1),
        shares=np.stack([col(f"share_{n}") for n in g.names], axis=1),
        action=np.stack([col(f"action_{i}", np.int64) for i in range(na)], axis=1),
        action_probs=np.stack(
            [np.stack([col(f"prob_{i}_{j}") for j in range(nc)], axis=1) for i in range(na)], axis=1
        ),
        value=col("value"),
        reward=col("reward"),
        reward_components={c: col(f"reward_{c}") for c in meta.reward_components},
        position=np.stack([col(f"pos_{a}") for a in "xyz"], axis=1),
        wind_local=np.stack([col(f"wind_{a}") for a in "xyz"], axis=1),
        wind_global=np.stack([col(f"wind_global_{a}") for a in "xyz"], axis=1),
        coverage=col("coverage"),
        clearance_m=col("clearance_m"),
        outcome=np.asarray(outcomes, dtype=object),
    )
    if meta.schema_version == TRUE_OBS_SCHEMA_VERSION:
        tr.obs_true = tr.obs.copy()
        for name in true_cols:
            tr.obs_true[:, int(name[len("obs_true_") :])] = col(name)
    empty = sum(o is None for o in tr.outcome)
    if empty:
        raise GatetraceError(f"{where}: column outcome has {counted(empty, 'empty value')}")
    check_traces(tr, where)
    return tr
