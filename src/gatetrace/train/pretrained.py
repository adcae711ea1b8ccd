"""Small pretrained policies shipped with the package (``cpu`` preset, one per gate variant).

They are ``gatetrace.model`` files made by ``gatetrace train`` (the remaking commands are in
docs/training.md); the pipeline's quick budget starts from them.
"""

from __future__ import annotations

from pathlib import Path

from gatetrace.errors import GatetraceError
from gatetrace.policy.config import GATE_VARIANTS, PolicyConfig
from gatetrace.policy.network import GroupGatedPolicy
from gatetrace.train.checkpoint import load_policy

__all__ = ["PRETRAINED_DIR", "load_pretrained", "pretrained_path"]

PRETRAINED_DIR = Path(__file__).resolve().parent.parent / "data" / "pretrained"


def pretrained_path(variant: str, preset: str = "cpu") -> Path:
    """Path of the shipped model: ``PRETRAINED_DIR/<preset>_<variant>.safetensors``."""
    if variant not in GATE_VARIANTS:
        raise GatetraceError(f"variant must be one of {', '.join(GATE_VARIANTS)}, got {variant!r}")
    path = PRETRAINED_DIR / f"{preset}_{variant}.safetensors"
    if not path.is_file():
        raise GatetraceError(
            f"no pretrained {preset} model for the {variant} variant ({path.name})"
        )
    return path


def load_pretrained(variant: str, preset: str = "cpu") -> tuple[GroupGatedPolicy, PolicyConfig]:
    """The shipped policy of ``variant`` and its config (see :func:`load_policy`)."""
    return load_policy(pretrained_path(variant, preset))
