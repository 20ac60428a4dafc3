"""State encoders, skill dynamics, observation decoder, reward, twin Q, target; the model bag.

algorithm.md §1.2. Symbols -> objects:

==========  ==================================  ===========================================
E_psi       ``WorldModel.encoder``              s -> h, ``state_encoder_layers`` Linear layers
D_psi       ``WorldModel.dynamics``             [h; z] -> h' (deterministic, not residual);
                                                ``WorldModel.next`` is one skill step
R_phi       ``WorldModel.reward``               Critic(E=1) on [h; z]
Q_phi       ``WorldModel.critic``               Critic(E=2) on [h; z] ([s; z] for SkiMo+SAC)
E^-         ``SkiMoModel.target``               EMA copy of (E, D, R, Q), never optimised
O_theta     ``SkiMoModel.decoder``              h -> N(mu, sigma) over obs, ``obs_decoder_layers``
p_theta     ``SkiMoModel.prior``                h -> TanhNormal over z (copied as pi_phi in RL)
E^L_theta   ``SkiMoModel.ll_encoder``           separate E^L, or E_psi itself when "shared"
pi^L        ``SkiMoModel.ll_policy``            [E^L(s); z] -> TanhNormal over a
q_theta     ``SkiMoModel.skill_encoder``        MLP (maze) or LSTM (kitchen, calvin)
==========  ==================================  ===========================================

Observations go through ``SkiMoModel.preprocess`` before every encoder (Maze: position/40 - 0.5,
velocity/10 when ``env.state_normalization``; algorithm.md §6.4); the encoder methods of
``SkiMoModel`` apply it, the modules themselves take preprocessed inputs. Everything is built
in one visible place, :func:`build_model`, with sizes from the preset and an explicit seed.

Two Table 1 variants change a module's meaning, not the rest of the code (algorithm.md §10):

* ``model.dynamics: single_step`` ("SkiMo w/ single-step dynamics"): D predicts one primitive
  step, and :meth:`WorldModel.next` -- *the* skill step every caller uses (consistency
  rollouts, the downstream model loss, the actor's imagination, the planner, the logged
  imagined paths) -- applies it ``steps_per_skill`` = H times with the same skill. The
  per-primitive-step consistency of pre-training reads :meth:`WorldModel.primitive_rollout`.
* ``rl.sac`` ("SkiMo + SAC"): the twin Q reads the preprocessed observation instead of the
  latent; :meth:`SkiMoModel.install_observation_critic` swaps it in (online and target) at the
  start of downstream RL (``RLLearner``), from :func:`build_observation_critic`.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import Tensor, nn

from skimo_cli.engine.distributions import TanhNormal
from skimo_cli.engine.nets import MLP, Critic
from skimo_cli.engine.skills import (
    HeadSpec,
    LowLevelPolicy,
    OpenLoopDecoder,
    SkillEncoderLSTM,
    SkillEncoderMLP,
    SkillPrior,
)
from skimo_cli.presets.schema import ModelConfig, Preset

MAZE_POSITION_SCALE = 40.0
MAZE_VELOCITY_SCALE = 10.0
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class ObsNormalizer(nn.Module):
    """obs -> obs * scale + shift (buffers). Identity unless built with :meth:`maze`."""

    scale: Tensor  # buffers, [obs_dim]
    shift: Tensor

    def __init__(self, obs_dim: int) -> None:
        super().__init__()
        self.register_buffer("scale", torch.ones(obs_dim))
        self.register_buffer("shift", torch.zeros(obs_dim))
        self.enabled = False

    @classmethod
    def maze(cls) -> ObsNormalizer:
        """[x, y, vx, vy] -> [x/40 - 0.5, y/40 - 0.5, vx/10, vy/10] (algorithm.md §6.4)."""
        n = cls(4)
        n.scale.copy_(torch.tensor([1 / MAZE_POSITION_SCALE] * 2 + [1 / MAZE_VELOCITY_SCALE] * 2))
        n.shift.copy_(torch.tensor([-0.5, -0.5, 0.0, 0.0]))
        n.enabled = True
        return n

    def forward(self, obs: Tensor) -> Tensor:
        """obs [..., obs_dim] -> [..., obs_dim]."""
        return torch.addcmul(self.shift, obs, self.scale) if self.enabled else obs


class StateEncoder(nn.Module):
    """E: preprocessed s [..., obs_dim] -> embedding [..., d_h] (MLP, no output activation)."""

    def __init__(
        self, obs_dim: int, embed_dim: int, hidden_dim: int, num_layers: int, activation: str,
        *, generator: torch.Generator,
    ) -> None:  # fmt: skip
        super().__init__()
        self.mlp = MLP(obs_dim, embed_dim, hidden_dim, num_layers, activation, generator=generator)

    def forward(self, obs: Tensor) -> Tensor:
        return self.mlp(obs)


class SkillDynamics(nn.Module):
    """D: [h; z] -> h' [..., d_h]. Deterministic, not residual, no reward output."""

    def __init__(
        self, embed_dim: int, skill_dim: int, hidden_dim: int, num_layers: int, activation: str,
        *, generator: torch.Generator,
    ) -> None:  # fmt: skip
        super().__init__()
        self.mlp = MLP(
            embed_dim + skill_dim, embed_dim, hidden_dim, num_layers, activation,
            generator=generator,
        )  # fmt: skip

    def forward(self, h: Tensor, z: Tensor) -> Tensor:
        """h [..., d_h], z [..., Z] -> [..., d_h]."""
        return self.mlp(torch.cat([h, z], dim=-1))


class ObsDecoder(nn.Module):
    """O: h [..., d_h] -> Normal(mu, sigma) over the (preprocessed) observation.

    MLP(d_h -> 2*obs_dim); sigma = 0.7*(tanh(raw) + 1) + 0.1, in (0.1, 1.5).
    """

    def __init__(
        self, embed_dim: int, obs_dim: int, hidden_dim: int, num_layers: int, activation: str,
        *, generator: torch.Generator,
    ) -> None:  # fmt: skip
        super().__init__()
        self.mlp = MLP(
            embed_dim, 2 * obs_dim, hidden_dim, num_layers, activation, generator=generator
        )

    def forward(self, h: Tensor) -> tuple[Tensor, Tensor]:
        """h [..., d_h] -> (mean, std), each [..., obs_dim]."""
        mean, raw = self.mlp(h).chunk(2, dim=-1)
        return mean, 0.7 * (torch.tanh(raw) + 1.0) + 0.1

    def log_prob(self, h: Tensor, obs: Tensor) -> Tensor:
        """log N(obs; O(h)) summed over obs dims: [...]."""
        mean, std = self(h)
        u = (obs - mean) / std
        return (-0.5 * u.square() - torch.log(std) - _HALF_LOG_2PI).sum(-1)


class WorldModel(nn.Module):
    """The HL model psi = (E, D, R, Q); its EMA copy is the target E^- (same class).

    ``steps_per_skill``: calls of D per skill step, 1 for skill dynamics (``model.dynamics:
    skill``), H for single-step dynamics (``single_step``, algorithm.md §10).
    """

    def __init__(
        self,
        encoder: StateEncoder,
        dynamics: SkillDynamics,
        reward: Critic,
        critic: Critic,
        *,
        steps_per_skill: int = 1,
    ) -> None:
        super().__init__()
        if steps_per_skill < 1:
            raise ValueError(f"steps_per_skill must be >= 1 (got {steps_per_skill})")
        self.encoder, self.dynamics, self.reward, self.critic = encoder, dynamics, reward, critic
        self.steps_per_skill = steps_per_skill

    def encode(self, obs: Tensor) -> Tensor:
        """preprocessed s [..., obs_dim] -> h [..., d_h]."""
        return self.encoder(obs)

    def next(self, h: Tensor, z: Tensor) -> Tensor:
        """One skill step h_{t+1} from h_t [..., d_h] and z_t [..., Z]: [..., d_h].

        Skill dynamics: D(h_t, z_t), one call. Single-step dynamics (§10): H calls
        h_{k+1} = D(h_k, z_t) with the same skill, h_{t+1} = the last.
        """
        if self.steps_per_skill == 1:
            return self.dynamics(h, z)
        for _ in range(self.steps_per_skill):
            h = self.dynamics(h, z)
        return h

    def primitive_rollout(self, h: Tensor, skills: Tensor) -> Tensor:
        """Every state of the rollout through ``skills`` [B, N, Z] from h [B, d_h]:
        [B, N * steps_per_skill, d_h], entry k = h^_{k+1} (single-step dynamics: one per
        primitive step, h^_{k+1} = D(h^_k, z_{k // H}); skill dynamics: one per skill)."""
        out = []
        for t in range(skills.shape[1]):
            z = skills[:, t]
            for _ in range(self.steps_per_skill):
                h = self.dynamics(h, z)
                out.append(h)
        return torch.stack(out, dim=1)

    def predict_reward(self, h: Tensor, z: Tensor) -> Tensor:
        """R(h, z): [...] (the summed H-step skill reward)."""
        return self.reward(torch.cat([h, z], dim=-1))[0]

    def Q(self, h: Tensor, z: Tensor) -> Tensor:  # noqa: N802 (the paper's name)
        """(Q1, Q2)(h, z): [2, ...]."""
        return self.critic(torch.cat([h, z], dim=-1))


@torch.no_grad()
def soft_update_(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target <- (1 - tau) * target + tau * online, parameter by parameter (Algorithm 1 l.6)."""
    t_params: list[Tensor] = list(target.parameters())
    o_params: list[Tensor] = list(online.parameters())
    if len(t_params) != len(o_params):
        raise ValueError("target and online modules have different parameters")
    torch._foreach_lerp_(t_params, o_params, tau)


class SkiMoModel(nn.Module):
    """All SkiMo networks (algorithm.md §1.2). Build with :func:`build_model`.

    Inputs of the ``encode*`` methods are raw observations [..., obs_dim]; they preprocess.
    """

    def __init__(
        self,
        config: ModelConfig,
        normalizer: ObsNormalizer,
        world: WorldModel,
        decoder: ObsDecoder,
        prior: SkillPrior,
        ll_encoder: StateEncoder | None,
        ll_policy: LowLevelPolicy,
        skill_encoder: SkillEncoderMLP | SkillEncoderLSTM,
        open_loop: OpenLoopDecoder | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        self.skill_horizon = config.skill_horizon
        self.skill_dim = config.skill_dim
        self.normalizer = normalizer
        self.world = world
        self.target = copy.deepcopy(world)  # psi^- <- psi (Algorithm 1 l.2)
        self.target.requires_grad_(False)
        self.decoder = decoder
        self.prior = prior
        self.shared_ll_encoder = ll_encoder is None
        self.ll_encoder = world.encoder if ll_encoder is None else ll_encoder  # alias if shared
        self.ll_policy = ll_policy
        self.skill_encoder = skill_encoder
        # model.skill_decoder open_loop (SPiRL's original skills): the actions come from z alone
        self.open_loop = open_loop
        self.critic_on_observation = False  # True after install_observation_critic (SAC)

    def install_observation_critic(self, critic: Critic) -> None:
        """SkiMo + SAC (algorithm.md §10): Q reads [preprocess(s); z] instead of [h; z].

        ``critic`` (from :func:`build_observation_critic`) becomes Q; the target's Q^- starts as
        a frozen copy of it (the pretrained Q is never trained in pre-training, §2.4, so
        nothing learnt is dropped).
        """
        self.world.critic = critic
        self.target.critic = copy.deepcopy(critic).requires_grad_(False)
        self.critic_on_observation = True

    # -- encoders (preprocess first) -------------------------------------------------------
    def preprocess(self, obs: Tensor) -> Tensor:
        """Maze normalisation (or identity): [..., obs_dim] -> [..., obs_dim]."""
        return self.normalizer(obs)

    def encode(self, obs: Tensor) -> Tensor:
        """h = E_psi(preprocess(s)): [..., d_h]."""
        return self.world.encode(self.preprocess(obs))

    @torch.no_grad()
    def encode_target(self, obs: Tensor) -> Tensor:
        """h^- = E^-(preprocess(s)), no gradient: [..., d_h]."""
        return self.target.encode(self.preprocess(obs))

    def encode_ll(self, obs: Tensor) -> Tensor:
        """e = E^L(preprocess(s)): [..., d_h]."""
        return self.ll_encoder(self.preprocess(obs))

    # -- heads -------------------------------------------------------------------------------
    def skill_posterior(self, actions: Tensor, embeds: Tensor) -> TanhNormal:
        """q(z | a_{0:H}, e_{0:H}): actions [..., H, A], embeds [..., H, d_h] -> [..., Z]."""
        return self.skill_encoder(actions, embeds)

    def skill_prior(self, h: Tensor) -> TanhNormal:
        """p(z | h): h [..., d_h] -> TanhNormal [..., Z]."""
        return self.prior(h)

    def ll_act(self, e: Tensor, z: Tensor) -> Tensor:
        """pi^L's mode tanh(mu): e [..., d_h], z [..., Z] -> a [..., A]."""
        return self.ll_policy.act(e, z)

    def skill_action(self, obs: Tensor, z: Tensor, step: int) -> Tensor:
        """The low-level action at step ``step`` (0..H-1) of skill z from raw ``obs`` [1, obs_dim]:
        pi^L's mode on E^L(s) (closed loop), or the open-loop decoder's step ``step``: [1, A]."""
        if self.open_loop is not None:
            return self.open_loop.act(z)[:, step]
        return self.ll_policy.act(self.encode_ll(obs), z)

    def decode(self, h: Tensor) -> tuple[Tensor, Tensor]:
        """O(h) -> (mean, std) over the preprocessed observation."""
        return self.decoder(h)

    # -- target ------------------------------------------------------------------------------
    def soft_update_target(self, tau: float) -> None:
        """E^-, D^-, R^-, Q^- <- (1 - tau) old + tau online."""
        soft_update_(self.target, self.world, tau)

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters by module group (target excluded, shared encoder listed once).

        ``hl_model`` = E_psi, D, R, Q; ``decoder`` = O; ``prior`` = p; ``ll`` = E^L (unless
        shared with E_psi), pi^L, q.
        """
        ll: list[nn.Module] = [self.ll_policy, self.skill_encoder]
        if not self.shared_ll_encoder:
            ll.insert(0, self.ll_encoder)
        if self.open_loop is not None:
            ll.append(self.open_loop)
        return {
            "hl_model": list(self.world.parameters()),
            "decoder": list(self.decoder.parameters()),
            "prior": list(self.prior.parameters()),
            "ll": [p for m in ll for p in m.parameters()],
        }


def build_model(preset: Preset, *, seed: int | None = None) -> SkiMoModel:
    """All SkiMo networks with Table 2 sizes from ``preset`` (never mutated).

    Weights are drawn from ``torch.Generator().manual_seed(seed)`` (default ``preset.seed``) in
    a fixed order, so the same preset and seed give the same weights. Built on the CPU; move
    it with ``.to(device)``.
    """
    m, env = preset.model, preset.env
    g = torch.Generator().manual_seed(preset.seed if seed is None else seed)
    obs, act = env.obs_dim, env.action_dim
    u, dh, z, nl, a = m.hidden_dim, m.state_embed_dim, m.skill_dim, m.num_layers, m.activation
    head = HeadSpec(m.mean_bound, m.log_std_min, m.log_std_max)

    if env.state_normalization:
        if env.kind != "maze" or obs != 4:
            raise ValueError(
                "env.state_normalization is defined only for the 4-D Maze observation "
                f"(got kind={env.kind!r}, obs_dim={obs})"
            )
        normalizer = ObsNormalizer.maze()
    else:
        normalizer = ObsNormalizer(obs)

    world = WorldModel(
        encoder=StateEncoder(obs, dh, u, m.state_encoder_layers, a, generator=g),
        dynamics=SkillDynamics(dh, z, u, nl, a, generator=g),
        reward=Critic(dh + z, u, nl, 1, a, generator=g),
        critic=Critic(dh + z, u, nl, 2, a, generator=g),
        steps_per_skill=m.skill_horizon if m.dynamics == "single_step" else 1,  # §10
    )
    decoder = ObsDecoder(dh, obs, u, m.obs_decoder_layers, a, generator=g)
    prior = SkillPrior(dh, z, u, nl, a, head, generator=g)
    ll_encoder = (
        None
        if m.low_level_encoder == "shared"
        else StateEncoder(obs, dh, u, m.state_encoder_layers, a, generator=g)
    )
    ll_policy = LowLevelPolicy(dh, z, act, u, nl, a, head, generator=g)
    if m.skill_encoder == "mlp":
        skill_encoder: SkillEncoderMLP | SkillEncoderLSTM = SkillEncoderMLP(
            act, m.skill_horizon, dh, z, m.skill_encoder_hidden_dim, nl, a, head, generator=g
        )
    else:
        skill_encoder = SkillEncoderLSTM(act, dh, z, m.skill_encoder_hidden_dim, head, generator=g)
    open_loop = (
        OpenLoopDecoder(z, act, m.skill_horizon, m.skill_encoder_hidden_dim, head, generator=g)
        if m.skill_decoder == "open_loop"
        else None
    )  # drawn last: the closed-loop model's weights are the same with or without the field
    return SkiMoModel(
        m, normalizer, world, decoder, prior, ll_encoder, ll_policy, skill_encoder, open_loop
    )


OBSERVATION_CRITIC_SEED_OFFSET = 7919  # the SAC critic's generator: preset.seed + this


def build_observation_critic(preset: Preset, *, seed: int | None = None) -> Critic:
    """SkiMo + SAC's twin Q (algorithm.md §10): Critic(E=2) on [preprocess(s); z] with the
    preset's sizes (``rl.sac_critic_hidden_dim`` / ``rl.sac_critic_layers`` when set, else the
    model's), freshly initialised from ``torch.Generator().manual_seed(seed)`` (default
    ``preset.seed + OBSERVATION_CRITIC_SEED_OFFSET``). The official code builds it with the
    flat observation as input and drops the pretrained critic's weights."""
    m, rl = preset.model, preset.rl
    s = preset.seed + OBSERVATION_CRITIC_SEED_OFFSET if seed is None else seed
    g = torch.Generator().manual_seed(s)
    width = rl.sac_critic_hidden_dim or m.hidden_dim  # SPiRL: its own critic sizes
    layers = rl.sac_critic_layers or m.num_layers
    return Critic(preset.env.obs_dim + m.skill_dim, width, layers, 2, m.activation, generator=g)
