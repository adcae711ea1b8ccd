"""The ``gatetrace`` command line. It wires the stages and holds no logic of its own.

Each command group lives in :mod:`gatetrace.commands` and imports its stage lazily, so
``gatetrace --help`` stays fast. A :class:`~gatetrace.errors.GatetraceError` raised anywhere
becomes one line on stderr and exit status 2, with no traceback.
"""

from __future__ import annotations

import sys

import typer

from gatetrace.commands import analysis as analysis_cmd
from gatetrace.commands import city as city_cmd
from gatetrace.commands import demo as demo_cmd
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
app.add_typer(city_cmd.app, name="city")
app.add_typer(wind_cmd.app, name="wind")
train_cmd.register(app)
analysis_cmd.register(app)
pipeline_cmd.register(app)
demo_cmd.register(app)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``gatetrace`` script; returns the exit status."""
    try:
        app(args=argv, standalone_mode=False)
    except GatetraceError as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        return 2
    except KeyboardInterrupt:
        typer.secho("interrupted", err=True)
        return 130
    except typer.Exit as exc:
        return int(exc.exit_code or 0)
    except typer.Abort:
        return 1
    except Exception as exc:  # click usage errors carry their own exit code
        import click

        if isinstance(exc, click.ClickException):
            exc.show()
            return exc.exit_code
        raise
    return 0


if __name__ == "__main__":
    sys.exit(main())
