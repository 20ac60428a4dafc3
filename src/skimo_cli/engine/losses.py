"""Pre-training loss of SkiMo (Eq. 5 as computed by the official code; algorithm.md §2.2-2.4).

Pure: ``pretrain_loss(model, batch, cfg, generator)`` reads the model, draws every random number
from ``generator`` and returns ``(PretrainLosses, metrics)``; it never steps or mutates.

    L = lambda_SP L_SP + [lambda_O L_O + lambda_L L_L](grad x 1/N) + lambda_BC L_BC + beta L_KL

==========  ============================================================  =====================
term        formula (B windows, N skills of H steps, t < N unless noted)  reaches (joint)
==========  ============================================================  =====================
L_O         -mean_{B, t<=N} log N(s_tH; O(h_t)), h_t = E_psi(s_tH)        O, E_psi
L_L         mean_B min(sum_t rho^t mean_d (h^_{t+1} - E^-(s_{(t+1)H}))^2,  D, E_psi (via h^_0),
            1e4), h^_0 = h_0, h^_{t+1} = D(h^_t, z_t)                      q, E^L (via z_t)
L_BC        mean_{B,N,H,A} (tanh mu_piL(E^L(s_k), z_{k//H}) - a_k)^2       pi^L, E^L, q
L_KL        mean_{B,N} clip(KL^(q(z_t|.) || TanhNormal(0, I)), +-100)      q, E^L
L_SP        mean_{B,N} KL^(sg q(z_t|.) || p(z | h_t))                      p, E_psi
==========  ============================================================  =====================

KL^ is the Monte-Carlo KL with K = ``model.config.kl_samples`` reparameterised samples of q.
Both KLs sample from q, so one [K, B, N, Z] noise tensor serves both (the L_SP copy detached);
each estimate keeps its distribution and the two reach disjoint parameters (q/E^L vs p/E_psi),
so no gradient sees the shared draw (distributions.py explains the moment form).

**Single-step dynamics** (``model.dynamics: single_step``, Table 1 "SkiMo w/ single-step
dynamics", algorithm.md §10): D predicts one primitive step, h^_{k+1} = D(h^_k, z_{k // H}), so
the rollout has N*H states and the consistency loss compares each with E^-(s_{k+1}), k < NH:

    L_L = mean_B min(sum_{k<NH} (rho^{k // H} / H) mean_d (h^_{k+1} - E^-(s_{k+1}))^2, 1e4)

*Decision (the spec gives no weighting for this variant):* primitive step k of skill
t = k // H gets rho^t / H, i.e. each skill keeps the skill model's weight rho^t (§2.3), spread
evenly over its H steps. So the variant differs from SkiMo only in what D predicts -- with H = 1
it is the skill model's loss -- and every skill of the window is trained, not only the first
one or two (the official code's ``single_step`` weights rho^k over primitive steps, so with
rho = 0.5 and H = 10 skills after the first two weigh < 1e-6 of the first). Everything else is
unchanged: reconstruction and the prior read the N+1 skill-boundary states, and the gradient
of lambda_O L_O + lambda_L L_L is still scaled by 1/N.

Without joint training (``cfg.joint_training = False``, §2.4) D gets sg(z_t) and the prior gets
sg(h_t); the three groups ``model`` (E_psi, D, O), ``prior`` (p) and ``skill`` (E^L, pi^L, q)
then touch disjoint parameters, so one backward of ``total`` gives each of the three
optimisers exactly the gradient of its own group.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch
from torch import Tensor

from skimo_cli.engine.distributions import (
    analytic_kl,
    kl_from_moments,
    sample_moments,
    standard_normal,
    standard_tanh_normal,
)
from skimo_cli.engine.world_model import SkiMoModel
from skimo_cli.presets.schema import PretrainConfig

CONSISTENCY_CLAMP = 1e4  # per-sample clamp of the rho-weighted consistency sum (§2.3)


class PretrainLosses(NamedTuple):
    """Scalar loss tensors. ``total`` = ``model`` + ``prior`` + ``skill`` (Eq. 5)."""

    total: Tensor
    model: Tensor  # lambda_O L_O + lambda_L L_L, its gradient scaled by 1/N
    prior: Tensor  # lambda_SP L_SP
    skill: Tensor  # lambda_BC L_BC + beta L_KL


class _ScaleGrad(torch.autograd.Function):
    """Identity forward; multiplies the incoming gradient by ``scale`` (the official 1/N hook)."""

    @staticmethod
    def forward(ctx, x: Tensor, scale: float) -> Tensor:  # type: ignore[override]
        ctx.scale = scale
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        return grad * ctx.scale, None


def scale_grad(x: Tensor, scale: float) -> Tensor:
    """x with its gradient multiplied by ``scale`` on the way back."""
    return _ScaleGrad.apply(x, scale)


def split_window(batch: dict[str, Tensor], horizon: int) -> tuple[Tensor, Tensor, int]:
    """Check a pre-training batch and return (obs [B, NH+1, obs_dim], actions [B, NH, A], N)."""
    obs, actions = batch["obs"], batch["actions"]
    if obs.dim() != 3 or actions.dim() != 3:
        raise ValueError(
            f"batch['obs'] must be [B, N*H+1, obs_dim] and batch['actions'] [B, N*H, A] "
            f"(got {tuple(obs.shape)} and {tuple(actions.shape)})"
        )
    b, t, _ = obs.shape
    n, rem = divmod(t - 1, horizon)
    if rem or n < 1 or actions.shape[:2] != (b, n * horizon):
        raise ValueError(
            f"a window of N skills of H={horizon} steps needs obs [B, N*H+1, .] and actions "
            f"[B, N*H, .] (got {tuple(obs.shape)} and {tuple(actions.shape)})"
        )
    return obs, actions, n


def pretrain_loss(
    model: SkiMoModel,
    batch: dict[str, Tensor],
    cfg: PretrainConfig,
    generator: torch.Generator,
    *,
    kl_estimator: Literal["mc", "analytic"] = "mc",
) -> tuple[PretrainLosses, dict[str, Tensor]]:
    """Eq. 5 on one batch of windows (algorithm.md §2.2-2.3).

    batch: ``obs`` [B, N*H+1, obs_dim], ``actions`` [B, N*H, action_dim] (float); N must equal
    ``cfg.num_skills``. Returns the loss groups and detached scalar metrics.

    Randomness: exactly one ``torch.randn((1 + K, B, N, Z), generator=generator)`` (on the
    generator's device, then moved to the model's); slice 0 reparameterises
    z_t = tanh(mu_q + sigma_q * eps), slices 1..K are the KL samples (K = 0 with
    ``kl_estimator="analytic"``, the closed-form KL of the base Gaussians, offered for
    comparison; the default is the specified Monte-Carlo KL).
    """
    if kl_estimator not in ("mc", "analytic"):
        raise ValueError(f"kl_estimator must be 'mc' or 'analytic' (got {kl_estimator!r})")
    mcfg = model.config
    big_h = model.skill_horizon
    obs, actions, n = split_window(batch, big_h)
    if n != cfg.num_skills:
        raise ValueError(f"batch has N={n} skills per window, cfg.num_skills={cfg.num_skills}")
    b = obs.shape[0]
    joint = cfg.joint_training

    s = model.preprocess(obs)  # [B, NH+1, obs_dim]; also the reconstruction target (§6.4)
    acts = actions.reshape(b, n, big_h, actions.shape[-1])  # [B, N, H, A]

    # §2.2.1: e_k = E^L(s_k), k < NH (s_NH is never an LL input).
    open_loop = model.open_loop is not None  # SPiRL's original skills: no state in q or the decoder
    e = model.ll_encoder(s[:, : n * big_h]).reshape(b, n, big_h, -1)  # [B, N, H, d_h]

    # §2.2.2: q(z_t | a_{tH:tH+H}, e_{tH..}) for all B*N skills at once; z_t ~ q by rsample.
    q = model.skill_posterior(acts, torch.zeros_like(e) if open_loop else e)  # [B, N, Z]
    num_kl = mcfg.kl_samples if kl_estimator == "mc" else 0
    noise = standard_normal((1 + num_kl, *q.loc.shape), generator, q.loc)
    z = q.transform(noise[0])  # [B, N, Z]

    # §2.2.3: HL states s_{tH}, t = 0..N: h_t with gradient, h^-_t from the target (t >= 1).
    # k = D calls per skill: 1, or H with single-step dynamics (§10: targets E^-(s_{k+1}) at
    # every primitive step).
    k = model.world.steps_per_skill
    s_hl = s[:, ::big_h]  # [B, N+1, obs_dim]
    h = model.world.encode(s_hl)  # [B, N+1, d_h]
    with torch.no_grad():
        h_target = model.target.encode(s_hl[:, 1:] if k == 1 else s[:, 1:])  # [B, N*k, d_h]

    # §2.2.4: latent rollout h^_0 = h_0, h^_{t+1} = D(h^_t, z_t) (sg(z_t) without joint training);
    # single-step: h^_{j+1} = D(h^_j, z_{j // H}) over the N*H primitive steps.
    z_dyn = z if joint else z.detach()
    h_roll = model.world.primitive_rollout(h[:, 0], z_dyn)  # [B, N*k, d_h]

    # L_O: Gaussian NLL of the (preprocessed) s_tH under O(h_t) on the *encoded* h_t, t = 0..N.
    recon = -model.decoder.log_prob(h, s_hl).mean()
    # L_L: per sample sum_t rho^t mean_d (h^_{t+1} - h^-_{t+1})^2, clamped at 1e4, batch mean.
    rho_t = cfg.rho ** torch.arange(n, dtype=s.dtype, device=s.device)  # [N]
    if k > 1:  # single-step: rho^{j // H} / H for primitive step j (module docstring)
        rho_t = (rho_t / k).repeat_interleave(k)  # [N*H]
    per_step = (h_roll - h_target).square().mean(-1)  # [B, N*k]
    consistency = (per_step * rho_t).sum(-1).clamp(max=CONSISTENCY_CLAMP).mean()
    # lambda_O L_O + lambda_L L_L with its gradient x 1/N (the official hook; values unscaled).
    model_loss = scale_grad(cfg.recon_coef * recon + cfg.consistency_coef * consistency, 1.0 / n)

    # L_BC: MSE of pi^L's mode tanh(mu) against a_k, z_t broadcast over the H steps of skill t.
    if open_loop:  # the H actions decoded from z alone (model.skill_decoder: open_loop)
        assert model.open_loop is not None
        bc = (model.open_loop.act(z) - acts).square().mean()
    else:
        a_hat = model.ll_policy.forward_skills(e, z).mode  # [B, N, H, A]
        bc = (a_hat - acts).square().mean()

    # L_KL and L_SP: Monte-Carlo KLs from q's K samples (noise[1:]), or the closed form.
    h_prior = h[:, :n] if joint else h[:, :n].detach()  # h_t, t < N
    p = model.skill_prior(h_prior)  # [B, N, Z]
    std_normal = standard_tanh_normal(q.loc)
    if kl_estimator == "mc":
        moments = sample_moments(q, noise[1:])
        kl_q = kl_from_moments(moments, q, std_normal)  # [B, N], KL(q || N(0, I))
        kl_p = kl_from_moments(moments.detach(), q.detach(), p)  # [B, N], KL(sg q || p)
    else:
        kl_q, kl_p = analytic_kl(q, std_normal), analytic_kl(q.detach(), p)
    encoder_kl = kl_q.clamp(-mcfg.max_divergence, mcfg.max_divergence).mean()
    prior_kl = kl_p.mean()

    prior_loss = cfg.prior_coef * prior_kl
    skill_loss = cfg.bc_coef * bc + cfg.encoder_kl_coef * encoder_kl
    total = model_loss + prior_loss + skill_loss

    metrics = {
        "loss/total": total,
        "loss/recon": recon,
        "loss/consistency": consistency,
        "loss/bc": bc,
        "loss/encoder_kl": encoder_kl,
        "loss/prior_kl": prior_kl,
        "skill/posterior_std": q.scale.mean(),
        "skill/prior_std": p.scale.mean(),
        "skill/z_abs": z.abs().mean(),
    }
    metrics = {k: v.detach() for k, v in metrics.items()}
    return PretrainLosses(total, model_loss, prior_loss, skill_loss), metrics
