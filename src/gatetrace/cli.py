"""The ``gatetrace`` command line. It wires the stages and holds no logic of its own.

Each command group lives in :mod:`gatetrace.commands` and imports its stage lazily, so
``gatetrace --help`` stays fast. A :class:`~gatetrace.errors.GatetraceError` raised anywhere
becomes one line on stderr and exit status 2, with no traceback.
"""

from __future__ import annotations

import _thread
import functools
import inspect
import os
import signal
import sys
import threading
import time
import typing
from pathlib import PurePath

import typer

from gatetrace._stop import Terminated as _Terminated
from gatetrace._stop import take_note
from gatetrace.commands import analysis as analysis_cmd
from gatetrace.commands import city as city_cmd
from gatetrace.commands import demo as demo_cmd
from gatetrace.commands import explain as explain_cmd
from gatetrace.commands import monitor as monitor_cmd
from gatetrace.commands import pipeline as pipeline_cmd
from gatetrace.commands import train as train_cmd
from gatetrace.commands import wind as wind_cmd
from gatetrace.errors import GatetraceError

app = typer.Typer(
    name="gatetrace",
    help="Train a group-gated drone policy, record its priority traces, analyse and report them.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        from gatetrace import __version__

        typer.echo(f"gatetrace {__version__}")
        raise typer.Exit()


@app.callback()
def _options(
    version: typing.Annotated[
        bool,
        typer.Option(
            "--version", callback=_version, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
) -> None:
    """Train a group-gated drone policy, record its priority traces, analyse and report them."""


app.add_typer(city_cmd.app, name="city")
app.add_typer(wind_cmd.app, name="wind")
train_cmd.register(app)
analysis_cmd.register(app)
explain_cmd.register(app)
pipeline_cmd.register(app)
demo_cmd.register(app)
monitor_cmd.register(app)


@functools.cache
def _command() -> typer.core.TyperGroup:
    """The click command of ``app``, built once: ``app(...)`` builds it at every call, and the
    checks of the words before it needed it too (35 ms each)."""
    command = typer.main.get_command(app)
    _join_help_lines(command)
    return command  # type: ignore[return-value]


def _join_help_lines(command: object) -> None:
    """Join the lines of each paragraph of every (sub)command's help into one, as the terminal
    wraps it: typer's rich help keeps the line breaks of a docstring after its first paragraph,
    so ``wind build --help`` printed "(it cost" at the end of one line and "minutes of solving)"
    alone on the next, at any terminal width."""
    help_text = getattr(command, "help", None)
    if isinstance(help_text, str):
        paragraphs = inspect.cleandoc(help_text).split("\n\n")
        command.help = "\n\n".join(" ".join(p.split()) for p in paragraphs)  # type: ignore[attr-defined]
    for sub in getattr(command, "commands", {}).values():
        _join_help_lines(sub)


# typer's command-line errors (an unknown option, a bad value) derive from this class; it is
# reached through typer's public BadParameter, since typer keeps its own copy of click
_CLICK_EXCEPTION = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


def _leading_command(argv: list[str] | None) -> tuple[object, list[str], list[str]]:
    """The (sub)command that the leading words of ``argv`` name, those names, and the words
    after them."""
    words = sys.argv[1:] if argv is None else argv
    cmd: object = _command()
    at = 0
    while at < len(words) and words[at] in getattr(cmd, "commands", {}):
        cmd = cmd.commands[words[at]]  # type: ignore[attr-defined]
        at += 1
    return cmd, list(words[:at]), list(words[at:])


def _command_path(argv: list[str] | None) -> str:
    """``gatetrace`` and the (sub)command names that lead ``argv`` (for an error that carries no
    context, such as an option given without its value)."""
    return " ".join(["gatetrace", *_leading_command(argv)[1]])


def _is_path(annotation: object) -> bool:
    """Whether a parameter of this annotation takes a path (``Path``, ``Path | None``,
    ``list[Path]``)."""
    if isinstance(annotation, type) and issubclass(annotation, PurePath):
        return True
    return any(_is_path(a) for a in typing.get_args(annotation))


def _check_words(argv: list[str] | None) -> list[str]:
    """Refuse, before click parses them, what click would take without a word:

    * a path option or argument given as an empty string (``--out ""``, an unset shell
      variable): it reads as the current folder, so a run, a demo or an analysis was written
      there and a file's check said "cannot write .: it is a folder";
    * an option given twice with two values (``-o a --out b``, ``--progress --no-progress``):
      the last one was taken and the other dropped (repeatable options are lists: not these).

    Returns the words that are no option or option value (the arguments, as far as the
    options are known), for the count of extra arguments in click's error.
    """
    cmd, _, words = _leading_command(argv)
    params = getattr(cmd, "params", [])
    options = {
        o: p
        for p in params
        if p.param_type_name == "option"
        for o in (*p.opts, *getattr(p, "secondary_opts", ()))
    }
    positional = [p for p in params if p.param_type_name == "argument"]
    path_args = [p for p in positional if _is_path(p.type_descriptor.annotation)]
    given: dict[str, tuple[str, str | None]] = {}  # option's name: (as written, value)
    arguments: list[str] = []
    i = 0
    while i < len(words):
        word = words[i]
        name, eq, value = word.partition("=")
        option = options.get(name) if word.startswith("-") else None
        if word == "--":
            arguments += words[i + 1 :]
            break
        if option is not None:
            flag = getattr(option, "is_flag", False)
            if flag:
                value = name
            elif not eq:
                i += 1
                value = words[i] if i < len(words) else None
            if value == "" and not flag and _is_path(option.type_descriptor.annotation):
                raise GatetraceError(f"{name} is an empty path; give it a file or folder name")
            before = given.setdefault(option.name, (name, value))
            # (an option that ends the words without its value is click's error to give)
            if not getattr(option, "multiple", False) and before[1] != value and value is not None:
                if flag:
                    raise GatetraceError(f"{before[0]} and {name} are both given; give one")
                raise GatetraceError(
                    f"{before[0]} is given twice ({before[1]!r} and {value!r}); give it once"
                    if before[0] == name
                    else f"{before[0]} and {name} are one option, given twice ({before[1]!r} and "
                    f"{value!r}); give it once"
                )
        elif word == "" and path_args and len(path_args) == len(positional):
            what = path_args[0].name.upper()
            raise GatetraceError(f"{what} is an empty path; give it a file or folder name")
        elif option is None:
            arguments.append(word)
        i += 1
    return arguments


def _extra_arguments(argv: list[str] | None, ctx: object) -> int | None:
    """How many arguments past the command's own the user gave (None where unknown)."""
    params = getattr(getattr(ctx, "command", None), "params", [])
    takes = [p.nargs for p in params if p.param_type_name == "argument"]
    if any(n < 0 for n in takes):
        return None
    try:
        extra = len(_check_words(argv)) - sum(takes)
    except GatetraceError:
        return None
    return extra if extra > 0 else None


def _terminate(signum: int, frame: object) -> None:
    raise _Terminated


def _stop_again(previous: typing.Callable[[typing.Any], object]) -> typing.Callable:
    """An ``sys.unraisablehook`` that delivers again a Ctrl-C or SIGTERM that Python dropped:
    a stop whose exception is raised inside a finalizer (a ``__del__``, a weakref callback, as
    the garbage collector runs them in the middle of the report's figures) is printed as
    "Exception ignored" and the command went on to write its products and exit 0. The signal
    is raised again in the main thread a millisecond after the hook has returned, once the
    finalizer is done (raised from here, it was dropped again, inside the hook); should it land
    in a finalizer again, this hook sends it once more. Every other unraisable exception goes
    to ``previous``."""

    def hook(unraisable: typing.Any) -> None:
        kind = unraisable.exc_type
        if isinstance(kind, type) and issubclass(kind, (KeyboardInterrupt, _Terminated)):
            stop = signal.SIGINT if issubclass(kind, KeyboardInterrupt) else signal.SIGTERM
            in_hook = [True]

            def send() -> None:
                # (a timer of 1 ms could fire while the hook still waited for its thread to
                # start, on a loaded machine: the stop was raised inside the hook and dropped;
                # the flag is cleared by the hook's last statement, which checks no signal)
                while in_hook[0]:
                    time.sleep(0.001)
                time.sleep(0.001)
                _thread.interrupt_main(stop)

            threading.Thread(target=send, daemon=True).start()
            in_hook[0] = False
            return
        previous(unraisable)

    return hook


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``gatetrace`` script; returns the exit status.

    A usage error (an unknown option, a value of the wrong type, a missing argument), a
    :class:`GatetraceError` from any stage, an ``OSError`` of the file system (a folder that
    cannot be made or written, a file that cannot be read) and an ``EOFError`` that no stage
    turned into one (a file cut short) each become one line
    ``error: <sentence>`` on stderr and exit 2 (so do a path given as an empty string, which
    would read as the current folder, and an option given twice with two values, of which
    one would be dropped); Ctrl-C exits 130 (``interrupted``), SIGTERM 143
    (``terminated``), the line followed by how to resume where the command can be (``train``,
    ``wind build``, ``wind train-surrogate``, ``run``); a training run stops after its update
    on either (docs/training.md).
    """
    if (
        threading.current_thread() is not threading.main_thread()  # (handlers are set there)
        or signal.getsignal(signal.SIGTERM) is signal.SIG_IGN  # (as Python leaves SIGINT)
    ):
        return _main(argv)
    previous = signal.signal(signal.SIGTERM, _terminate)
    unraisable = sys.unraisablehook
    sys.unraisablehook = _stop_again(unraisable)
    try:
        return _main(argv)
    finally:
        sys.unraisablehook = unraisable
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def _stopped(word: str) -> str:
    """The one line of a command stopped by Ctrl-C or SIGTERM: ``word``, and where the command
    can be resumed, what it kept and how (its :func:`gatetrace._stop.resume_note`)."""
    note = take_note()
    return f"{word}: {note}" if note else word


def _check_numba_threads() -> None:
    """Refuse a ``NUMBA_NUM_THREADS`` that numba cannot take (docs/wind.md builds the shipped
    library with ``NUMBA_NUM_THREADS=2``): 0 or less was a ``ValueError`` traceback from the
    numba import of every command that solves or flies, and a word that is no number a
    warning, after which numba took all cores."""
    value = os.environ.get("NUMBA_NUM_THREADS")
    if value is None:
        return
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise GatetraceError(
            f"the environment variable NUMBA_NUM_THREADS must be a whole number >= 1 (numba's "
            f"thread count), got {value!r}; unset it to use every core"
        )


def _main(argv: list[str] | None) -> int:
    take_note()  # (one of an earlier command of this process, stopped: not this one's)
    try:
        _check_words(argv)
        _check_numba_threads()
        code = _command()(args=argv, prog_name="gatetrace", standalone_mode=False)
        if code == 130:  # typer's answer to a KeyboardInterrupt (no command returns a status)
            raise KeyboardInterrupt
        return code if isinstance(code, int) else 0
    except _CLICK_EXCEPTION as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":  # a group named alone: its help, as click
            typer.echo(exc.format_message())
            return int(exc.exit_code)
        ctx = getattr(exc, "ctx", None)
        where = ctx.command_path if ctx is not None else _command_path(argv)
        hint = f" (see {where} --help)"
        message = " ".join(exc.format_message().split())
        extra = "Got unexpected extra argument(s) ("
        if message.startswith(extra):  # (click's words: "1 value", not "value(s)", here too)
            n = _extra_arguments(argv, ctx)
            if n is not None:
                some = (
                    "an unexpected extra argument" if n == 1 else f"{n} unexpected extra arguments"
                )
                message = f"Got {some} (" + message[len(extra) :]
        typer.secho(f"error: {message}{hint}", err=True, fg=typer.colors.RED)
        return int(getattr(exc, "exit_code", 2)) or 2
    except GatetraceError as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        return 2
    except OSError as exc:  # a folder that cannot be made, a file that cannot be read, …
        where = f" {exc.filename}" if exc.filename else ""
        typer.secho(
            f"error: cannot use{where}: {exc.strerror or exc}", err=True, fg=typer.colors.RED
        )
        return 2
    except typer.Abort as exc:  # typer's answer to an EOFError (a file that ends too soon)
        why = " ".join(str(exc.__cause__ or exc.__context__ or "").split())
        typer.secho(
            f"error: a file ended before its data did ({why or 'end of file'})",
            err=True,
            fg=typer.colors.RED,
        )
        return 2
    except KeyboardInterrupt:
        typer.secho(_stopped("interrupted"), err=True)
        return 130
    except _Terminated:
        typer.secho(_stopped("terminated"), err=True)
        return 143
    except SystemExit as exc:  # typer's standalone mode ends every command this way
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
