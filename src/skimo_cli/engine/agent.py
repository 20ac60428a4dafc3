"""The acting side of downstream RL (Algorithm 3 lines 8-11; algorithm.md §4.6, §5).

:class:`SkiMoAgent` picks a skill every H env steps and decodes it into primitive actions with
the frozen low-level policy:

* during warm-up (env step < ``rl.warmup_steps``) the skill is a sample of the task policy,
  which still equals the pre-trained skill prior (§5: warm-up skills come from the prior);
* after warm-up, with ``rl.use_cem``, CEM plans in skill space through the skill dynamics model
  (Algorithm 2, :func:`skimo_cli.engine.planner.cem_plan`), warm-started from the previous plan
  when the preset says so;
* without CEM ("SkiMo w/o CEM", and "SkiMo + SAC", whose schema requires ``use_cem: false``),
  a sample of the task policy in training, its mode in evaluation. SkiMo + SAC's critic reads
  observations, not latents, so no planner is built for it (``planner_model`` is None).

The low-level action is always the mode tanh(mu) of pi^L(a | E^L(s), z) (§1.2). For the flat
methods (``model.low_level: primitive``, TD-MPC) z is the action itself (H = 1), and with
``rl.warmup_policy: uniform`` the warm-up actions are uniform in [-1, 1] (the official TD-MPC).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from skimo_cli.engine.planner import PlannerModel, cem_plan, planning_schedule
from skimo_cli.engine.world_model import SkiMoModel

if TYPE_CHECKING:
    from skimo_cli.engine.rl_losses import FrozenPrior


class SkiMoAgent:
    def __init__(
        self,
        model: SkiMoModel,
        policy: torch.nn.Module,
        preset: Any,
        device: torch.device,
        *,
        frozen_prior: FrozenPrior | None = None,
    ) -> None:
        self.model, self.policy, self.preset, self.device = model, policy, preset, device
        self.frozen_prior = frozen_prior  # p_frozen (rl.warmup_policy: prior)
        if preset.rl.warmup_policy == "prior" and frozen_prior is None:
            raise ValueError("rl.warmup_policy 'prior' needs the frozen prior (frozen_prior=)")
        self.rl, self.cem = preset.rl, preset.cem
        self.primitive = preset.model.low_level == "primitive"
        self.planner_model: PlannerModel | None = (
            None if model.critic_on_observation else PlannerModel.from_model(model, policy)
        )

    def _obs(self, obs: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)

    @torch.no_grad()
    def choose_skill(
        self,
        obs: np.ndarray,
        *,
        env_step: int,
        schedule_step: int,
        prev_mean: torch.Tensor | None,
        explore: bool,
        generator: torch.Generator,
    ) -> tuple[torch.Tensor, torch.Tensor | None, dict[str, Any]]:
        """Skill z [Z] for state ``obs`` [obs_dim], the plan mean for the next call, plan stats."""
        warming_up = explore and env_step < self.rl.warmup_steps
        if warming_up and self.rl.warmup_policy == "uniform":  # the official TD-MPC rollout
            z_dim = self.model.skill_dim
            u = torch.rand(z_dim, generator=generator, device=generator.device)
            return (2.0 * u - 1.0).to(self.device), None, {}
        if warming_up and self.rl.warmup_policy == "prior":  # SPiRL+TD-MPC: the frozen prior
            assert self.frozen_prior is not None
            s = self.model.preprocess(self._obs(obs)[None])
            dist = self.frozen_prior(self.frozen_prior.encode(s))
            return dist.rsample(generator)[0], None, {}
        h = self.model.encode(self._obs(obs)[None])  # [1, d_h]
        if warming_up or not self.rl.use_cem or self.planner_model is None:
            dist = self.policy(h)
            z = dist.rsample(generator)[0] if explore else dist.mode[0]
            return z, None, {}
        schedule = planning_schedule(self.cem, self.rl, schedule_step)
        z, mean, stats = cem_plan(
            self.planner_model,
            h[0],
            prev_mean,
            schedule,
            self.cem,
            self.rl.gamma,
            generator,
            explore=explore,
        )
        return z, mean, {**stats, "horizon": schedule.horizon}

    @torch.no_grad()
    def act(self, obs: np.ndarray, z: torch.Tensor, step: int = 0) -> np.ndarray:
        """Primitive action at step ``step`` of skill z, float32 [action_dim]: tanh(mu_piL(E^L(s),
        z)), or the open-loop decoder's step (``model.skill_decoder: open_loop``); for a flat
        method (``model.low_level: primitive``) z itself, clipped to [-1, 1]."""
        if self.primitive:
            return z.clamp(-1.0, 1.0).cpu().numpy().astype(np.float32)
        return self.model.skill_action(self._obs(obs)[None], z[None], step)[0].cpu().numpy()

    @torch.no_grad()
    def imagine(self, obs: np.ndarray, skills: torch.Tensor) -> np.ndarray:
        """Decoded open-loop states for a skill sequence ``skills`` [n, Z] from ``obs``:
        [n + 1, obs_dim] in raw (un-normalised) units (the planner's view, for logs)."""
        h = self.model.encode(self._obs(obs)[None])[0]
        latents = [h]
        for z in skills:
            h = self.model.world.next(h, z)
            latents.append(h)
        mean, _ = self.model.decode(torch.stack(latents))
        norm = self.model.normalizer
        out = (mean - norm.shift) / norm.scale if norm.enabled else mean
        return out.cpu().numpy()
