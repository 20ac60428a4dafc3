"""The one place where the compute device is resolved."""

from __future__ import annotations

from typing import TYPE_CHECKING

from skimo_cli.errors import UsageError

if TYPE_CHECKING:
    import torch

DEVICES = ("auto", "cpu", "cuda")


def check_device_name(name: str) -> None:
    """A bad ``--device`` is refused before torch loads (argument errors stay fast)."""
    if name not in DEVICES and not name.startswith("cuda:"):
        raise UsageError(f"--device '{name}' is not one of: {', '.join(DEVICES)} (or cuda:N)")


def resolve_device(name: str = "auto") -> torch.device:
    """``auto`` -> CUDA when available, else CPU; ``cuda`` without a GPU is a usage error."""
    check_device_name(name)
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"--device {name}: no CUDA device is available (use --device cpu)")
    return torch.device(name)
