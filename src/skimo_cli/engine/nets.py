"""Network building blocks: MLPs, the Critic head block and batched ensembles (algorithm.md §1.1).

No algorithm logic lives here. Three facts of the spec shape this module:

* **MLP** = Linear layers ``in -> u -> ... -> u -> out`` with the activation *between* layers and
  no output activation, no LayerNorm, no dropout; every Linear gets an orthogonal weight
  (gain 1) and a zero bias. ``num_layers`` counts Linear layers (Table 2: 5).
* **Critic head** (the reward model is E=1 heads, the twin Q E=2): Linear(in, u) with PyTorch's
  default init -> LayerNorm(u) -> Tanh -> MLP(u -> ... -> 1) whose last Linear is orthogonal
  with gain 0.01. The heads are independent networks; here they are *stacked* (weights
  ``[E, in, out]``) and run with one batched matmul per layer instead of a Python loop (the
  first layer, LayerNorm and tanh as :class:`_CriticInput`, the hidden layers' bias and ELU
  fused after their bmm as :class:`_EnsembleLinearELU`; ``Critic._plain`` is the plain
  autograd reference they are tested against).
* Every initialiser takes an explicit ``torch.Generator`` (same seed -> same weights).

Design note (deliberate departure from ``nn.Linear``): weights are stored as ``[in, out]``
(``x @ W + b``), not ``[out, in]``. On our CPU build (torch 2.13, MKL), ``addmm(b, x, W.t())``
with a transposed weight and a bias -- what ``F.linear`` does -- took 45 ms for a
[51200, 128] x [128, 128] layer against 11 ms with a contiguous ``[in, out]`` weight, and the
pre-training update is dominated by such matmuls over B*N*H rows. The big MLPs also run
through a chunked, fused forward/backward (:class:`_FusedMLP`) that keeps each row chunk's
activations in cache across layers; its gradients equal plain autograd's (tested).
``SKIMO_FUSED=0`` (``device.fused_enabled``) runs every module's plain-autograd reference
instead (``MLP._plain``, ``Critic._plain``): the A/B of issue 28 that keeps these functions.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import cast

import torch
from torch import Tensor, nn

from skimo_cli.engine import native
from skimo_cli.engine.device import fused_enabled

ACTIVATIONS = ("elu", "relu", "silu", "tanh")

# ------------------------------------------------------------------------------------------------
# Initialisers (all take a generator; no global RNG)


def orthogonal_(weight: Tensor, gain: float, generator: torch.Generator) -> Tensor:
    """Orthogonal init of a ``[in, out]`` weight in place (Haar, as ``nn.init.orthogonal_``)."""
    with torch.no_grad():
        # nn.init.orthogonal_ on the [out, in] view: same distribution as nn.Linear's weight.
        nn.init.orthogonal_(weight.T, gain=gain, generator=generator)
    return weight


def default_linear_init_(weight: Tensor, bias: Tensor, generator: torch.Generator) -> None:
    """PyTorch's default ``nn.Linear`` init for a ``[..., in, out]`` weight: U(+-1/sqrt(in))."""
    fan_in = weight.shape[-2]
    bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
    with torch.no_grad():
        weight.uniform_(-bound, bound, generator=generator)
        bias.uniform_(-bound, bound, generator=generator)


# ------------------------------------------------------------------------------------------------
# Activations. ELU comes from engine/native.py: one native pass where it applies, else
# clamp(x, 0, e^x - 1) in PyTorch ops (identical to ELU(alpha=1) up to 6e-8 absolute).


def _elu_(x: Tensor, buf: Tensor | None = None) -> Tensor:
    """ELU in place (``native.elu_``); ``buf``: scratch of x's shape for the PyTorch path."""
    return native.elu_(x, buf)


def _act_inplace(name: str) -> Callable[..., Tensor]:
    """In-place activation ``f(x, buf=None)``; ``buf`` is optional scratch of x's shape.

    Reusing one scratch buffer per chunk matters on CPU: a fresh allocation lands on
    cache-cold memory, and its first writes cost more than the element-wise op itself
    (measured: clamp_max on a [1020, 128] chunk 64 us into a new tensor, 25 us into a reused one).
    """
    return {
        "elu": _elu_,
        "relu": lambda x, buf=None: torch.relu_(x),
        "tanh": lambda x, buf=None: torch.tanh_(x),
    }[name]


class _ELU(torch.autograd.Function):
    """ELU (alpha = 1) with a two-pass backward: elu'(x) = 1 + min(elu(x), 0).

    Forward: ``native.elu_out`` (one native pass, or clamp(x, 0, e^x - 1) in 3 PyTorch passes);
    backward from the output (:func:`_mul_act_grad`). Autograd through the clamp formula
    costs about 8 element-wise passes in the backward, this one 2 (measured: the downstream
    update's critic backward roughly halves, benchmarks/rl_update.py).
    """

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # type: ignore[override]
        out = native.elu_out(x, torch.empty_like(x))
        ctx.save_for_backward(out)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        (out,) = ctx.saved_tensors
        return _mul_act_grad("elu", grad.contiguous(), out)


def activation_fn(name: str) -> Callable[[Tensor], Tensor]:
    """Out-of-place activation for the small, plain-autograd paths (same ELU formula)."""
    if name == "elu":
        return _ELU.apply
    return {"relu": torch.relu, "tanh": torch.tanh, "silu": torch.nn.functional.silu}[name]


CHUNK_ELEMS = 1 << 17  # elements of a chunk's widest activation (512 KiB of float32)
LEAN_ELEMS = 1 << 16  # at most this many elements in the widest activation: the small-M path


def _chunk_rows(x: Tensor, widths: list[int]) -> int:
    """Rows per chunk: ~512 KiB of the widest activation per torch thread (a few stay in L2)."""
    if x.device.type != "cpu":
        return max(1, x.shape[0])
    return max(256, CHUNK_ELEMS * torch.get_num_threads() // max(widths))


# ------------------------------------------------------------------------------------------------
# Fused, chunked MLP forward/backward


def _mul_act_grad(name: str, g: Tensor, out: Tensor, buf: Tensor | None = None) -> Tensor:
    """g * act'(pre), with act' written as a function of the activation's *output* (2 passes).

    The result goes into ``buf`` (g's shape, not g itself) when given, else a new tensor.
    """
    if name == "elu":  # out > 0: 1;  out <= 0: exp(pre) = out + 1  ->  g * (1 + min(out, 0))
        dst = torch.empty_like(g) if buf is None else buf
        if native.try_elu_grad(g, out, dst):
            return dst
        t = torch.clamp_max(out, 0.0, out=dst)
        return torch.addcmul(g, g, t, out=t)
    if name == "tanh":  # 1 - out^2
        t = torch.square(out, out=buf)
        return torch.addcmul(g, g, t, value=-1.0, out=t)
    if name == "relu":
        return torch.mul(g, out > 0, out=buf)
    raise ValueError(f"no output-form derivative for {name!r}")


class _FusedMLP(torch.autograd.Function):
    """y = L_n(act(... act(L_1(x)))) with L_i(x) = x @ W_i + b_i, over row chunks.

    forward(x [M, in], act, chunk, W_1, b_1, ..., W_n, b_n) -> [M, out]. b_1 may be [G, out_1]
    instead of [out_1]: a per-group bias, row r getting b_1[r // (M/G)] (how pi^L adds its
    per-skill z term without materialising [e; z]). Saves the input of every Linear (x and the
    post-activation outputs) and recovers the activation derivative from the output (elu,
    relu, tanh). backward walks the same chunks in reverse layer order, accumulating dW with
    ``addmm_`` and db with row sums. ``chunk`` must be a multiple of the group size.
    """

    @staticmethod
    def forward(ctx, x: Tensor, act: str, chunk: int, *params: Tensor) -> Tensor:  # type: ignore[override]
        weights, biases = params[0::2], params[1::2]
        n, m = len(weights), x.shape[0]
        group = m // biases[0].shape[0] if biases[0].dim() == 2 else 0
        act_ = _act_inplace(act)
        need_grad = any(ctx.needs_input_grad)
        ctx.act, ctx.chunk, ctx.n, ctx.group = act, chunk, n, group
        ctx.bias0_shape = biases[0].shape
        # small M: whole tensors, no splitting or staging buffers (their set-up costs more than
        # the cache-cold allocations they avoid at this size)
        ctx.lean = m <= chunk and m * max(w.shape[1] for w in weights) <= LEAN_ELEMS
        if ctx.lean:
            h, hidden = x, []
            for i in range(n):
                y = torch.mm(h, weights[i])
                if i == 0 and group:
                    y.view(-1, group, y.shape[1]).add_(biases[0][:, None, :])
                else:
                    y.add_(biases[i])
                if i < n - 1:
                    act_(y)
                    hidden.append(y)
                h = y
            if need_grad:
                ctx.save_for_backward(x, *hidden, *weights)
            return h
        final = x.new_empty(m, weights[-1].shape[1])
        # Keep every layer's output for backward (or, without grad, chunk temporaries only).
        outs = [x.new_empty(m, w.shape[1]) for w in weights[:-1]] + [final] if need_grad else None
        out_chunks = [o.split(chunk) for o in outs] if outs is not None else None
        final_chunks = final.split(chunk)
        gbias_chunks = biases[0].split(chunk // group) if group else None
        # Chunk-sized scratch reused by every chunk (fresh allocations are cache-cold, see
        # _act_inplace): the activation's temporary, and two ping-pong layer outputs without grad.
        rows_max = min(chunk, m)
        width = max(w.shape[1] for w in weights)
        scratch = x.new_empty(rows_max * width)
        ping = [x.new_empty(rows_max * width) for _ in range(2)] if outs is None else None
        for c, h in enumerate(x.split(chunk)):
            rows = h.shape[0]
            for i in range(n):
                cols = weights[i].shape[1]
                if out_chunks is not None:
                    dst = out_chunks[i][c]
                elif i == n - 1:
                    dst = final_chunks[c]
                else:
                    assert ping is not None  # no saved outputs: the ping-pong buffers
                    dst = ping[i % 2][: rows * cols].view(rows, cols)
                torch.mm(h, weights[i], out=dst)
                if i == 0 and gbias_chunks is not None:  # per-group bias, broadcast over rows
                    dst.view(-1, group, cols).add_(gbias_chunks[c][:, None, :])
                else:  # mm, then the bias: addmm (a beta=1 GEMM) ran 10-30% slower here
                    dst.add_(biases[i])
                h = dst
                if i < n - 1:
                    act_(h, scratch[: rows * cols].view(rows, cols))
        if outs is not None:  # need_grad
            ctx.save_for_backward(x, *outs[:-1], *weights)
        return final

    @staticmethod
    def backward(ctx, grad_out: Tensor):  # type: ignore[override]
        n, chunk, act, group = ctx.n, ctx.chunk, ctx.act, ctx.group
        saved = ctx.saved_tensors
        x, hidden, weights = saved[0], saved[1:n], saved[n:]
        w_t = [w.T for w in weights]
        # Which parameter gradients are wanted: none for parameters without grad (the actor's
        # calls through D with its parameters frozen), so their dW GEMMs and bias sums are skipped.
        need_w = ctx.needs_input_grad[3::2]
        need_b = ctx.needs_input_grad[4::2]
        if ctx.lean:  # the small-M path of forward: plain matmuls on whole tensors
            ins = (x, *hidden)
            g = grad_out.contiguous()
            grads_w: list[Tensor | None] = [None] * (2 * n)
            gx = None
            for i in range(n - 1, -1, -1):
                if i < n - 1:
                    g = _mul_act_grad(act, g, ins[i + 1])
                if need_w[i]:
                    grads_w[2 * i] = torch.mm(ins[i].T, g)
                if need_b[i]:
                    grads_w[2 * i + 1] = (
                        g.view(-1, group, g.shape[1]).sum(1) if i == 0 and group else g.sum(0)
                    )
                if i > 0:
                    g = torch.mm(g, w_t[i])
                elif ctx.needs_input_grad[0]:
                    gx = torch.mm(g, w_t[0])
            return (gx, None, None, *grads_w)
        in_chunks = [t.split(chunk) for t in (x, *hidden)]  # inputs of Linear i, by chunk
        grad_chunks = grad_out.contiguous().split(chunk)
        num = len(grad_chunks)
        gw = [torch.zeros_like(w) if need_w[i] else None for i, w in enumerate(weights)]
        gb_part = [  # per-chunk bias-grad sums
            w.new_empty(num, w.shape[1]) if need_b[i] else None for i, w in enumerate(weights)
        ]
        gb0 = x.new_empty(ctx.bias0_shape) if group and need_b[0] else None
        gb0_chunks = gb0.split(chunk // group) if gb0 is not None else None
        gx = torch.empty_like(x) if ctx.needs_input_grad[0] else None
        gx_chunks = gx.split(chunk) if gx is not None else None
        # Two chunk-sized buffers, reused: each op reads g from one and writes the other.
        rows_max = grad_chunks[0].shape[0]
        width = max(w.shape[0] for w in weights)
        bufs = [x.new_empty(rows_max * width) for _ in range(2)]
        for c in range(num):
            g = grad_chunks[c]
            rows, k = g.shape[0], 0
            for i in range(n - 1, -1, -1):
                if i < n - 1:  # through the activation
                    cols = g.shape[1]
                    dst = bufs[k][: rows * cols].view(rows, cols)
                    g, k = _mul_act_grad(act, g, in_chunks[i + 1][c], dst), 1 - k
                w_grad, b_part = gw[i], gb_part[i]
                if w_grad is not None:
                    w_grad.addmm_(in_chunks[i][c].T, g)
                if i == 0 and gb0_chunks is not None:
                    torch.sum(g.view(-1, group, g.shape[1]), dim=1, out=gb0_chunks[c])
                elif b_part is not None and not (i == 0 and group):
                    torch.sum(g, 0, out=b_part[c])
                if i > 0:
                    cols = w_t[i].shape[1]
                    dst = bufs[k][: rows * cols].view(rows, cols)
                    g, k = torch.mm(g, w_t[i], out=dst), 1 - k
                elif gx_chunks is not None:
                    torch.mm(g, w_t[0], out=gx_chunks[c])
        gb = [
            gb0 if (i == 0 and group) else None if part is None else part.sum(0)
            for i, part in enumerate(gb_part)
        ]
        grads: list[Tensor | None] = [gx, None, None]
        for w_grad, b_grad in zip(gw, gb, strict=True):
            grads += [w_grad, b_grad]
        return tuple(grads)


# ------------------------------------------------------------------------------------------------
# Modules


class Linear(nn.Module):
    """y = x @ W + b with W stored ``[in, out]``. Orthogonal(gain) weight, zero bias."""

    def __init__(
        self, in_dim: int, out_dim: int, *, generator: torch.Generator, gain: float = 1.0
    ) -> None:
        super().__init__()
        self.in_dim, self.out_dim = in_dim, out_dim
        self.weight = nn.Parameter(torch.empty(in_dim, out_dim))
        self.bias = nn.Parameter(torch.zeros(out_dim))
        orthogonal_(self.weight, gain, generator)

    def forward(self, x: Tensor) -> Tensor:
        """x [..., in] -> [..., out]."""
        lead = x.shape[:-1]
        y = torch.addmm(self.bias, x.reshape(-1, self.in_dim), self.weight)
        return y.view(*lead, self.out_dim)


class MLP(nn.Module):
    """``num_layers`` Linear layers in -> hidden -> ... -> hidden -> out, activation between.

    Orthogonal init gain 1 and zero bias for every layer except the last, whose gain is
    ``out_gain`` (1 unless a caller asks otherwise). No output activation. ``forward`` runs
    the chunked fused kernel (:class:`_FusedMLP`); ``_plain`` is the plain-autograd reference
    (used for silu and under ``SKIMO_FUSED=0``).
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden_dim: int,
        num_layers: int,
        activation: str,
        *,
        generator: torch.Generator,
        out_gain: float = 1.0,
    ) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1 (got {num_layers})")
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS} (got {activation!r})")
        dims = [in_dim] + [hidden_dim] * (num_layers - 1) + [out_dim]
        self.layers = nn.ModuleList(
            Linear(
                dims[i],
                dims[i + 1],
                generator=generator,
                gain=out_gain if i == num_layers - 1 else 1.0,
            )
            for i in range(num_layers)
        )
        self.in_dim, self.out_dim, self.activation = in_dim, out_dim, activation

    def forward(self, x: Tensor) -> Tensor:
        """x [..., in] -> [..., out]."""
        lead = x.shape[:-1]
        x2 = x.reshape(-1, self.in_dim).contiguous()
        # silu: its derivative is not recoverable from the output, so plain autograd
        if self.activation == "silu" or not fused_enabled():
            return self._plain(x2).view(*lead, self.out_dim)
        first = self.linears[0]
        return self._fused(x2, first.weight, first.bias, 1).view(*lead, self.out_dim)

    def forward_grouped(self, x: Tensor, extra: Tensor) -> Tensor:
        """MLP([x_r; extra_g]) where each extra row is shared by a group of consecutive x rows.

        x [G, K, d1], extra [G, d2] with d1 + d2 = in -> [G, K, out]. Same value as
        ``forward(cat([x, extra[:, None].expand(G, K, d2)], -1))`` without materialising the
        concatenation: the first layer is x @ W[:d1] + (extra @ W[d1:] + b), the second term
        computed once per group.
        """
        g, k, d1 = x.shape
        if self.activation == "silu" or not fused_enabled():
            return self.forward(torch.cat([x, extra[:, None].expand(g, k, -1)], -1))
        w0, b0 = self.linears[0].weight, self.linears[0].bias
        group_bias = torch.addmm(b0, extra, w0[d1:])  # [G, out_1]
        x2 = x.reshape(g * k, d1).contiguous()
        return self._fused(x2, w0[:d1], group_bias, k).view(g, k, self.out_dim)

    def _fused(self, x2: Tensor, w0: Tensor, b0: Tensor, group: int) -> Tensor:
        layers = list(self.linears)  # (slicing an nn.ModuleList builds a new one: ~30 us)
        params = [w0, b0] + [p for layer in layers[1:] for p in (layer.weight, layer.bias)]
        chunk = _chunk_rows(x2, [layer.out_dim for layer in layers])
        chunk = max(group, chunk - chunk % group)
        return _FusedMLP.apply(x2, self.activation, chunk, *params)

    def _plain(self, x: Tensor) -> Tensor:
        """Plain-autograd reference forward x [..., in] -> [..., out] (tests, silu)."""
        act = activation_fn(self.activation)
        for i, layer in enumerate(self.linears):
            x = x @ layer.weight + layer.bias
            if i < len(self.layers) - 1:
                x = act(x)
        return x

    @property
    def linears(self) -> list[Linear]:
        """The Linear layers, typed (``self.layers`` is an nn.ModuleList of them)."""
        return cast("list[Linear]", self.layers)


class EnsembleLinear(nn.Module):
    """E independent Linear layers, stacked: x [E, M, in] -> [E, M, out] via one baddbmm."""

    def __init__(
        self,
        num_heads: int,
        in_dim: int,
        out_dim: int,
        *,
        generator: torch.Generator,
        gain: float | None = 1.0,
    ) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_heads, in_dim, out_dim))
        self.bias = nn.Parameter(torch.zeros(num_heads, 1, out_dim))
        if gain is None:  # PyTorch default nn.Linear init, per head
            default_linear_init_(self.weight, self.bias, generator)
        else:
            for e in range(num_heads):
                orthogonal_(self.weight.data[e], gain, generator)

    def forward(self, x: Tensor) -> Tensor:
        """x [E, M, in] -> [E, M, out]."""
        return torch.baddbmm(self.bias, x, self.weight)


LN_EPS = 1e-5  # nn.functional.layer_norm's default epsilon


class _CriticInput(torch.autograd.Function):
    """The Critic heads' input block: tanh(LayerNorm(x @ W_e + b_e) * ln_w_e + ln_b_e), all heads.

    forward(x [M, in], weight [E, in, u], bias [E, 1, u], ln_w [E, 1, u], ln_b [E, 1, u])
    -> [E, M, u]. One [M, in] x [in, E*u] matmul for every head (the input is shared), then
    bias, LayerNorm (biased variance, eps 1e-5 inside the square root, as
    ``F.layer_norm``), affine and tanh per row in one native pass (``native.try_critic_in_fwd``)
    or the same formulas in PyTorch ops. The backward recovers tanh' from the output and
    applies the LayerNorm backward from the saved xhat and 1/std: one pass per row instead of
    autograd's ~10 ops over [E, M, u], and gradients only for the inputs that need them.
    """

    @staticmethod
    def forward(ctx, x, weight, bias, ln_w, ln_b):  # type: ignore[override]
        e, d_in, u = weight.shape
        m = x.shape[0]
        w_cat = weight.permute(1, 0, 2).reshape(d_in, e * u)
        y = torch.mm(x, w_cat)  # [M, E*u]
        need_grad = any(ctx.needs_input_grad)
        out = y.new_empty(e, m, u)
        xhat = y.new_empty(e, m, u) if need_grad else None
        rstd = y.new_empty(e, m) if need_grad else None
        b2, w2, lb2 = (t.reshape(e, u).contiguous() for t in (bias, ln_w, ln_b))
        if not native.try_critic_in_fwd(y, b2, w2, lb2, LN_EPS, out, xhat, rstd):
            v = y.view(m, e, u).permute(1, 0, 2) + bias  # [E, M, u]
            mean = v.mean(-1, keepdim=True)
            c = v - mean
            r = torch.rsqrt(c.square().mean(-1, keepdim=True) + LN_EPS)
            xh = c * r
            torch.tanh(torch.addcmul(ln_b, xh, ln_w), out=out)
            if need_grad:
                xhat.copy_(xh)
                rstd.copy_(r.squeeze(-1))
        if need_grad:
            ctx.save_for_backward(x, w_cat, out, xhat, rstd, w2)
        return out

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        x, w_cat, t, xhat, rstd, lnw = ctx.saved_tensors
        e, m, u = t.shape
        need = ctx.needs_input_grad
        g = grad.contiguous()
        gy = g.new_empty(m, e * u)
        db, dlw, dlb = (g.new_empty(e, u) for _ in range(3))
        if not native.try_critic_in_bwd(g, t, xhat, rstd, lnw, gy, db, dlw, dlb):
            a = g * (1.0 - t.square())  # through tanh, from its output
            dlw.copy_((a * xhat).sum(1))
            dlb.copy_(a.sum(1))
            gx = a * lnw[:, None]
            gv = rstd[..., None] * (
                gx - gx.mean(-1, keepdim=True) - xhat * (gx * xhat).mean(-1, keepdim=True)
            )
            db.copy_(gv.sum(1))
            gy.view(m, e, u).copy_(gv.permute(1, 0, 2))
        gx_in = torch.mm(gy, w_cat.T) if need[0] else None
        gw = torch.mm(x.T, gy).view(-1, e, u).permute(1, 0, 2) if need[1] else None
        return (
            gx_in,
            gw,
            db.view(e, 1, u) if need[2] else None,
            dlw.view(e, 1, u) if need[3] else None,
            dlb.view(e, 1, u) if need[4] else None,
        )


class _EnsembleLinearELU(torch.autograd.Function):
    """ELU(x @ W + b) for stacked heads: x [E, M, in], W [E, in, out], b [E, 1, out].

    The bias and ELU go in place on the bmm output in one pass (``native.bias_elu_``), instead
    of baddbmm's broadcast copy of the bias, its beta=1 GEMM and an out-of-place ELU; the
    backward recovers ELU' from the output and computes only the gradients that are needed.
    """

    @staticmethod
    def forward(ctx, x, weight, bias):  # type: ignore[override]
        y = native.bias_elu_(torch.bmm(x, weight), bias)
        ctx.save_for_backward(x, weight, y)
        return y

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        x, weight, y = ctx.saved_tensors
        need = ctx.needs_input_grad
        gp = _mul_act_grad("elu", grad.contiguous(), y)
        return (
            torch.bmm(gp, weight.transpose(1, 2)) if need[0] else None,
            torch.bmm(x.transpose(1, 2), gp) if need[1] else None,
            gp.sum(1, keepdim=True) if need[2] else None,
        )


class Critic(nn.Module):
    """E independent Critic heads (algorithm.md §1.1): R = Critic(E=1), twin Q = Critic(E=2).

    Head: Linear(in, u) (default init) -> LayerNorm(u) -> Tanh -> MLP(u -> u ... -> 1, ELU),
    the MLP's last Linear orthogonal with gain 0.01. ``num_layers`` counts all Linear layers of
    a head (Table 2: 5 = 1 + 4).
    """

    def __init__(
        self,
        in_dim: int,
        hidden_dim: int,
        num_layers: int,
        num_heads: int,
        activation: str,
        *,
        generator: torch.Generator,
    ) -> None:
        super().__init__()
        if num_layers < 2:
            raise ValueError(f"a Critic head needs >= 2 Linear layers (got {num_layers})")
        self.num_heads, self.hidden_dim = num_heads, hidden_dim
        # All heads' first layers in one [in, E*u] matmul (the input is shared).
        self.first = EnsembleLinear(num_heads, in_dim, hidden_dim, generator=generator, gain=None)
        self.ln_weight = nn.Parameter(torch.ones(num_heads, 1, hidden_dim))
        self.ln_bias = nn.Parameter(torch.zeros(num_heads, 1, hidden_dim))
        dims = [hidden_dim] * (num_layers - 1) + [1]
        self.layers = nn.ModuleList(
            EnsembleLinear(
                num_heads,
                dims[i],
                dims[i + 1],
                generator=generator,
                gain=0.01 if i == num_layers - 2 else 1.0,
            )
            for i in range(num_layers - 1)
        )
        self.act, self.activation = activation_fn(activation), activation

    def forward(self, x: Tensor) -> Tensor:
        """x [..., in] -> [E, ...] (one scalar per head)."""
        if not fused_enabled():
            return self._plain(x)
        lead = x.shape[:-1]
        x2 = x.reshape(-1, x.shape[-1])
        e = self.num_heads
        h = _CriticInput.apply(
            x2, self.first.weight, self.first.bias, self.ln_weight, self.ln_bias
        )  # [E, M, u]
        layers = list(self.layers)
        for layer in layers[:-1]:
            if self.activation == "elu":
                h = _EnsembleLinearELU.apply(h, layer.weight, layer.bias)
            else:
                h = self.act(layer(h))
        h = layers[-1](h)
        return h.squeeze(-1).view(e, *lead)

    def _plain(self, x: Tensor) -> Tensor:
        """Plain-autograd reference of :meth:`forward` (tests)."""
        lead = x.shape[:-1]
        x2 = x.reshape(-1, x.shape[-1])
        h = torch.matmul(x2, self.first.weight) + self.first.bias  # [E, M, u]
        h = nn.functional.layer_norm(h, (self.hidden_dim,)) * self.ln_weight + self.ln_bias
        h = torch.tanh(h)
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if i < len(self.layers) - 1:
                h = self.act(h)
        return h.squeeze(-1).view(self.num_heads, *lead)
