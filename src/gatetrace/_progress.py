"""Where progress goes: on stderr, and from the commands only where stderr is a terminal (a log
or a pipe gets none), so that stdout holds the results alone (``gatetrace train … > log``)."""

from __future__ import annotations

from typing import Any

__all__ = ["progress_shown", "stderr_console"]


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
