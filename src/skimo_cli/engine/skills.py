"""Skill encoder q, low-level skill policy pi^L and skill prior p (algorithm.md §1.2).

* q_theta(z | a_{tH:tH+H}, s_{tH..}): Maze uses an MLP over [H flattened actions; E^L(s_tH)]
  (``SkillEncoderMLP``); Kitchen/CALVIN an LSTM over the H pairs (a_j, E^L(s_j)) whose last
  output goes through Linear(128, 2*skill_dim) (``SkillEncoderLSTM``). Both take the same
  inputs (actions [..., H, A], LL embeddings [..., H, d_h]) and return a TanhNormal over z.
* pi^L_theta(a | E^L(s), z): MLP([e; z]) -> Gaussian head over actions, always acted with its
  mode tanh(mu) (BC and rollouts).
* p_theta(z | h): MLP(h) -> Gaussian head over skills, on the HL embedding h = E_psi(s). It is
  later copied as the task policy pi_phi.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from skimo_cli.engine.distributions import TanhNormal, gaussian_head
from skimo_cli.engine.nets import MLP, Linear


@dataclass(frozen=True)
class HeadSpec:
    """Gaussian-head constants (ModelConfig.mean_bound, log_std_min, log_std_max).

    ``fixed_std``: a number makes the head TanhNormal(loc, fixed_std), the std half of ``raw``
    unused (``rl.policy_std``: TD-MPC's actor, whose std is a constant, not an output).
    """

    mean_bound: float = 5.0
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    fixed_std: float | None = None

    def __call__(self, raw: Tensor) -> TanhNormal:
        """raw [..., 2D] -> TanhNormal over D."""
        dist = gaussian_head(raw, self.mean_bound, self.log_std_min, self.log_std_max)
        if self.fixed_std is not None:
            return TanhNormal(dist.loc, torch.full_like(dist.loc, self.fixed_std))
        return dist


class SkillEncoderMLP(nn.Module):
    """q(z | [a_0..a_{H-1} flattened; e_0]) with an MLP (Table 2 Maze: '5-layer MLP')."""

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        embed_dim: int,
        skill_dim: int,
        hidden_dim: int,
        num_layers: int,
        activation: str,
        head: HeadSpec,
        *,
        generator: torch.Generator,
    ) -> None:
        super().__init__()
        self.mlp = MLP(
            horizon * action_dim + embed_dim,
            2 * skill_dim,
            hidden_dim,
            num_layers,
            activation,
            generator=generator,
        )
        self.head = head

    def forward(self, actions: Tensor, embeds: Tensor) -> TanhNormal:
        """actions [..., H, A], embeds [..., H, d_h] (only e_0 is read) -> TanhNormal [..., Z]."""
        x = torch.cat([actions.flatten(-2), embeds[..., 0, :]], dim=-1)
        return self.head(self.mlp(x))


class _FusedLSTM(torch.autograd.Function):
    """1-layer LSTM (gates i, f, g, o; h_0 = c_0 = 0) returning the last output, with a
    hand-written backward through time.

    forward(actions [M, H, A], embeds [M, H, E], W_ih [A+E, 4h], W_hh [h, 4h], b_ih, b_hh [4h])
    -> h_H [M, h]. Per step: G = x_t W_ih + h_{t-1} W_hh + b; i, f, o = sigmoid, g = tanh;
    c_t = f c_{t-1} + i g; h_t = o tanh(c_t). The activated gates, c_t, tanh(c_t) and h_t of
    every step are kept (time-major buffers). Backward runs the steps in reverse with a few
    in-place element-wise ops per step, writes every step's gate gradient into one [M, H, 4h]
    buffer, and finishes with one matmul each for dW_ih and d(embeds) over all M*H rows.
    """

    @staticmethod
    def forward(ctx, actions, embeds, w_ih, w_hh, b_ih, b_hh):  # type: ignore[override]
        m, steps, a_dim = actions.shape
        hd = w_hh.shape[0]
        a2, e2 = actions.reshape(m * steps, a_dim), embeds.reshape(m * steps, -1)
        gx = torch.addmm(b_ih + b_hh, a2, w_ih[:a_dim]).addmm_(e2, w_ih[a_dim:])
        gx = gx.view(m, steps, 4 * hd)
        gates = gx.new_empty(steps, m, 4 * hd)
        cs, tcs, hs = (gx.new_empty(steps, m, hd) for _ in range(3))
        for t in range(steps):
            gt = gates[t]
            if t == 0:
                gt.copy_(gx[:, 0])
            else:
                torch.addmm(gx[:, t], hs[t - 1], w_hh, out=gt)
            gt[:, : 2 * hd].sigmoid_()  # i, f
            gt[:, 2 * hd : 3 * hd].tanh_()  # g
            gt[:, 3 * hd :].sigmoid_()  # o
            i, f, g, o = gt.split(hd, dim=1)
            torch.mul(i, g, out=cs[t])
            if t > 0:
                cs[t].addcmul_(f, cs[t - 1])
            torch.tanh(cs[t], out=tcs[t])
            torch.mul(o, tcs[t], out=hs[t])
        ctx.save_for_backward(a2, e2, w_ih, w_hh, gates, cs, tcs, hs)
        ctx.shape = (m, steps, a_dim)
        return hs[-1].clone()

    @staticmethod
    def backward(ctx, grad_h):  # type: ignore[override]
        a2, e2, w_ih, w_hh, gates, cs, tcs, hs = ctx.saved_tensors
        m, steps, a_dim = ctx.shape
        hd = w_hh.shape[0]
        dgx = grad_h.new_empty(m, steps, 4 * hd)
        dw_hh = torch.zeros_like(w_hh)
        w_hh_t = w_hh.T
        dh, dc = grad_h, None
        for t in range(steps - 1, -1, -1):
            i, f, g, o = gates[t].split(hd, dim=1)
            tc = tcs[t]
            d_i, d_f, d_g, d_o = dgx[:, t].split(hd, dim=1)
            # dc_t = dh * o * (1 - tanh(c)^2) + dc_{t+1} f_{t+1}   (the latter carried in dc)
            dct = torch.square(tc).neg_().add_(1.0).mul_(o).mul_(dh)
            if dc is not None:
                dct.add_(dc)
            # pre-activation gradients: sigmoid' = s(1-s), tanh' = 1-g^2
            torch.mul(dh, tc, out=d_o).mul_(o).mul_(1.0 - o)
            torch.mul(dct, g, out=d_i).mul_(i).mul_(1.0 - i)
            torch.mul(dct, i, out=d_g).mul_(torch.square(g).neg_().add_(1.0))
            if t > 0:
                torch.mul(dct, cs[t - 1], out=d_f).mul_(f).mul_(1.0 - f)
                dc = dct.mul_(f)
                dgt = dgx[:, t]
                dw_hh.addmm_(hs[t - 1].T, dgt)
                dh = dgt @ w_hh_t
            else:
                d_f.zero_()  # c_0 = 0: the forget gate of step 0 has no effect
        dgx2 = dgx.view(m * steps, 4 * hd)
        db = dgx2.sum(0)
        dw_ih = torch.empty_like(w_ih)
        torch.mm(a2.T, dgx2, out=dw_ih[:a_dim])
        torch.mm(e2.T, dgx2, out=dw_ih[a_dim:])
        da = (dgx2 @ w_ih[:a_dim].T).view(m, steps, a_dim) if ctx.needs_input_grad[0] else None
        de = (dgx2 @ w_ih[a_dim:].T).view(m, steps, -1) if ctx.needs_input_grad[1] else None
        return da, de, dw_ih, dw_hh, db, db.clone()  # no aliasing between the two .grad


class SkillEncoderLSTM(nn.Module):
    """q(z | (a_j, e_j)_{j<H}): 1-layer LSTM, last output -> Linear(hidden, 2*Z) -> head.

    Parameters mirror ``nn.LSTM`` (gate order i, f, g, o; two biases; default init
    U(+-1/sqrt(hidden))) but are stored ``[in, 4*hidden]`` and run as one input-projection matmul
    over all H steps plus H-1 recurrent matmuls (h_0 = c_0 = 0, so step 0 has no recurrent
    term). The output Linear is orthogonal (gain 1) with zero bias, like every Linear here.
    """

    def __init__(
        self,
        action_dim: int,
        embed_dim: int,
        skill_dim: int,
        hidden_dim: int,
        head: HeadSpec,
        *,
        generator: torch.Generator,
    ) -> None:
        super().__init__()
        in_dim, g4 = action_dim + embed_dim, 4 * hidden_dim
        self.hidden_dim = hidden_dim
        self.weight_ih = nn.Parameter(torch.empty(in_dim, g4))
        self.weight_hh = nn.Parameter(torch.empty(hidden_dim, g4))
        self.bias_ih = nn.Parameter(torch.empty(g4))
        self.bias_hh = nn.Parameter(torch.empty(g4))
        bound = 1.0 / math.sqrt(hidden_dim)
        with torch.no_grad():
            for p in (self.weight_ih, self.weight_hh, self.bias_ih, self.bias_hh):
                p.uniform_(-bound, bound, generator=generator)
        self.out = Linear(hidden_dim, 2 * skill_dim, generator=generator)
        self.head = head

    def last_output(self, actions: Tensor, embeds: Tensor) -> Tensor:
        """actions [M, H, A], embeds [M, H, d_h] -> h_H [M, hidden], the last LSTM output.

        The input x_j = [a_j; e_j] is never materialised: its projection is
        a_j @ W_ih[:A] + e_j @ W_ih[A:] + b, for all M*H rows at once. Runs as one autograd
        function with a hand-written backward (:class:`_FusedLSTM`).
        """
        return _FusedLSTM.apply(
            actions, embeds, self.weight_ih, self.weight_hh, self.bias_ih, self.bias_hh
        )

    def last_output_reference(self, actions: Tensor, embeds: Tensor) -> Tensor:
        """Plain-autograd version of :meth:`last_output` (the tests' reference)."""
        m, steps, a_dim = actions.shape
        hd = self.hidden_dim
        w_a, w_e = self.weight_ih[:a_dim], self.weight_ih[a_dim:]
        gx = torch.addmm(self.bias_ih + self.bias_hh, actions.reshape(m * steps, a_dim), w_a)
        gx = torch.addmm(gx, embeds.reshape(m * steps, -1), w_e)  # [M*H, 4h]
        gxs = gx.view(m, steps, 4 * hd).unbind(1)
        h = c = None
        for t in range(steps):
            g = gxs[t] if h is None else torch.addmm(gxs[t], h, self.weight_hh)  # h_0 = 0
            i, f, gg, o = g.split(hd, dim=-1)
            i, gg, o = torch.sigmoid(i), torch.tanh(gg), torch.sigmoid(o)
            c = i * gg if c is None else torch.sigmoid(f) * c + i * gg  # c_0 = 0
            h = o * torch.tanh(c)
        assert h is not None
        return h

    def forward(self, actions: Tensor, embeds: Tensor) -> TanhNormal:
        """actions [..., H, A], embeds [..., H, d_h] -> TanhNormal [..., Z]."""
        lead, steps = actions.shape[:-2], actions.shape[-2]
        h = self.last_output(
            actions.reshape(-1, steps, actions.shape[-1]),
            embeds.reshape(-1, steps, embeds.shape[-1]),
        )
        raw = self.out(h)
        return self.head(raw.view(*lead, raw.shape[-1]))


class LowLevelPolicy(nn.Module):
    """pi^L(a | e, z) = Gaussian head of MLP([e; z]) over actions; acted with its mode."""

    def __init__(
        self,
        embed_dim: int,
        skill_dim: int,
        action_dim: int,
        hidden_dim: int,
        num_layers: int,
        activation: str,
        head: HeadSpec,
        *,
        generator: torch.Generator,
    ) -> None:
        super().__init__()
        self.mlp = MLP(
            embed_dim + skill_dim, 2 * action_dim, hidden_dim, num_layers, activation,
            generator=generator,
        )  # fmt: skip
        self.head = head

    def forward(self, e: Tensor, z: Tensor) -> TanhNormal:
        """e [..., d_h], z [..., Z] (same leading dims) -> TanhNormal [..., A]."""
        x = torch.cat([e, z], dim=-1)
        return self.head(self.mlp(x))

    def forward_skills(self, e: Tensor, z: Tensor) -> TanhNormal:
        """Each skill's z over its H steps: e [..., H, d_h], z [..., Z] -> TanhNormal [..., H, A].

        Equal to ``forward(e, z[..., None, :].expand_as(...))``; the z part of the first
        layer is computed once per skill (``MLP.forward_grouped``).
        """
        lead, steps = e.shape[:-2], e.shape[-2]
        raw = self.mlp.forward_grouped(
            e.reshape(-1, steps, e.shape[-1]), z.reshape(-1, z.shape[-1])
        )
        return self.head(raw.view(*lead, steps, raw.shape[-1]))

    def act(self, e: Tensor, z: Tensor) -> Tensor:
        """Deterministic action tanh(mu): [..., A]."""
        return self(e, z).mode


class SkillPrior(nn.Module):
    """p(z | h) = Gaussian head of MLP(h) over skills (h = E_psi(s))."""

    def __init__(
        self,
        embed_dim: int,
        skill_dim: int,
        hidden_dim: int,
        num_layers: int,
        activation: str,
        head: HeadSpec,
        *,
        generator: torch.Generator,
    ) -> None:
        super().__init__()
        self.mlp = MLP(
            embed_dim, 2 * skill_dim, hidden_dim, num_layers, activation, generator=generator
        )
        self.head = head

    def forward(self, h: Tensor) -> TanhNormal:
        """h [..., d_h] -> TanhNormal [..., Z]."""
        return self.head(self.mlp(h))


class OpenLoopDecoder(nn.Module):
    """SPiRL's original skill decoder (Pertsch et al. 2020; ``model.skill_decoder: open_loop``):
    the H actions of a skill from z alone, open loop. A 1-layer LSTM reads z at each of the H
    steps; each output goes through Linear(hidden, 2A) and the Gaussian head. Acted with its
    mode, like pi^L. Parameters from the explicit generator (U(+-1/sqrt(hidden)), as nn.LSTM)."""

    def __init__(
        self,
        skill_dim: int,
        action_dim: int,
        horizon: int,
        hidden_dim: int,
        head: HeadSpec,
        *,
        generator: torch.Generator,
    ) -> None:
        super().__init__()
        self.horizon = horizon
        self.lstm = nn.LSTM(skill_dim, hidden_dim, batch_first=True)
        bound = 1.0 / math.sqrt(hidden_dim)
        with torch.no_grad():
            for p in self.lstm.parameters():
                p.copy_(torch.rand(p.shape, generator=generator) * 2 * bound - bound)
        self.out = Linear(hidden_dim, 2 * action_dim, generator=generator)
        self.head = head

    def forward(self, z: Tensor) -> TanhNormal:
        """z [..., Z] -> TanhNormal [..., H, A] over the skill's H actions."""
        lead = z.shape[:-1]
        x = z.reshape(-1, 1, z.shape[-1]).expand(-1, self.horizon, -1)
        out, _ = self.lstm(x)  # [M, H, hidden]
        raw = self.out(out)
        return self.head(raw.reshape(*lead, self.horizon, raw.shape[-1]))

    def act(self, z: Tensor) -> Tensor:
        """The mode tanh(mu) of every step: z [..., Z] -> a [..., H, A]."""
        return self(z).mode
