"""Where progress goes: on stderr, and from the commands only where stderr is a terminal (a log
or a pipe gets none), so that stdout holds the results alone (``gatetrace train … > log``)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

__all__ = ["flight_bar", "progress_shown", "stderr_console", "step_bar"]


def progress_shown(progress: bool) -> bool:
    """Whether a command draws its progress: ``--progress`` (the default) and stderr a terminal
    (else a log got the bars' last frames)."""
    from rich.console import Console

    return progress and Console(stderr=True).is_terminal


def stderr_console() -> Any:
    """A rich console on stderr, for the bars of the library's own long work (training, the
    cloning, the demonstrations): on rich's default console, stdout, they went between the
    lines a script reads there."""
    from rich.console import Console

    return Console(stderr=True)


def _terminal_bar(enabled: bool, label: str, *texts: str) -> Any:
    """A rich progress bar on stderr: ``label``, the bar, a text column of each of ``texts``
    and the time elapsed; None where ``enabled`` is false or stderr is not a terminal."""
    from rich.console import Console

    console = Console(stderr=True)
    if not enabled or not console.is_terminal:
        return None
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn(f"[bold]{label}"), BarColumn(), *map(TextColumn, texts))
    return Progress(*columns, TimeElapsedColumn(), console=console)


@contextlib.contextmanager
def flight_bar(
    enabled: bool, trajectories: int, label: str
) -> Iterator[Callable[[int, int, int], None] | None]:
    """``progress(steps, limit, ended)`` for the flights of a recording (``label`` names them
    on the bar: "rollout", "calibration", …): a rich progress bar on
    stderr of the steps flown and the trajectories ended, started at the first step (so that a
    refusal or the note that a wind library is built comes without one) and stopped on the way
    out; None with --no-progress and where stderr is not a terminal (a log got the bar's last
    frame)."""
    bar = _terminal_bar(
        enabled,
        label,
        "step {task.completed:,}/{task.total:,}",
        f"{{task.fields[ended]:,}}/{trajectories:,} trajectories ended",
    )
    if bar is None:
        yield None
        return
    task = bar.add_task(label, total=1, ended=0)

    def progress(steps: int, limit: int, ended: int) -> None:
        bar.start()  # (a no-op once it runs)
        # (once every trajectory has ended, the flights are done: a full bar, not one stopped
        # at a third of the step limit)
        total = steps if ended == trajectories else limit
        bar.update(task, completed=steps, total=total, ended=ended)

    try:
        yield progress
    finally:
        if bar.live.is_started:
            bar.stop()


@contextlib.contextmanager
def step_bar(enabled: bool, label: str) -> Iterator[Callable[[int, int, str], None] | None]:
    """``progress(done, total, what)`` for work in a few long steps (the report's analyses and
    figures: ``what`` names the step under way, ``done`` of ``total`` finished): a rich
    progress bar on stderr labelled ``label``, started at the first call (so that a refusal
    comes without one) and stopped on the way out; None with --no-progress and where stderr
    is not a terminal (a log got the bar's last frame), as :func:`flight_bar`."""
    bar = _terminal_bar(
        enabled, label, "{task.completed:,}/{task.total:,} steps", "{task.fields[what]}"
    )
    if bar is None:
        yield None
        return
    task = bar.add_task(label, total=1, what="")

    def progress(done: int, total: int, what: str) -> None:
        bar.start()  # (a no-op once it runs)
        bar.update(task, completed=done, total=total, what=what)

    try:
        yield progress
    finally:
        if bar.live.is_started:
            bar.stop()
