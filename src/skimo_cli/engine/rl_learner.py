"""RLLearner: the downstream-RL optimisers, alpha tuning and target schedule (algorithm.md §3).

Initialisation from a pre-training checkpoint (:meth:`RLLearner.from_pretrained`, §3.1):

* the whole pretrained SkiMoModel is loaded, **E^- from the pretrained target** (not a copy of
  E_psi);
* pi_phi (``learner.policy``) starts as a copy of the pretrained prior p_theta;
* p_frozen = frozen copies of the pretrained E_psi and p_theta (:class:`FrozenPrior`), never
  optimised, always evaluated under no-grad;
* frozen in RL (requires_grad off, in no optimiser): E^L, pi^L, q, the pretrained p_theta and
  the decoder O (no loss of Eq. 6/7 reads O). With ``model.low_level_encoder: shared`` E^L *is*
  E_psi and trains with the model.
* ``rl.refit_obs_decoder`` (logs only): O gets its own optimiser and one step per update on the
  reconstruction NLL of O(sg(h_t)) for the batch's states, so the imagined states the logs
  decode follow the fine-tuned E_psi. Nothing the agent learns or acts with reads O, and sg(h)
  keeps its gradient out of E_psi: every other parameter and metric is the same with it off.

Optimisers (Adam, eps ``pretrain.adam_eps``, no weight decay, the grad norm of each
optimiser's own parameters clipped to ``pretrain.grad_clip``, each zeroing only its own
parameters right before its backward; the helpers of ``learner.py``):

==========  ==========================================  =========================
optimiser   parameters                                  loss
==========  ==========================================  =========================
``model``   E_psi, D, R, Q (R, Q only if freeze_model)  Eq. 6 (``model_loss``)
``actor``   pi_phi                                      Eq. 7 (``actor_loss``)
``alpha``   log alpha (only if alpha_lr > 0)            §3.4 (``alpha_loss``)
``decoder`` O (only with refit_obs_decoder)             -log O(s | sg(h)), logs only
==========  ==========================================  =========================

``update(batch, generator)``: encode the batch once; model step; actor step on the *pre-step*
encodings sg(h_t) with the *updated* D and Q; alpha step on the actor's mean KL; every
``rl.target_update_freq`` updates E^-, D^-, R^-, Q^- <- (1 - tau) old + tau online.
With ``freeze_model`` E_psi and D have requires_grad off (the appendix A.3 ablation).

**SkiMo + SAC** (``rl.sac``, algorithm.md §10): the twin Q (and Q^-) is replaced by a fresh
observation critic on [preprocess(s); z] (``build_observation_critic``; the pretrained Q was
never trained, §2.4, so its weights are not loaded), D and R are frozen (unused), the
``model`` optimiser holds Q only and the ``actor`` optimiser holds pi_phi *and* E_psi
(``freeze_model`` keeps E_psi out of it). Skills, prior, E_psi and pi's initialisation come
from the pre-training as for SkiMo.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import torch
from torch import Tensor, nn

from skimo_cli.engine.learner import _adam, retain_freed_cpu_memory
from skimo_cli.engine.rl_losses import (
    FrozenPrior,
    RLNets,
    actor_loss,
    alpha_loss,
    encode_batch,
    model_loss,
)
from skimo_cli.engine.skills import SkillPrior
from skimo_cli.engine.world_model import (
    SkiMoModel,
    StateEncoder,
    build_model,
    build_observation_critic,
)
from skimo_cli.errors import CheckpointError
from skimo_cli.presets.schema import Preset

# Preset fields that fix the shapes (or the meaning) of the pretrained networks: a checkpoint
# must agree with the RL preset on each of them.
ARCHITECTURE_FIELDS = (
    "env.obs_dim",
    "env.action_dim",
    "env.state_normalization",
    "model.skill_dim",
    "model.skill_horizon",
    "model.dynamics",
    "model.hidden_dim",
    "model.state_embed_dim",
    "model.num_layers",
    "model.state_encoder_layers",
    "model.obs_decoder_layers",
    "model.activation",
    "model.skill_encoder",
    "model.skill_encoder_hidden_dim",
    "model.skill_decoder",
    "model.low_level_encoder",
    "model.mean_bound",
    "model.log_std_min",
    "model.log_std_max",
)
_MISSING = object()
# Architecture fields added after checkpoints were first written: a checkpoint without one was
# made with this value.
ADDED_FIELD_DEFAULTS = {"model.dynamics": "skill", "model.skill_decoder": "closed_loop"}


def _lookup(d: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        if not isinstance(d, dict) or part not in d:
            return _MISSING
        d = d[part]
    return d


def check_checkpoint_preset(ckpt_preset: Any, preset: Preset, source: str = "checkpoint") -> None:
    """Raise CheckpointError naming every architecture field where they disagree."""
    if not isinstance(ckpt_preset, dict):
        raise CheckpointError(f"{source}: has no preset (not a skimo pre-training checkpoint?)")
    ours = preset.model_dump(mode="json")
    problems = []
    for field in ARCHITECTURE_FIELDS:
        theirs, mine = _lookup(ckpt_preset, field), _lookup(ours, field)
        if theirs is _MISSING and field in ADDED_FIELD_DEFAULTS:
            theirs = ADDED_FIELD_DEFAULTS[field]
        if theirs is _MISSING:
            problems.append(f"{field}: missing in the checkpoint's preset")
        elif theirs != mine:
            problems.append(f"{field}: checkpoint {theirs!r} != preset {mine!r}")
    if problems:
        raise CheckpointError(
            f"{source}: the pre-training checkpoint does not match the preset ("
            + "; ".join(problems)
            + ")"
        )


def _load_model_state(
    model: nn.Module, state: Any, source: str, skip_prefixes: tuple[str, ...] = ()
) -> None:
    """Strict load with a CheckpointError naming the first mismatching tensors.

    Keys starting with one of ``skip_prefixes`` are neither required nor loaded.
    """
    if not isinstance(state, dict):
        raise CheckpointError(f"{source}: no model state in the checkpoint")
    if skip_prefixes:
        state = {k: v for k, v in state.items() if not k.startswith(skip_prefixes)}
    expected = {k: v for k, v in model.state_dict().items() if not k.startswith(skip_prefixes)}
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [
        f"{k}: checkpoint {tuple(state[k].shape)} != model {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and tuple(getattr(state[k], "shape", ())) != tuple(v.shape)
    ]
    problems = []
    if missing:
        problems.append(f"missing {', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''}")
    if unexpected:
        problems.append(
            f"unexpected {', '.join(unexpected[:4])}{' ...' if len(unexpected) > 4 else ''}"
        )
    problems += shapes[:4]
    if problems:
        raise CheckpointError(
            f"{source}: model weights do not match the preset's networks ("
            + "; ".join(problems)
            + ")"
        )
    model.load_state_dict(state, strict=not skip_prefixes)


# Generator offset of the freshly initialised networks of rl.world_model_init / rl.policy_init
# "scratch" (build_model(preset, seed=preset.seed + this)): the run's seed picks them.
SCRATCH_SEED_OFFSET = 104_729


def scratch_payload(preset: Preset) -> dict[str, Any]:
    """A stand-in for a pre-training checkpoint when there is none to load (the flat methods,
    ``model.low_level: primitive``): the preset's own freshly built networks. Everything RL
    trains is re-initialised from it anyway (rl.world_model_init / policy_init: scratch)."""
    return {
        "kind": "pretrain",
        "path": "",
        "preset": preset.model_dump(mode="json"),
        "state": {"model": build_model(preset).state_dict()},
    }


# SkiMo + SAC replaces Q and Q^- (different input): their pretrained weights are not loaded.
SAC_SKIPPED_PREFIXES = ("world.critic.", "target.critic.")


class RLLearner:
    """Gradient updates of Eqs. 6-7 and alpha for ``model`` (moved to ``device``).

    ``frozen_prior``: a :class:`FrozenPrior` or an ``(encoder, prior)`` pair of *copies* of the
    pretrained E_psi and p_theta (they are frozen here). ``policy`` (pi_phi) is a fresh copy of
    ``model.prior``. See the module docstring for what trains.
    """

    def __init__(
        self,
        model: SkiMoModel,
        frozen_prior: FrozenPrior | tuple[StateEncoder, SkillPrior],
        preset: Preset,
        device: torch.device | str = "cpu",
        *,
        policy: SkillPrior | None = None,
    ) -> None:
        self.device = torch.device(device)
        if self.device.type == "cpu":
            retain_freed_cpu_memory()
        self.preset, self.cfg = preset, preset.rl
        cfg, pcfg = preset.rl, preset.pretrain
        if not isinstance(frozen_prior, FrozenPrior):
            frozen_prior = FrozenPrior(*frozen_prior)
        owned = {id(p) for p in model.parameters()}
        if any(id(p) in owned for p in frozen_prior.parameters()):
            raise ValueError("frozen_prior must be a copy, not the model's own encoder/prior")
        self.model = model.to(self.device)
        self.frozen = frozen_prior.to(self.device)
        self.frozen.requires_grad_(False)
        # pi <- p (§3.1), or the given fresh policy (rl.policy_init: scratch)
        self.policy: SkillPrior = copy.deepcopy(model.prior if policy is None else policy)
        self.policy.to(self.device).requires_grad_(True)
        if cfg.policy_std is not None:  # TD-MPC's actor: TanhNormal(mean, fixed std)
            self.policy.head = dataclasses.replace(self.policy.head, fixed_std=cfg.policy_std)

        # Frozen in RL (§3.1): E^L (unless it is E_psi), pi^L, q, p_theta, O; the target.
        for module in (model.ll_policy, model.skill_encoder, model.prior, model.decoder):
            module.requires_grad_(False)
        if model.open_loop is not None:
            model.open_loop.requires_grad_(False)
        if not model.shared_ll_encoder:
            model.ll_encoder.requires_grad_(False)
        model.target.requires_grad_(False)
        world = model.world
        if cfg.sac and not model.critic_on_observation:  # SkiMo + SAC: Q on [s; z] (§10)
            model.install_observation_critic(build_observation_critic(preset).to(self.device))
        world.requires_grad_(True)
        if cfg.freeze_model:
            world.encoder.requires_grad_(False)
            world.dynamics.requires_grad_(False)

        self.param_sets: dict[str, list[nn.Parameter]]
        if cfg.sac:  # §10: D and R unused; model optimiser = Q; actor optimiser = pi + E_psi
            world.dynamics.requires_grad_(False)
            world.reward.requires_grad_(False)
            self.param_sets = {
                "model": list(world.critic.parameters()),
                "actor": list(self.policy.parameters())
                + [p for p in world.encoder.parameters() if p.requires_grad],
            }
        else:
            self.param_sets = {
                "model": [p for p in world.parameters() if p.requires_grad],
                "actor": list(self.policy.parameters()),
            }
        lrs = {"model": cfg.model_lr, "actor": cfg.actor_lr}
        if cfg.refit_obs_decoder:  # logs only (module docstring): O's own optimiser
            model.decoder.requires_grad_(True)
            self.param_sets["decoder"] = list(model.decoder.parameters())
            lrs["decoder"] = cfg.model_lr
        self.log_alpha: nn.Parameter | None = None
        if cfg.alpha_lr > 0 and cfg.target_divergence is not None:
            if cfg.alpha <= 0:
                raise ValueError(f"rl.alpha must be > 0 to tune log alpha (got {cfg.alpha})")
            self.log_alpha = nn.Parameter(
                torch.tensor(math.log(cfg.alpha), dtype=torch.float32, device=self.device)
            )
            self.param_sets["alpha"] = [self.log_alpha]
            lrs["alpha"] = cfg.alpha_lr
        self.optimizers = {
            name: _adam(ps, lrs[name], pcfg.adam_eps, self.device)
            for name, ps in self.param_sets.items()
        }
        self.grad_clip = pcfg.grad_clip if cfg.grad_clip is None else cfg.grad_clip
        self.window = cfg.planning_horizon  # skill transitions per replay window
        self.nets = RLNets(self.model, self.policy, self.frozen)
        self.num_updates = 0

    # -- construction from a pre-training checkpoint ------------------------------------------
    @classmethod
    def from_pretrained(
        cls, checkpoint: dict[str, Any], preset: Preset, device: torch.device | str = "cpu"
    ) -> RLLearner:
        """Build from a ``load_checkpoint(path, kind="pretrain")`` payload (§3.1).

        Raises CheckpointError naming the mismatching preset field (or tensor) when the
        checkpoint's networks do not fit ``preset``.
        """
        source = str(checkpoint.get("path", "checkpoint"))
        kind = checkpoint.get("kind", "pretrain")
        if kind != "pretrain":
            raise CheckpointError(
                f"{source}: a '{kind}' checkpoint, but a 'pretrain' one is needed"
            )
        check_checkpoint_preset(checkpoint.get("preset"), preset, source)
        state = checkpoint.get("state")
        model = build_model(preset)
        skip = SAC_SKIPPED_PREFIXES if preset.rl.sac else ()
        _load_model_state(
            model, state.get("model") if isinstance(state, dict) else None, source, skip
        )
        # p_frozen: the *pre-trained* E_psi and p_theta, copied before any re-initialisation
        frozen = FrozenPrior(copy.deepcopy(model.world.encoder), copy.deepcopy(model.prior))
        cfg = preset.rl
        fresh = None
        if cfg.world_model_init == "scratch" or cfg.policy_init == "scratch":
            fresh = build_model(preset, seed=preset.seed + SCRATCH_SEED_OFFSET)
        if cfg.world_model_init == "scratch":  # SPiRL+TD-MPC, TD-MPC (§10): E, D, R, Q anew
            assert fresh is not None
            model.world.load_state_dict(fresh.world.state_dict())
            model.target.load_state_dict(fresh.world.state_dict())  # psi^- <- psi
        policy = fresh.prior if (fresh is not None and cfg.policy_init == "scratch") else None
        return cls(model, frozen, preset, device, policy=policy)

    @classmethod
    def from_scratch(cls, preset: Preset, device: torch.device | str = "cpu") -> RLLearner:
        """A learner with nothing pre-trained (the flat methods, ``model.low_level:
        primitive``): :func:`scratch_payload` through :meth:`from_pretrained`."""
        return cls.from_pretrained(scratch_payload(preset), preset, device)

    # -- alpha ---------------------------------------------------------------------------------
    @property
    def alpha(self) -> float:
        """The current prior-divergence coefficient (tuned or fixed ``rl.alpha``)."""
        return (
            float(self.log_alpha.detach().exp()) if self.log_alpha is not None else self.cfg.alpha
        )

    def _alpha_tensor(self) -> Tensor | float:
        return self.log_alpha.detach().exp() if self.log_alpha is not None else self.cfg.alpha

    # -- one update ----------------------------------------------------------------------------
    def _step(self, name: str) -> Tensor:
        params = [p for p in self.param_sets[name] if p.grad is not None]
        norm = torch.nn.utils.clip_grad_norm_(params, self.grad_clip, foreach=True)
        self.optimizers[name].step()
        return norm.detach()

    def update(self, batch: dict[str, Tensor], generator: torch.Generator) -> dict[str, float]:
        """:meth:`update_tensors` with its metrics read back as floats (one host read each)."""
        return {k: float(v) for k, v in self.update_tensors(batch, generator).items()}

    def update_tensors(
        self, batch: dict[str, Tensor], generator: torch.Generator
    ) -> dict[str, Tensor]:
        """One downstream update on ``batch`` (see ``rl_losses``); returns its metrics as
        detached 0-dim tensors on the device: nothing here waits for the device (no host read),
        so the loops read the metrics once per update round.

        batch: ``obs`` [B, N+1, obs_dim], ``skills`` [B, N, Z], ``rewards`` [B, N],
        ``dones`` [B, N] (float). Order: model step -> actor step -> alpha step -> target EMA.
        """
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        cfg, nets = self.cfg, self.nets
        alpha = self._alpha_tensor()
        out: dict[str, Tensor] = {"alpha": torch.as_tensor(alpha, device=self.device).detach()}

        self.optimizers["model"].zero_grad(set_to_none=True)
        latents = encode_batch(nets, batch["obs"])
        loss_m, metrics = model_loss(nets, batch, cfg, alpha, generator, latents=latents)
        if loss_m.requires_grad:  # False only if nothing in the model trains
            loss_m.backward()
        out["grad_norm/model"] = self._step("model")

        self.optimizers["actor"].zero_grad(set_to_none=True)
        loss_a, a_metrics = actor_loss(nets, batch, cfg, alpha, generator, latents=latents.detach())
        loss_a.backward()
        out["grad_norm/actor"] = self._step("actor")
        metrics.update(a_metrics)

        if self.log_alpha is not None:
            assert cfg.target_divergence is not None
            self.optimizers["alpha"].zero_grad(set_to_none=True)
            loss_alpha, al_metrics = alpha_loss(
                self.log_alpha, a_metrics["actor/kl"], cfg.target_divergence
            )
            loss_alpha.backward()
            self._step("alpha")
            out["alpha/loss"] = al_metrics["alpha/loss"]

        if "decoder" in self.optimizers:  # logs only: O follows E_psi (sg(h): no gradient to E)
            self.optimizers["decoder"].zero_grad(set_to_none=True)
            assert latents.obs is not None  # encode_batch keeps preprocess(s), O's target
            nll = -self.model.decoder.log_prob(latents.h.detach(), latents.obs).mean()
            nll.backward()
            out["grad_norm/decoder"] = self._step("decoder")
            out["decoder/nll"] = nll.detach()

        self.num_updates += 1
        if self.num_updates % cfg.target_update_freq == 0:
            self.model.soft_update_target(cfg.target_tau)
        out.update({k: v.detach() for k, v in metrics.items()})
        return out

    # -- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Model (target included), policy, frozen prior, optimisers, log alpha, counter."""
        return {
            "model": self.model.state_dict(),
            "policy": self.policy.state_dict(),
            "frozen_prior": self.frozen.state_dict(),
            "optimizers": {k: opt.state_dict() for k, opt in self.optimizers.items()},
            "log_alpha": None if self.log_alpha is None else self.log_alpha.detach().clone(),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of :meth:`state_dict` (strict: same architecture and optimiser layout).

        A checkpoint written before ``rl.refit_obs_decoder`` existed has no ``decoder``
        optimiser: the refit then starts with fresh Adam moments (it affects the logs only);
        one written with the refit loads into a learner without it (the moments are dropped).
        """
        optimizers = dict(state["optimizers"])
        if "decoder" in self.optimizers:
            optimizers.setdefault("decoder", None)
        else:
            optimizers.pop("decoder", None)
        state = {**state, "optimizers": optimizers}
        saved = set(optimizers)
        if saved != set(self.optimizers):
            raise ValueError(
                f"optimiser layout {sorted(state['optimizers'])} does not match "
                f"{sorted(self.optimizers)} (rl.alpha_lr / rl.target_divergence differ?)"
            )
        self.model.load_state_dict(state["model"])
        self.policy.load_state_dict(state["policy"])
        self.frozen.load_state_dict(state["frozen_prior"])
        for k, opt in self.optimizers.items():
            if state["optimizers"][k] is not None:
                opt.load_state_dict(state["optimizers"][k])
        if self.log_alpha is not None:
            with torch.no_grad():
                self.log_alpha.copy_(state["log_alpha"])
        self.num_updates = int(state["num_updates"])
