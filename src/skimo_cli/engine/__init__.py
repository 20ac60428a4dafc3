"""The torch engine: networks, distributions, losses and learners (docs: algorithm.md).

Importing this package imports torch; the CLI reaches it only through lazy imports.
"""

from skimo_cli.engine.distributions import TanhNormal, gaussian_head, mc_kl
from skimo_cli.engine.learner import PretrainLearner
from skimo_cli.engine.losses import PretrainLosses, pretrain_loss
from skimo_cli.engine.world_model import SkiMoModel, build_model

__all__ = [
    "PretrainLearner",
    "PretrainLosses",
    "SkiMoModel",
    "TanhNormal",
    "build_model",
    "gaussian_head",
    "mc_kl",
    "pretrain_loss",
]
