"""Episode bookkeeping, success rates and convergence, and the metrics.csv / TensorBoard writer.

Column and tag names are ML-Agents' (``Environment/Cumulative Reward``, ``Losses/Value Loss``, …);
the run-folder contract in docs/architecture.md lists them. An env that names its reward
components adds the mean episode return of each, ``Reward/<Component>`` (:func:`reward_tags`).
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gatetrace._io import atomic_write_text
from gatetrace.errors import GatetraceError

__all__ = [
    "METRIC_COLUMNS",
    "REWARD_PREFIX",
    "EpisodeTracker",
    "MetricsWriter",
    "cumulative_convergence_episode",
    "reward_tags",
    "rolling_convergence_episode",
]

#: metrics.csv columns (docs/architecture.md); extra columns follow these.
METRIC_COLUMNS: tuple[str, ...] = (
    "step",
    "episodes",
    "wall_time_s",
    "Environment/Cumulative Reward",
    "Environment/Episode Length",
    "Losses/Value Loss",
    "Losses/Policy Loss",
    "Policy/Entropy",
    "Policy/Learning Rate",
    "Success/Cumulative Rate",
    "Success/Rolling Rate",
    "Performance/Steps Per Second",
)

#: Tag prefix of the per-component mean episode returns (``Reward/Distance``, …).
REWARD_PREFIX = "Reward/"


def reward_tags(names: Sequence[str]) -> tuple[str, ...]:
    """The metrics.csv column and TensorBoard tag of each reward component name: ``Reward/``
    and the name's words (split at ``_`` and spaces) each begun with a capital, as ML-Agents'
    tags read (``distance`` → ``Reward/Distance``, ``time_penalty`` → ``Reward/Time Penalty``).

    ``names`` must be non-empty texts whose tags all differ (``a_b`` and ``a b`` would share
    one column); anything else is one error naming them.
    """
    if isinstance(names, str | bytes) or not all(isinstance(n, str) for n in names):
        raise GatetraceError(
            f"the reward component names must be a sequence of texts, got {names!r}"
        )
    tags = []
    for name in names:
        words = name.replace("_", " ").split()
        if not words:
            raise GatetraceError(f"the reward component names {tuple(names)!r} hold an empty one")
        tags.append(REWARD_PREFIX + " ".join(w[:1].upper() + w[1:] for w in words))
    if len(set(tags)) != len(tags):
        same = sorted({t for t in tags if tags.count(t) > 1})
        raise GatetraceError(
            f"the reward component names {tuple(names)!r} give the same column twice "
            f"({', '.join(same)}): name each component once"
        )
    return tuple(tags)


def cumulative_convergence_episode(outcomes: np.ndarray, threshold: float) -> int | None:
    """The paper's criterion: the episode count n from which the cumulative success rate
    (successes / episodes so far) stays above ``threshold`` up to the last recorded episode.

    ``outcomes [E]`` bool, in episode order. ``None`` if the last cumulative rate is not above.
    """
    if outcomes.size == 0:
        return None
    rate = np.cumsum(outcomes, dtype=np.float64) / np.arange(1, outcomes.size + 1)
    below = np.nonzero(rate <= threshold)[0]
    if below.size == 0:
        return 1
    last = int(below[-1])
    return last + 2 if last + 1 < outcomes.size else None


def rolling_convergence_episode(outcomes: np.ndarray, window: int, threshold: float) -> int | None:
    """First episode count n ≥ ``window`` at which the success rate of the last ``window``
    episodes reaches ``threshold``; ``None`` if never."""
    if outcomes.size < window:
        return None
    c = np.concatenate([[0], np.cumsum(outcomes, dtype=np.int64)])
    rate = (c[window:] - c[:-window]) / window
    hit = np.nonzero(rate >= threshold)[0]
    return int(hit[0]) + window if hit.size else None


class EpisodeTracker:
    """Running returns and lengths of ``num_envs`` environments and the outcomes of all episodes;
    with ``components`` > 0, also the running return of each of that many reward components
    (``comp_ret [num_envs, components]``), whose period means :meth:`take_period_components`
    gives.

    Nothing in flight is checkpointed: the trainer resets the envs after each checkpoint
    (:meth:`reset_running`) and closes the summary period before it, so a resumed run starts
    from the same empty running sums and period lists as the uninterrupted one.
    """

    def __init__(self, num_envs: int, rolling_window: int, components: int = 0) -> None:
        self.window = rolling_window
        self.ret = np.zeros(num_envs, dtype=np.float64)
        self.length = np.zeros(num_envs, dtype=np.int64)
        self.comp_ret = np.zeros((num_envs, components), dtype=np.float64)
        self._outcomes = np.zeros(1024, dtype=bool)
        self._at_level = np.zeros(1024, dtype=bool)
        self.count = 0
        self.period_returns: list[float] = []
        self.period_lengths: list[int] = []
        # [k, components] blocks of the episodes that ended at one step
        self.period_components: list[np.ndarray] = []

    @property
    def outcomes(self) -> np.ndarray:
        """``[episodes]`` bool: success of every finished episode so far."""
        return self._outcomes[: self.count]

    @property
    def at_level(self) -> np.ndarray:
        """``[episodes]`` bool: which finished episodes began at the current level (of a start
        curriculum: its reach; all of them where no :meth:`new_level` came)."""
        return self._at_level[: self.count]

    def new_level(self) -> None:
        """The level changed: no episode finished so far began at the new one."""
        self._at_level[:] = False

    def load_outcomes(self, outcomes: np.ndarray, at_level: np.ndarray | None = None) -> None:
        """Restore the outcomes and their :attr:`at_level` marks (all set when not given)."""
        size = max(1024, 2 * outcomes.size)
        self._outcomes = np.zeros(size, dtype=bool)
        self._outcomes[: outcomes.size] = outcomes
        self._at_level = np.zeros(size, dtype=bool)
        self._at_level[: outcomes.size] = True if at_level is None else at_level
        self.count = int(outcomes.size)

    def reset_running(self) -> None:
        """Forget episodes in flight (after the environments are reset)."""
        self.ret[:] = 0.0
        self.length[:] = 0
        self.comp_ret[:] = 0.0

    def step(
        self,
        rewards: np.ndarray,
        dones: np.ndarray,
        successes: np.ndarray,
        at_level: np.ndarray | None = None,
        components: np.ndarray | None = None,
    ) -> None:
        """Add one step: ``rewards``, ``dones``, ``successes`` each ``[num_envs]``,
        ``at_level [num_envs]`` bool, whether each env's episode began at the current level
        (all, when not given), and ``components [num_envs, C]``, the step's reward components
        (C as given at construction; None: none this step)."""
        self.ret += rewards
        self.length += 1
        if components is not None:
            self.comp_ret += components
        if not dones.any():
            return
        idx = np.nonzero(dones)[0]
        self.period_returns.extend(self.ret[idx].tolist())
        self.period_lengths.extend(self.length[idx].tolist())
        if self.comp_ret.shape[1]:
            self.period_components.append(self.comp_ret[idx])  # (a copy: fancy indexing)
            self.comp_ret[idx] = 0.0
        n = idx.size
        if self.count + n > self._outcomes.size:
            grown = np.zeros(2 * (self.count + n), dtype=bool)
            grown[: self.count] = self._outcomes[: self.count]
            self._outcomes = grown
            marks = np.zeros(grown.size, dtype=bool)
            marks[: self.count] = self._at_level[: self.count]
            self._at_level = marks
        self._outcomes[self.count : self.count + n] = successes[idx]
        self._at_level[self.count : self.count + n] = True if at_level is None else at_level[idx]
        self.count += n
        self.ret[idx] = 0.0
        self.length[idx] = 0

    def cumulative_rate(self) -> float:
        return float(self.outcomes.mean()) if self.count else math.nan

    def rolling_rate(self) -> float:
        if not self.count:
            return math.nan
        return float(self.outcomes[-self.window :].mean())

    def take_period(self) -> tuple[float, float]:
        """Mean return and length of the episodes finished since the last call (NaN if none)."""
        r = float(np.mean(self.period_returns)) if self.period_returns else math.nan
        n = float(np.mean(self.period_lengths)) if self.period_lengths else math.nan
        self.period_returns.clear()
        self.period_lengths.clear()
        return r, n

    def take_period_components(self) -> np.ndarray:
        """``[C]``: the mean return of each reward component over the episodes finished since
        the last call (NaN each if none ended; they sum to :meth:`take_period`'s mean return
        where the reward is the sum of its components)."""
        c = self.comp_ret.shape[1]
        if self.period_components:
            mean = np.concatenate(self.period_components).mean(axis=0)
        else:
            mean = np.full(c, math.nan)
        self.period_components.clear()
        return mean


def _whole_step(text: Any) -> int:
    """A metrics row's ``step`` entry as the whole number it holds (``"4096"``, ``"4096.0"``),
    else a ValueError (before, ``inf`` was an OverflowError's traceback, and ``4096.7`` was
    taken for 4096)."""
    value = float(text)
    if not (math.isfinite(value) and value == int(value)):
        raise ValueError(f"step {text!r} is not a whole number")
    return int(value)


class MetricsWriter:
    """Appends one row per summary period to ``RUN_DIR/metrics.csv`` (rewritten atomically) and
    the same scalars to TensorBoard under ``RUN_DIR/tb``."""

    def __init__(self, run_dir: str | os.PathLike[str], resume_step: int | None = None) -> None:
        self.path = Path(run_dir, "metrics.csv")
        self.rows: list[dict[str, Any]] = []
        self.columns: list[str] = list(METRIC_COLUMNS)
        if resume_step is not None and self.path.is_file():
            try:
                with open(self.path, newline="") as f:
                    reader = csv.DictReader(f)
                    self.columns = list(reader.fieldnames or METRIC_COLUMNS)
                    self.rows = [r for r in reader if _whole_step(r["step"]) <= resume_step]
            except (KeyError, ValueError, TypeError, csv.Error, UnicodeDecodeError) as exc:
                raise GatetraceError(
                    f"{self.path} is not a metrics table of this run (a 'step' column of whole "
                    f"numbers on every row): {exc!r}"
                ) from None
        from torch.utils.tensorboard import SummaryWriter

        # TensorBoard hides the events from purge_step on; the row at resume_step is the
        # checkpoint's own, kept like the CSV's (the resumed run starts after it)
        purge = None if resume_step is None else resume_step + 1
        self.tb = SummaryWriter(log_dir=str(Path(run_dir, "tb")), purge_step=purge)

    def write(self, row: dict[str, Any]) -> None:
        for key in row:
            if key not in self.columns:
                self.columns.append(key)
        self.rows.append(row)
        step = int(row["step"])
        for key, value in row.items():
            if key in ("step",) or value is None:
                continue
            if isinstance(value, float) and math.isnan(value):
                continue
            self.tb.add_scalar(key, float(value), step)
        self.tb.flush()
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=self.columns, lineterminator="\n")
        writer.writeheader()
        for r in self.rows:
            writer.writerow({k: r.get(k, "") for k in self.columns})
        atomic_write_text(self.path, buf.getvalue())

    def close(self) -> None:
        self.tb.close()
