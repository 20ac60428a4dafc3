"""Dreamer (Hafner et al., ICLR 2020) and SPiRL+Dreamer: the RSSM baselines of Fig. 4.

algorithm.md §10: Dreamer is flat model-based RL on primitive actions (no skills, no prior, no
offline data); SPiRL+Dreamer keeps the frozen SPiRL skills and prior and learns "an RSSM world
model (deter 200, stoch 30) ... online over skill transitions", with a "Dreamer actor-critic
with lambda-returns (lambda = 0.95) over 5 imagined skills, and a fixed alpha = 1e-2 prior KL".
Sizes and rates where §10 is silent: the rolf Dreamer agent the SkiMo authors ran (SkiMo's
``config/algo/spirl_dreamer.yaml``, rolf ``config/algo/dreamer.yaml``), the ``dreamer`` preset
section.

Networks (all on f = [s; h], the RSSM feature, except the encoder):

==============  =====================================================  ==========================
encoder         x = preprocess(o) -> e                                 MLP, ``encoder_hidden`` wide
RSSM            h_t = GRU(act(W [s_{t-1}; a_{t-1}]), h_{t-1})          deterministic ``deter_dim``
                prior p(s_t | h_t), posterior q(s_t | h_t, e_t)        Normal, std softplus + 0.1
decoder         p(x_t | f_t)                                           Normal, std in (0.1, 1.5)
reward          r_t ~ N(R(f_t), 1)                                     MLP, ``units`` wide
actor           pi(a | f) = TanhNormal(5 tanh(m/5), softplus(s + c) + 1e-4), c: std 5 at init
critic          v(f) ~ N(V(f), 1)
==============  =====================================================  ==========================

One update on a batch of windows o_0..o_n, a_0..a_{n-1}, r_0..r_{n-1} (the replay's windows):

* Model. The state of o_0 starts from zeros with a zero previous action, then o_t follows
  a_{t-1}: posteriors and priors from the scan; the loss is kl_scale * max(KL(q || p), free
  nats) + reconstruction NLL of x_t + 0.5 (R(f_t) - r_{t-1})^2 for t >= 1 (the reward of a
  transition arrives with its next observation, Dreamer's convention). Dones are not modelled
  (rolf's ``pcont: false``).
* Actor. From every posterior state (detached), ``imagine_horizon`` steps s_{k+1} ~ p(. |
  h_{k+1}), h_{k+1} = GRU(s_k, a_k), a_k ~ pi(. | sg f_k) (reparameterised, so the return's
  gradient flows back through the model's transitions into earlier actions; the model's own
  parameters are held fixed). lambda-returns G_k over the imagined rewards R(f_k) and values
  V(f_k), bootstrapped with the last value; loss -mean_k gamma^k G_k, plus alpha * KL(pi(. |
  f_t) || p_frozen(. | s_t)) on the batch's real states for the skill hybrid (``use_prior``).
* Critic. 0.5 (V(sg f_k) - sg G_k)^2 weighted by gamma^k.

Three Adams (model, actor, critic), each clipping its own gradient norm at ``rl.grad_clip``.
Acting keeps the RSSM state across an episode: the posterior of each new observation given the
previous state and action; the action is pi's mode in evaluation and a sample plus
N(0, ``expl_noise``^2) noise, clamped to [-1, 1], in training (rolf ``additive_gaussian``).
"""

from __future__ import annotations

import copy
import math
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from skimo_cli.engine.distributions import TanhNormal, mc_kl, standard_normal
from skimo_cli.engine.learner import _adam, retain_freed_cpu_memory
from skimo_cli.engine.nets import MLP
from skimo_cli.engine.rl_losses import FrozenPrior
from skimo_cli.engine.world_model import SkiMoModel, build_model

_ACTOR_STD_BIAS = math.log(math.exp(5.0) - 1.0)  # softplus^-1(5): the actor's std 5 at init
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
DREAMER_SEED_OFFSET = 15_485_863  # the Dreamer networks' generator: preset.seed + this


class State(NamedTuple):
    """An RSSM state: the stochastic part's mean, std and sample [..., stoch] and h [..., deter]."""

    mean: Tensor
    std: Tensor
    stoch: Tensor
    deter: Tensor

    def feat(self) -> Tensor:
        """f = [s; h]: [..., stoch + deter]."""
        return torch.cat([self.stoch, self.deter], dim=-1)

    def detach(self) -> State:
        return State(*(x.detach() for x in self))

    def flatten(self) -> State:
        """[B, T, .] -> [B*T, .]."""
        return State(*(x.reshape(-1, x.shape[-1]) for x in self))


def stack_states(states: list[State], dim: int) -> State:
    return State(*(torch.stack(xs, dim=dim) for xs in zip(*states, strict=True)))


def gaussian_kl(p: State, q: State) -> Tensor:
    """KL(N(p.mean, p.std) || N(q.mean, q.std)) summed over the stochastic dims: [...]."""
    var_ratio = (p.std / q.std).square()
    t = ((p.mean - q.mean) / q.std).square()
    return 0.5 * (var_ratio + t - 1.0 - var_ratio.log()).sum(-1)


class RSSM(nn.Module):
    """The recurrent state-space model: GRU deterministic path, Gaussian stochastic state."""

    def __init__(
        self, embed_dim: int, action_dim: int, stoch: int, deter: int, hidden: int, act: str,
        *, generator: torch.Generator,
    ) -> None:  # fmt: skip
        super().__init__()
        self.stoch_dim, self.deter_dim = stoch, deter
        self.inp = MLP(stoch + action_dim, hidden, hidden, 1, act, generator=generator)
        self.activation = act
        self.cell = nn.GRUCell(hidden, deter)
        with torch.no_grad():  # the GRU's weights from the explicit generator too
            for p in self.cell.parameters():
                bound = 1.0 / math.sqrt(deter)
                p.copy_(torch.rand(p.shape, generator=generator) * 2 * bound - bound)
        self.prior_net = MLP(deter, 2 * stoch, hidden, 2, act, generator=generator)
        self.post_net = MLP(deter + embed_dim, 2 * stoch, hidden, 2, act, generator=generator)

    def initial(self, batch: int, like: Tensor) -> State:
        z = like.new_zeros(batch, self.stoch_dim)
        return State(z, z, z, like.new_zeros(batch, self.deter_dim))

    def _state(self, raw: Tensor, deter: Tensor, generator: torch.Generator) -> State:
        mean, s = raw.chunk(2, dim=-1)
        std = F.softplus(s) + 0.1
        stoch = mean + std * standard_normal(mean.shape, generator, mean)  # rsample
        return State(mean, std, stoch, deter)

    def _deter(self, prev: State, action: Tensor) -> Tensor:
        x = self.inp(torch.cat([prev.stoch, action], dim=-1))
        x = F.elu(x) if self.activation == "elu" else getattr(F, self.activation)(x)
        return self.cell(x, prev.deter)

    def imagine_step(self, prev: State, action: Tensor, generator: torch.Generator) -> State:
        """The prior p(s_t | h_t), h_t = GRU(prev, a_{t-1})."""
        deter = self._deter(prev, action)
        return self._state(self.prior_net(deter), deter, generator)

    def observe_step(
        self, prev: State, action: Tensor, embed: Tensor, generator: torch.Generator
    ) -> tuple[State, State]:
        """(posterior q(s_t | h_t, e_t), prior p(s_t | h_t)) after a_{t-1}."""
        deter = self._deter(prev, action)
        prior = self._state(self.prior_net(deter), deter, generator)
        post = self._state(self.post_net(torch.cat([deter, embed], dim=-1)), deter, generator)
        return post, prior

    def observe(
        self, embed: Tensor, prev_actions: Tensor, generator: torch.Generator
    ) -> tuple[State, State]:
        """embed [B, T, E], prev_actions [B, T, A] (a_{t-1} for o_t) -> posts, priors [B, T, .]."""
        state = self.initial(embed.shape[0], embed)
        posts, priors = [], []
        for t in range(embed.shape[1]):
            post, prior = self.observe_step(state, prev_actions[:, t], embed[:, t], generator)
            posts.append(post)
            priors.append(prior)
            state = post
        return stack_states(posts, 1), stack_states(priors, 1)


class Actor(nn.Module):
    """pi(a | f) = TanhNormal(5 tanh(m / 5), softplus(s + softplus^-1(5)) + 1e-4)."""

    def __init__(self, feat: int, action_dim: int, units: int, act: str, *, generator) -> None:
        super().__init__()
        self.mlp = MLP(feat, 2 * action_dim, units, 5, act, generator=generator)

    def forward(self, f: Tensor) -> TanhNormal:
        m, s = self.mlp(f).chunk(2, dim=-1)
        return TanhNormal(5.0 * torch.tanh(m / 5.0), F.softplus(s + _ACTOR_STD_BIAS) + 1e-4)


class DreamerNets(nn.Module):
    """Encoder, RSSM, decoder, reward (the world model), actor and critic."""

    def __init__(self, preset: Any, action_dim: int, generator: torch.Generator) -> None:
        super().__init__()
        d, obs, act = preset.dreamer, preset.env.obs_dim, preset.model.activation
        feat = d.stoch_dim + d.deter_dim
        self.encoder = MLP(obs, d.embed_dim, d.encoder_hidden, 3, act, generator=generator)
        self.rssm = RSSM(d.embed_dim, action_dim, d.stoch_dim, d.deter_dim, d.deter_dim, act,
                         generator=generator)  # fmt: skip
        self.decoder = MLP(feat, 2 * obs, d.encoder_hidden, 3, act, generator=generator)
        self.reward = MLP(feat, 1, d.units, 3, act, generator=generator)
        self.actor = Actor(feat, action_dim, d.units, act, generator=generator)
        self.critic = MLP(feat, 1, d.units, 4, act, generator=generator)

    def world_modules(self) -> list[nn.Module]:
        return [self.encoder, self.rssm, self.decoder, self.reward]

    def decoder_nll(self, f: Tensor, x: Tensor) -> Tensor:
        """-log N(x; O(f)) summed over the observation dims: [...]."""
        mean, raw = self.decoder(f).chunk(2, dim=-1)
        std = 0.7 * (torch.tanh(raw) + 1.0) + 0.1
        return (0.5 * ((x - mean) / std).square() + std.log() + _HALF_LOG_2PI).sum(-1)


def lambda_returns(
    rewards: Tensor, values: Tensor, bootstrap: Tensor, gamma: float, lam: float
) -> Tensor:
    """G_k = r_k + gamma ((1 - lam) v_{k+1} + lam G_{k+1}), G_K = bootstrap: [K, M] each."""
    next_values = torch.cat([values[1:], bootstrap[None]], dim=0)
    inputs = rewards + gamma * (1.0 - lam) * next_values
    out, g = [], bootstrap
    for k in range(rewards.shape[0] - 1, -1, -1):
        g = inputs[k] + gamma * lam * g
        out.append(g)
    return torch.stack(out[::-1], dim=0)


class DreamerLearner:
    """Dreamer's updates (module docstring); the skill hybrid's frozen skills and prior with it.

    ``model`` is the SkiMoModel of the pre-training (its low-level policy decodes skills; the
    flat method's is an unused fresh one) and ``frozen`` the frozen prior, as in RLLearner.
    """

    def __init__(
        self, model: SkiMoModel, frozen: FrozenPrior, preset: Any, device: torch.device | str
    ) -> None:
        self.device = torch.device(device)
        if self.device.type == "cpu":
            retain_freed_cpu_memory()
        self.preset, self.cfg, self.dcfg = preset, preset.rl, preset.dreamer
        self.model = model.to(self.device).requires_grad_(False)
        self.frozen = frozen.to(self.device).requires_grad_(False)
        g = torch.Generator().manual_seed(preset.seed + DREAMER_SEED_OFFSET)
        self.nets = DreamerNets(preset, preset.model.skill_dim, g).to(self.device)
        self.window = self.dcfg.sequence_length - 1  # transitions per replay window
        d = self.dcfg
        eps = preset.pretrain.adam_eps
        self.param_sets = {
            "model": [p for m in self.nets.world_modules() for p in m.parameters()],
            "actor": list(self.nets.actor.parameters()),
            "critic": list(self.nets.critic.parameters()),
        }
        lrs = {"model": d.model_lr, "actor": d.actor_lr, "critic": d.critic_lr}
        self.optimizers = {
            k: _adam(ps, lrs[k], eps, self.device) for k, ps in self.param_sets.items()
        }
        self.grad_clip = (
            preset.pretrain.grad_clip if self.cfg.grad_clip is None else self.cfg.grad_clip
        )
        self.num_updates = 0

    @classmethod
    def from_pretrained(
        cls, checkpoint: dict[str, Any], preset: Any, device: torch.device | str = "cpu"
    ) -> DreamerLearner:
        """The skills and prior of a pre-training payload (or a scratch payload) + fresh Dreamer."""
        from skimo_cli.engine.rl_learner import _load_model_state, check_checkpoint_preset

        source = str(checkpoint.get("path", "checkpoint"))
        check_checkpoint_preset(checkpoint.get("preset"), preset, source)
        model = build_model(preset)
        _load_model_state(model, checkpoint["state"]["model"], source)
        frozen = FrozenPrior(copy.deepcopy(model.world.encoder), copy.deepcopy(model.prior))
        return cls(model, frozen, preset, device)

    # -- the policy --------------------------------------------------------------------------
    @property
    def policy(self) -> Actor:
        return self.nets.actor

    # -- one update --------------------------------------------------------------------------
    def _step(self, name: str, loss: Tensor) -> Tensor:
        self.optimizers[name].zero_grad(set_to_none=True)
        loss.backward()
        params = [p for p in self.param_sets[name] if p.grad is not None]
        norm = torch.nn.utils.clip_grad_norm_(params, self.grad_clip, foreach=True)
        self.optimizers[name].step()
        return norm.detach()

    def update(self, batch: dict[str, Tensor], generator: torch.Generator) -> dict[str, float]:
        return {k: float(v) for k, v in self.update_tensors(batch, generator).items()}

    def update_tensors(
        self, batch: dict[str, Tensor], generator: torch.Generator
    ) -> dict[str, Tensor]:
        """One update on ``obs`` [B, n+1, obs_dim], ``skills`` [B, n, A], ``rewards`` [B, n]:
        model, actor, critic steps (module docstring); metrics as detached device tensors."""
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        nets, d, cfg = self.nets, self.dcfg, self.cfg
        x = self.model.preprocess(batch["obs"])  # [B, n+1, od]
        actions, rewards = batch["skills"], batch["rewards"]
        b = x.shape[0]
        prev_a = torch.cat([actions.new_zeros(b, 1, actions.shape[-1]), actions], dim=1)

        # -- world model: KL (free nats), reconstruction, reward (o_t carries r_{t-1})
        posts, priors = nets.rssm.observe(nets.encoder(x), prev_a, generator)
        f = posts.feat()  # [B, n+1, F]
        kl = gaussian_kl(posts, priors).mean()
        recon = nets.decoder_nll(f, x).mean()
        reward_err = 0.5 * (nets.reward(f[:, 1:]).squeeze(-1) - rewards).square().mean()
        model_loss = d.kl_scale * kl.clamp(min=d.free_nats) + recon + reward_err
        out = {"model/loss": model_loss.detach(), "model/kl": kl.detach(),
               "model/recon": recon.detach(), "model/reward": reward_err.detach()}  # fmt: skip
        out["grad_norm/model"] = self._step("model", model_loss)

        # -- actor: lambda-returns of imagined rollouts from every posterior state
        world = nets.world_modules()
        for m in world + [nets.critic]:
            m.requires_grad_(False)
        try:
            state = posts.detach().flatten()  # M = B (n+1) starts
            feats = []
            for _ in range(d.imagine_horizon):
                a = nets.actor(state.feat().detach()).rsample(generator)
                state = nets.rssm.imagine_step(state, a, generator)
                feats.append(state.feat())
            fk = torch.stack(feats, dim=0)  # [K, M, F]
            r_hat = nets.reward(fk).squeeze(-1)
            v_hat = nets.critic(fk).squeeze(-1)
            returns = lambda_returns(r_hat[:-1], v_hat[:-1], v_hat[-1], cfg.gamma, d.lambda_)
            weights = cfg.gamma ** torch.arange(returns.shape[0], device=fk.device, dtype=fk.dtype)
            actor_loss = -(weights[:, None] * returns).mean()
            if cfg.use_prior:  # SPiRL+Dreamer: alpha KL(pi || p_frozen) on the real states
                pi = nets.actor(f.detach())
                h_prior = self.frozen.encode(x)
                kl_prior = mc_kl(pi, self.frozen(h_prior), self.model.config.kl_samples,
                                 generator, max_divergence=self.model.config.max_divergence)  # fmt: skip
                actor_loss = actor_loss + cfg.alpha * kl_prior.mean()
                out["actor/kl"] = kl_prior.mean().detach()
        finally:
            for m in world + [nets.critic]:
                m.requires_grad_(True)
        out["actor/loss"] = actor_loss.detach()
        out["actor/return"] = returns.mean().detach()
        out["grad_norm/actor"] = self._step("actor", actor_loss)

        # -- critic: regress V(sg f_k) on sg G_k
        v = nets.critic(fk[:-1].detach()).squeeze(-1)
        critic_loss = (weights[:, None] * 0.5 * (v - returns.detach()).square()).mean()
        out["critic/loss"] = critic_loss.detach()
        out["critic/value"] = v.mean().detach()
        out["grad_norm/critic"] = self._step("critic", critic_loss)
        self.num_updates += 1
        return out

    # -- checkpoints -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "dreamer": self.nets.state_dict(),
            "frozen_prior": self.frozen.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.nets.load_state_dict(state["dreamer"])
        self.frozen.load_state_dict(state["frozen_prior"])
        for k, o in self.optimizers.items():
            o.load_state_dict(state["optimizers"][k])
        self.num_updates = int(state["num_updates"])


class Carry(NamedTuple):
    """What acting carries from one high-level step to the next within an episode."""

    state: State
    action: Tensor  # [1, A]


class DreamerAgent:
    """Acting with Dreamer: filter the RSSM state, act with the actor (module docstring)."""

    recurrent = True  # the loops pass the carry (the ``prev_mean`` slot) at every step

    def __init__(self, learner: DreamerLearner, preset: Any, device: torch.device) -> None:
        self.learner, self.preset, self.device = learner, preset, device
        self.model, self.nets, self.rl = learner.model, learner.nets, preset.rl
        self.primitive = preset.model.low_level == "primitive"

    def _obs(self, obs: np.ndarray) -> Tensor:
        return torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)[None]

    @torch.no_grad()
    def choose_skill(
        self,
        obs: np.ndarray,
        *,
        env_step: int,
        schedule_step: int,
        prev_mean: Carry | None,
        explore: bool,
        generator: torch.Generator,
    ) -> tuple[Tensor, Carry, dict[str, Any]]:
        """Action / skill z [A] for ``obs``, the carry for the next call, no plan stats."""
        del schedule_step
        nets = self.nets
        x = self.model.preprocess(self._obs(obs))
        if prev_mean is None:
            state = nets.rssm.initial(1, x)
            last = x.new_zeros(1, self.preset.model.skill_dim)
        else:
            state, last = prev_mean
        state, _ = nets.rssm.observe_step(state, last, nets.encoder(x), generator)
        if explore and env_step < self.rl.warmup_steps:
            if self.rl.warmup_policy == "uniform":
                u = torch.rand(last.shape, generator=generator, device=generator.device)
                z = (2.0 * u - 1.0).to(self.device)
            elif self.rl.warmup_policy == "prior":
                z = self.learner.frozen(self.learner.frozen.encode(x)).rsample(generator)
            else:
                z = nets.actor(state.feat()).rsample(generator)
        else:
            dist = nets.actor(state.feat())
            if explore:
                noise = standard_normal(dist.loc.shape, generator, dist.loc)
                z = (dist.rsample(generator) + self.preset.dreamer.expl_noise * noise).clamp(-1, 1)
            else:
                z = dist.mode
        return z[0], Carry(state, z), {}

    @torch.no_grad()
    def act(self, obs: np.ndarray, z: Tensor, step: int = 0) -> np.ndarray:
        """The primitive action: z itself (flat Dreamer) or the frozen skill decoder's mode at
        step ``step`` of the skill."""
        if self.primitive:
            return z.clamp(-1.0, 1.0).cpu().numpy().astype(np.float32)
        return self.model.skill_action(self._obs(obs), z[None], step)[0].cpu().numpy()

    @torch.no_grad()
    def dream(self, carry: Carry, steps: int, generator: torch.Generator) -> np.ndarray:
        """Decoded states of an imagined rollout of the actor's modes from ``carry``'s state:
        [steps + 1, obs_dim] in raw units (the MCAP logs' imagined trajectory)."""
        state, nets = carry.state, self.nets
        feats = [state.feat()]
        for _ in range(steps):
            state = nets.rssm.imagine_step(state, nets.actor(state.feat()).mode, generator)
            feats.append(state.feat())
        mean, _ = nets.decoder(torch.cat(feats, dim=0)).chunk(2, dim=-1)
        norm = self.model.normalizer
        out = (mean - norm.shift) / norm.scale if norm.enabled else mean
        return out.cpu().numpy()
