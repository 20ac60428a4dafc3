"""Downstream-RL losses: model loss (Eq. 6), actor loss (Eq. 7), alpha loss (algorithm.md §3).

Pure: every function reads the networks, draws every random number from ``generator`` and
returns ``(loss, metrics)``; none steps an optimiser or mutates a module. ``RLLearner``
(``rl_learner.py``) owns the optimisers and the schedule.

Batch (B sequences of N skills; N = ``cfg.planning_horizon``):
``obs`` [B, N+1, obs_dim] (raw s_0..s_N), ``skills`` [B, N, Z] (stored z_t), ``rewards`` [B, N]
(summed H-step skill rewards r_t), ``dones`` [B, N] (float 0/1; timeouts count as terminal).

Latents (:func:`encode_batch`): h_t = E_psi(s_t) with gradient (t = 0..N), h-_t = E^-(s_t)
(t = 1..N) and h^p_t = E_frozen(s_t) (t = 0..N), both without gradient.

**Model loss** (§3.2), rho^t weights, t = 0..N-1, z^_0 = h_0, z^_{t+1} = D(z^_t, z_t):

    y_t = r_t + gamma (1 - d_t) [min_i Q-_i(h_{t+1}, a') - alpha clip(KL(pi || p_frozen))]
          a' ~ pi(.|sg h_{t+1}) (rsample, online encoder), all under no-grad; the KL term only
          with ``prior_reg_critic``
    C   = sum_t rho^t mean_d (z^_{t+1} - h-_{t+1})^2
    Rl  = sum_t rho^t (R(z^_t, z_t) - r_t)^2          [+ sum_t (R(h_t, z_t) - r_t)^2]
    V   = sum_t rho^t sum_i (Q_i(z^_t, z_t) - y_t)^2  [+ sum_t sum_i (Q_i(h_t, z_t) - y_t)^2]
    L   = mean_B[lambda_L min(C, 1e5) + w_R min(Rl, 1e5) + lambda_Q min(V, 1e5)], gradient x 1/N

The bracketed unweighted encoded-state terms and w_R = 0.5 lambda_R are ``reward_value_terms
= "official"``; ``"paper"`` has the rho-weighted rollout terms only and w_R = lambda_R.
The gradient reaches E_psi, D, R and Q only (E_psi via z^_0 = h_0 and h_t; the TD target and
h-_t carry none).

**Actor loss** (§3.3), on h_t = sg(E_psi(s_t)) (the encodings computed *before* the model
step when the learner passes its latents):

    L_Q  = clip(-sum_t rho^t mean_B min_i Q_i(h^_t, a_t), +-1e5)
    L_KL = clip(alpha sum_t rho^t mean_B clip(KL(pi(.|h_t) || p_frozen(.|h^p_t)), +-100), +-1e5)
    L    = L_Q (grad x 1/N) + L_KL (grad x 1/N)

* ``actor_objective = "imagined"`` (paper, Eq. 7 / Algorithm 3): h^_0 = h_0,
  a_t ~ pi(.|h^_t) (rsample), h^_{t+1} = D(h^_t, a_t).
* ``actor_objective = "h0"`` (official code's quirk): h^_t = h_0 for every t, a_t ~ pi(.|h_0)
  drawn independently for each t; no imagined rollout.
* ``actor_objective = "latent_rollout"`` (TD-MPC, rolf ``tdmpc_agent.py``; the flat TD-MPC and
  SPiRL+TD-MPC): h^_t = sg(z^_t), the model's latent rollout under the *stored* actions
  (z^_0 = h_0, z^_{t+1} = D(z^_t, z_t)) for t = 0..N (N+1 terms), a_t ~ pi(.|h^_t); no
  gradient through D. The KL term (with ``use_prior``) stays on the encoded states h_0..h_{N-1}.

*Decision: the policy gradient flows through D.* In the imagined rollout h^_{t+1} is a function
of a_0..a_t, so the gradient of Q(h^_t, a_t) reaches pi both through a_t and through the
states it led to (pathwise, as in SVG/Dreamer-style imagination), which is the objective
Eq. 7 writes. D and Q are evaluated as functions of their inputs only (:func:`_params_frozen`:
their parameters' ``requires_grad`` off while the actor's graph is recorded, restored after),
so no gradient ever reaches the model's parameters: they cannot be changed by the actor step,
no stray ``.grad`` is left on them, and no weight-gradient GEMM is spent on them. The KL term
uses the ground-truth encodings h_t (p_frozen needs a real state for its own encoder).

**Alpha loss** (§3.4): ``exp(log_alpha) * (delta - sg(mean_t KL_t))``: alpha grows when the
policy-to-prior KL exceeds the target divergence delta and shrinks below it.

**Single-step dynamics** (``model.dynamics: single_step``, §10): nothing here changes; every
z^_{t+1} = D(z^_t, z_t) above is ``WorldModel.next``, which is H calls of the one-step D (the
actor's imagined step repeats its detached-parameter D call H times). The replay holds only
skill-boundary states (§6.1), so downstream consistency compares the skill-boundary states.

**SkiMo + SAC** (``rl.sac``, §10; README ``use_cem=false n_skill=1 prior_reg_critic=true
sac=true``). With s_t = preprocess(obs_t) and the observation critic Q(s, z)
(``SkiMoModel.install_observation_critic``):

    y_t = r_t + gamma (1 - d_t) [min_i Q-_i(s_{t+1}, a') - alpha clip(KL(pi || p_frozen))]
          a' ~ pi(.|sg E_psi(s_{t+1})) (online encoder); the KL term with ``prior_reg_critic``
    V   = sum_t rho^t sum_i (Q_i(s_t, z_t) - y_t)^2   [+ the same term again for "official":
                                                     its encoded-state term also reads s_t]
    L_model = mean_B lambda_Q min(V, 1e5), gradient x 1/N: no consistency, no reward loss,
          so only Q receives a gradient (D, R unused; E_psi gets none through Q)
    L_actor: a_t ~ pi(.|h_t), h_t = E_psi(s_t) *with gradient*, L_Q = clip(-sum_t rho^t mean_B
          min_i Q_i(s_t, a_t)), L_KL as above on pi(.|h_t); both reach pi and E_psi (the
          actor optimiser trains both), Q with its parameters frozen (inputs only).

The schema requires N = 1 (``rl.planning_horizon``) with ``rl.sac``; the formulas hold for any N.

Randomness contract (tests reproduce it): ``model_loss`` draws one [B, N, Z] normal for a'
(then, with ``prior_reg_critic``, the KL's key); ``actor_loss`` draws one [N, B, Z] normal for
a_t (slice t at step t) and then the KL's key. A KL's [K, B, N, Z] samples
(K = ``model.config.kl_samples``) are the stream of that one key (``distributions.mc_kl``,
``kl_noise``). All draws are on the generator's device.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor, nn

from skimo_cli.engine.distributions import TanhNormal, mc_kl, standard_normal
from skimo_cli.engine.losses import scale_grad
from skimo_cli.engine.skills import SkillPrior
from skimo_cli.engine.world_model import SkiMoModel, StateEncoder
from skimo_cli.presets.schema import RLConfig

LOSS_CLAMP = 1e5  # per-sample clamp of C, Rl, V and of the two actor parts (§3.2, §3.3)
OFFICIAL_REWARD_FACTOR = 0.5  # the official code's hard-coded extra 0.5 on lambda_R (§8 #7)


class FrozenPrior(nn.Module):
    """p_frozen: frozen copies of the pretrained E_psi and p_theta (never optimised, no grad).

    ``encode(s)`` takes *preprocessed* observations [..., obs_dim] -> h^p [..., d_h];
    ``forward(h^p)`` -> TanhNormal [..., Z].
    """

    def __init__(self, encoder: StateEncoder, prior: SkillPrior) -> None:
        super().__init__()
        self.encoder, self.prior = encoder, prior
        self.requires_grad_(False)

    @torch.no_grad()
    def encode(self, s: Tensor) -> Tensor:
        return self.encoder(s)

    @torch.no_grad()
    def forward(self, h: Tensor) -> TanhNormal:
        return self.prior(h)


@dataclass(frozen=True)
class RLNets:
    """The networks the downstream losses read.

    ``model``: the SkiMoModel (``world`` = E, D, R, Q; ``target`` = E^-; ``preprocess``);
    ``policy``: pi_phi (h -> TanhNormal over z); ``frozen``: p_frozen.
    """

    model: SkiMoModel
    policy: SkillPrior
    frozen: FrozenPrior


class RLLatents(NamedTuple):
    """Encodings of a batch's N+1 states (see module docstring)."""

    h: Tensor  # E_psi(s_t), t = 0..N: [B, N+1, d_h] (with gradient unless detached)
    h_target: Tensor  # E^-(s_t), t = 1..N: [B, N, d_h], no gradient
    h_prior: Tensor  # E_frozen(s_t), t = 0..N: [B, N+1, d_h], no gradient
    obs: Tensor | None = None  # preprocess(s_t), t = 0..N: [B, N+1, obs_dim] (SAC's Q input)

    def detach(self) -> RLLatents:
        return RLLatents(self.h.detach(), self.h_target, self.h_prior, self.obs)


def check_batch(batch: dict[str, Tensor], cfg: RLConfig, skill_dim: int) -> int:
    """Validate the shapes of a downstream batch; returns N."""
    obs, skills = batch["obs"], batch["skills"]
    rewards, dones = batch["rewards"], batch["dones"]
    if obs.dim() != 3 or skills.dim() != 3:
        raise ValueError(
            f"batch['obs'] must be [B, N+1, obs_dim] and batch['skills'] [B, N, Z] "
            f"(got {tuple(obs.shape)} and {tuple(skills.shape)})"
        )
    b, n = skills.shape[:2]
    if (
        obs.shape[:2] != (b, n + 1)
        or skills.shape[2] != skill_dim
        or rewards.shape != (b, n)
        or dones.shape != (b, n)
    ):
        raise ValueError(
            f"a batch of B sequences of N skills needs obs [B, N+1, .], "
            f"skills [B, N, {skill_dim}], "
            f"rewards [B, N], dones [B, N] (got {tuple(obs.shape)}, {tuple(skills.shape)}, "
            f"{tuple(rewards.shape)}, {tuple(dones.shape)})"
        )
    if n != cfg.planning_horizon:
        raise ValueError(
            f"batch has N={n} skills per sequence, rl.planning_horizon={cfg.planning_horizon}"
        )
    return n


def encode_batch(nets: RLNets, obs: Tensor) -> RLLatents:
    """obs [B, N+1, obs_dim] -> h (with gradient where E_psi trains), h^- and h^p (no grad)."""
    model = nets.model
    s = model.preprocess(obs)
    h = model.world.encode(s)
    with torch.no_grad():
        h_target = model.target.encode(s[:, 1:])
        h_prior = nets.frozen.encode(s)
    return RLLatents(h, h_target, h_prior, s)


def _rho_weights(rho: float, n: int, like: Tensor) -> Tensor:
    return rho ** torch.arange(n, dtype=like.dtype, device=like.device)  # [N]


def _kl_to_prior(
    nets: RLNets, pi: TanhNormal, h_prior: Tensor, generator: torch.Generator
) -> Tensor:
    """clip(MC-KL(pi || p_frozen(.|h^p)), +-max_divergence): [...]."""
    mcfg = nets.model.config
    return mc_kl(
        pi,
        nets.frozen(h_prior),
        mcfg.kl_samples,
        generator,
        max_divergence=mcfg.max_divergence,
    )


@torch.no_grad()
def _td_target(
    nets: RLNets,
    h_next: Tensor,
    q_in_next: Tensor,
    h_prior: Tensor,
    batch: dict[str, Tensor],
    cfg: RLConfig,
    alpha: float | Tensor,
    generator: torch.Generator,
) -> Tensor:
    """y_t = r_t + gamma (1 - d_t) [min_i Q-_i(q_in_{t+1}, a') (- alpha KL)], no gradient (§3.2).

    a' ~ pi(.|h_{t+1}) (one [B, N, Z] draw), h_next = sg E_psi(s_{t+1}) [B, N, d_h];
    ``q_in_next``: Q^-'s state input, h_next (SkiMo) or s_{t+1} (SkiMo + SAC); the KL term
    (``prior_reg_critic``) on p_frozen(.|h^p_{t+1}), ``h_prior`` = h^p_t, t = 0..N. Returns [B, N].
    """
    pi_next = nets.policy(h_next)
    a_next = pi_next.transform(standard_normal(pi_next.loc.shape, generator, h_next))
    bootstrap = nets.model.target.Q(q_in_next, a_next).amin(0)  # [B, N]
    if cfg.prior_reg_critic:
        alpha_c = alpha.detach() if isinstance(alpha, Tensor) else alpha
        bootstrap = bootstrap - alpha_c * _kl_to_prior(nets, pi_next, h_prior[:, 1:], generator)
    if not cfg.td_done_mask:  # the official TD-MPC / SPiRL+TD-MPC agents (algorithm.md §10)
        return batch["rewards"] + cfg.gamma * bootstrap
    return batch["rewards"] + cfg.gamma * (1.0 - batch["dones"]) * bootstrap


def model_loss(
    nets: RLNets,
    batch: dict[str, Tensor],
    cfg: RLConfig,
    alpha: float | Tensor,
    generator: torch.Generator,
    *,
    latents: RLLatents | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Eq. 6 on one batch (algorithm.md §3.2); see the module docstring.

    ``alpha`` (float or 0-dim tensor, treated as a constant) is used only with
    ``cfg.prior_reg_critic``. ``latents``: precomputed :func:`encode_batch` output (``h`` with
    gradient); computed here when None. Returns the loss (gradient scaled by 1/N) and
    detached scalar metrics.
    """
    model = nets.model
    world = model.world
    n = check_batch(batch, cfg, model.skill_dim)
    skills, rewards = batch["skills"], batch["rewards"]
    lat = encode_batch(nets, batch["obs"]) if latents is None else latents
    if cfg.sac:
        return _sac_model_loss(nets, batch, cfg, alpha, generator, lat, n)
    h = lat.h  # [B, N+1, d_h]
    rho_t = _rho_weights(cfg.rho, n, h)

    # TD targets y_t, no gradient: a' ~ pi(.|h_{t+1}) from the *online* encoder, target twin Q.
    h_next = h[:, 1:].detach()  # [B, N, d_h]
    y = _td_target(nets, h_next, h_next, lat.h_prior, batch, cfg, alpha, generator)

    # Latent rollout with the stored skills: z^_0 = h_0, z^_{t+1} = D(z^_t, z_t).
    z_hat, rollout = h[:, 0], []
    for t in range(n):
        z_hat = world.next(z_hat, skills[:, t])
        rollout.append(z_hat)
    h_roll = torch.stack(rollout, dim=1)  # z^_1..z^_N: [B, N, d_h]
    consistency = ((h_roll - lat.h_target).square().mean(-1) * rho_t).sum(-1)  # [B]

    # R and Q on the rollout states z^_0..z^_{N-1} (and on h_0..h_{N-1} for "official"), one call.
    inputs = torch.cat([h[:, :1], h_roll[:, :-1]], dim=1)  # [B, N, d_h]
    official = cfg.reward_value_terms == "official"
    if official:
        inputs = torch.cat([inputs, h[:, :n]], dim=1)  # [B, 2N, d_h]
        z_in = torch.cat([skills, skills], dim=1)
    else:
        z_in = skills
    r_err = (world.predict_reward(inputs, z_in) - rewards.repeat(1, 1 + official)).square()
    q_pred = world.Q(inputs, z_in)  # [2, B, N or 2N]
    q_err = (q_pred - y.repeat(1, 1 + official)).square().sum(0)  # [B, N or 2N]
    reward_loss = (r_err[:, :n] * rho_t).sum(-1)  # [B]
    value_loss = (q_err[:, :n] * rho_t).sum(-1)
    if official:
        reward_loss = reward_loss + r_err[:, n:].sum(-1)
        value_loss = value_loss + q_err[:, n:].sum(-1)
    reward_w = cfg.reward_coef * (OFFICIAL_REWARD_FACTOR if official else 1.0)

    total = (
        cfg.consistency_coef * consistency.clamp(max=LOSS_CLAMP)
        + reward_w * reward_loss.clamp(max=LOSS_CLAMP)
        + cfg.value_coef * value_loss.clamp(max=LOSS_CLAMP)
    ).mean()
    loss = scale_grad(total, 1.0 / n)
    metrics = {
        "model/loss": total,
        "model/consistency": consistency.mean(),
        "model/reward": reward_loss.mean(),
        "model/value": value_loss.mean(),
        "model/q": q_pred[..., :n].mean(),
        "model/td_target": y.mean(),
    }
    return loss, {k: v.detach() for k, v in metrics.items()}


def _require_observation_critic(nets: RLNets) -> None:
    if not nets.model.critic_on_observation:
        raise ValueError(
            "rl.sac needs the observation critic (SkiMoModel.install_observation_critic; "
            "RLLearner installs it)"
        )


def _sac_model_loss(
    nets: RLNets,
    batch: dict[str, Tensor],
    cfg: RLConfig,
    alpha: float | Tensor,
    generator: torch.Generator,
    lat: RLLatents,
    n: int,
) -> tuple[Tensor, dict[str, Tensor]]:
    """SkiMo + SAC's model loss (module docstring; algorithm.md §10): the twin-Q TD loss on
    [s_t; z_t] only -- consistency and reward losses are zero, so D and R get no gradient."""
    _require_observation_critic(nets)
    world = nets.model.world
    s = lat.obs if lat.obs is not None else nets.model.preprocess(batch["obs"])
    skills = batch["skills"]
    rho_t = _rho_weights(cfg.rho, n, s)
    y = _td_target(  # Q^-(s_{t+1}, a'), a' ~ pi(.|sg E_psi(s_{t+1}))
        nets, lat.h[:, 1:].detach(), s[:, 1:], lat.h_prior, batch, cfg, alpha, generator
    )
    q_pred = world.Q(s[:, :n], skills)  # [2, B, N]
    q_err = (q_pred - y).square().sum(0)  # [B, N]
    value_loss = (q_err * rho_t).sum(-1)  # [B]
    if cfg.reward_value_terms == "official":  # its encoded-state term reads s_t too: twice
        value_loss = value_loss + q_err.sum(-1)
    total = (cfg.value_coef * value_loss.clamp(max=LOSS_CLAMP)).mean()
    loss = scale_grad(total, 1.0 / n)
    zero = total.new_zeros(())
    metrics = {
        "model/loss": total,
        "model/consistency": zero,
        "model/reward": zero,
        "model/value": value_loss.mean(),
        "model/q": q_pred.mean(),
        "model/td_target": y.mean(),
    }
    return loss, {k: v.detach() for k, v in metrics.items()}


@contextmanager
def _params_frozen(module: nn.Module) -> Iterator[None]:
    """Calls inside record no autograd path to ``module``'s parameters: their ``requires_grad``
    is off for the duration and restored after (on errors too). Cheaper than
    ``torch.func.functional_call`` on detached copies (no parameter swapping, ~0.1 ms a call)
    and the same graph: gradients reach the inputs only."""
    params = [p for p in module.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


def actor_loss(
    nets: RLNets,
    batch: dict[str, Tensor],
    cfg: RLConfig,
    alpha: float | Tensor,
    generator: torch.Generator,
    *,
    latents: RLLatents | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Eq. 7 on one batch (algorithm.md §3.3); see the module docstring.

    ``alpha`` is a constant here (detached). ``latents``: the :func:`encode_batch` output of the
    model step (only sg(h) is used); recomputed from the current encoder when None. Only
    ``batch["obs"]`` is read (its shape is checked with the rest). The gradient reaches pi_phi
    only. Metrics include ``actor/kl`` = mean_t KL_t (for the alpha loss).
    """
    model = nets.model
    n = check_batch(batch, cfg, model.skill_dim)
    if cfg.sac:
        return _sac_actor_loss(nets, batch, cfg, alpha, generator, latents, n)
    if latents is None:
        with torch.no_grad():
            latents = encode_batch(nets, batch["obs"])
    h = latents.h.detach()[:, :n]  # h_0..h_{N-1}: [B, N, d_h]
    b, z_dim = h.shape[0], model.skill_dim
    rho_t = _rho_weights(cfg.rho, n, h)
    alpha_c = alpha.detach() if isinstance(alpha, Tensor) else alpha

    pi = nets.policy(h)  # pi(.|h_t): [B, N, Z]
    pi0 = TanhNormal(pi.loc[:, 0], pi.scale[:, 0])  # pi(.|h_0): [B, Z]
    noise = standard_normal((n, b, z_dim), generator, h)  # slice t: the noise of a_t
    critic = model.world.critic
    if cfg.actor_objective == "h0":
        states = h[:, 0].expand(n, *h[:, 0].shape)  # [N, B, d_h]
        actions = pi0.transform(noise)  # N independent draws from pi(.|h_0)
    elif cfg.actor_objective == "imagined":
        dynamics = model.world.dynamics
        calls = model.world.steps_per_skill  # H for single-step dynamics (§10), else 1
        h_hat, dist = h[:, 0], pi0
        state_list, action_list = [], []
        with _params_frozen(dynamics):  # (pi is not part of D: its calls here keep their grads)
            for t in range(n):
                if t > 0:
                    dist = nets.policy(h_hat)
                a = dist.transform(noise[t])
                state_list.append(h_hat)
                action_list.append(a)
                if t < n - 1:  # gradient flows through D into earlier actions, not its params
                    for _ in range(calls):  # one skill step (WorldModel.next)
                        h_hat = dynamics(h_hat, a)
        states, actions = torch.stack(state_list), torch.stack(action_list)  # [N, B, .]
    elif cfg.actor_objective == "latent_rollout":
        with torch.no_grad():  # sg(z^_0..z^_N) under the stored actions (TD-MPC's actor states)
            z_hat, roll = latents.h[:, 0].detach(), [latents.h[:, 0].detach()]
            for t in range(n):
                z_hat = model.world.next(z_hat, batch["skills"][:, t])
                roll.append(z_hat)
            states = torch.stack(roll)  # [N+1, B, d_h]
        noise = standard_normal((n + 1, b, z_dim), generator, h)
        actions = nets.policy(states).transform(noise)  # [N+1, B, Z]
    else:
        raise ValueError(f"unknown actor_objective {cfg.actor_objective!r}")
    with _params_frozen(critic):
        q = critic(torch.cat([states, actions], dim=-1))
    q_t = q.amin(0).mean(-1)  # [N] ([N+1] for latent_rollout): mean_B min_i Q_i(h^_t, a_t)
    if cfg.use_prior:
        kl_t = _kl_to_prior(nets, pi, latents.h_prior[:, :n], generator).mean(0)  # [N]
    else:  # no prior (TD-MPC): the Q term only, no KL drawn
        kl_t = q_t.new_zeros(n)
    rho_q = _rho_weights(cfg.rho, q_t.shape[0], h) if q_t.shape[0] != n else None
    return _actor_objective(q_t, kl_t, rho_t, alpha_c, pi, rho_q)


def _sac_actor_loss(
    nets: RLNets,
    batch: dict[str, Tensor],
    cfg: RLConfig,
    alpha: float | Tensor,
    generator: torch.Generator,
    latents: RLLatents | None,
    n: int,
) -> tuple[Tensor, dict[str, Tensor]]:
    """SkiMo + SAC's actor loss (module docstring; algorithm.md §10): a_t ~ pi(.|E_psi(s_t))
    with E_psi's gradient, -min Q(s_t, a_t) with Q's parameters frozen, plus the prior KL.
    Same draws as the SkiMo actor loss: one [N, B, Z] normal (slice t for a_t), then the KLs."""
    _require_observation_critic(nets)
    model = nets.model
    if latents is not None and latents.obs is not None:
        s = latents.obs[:, :n]
        h_prior = latents.h_prior[:, :n]
    else:
        s = model.preprocess(batch["obs"][:, :n])
        h_prior = nets.frozen.encode(s)
    h = model.world.encode(s)  # with gradient: the actor optimiser also trains E_psi (§10)
    b, z_dim = h.shape[0], model.skill_dim
    rho_t = _rho_weights(cfg.rho, n, h)
    alpha_c = alpha.detach() if isinstance(alpha, Tensor) else alpha

    pi = nets.policy(h)  # pi(.|h_t): [B, N, Z]
    noise = standard_normal((n, b, z_dim), generator, h)  # slice t: the noise of a_t
    actions = pi.transform(noise.transpose(0, 1))  # [B, N, Z]
    critic = model.world.critic
    with _params_frozen(critic):
        q = critic(torch.cat([s, actions], dim=-1))
    q_t = q.amin(0).mean(0)  # [N]: mean_B min_i Q_i(s_t, a_t)
    kl_t = _kl_to_prior(nets, pi, h_prior, generator).mean(0)  # [N]
    return _actor_objective(q_t, kl_t, rho_t, alpha_c, pi)


def _actor_objective(
    q_t: Tensor,
    kl_t: Tensor,
    rho_t: Tensor,
    alpha: float | Tensor,
    pi: TanhNormal,
    rho_q: Tensor | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Eq. 7 from the per-step means q_t = mean_B min_i Q_i and kl_t = mean_B KL_t ([N] each):
    L_Q = clip(-sum_t rho^t q_t), L_KL = clip(alpha sum_t rho^t kl_t), both at +-1e5, the loss
    L_Q + L_KL with its gradient x 1/N; returns (loss, detached metrics)."""
    n = kl_t.shape[0]
    rho_q = rho_t if rho_q is None else rho_q
    q_loss = (-(rho_q * q_t).sum()).clamp(-LOSS_CLAMP, LOSS_CLAMP)
    kl_loss = (alpha * (rho_t * kl_t).sum()).clamp(-LOSS_CLAMP, LOSS_CLAMP)
    loss = scale_grad(q_loss, 1.0 / n) + scale_grad(kl_loss, 1.0 / n)
    metrics = {
        "actor/loss": q_loss + kl_loss,
        "actor/q_loss": q_loss,
        "actor/kl_loss": kl_loss,
        "actor/q": q_t.mean(),
        "actor/kl": kl_t.mean(),
        "actor/std": pi.scale.mean(),
    }
    return loss, {k: v.detach() for k, v in metrics.items()}


def alpha_loss(
    log_alpha: Tensor, kl_mean: Tensor | float, target_divergence: float
) -> tuple[Tensor, dict[str, Tensor]]:
    """exp(log_alpha) * (delta - sg(kl_mean)) (algorithm.md §3.4): minimising it raises alpha
    when the KL exceeds delta and lowers it below. Returns (loss, metrics)."""
    kl = kl_mean.detach() if isinstance(kl_mean, Tensor) else torch.tensor(float(kl_mean))
    alpha = log_alpha.exp()
    loss = alpha * (target_divergence - kl.to(alpha))
    return loss, {"alpha/loss": loss.detach(), "alpha/value": alpha.detach()}
