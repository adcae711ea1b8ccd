"""Building the training env from the run config, and reading success from its infos.

The run config's ``env`` section is ``{"preset": name, "overrides": {field: value}, "resolved":
EnvConfig.to_dict()}``. The env is built from ``resolved``, the settings the run started with,
as rollouts and evaluations build it, so that a later change of a preset does not change the env
of a resumed run; a section without it (written before it was stored) is built from the preset
and its overrides.

A run on a GeoJSON site also stores the site's digest (``city_digest``), and every env built from
the section loads the file again and checks it: a site file edited since the training, or a
relative path that names another file when the command runs in another folder, is refused
instead of flying a city the policy was not trained on.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["check_site", "env_config", "env_section", "make_vector_env", "urban_success"]


def _site_digest(config: Any) -> str | None:
    """The digest of the GeoJSON site ``config.city`` names (None for a built-in city)."""
    if config.city in ("manhattan", "small"):
        return None
    from gatetrace.env.core import load_city

    return load_city(config).digest()


def env_section(preset: str = "default", **overrides: Any) -> dict[str, Any]:
    """The JSON-ready ``env`` section of a run config (validated by building the EnvConfig),
    with the digest of a GeoJSON site."""
    from gatetrace.env import env_preset

    config = env_preset(preset, **overrides)
    section = {"preset": preset, "overrides": dict(overrides), "resolved": config.to_dict()}
    digest = _site_digest(config)
    if digest is not None:
        section["city_digest"] = digest
    return section


def check_site(section: dict[str, Any], config: Any) -> None:
    """Refuse a GeoJSON site that is not the one the section's run was trained on."""
    want = section.get("city_digest")
    if want is None:  # a built-in city, or a run recorded before sites were checked
        return
    from pathlib import Path

    from gatetrace.errors import GatetraceError

    site = Path(config.city)
    if not site.exists():  # (it was the loader's "GeoJSON file 'site.geojson' does not exist")
        raise GatetraceError(
            f"the city file {config.city!r} that the run was trained on does not exist here: "
            + (
                f"the relative path is read from the folder the command runs in ({Path.cwd()}); "
                "run it where the training ran"
                if not site.is_absolute()
                else "it was moved or removed since the training; put it back there"
            )
        )
    got = _site_digest(config)
    if got != want:
        raise GatetraceError(
            f"the city file {config.city!r} is not the site the run was trained on (city digest "
            f"{got}, trained on {want}): it was changed since, or the relative path, read from "
            "the folder the command runs in, names another file; run it where the training ran"
        )


def env_config(section: dict[str, Any]):
    """The ``EnvConfig`` that a run config's ``env`` section describes (see the module note),
    its site checked."""
    from gatetrace.env import EnvConfig, env_preset

    if section.get("resolved"):
        config = EnvConfig.from_dict(section["resolved"])
    else:
        config = env_preset(section.get("preset", "default"), **section.get("overrides", {}))
    check_site(section, config)
    return config


def make_vector_env(section: dict[str, Any], num_envs: int):
    """``UrbanDroneVectorEnv`` of ``num_envs`` drones with SameStep autoreset (seeded by reset)."""
    from gatetrace.env import UrbanDroneVectorEnv

    return UrbanDroneVectorEnv(num_envs, config=env_config(section), autoreset_mode="SameStep")


def urban_success(
    infos: dict[str, Any], terminated: np.ndarray, truncated: np.ndarray
) -> np.ndarray:
    """Success of the urban-drone episodes that ended: ``outcome == OUTCOME_SUCCESS``."""
    from gatetrace.env import OUTCOME_SUCCESS

    return np.asarray(infos["outcome"]) == OUTCOME_SUCCESS
