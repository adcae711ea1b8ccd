"""The global-wind schedule: speed and direction that change at set intervals, blended.

Each drone's episode has its own schedule, held as keyframe arrays ``[N, K]`` (one keyframe per
interval). At episode time ``t`` the keyframe index is ``j = floor(t / interval_s)``; during the
first ``blend_s`` seconds of interval ``j`` the wind moves from keyframe ``j − 1`` to keyframe ``j``
along a smoothstep (speed linearly in the smoothstep, direction along the shorter arc), so there
are no instantaneous jumps (``blend_s = 0``, which would switch at once, is refused).
Evaluation is batched over drones at per-drone times.

Direction convention: the direction the wind blows *towards*, counter-clockwise from +x (east);
``direction_deg = 0`` is a wind blowing east, 90 a wind blowing north. The global wind is
horizontal (z component 0).

Modes:

* ``fixed``: one speed and direction for the whole episode (drawn per episode when
  ``random_initial``/``random_direction`` are set, else the configured values).
* ``random_walk``: starts like ``fixed``; at every interval the speed takes a Gaussian step of
  ``speed_step_mps`` (clipped to ``speed_range_mps``) and the direction one of
  ``direction_step_deg``.
* ``scripted``: keyframes ``script`` = ((speed m/s, direction deg), ...), one per interval, the last
  one held; identical for every episode.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass

import numba as nb
import numpy as np

from gatetrace._memory import physical_memory as _physical_memory
from gatetrace.errors import GatetraceError
from gatetrace.wind.base import (
    STREAM_SCHEDULE,
    check_env_ids,
    check_rows,
    hash_normal_pair,
    hash_uniform,
    stream_seed,
)

# numba's cache knows this file's text only: the digest of the gatetrace modules its
# cached kernels take code or values from (scripts/numba_stamps.py --write renews it)
_NUMBA_DEPENDS = "gatetrace.wind.base 8f28e35716133728"

__all__ = ["SCHEDULE_MODES", "GlobalWindSchedule", "WindScheduleConfig"]

SCHEDULE_MODES = ("fixed", "random_walk", "scripted")


@dataclass(frozen=True)
class WindScheduleConfig:
    """How the global wind (speed, direction) evolves during an episode."""

    mode: str = "random_walk"
    """One of ``fixed``, ``random_walk``, ``scripted``."""
    speed_mps: float = 6.0
    """Initial speed in m/s when ``random_initial`` is off."""
    direction_deg: float = 0.0
    """Initial direction in degrees (towards, CCW from east) when ``random_direction`` is off."""
    random_initial: bool = True
    """Draw the initial speed per episode uniformly from ``speed_range_mps``."""
    random_direction: bool = True
    """Draw the initial direction per episode uniformly from [0, 360) degrees."""
    speed_range_mps: tuple[float, float] = (2.0, 10.0)
    """Allowed speed range in m/s (initial draw and random-walk clipping)."""
    interval_s: float = 30.0
    """Seconds between keyframes (the wind state changes at every interval)."""
    blend_s: float = 5.0
    """Seconds over which a change is blended in, > 0 (no instantaneous jumps) and at most
    ``interval_s``."""
    speed_step_mps: float = 1.5
    """Standard deviation of the random-walk speed step in m/s per interval."""
    direction_step_deg: float = 20.0
    """Standard deviation of the random-walk direction step in degrees per interval."""
    script: tuple[tuple[float, float], ...] = ()
    """Scripted keyframes ((speed m/s, direction deg), ...), one per interval, the last held."""

    def __post_init__(self) -> None:
        if self.mode not in SCHEDULE_MODES:
            raise GatetraceError(
                f"wind schedule mode must be one of {', '.join(SCHEDULE_MODES)}, got {self.mode!r}"
            )
        # the kinds first (made in Python, not through the env's config, a string was a
        # TypeError from a comparison, a range of 3 numbers a ValueError from unpacking, and
        # random_initial="no" was on)
        for name in _NUMBER_FIELDS:
            v = getattr(self, name)
            if not _real(v):
                raise GatetraceError(f"wind {name} must be a number, got {v!r}")
        for name in ("random_initial", "random_direction"):
            v = getattr(self, name)
            if not isinstance(v, bool | np.bool_):
                raise GatetraceError(f"wind {name} must be true or false, got {v!r}")
        r = self.speed_range_mps
        if not (_pair(r) and all(_real(v) for v in r)):
            raise GatetraceError(f"wind speed_range_mps must be 2 numbers (low, high), got {r!r}")
        if not _pair(self.script, any_length=True):
            raise GatetraceError(
                f"wind script must be a list of (speed, direction) keyframes, got {self.script!r}"
            )
        lo, hi = (float(v) for v in self.speed_range_mps)
        if not (0.0 <= lo <= hi <= 100.0):
            raise GatetraceError(
                "wind speed_range_mps must satisfy 0 ≤ low ≤ high ≤ 100 m/s, "
                f"got {self.speed_range_mps}"
            )
        if not (0.0 <= self.speed_mps <= 100.0):
            raise GatetraceError(f"wind speed_mps must be in [0, 100] m/s, got {self.speed_mps}")
        if not math.isfinite(self.direction_deg):
            raise GatetraceError(f"wind direction_deg must be finite, got {self.direction_deg}")
        if not (0.1 <= self.interval_s <= 1e6):
            raise GatetraceError(f"wind interval_s must be in [0.1, 1e6] s, got {self.interval_s}")
        if not (0.0 < self.blend_s <= self.interval_s):
            # 0 would switch at once: the jump that the blend exists to avoid
            raise GatetraceError(
                f"wind blend_s must be in (0, interval_s = {self.interval_s:g}] s (a change is "
                f"blended in, never an instantaneous jump), got {self.blend_s}"
            )
        if not (0.0 <= self.speed_step_mps <= 100.0):
            raise GatetraceError(
                f"wind speed_step_mps must be in [0, 100] m/s, got {self.speed_step_mps}"
            )
        if not (0.0 <= self.direction_step_deg <= 360.0):
            raise GatetraceError(
                "wind direction_step_deg must be in [0, 360] degrees, "
                f"got {self.direction_step_deg}"
            )
        if self.mode == "scripted":
            if len(self.script) == 0:
                raise GatetraceError("wind schedule mode 'scripted' needs at least one keyframe")
            for k, frame in enumerate(self.script):
                if not _keyframe_ok(frame):
                    raise GatetraceError(
                        f"wind script keyframe {k} must be (speed in [0, 100] m/s, a finite "
                        f"direction in degrees), got {frame!r}"
                    )

    @property
    def max_speed(self) -> float:
        """Upper bound on the global wind speed in m/s under this schedule."""
        if self.mode == "scripted":
            return max(float(f[0]) for f in self.script)
        hi = float(self.speed_range_mps[1])
        start = hi if self.random_initial else float(self.speed_mps)
        return max(start, hi) if self.mode == "random_walk" else start


_NUMBER_FIELDS = (
    "speed_mps", "direction_deg", "interval_s", "blend_s", "speed_step_mps", "direction_step_deg",
)  # fmt: skip


def _real(v: object) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_)


def _pair(v: object, any_length: bool = False) -> bool:
    """A list, tuple or 1-D array (not text) of 2 items (``any_length``: of any number)."""
    if isinstance(v, np.ndarray):
        return v.ndim == 1 and (any_length or v.size == 2)
    if not isinstance(v, Sequence) or isinstance(v, str | bytes):
        return False
    return any_length or len(v) == 2


def _keyframe_ok(frame: object) -> bool:
    """A scripted keyframe is two numbers: a speed in [0, 100] m/s and a finite direction (a
    NaN or infinite one made the global wind NaN)."""
    if not isinstance(frame, Sequence) or isinstance(frame, str) or len(frame) != 2:
        return False
    if not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in frame):
        return False
    return 0.0 <= float(frame[0]) <= 100.0 and math.isfinite(float(frame[1]))


_MODE_CODE = {"fixed": 0, "random_walk": 1, "scripted": 2}


@nb.njit(cache=True)
def _reset_kernel(
    ids: np.ndarray,
    seeds: np.ndarray,
    mode: int,
    speed0: float,
    dir0: float,
    random_initial: bool,
    random_direction: bool,
    lo: float,
    hi: float,
    script: np.ndarray,
    key_speed: np.ndarray,
    key_dir: np.ndarray,
    key_vec: np.ndarray,
    sub_seed: np.ndarray,
    generated: np.ndarray,
) -> None:
    """Keyframe 0 of each new episode (later keyframes are generated on demand)."""
    for r in range(ids.shape[0]):
        d = ids[r]
        s = stream_seed(seeds[r], STREAM_SCHEDULE)
        sub_seed[d] = s
        generated[d] = 0
        if mode == 2:
            key_speed[d, 0] = script[0, 0]
            key_dir[d, 0] = script[0, 1]
            key_vec[d, 0, 0] = script[0, 0] * np.cos(script[0, 1])
            key_vec[d, 0, 1] = script[0, 0] * np.sin(script[0, 1])
            continue
        key_speed[d, 0] = lo + (hi - lo) * hash_uniform(s, 0) if random_initial else speed0
        key_dir[d, 0] = 2.0 * np.pi * hash_uniform(s, 1) if random_direction else dir0
        key_vec[d, 0, 0] = key_speed[d, 0] * np.cos(key_dir[d, 0])
        key_vec[d, 0, 1] = key_speed[d, 0] * np.sin(key_dir[d, 0])


@nb.njit(cache=True, inline="always")
def _extend(
    d: int,
    j: int,
    mode: int,
    lo: float,
    hi: float,
    speed_step: float,
    dir_step: float,
    script: np.ndarray,
    key_speed: np.ndarray,
    key_dir: np.ndarray,
    key_vec: np.ndarray,
    sub_seed: np.ndarray,
    generated: np.ndarray,
) -> None:
    """Generate drone ``d``'s keyframes up to ``j``: keyframe k is a pure function of the episode
    seed and keyframe k − 1, so generating lazily gives the same values as generating at reset."""
    k = generated[d]
    while k < j:
        k += 1
        if mode == 2:
            kk = min(k, script.shape[0] - 1)
            key_speed[d, k] = script[kk, 0]
            key_dir[d, k] = script[kk, 1]
        elif mode == 1:
            z1, z2 = hash_normal_pair(sub_seed[d], 1_000_000 + k)
            key_speed[d, k] = min(max(key_speed[d, k - 1] + speed_step * z1, lo), hi)
            key_dir[d, k] = key_dir[d, k - 1] + dir_step * z2
        else:
            key_speed[d, k] = key_speed[d, k - 1]
            key_dir[d, k] = key_dir[d, k - 1]
        key_vec[d, k, 0] = key_speed[d, k] * np.cos(key_dir[d, k])
        key_vec[d, k, 1] = key_speed[d, k] * np.sin(key_dir[d, k])
    generated[d] = k


@nb.njit(cache=True)
def _eval_kernel(
    ids: np.ndarray,
    t: np.ndarray,
    interval: float,
    blend: float,
    mode: int,
    lo: float,
    hi: float,
    speed_step: float,
    dir_step: float,
    script: np.ndarray,
    key_speed: np.ndarray,
    key_dir: np.ndarray,
    key_vec: np.ndarray,
    sub_seed: np.ndarray,
    generated: np.ndarray,
    out_vec: np.ndarray,
    out_speed: np.ndarray,
    out_dir: np.ndarray,
) -> None:
    k_count = key_speed.shape[1]
    for r in range(ids.shape[0]):
        d = ids[r]
        tr = t[r]
        # clamped as a float: the index of a time past int64 (1e20 s, infinity) overflowed and
        # read outside the keyframes; beyond the horizon the last keyframe holds
        q = tr // interval if tr > 0.0 else 0.0
        j = int(q) if q < k_count - 1 else k_count - 1
        if generated[d] < j:
            _extend(
                d,
                j,
                mode,
                lo,
                hi,
                speed_step,
                dir_step,
                script,
                key_speed,
                key_dir,
                key_vec,
                sub_seed,
                generated,
            )
        tau = tr - j * interval
        if j > 0 and tau < blend:
            s = tau / blend
            w = s * s * (3.0 - 2.0 * s)
            sp = key_speed[d, j - 1] + w * (key_speed[d, j] - key_speed[d, j - 1])
            delta = key_dir[d, j] - key_dir[d, j - 1]
            delta = (delta + np.pi) % (2.0 * np.pi) - np.pi
            di = key_dir[d, j - 1] + w * delta
            out_vec[r, 0] = sp * np.cos(di)
            out_vec[r, 1] = sp * np.sin(di)
        else:
            sp = key_speed[d, j]
            di = key_dir[d, j]
            out_vec[r, 0] = key_vec[d, j, 0]  # precomputed: no trigonometry between blends
            out_vec[r, 1] = key_vec[d, j, 1]
        out_speed[r] = sp
        out_dir[r] = di
        out_vec[r, 2] = 0.0


@nb.njit(cache=True)
def _extend_all(
    ids,
    j,
    mode,
    lo,
    hi,
    speed_step,
    dir_step,
    script,
    key_speed,
    key_dir,
    key_vec,
    sub_seed,
    generated,
):
    for r in range(ids.shape[0]):
        _extend(
            ids[r],
            j,
            mode,
            lo,
            hi,
            speed_step,
            dir_step,
            script,
            key_speed,
            key_dir,
            key_vec,
            sub_seed,
            generated,
        )


@nb.njit(cache=True)
def _times_ok(t: np.ndarray) -> bool:
    """Every entry of ``t`` is a finite time ≥ 0 (one compiled pass without a branch, which
    the compiler vectorizes: NumPy's checks cost several µs per call at the single env's one
    row, and allocate at N)."""
    ok = True
    for r in range(t.shape[0]):
        ok &= (t[r] >= 0.0) & (t[r] < np.inf)
    return ok


def _refuse_times(t: np.ndarray) -> None:
    """Raise for the first episode time of ``t`` that is not finite and ≥ 0 (a NaN or a
    negative one read as 0 s, the first keyframe, without a word; an infinite one as the
    last)."""
    r = int(np.flatnonzero(~(np.isfinite(t) & (t >= 0.0)))[0])
    raise GatetraceError(
        "the wind schedule's episode times must be finite seconds ≥ 0 since the episode's "
        f"start, got {t[r]} at row {r}"
    )


_KEYFRAME_BYTES = 4 * 8
"""Per drone and keyframe: speed, direction and the (x, y) vector, float64."""


class GlobalWindSchedule:
    """Per-drone global-wind schedules for N drones, evaluated in batch.

    Args:
        config: the schedule settings.
        num_envs: N, the number of drones.
        horizon_s: the longest episode in seconds; keyframes cover ``[0, horizon_s]`` (the last
            keyframe is held beyond it).

    Attributes:
        key_speed: ``[N, K]`` float64 keyframe speeds in m/s.
        key_dir: ``[N, K]`` float64 keyframe directions in radians (towards, CCW from east).
        key_vec: ``[N, K, 2]`` float64 keyframe wind vectors (x, y) in m/s.
        generated: ``[N]`` int64, the last keyframe generated so far for each drone: keyframes
            are drawn lazily as an episode reaches them (a reset costs O(1) per drone, whatever
            the horizon); :meth:`materialize` generates them all.
    """

    def __init__(self, config: WindScheduleConfig, num_envs: int, horizon_s: float) -> None:
        if not isinstance(config, WindScheduleConfig):  # (the wind models pass theirs on)
            hint = " (give its .config)" if isinstance(config, GlobalWindSchedule) else ""
            raise GatetraceError(
                f"the wind schedule settings must be a WindScheduleConfig, got "
                f"{type(config).__name__}{hint}"
            )
        # (2.5 drones were 2, and a string a TypeError from the comparison)
        if not (isinstance(num_envs, numbers.Integral) and not isinstance(num_envs, bool)) or (
            num_envs < 1
        ):
            raise GatetraceError(
                f"the wind schedule needs num_envs, a whole number ≥ 1, got {num_envs!r}"
            )
        if not (_real(horizon_s) and horizon_s > 0.0 and math.isfinite(horizon_s)):
            raise GatetraceError(
                f"the wind schedule horizon must be a positive number of seconds, got {horizon_s!r}"
            )
        self.config = config
        self.num_envs = int(num_envs)
        self.num_keyframes = math.ceil(horizon_s / config.interval_s) + 1
        need = self.num_envs * self.num_keyframes * _KEYFRAME_BYTES
        have = _physical_memory()
        if have is not None and need > have:  # refused before the arrays, not killed in them
            raise GatetraceError(
                f"the wind schedule of {self.num_envs:,} drones over {horizon_s:g} s, one "
                f"keyframe every {config.interval_s:g} s, needs {self.num_keyframes:,} "
                f"keyframes per drone, about {need / 2**30:.1f} GiB, more than this machine's "
                f"{have / 2**30:.1f} GiB; use a longer interval_s or a shorter time_limit_s"
            )
        self.key_speed = np.zeros((self.num_envs, self.num_keyframes))
        self.key_dir = np.zeros((self.num_envs, self.num_keyframes))
        self.key_vec = np.zeros((self.num_envs, self.num_keyframes, 2))
        self.generated = np.zeros(self.num_envs, dtype=np.int64)
        self._sub_seed = np.zeros(self.num_envs, dtype=np.uint64)
        self._all_ids = np.arange(self.num_envs, dtype=np.int64)
        script = np.array(config.script, dtype=np.float64).reshape(-1, 2)
        # reduced modulo 360° exactly (fmod of a float64 is exact) before the conversion: the
        # radians of a huge angle (1.5e16° and more) had lost its direction, and the field
        # wind's lookup turned it into NaN wind
        script[:, 1] = np.deg2rad(np.fmod(script[:, 1], 360.0))
        self._script = script if script.size else np.zeros((1, 2))
        self._speed_buf = np.zeros(self.num_envs)
        self._dir_buf = np.zeros(self.num_envs)
        lo, hi = (float(v) for v in config.speed_range_mps)
        self._walk = (
            _MODE_CODE[config.mode],
            lo,
            hi,
            float(config.speed_step_mps),
            math.radians(config.direction_step_deg),
            self._script,
        )

    @property
    def max_speed(self) -> float:
        """Upper bound on the global speed in m/s."""
        return self.config.max_speed

    def reset(self, env_ids: np.ndarray, episode_seeds: np.ndarray) -> None:
        """Draw schedules for drones ``env_ids`` ``[M]`` from ``episode_seeds`` ``[M]`` (uint64)."""
        ids = check_env_ids(env_ids, self.num_envs)
        check_rows(ids.shape[0], episode_seeds=episode_seeds)
        self._reset(ids, np.ascontiguousarray(episode_seeds, dtype=np.uint64))

    def _reset(self, ids: np.ndarray, seeds: np.ndarray) -> None:
        """:meth:`reset` of checked ids (``[M]`` int64) and seeds (``[M]`` uint64), both
        C-contiguous (a field wind checks them once for its gusts and the schedule)."""
        c = self.config
        mode, lo, hi, _, _, script = self._walk
        _reset_kernel(
            ids,
            seeds,
            mode,
            float(c.speed_mps),
            math.radians(math.fmod(c.direction_deg, 360.0)),  # (exactly, as the script's)
            bool(c.random_initial),
            bool(c.random_direction),
            lo,
            hi,
            script,
            self.key_speed,
            self.key_dir,
            self.key_vec,
            self._sub_seed,
            self.generated,
        )

    def materialize(self, env_ids: np.ndarray | None = None) -> None:
        """Generate every keyframe of drones ``env_ids`` (None: all) now."""
        ids = self._all_ids if env_ids is None else check_env_ids(env_ids, self.num_envs)
        _extend_all(
            ids,
            self.num_keyframes - 1,
            *self._walk,
            self.key_speed,
            self.key_dir,
            self.key_vec,
            self._sub_seed,
            self.generated,
        )

    def evaluate(
        self,
        t: np.ndarray,
        out_vec: np.ndarray,
        out_speed: np.ndarray | None = None,
        out_dir: np.ndarray | None = None,
        env_ids: np.ndarray | None = None,
    ) -> None:
        """Global wind at episode times ``t`` (``[M]`` s) for drones ``env_ids`` (None: all, M = N).

        Fills ``out_vec`` ``[M, 3]`` (m/s) and, if given, ``out_speed`` ``[M]`` (m/s) and
        ``out_dir`` ``[M]`` (radians, towards, CCW from east).
        """
        ids = self._all_ids if env_ids is None else check_env_ids(env_ids, self.num_envs)
        given = {"out_speed": out_speed, "out_dir": out_dir}
        check_rows(ids.shape[0], t=t, out_vec=out_vec,
                   **{k: v for k, v in given.items() if v is not None})  # fmt: skip
        self._evaluate(ids, t, out_vec, out_speed, out_dir)

    def _evaluate(
        self,
        ids: np.ndarray,
        t: np.ndarray,
        out_vec: np.ndarray,
        out_speed: np.ndarray | None = None,
        out_dir: np.ndarray | None = None,
    ) -> None:
        """:meth:`evaluate` for drone indices and arrays already checked (:func:`check_env_ids`,
        :func:`check_rows`: the wind models check theirs once per sample call). The times are
        checked here."""
        m = ids.shape[0]
        if not _times_ok(t):  # (once per call, before the kernel writes anything)
            _refuse_times(t)
        if m > self._speed_buf.shape[0]:  # the same drone at many times
            self._speed_buf = np.zeros(m)
            self._dir_buf = np.zeros(m)
        sp = out_speed if out_speed is not None else self._speed_buf[:m]
        di = out_dir if out_dir is not None else self._dir_buf[:m]
        _eval_kernel(
            ids,
            t,
            float(self.config.interval_s),
            float(self.config.blend_s),
            *self._walk,
            self.key_speed,
            self.key_dir,
            self.key_vec,
            self._sub_seed,
            self.generated,
            out_vec,
            sp,
            di,
        )
