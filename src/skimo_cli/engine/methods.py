"""Which downstream learner and agent a preset's method uses (``rl.algorithm``).

'skimo' (SkiMo, its ablations, SPiRL, TD-MPC, SPiRL+TD-MPC): :class:`RLLearner` and
:class:`SkiMoAgent`; 'dreamer' (Dreamer, SPiRL+Dreamer): :class:`DreamerLearner` and
:class:`DreamerAgent`. Both learners take the same pre-training payload (or the scratch one of a
flat method), expose ``update_tensors``, ``state_dict``/``load_state_dict``, ``model`` (the
SkiMoModel whose low-level policy decodes skills), ``frozen`` (the frozen prior) and ``window``
(skill transitions per replay window); both agents ``choose_skill`` and ``act``.
"""

from __future__ import annotations

from typing import Any

import torch


def build_learner(payload: dict[str, Any], preset: Any, device: torch.device | str) -> Any:
    if preset.rl.algorithm == "dreamer":
        from skimo_cli.engine.dreamer import DreamerLearner

        return DreamerLearner.from_pretrained(payload, preset, device)
    from skimo_cli.engine.rl_learner import RLLearner

    return RLLearner.from_pretrained(payload, preset, device)


def build_agent(learner: Any, preset: Any, device: torch.device) -> Any:
    if preset.rl.algorithm == "dreamer":
        from skimo_cli.engine.dreamer import DreamerAgent

        return DreamerAgent(learner, preset, device)
    from skimo_cli.engine.agent import SkiMoAgent

    return SkiMoAgent(learner.model, learner.policy, preset, device, frozen_prior=learner.frozen)
