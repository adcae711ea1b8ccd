"""Where progress goes: on stderr, and from the commands only where stderr is a terminal (a log
or a pipe gets none), so that stdout holds the results alone (``gatetrace train … > log``)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

__all__ = ["progress_shown", "rich_on_stderr"]


def progress_shown(progress: bool) -> bool:
    """Whether a command draws its progress: ``--progress`` (the default) and stderr a terminal
    (else a log got the bars' last frames)."""
    from rich.console import Console

    return progress and Console(stderr=True).is_terminal


@contextlib.contextmanager
def rich_on_stderr() -> Iterator[None]:
    """Point rich's default console at stderr while the block runs: the progress bars drawn
    without a console of their own (training's, the cloning's, the demonstrations') went to
    stdout, between the lines a script reads there. Restored on the way out."""
    import rich

    console = rich.get_console()
    if console.stderr:  # (already there: a block inside another)
        yield
        return
    before = console.__dict__
    rich.reconfigure(stderr=True)  # (gives the default console a new one's settings)
    try:
        yield
    finally:
        console.__dict__ = before
