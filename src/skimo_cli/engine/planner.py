"""CEM planning in skill space (Algorithm 2; algorithm.md §4) and its schedules.

:func:`cem_plan` is a pure function of (model, h_0, warm-start mean, schedule, config, gamma,
generator): no global RNG, no attribute writes, no environment, no gradient. The horizon and
std schedules are computed by the caller with :func:`planning_schedule` and passed in.

One call, step by step (§4 numbering):

1. n = schedule.horizon skills, h_0 = E_psi(s) given.
2. N_pi policy trajectories, generated once: from N_pi copies of h_0, a_j ~ pi_phi(.|h_j)
   (rsample), h_{j+1} = D(h_j, a_j), for j < n. Their rewards and h_n are deterministic given
   the sequences, so they are computed here once and reused by every iteration.
3. mu^0 = 0 (or the previous mean shifted by one skill: ``cfg.warm_start``), sigma^0 =
   ``cfg.init_std``.
4. ``cfg.iterations`` times: (a) N_sample sequences mu + sigma*eps, clamped, next to the N_pi
   policy sequences; (b) G = sum_{j<n} gamma^j R(h_j, a_j) + gamma^n min_i Q_i(h_n, a_n),
   a_n ~ pi_phi(.|h_n) freshly sampled for every candidate on every evaluation; (c) top-k
   elites; (d) w = softmax(temperature * G_e); (e) weighted mean and std; (f) mu <- m*mu +
   (1-m)*mu'; (g) sigma bounded per ``cfg.std_schedule``.
5. The returned skill: ``cfg.action_selection`` in training (Algorithm 2 line 8 or the official
   elite draw), ``cfg.eval_selection`` in evaluation (an elite, as the official code, or mu_0).

Random draws, in order, all from ``generator`` (drawn on its device, then moved): the N_pi
policy samples, [N_pi, Z] per step; per iteration the Gaussian noise [n, Z, N_sample] and the
terminal policy noise [C, Z] (C = N_sample + N_pi); then the final selection's draws. Both
evaluators below draw exactly these, so a plan depends only on the generator state.

Layout: candidate sequences are ``actions [n, Z, C]``, the candidate index last (Gaussian
samples first, then the policy trajectories).

Two evaluators compute the returns of step 4b: ``_PlainEvaluator`` through the four callables
of a :class:`PlannerModel` (any model, e.g. analytic test models), and ``_FusedEvaluator``,
used when the model comes from :meth:`PlannerModel.from_model`, which computes the same values
(to float rounding; tested) from packed copies of the SkiMo modules' weights. The plan is
~11 GFLOP of small matmuls (537 x 128 x 128 per Linear at Maze sizes), and in eager PyTorch the
element-wise passes, bias adds, concatenations and per-op overheads around them cost about as
much as the matmuls. The fused evaluator therefore

* keeps activations feature-major, [features + 1, candidates], with a row of ones under each,
  so every bias is a column of the packed weight [W^T | b] (no bias pass) and each layer writes
  straight into the buffer the next one reads (no ``torch.cat``);
* runs D's and R's first layers as one matmul on their shared input, and their hidden layers
  (and the twin Q heads') as one ``bmm`` each;
* composes D's last, linear layer into the next step's first layer, so the intermediate h_j
  are never formed (h_n is), and uses at step 0 that all candidates share h_0;
* computes LayerNorm from centred first-layer weights (the matmul yields x - mean x); ELU and
  LayerNorm + tanh run as one native pass each (``engine/native.py``; without the native
  kernels, ELU is three in-place PyTorch passes, clamp(x, 0, e^x - 1));
* pads the terminal's C columns to a multiple of 16 (MKL's faster shapes);
* evaluates the policy trajectories' D and R once per plan (step 2), not per iteration.

Single-step dynamics (``model.dynamics: single_step``, algorithm.md §10): a skill step is H
calls of the one-step D with the same skill, so a plan makes H*n calls of D per candidate
(H*N model calls in planning and value rollouts). The plain evaluator gets this from
``WorldModel.next``; the fused one runs, after the merged D/R step at each skill boundary,
H - 1 more D-only steps (D's last layer again composed into the next first layer). R, Q and
pi still read the skill-boundary states.

The packed weights are copies of the live parameters, re-made whenever a parameter's value has
changed since the last plan (checked by value: ~0.45 ms against ~1.9 ms of packing at Maze
sizes), and the evaluator's buffers are kept from one plan to the next, so a ``PlannerModel``
is built once and reused across updates (one plan at a time). Nothing inside the iterations
synchronises with the host: no ``.item()``, no branching on tensor values, no ``.cpu()``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol, cast

import torch
from torch import Tensor

from skimo_cli.engine import native
from skimo_cli.engine.device import fused_enabled
from skimo_cli.engine.distributions import TanhNormal, standard_normal
from skimo_cli.engine.nets import MLP, Critic, EnsembleLinear, Linear
from skimo_cli.engine.skills import SkillPrior
from skimo_cli.engine.world_model import SkiMoModel
from skimo_cli.presets.schema import CEMConfig, RLConfig

__all__ = [
    "PlanSchedule",
    "PlannerModel",
    "SkiMoHeads",
    "cem_plan",
    "cem_update",
    "linear_decay",
    "planning_schedule",
    "warm_start_mean",
]

LN_EPS = 1e-5  # nn.functional.layer_norm's default, as in the Critic heads

# ------------------------------------------------------------------------------------------------
# Schedules (§4.1, §4.4g)


def linear_decay(start: float, end: float, steps: int, step: float) -> float:
    """LinearDecay(start -> end, steps)(step) = start + (end - start) * clip(step/steps, 0, 1)."""
    if steps <= 0:
        raise ValueError(f"steps must be > 0 (got {steps})")
    frac = min(max(step / steps, 0.0), 1.0)
    return start + (end - start) * frac


@dataclass(frozen=True)
class PlanSchedule:
    """What the caller's env step decides for one plan: n (skills) and the std bound."""

    horizon: int
    std_bound: float


def planning_schedule(cem_cfg: CEMConfig, rl_cfg: RLConfig, env_step: int) -> PlanSchedule:
    """n = floor(LinearDecay(1 -> N, horizon_decay_steps)(env_step)) and the std schedule
    LinearDecay(max_std -> min_std, std_decay_steps)(env_step) (§4.1, §4.4g).

    n is computed in integers, 1 + floor((N - 1) * clip(env_step, 0, T) / T), which is the
    floor of the real-valued schedule exactly (no float rounding at the integer crossings).
    """
    big_n, t = rl_cfg.planning_horizon, cem_cfg.horizon_decay_steps
    step = min(max(int(env_step), 0), t)
    horizon = 1 + ((big_n - 1) * step) // t
    std = linear_decay(cem_cfg.max_std, cem_cfg.min_std, cem_cfg.std_decay_steps, env_step)
    return PlanSchedule(horizon=horizon, std_bound=std)


def std_bounds(cfg: CEMConfig, schedule: PlanSchedule) -> tuple[float, float]:
    """(lower, upper) clamp of sigma: 'upper_bound' [min_std, schedule] (paper reading),
    'lower_bound' [schedule, std_clamp_max] (official code, §8 #11)."""
    if cfg.std_schedule == "upper_bound":
        return cfg.min_std, schedule.std_bound
    return schedule.std_bound, cfg.std_clamp_max


# ------------------------------------------------------------------------------------------------
# The model as the planner sees it


class _Model(Protocol):
    """What :func:`cem_plan` reads (read-only); :class:`PlannerModel` is the implementation."""

    @property
    def next(self) -> Callable[[Tensor, Tensor], Tensor]: ...

    @property
    def reward(self) -> Callable[[Tensor, Tensor], Tensor]: ...

    @property
    def q_min(self) -> Callable[[Tensor, Tensor], Tensor]: ...

    @property
    def policy(self) -> Callable[[Tensor], TanhNormal]: ...

    @property
    def skill_dim(self) -> int: ...


@dataclass(frozen=True)
class SkiMoHeads:
    """References to the SkiMo modules the fused evaluator reads (live weights, never written).

    ``dynamics`` is D's MLP, ``reward`` / ``critic`` the R (E=1) and twin-Q (E=2) Critic
    blocks, ``policy`` the task policy (a SkillPrior: ``.mlp`` + Gaussian ``.head``),
    ``activation`` the Critic heads' hidden activation (``ModelConfig.activation``),
    ``steps_per_skill`` the calls of D per skill step (H for single-step dynamics, else 1).
    """

    dynamics: MLP
    reward: Critic
    critic: Critic
    policy: SkillPrior
    activation: str
    steps_per_skill: int = 1
    # the fused evaluator's packed weights and the parameter values they were made from (_packed)
    cache: dict = field(default_factory=dict, compare=False, repr=False)

    def linears(
        self,
    ) -> tuple[list[Linear], list[EnsembleLinear], list[EnsembleLinear], list[Linear]]:
        """The Linear layers of D, R (after its first), Q (after its first) and pi, typed."""
        return (
            cast(list[Linear], list(self.dynamics.layers)),
            cast(list[EnsembleLinear], list(self.reward.layers)),
            cast(list[EnsembleLinear], list(self.critic.layers)),
            cast(list[Linear], list(self.policy.mlp.layers)),
        )


@dataclass(frozen=True)
class PlannerModel:
    """The four model functions of Algorithm 2 (shapes over any leading dims ``...``).

    next(h [..., d_h], z [..., Z]) -> h' [..., d_h]   D_psi
    reward(h, z) -> [...]                             R_phi
    q_min(h, z) -> [...]                              min(Q_1, Q_2)
    policy(h [..., d_h]) -> TanhNormal [..., Z]       pi_phi
    ``fused``: the SkiMo modules behind them, for the fast evaluator (None: use the callables).
    """

    next: Callable[[Tensor, Tensor], Tensor]
    reward: Callable[[Tensor, Tensor], Tensor]
    q_min: Callable[[Tensor, Tensor], Tensor]
    policy: Callable[[Tensor], TanhNormal]
    skill_dim: int
    fused: SkiMoHeads | None = None

    @classmethod
    def from_model(
        cls, model: SkiMoModel, policy: torch.nn.Module, *, fused: bool = True
    ) -> PlannerModel:
        """From a ``SkiMoModel`` (online world model psi) and the task policy pi_phi.

        ``fused=False`` (or a model the fused evaluator does not cover: silu, unequal layer
        counts, a policy that is not an MLP + Gaussian head) plans through the callables only.
        """
        if model.critic_on_observation:
            raise ValueError(
                "the planner needs the latent critic Q(h, z), but this model's critic reads "
                "observations (SkiMo + SAC, rl.sac: it acts with its policy)"
            )
        world = model.world
        act = model.config.activation
        pol = cast(SkillPrior, policy)  # checked by _fusable
        heads = SkiMoHeads(
            world.dynamics.mlp, world.reward, world.critic, pol, act, world.steps_per_skill
        )
        return cls(
            next=world.next,
            reward=world.predict_reward,
            q_min=lambda h, z: world.Q(h, z).min(0).values,
            policy=policy,
            skill_dim=model.skill_dim,
            fused=heads if fused and fused_enabled() and _fusable(heads) else None,
        )


# ------------------------------------------------------------------------------------------------
# Warm start and the CEM update (pure tensor functions)


def warm_start_mean(prev_mean: Tensor | None, horizon: int, skill_dim: int, like: Tensor) -> Tensor:
    """mu^0 [n, Z] (§4.3): prev_mean [n, Z] shifted by one skill (rows 1..n-1 -> 0..n-2, last
    row 0) when its length equals n; zeros otherwise (no previous mean, or n changed)."""
    mean = like.new_zeros(horizon, skill_dim)
    if prev_mean is not None and tuple(prev_mean.shape) == (horizon, skill_dim) and horizon > 1:
        mean[:-1] = prev_mean[1:].to(mean)
    return mean


def cem_update(
    actions: Tensor,
    returns: Tensor,
    mean: Tensor,
    *,
    num_elites: int,
    temperature: float,
    momentum: float,
    std_min: float,
    std_max: float,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """One refit (§4.4c-g). actions [n, Z, C], returns [C], mean [n, Z] (the old mean).

    Returns (mean [n, Z], std [n, Z], elite_idx [k], elite_returns [k] (descending),
    weights [k]): w = softmax(temperature * G_e), mu' = sum_e w_e a_e,
    sigma' = sqrt(sum_e w_e (a_e - mu')^2), mu = momentum*mean + (1 - momentum)*mu',
    sigma = clamp(sigma', std_min, std_max).
    """
    elite_returns, elite_idx = torch.topk(returns, num_elites)  # (c) top-k
    elites = actions.index_select(-1, elite_idx)  # [n, Z, k]
    w = torch.softmax(temperature * elite_returns, 0)  # (d) = exp(tau (G_e - max G)) / sum
    mu = (elites * w).sum(-1)  # (e) [n, Z]
    sigma = ((elites - mu[..., None]).square() * w).sum(-1).sqrt()
    new_mean = torch.lerp(mu, mean, momentum)  # (f) m*mu_old + (1-m)*mu'
    new_std = sigma.clamp(std_min, std_max)  # (g)
    return new_mean, new_std, elite_idx, elite_returns, w


# ------------------------------------------------------------------------------------------------
# The plan


@torch.no_grad()
def cem_plan(
    model_fns: _Model,
    h0: Tensor,
    prev_mean: Tensor | None,
    schedule: PlanSchedule,
    cfg: CEMConfig,
    gamma: float,
    generator: torch.Generator,
    *,
    explore: bool,
) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
    """Plan one skill with CEM (Algorithm 2 / §4).

    Args:
        model_fns: a :class:`PlannerModel` (or anything with its fields).
        h0: E_psi(s) [d_h] (a leading 1 is accepted).
        prev_mean: the previous call's mean [n', Z] (warm start when ``cfg.warm_start`` and
            n' = n), or None.
        schedule: horizon n and std bound, from :func:`planning_schedule`.
        cfg, gamma: ``preset.cem`` and ``preset.rl.gamma``.
        generator: the only source of randomness.
        explore: training (True) or evaluation (False): with 'gaussian' selection evaluation
            returns mu_0 itself; with 'elite' it adds no sigma_0 noise.

    Returns:
        skill [Z], mean [n, Z] (the next call's warm start) and stats, all tensors (no sync):
        ``elite_return_mean`` [], ``return_max`` [], ``std_mean`` [] (final sigma),
        ``elite_actions`` [k, n, Z], ``elite_returns`` [k] (descending), ``elite_weights`` [k].
    """
    n, z_dim = schedule.horizon, model_fns.skill_dim
    if n < 1:
        raise ValueError(f"schedule.horizon must be >= 1 (got {n})")
    h0 = h0.reshape(-1)
    s, p = cfg.num_samples, cfg.num_policy_trajs
    c = s + p
    clamp = cfg.clamp
    lo, hi = std_bounds(cfg, schedule)

    heads = getattr(model_fns, "fused", None)
    evaluator: _Evaluator
    if heads is not None and s > 0:
        evaluator = _FusedEvaluator.for_plan(heads, h0, n, s, p, gamma)
    else:
        evaluator = _PlainEvaluator(model_fns, h0, n, s, p, gamma)

    # Step 2: the N_pi policy trajectories, fixed for the whole plan (their rewards and h_n
    # are kept by the evaluator).
    actions = h0.new_empty(n, z_dim, c)  # [n, Z, C]: Gaussian samples, then policy sequences
    if p:
        actions[:, :, s:] = evaluator.policy_rollouts(generator)

    # Step 3: initial sampling distribution.
    mean = warm_start_mean(prev_mean, n, z_dim, h0) if cfg.warm_start else h0.new_zeros(n, z_dim)
    std = h0.new_full((n, z_dim), cfg.init_std)

    # Step 4 (Algorithm 2 lines 2-7).
    gauss = actions[:, :, :s]
    # num_samples 0: the candidates are the fixed policy sequences, so one refit says it all
    for _ in range(cfg.iterations if s else 1):
        eps = standard_normal((n, z_dim, s), generator, h0)  # line 3: N(mu, sigma^2)
        torch.addcmul(mean[..., None], std[..., None], eps, out=gauss).clamp_(-clamp, clamp)
        returns = evaluator.returns(actions, generator)  # line 5, §4.4b
        mean, std, elite_idx, elite_returns, w = cem_update(  # line 6, §4.4c-g
            actions,
            returns,
            mean,
            num_elites=cfg.num_elites,
            temperature=cfg.temperature,
            momentum=cfg.momentum,
            std_min=lo,
            std_max=hi,
        )
    elites = actions.index_select(-1, elite_idx)  # [n, Z, k] (last iteration)

    # Step 5 (Algorithm 2 line 8 / §4.5). Evaluation (explore=False) has no noise and picks by
    # cfg.eval_selection: the appendix says nothing of it; the official code draws an elite.
    selection = cfg.action_selection if explore else cfg.eval_selection
    if selection in ("gaussian", "mean"):
        skill = mean[0]
        if explore:
            skill = skill + std[0] * standard_normal((z_dim,), generator, h0)
    else:  # 'elite': e ~ Categorical(w) by inverse CDF (no host sync), its first skill
        u = torch.rand((), generator=generator, device=generator.device, dtype=h0.dtype)
        cdf = torch.cumsum(w, 0)
        e = torch.searchsorted(cdf, (u.to(h0.device) * cdf[-1]).reshape(1))
        e = e.clamp_(max=cfg.num_elites - 1)
        skill = elites[0].index_select(-1, e).reshape(z_dim)
        if explore:
            skill = skill + std[0] * standard_normal((z_dim,), generator, h0)
    skill = skill.clamp(-clamp, clamp)
    stats = {
        "elite_return_mean": elite_returns.mean(),
        "return_max": elite_returns[0],
        "std_mean": std.mean(),
        "elite_actions": elites.permute(2, 0, 1),
        "elite_returns": elite_returns,
        "elite_weights": w,
    }
    return skill, mean, stats


# ------------------------------------------------------------------------------------------------
# Evaluators: G for all C candidates (§4.4b). Both draw the terminal noise [C, Z] the same way.


class _Evaluator(Protocol):
    def policy_rollouts(self, generator: torch.Generator) -> Tensor: ...

    def returns(self, actions: Tensor, generator: torch.Generator) -> Tensor: ...


class _PlainEvaluator:
    """Through the four callables (any model; the reference for the fused path).

    policy_rollouts: N_pi trajectories a_j ~ pi(.|h_j), h_{j+1} = D(h_j, a_j) from h_0 (one
    [N_pi, Z] draw per step), keeping their h_n and sum_j gamma^j R(h_j, a_j).
    returns: G of all C candidates, the policy ones from what was kept.
    """

    def __init__(self, fns: _Model, h0: Tensor, n: int, s: int, p: int, gamma: float) -> None:
        self.fns, self.h0, self.n, self.s, self.p = fns, h0, n, s, p
        self.discounts, self.gamma_n = [gamma**j for j in range(n)], gamma**n
        self.h_n_pi = h0.new_empty(0, h0.shape[0])
        self.ret_pi = h0.new_empty(0)

    def policy_rollouts(self, generator: torch.Generator) -> Tensor:
        """-> the N_pi skill sequences [n, Z, N_pi] (step 2)."""
        fns = self.fns
        h = self.h0.expand(self.p, -1)
        hs, acts = [], []
        for _ in range(self.n):
            a = fns.policy(h).rsample(generator)  # a_j ~ pi(.|h_j)  [P, Z]
            hs.append(h)
            acts.append(a)
            h = fns.next(h, a)  # h_{j+1} = D(h_j, a_j)
        a_pi = torch.stack(acts)  # [n, P, Z]
        r_pi = fns.reward(torch.stack(hs), a_pi)  # R(h_j, a_j), one batched call: [n, P]
        self.h_n_pi = h
        self.ret_pi = torch.as_tensor(self.discounts).to(r_pi) @ r_pi
        return a_pi.transpose(1, 2)

    def returns(self, actions: Tensor, generator: torch.Generator) -> Tensor:
        """actions [n, Z, C] -> G [C] (§4.4b)."""
        fns, s = self.fns, self.s
        h = self.h0.expand(s, -1)
        g = self.h0.new_zeros(s)
        for j in range(self.n):
            z = actions[j, :, :s].T  # [S, Z]
            g.add_(fns.reward(h, z), alpha=self.discounts[j])  # gamma^j R(h_j, a_j)
            h = fns.next(h, z)  # h_{j+1} = D(h_j, a_j)
        h_n = torch.cat([h, self.h_n_pi])  # [C, d_h]
        a_n = fns.policy(h_n).rsample(generator)  # a_n ~ pi(.|h_n), fresh: [C, Z]
        g = torch.cat([g, self.ret_pi])
        return g.add_(fns.q_min(h_n, a_n), alpha=self.gamma_n)


def _fusable(heads: SkiMoHeads) -> bool:
    """Whether the fused evaluator covers these modules (else the plain path is used)."""
    dyn, rew, cri, pol = heads.dynamics, heads.reward, heads.critic, heads.policy
    if not isinstance(dyn, MLP) or not isinstance(pol, SkillPrior):
        return False
    if not isinstance(rew, Critic) or not isinstance(cri, Critic):
        return False
    acts = ("elu", "relu", "tanh")
    if heads.activation not in acts or pol.mlp.activation not in acts:
        return False
    d_lin, r_lin, _, p_lin = heads.linears()
    u = d_lin[0].out_dim
    return (
        dyn.activation == heads.activation
        and heads.steps_per_skill >= 1
        and cri.first.weight.shape[1] == dyn.in_dim  # Q on [h; z], as D
        and len(d_lin) >= 2
        and len(p_lin) >= 2
        and len(d_lin) == len(r_lin) + 1
        and rew.num_heads == 1
        and cri.num_heads == 2
        and rew.hidden_dim == u
        and all(lay.out_dim == u for lay in d_lin[:-1])
    )


def _act_(name: str, x: Tensor, tmp: Tensor) -> None:
    """In-place activation of x (any strides); tmp: scratch of x's shape."""
    if name == "elu":  # one native pass (engine/native.py), else clamp(x, 0, e^x - 1)
        native.elu_(x, tmp)
    elif name == "relu":
        x.relu_()
    else:
        x.tanh_()


def _bound_act(name: str, x: Tensor, tmp: Tensor) -> Callable[[], object]:
    """:func:`_act_` of the fixed view x (scratch tmp), resolved once (hot loops)."""
    if name == "elu":
        return native.bind_elu_(x, tmp)
    return x.relu_ if name == "relu" else x.tanh_


class _Pair:
    """Two ping-pong activation buffers [..., rows + 1, M] (ones row last): ``full[i]``, the
    rows above the ones ``head[i]`` (a layer's output) and ``act[i]()``, head i's in-place
    activation (the other head is its scratch)."""

    def __init__(self, bufs: list[Tensor], act: str) -> None:
        self.full = bufs
        self.head = [b[..., :-1, :] for b in bufs]
        self.act = [_bound_act(act, self.head[i], self.head[1 - i]) for i in (0, 1)]


def _aug(w: Tensor, b: Tensor) -> Tensor:
    """[in, out] weight, [out] bias -> feature-major packed [out, in + 1] = [W^T | b]."""
    return torch.cat([w.T, b[:, None]], 1)


def _aug_first(w: Tensor, b: Tensor, d_h: int) -> Tensor:
    """First layer on [h; 1; z]: [in, out], [out] -> [out, d_h + 1 + Z] = [W_h^T | b | W_z^T]."""
    return torch.cat([w[:d_h].T, b[:, None], w[d_h:].T], 1)


def _centred(w: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Weights whose outputs are x - mean(x) over the output features (for LayerNorm)."""
    return w - w.mean(-1, keepdim=True), b - b.mean(-1, keepdim=True)


class _Stack(NamedTuple):
    """Views of one [2, u + 1, M] buffer of stacked D / R activations (row u: ones)."""

    full: Tensor  # [2, u+1, M]: the input of a stacked hidden layer
    act: Tensor  # [2, u, M]: both heads' activations
    d_act: Tensor  # [u, M]
    r_act: Tensor  # [u, M]
    d: Tensor  # [u+1, M]: D's activations with the ones row (input of D's last layer)
    r: Tensor  # [u+1, M]: R's, the input of R's last layer
    layer1: Tensor  # [2u+1, M]: rows [D_1; 1; R_1], the merged first layer's output

    @classmethod
    def of(cls, buf: Tensor) -> _Stack:
        u, m = buf.shape[1] - 1, buf.shape[2]
        first = buf.view(2 * (u + 1), m)[: 2 * u + 1]
        return cls(buf, buf[:, :u], buf[0, :u], buf[1, :u], buf[0], buf[1], first)


def _with_ones(like: Tensor, *shape: int) -> Tensor:
    """An empty [..., rows, M] buffer whose last row is ones (the bias row)."""
    buf = like.new_empty(shape)
    buf[..., shape[-2] - 1, :] = 1.0
    return buf


_COL_ALIGN = 16  # the terminal's column count is padded to a multiple of this


class _Packed:
    """The fused evaluator's packed weights: copies of the SkiMo modules' parameters
    (feature-major [out, in + 1] = [W^T | b]; see :class:`_FusedEvaluator`). They depend on
    the parameters only, so :func:`_packed` keeps one set per :class:`SkiMoHeads` and rebuilds
    it when any parameter's value changed."""

    def __init__(self, heads: SkiMoHeads, d_h: int) -> None:
        rew, cri = heads.reward, heads.critic
        d_lin, r_lin, q_lin, p_lin = heads.linears()
        u, uq = d_lin[0].out_dim, cri.hidden_dim
        self.u = u
        w1d = _aug_first(d_lin[0].weight, d_lin[0].bias, d_h)  # [u, d_h+1+Z]
        w1r = _aug_first(*_centred(rew.first.weight[0], rew.first.bias[0, 0]), d_h)
        ones_row = torch.zeros_like(w1d[:1])
        ones_row[0, d_h] = 1.0
        w1 = torch.cat([w1d, ones_row, w1r])  # [2u+1, d_h+1+Z] on [h; 1; z]
        self.w1 = w1
        self.w1z = w1[:, d_h + 1 :].contiguous()  # [2u+1, Z]
        self.w_last_d = _aug(d_lin[-1].weight, d_lin[-1].bias)  # [d_h, u+1]
        self.w_comp = w1[:, :d_h] @ self.w_last_d  # [2u+1, u+1] on [a; 1]: layer 1 after D
        self.w_comp[:, -1] += w1[:, d_h]
        self.w_hid = [  # D's and R's hidden layer i, stacked: [2, u, u+1]
            torch.stack(
                [
                    _aug(d_lin[i].weight, d_lin[i].bias),
                    _aug(r_lin[i - 1].weight[0], r_lin[i - 1].bias[0, 0]),
                ]
            )
            for i in range(1, len(d_lin) - 1)
        ]
        self.w_last_r = _aug(r_lin[-1].weight[0], r_lin[-1].bias[0, 0])  # [1, u+1]
        self.w_pi = [_aug(lay.weight, lay.bias) for lay in p_lin]  # [out, in+1]
        self.w1q = torch.cat(  # both Q heads' first layers, centred per head: [2uq, d_h+1+Z]
            [_aug_first(*_centred(cri.first.weight[e], cri.first.bias[e, 0]), d_h) for e in (0, 1)]
        )
        self.w_hid_q = [  # [2, uq, uq+1] ..., the last [2, 1, uq+1]
            torch.stack([_aug(lay.weight[e], lay.bias[e, 0]) for e in (0, 1)]) for lay in q_lin
        ]
        # LayerNorm affine: w times sqrt(u) (see _layer_norm_tanh), eps times u.
        self.ln_r_w = rew.ln_weight[0, 0][:, None] * math.sqrt(u)  # [u, 1]
        self.ln_r_b = rew.ln_bias[0, 0].clone()  # [u]
        self.ln_q_w = cri.ln_weight.transpose(1, 2) * math.sqrt(uq)  # [2, uq, 1]
        self.ln_q_b = cri.ln_bias[:, 0].clone()  # [2, uq]
        self.ln_eps_r = w1.new_full((), u * LN_EPS)
        self.ln_eps_q = w1.new_full((), uq * LN_EPS)
        # the same for the native kernel (native.try_ln_tanh): [u] / [2, uq], contiguous
        self.ln_r_nat = (self.ln_r_w.reshape(u).contiguous(), self.ln_r_b, u * LN_EPS)
        self.ln_q_nat = (self.ln_q_w.reshape(2, uq).contiguous(), self.ln_q_b, uq * LN_EPS)


def _packed(heads: SkiMoHeads, d_h: int) -> _Packed:
    """The packed weights of ``heads``, rebuilt only when a parameter's value changed.

    The check copies all parameters into one flat buffer and compares it with the copy taken
    when the weights were packed (~0.45 ms at Maze sizes against ~1.9 ms of packing). Version
    counters would be cheaper but are not reliable: the fused Adam step
    (``torch.optim.Adam(fused=True)``, what the learners use) updates the parameters in place
    without bumping them. On an accelerator the weights are packed anew for every plan (the
    comparison's result would be a host synchronisation)."""
    mods = (heads.dynamics, heads.reward, heads.critic, heads.policy)
    params = [prm for m in mods for prm in m.parameters()]
    if params[0].device.type != "cpu":  # the comparison would synchronise with the device
        with torch.no_grad():
            return _Packed(heads, d_h)
    key = (d_h, tuple((prm.data_ptr(), prm.shape, prm.dtype) for prm in params))
    hit = heads.cache.get("packed")
    if hit is not None and hit["key"] == key:
        torch.cat(hit["views"], out=hit["now"])
        if torch.equal(hit["now"], hit["snap"]):
            return hit["packed"]
    with torch.no_grad():
        pk = _Packed(heads, d_h)
    views = [prm.detach().view(-1) for prm in params]  # live storage, flat
    snap = torch.cat(views)
    heads.cache["packed"] = {
        "key": key, "views": views, "snap": snap, "now": torch.empty_like(snap), "packed": pk,
    }  # fmt: skip
    return pk


class _FusedEvaluator:
    """G for all candidates through the SkiMo modules' packed weights (same values as
    :class:`_PlainEvaluator` up to float rounding).

    Activations are feature-major [features (+1), candidates]: under every hidden activation
    is a row of ones, so a packed weight [W^T | b] applies the bias inside the matmul, and
    every layer writes into the buffer the next one reads. Per step j (S sample columns):

    * layer 1 of D and of R (centred, for LayerNorm) as one matmul with rows [D_1; 1; R_1]
      (the middle row reproduces the ones: 0*x + 1*1), whose output is the stacked buffer
      [[D_1; 1], [R_1; 1]]. Step j >= 1 would read [h_j; 1; z_j] with h_j = W_L a + b_L, the
      output of D's last, linear layer on the previous step's activations a, so that layer is
      composed into it: layer 1 = [W_1h W_L | W_1h b_L + b_1] [a; 1] + W_1z z_j, and h_j is
      never formed (D's last layer runs once, for h_n). Step 0 uses that all candidates
      start at h_0: layer 1 = (W_1h h_0 + b_1) + W_1z z_0;
    * ELU on D_1, LayerNorm + tanh on R_1, then D's and R's hidden layers as one bmm each;
    * R's last layer -> r_j.

    Terminal (all C columns): pi's MLP on [h_n; 1], a_n = tanh(loc + scale * eps), both Q
    heads' first layers in one matmul on [h_n; 1; a_n], LayerNorm + tanh, stacked hidden
    layers, min. Policy trajectories (once per plan): pi and D step by step on their P columns
    [h_j; 1; a_j], then R on all n*P columns at once. Element-wise scratch is the buffer a
    layer has just consumed. (Splitting the columns into L2-sized chunks was measured and did
    not help at these sizes.)
    """

    def __init__(
        self,
        heads: SkiMoHeads,
        h0: Tensor,
        n: int,
        s: int,
        p: int,
        gamma: float,
    ) -> None:
        self.n, self.s, self.p, self.gamma_n = n, s, p, gamma**n
        c = s + p
        # The terminal's C columns padded to a multiple of 16 (zero columns, never read back):
        # MKL ran these matmuls ~10 % faster on 544 columns than on 537 (Maze).
        self.c, cp = c, -(-c // _COL_ALIGN) * _COL_ALIGN
        d_h = h0.shape[0]
        pol = heads.policy
        self.act, self.p_act, self.head = heads.activation, pol.mlp.activation, pol.head
        d_lin, _, _, p_lin = heads.linears()
        u, uq, up = d_lin[0].out_dim, int(heads.critic.hidden_dim), p_lin[0].out_dim
        z = heads.dynamics.in_dim - d_h
        self.d_h, self.z_dim, self.u = d_h, z, u

        self.uq, self.cp = uq, cp
        self.k = heads.steps_per_skill

        # -- buffers -----------------------------------------------------------------------------
        new = h0.new_empty
        self.x0 = new(1 + z, s)  # [1; z_0]
        self.x0[0] = 1.0
        self.st = [_Stack.of(_with_ones(h0, 2, u + 1, s)) for _ in range(2)]
        self.tmp = new(u, s)
        # the stacks' activations, bound once: both heads' [2, u, S] (scratch: the other
        # stack's), and D's first layer [u, S] (scratch: tmp)
        self.st_act = [_bound_act(self.act, self.st[i].act, self.st[1 - i].act) for i in (0, 1)]
        self.st_act_d = [_bound_act(self.act, st.d_act, self.tmp) for st in self.st]
        self.rw = new(n, s)  # r_j of the samples
        self.rw_rows = list(self.rw.split(1))  # [1, S] each
        self.ta = h0.new_zeros(d_h + 1 + z, cp)  # [h_n; 1; a_n] of every candidate (+ padding)
        self.ta[d_h] = 1.0
        self.t = self.ta[: d_h + 1]  # [h_n; 1]
        self.a_n = self.ta[d_h + 1 :]  # [Z, C]
        self.h_n_s = self.t[:d_h, :s]  # the samples' h_n
        self.p_pair = _Pair([_with_ones(h0, up + 1, cp) for _ in range(2)], self.p_act)
        self.qy = new(2, uq, cp)
        self.qy_2d = self.qy.view(-1, cp)
        self.q_pair = _Pair([_with_ones(h0, 2, uq + 1, cp) for _ in range(2)], self.act)
        self._actions: Tensor | None = None  # the actions tensor whose step views are cached
        self._a_views: list[Tensor] = []
        self.disc = torch.tensor([gamma**j for j in range(n)], dtype=h0.dtype, device=h0.device)
        self.g = new(c)
        self.ret_pi = new(p)
        if p:  # the policy rollouts: [h_j; 1; a_j] of every step, D's and pi's activations
            self.xr = new(d_h + 1 + z, n, p)
            self.xr[d_h] = 1.0
            self.d_pair = _Pair([_with_ones(h0, u + 1, p) for _ in range(2)], self.act)
            self.pr_pair = _Pair([_with_ones(h0, up + 1, p) for _ in range(2)], self.p_act)
        if self.k > 1:  # single-step dynamics: D-only buffers (see _d_only_steps)
            self.dd = [_with_ones(h0, u + 1, s) for _ in range(2)]
            if p:
                self.xd = new(d_h + 1 + z, p)  # [h'; 1; a_j] of a policy rollout's inner step
                self.xd[d_h] = 1.0
        self._pk: _Packed | None = None
        self.start(heads, h0)

    @classmethod
    def for_plan(
        cls, heads: SkiMoHeads, h0: Tensor, n: int, s: int, p: int, gamma: float
    ) -> _FusedEvaluator:
        """The evaluator of one plan: the one kept on ``heads`` from the previous plan (its
        buffers reused, :meth:`start` run with this h_0 and the current weights) when the sizes
        match, else a new one (kept for the next plan). Every buffer a plan reads is written by
        that plan first, so reuse changes no number (tested). Hence one plan at a time per
        PlannerModel (the agent plans sequentially; parallel seeds are separate processes)."""
        key = (n, s, p, gamma, h0.shape[0], h0.dtype, h0.device)
        kept = heads.cache.get("evaluator")
        if kept is not None and kept[0] == key:
            kept[1].start(heads, h0)
            return kept[1]
        ev = cls(heads, h0, n, s, p, gamma)
        heads.cache["evaluator"] = (key, ev)
        return ev

    def start(self, heads: SkiMoHeads, h0: Tensor) -> None:
        """Set up a plan from h_0: the packed weights (re-packed only when a parameter changed,
        see :func:`_packed`) and what depends on h_0."""
        d_h, u, s = self.d_h, self.u, self.s
        pk = _packed(heads, d_h)
        if pk is not self._pk:
            self._pk = pk
            self.w1, self.w1z, self.w_last_d, self.w_comp = pk.w1, pk.w1z, pk.w_last_d, pk.w_comp
            self.w_hid, self.w_last_r, self.w_pi = pk.w_hid, pk.w_last_r, pk.w_pi
            self.w1q, self.w_hid_q = pk.w1q, pk.w_hid_q
            self.ln_r_nat, self.ln_q_nat = pk.ln_r_nat, pk.ln_q_nat
            # LayerNorm affine for the PyTorch path (_layer_norm_tanh): b expanded over columns.
            self.ln_r = (pk.ln_r_w, pk.ln_r_b[:, None].expand(u, s).contiguous(), pk.ln_eps_r)
            ln_q_b = pk.ln_q_b[:, :, None].expand(2, self.uq, self.cp).contiguous()
            self.ln_q = (pk.ln_q_w, ln_q_b, pk.ln_eps_q)
            if self.k > 1:  # single-step dynamics (§10): D's rows / layers only
                self.w1z_d = self.w1z[:u]  # [u, Z]
                self.w_comp_d = self.w_comp[:u]  # [u, u+1] on [a; 1]
                self.w_hid_d = [w[0] for w in self.w_hid]  # [u, u+1]
        hrow = torch.cat([h0, h0.new_ones(1)])
        self.w0 = torch.cat([(pk.w1[:, : d_h + 1] @ hrow)[:, None], pk.w1z], 1)  # on [1; z_0]
        if self.p:
            self.xr[:d_h, 0] = h0[:, None]

    @staticmethod
    def _layer_norm_tanh(
        y: Tensor,
        w: Tensor,
        b: Tensor,
        eps: Tensor,
        out: Tensor,
        scratch: Tensor,
        nat: tuple[Tensor, Tensor, float],
    ) -> None:
        """out = tanh(LN(y) * w + b) over dim -2 of y [..., u, M], y already centred (its
        layer has centred weights): LN(y) w = y (w sqrt(u)) / sqrt(sum y^2 + u eps); w holds
        w sqrt(u) [..., u, 1], eps = u * LN_EPS, b [..., u, M]; out may be y. ``nat``: the
        same as (w [..., u], b [..., u], eps) for the one-kernel native path."""
        if native.try_ln_tanh(y, *nat, out):
            return
        torch.mul(y, y, out=scratch)
        r = scratch.sum(-2, keepdim=True).add_(eps).rsqrt_()  # [..., 1, M]
        torch.matmul(w, r, out=scratch)  # w r^T
        torch.addcmul(b, y, scratch, out=out).tanh_()

    def _pi_sample(
        self, x: Tensor, pair: _Pair, out: Tensor, gen: torch.Generator, m: int | None = None
    ) -> None:
        """out [Z, M] = a ~ pi(.|h) by rsample, for x = [h; 1] [d_h+1, M] (noise [M, Z]); with
        ``m``, only the first m columns are sampled (one [m, Z] draw) and written."""
        cur, nxt = 0, 1
        torch.mm(self.w_pi[0], x, out=pair.head[cur])
        pair.act[cur]()
        for w in self.w_pi[1:-1]:
            torch.mm(w, pair.full[cur], out=pair.head[nxt])
            pair.act[nxt]()
            cur, nxt = nxt, cur
        dist = self.head(torch.mm(self.w_pi[-1], pair.full[cur]).T)  # TanhNormal [M, Z]
        loc, scale = dist.loc.T, dist.scale.T  # [Z, M]
        if m is not None:
            loc, scale, out = loc[:, :m], scale[:, :m], out[:, :m]
        eps = standard_normal((loc.shape[1], loc.shape[0]), gen, x)
        torch.addcmul(loc, scale, eps.T, out=out).tanh_()

    def _mlp_chain(self, x: Tensor, w1: Tensor, hid: list[Tensor], pair: _Pair) -> Tensor:
        """D's first and hidden layers on x [d_h+1+Z, M] -> their activations [u+1, M] (+ ones)."""
        cur, nxt = 0, 1
        torch.mm(w1, x, out=pair.head[cur])
        pair.act[cur]()
        for w in hid:
            torch.mm(w, pair.full[cur], out=pair.head[nxt])
            pair.act[nxt]()
            cur, nxt = nxt, cur
        return pair.full[cur]

    def policy_rollouts(self, generator: torch.Generator) -> Tensor:
        """-> the N_pi skill sequences [n, Z, N_pi] (step 2): a_j ~ pi(.|h_j) (one [N_pi, Z]
        draw per step, as the plain path), h_{j+1} = D(h_j, a_j); keeps h_n and the returns."""
        n, p, d_h, u = self.n, self.p, self.d_h, self.u
        xr = self.xr
        d_hid = [w[0] for w in self.w_hid]
        for j in range(n):
            x = xr[:, j]  # [h_j; 1; a_j]  [d_h+1+Z, P]
            self._pi_sample(x[: d_h + 1], self.pr_pair, x[d_h + 1 :], generator)
            a = self._mlp_chain(x, self.w1[:u], d_hid, self.d_pair)
            if self.k > 1:  # single-step dynamics: k - 1 more calls of D with the same a_j
                xd = self.xd
                xd[d_h + 1 :] = x[d_h + 1 :]
                for _ in range(self.k - 1):
                    torch.mm(self.w_last_d, a, out=xd[:d_h])
                    a = self._mlp_chain(xd, self.w1[:u], d_hid, self.d_pair)
            h_next = xr[:d_h, j + 1] if j < n - 1 else self.t[:d_h, self.s : self.c]
            torch.mm(self.w_last_d, a, out=h_next)
        # R(h_j, a_j) of all n*P pairs at once (the layout of the S-sample R chain, wider).
        x_all = xr.view(xr.shape[0], n * p)
        st = _Stack.of(_with_ones(xr, 2, u + 1, n * p))
        tmp = xr.new_empty(u, n * p)
        ln_b = self.ln_r[1][:, :1].expand(u, n * p)
        torch.mm(self.w1[u + 1 :], x_all, out=st.r_act)
        self._layer_norm_tanh(
            st.r_act, self.ln_r[0], ln_b, self.ln_r[2], st.r_act, tmp, self.ln_r_nat
        )
        cur, nxt = st.r, _with_ones(xr, u + 1, n * p)
        for w in self.w_hid:
            torch.mm(w[1], cur, out=nxt[:-1])
            _act_(self.act, nxt[:-1], cur[:-1])
            cur, nxt = nxt, cur
        r = torch.mm(self.w_last_r, cur).view(n, p)
        torch.mv(r.T, self.disc, out=self.ret_pi)
        return xr[d_h + 1 :].transpose(0, 1)  # [n, Z, P]

    def _steps(self, actions: Tensor) -> None:
        """The S samples through n steps: r_j -> rw[j], h_n -> t[:d_h, :S]."""
        st, act_all, act_d, tmp = self.st, self.st_act, self.st_act_d, self.tmp
        if actions is not self._actions:  # the per-step views, made once per actions tensor
            self._actions = actions
            self._a_views = [actions[j, :, : self.s] for j in range(self.n)]
        a_views = self._a_views
        ci, ni = 1, 0  # the stacks holding the current / next layer's activations
        self.x0[1:] = a_views[0]
        d_prev = st[ci].d  # D's last hidden activations (+ ones) of the previous step
        for j in range(self.n):  # h_{j+1} = D(h_j, a_j), r_j = R(h_j, a_j)
            layer1 = st[ni].layer1
            if j == 0:  # h_0 is shared by all candidates
                torch.mm(self.w0, self.x0, out=layer1)
            else:  # on [h_j; 1; z_j], h_j = D's last layer of `d_prev`, composed
                torch.mm(self.w1z, a_views[j], out=layer1)
                layer1.addmm_(self.w_comp, d_prev)
            ci, ni = ni, ci
            cur = st[ci]
            act_d[ci]()  # D: ELU
            self._layer_norm_tanh(cur.r_act, *self.ln_r, cur.r_act, tmp, self.ln_r_nat)  # R
            for w in self.w_hid:  # D's and R's hidden layers, one bmm each
                torch.bmm(w, st[ci].full, out=st[ni].act)
                act_all[ni]()
                ci, ni = ni, ci
            torch.mm(self.w_last_r, st[ci].r, out=self.rw_rows[j])  # r_j
            d_prev = st[ci].d
            if self.k > 1:  # single-step dynamics: the skill's other k - 1 calls of D
                d_prev = self._d_only_steps(d_prev, a_views[j], self.k - 1)
        torch.mm(self.w_last_d, d_prev, out=self.h_n_s)  # h_n

    def _d_only_steps(self, d_act: Tensor, z: Tensor, count: int) -> Tensor:
        """``count`` more calls of D with skill z [Z, S] from D's last hidden activations
        d_act [u+1, S] (ones row last): layer 1 = W_comp_D [a; 1] + W_1z z (D's last layer
        composed in), ELU, D's hidden layers. Returns the new activations (one of ``self.dd``)."""
        act, tmp = self.act, self.tmp
        buf_a, buf_b = self.dd
        for _ in range(count):
            out, other = (buf_a, buf_b) if d_act is not buf_a else (buf_b, buf_a)
            torch.mm(self.w1z_d, z, out=out[:-1])
            out[:-1].addmm_(self.w_comp_d, d_act)
            _act_(act, out[:-1], tmp)
            cur, nxt = out, other  # d_act is consumed: `other` may be it
            for w in self.w_hid_d:
                torch.mm(w, cur, out=nxt[:-1])
                _act_(act, nxt[:-1], cur[:-1])
                cur, nxt = nxt, cur
            d_act = cur
        return d_act

    def _terminal(self, generator: torch.Generator) -> Tensor:
        """a_n ~ pi(.|h_n) (one [C, Z] noise draw, as the plain path's rsample), then
        min_i Q_i(h_n, a_n): [C]."""
        pair = self.q_pair
        self._pi_sample(self.t, self.p_pair, self.a_n, generator, self.c)  # a_n
        torch.mm(self.w1q, self.ta, out=self.qy_2d)
        self._layer_norm_tanh(self.qy, *self.ln_q, pair.head[0], pair.head[1], self.ln_q_nat)
        cur, nxt = 0, 1
        for w in self.w_hid_q[:-1]:
            torch.bmm(w, pair.full[cur], out=pair.head[nxt])
            pair.act[nxt]()
            cur, nxt = nxt, cur
        q = torch.bmm(self.w_hid_q[-1], pair.full[cur])  # [2, 1, C + padding]
        return torch.minimum(q[0, 0, : self.c], q[1, 0, : self.c])

    def returns(self, actions: Tensor, generator: torch.Generator) -> Tensor:
        """actions [n, Z, C] -> G [C] (§4.4b); the policy columns' h_n and sum_j gamma^j r_j
        come from :meth:`policy_rollouts`."""
        s = self.s
        self._steps(actions)
        q = self._terminal(generator)
        g = self.g
        torch.mv(self.rw.T, self.disc, out=g[:s])  # sum_j gamma^j r_j
        g[s:] = self.ret_pi
        return g.add_(q, alpha=self.gamma_n)
