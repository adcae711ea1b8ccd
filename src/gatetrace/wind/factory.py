"""Build the wind model that an environment config names (``EnvConfig.wind``).

The environment calls :func:`make_wind_model` once per (vector) env with its city, its number
of drones, the schedule settings, its episode horizon and the model-specific options
(``EnvConfig.wind_options``, a mapping). Each model kind reads only its own options and rejects
unknown ones with a :class:`GatetraceError`.

Kinds: ``uniform`` (:mod:`gatetrace.wind.uniform`), ``field`` (the solver's field library,
:mod:`gatetrace.wind.field`) and ``surrogate`` (the same runtime on a learned surrogate's fields,
:mod:`gatetrace.wind.surrogate`), all on :class:`~gatetrace.wind.schedule.GlobalWindSchedule`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from gatetrace.errors import GatetraceError, noun
from gatetrace.wind.base import WindModel
from gatetrace.wind.schedule import WindScheduleConfig

__all__ = ["WIND_KINDS", "make_wind_model"]

WIND_KINDS = ("uniform", "field", "surrogate")

_UNIFORM_OPTIONS = ("zones", "zone_gain", "approach_margin_m")


def make_wind_model(
    kind: str,
    *,
    city: Any,
    num_envs: int,
    schedule: WindScheduleConfig,
    horizon_s: float,
    options: Mapping[str, Any] | None = None,
) -> WindModel:
    """A wind model of ``kind`` for ``num_envs`` drones in ``city``.

    Args:
        kind: one of :data:`WIND_KINDS`.
        city: the :class:`gatetrace.city.City` the drones fly in (field models need it).
        num_envs: N drones.
        schedule: global-wind schedule settings shared by every kind.
        horizon_s: longest episode in seconds.
        options: model-specific keyword options.
    """
    opts = dict(options or {})
    if kind == "uniform":
        unknown = sorted(set(opts) - set(_UNIFORM_OPTIONS))
        if unknown:
            raise GatetraceError(
                f"unknown uniform wind {noun(len(unknown), 'option')} {unknown}; allowed: "
                f"{', '.join(_UNIFORM_OPTIONS)}"
            )
        from gatetrace.wind.uniform import UniformWind

        return UniformWind(num_envs, schedule, horizon_s, **opts)
    if kind == "surrogate":
        _check_surrogate_options(opts)
    if kind in ("field", "surrogate"):
        from gatetrace.wind.field import make_field_wind

        return make_field_wind(
            kind, city=city, num_envs=num_envs, schedule=schedule, horizon_s=horizon_s, options=opts
        )
    raise GatetraceError(f"wind model must be one of {', '.join(WIND_KINDS)}, got {kind!r}")


#: Field-wind options that name nothing a surrogate uses (its fields come from its model).
_FIELD_ONLY_OPTIONS = ("library", "build_if_missing")


def _check_surrogate_options(opts: Mapping[str, Any]) -> None:
    """Refuse the field wind's library options with a surrogate (they were ignored without a
    word), and a ``resolution`` other than the lattice spacing the model was trained on."""
    from gatetrace.wind.field import check_field_options

    check_field_options("surrogate", opts)  # the names and kinds of the values first
    given = [name for name in _FIELD_ONLY_OPTIONS if name in opts]
    if given:
        raise GatetraceError(
            f"surrogate wind {noun(len(given), 'option')} {given} "
            f"{noun(len(given), 'is', 'are')} the field wind's: a surrogate's fields come "
            "from its model (option model); leave them out"
        )
    res, model = opts.get("resolution"), opts.get("model")
    if res is None or model is None:
        return
    from gatetrace.wind.surrogate import load_model

    solved = load_model(model)["meta"].get("solver", {}).get("resolution")
    if solved != float(res):
        raise GatetraceError(
            f"wind surrogate {model} was trained on a library solved at a resolution of "
            f"{solved} m, not the {res} m of the option resolution; leave it out or train a "
            "surrogate on that library"
        )
