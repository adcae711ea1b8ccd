"""Demonstrations for behavioural cloning (ML-Agents' ``behavioral_cloning``), and their file.

A demonstration is a stream of steps ``(observation, action, episode start)`` flown by some
expert. :func:`record_scripted` flies the urban drone's scripted pilot (``env/pilot.py``: an A*
street route planned on the city grid with 8 m clearance, and a wind-compensating step rule) and
keeps the episodes it finished successfully. :func:`save_demos` / :func:`load_demos` store a
stream as an ``.npz`` file of plain arrays (loaded with ``allow_pickle=False``) and check it: shape,
dtype, finiteness and the action range; a bad file is one clear error.

An episode that a time limit cut (``Demos.truncated``) has no return beyond its last step, so
the value targets of the pretraining leave its steps out (:attr:`Demos.returns_known`). A file
that holds such flags is format v2, which older versions refuse instead of taking the time
limits for terminal states; a stream without them is written as v1, as before, and v1 files
read as streams whose every episode ended in a terminal state.

The trainer uses a stream as an extra loss term in each PPO minibatch (docs/training.md,
"Behavioural cloning").
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gatetrace import __version__
from gatetrace._fields import check_seed
from gatetrace._io import atomic_path, check_writable_file, npz_reason
from gatetrace.errors import GatetraceError

__all__ = [
    "Demos",
    "check_demo_path",
    "demo_sequences",
    "discounted_returns",
    "load_demos",
    "record_scripted",
    "save_demos",
    "time_first",
]

_FORMAT = "gatetrace-demos-v2"
#: The format of a stream without truncation flags, which older versions read too.
_FORMAT_V1 = "gatetrace-demos-v1"


@dataclass(frozen=True)
class Demos:
    """A stream of demonstration steps, in episode order.

    Attributes:
        obs: ``[T, D]`` float32 observations the expert saw.
        actions: ``[T, A]`` int64 actions it took (MultiDiscrete indices).
        starts: ``[T]`` bool, True on each episode's first step.
        meta: what recorded it (JSON-ready).
        rewards: ``[T]`` float32 reward of each step, or None; with rewards, cloning pretraining
            also fits the value head to the episodes' discounted returns.
        truncated: ``[T]`` bool, True on the last step of each episode that a time limit cut
            (not a terminal state: its return goes on beyond it), or None: every episode
            ended in a terminal state (the scripted pilot's kept successes do).
    """

    obs: np.ndarray
    actions: np.ndarray
    starts: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    rewards: np.ndarray | None = None
    truncated: np.ndarray | None = None

    def __post_init__(self) -> None:
        obs, act, starts = self.obs, self.actions, self.starts
        if obs.ndim != 2 or act.ndim != 2 or starts.ndim != 1:
            raise GatetraceError(
                "demonstrations need obs [T, D], actions [T, A] and starts [T], got shapes "
                f"{obs.shape}, {act.shape} and {starts.shape}"
            )
        if not (obs.shape[0] == act.shape[0] == starts.shape[0]) or obs.shape[0] == 0:
            raise GatetraceError(
                "demonstration obs, actions and starts must have the same, non-zero number of "
                f"steps, got {obs.shape[0]}, {act.shape[0]} and {starts.shape[0]}"
            )
        if obs.shape[1] == 0 or act.shape[1] == 0:  # (actions [T, 0]: a ValueError of min())
            raise GatetraceError(
                "demonstration obs and actions need at least one entry per step, got shapes "
                f"{obs.shape} and {act.shape}"
            )
        if not np.isfinite(obs).all():
            bad = int(np.flatnonzero(~np.isfinite(obs).all(axis=1))[0])
            raise GatetraceError(f"demonstration observation {bad} is not finite (NaN or inf)")
        if self.rewards is not None and (
            self.rewards.shape != starts.shape or not np.isfinite(self.rewards).all()
        ):
            raise GatetraceError(
                f"demonstration rewards must be {starts.shape[0]} finite numbers, got shape "
                f"{self.rewards.shape}"
            )
        if act.min() < 0:
            raise GatetraceError("demonstration actions must be non-negative indices")
        if not starts[0]:
            raise GatetraceError("a demonstration stream must begin with an episode start")
        cut = self.truncated
        if cut is not None:
            if cut.shape != starts.shape or cut.dtype != np.bool_:
                raise GatetraceError(
                    f"demonstration truncation flags must be {starts.shape[0]} booleans, got "
                    f"{cut.dtype} of shape {cut.shape}"
                )
            inner = cut & ~np.r_[starts[1:].astype(bool), True]
            if inner.any():
                raise GatetraceError(
                    f"demonstration step {int(np.flatnonzero(inner)[0])} is marked truncated "
                    "but is not its episode's last step (the next step is no episode start): "
                    "a time limit cuts an episode at its end"
                )

    @property
    def steps(self) -> int:
        return int(self.obs.shape[0])

    @property
    def episodes(self) -> int:
        return int(self.starts.sum())

    @property
    def returns_known(self) -> np.ndarray:
        """``[T]`` bool: True on the steps of episodes that ended in a terminal state, whose
        :func:`discounted_returns` are whole; False on those of an episode cut by a time limit
        (``truncated``), whose return goes on beyond the stream."""
        if self.truncated is None:
            return np.ones(self.steps, dtype=bool)
        episode = np.cumsum(self.starts) - 1
        return ~np.isin(episode, episode[self.truncated])

    def check_for(self, obs_dim: int, action_nvec: tuple[int, ...]) -> None:
        """Raise a GatetraceError unless the stream fits a policy of this shape."""
        if self.obs.shape[1] != obs_dim or self.actions.shape[1] != len(action_nvec):
            raise GatetraceError(
                f"the demonstrations have {self.obs.shape[1]}-D observations and "
                f"{self.actions.shape[1]} action axes; the policy needs {obs_dim} and "
                f"{len(action_nvec)}"
            )
        over = self.actions >= np.asarray(action_nvec)[None, :]
        if over.any():
            axis = int(np.flatnonzero(over.any(axis=0))[0])
            raise GatetraceError(
                f"demonstration actions on axis {axis} exceed the policy's "
                f"{action_nvec[axis]} choices"
            )


def discounted_returns(demos: Demos, gamma: float) -> np.ndarray:
    """``[T]`` float32 return G_t = r_t + γ G_{t+1} of each step within its episode (each episode
    of a stream ends at the step before the next start, or at the stream's end). For an
    episode cut by a time limit that is the return up to the cut only: ``demos.returns_known``
    marks the steps whose return is whole."""
    if demos.rewards is None:
        raise GatetraceError("the demonstrations hold no rewards")
    out = np.zeros(demos.steps, dtype=np.float64)
    g = 0.0
    for t in range(demos.steps - 1, -1, -1):
        if t + 1 == demos.steps or demos.starts[t + 1]:
            g = 0.0
        g = float(demos.rewards[t]) + gamma * g
        out[t] = g
    return out.astype(np.float32)


def demo_sequences(demos: Demos, length: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The stream cut into ``S = T // length`` consecutive sequences, time first:
    obs ``[length, S, D]``, actions ``[length, S, A]``, starts ``[length, S]`` float32 (1 at each
    sequence's first step, since each begins from a zero recurrent state). The last
    ``T mod length`` steps are left out."""
    if demos.steps < length:
        raise GatetraceError(
            f"the demonstrations hold {demos.steps} steps, fewer than one sequence ({length})"
        )
    starts = time_first(demos.starts.astype(np.float32), length)
    starts[0] = 1.0
    return time_first(demos.obs, length), time_first(demos.actions, length), starts


def time_first(x: np.ndarray, length: int) -> np.ndarray:
    """Per-step values ``[T, ...]`` as ``[length, T // length, ...]`` sequences, as
    :func:`demo_sequences` cuts them (the tail beyond whole sequences left out)."""
    s = x.shape[0] // length
    y = x[: s * length].reshape(s, length, *x.shape[1:])
    return np.ascontiguousarray(np.swapaxes(y, 0, 1))


def record_scripted(
    config: Any = "default",
    episodes: int = 100,
    seed: int = 0,
    margin_m: float = 8.0,
    progress: bool = False,
    preference_aware: bool = False,
) -> Demos:
    """Fly the scripted pilot for ``episodes`` episodes (seeds ``seed``, ``seed + 1``, …) of the
    urban-drone env ``config`` (an ``EnvConfig``, preset name or dict) and keep the successful
    ones. Raises a GatetraceError if none succeeded.

    ``preference_aware``: the pilot plans each episode's route for the episode's preference
    (ω0, ω1), read from its first observation (the penalty group, entries 13–14), so that its
    routes trade time for coverage as the reward weighs them; else it flies the shortest route
    whatever the preference."""
    from gatetrace.env import OUTCOME_SUCCESS, UrbanDroneEnv
    from gatetrace.env.pilot import ScriptedPilot

    check_seed(seed, episodes, "the demonstrations' seed")

    if not isinstance(episodes, int) or not 1 <= episodes <= 100_000:
        raise GatetraceError(f"demo episodes must be an integer in [1, 100000], got {episodes!r}")
    if not isinstance(preference_aware, bool):
        raise GatetraceError(f"preference_aware must be true or false, got {preference_aware!r}")
    env = UrbanDroneEnv(config)
    penalty = env.groups["penalty"].slice if preference_aware else None
    pilot = ScriptedPilot(env.batch.grid, env.config.v_max_mps, env.config.dt_s, margin_m=margin_m)
    obs_rows: list[np.ndarray] = []
    act_rows: list[np.ndarray] = []
    start_rows: list[np.ndarray] = []
    rew_rows: list[np.ndarray] = []
    failed = 0
    iterator: Any = range(episodes)
    if progress:
        from rich.progress import track

        from gatetrace._progress import stderr_console

        iterator = track(iterator, description="scripted demonstrations", console=stderr_console())
    for ep in iterator:
        obs, info = env.reset(seed=seed + ep)
        pilot.plan(info["position"], info["target"], None if penalty is None else obs[penalty])
        ep_obs, ep_act, ep_rew = [], [], []
        done = False
        while not done:
            action = pilot.act(info["position"], info["wind"])
            ep_obs.append(np.asarray(obs, dtype=np.float32))
            ep_act.append(action)
            obs, reward, terminated, truncated, info = env.step(action)
            ep_rew.append(float(reward))
            done = bool(terminated or truncated)
        if int(info["outcome"]) != OUTCOME_SUCCESS:
            failed += 1
            continue
        obs_rows.append(np.stack(ep_obs))
        act_rows.append(np.stack(ep_act).astype(np.int64))
        rew_rows.append(np.asarray(ep_rew, dtype=np.float32))
        st = np.zeros(len(ep_obs), dtype=bool)
        st[0] = True
        start_rows.append(st)
    if not obs_rows:
        raise GatetraceError(
            f"the scripted pilot finished none of its {episodes} episodes; no demonstrations"
        )
    meta = {
        "source": "scripted pilot",
        "episodes_flown": episodes,
        "episodes_kept": len(obs_rows),
        "episodes_failed": failed,
        "seed": seed,
        "margin_m": margin_m,
        "preference_aware": preference_aware,
        "env": env.config.to_dict(),
        "gatetrace_version": __version__,
    }
    return Demos(
        np.concatenate(obs_rows),
        np.concatenate(act_rows),
        np.concatenate(start_rows),
        meta,
        np.concatenate(rew_rows),
    )


def check_demo_path(path: str | Path) -> Path:
    """Refuse a path :func:`save_demos` cannot write (not ``.npz``, a folder, below a file);
    creates nothing, so that a command checks it before flying its episodes."""
    path = Path(path)
    if path.suffix != ".npz":
        raise GatetraceError(f"a demonstration file must end in .npz, got {path.name}")
    return check_writable_file(path)


def save_demos(path: str | Path, demos: Demos) -> Path:
    """Write ``demos`` to ``path`` (``.npz``) atomically; returns the path."""
    path = check_demo_path(path)
    fmt = _FORMAT_V1 if demos.truncated is None else _FORMAT
    meta = json.dumps({"format": fmt, **demos.meta})
    arrays = {
        "obs": demos.obs.astype(np.float32),
        "actions": demos.actions.astype(np.int64),
        "starts": demos.starts.astype(np.bool_),
        "meta": np.array(meta),
    }
    if demos.rewards is not None:
        arrays["rewards"] = demos.rewards.astype(np.float32)
    if demos.truncated is not None:
        arrays["truncated"] = demos.truncated.astype(np.bool_)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
    return path


def load_demos(path: str | Path) -> Demos:
    """Read a demonstration file written by :func:`save_demos` (no pickles)."""
    path = Path(path)
    if path.is_dir():
        raise GatetraceError(f"{path} is a folder, not a demonstration file (.npz)")
    if not path.is_file():
        raise GatetraceError(f"demonstration file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("obs", "actions", "starts", "meta") if k not in data.files]
            if missing:
                raise GatetraceError(
                    f"{path} is not a gatetrace demonstration file (lacks {', '.join(missing)})"
                )
            meta = json.loads(str(data["meta"]))
            obs, actions, starts = data["obs"], data["actions"], data["starts"]
            rewards = data["rewards"] if "rewards" in data.files else None
            truncated = data["truncated"] if "truncated" in data.files else None
    # (EOFError: an empty or cut-short file, which the CLI's parser turned into a bare Abort
    # traceback; zlib.error: damaged compressed data; ValueError: JSON that does not parse too)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise GatetraceError(
            f"{path} is not a readable demonstration file: {npz_reason(exc)}"
        ) from None
    fmt = meta.get("format") if isinstance(meta, dict) else None
    if fmt not in (_FORMAT_V1, _FORMAT):
        version = str(fmt).removeprefix("gatetrace-demos-v")
        if isinstance(fmt, str) and version.isdigit() and int(version) > 2:
            raise GatetraceError(
                f"{path} is a demonstration file of format {fmt}, which a newer gatetrace "
                f"wrote; this one reads {_FORMAT_V1} and {_FORMAT} (upgrade to use it)"
            )
        raise GatetraceError(f"{path} is not a gatetrace demonstration file ({_FORMAT})")
    if obs.dtype != np.float32 or actions.dtype != np.int64 or starts.dtype != np.bool_:
        raise GatetraceError(
            f"{path}: expected float32 obs, int64 actions and bool starts, got {obs.dtype}, "
            f"{actions.dtype} and {starts.dtype}"
        )
    if rewards is not None and rewards.dtype != np.float32:
        raise GatetraceError(f"{path}: expected float32 rewards, got {rewards.dtype}")
    meta.pop("format")
    try:  # (the stream's own checks: an error of them named no file)
        return Demos(obs, actions, starts, meta, rewards, truncated)
    except GatetraceError as exc:
        raise GatetraceError(f"{path}: {exc}") from None
