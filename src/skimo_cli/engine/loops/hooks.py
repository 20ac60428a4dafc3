"""Callbacks from the training loops to whoever drives them (torch-free: the CLI builds them
before anything heavy is imported, so argument errors stay fast)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass
class PretrainHooks:
    """Callbacks from the loop to whoever drives it (the CLI renders; tests record)."""

    on_step: Callable[[int, int, dict[str, float]], None] | None = None
    on_validation: Callable[[int, dict[str, float]], None] | None = None
    should_stop: Callable[[], bool] = field(default=lambda: False)


@dataclass
class TrainHooks:
    on_episode: Callable[[dict[str, Any]], None] | None = None
    on_update: Callable[[int, dict[str, float]], None] | None = None
    on_eval: Callable[[int, dict[str, float]], None] | None = None
    should_stop: Callable[[], bool] = field(default=lambda: False)
