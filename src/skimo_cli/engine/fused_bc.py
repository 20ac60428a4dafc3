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
read E^L's output of the steps (the Maze MLP encoder reads only e_{tH}, computed separately
with ordinary autograd, so E^L's gradient is the sum of both paths); activations elu, relu or
tanh (the derivative is recovered from the output). ``pretrain_loss`` decides when to use it.
"""

from __future__ import annotations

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


class _FusedBC(torch.autograd.Function):
    """forward(s [M, o], z [G, Z], a [M, A], meta, *E^L params, *pi^L params) -> L_BC (scalar).

    meta = (act, chunk, mean_bound, n_enc). Row r belongs to skill r // (M / G). Parameters are
    (W_1, b_1, ..., W_n, b_n) of E^L then of pi^L, weights ``[in, out]``; pi^L's first weight
    has d_h + Z input rows (e part first, as ``LowLevelPolicy`` concatenates [e; z]).
    """

    @staticmethod
    def forward(ctx, s, z, actions, meta, *params):  # type: ignore[override]
        act, chunk, bound, n_enc = meta
        enc_w, enc_b = params[0 : 2 * n_enc : 2], params[1 : 2 * n_enc : 2]
        pol_w, pol_b = params[2 * n_enc :: 2], params[2 * n_enc + 1 :: 2]
        m_rows, a_dim = actions.shape
        groups = z.shape[0]
        horizon = m_rows // groups
        d_h = enc_w[-1].shape[1]
        act_ = _act_inplace(act)
        need = ctx.needs_input_grad
        grad = any(need)
        # pi^L's first layer: [e; z] @ W + b = e @ W[:d_h] + (z @ W[d_h:] + b), per skill.
        w0e, w0z = pol_w[0][:d_h], pol_w[0][d_h:]
        group_bias = torch.addmm(pol_b[0], z, w0z)  # [G, u]
        chunk = max(horizon, chunk - chunk % horizon)
        scale = 2.0 / (m_rows * a_dim)  # d/d(mode) of the mean of squares
        total = s.new_zeros(())
        n_e, n_p = len(enc_w), len(pol_w)
        if grad:
            g_enc_w = [torch.zeros_like(w) for w in enc_w]
            g_pol_w = [torch.zeros_like(w) for w in pol_w]
            g_enc_b = [torch.zeros_like(b) for b in enc_b]
            g_pol_b = [torch.zeros_like(b) for b in pol_b[1:]]
            g_group = torch.empty_like(group_bias)  # dL/d(group bias), [G, u]
            enc_wt = [w.T for w in enc_w]
            pol_wt = [w0e.T] + [w.T for w in pol_w[1:]]
            # the m half of pi^L's last layer (the log-std half gets no gradient), contiguous:
            # MKL was ~10x slower on the strided [:, :A] views of [u, 2A] than on a copy
            g_last_w = pol_w[-1].new_zeros(pol_w[-1].shape[0], a_dim)
            pol_last_t = pol_w[-1][:, :a_dim].T.contiguous()
        # One set of chunk-sized buffers, reused by every chunk (see nets._act_inplace: fresh
        # allocations are cache-cold). enc_out[i] / pol_out[i]: output of Linear i.
        rows_max = min(chunk, m_rows)
        enc_out = [s.new_empty(rows_max, w.shape[1]) for w in enc_w]
        pol_out = [s.new_empty(rows_max, w.shape[1]) for w in pol_w]
        width = max(w.shape[1] for w in (*enc_w, *pol_w))
        scratch = s.new_empty(rows_max * width)
        pingpong = _PingPong(s.new_empty(rows_max * width), s.new_empty(rows_max * width))

        def buf(flat: Tensor, rows: int, cols: int) -> Tensor:
            return flat[: rows * cols].view(rows, cols)

        for start in range(0, m_rows, chunk):
            stop = min(start + chunk, m_rows)
            rows, g0, g1 = stop - start, start // horizon, stop // horizon
            # --- forward: E^L then pi^L; keep every Linear's input (the chunk stays in cache)
            enc_in = [s[start:stop]]
            for i in range(n_e):
                h = torch.mm(enc_in[i], enc_w[i], out=enc_out[i][:rows]).add_(enc_b[i])
                if i < n_e - 1:
                    act_(h, buf(scratch, rows, h.shape[1]))
                enc_in.append(h)
            pol_in = [enc_in.pop()]  # e = E^L(s), no output activation
            y = torch.mm(pol_in[0], w0e, out=pol_out[0][:rows])
            y.view(g1 - g0, horizon, -1).add_(group_bias[g0:g1, None, :])
            for i in range(1, n_p):
                act_(y, buf(scratch, rows, y.shape[1]))
                pol_in.append(y)
                y = torch.mm(y, pol_w[i], out=pol_out[i][:rows]).add_(pol_b[i])
            # --- loss: mode = tanh(loc), loc = b * tanh(m / b)  (gaussian_head)
            t = torch.tanh(y[:, :a_dim] / bound)  # [rows, A]
            mode = torch.tanh(t * bound)
            diff = mode - actions[start:stop]
            total += diff.square().sum()
            if not grad:
                continue
            # dL/dm = scale * diff * (1 - mode^2) * (1 - t^2); the log-std half gets 0.
            g_m = diff.mul_(scale).mul_(1.0 - mode.square_()).mul_(1.0 - t.square_())
            g_last_w.addmm_(pol_in[-1].T, g_m)
            g_pol_b[-1][:a_dim] += g_m.sum(0)
            # g lives in one of the two ping-pong buffers; each op writes to the other.
            nxt = pingpong.next
            g = torch.mm(g_m, pol_last_t, out=nxt(rows, pol_last_t.shape[1]))
            for i in range(n_p - 2, -1, -1):  # through act, then Linear i of pi^L
                g = _mul_act_grad(act, g, pol_in[i + 1], nxt(rows, g.shape[1]))
                if i == 0:
                    g_pol_w[0][:d_h].addmm_(pol_in[0].T, g)
                    torch.sum(g.view(g1 - g0, horizon, -1), dim=1, out=g_group[g0:g1])
                else:
                    g_pol_w[i].addmm_(pol_in[i].T, g)
                    g_pol_b[i - 1] += g.sum(0)
                g = torch.mm(g, pol_wt[i], out=nxt(rows, pol_wt[i].shape[1]))
            # g = dL/de for the chunk; E^L backward (no activation after its last layer)
            for i in range(n_e - 1, -1, -1):
                if i < n_e - 1:
                    g = _mul_act_grad(act, g, enc_in[i + 1], nxt(rows, g.shape[1]))
                g_enc_w[i].addmm_(enc_in[i].T, g)
                g_enc_b[i] += g.sum(0)
                if i > 0:
                    g = torch.mm(g, enc_wt[i], out=nxt(rows, enc_wt[i].shape[1]))
        loss = total / (m_rows * a_dim)
        if grad:
            # group bias = z @ W[d_h:] + b_1: its gradient reaches W[d_h:], b_1 and z.
            g_pol_w[-1][:, :a_dim] = g_last_w
            g_pol_w[0][d_h:] = z.T @ g_group
            g_z = g_group @ w0z.T
            grads = []
            for w, b in zip(g_enc_w, g_enc_b, strict=True):
                grads += [w, b]
            grads += [g_pol_w[0], g_group.sum(0)]
            for w, b in zip(g_pol_w[1:], g_pol_b, strict=True):
                grads += [w, b]
            ctx.grads = grads
            ctx.g_z = g_z
        return loss

    @staticmethod
    def backward(ctx, grad_loss):  # type: ignore[override]
        gz = ctx.g_z * grad_loss if ctx.needs_input_grad[1] else None
        param_grads = [
            (g * grad_loss) if need else None
            for g, need in zip(ctx.grads, ctx.needs_input_grad[4:], strict=True)
        ]
        return (None, gz, None, None, *param_grads)


def fused_bc(
    encoder: MLP, policy: MLP, mean_bound: float, s: Tensor, z: Tensor, actions: Tensor
) -> Tensor:
    """L_BC = mean (tanh(mean_bound * tanh(m / mean_bound)) - a)^2 over all rows and dims.

    s [M, obs_dim] (preprocessed states of the primitive steps), z [G, Z] (skill of each group
    of M / G consecutive rows), actions [M, A]; ``encoder`` is E^L's MLP, ``policy`` pi^L's MLP
    over [e; z]. Gradients reach both MLPs' parameters and z (not s or actions).
    """
    if encoder.activation != policy.activation or encoder.activation == "silu":
        raise ValueError("fused_bc needs one activation among elu, relu, tanh for both MLPs")
    m_rows = s.shape[0]
    if m_rows % z.shape[0]:
        raise ValueError(f"{m_rows} rows do not split into {z.shape[0]} equal skill groups")
    params = [
        p for mlp in (encoder, policy) for layer in mlp.layers for p in (layer.weight, layer.bias)
    ]
    # CPU: CHUNK_ROWS per thread (each thread's share of a chunk stays in its own core's cache;
    # at 2 threads 2,048-row chunks measured 58 % of peak against 51 % for 1,024).
    chunk = CHUNK_ROWS * torch.get_num_threads() if s.device.type == "cpu" else m_rows
    meta = (encoder.activation, chunk, float(mean_bound), len(encoder.layers))
    return _FusedBC.apply(s.contiguous(), z, actions.contiguous(), meta, *params)
