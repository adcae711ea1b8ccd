"""Checks of a results file's inner structure as its reader reads it (``analysis.json``,
``explain.json``): each raises :class:`BadEntry` naming the entry, which the reader turns into
one error naming the file."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

__all__ = ["BadEntry", "entries", "is_count", "is_int", "is_num", "is_stat", "short_repr", "table"]


class BadEntry(Exception):
    """An entry of a results file that is not as its writer writes it."""


def is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def is_int(v: Any) -> bool:
    """A whole number (a trajectory id: a trace file's ids are not checked to be ≥ 0)."""
    return isinstance(v, int) and not isinstance(v, bool)


def is_count(v: Any) -> bool:
    return is_int(v) and v >= 0


def is_stat(v: Any, nullable: bool = True) -> bool:
    """A statistic as JSON holds it: a number, ``{"undefined": reason}``, or (``nullable``)
    null."""
    if isinstance(v, dict):
        return set(v) == {"undefined"} and isinstance(v["undefined"], str)
    return (nullable and v is None) or is_num(v)


def table(d: Any, where: str) -> dict[str, Any]:
    if not isinstance(d, dict):
        raise BadEntry(f"{where} is a {type(d).__name__}, not an object")
    return d


def entries(d: Any, where: str, keys: Any, check: Any, what: str) -> dict[str, Any]:
    """``d`` as an object holding each of ``keys``, every one passing ``check``."""
    d = table(d, where)
    for k in keys:
        if k not in d:
            raise BadEntry(f"{where} lacks {k!r}")
        if not check(d[k]):
            raise BadEntry(f"{where}.{k} is {short_repr(d[k])}, not {what}")
    return d


def short_repr(v: Any) -> str:
    s = json.dumps(v) if not isinstance(v, np.ndarray) else repr(v)
    return s if len(s) <= 40 else s[:39] + "…"
