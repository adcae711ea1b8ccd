"""``gatetrace city ...``: command group (thin wrappers over :mod:`gatetrace.city`)."""

from __future__ import annotations

import typer

app = typer.Typer(help="city commands.", no_args_is_help=True)
