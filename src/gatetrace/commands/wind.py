"""``gatetrace wind ...``: command group (thin wrappers over :mod:`gatetrace.wind`)."""

from __future__ import annotations

import typer

app = typer.Typer(help="wind commands.", no_args_is_help=True)
