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
5. The returned skill: ``cfg.action_selection`` (Algorithm 2 line 8 or the official elite draw).

Random draws, in order, all from ``generator`` (on its device, then moved): the N_pi policy
samples [N_pi, Z] per step j; per iteration the Gaussian noise [n, Z, N_sample] and the
terminal policy noise [C, Z] (C = N_sample + N_pi); then the final selection's draws.

Layout: candidate sequences are held as ``actions [n, Z, C]`` with the candidate index last
(the Gaussian samples first, then the policy trajectories), which is the layout of the fused
evaluator below.

Fast path (``PlannerModel.from_model``). The plan is ~11 GFLOP of small MLP matmuls (537 x 128
x 128 per Linear), where eager PyTorch spends as much time on element-wise passes, bias adds
and concatenations as on the matmuls. The fused evaluator computes the same values with:

* **feature-major activations** [features + 1, candidates] whose last row is a constant 1, so
  every bias is a column of the packed weight ``[W^T | b]`` and costs no extra pass, and every
  layer writes its output straight into the next layer's input buffer (no ``torch.cat``);
  the dynamics output lands in the h-rows of the next step's [h; 1; z] buffer;
* D and R share their input [h_j; 1; z_j]; their hidden layers run as one ``bmm`` over the
  stacked pair, as do the twin Q heads';
* ELU in three in-place passes, ``clamp(x, 0, exp(x) - 1)`` (exact: e^x - 1 >= x);
* LayerNorm of the Critic heads from *centred* first-layer weights (the matmul already outputs
  x - mean(x)), so only the variance, one scale and the affine remain;
* step 0 uses that all candidates share h_0: its first layer is (W_h h_0 + b) + W_z z_0;
* the policy trajectories' D and R are not re-evaluated (step 2 above).

Weights are packed from the live modules at every call (tens of microseconds), so a
``PlannerModel`` may be built once and reused across updates. Values equal the modules'
forward up to float rounding (tested against the plain path). Nothing inside the iterations
synchronises with the host: no ``.item()``, no branching on tensor values.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from skimo_cli.engine.distributions import TanhNormal, standard_normal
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

CHUNK_COLUMNS = 256  # candidates per chunk of the fused evaluator (see _FusedEvaluator)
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
    next: Callable[[Tensor, Tensor], Tensor]
    reward: Callable[[Tensor, Tensor], Tensor]
    q_min: Callable[[Tensor, Tensor], Tensor]
    policy: Callable[[Tensor], TanhNormal]
    skill_dim: int


@dataclass(frozen=True)
class SkiMoHeads:
    """References to the SkiMo modules the fused evaluator reads (live weights, never written).

    ``dynamics`` is D's MLP, ``reward`` / ``critic`` the R (E=1) and twin-Q (E=2) Critic
    blocks, ``policy`` the task policy (a SkillPrior: ``.mlp`` + Gaussian ``.head``),
    ``activation`` the Critic heads' hidden activation (``ModelConfig.activation``).
    """

    dynamics: torch.nn.Module
    reward: torch.nn.Module
    critic: torch.nn.Module
    policy: torch.nn.Module
    activation: str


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
        cls, model: torch.nn.Module, policy: torch.nn.Module, *, fused: bool = True
    ) -> PlannerModel:
        """From a ``SkiMoModel`` (online world model psi) and the task policy pi_phi.

        ``fused=False`` (or a model the fused evaluator does not cover: silu, unequal layer
        counts, a policy that is not an MLP + Gaussian head) plans through the callables only.
        """
        world = model.world
        act = model.config.activation
        heads = SkiMoHeads(world.dynamics.mlp, world.reward, world.critic, policy, act)
        return cls(
            next=world.next,
            reward=world.predict_reward,
            q_min=lambda h, z: world.Q(h, z).min(0).values,
            policy=policy,
            skill_dim=model.skill_dim,
            fused=heads if fused and _fusable(heads) else None,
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
    discounts = [gamma**j for j in range(n)]

    # Step 2: the N_pi policy trajectories (fixed for the whole plan) with their partial returns.
    actions = h0.new_empty(n, z_dim, c)  # [n, Z, C]: Gaussian samples, then policy sequences
    h_n_pi = h0.new_empty(p, h0.shape[0])
    ret_pi = h0.new_zeros(p)
    if p:
        h = h0.expand(p, -1)
        for j in range(n):
            a = model_fns.policy(h).rsample(generator)  # a_j ~ pi(.|h_j)  [P, Z]
            ret_pi.add_(model_fns.reward(h, a), alpha=discounts[j])
            h = model_fns.next(h, a)
            actions[j, :, s:] = a.T
        h_n_pi = h
    heads = getattr(model_fns, "fused", None)
    evaluator: _Evaluator
    if heads is not None:
        evaluator = _FusedEvaluator(heads, h0, n, s, p, discounts, gamma**n)
    else:
        evaluator = _PlainEvaluator(model_fns, h0, n, s, discounts, gamma**n)

    # Step 3: initial sampling distribution.
    mean = (
        warm_start_mean(prev_mean, n, z_dim, h0) if cfg.warm_start else h0.new_zeros(n, z_dim)
    )
    std = h0.new_full((n, z_dim), cfg.init_std)

    # Step 4 (Algorithm 2 lines 2-7).
    gauss = actions[:, :, :s]
    for _ in range(cfg.iterations):
        eps = standard_normal((n, z_dim, s), generator, h0)  # line 3: N(mu, sigma^2)
        torch.addcmul(mean[..., None], std[..., None], eps, out=gauss).clamp_(-clamp, clamp)
        returns = evaluator.returns(actions, h_n_pi, ret_pi, generator)  # line 5, §4.4b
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

    # Step 5 (Algorithm 2 line 8 / §4.5).
    if cfg.action_selection == "gaussian":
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
    def returns(
        self, actions: Tensor, h_n_pi: Tensor, ret_pi: Tensor, generator: torch.Generator
    ) -> Tensor: ...


class _PlainEvaluator:
    """Through the four callables (any model; the reference for the fused path)."""

    def __init__(
        self, fns: _Model, h0: Tensor, n: int, s: int, discounts: list[float], gamma_n: float
    ) -> None:
        self.fns, self.h0, self.n, self.s = fns, h0, n, s
        self.discounts, self.gamma_n = discounts, gamma_n

    def returns(
        self, actions: Tensor, h_n_pi: Tensor, ret_pi: Tensor, generator: torch.Generator
    ) -> Tensor:
        """actions [n, Z, C], h_n_pi [P, d_h], ret_pi [P] -> G [C]."""
        fns, s = self.fns, self.s
        h = self.h0.expand(s, -1)
        g = self.h0.new_zeros(s)
        for j in range(self.n):
            z = actions[j, :, :s].T  # [S, Z]
            g.add_(fns.reward(h, z), alpha=self.discounts[j])  # gamma^j R(h_j, a_j)
            h = fns.next(h, z)  # h_{j+1} = D(h_j, a_j)
        h_n = torch.cat([h, h_n_pi]) if h_n_pi.shape[0] else h  # [C, d_h]
        a_n = fns.policy(h_n).rsample(generator)  # a_n ~ pi(.|h_n), fresh: [C, Z]
        g = torch.cat([g, ret_pi]) if ret_pi.shape[0] else g
        return g.add_(fns.q_min(h_n, a_n), alpha=self.gamma_n)


def _fusable(heads: SkiMoHeads) -> bool:
    """Whether the fused evaluator covers these modules (else the plain path is used)."""
    dyn, rew, cri, pol = heads.dynamics, heads.reward, heads.critic, heads.policy
    mlp = getattr(pol, "mlp", None)
    if mlp is None or not hasattr(pol, "head") or len(mlp.layers) < 2:
        return False
    if heads.activation not in ("elu", "relu", "tanh") or mlp.activation not in ("elu", "relu", "tanh"):
        return False
    if dyn.activation != heads.activation or len(dyn.layers) < 2:
        return False
    u = dyn.layers[0].out_dim
    return (
        len(dyn.layers) == len(rew.layers) + 1
        and rew.num_heads == 1
        and cri.num_heads == 2
        and rew.hidden_dim == u
        and all(lay.out_dim == u for lay in dyn.layers[:-1])
    )


def _act_(name: str, x: Tensor, tmp: Tensor, consts: tuple[Tensor, Tensor]) -> None:
    """In-place activation of x (any strides); tmp: scratch of x's shape; consts: 0-dim
    (0, 1) tensors (a Python scalar operand costs an extra conversion op per call)."""
    if name == "elu":  # clamp(x, 0, e^x - 1) = ELU(x): e^x - 1 >= x, and <= 0 iff x <= 0
        torch.exp(x, out=tmp).sub_(consts[1])
        torch.clamp(x, min=consts[0], max=tmp, out=x)
    elif name == "relu":
        x.relu_()
    else:
        x.tanh_()


def _aug(w: Tensor, b: Tensor) -> Tensor:
    """[in, out] weight, [out] bias -> feature-major packed [out, in + 1] = [W^T | b]."""
    return torch.cat([w.T, b[:, None]], 1)


def _aug_first(w: Tensor, b: Tensor, d_h: int) -> Tensor:
    """First layer on [h; 1; z]: [in, out], [out] -> [out, d_h + 1 + Z] = [W_h^T | b | W_z^T]."""
    return torch.cat([w[:d_h].T, b[:, None], w[d_h:].T], 1)


def _centred(w: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Weights whose outputs are x - mean(x) over the output features (for LayerNorm)."""
    return w - w.mean(-1, keepdim=True), b - b.mean(-1, keepdim=True)


def _splits(total: int, width: int) -> list[tuple[int, int]]:
    """[0, total) in ceil(total / width) near-equal column ranges."""
    k = max(1, -(-total // width))
    edges = [total * i // k for i in range(k + 1)]
    return list(zip(edges[:-1], edges[1:], strict=True))


class _FusedEvaluator:
    """The SkiMo heads with packed weights and preallocated feature-major buffers.

    Buffers (rows = features, columns = candidates; a row of ones under every activation, so
    a packed weight [W^T | b] applies the bias): x0 [1 + Z, w] the step-0 input [1; z_0];
    xs [2][d_h + 1 + Z, w] the step inputs [h_j; 1; z_j] (ping-pong); sa/sb [2, u + 1, w] the
    D and R hidden activations, stacked; t [d_h + 1 + Z, C] the terminal input [h_n; 1; a_n];
    pa/pb [u_pi + 1, w] pi's activations; qy [2, u_q, w] and qa/qb [2, u_q + 1, w] the twin Q
    heads'. Element-wise scratch is the buffer a layer has just consumed.

    Candidates are processed in column chunks of at most ``chunk`` (each chunk through all n
    steps, then the terminal by chunks), so that a chunk's activations and the weights stay
    in the L2 cache: with all 512 columns at once the working set (~2.5 MB) overflows it and
    the element-wise passes ran ~2x slower per element.
    """

    def __init__(
        self,
        heads: SkiMoHeads,
        h0: Tensor,
        n: int,
        s: int,
        p: int,
        discounts: list[float],
        gamma_n: float,
        *,
        chunk: int | None = None,
    ) -> None:
        self.n, self.s, self.p, self.gamma_n = n, s, p, gamma_n
        c = s + p
        d_h = h0.shape[0]
        dyn, rew, cri, pol = heads.dynamics, heads.reward, heads.critic, heads.policy
        self.act, self.p_act, self.head = heads.activation, pol.mlp.activation, pol.head
        u, uq, up = dyn.layers[0].out_dim, cri.hidden_dim, pol.mlp.layers[0].out_dim
        z = dyn.in_dim - d_h
        self.d_h, self.u, self.uq, self.up, self.z_dim = d_h, u, uq, up, z
        chunk = CHUNK_COLUMNS if chunk is None else chunk
        self.step_chunks, self.term_chunks = _splits(s, chunk), _splits(c, chunk)
        w = max(b - a for a, b in self.step_chunks + self.term_chunks)
        new = h0.new_empty

        # -- packed weights: copies of the live parameters, for this call only ----------------
        w1d = _aug_first(dyn.layers[0].weight, dyn.layers[0].bias, d_h)  # [u, d_h+1+Z]
        w1r = _aug_first(*_centred(rew.first.weight[0], rew.first.bias[0, 0]), d_h)
        self.w1 = (w1d, w1r)
        # Step 0: all candidates start at h_0, so layer 1 = (W_h h_0 + b) + W_z z_0 on [1; z_0].
        hrow = torch.cat([h0, h0.new_ones(1)])
        self.w0 = tuple(
            torch.cat([(m[:, : d_h + 1] @ hrow)[:, None], m[:, d_h + 1 :]], 1) for m in self.w1
        )
        self.w_hid = [  # D and R hidden layer i, stacked: [2, u, u+1]
            torch.stack(
                [
                    _aug(dyn.layers[i].weight, dyn.layers[i].bias),
                    _aug(rew.layers[i - 1].weight[0], rew.layers[i - 1].bias[0, 0]),
                ]
            )
            for i in range(1, len(dyn.layers) - 1)
        ]
        self.w_last_d = _aug(dyn.layers[-1].weight, dyn.layers[-1].bias)  # [d_h, u+1]
        self.w_last_r = _aug(rew.layers[-1].weight[0], rew.layers[-1].bias[0, 0])  # [1, u+1]
        ln_r = (  # LayerNorm affine of R: [u, 1] (times sqrt(u)), [u, w]
            rew.ln_weight[0, 0][:, None] * math.sqrt(u),
            rew.ln_bias[0, 0][:, None].expand(u, w).contiguous(),
        )
        self.w_pi = [_aug(lay.weight, lay.bias) for lay in pol.mlp.layers]  # [out, in+1]
        # Twin Q: both heads' first layers in one matmul (centred per head), hidden stacked.
        self.w1q = torch.cat(
            [_aug_first(*_centred(cri.first.weight[e], cri.first.bias[e, 0]), d_h) for e in (0, 1)]
        )  # [2 uq, d_h+1+Z]
        self.w_hid_q = [
            torch.stack([_aug(lay.weight[e], lay.bias[e, 0]) for e in (0, 1)])
            for lay in cri.layers
        ]  # [2, uq, uq+1] ..., the last [2, 1, uq+1]
        ln_q = (  # [2, uq, 1], [2, uq, w]
            cri.ln_weight.transpose(1, 2) * math.sqrt(uq),
            cri.ln_bias.transpose(1, 2).expand(2, uq, w).contiguous(),
        )

        # -- buffers and their views (built once: slicing costs ~1 us a call) ---------------
        def with_ones(*shape: int) -> Tensor:
            buf = new(*shape)
            buf[..., shape[-2] - 1, :] = 1.0
            return buf

        x0 = new(1 + z, w)
        x0[0] = 1.0
        xs = [new(d_h + 1 + z, w) for _ in range(2)]
        for x in xs:
            x[d_h] = 1.0
        sa, sb = with_ones(2, u + 1, w), with_ones(2, u + 1, w)
        tmp = new(u, w)
        pa, pb = with_ones(up + 1, w), with_ones(up + 1, w)
        qy = new(2, uq, w)
        qa, qb = with_ones(2, uq + 1, w), with_ones(2, uq + 1, w)
        self.t = new(d_h + 1 + z, c)
        self.t[d_h] = 1.0
        self.rw = new(n, s)
        self.disc = torch.tensor(discounts, dtype=h0.dtype, device=h0.device)
        self.g, self.qmin = new(c), new(c)
        self.consts = (h0.new_zeros(()), h0.new_ones(()))
        self.ln_eps_r, self.ln_eps_q = h0.new_full((), u * LN_EPS), h0.new_full((), uq * LN_EPS)
        widths = {b - a for a, b in self.step_chunks + self.term_chunks}
        self.views = {}
        for k in widths:
            st = [
                (b[..., :k], b[:, :u, :k], b[0, :u, :k], b[1, :u, :k], b[0, :, :k], b[1, :, :k])
                for b in (sa, sb)
            ]
            self.views[k] = {
                "x0": x0[:, :k],
                "z0": x0[1:, :k],
                "xs": [(x[:, :k], x[:d_h, :k], x[d_h + 1 :, :k]) for x in xs],
                "st": st,
                "tmp": tmp[:, :k],
                "ln_r": (ln_r[0], ln_r[1][:, :k], self.ln_eps_r),
                "p": [(b[:, :k], b[:up, :k]) for b in (pa, pb)],
                "qy": (qy.view(2 * uq, w)[:, :k], qy[..., :k]),
                "q": [(b[..., :k], b[:, :uq, :k]) for b in (qa, qb)],
                "ln_q": (ln_q[0], ln_q[1][..., :k], self.ln_eps_q),
            }

    @staticmethod
    def _layer_norm_tanh(
        y: Tensor, w: Tensor, b: Tensor, eps: Tensor, out: Tensor, scratch: Tensor
    ) -> None:
        """out = tanh(LN(y) * w + b) over dim -2 of y [..., u, M], y already centred (its
        layer has centred weights). LN(y) w = y w sqrt(u) / sqrt(sum y^2 + u eps): w [..., u, 1]
        holds w sqrt(u) and eps = u * LN_EPS; b [..., u, M]; scratch like y."""
        torch.mul(y, y, out=scratch)
        r = scratch.sum(-2, keepdim=True).add_(eps).rsqrt_()  # [..., 1, M]
        torch.matmul(w, r, out=scratch)  # w r^T
        torch.addcmul(b, y, scratch, out=out).tanh_()

    def _steps(self, actions: Tensor, c0: int, c1: int) -> None:
        """Roll columns c0:c1 of the S samples through n steps: h_n -> t, r_j -> rw[j]."""
        n, d_h, act, k01 = self.n, self.d_h, self.act, self.consts
        v = self.views[c1 - c0]
        v["z0"].copy_(actions[0, :, c0:c1])
        for j in range(n):  # h_{j+1} = D(h_j, a_j) and r_j = R(h_j, a_j)
            if j == 0:
                x, (w1d, w1r) = v["x0"], self.w0
            else:
                x, (w1d, w1r) = v["xs"][j % 2][0], self.w1
            if j < n - 1:
                _, h_next, z_next = v["xs"][(j + 1) % 2]
                z_next.copy_(actions[j + 1, :, c0:c1])
            else:
                h_next = self.t[:d_h, c0:c1]
            (cur, cur_h, cur_d1, cur_r1, cur_d, cur_r), nxt = v["st"]
            torch.mm(w1d, x, out=cur_d1)  # D layer 1
            _act_(act, cur_d1, v["tmp"], k01)
            torch.mm(w1r, x, out=v["tmp"])  # R layer 1 (centred) -> LayerNorm -> tanh
            self._layer_norm_tanh(v["tmp"], *v["ln_r"], out=cur_r1, scratch=nxt[3])
            for w in self.w_hid:  # D and R hidden layers, one bmm each
                torch.bmm(w, cur, out=nxt[1])
                _act_(act, nxt[1], cur_h, k01)
                (cur, cur_h, _, _, cur_d, cur_r), nxt = nxt, (cur, cur_h, cur_d1, cur_r1, cur_d, cur_r)
            torch.mm(self.w_last_d, cur_d, out=h_next)
            torch.mm(self.w_last_r, cur_r, out=self.rw[j : j + 1, c0:c1])

    def _terminal(self, eps_t: Tensor, c0: int, c1: int) -> None:
        """a_n ~ pi(.|h_n) with the given noise, then min_i Q_i(h_n, a_n) -> qmin[c0:c1]."""
        d_h, act, p_act, k01 = self.d_h, self.act, self.p_act, self.consts
        v, t = self.views[c1 - c0], self.t
        (cur, cur_h), (nxt, nxt_h) = v["p"]
        torch.mm(self.w_pi[0], t[: d_h + 1, c0:c1], out=cur_h)
        _act_(p_act, cur_h, nxt_h, k01)
        for w in self.w_pi[1:-1]:
            torch.mm(w, cur, out=nxt_h)
            _act_(p_act, nxt_h, cur_h, k01)
            (cur, cur_h), (nxt, nxt_h) = (nxt, nxt_h), (cur, cur_h)
        raw = torch.mm(self.w_pi[-1], cur)  # [2Z, w]
        dist = self.head(raw.T)  # TanhNormal [w, Z]
        a_n = t[d_h + 1 :, c0:c1]
        torch.addcmul(dist.loc.T, dist.scale.T, eps_t[:, c0:c1], out=a_n).tanh_()
        qy2, qy = v["qy"]
        torch.mm(self.w1q, t[:, c0:c1], out=qy2)
        (cur, cur_h), (nxt, nxt_h) = v["q"]
        self._layer_norm_tanh(qy, *v["ln_q"], out=cur_h, scratch=nxt_h)
        for w in self.w_hid_q[:-1]:
            torch.bmm(w, cur, out=nxt_h)
            _act_(act, nxt_h, cur_h, k01)
            (cur, cur_h), (nxt, nxt_h) = (nxt, nxt_h), (cur, cur_h)
        q = torch.bmm(self.w_hid_q[-1], cur)  # [2, 1, w]
        torch.minimum(q[0, 0], q[1, 0], out=self.qmin[c0:c1])

    def returns(
        self, actions: Tensor, h_n_pi: Tensor, ret_pi: Tensor, generator: torch.Generator
    ) -> Tensor:
        """actions [n, Z, C], h_n_pi [P, d_h], ret_pi [P] -> G [C] (§4.4b)."""
        s, d_h = self.s, self.d_h
        if self.p:
            self.t[:d_h, s:] = h_n_pi.T  # the policy rows' h_n (fixed)
        for c0, c1 in self.step_chunks:
            self._steps(actions, c0, c1)
        # a_n ~ pi(.|h_n): one [C, Z] draw for all candidates, as the plain path's rsample.
        eps = standard_normal((s + self.p, self.z_dim), generator, self.t)
        for c0, c1 in self.term_chunks:
            self._terminal(eps.T, c0, c1)
        g = self.g
        torch.mv(self.rw.T, self.disc, out=g[:s])  # sum_j gamma^j r_j
        g[s:] = ret_pi
        return g.add_(self.qmin, alpha=self.gamma_n)
