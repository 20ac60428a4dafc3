"""Fused low-level behaviour cloning: L_BC through E^L and pi^L, one row chunk at a time.

The pre-training update spends most of its FLOPs on two MLPs over all B*N*H primitive steps
(E^L and pi^L, 40 of the 52.5 GFLOP of a Maze update, benchmarks/pretrain.py). Run as two
ordinary autograd MLPs, every layer's activations over the 51,200 rows are written to memory in
the forward and read back in the backward; on our 2-core host that traffic made those matmuls
run at ~60% of their in-cache speed. L_BC (algorithm.md §2.2, Eq. 5) is a sum of per-row terms,

    L_BC = mean_{k, a} (tanh(b * tanh(m_k / b)) - a_k)^2,
    [m_k; l_k] = pi^L(E^L(s_k), z_{k // H}),

so its gradient can be computed row chunk by row chunk: forward through E^L and pi^L, the loss
and its derivative, backward through pi^L and E^L, all while the chunk's activations are still
in cache. ``fused_bc`` does that in the forward pass and keeps only the accumulated parameter
gradients and dL/dz; the autograd backward then just scales them by the incoming gradient.

The values equal the two-MLP computation up to float summation order (tested against plain
autograd, gradients of every parameter and of z). What it needs: the skill encoder must not
read E^L's output of the other steps (the Maze MLP encoder reads only e_{tH}; ``pretrain_loss``
computes those with ordinary autograd and passes them in as ``e0``, so E^L's gradient is the
sum of both paths); activations elu, relu or tanh (the derivative is recovered from the
output). ``pretrain_loss`` decides when to use it.

With T torch threads a chunk has T * CHUNK_ROWS rows (each op splits it across the threads).
Running T row ranges in T Python threads with one intra-op thread each was tried: no faster on
our 2-core host (55 % vs 54 % of the 2-thread peak), so it is not done.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from skimo_cli.engine.nets import MLP, _act_inplace, _mul_act_grad

CHUNK_ROWS = 1024  # rows per chunk and thread: ~5 MB of activations (both MLPs); best of 256-4096


class _PingPong:
    """Two flat buffers handed out alternately as [rows, cols] views: an op reading the last
    view writes into the next one, never into its own input."""

    def __init__(self, a: Tensor, b: Tensor) -> None:
        self.bufs, self.k = (a, b), 0

    def next(self, rows: int, cols: int) -> Tensor:
        flat, self.k = self.bufs[self.k], 1 - self.k
        return flat[: rows * cols].view(rows, cols)


@dataclass
class _Weights:
    """The two MLPs' parameters as the kernel reads them (see :class:`_FusedBC`)."""

    act: str
    bound: float
    enc_w: list[Tensor]
    enc_b: list[Tensor]
    pol_w: list[Tensor]  # pi^L's first weight here is its e part W[:d_h]
    pol_b: list[Tensor]  # pi^L's first bias is folded into the per-skill group bias
    group_bias: Tensor  # [G, u]: z @ W[d_h:] + b_1
    horizon: int
    a_dim: int
    scale: float  # dL/d(mode) = scale * diff (mean of squares over M*A)
    enc_wt: list[Tensor] = field(default_factory=list)
    pol_wt: list[Tensor] = field(default_factory=list)
    last_m_t: Tensor | None = None  # [A, u]: the m half of pi^L's last weight, transposed


@dataclass
class _Sums:
    """The loss sum and the gradient accumulators of one pass over the rows."""

    loss: Tensor
    enc_w: list[Tensor]
    enc_b: list[Tensor]
    pol_w: list[Tensor]  # [0]: the e part of layer 1
    pol_b: list[Tensor]  # biases of layers 2..n (layer 1's is in the group bias)
    last_m: Tensor  # [u, A]: gradient of the m half of pi^L's last weight


def _run(
    w: _Weights, s: Tensor, actions: Tensor, chunk: int, grad: bool, g_group: Tensor | None,
    e0: Tensor | None, g_e0: Tensor | None,
) -> _Sums:  # fmt: skip
    """All rows in chunks of ``chunk`` (a multiple of H): forward, loss, and with ``grad`` the
    backward, accumulating into a fresh :class:`_Sums` and writing dL/d(group bias) into
    g_group. With ``e0`` [G, d_h], ``s`` holds only the other H - 1 steps of every skill
    ([G * (H - 1), o]): E^L runs on those, each skill's first embedding is e0's row, and
    dL/d(e0) goes into g_e0 instead of through E^L."""
    act_ = _act_inplace(w.act)
    horizon, a_dim = w.horizon, w.a_dim
    n_e, n_p = len(w.enc_w), len(w.pol_w)
    new = s.new_zeros
    part = _Sums(
        new(()),
        [torch.zeros_like(x) for x in w.enc_w] if grad else [],
        [torch.zeros_like(x) for x in w.enc_b] if grad else [],
        [torch.zeros_like(x) for x in w.pol_w[:-1]] if grad else [],
        [torch.zeros_like(x) for x in w.pol_b[1:-1]] + [new(a_dim)] if grad else [],
        new(w.pol_w[-1].shape[0], a_dim) if grad else new(0),
    )
    # One set of chunk-sized buffers, reused by every chunk (see nets._act_inplace: fresh
    # allocations are cache-cold). enc_out[i] / pol_out[i]: output of Linear i.
    m_rows = actions.shape[0]
    rest = horizon - 1 if e0 is not None else horizon  # E^L rows per skill in this pass
    rows_max = min(chunk, m_rows)
    enc_out = [s.new_empty(rows_max, x.shape[1]) for x in w.enc_w]
    e_buf = s.new_empty(rows_max, w.pol_w[0].shape[0]) if e0 is not None else None
    pol_out = [s.new_empty(rows_max, x.shape[1]) for x in w.pol_w]
    width = max(x.shape[1] for x in (*w.enc_w, *w.pol_w))
    scratch = s.new_empty(rows_max * width)
    nxt = _PingPong(s.new_empty(rows_max * width), s.new_empty(rows_max * width)).next
    for start in range(0, m_rows, chunk):
        stop = min(start + chunk, m_rows)
        rows, g0, g1 = stop - start, start // horizon, stop // horizon
        ng, e_rows = g1 - g0, (g1 - g0) * rest
        # --- forward: E^L then pi^L; keep every Linear's input (the chunk stays in cache)
        enc_in = [s[g0 * rest : g1 * rest]]
        for i in range(n_e if e_rows else 0):
            h = torch.mm(enc_in[i], w.enc_w[i], out=enc_out[i][:e_rows]).add_(w.enc_b[i])
            if i < n_e - 1:
                act_(h, scratch[: e_rows * h.shape[1]].view(e_rows, -1))
            enc_in.append(h)
        if e0 is None:
            pol_in = [enc_in.pop()]  # e = E^L(s), no output activation
        else:  # [e0 of the skill; E^L of its other H - 1 steps]
            assert e_buf is not None
            e = e_buf[:rows]
            ev = e.view(ng, horizon, -1)
            ev[:, 0] = e0[g0:g1]
            if e_rows:
                ev[:, 1:] = enc_in.pop().view(ng, rest, -1)
            pol_in = [e]
        y = torch.mm(pol_in[0], w.pol_w[0], out=pol_out[0][:rows])
        y.view(g1 - g0, horizon, -1).add_(w.group_bias[g0:g1, None, :])
        for i in range(1, n_p):
            act_(y, scratch[: rows * y.shape[1]].view(rows, -1))
            pol_in.append(y)
            y = torch.mm(y, w.pol_w[i], out=pol_out[i][:rows]).add_(w.pol_b[i])
        # --- loss: mode = tanh(loc), loc = b * tanh(m / b)  (gaussian_head)
        t = torch.tanh(y[:, :a_dim] / w.bound)  # [rows, A]
        mode = torch.tanh(t * w.bound)
        diff = mode - actions[start:stop]
        part.loss += diff.square().sum()
        if not grad:
            continue
        # dL/dm = scale * diff * (1 - mode^2) * (1 - t^2); the log-std half gets 0.
        g_m = diff.mul_(w.scale).mul_(1.0 - mode.square_()).mul_(1.0 - t.square_())
        part.last_m.addmm_(pol_in[-1].T, g_m)
        part.pol_b[-1] += g_m.sum(0)
        # g lives in one of the two ping-pong buffers; each op writes to the other.
        assert w.last_m_t is not None and g_group is not None  # set when grad is needed
        g = torch.mm(g_m, w.last_m_t, out=nxt(rows, w.last_m_t.shape[1]))
        for i in range(n_p - 2, -1, -1):  # through act, then Linear i of pi^L
            g = _mul_act_grad(w.act, g, pol_in[i + 1], nxt(rows, g.shape[1]))
            part.pol_w[i].addmm_(pol_in[i].T, g)
            if i == 0:
                torch.sum(g.view(g1 - g0, horizon, -1), dim=1, out=g_group[g0:g1])
            else:
                part.pol_b[i - 1] += g.sum(0)
            g = torch.mm(g, w.pol_wt[i], out=nxt(rows, w.pol_wt[i].shape[1]))
        # g = dL/de for the chunk; E^L backward (no activation after its last layer)
        if e0 is not None:
            assert g_e0 is not None
            gv = g.view(ng, horizon, -1)
            g_e0[g0:g1] = gv[:, 0]
            if e_rows:
                g_rest = nxt(e_rows, g.shape[1])
                g_rest.view(ng, rest, -1).copy_(gv[:, 1:])
                g = g_rest
        for i in range(n_e - 1, -1, -1) if e_rows else ():
            if i < n_e - 1:
                g = _mul_act_grad(w.act, g, enc_in[i + 1], nxt(e_rows, g.shape[1]))
            part.enc_w[i].addmm_(enc_in[i].T, g)
            part.enc_b[i] += g.sum(0)
            if i > 0:
                g = torch.mm(g, w.enc_wt[i], out=nxt(e_rows, w.enc_wt[i].shape[1]))
    return part


class _FusedBC(torch.autograd.Function):
    """forward(s, e0, z [G, Z], a [M, A], meta, *E^L params, *pi^L params) -> L_BC (scalar).

    s: [M, o] states, or with e0 [G, d_h] (the skills' first embeddings, computed by the
    caller) [G * (H - 1), o], the other steps of every skill (see :func:`_run`). meta = (act,
    chunk, mean_bound, n_enc). Row r of the M belongs to skill r // (M / G). Parameters are
    (W_1, b_1, ..., W_n, b_n) of E^L then of pi^L, weights ``[in, out]``; pi^L's first weight
    has d_h + Z input rows (e part first, as ``LowLevelPolicy`` concatenates [e; z]).
    """

    @staticmethod
    def forward(ctx, s, e0, z, actions, meta, *params):  # type: ignore[override]
        act, chunk, bound, n_enc = meta
        enc_w, enc_b = list(params[0 : 2 * n_enc : 2]), list(params[1 : 2 * n_enc : 2])
        pol_w, pol_b = list(params[2 * n_enc :: 2]), list(params[2 * n_enc + 1 :: 2])
        m_rows, a_dim = actions.shape
        groups = z.shape[0]
        horizon = m_rows // groups
        d_h = enc_w[-1].shape[1]
        grad = any(ctx.needs_input_grad)
        # pi^L's first layer: [e; z] @ W + b = e @ W[:d_h] + (z @ W[d_h:] + b), per skill.
        w0z = pol_w[0][d_h:]
        w = _Weights(
            act, bound, enc_w, enc_b, [pol_w[0][:d_h], *pol_w[1:]], pol_b,
            torch.addmm(pol_b[0], z, w0z), horizon, a_dim, 2.0 / (m_rows * a_dim),
        )  # fmt: skip
        if grad:
            w.enc_wt = [x.T for x in enc_w]
            w.pol_wt = [x.T for x in w.pol_w]
            # the m half of pi^L's last layer (the log-std half gets no gradient), contiguous:
            # MKL was ~10x slower on the strided [:, :A] views of [u, 2A] than on a copy
            w.last_m_t = pol_w[-1][:, :a_dim].T.contiguous()
        g_group = torch.empty_like(w.group_bias) if grad else None  # dL/d(group bias) [G, u]
        g_e0 = torch.empty_like(e0) if grad and e0 is not None else None
        chunk = max(horizon, chunk - chunk % horizon)
        first = _run(w, s, actions, chunk, grad, g_group, e0, g_e0)
        loss = first.loss / (m_rows * a_dim)
        if grad:
            assert g_group is not None
            # group bias = z @ W[d_h:] + b_1: its gradient reaches W[d_h:], b_1 and z.
            g_w0 = torch.cat([first.pol_w[0], z.T @ g_group])
            g_last = torch.zeros_like(pol_w[-1])
            g_last[:, :a_dim] = first.last_m
            g_last_b = torch.zeros_like(pol_b[-1])
            g_last_b[:a_dim] = first.pol_b[-1]
            g_pol_w = [g_w0, *first.pol_w[1:], g_last]
            g_pol_b = [g_group.sum(0), *first.pol_b[:-1], g_last_b]
            grads = []
            for gw, gb in zip(first.enc_w + g_pol_w, first.enc_b + g_pol_b, strict=True):
                grads += [gw, gb]
            ctx.grads = grads
            ctx.g_z = g_group @ w0z.T
            ctx.g_e0 = g_e0
        return loss

    @staticmethod
    def backward(ctx, grad_loss):  # type: ignore[override]
        need = ctx.needs_input_grad
        ge0 = ctx.g_e0 * grad_loss if need[1] else None
        gz = ctx.g_z * grad_loss if need[2] else None
        param_grads = [
            (g * grad_loss) if n else None for g, n in zip(ctx.grads, need[5:], strict=True)
        ]
        return (None, ge0, gz, None, None, *param_grads)


def fused_bc(
    encoder: MLP,
    policy: MLP,
    mean_bound: float,
    s: Tensor,
    z: Tensor,
    actions: Tensor,
    e0: Tensor | None = None,
) -> Tensor:
    """L_BC = mean (tanh(mean_bound * tanh(m / mean_bound)) - a)^2 over all rows and dims.

    s [M, obs_dim] (preprocessed states of the primitive steps), z [G, Z] (skill of each group
    of M / G consecutive rows), actions [M, A]; ``encoder`` is E^L's MLP, ``policy`` pi^L's MLP
    over [e; z]. Gradients reach both MLPs' parameters and z (not s or actions).

    ``e0`` [G, d_h]: E^L of every skill's first state, already computed by the caller (the
    skill encoder reads it): it is used instead of running E^L on those rows again, and
    L_BC's gradient with respect to them flows back through ``e0`` (into the caller's E^L
    graph, where it joins the skill encoder's), so E^L's forward and backward over those
    rows are done once, not twice.
    """
    if encoder.activation != policy.activation or encoder.activation == "silu":
        raise ValueError("fused_bc needs one activation among elu, relu, tanh for both MLPs")
    if len(policy.layers) < 2:
        raise ValueError("fused_bc needs pi^L with at least 2 Linear layers")
    m_rows, groups = s.shape[0], z.shape[0]
    if m_rows % groups:
        raise ValueError(f"{m_rows} rows do not split into {groups} equal skill groups")
    if e0 is not None:
        if e0.shape != (groups, encoder.out_dim):
            raise ValueError(f"e0 must be [{groups}, {encoder.out_dim}] (got {tuple(e0.shape)})")
        s = s.reshape(groups, m_rows // groups, -1)[:, 1:].reshape(-1, s.shape[-1])
    params = [
        p for mlp in (encoder, policy) for layer in mlp.layers for p in (layer.weight, layer.bias)
    ]
    # CPU: CHUNK_ROWS per thread (at 2 threads 2,048-row chunks measured 58 % of the peak
    # against 51 % for 1,024); elsewhere one chunk.
    chunk = CHUNK_ROWS * torch.get_num_threads() if s.device.type == "cpu" else m_rows
    meta = (encoder.activation, chunk, float(mean_bound), len(encoder.layers))
    return _FusedBC.apply(s.contiguous(), e0, z, actions.contiguous(), meta, *params)
