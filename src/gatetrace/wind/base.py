"""The wind interface the environment talks to, and the per-episode random streams.

The environment owns N drones, each in its own episode with its own clock. A wind model keeps,
per drone, the state of that episode's global-wind schedule (and gusts, if any), and answers
batched queries: the local wind at N positions and episode times, and the strong-wind zone
each position is in or near. Every array is batched over drones; nothing loops in Python over
drones. Outputs are written into caller-owned arrays so that the hot path allocates nothing.

Randomness is counter-based: every episode of every drone has a 64-bit ``episode seed`` (drawn by
the environment from the drone's own generator), and a model derives any number of independent
draws from it with :func:`hash_uniform` / :func:`hash_normal` (a SplitMix64 hash of seed, stream
and counter). Draws are therefore a pure function of (drone key, episode number, stream, index):
the batched environment equals N single environments without a Python loop per drone at reset.

Implementations: :class:`gatetrace.wind.uniform.UniformWind` (a global wind with a schedule,
no buildings) and the building-shaped field wind of :mod:`gatetrace.wind` (issue: 3-D flow
field library), both behind this same interface; :func:`gatetrace.wind.factory.make_wind_model`
builds one from a config.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numba as nb
import numpy as np

from gatetrace.errors import GatetraceError

__all__ = [
    "STREAM_ENV",
    "STREAM_GUST",
    "STREAM_POLICY",
    "STREAM_SCHEDULE",
    "STREAM_WIND_OTHER",
    "WindModel",
    "check_env_ids",
    "check_rows",
    "hash_normal",
    "hash_normal_pair",
    "hash_uniform",
    "mix64",
    "stream_seed",
]

#: Stream ids: each consumer of an episode seed derives its own sub-seed with :func:`stream_seed`.
STREAM_ENV = 1  # preference weights, corner pair
STREAM_SCHEDULE = 2  # global-wind schedule keyframes
STREAM_GUST = 3  # turbulence / gusts
STREAM_WIND_OTHER = 4  # anything else a wind model needs
STREAM_POLICY = 5  # actions sampled from the policy in rollouts and evaluations

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_INV53 = 1.0 / 9007199254740992.0  # 2**-53


@nb.njit(cache=True, inline="always")
def mix64(x: np.uint64) -> np.uint64:
    """SplitMix64 finaliser: a bijective 64-bit hash (uint64 in, uint64 out)."""
    z = np.uint64(x) + _GOLDEN
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@nb.njit(cache=True, inline="always")
def stream_seed(seed: np.uint64, stream: int) -> np.uint64:
    """Sub-seed of ``seed`` for consumer ``stream`` (one of the ``STREAM_*`` ids)."""
    return mix64(np.uint64(seed) ^ mix64(np.uint64(stream)))


@nb.njit(cache=True, inline="always")
def hash_uniform(seed: np.uint64, counter: int) -> float:
    """The ``counter``-th uniform draw in [0, 1) of the stream ``seed`` (53-bit resolution)."""
    h = mix64(np.uint64(seed) + mix64(np.uint64(counter)))
    return float(h >> _S11) * _INV53


@nb.njit(cache=True, inline="always")
def hash_normal(seed: np.uint64, counter: int) -> float:
    """A standard normal draw (Box–Muller on uniform draws ``2·counter`` and ``2·counter+1``)."""
    u1 = 1.0 - hash_uniform(seed, 2 * counter)  # (0, 1], so the log is finite
    u2 = hash_uniform(seed, 2 * counter + 1)
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


@nb.njit(cache=True, inline="always")
def hash_normal_pair(seed: np.uint64, counter: int) -> tuple[float, float]:
    """Two independent standard normal draws (both Box–Muller outputs of the same uniforms as
    :func:`hash_normal`, whose value is the first)."""
    u1 = 1.0 - hash_uniform(seed, 2 * counter)
    u2 = hash_uniform(seed, 2 * counter + 1)
    r = np.sqrt(-2.0 * np.log(u1))
    return r * np.cos(2.0 * np.pi * u2), r * np.sin(2.0 * np.pi * u2)


def check_env_ids(env_ids: np.ndarray, num_envs: int) -> np.ndarray:
    """``env_ids`` as the kernels take them (``[M]`` int64, C-contiguous), once checked in
    NumPy: whole numbers in ``[0, num_envs)`` (the kernels index the per-drone arrays with them
    unchecked, and an id out of range read or wrote outside them)."""
    ids = np.asarray(env_ids)
    if ids.ndim != 1 or (ids.size and ids.dtype.kind not in "iu"):
        raise GatetraceError(
            f"wind env_ids must be a 1-D array of drone indices, got {ids.dtype} of shape "
            f"{ids.shape}"
        )
    if ids.size and (ids.min() < 0 or ids.max() >= num_envs):
        bad = ids[(ids < 0) | (ids >= num_envs)][0]
        raise GatetraceError(f"wind env_ids must be drone indices in [0, {num_envs}), got {bad}")
    return np.ascontiguousarray(ids, dtype=np.int64)


#: The arrays of :meth:`WindModel.sample` (and the schedule's) that hold a 3-vector per row.
_VECTORS = frozenset({"pos", "vel", "out_wind", "out_global", "out_vec"})


def check_rows(m: int, **arrays: np.ndarray) -> None:
    """Every array has ``m`` rows, one per drone index, and the shape the kernels read and
    write: ``[m, 3]`` for positions and wind vectors, ``[m]`` for the rest (the kernels read and
    write row r of each, and its three columns, for r < M unchecked).

    Called on every step of the env, so the common case is one attribute read and one tuple
    comparison per array (about 1 µs for the six of a sample call)."""
    vector, value = (m, 3), (m,)
    for name, a in arrays.items():
        if getattr(a, "shape", None) != (vector if name in _VECTORS else value):
            _refuse_shape(m, name, a)


def _refuse_shape(m: int, name: str, a: object) -> None:
    if not isinstance(a, np.ndarray):
        raise GatetraceError(f"wind {name} must be a NumPy array, got {type(a).__name__}")
    shape = a.shape
    rows = shape[:1]
    if rows != (m,):
        got = rows[0] if rows else "no"
        raise GatetraceError(
            f"wind {name} has {got} row{'' if got == 1 else 's'} for {m} drone indices; "
            "give one row per index"
        )
    want = (m, 3) if name in _VECTORS else (m,)
    raise GatetraceError(
        f"wind {name} has shape {shape}; it must be {list(want)} "
        f"({'a 3-vector' if name in _VECTORS else 'one value'} per drone index)"
    )


class WindModel(ABC):
    """Batched local wind for N drones.

    Attributes:
        max_speed: an upper bound on |local wind| in m/s, used to normalise the observation.
        num_envs: N, the number of drones whose schedules this model holds.
        max_zones: upper bound on the number of distinct strong-wind zone ids (≤ 64, so that
            the environment can keep per-drone zone memories as 64-bit masks).
        uses_velocity: whether :meth:`sample` reads the drones' velocities (its ``vel``
            argument). The environment passes ``vel`` only to a model that says so (the field
            wind with gusts, whose gust time scales follow the airspeed); a model that leaves it
            False is called without it, so one whose ``sample`` has no ``vel`` parameter keeps
            working.
    """

    max_speed: float
    num_envs: int
    max_zones: int = 64
    uses_velocity: bool = False

    @abstractmethod
    def reset(self, env_ids: np.ndarray, episode_seeds: np.ndarray) -> None:
        """Start new episodes for the drones ``env_ids``: draw their schedules.

        Args:
            env_ids: ``[M]`` int64 drone indices in ``[0, num_envs)``, no repeats.
            episode_seeds: ``[M]`` uint64, one seed per new episode. All randomness of the
                episode comes from it (use ``stream_seed(seed, STREAM_SCHEDULE)`` etc. and
                :func:`hash_uniform` / :func:`hash_normal`), so the same seed gives the same wind
                whatever the batch size or the position of the drone in the batch.
        """

    @abstractmethod
    def sample(
        self,
        pos: np.ndarray,
        t: np.ndarray,
        out_wind: np.ndarray,
        out_global: np.ndarray,
        out_zone: np.ndarray,
        out_closeness: np.ndarray,
        out_near: np.ndarray,
        env_ids: np.ndarray | None = None,
        vel: np.ndarray | None = None,
    ) -> None:
        """Fill the outputs for row r: drone ``env_ids[r]`` (or ``r`` if ``env_ids`` is None).

        Args:
            pos: ``[M, 3]`` float64 positions in metres (x east, y north, z up).
            t: ``[M]`` float64 seconds since each drone's episode start.
            out_wind: ``[M, 3]`` float64, local wind velocity in m/s (zero inside buildings).
            out_global: ``[M, 3]`` float64, the global (free-stream reference) wind in m/s.
            out_zone: ``[M]`` int64, id of the strong-wind zone the drone is inside, −1 if none.
            out_closeness: ``[M]`` float64 in [0, 1]: how deep inside that zone (the depth
                from its edge / 20 m, 1 from 20 m inside on, 0 at its edge or outside: a zone
                narrower than 40 m stays below 1 at its centre); the detour penalty is
                −0.1 × closeness per step.
            out_near: ``[M]`` int64, id of a strong-wind zone whose edge is within the
                approach margin of the drone (inside counts as near), −1 if none.
            env_ids: ``[M]`` int64 drone indices, or None for all N drones in order (M = N).
            vel: ``[M, 3]`` float64 ground velocities of the drones in m/s over the step that
                brought them to ``pos``, or None (not known: a model then takes the drones to
                hover). Read only by a model whose ``uses_velocity`` is True.
        """
