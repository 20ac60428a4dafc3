"""The torch engine: networks, distributions, losses and learners (docs: algorithm.md).

The names below are loaded on first use, so that importing a torch-free module of the package
(``engine.loops.hooks``, ``engine.device``) does not load torch; the CLI reaches the rest only
through lazy imports.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "TanhNormal": "distributions",
    "gaussian_head": "distributions",
    "mc_kl": "distributions",
    "PretrainLearner": "learner",
    "PretrainLosses": "losses",
    "pretrain_loss": "losses",
    "SkiMoModel": "world_model",
    "build_model": "world_model",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"skimo_cli.engine.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'skimo_cli.engine' has no attribute {name!r}")
