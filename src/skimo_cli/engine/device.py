"""The one place where the compute device (and the hand-written fused paths) are resolved."""

from __future__ import annotations

import os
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


def restore_generator(gen: torch.Generator, state: torch.Tensor, what: str) -> None:
    """``gen.set_state(state)`` for a checkpoint's generator; a CheckpointError naming the
    device when the state is another device's (a CPU and a CUDA generator keep different
    states, so a run continues its random streams exactly only on the kind of device it ran on).
    """
    import torch

    from skimo_cli.errors import CheckpointError

    state = state.to(dtype=torch.uint8, device="cpu")
    try:
        gen.set_state(state)
    except RuntimeError:
        other = "cpu" if gen.device.type != "cpu" else "cuda"
        raise CheckpointError(
            f"{what}: its random generator state is from a {other} run, not {gen.device.type}; "
            f"resume it with --device {other} (random streams continue only on the same kind of "
            "device)"
        ) from None


def fused_enabled() -> bool:
    """Whether the hand-written fused re-writes run where they apply: the planner's fused
    evaluator (planner.py) and the modules' fused autograd functions (nets.py: the chunked MLP,
    the Critic's input block and its bias + ELU layers). On unless ``SKIMO_FUSED=0``, which runs
    the same algebra in plain PyTorch ops and autograd instead (``MLP._plain``,
    ``Critic._plain``, the planner's plain evaluator), for the end-to-end A/B of issue 28:
    ``benchmarks/native_ab.py --switch fused``."""
    return os.environ.get("SKIMO_FUSED", "1") != "0"
