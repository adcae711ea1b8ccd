"""Argument types of the benchmarks: a bad value is one argparse error (usage and the reason,
exit status 2) before any work, not a traceback from deep inside a measurement."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterable


def parser_of(doc: str) -> argparse.ArgumentParser:
    """The parser of a benchmark whose module docstring is ``doc``: its ``--help`` shows the
    whole docstring as written (what is timed, the baseline, the usage with the defaults),
    where the docstring's first line alone cut most of them off mid-sentence."""
    return argparse.ArgumentParser(
        description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )


def require_baseline(ap: argparse.ArgumentParser, module: str, package: str) -> None:
    """One argparse error (exit 2) before any work where the baseline's ``module`` cannot be
    imported (an ImportError traceback otherwise, some after minutes of the other side's
    measurement); ``package``: what to install."""
    import importlib

    try:
        importlib.import_module(module)
    except ImportError:
        ap.error(
            f"{package}, the baseline, is not installed (pip install {package}, or the "
            "package's test or bench extra)"
        )


def count(text: str) -> int:
    """A whole number ≥ 1 (rounds, repeats, steps, sizes)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def counts(text: str) -> list[int]:
    """Comma-separated whole numbers ≥ 1."""
    return [count(part) for part in text.split(",")]


def threads(text: str) -> int:
    """A thread count in [1, 1024] (as the trainer's ``--threads``)."""
    value = count(text)
    if value > 1024:
        raise argparse.ArgumentTypeError(f"must be at most 1024, got {value}")
    return value


def numba_threads(text: str) -> int:
    """A thread count numba can run: 1 to its pool's size (``NUMBA_NUM_THREADS``)."""
    import numba

    value, most = count(text), numba.config.NUMBA_NUM_THREADS
    if value > most:
        raise argparse.ArgumentTypeError(f"numba has {most} threads here, got {value}")
    return value


def seconds(text: str) -> float:
    """A duration > 0 in seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text}")
    return value


def names(valid: Iterable[str]) -> Callable[[str], list[str]]:
    """Comma-separated names, each one of ``valid`` (each kept once, in order)."""
    allowed = tuple(valid)

    def parse(text: str) -> list[str]:
        items = list(dict.fromkeys(text.split(",")))
        bad = [item for item in items if item not in allowed]
        if bad:
            raise argparse.ArgumentTypeError(
                f"unknown {', '.join(map(repr, bad))} (one of {', '.join(allowed)})"
            )
        return items

    return parse


def name(valid: Iterable[str]) -> Callable[[str], str]:
    """One name of ``valid``."""
    many = names(valid)

    def parse(text: str) -> str:
        if "," in text:
            raise argparse.ArgumentTypeError(f"one name only, got {text!r}")
        return many(text)[0]

    return parse
