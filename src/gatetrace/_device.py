"""One place that checks and resolves the torch device a command is asked to run on."""

from __future__ import annotations

from typing import TYPE_CHECKING

from gatetrace.errors import GatetraceError, counted

if TYPE_CHECKING:
    import torch

__all__ = ["check_device_name", "cpu_has_bfloat16", "resolve_device"]


def check_device_name(what: str, name: object) -> None:
    """Refuse a device name other than ``cpu``, ``cuda``, ``cuda:N`` or ``auto``."""
    if not isinstance(name, str) or not (
        name in ("cpu", "cuda", "auto") or (name.startswith("cuda:") and name[5:].isdigit())
    ):
        raise GatetraceError(
            f"{what} device must be 'cpu', 'cuda', 'cuda:N' or 'auto', got {name!r}"
        )


def resolve_device(what: str, name: str) -> torch.device:
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto`` (CUDA when there is one) as a torch device; a
    CUDA device this PyTorch build or machine does not have is refused."""
    import torch

    check_device_name(what, name)
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise GatetraceError(
                f"{what} device {name!r} is not available here (torch.cuda.is_available() is "
                "False; this PyTorch build or machine has no CUDA GPU); use 'cpu'"
            )
        index = int(name[5:]) if ":" in name else 0
        if index >= torch.cuda.device_count():
            raise GatetraceError(
                f"{what} device {name!r} is not available here (this machine has "
                f"{counted(torch.cuda.device_count(), 'CUDA device')})"
            )
    return torch.device(name)


def cpu_has_bfloat16() -> bool:
    """Whether this CPU has the bfloat16 matrix instructions oneDNN uses (AVX-512 BF16, AMX);
    without them it emulates bfloat16 products, several times slower than float32."""
    import torch

    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
