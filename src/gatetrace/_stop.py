"""How a command stopped by Ctrl-C or SIGTERM says so: the CLI's one line ``interrupted`` (exit
status 130) or ``terminated`` (143), followed, where the command can be resumed, by what was
kept and how to resume it (``interrupted: ...; run the same command again to resume``).

A command wraps its long work in :func:`resume_note`; the note it makes on the way out of a
stop is read by :func:`gatetrace.cli.main` for that line (typer turns a ``KeyboardInterrupt``
into its exit status, dropping the exception, so the note is kept here, not on it).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

__all__ = ["Terminated", "note_of_library", "resume_note", "take_note"]


class Terminated(BaseException):
    """SIGTERM, raised where the program is, so that the cleanups of an unfinished write run (its
    temporary file or folder removed) as on Ctrl-C; not an ``Exception``, so that nothing
    handles it as an error on the way up."""


_note: list[str] = []
_library: list[Callable[[], str | None]] = []


@contextlib.contextmanager
def resume_note(note: Callable[[], str | None]) -> Iterator[None]:
    """In the block, a Ctrl-C or SIGTERM that stops the command gets ``note()`` (called on the
    way out, once the block's own cleanups ran: what was kept and how to resume; None where
    nothing is) said after the CLI's ``interrupted:`` or ``terminated:``."""
    try:
        yield
    except (KeyboardInterrupt, Terminated):
        with contextlib.suppress(Exception):  # (a note that fails is no reason to say nothing)
            said = note()
            if said:
                _note[:] = [said]
        raise


def note_of_library(note: Callable[[], str | None]) -> None:
    """A command about to build a site's wind library (minutes of solving, inside its env)
    registers ``note()``: what a stop then keeps of the build (its finished directions), or
    None where nothing is (stopped before the first part, or once the library is written).
    :func:`take_note` says it before the command's own note, or, where the command has none,
    followed by how to resume it (the same command again: the build resumes its parts). A
    later registration replaces it; :func:`take_note` clears it."""
    _library[:] = [note]


def take_note() -> str | None:
    """The note of the last stop (see :func:`resume_note`), with that of a wind library being
    built (:func:`note_of_library`) first, cleared; None where neither was made."""
    said = _note[0] if _note else None
    built = None
    if _library:
        with contextlib.suppress(Exception):  # (a note that fails is no reason to say nothing)
            built = _library[0]()
    _note.clear()
    _library.clear()
    if built:
        return f"{built}; {said}" if said else f"{built}; run the same command again to resume it"
    return said
