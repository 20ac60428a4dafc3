"""TanhNormal, the Gaussian-head parameterisation and the Monte-Carlo KL (algorithm.md §1.1).

**TanhNormal(mu, sigma)**: y = tanh(x), x ~ N(mu, sigma), independent over the last dimension
(log-probs are summed over it). ``mode`` = tanh(mu). ``log_prob(y)`` inverts through
atanh(clamp(y, +-0.99999997)) and applies the tanh Jacobian.

**Gaussian head**: an MLP's 2*d outputs split as (m, l): mu = b*tanh(m/b) (b = mean_bound = 5),
sigma = exp(clip(l, lo, hi)) + 1e-4.

**Monte-Carlo KL** ``mc_kl(p, q)``: mean over K reparameterised samples y ~ p of
log p(y) - log q(y), clipped by the caller to +-max_divergence. It is made cheap by two exact
identities:

1. *The Jacobian terms cancel.* With x' = atanh(clamp(y)), log p(y) = log N(x'; mu_p, s_p) -
   log|d tanh/dx|(x') and the same Jacobian appears in log q(y), so
   log p(y) - log q(y) = log N(x'; mu_p, s_p) - log N(x'; mu_q, s_q): the KL is computed on the
   pre-tanh sample *after the clamp round trip* x' = atanh(clamp(tanh(mu_p + s_p*eps))). The
   round trip is kept literally (it saturates |x| at atanh(0.99999997) and carries float
   rounding), so values match an implementation that calls ``log_prob`` on y.
2. *The summand is a quadratic in x'.* Both Gaussian log-densities are quadratics, so the mean
   over the K samples only needs the per-element moments m1 = E[x' - c], m2 = E[(x' - c)^2]
   about c = sg(mu_p):  E[(x' - mu)^2] = m2 + 2(c - mu) m1 + (c - mu)^2.
   :func:`sample_moments` computes them in one pass over the [K, ..., D] samples with a custom
   autograd function whose backward is exact (pathwise through x' = mu + s*eps where the clamp
   is inactive, zero where it is active, as autograd's clamp backward). Nothing of size
   [K, ..., D] is kept for backward. On CPUs with AVX-512 that pass is one native kernel
   (``native.try_round_trip_moments``: the same float32 round trip, its tanh and atanh within
   ~2 ulp, the clamp decisions those of a correctly rounded tanh); elsewhere PyTorch ops.

*The noise of* ``mc_kl``: one 63-bit key drawn from the caller's generator, then the K x ...
standard normals of that key's stream (:func:`kl_noise`): Philox4x32-10, the counter-based
generator of cuRAND and JAX, and Box-Muller, each normal a function of (key, index) alone
(``_native.c`` states the exact definition). The native kernel writes 1.28 M of them in ~1.3 ms
where ``torch.randn`` (mt19937, one thread) took ~7 ms; on GPUs the same stream comes from
PyTorch integer ops (the same 32-bit words, the normals equal to float rounding). Same generator
state -> same key -> same noise. Only a CPU without the native library (no C compiler) draws
other numbers: ``torch.randn`` seeded with the key (:func:`kl_noise`).

The pre-training loss draws *one* [K, ..., D] noise tensor for the skill posterior q and uses
its moments for both KLs that sample from q (KL(q || N(0, I)) and KL(sg q || prior)); see
``losses.py``. ``analytic=True`` offers the closed-form KL of the base Gaussians (the
low-variance equivalent when nothing saturates); the default is Monte-Carlo, as specified.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from skimo_cli.engine import native
from skimo_cli.engine.philox import philox_normal

ATANH_CLAMP = 0.99999997
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def standard_normal(shape: tuple[int, ...], generator: torch.Generator, like: Tensor) -> Tensor:
    """N(0, I) noise of ``shape`` drawn from ``generator`` on *its* device, with the dtype and
    device of ``like``. The loops keep their generators on the model's device (issue 28), so
    the final move is a no-op there; a CPU generator still works for a device tensor.
    """
    eps = torch.randn(shape, generator=generator, dtype=like.dtype, device=generator.device)
    return eps.to(like.device, non_blocking=True)


def draw_key(generator: torch.Generator) -> Tensor:
    """One key in [0, 2^63 - 1) from ``generator``: a 0-dim int64 tensor on its device (not
    read back to the host: on a GPU the Philox stream takes it as a tensor)."""
    return torch.randint(0, 2**63 - 1, (), generator=generator, device=generator.device)


def kl_noise(key: int | Tensor, shape: tuple[int, ...], like: Tensor) -> Tensor:
    """Standard normals [*shape] for ``key`` with the dtype and device of ``like``.

    CPU: ``key``'s Philox stream from the native kernel (module docstring); without the native
    library, ``torch.randn`` from a CPU generator seeded with ``key`` instead (the same
    distribution, other numbers: the stream in integer ops would cost ~10x ``torch.randn`` on a
    CPU). Other devices: the Philox stream in PyTorch ops (:func:`philox_normal`), so a GPU run
    draws the numbers the CPU kernel does.
    """
    if like.device.type == "cpu":
        key = int(key)  # the CPU kernels take the key as a number (a CPU read: no device wait)
        out = torch.empty(shape, dtype=torch.float32)
        if native.try_kl_normal(key, out):
            return out if like.dtype == torch.float32 else out.to(like.dtype)
        seeded = torch.Generator().manual_seed(key)
        return torch.randn(shape, generator=seeded, dtype=like.dtype)
    return philox_normal(key, math.prod(shape), like.device).view(shape).to(like.dtype)


class TanhNormal:
    """y = tanh(x), x ~ N(loc, scale); ``loc``/``scale`` are [..., D], the event dim is D."""

    def __init__(self, loc: Tensor, scale: Tensor) -> None:
        if loc.shape != scale.shape:
            raise ValueError(f"loc {tuple(loc.shape)} and scale {tuple(scale.shape)} differ")
        self.loc, self.scale = loc, scale

    @property
    def mode(self) -> Tensor:
        """tanh(loc) [..., D]."""
        return torch.tanh(self.loc)

    def rsample(self, generator: torch.Generator, sample_shape: tuple[int, ...] = ()) -> Tensor:
        """Reparameterised y = tanh(loc + scale*eps), eps ~ N(0, I): [*sample_shape, ..., D]."""
        return self.transform(
            standard_normal((*sample_shape, *self.loc.shape), generator, self.loc)
        )

    def transform(self, noise: Tensor) -> Tensor:
        """y = tanh(loc + scale*noise) for given noise [..., D] (an rsample with its noise)."""
        return torch.tanh(torch.addcmul(self.loc, self.scale, noise))

    def sample(self, generator: torch.Generator, sample_shape: tuple[int, ...] = ()) -> Tensor:
        """Like :meth:`rsample` without gradient."""
        with torch.no_grad():
            return self.rsample(generator, sample_shape)

    def base_log_prob(self, x: Tensor) -> Tensor:
        """log N(x; loc, scale) summed over D: x [..., D] -> [...]."""
        u = (x - self.loc) / self.scale
        return (-0.5 * u.square() - torch.log(self.scale) - _HALF_LOG_2PI).sum(-1)

    def log_prob(self, y: Tensor) -> Tensor:
        """log p(y) summed over D: y [..., D] -> [...], through atanh(clamp(y, +-0.99999997))."""
        x = torch.atanh(torch.clamp(y, -ATANH_CLAMP, ATANH_CLAMP))
        # log|d tanh(x)/dx| = log(1 - tanh(x)^2) = 2(log 2 - x - softplus(-2x)), stable in x.
        log_det = 2.0 * (math.log(2.0) - x - torch.nn.functional.softplus(-2.0 * x))
        return self.base_log_prob(x) - log_det.sum(-1)

    def entropy(self) -> Tensor:
        """Gaussian entropy of the base distribution (the spec's approximation): [...]."""
        return (torch.log(self.scale) + 0.5 + _HALF_LOG_2PI).sum(-1)

    def detach(self) -> TanhNormal:
        return TanhNormal(self.loc.detach(), self.scale.detach())

    def __repr__(self) -> str:
        return f"TanhNormal(shape={tuple(self.loc.shape)})"


def gaussian_head(
    raw: Tensor, mean_bound: float, log_std_min: float, log_std_max: float
) -> TanhNormal:
    """raw [..., 2D] = (m, l) -> TanhNormal(b*tanh(m/b), exp(clip(l, lo, hi)) + 1e-4) over D."""
    m, log_std = raw.chunk(2, dim=-1)
    loc = mean_bound * torch.tanh(m / mean_bound)
    scale = torch.exp(torch.clamp(log_std, log_std_min, log_std_max)) + 1e-4
    return TanhNormal(loc, scale)


def standard_tanh_normal(like: Tensor) -> TanhNormal:
    """TanhNormal(0, I) with the shape, dtype and device of ``like`` [..., D]."""
    return TanhNormal(torch.zeros_like(like), torch.ones_like(like))


# ------------------------------------------------------------------------------------------------
# Moments of the round-tripped samples


class SampleMoments(NamedTuple):
    """Per-element moments of K round-tripped samples x' of a TanhNormal, about ``center``.

    center = sg(loc), m1 = mean_k (x'_k - center), m2 = mean_k (x'_k - center)^2; all [..., D].
    """

    center: Tensor
    m1: Tensor
    m2: Tensor

    def detach(self) -> SampleMoments:
        return SampleMoments(self.center, self.m1.detach(), self.m2.detach())

    def second_moment_about(self, mu: Tensor) -> Tensor:
        """E[(x' - mu)^2] = m2 + 2(c - mu) m1 + (c - mu)^2, differentiable in mu: [..., D]."""
        delta = self.center - mu
        return self.m2 + 2.0 * delta * self.m1 + delta.square()


def round_trip(x: Tensor) -> Tensor:
    """x' = atanh(clamp(tanh(x), +-0.99999997)): what ``log_prob(tanh(x))`` inverts to."""
    return torch.atanh(torch.clamp(torch.tanh(x), -ATANH_CLAMP, ATANH_CLAMP))


# Below this |x| no float32/float64 sample reaches |tanh x| >= ATANH_CLAMP (fp32: x ~ 8.3).
_SAFE_ABS_X = 8.0
# Samples per pass: a [chunk, ..., D] slab of ~1 MiB stays in cache through all the passes.
_CHUNK_ELEMS = 1 << 19


class _RoundTripMoments(torch.autograd.Function):
    """(loc [..., D], scale [..., D], noise [K, ..., D], center [..., D]) -> (m1, m2) [..., D].

    x = loc + scale*noise, x' = atanh(clamp(tanh(x))), d = x' - center, m1 = E_k d, m2 = E_k d^2.
    dx'/dx = mask = [|tanh x| <= clamp] (exactly, where autograd gives (1-y^2)/(1-y^2)).
    Backward needs only four [..., D] statistics, computed in forward:
    n0 = E mask, n1 = E mask*eps, n2 = E mask*d, n3 = E mask*eps*d.
    The K samples are processed in slabs of a few samples (each slab stays in cache for all
    its passes; per-slab sums are reduced at the end). When |loc| + scale * max|noise| < 8
    nothing can clamp (mask = 1): the clamp and mask passes are skipped, with the same numbers.
    """

    @staticmethod
    def forward(ctx, loc: Tensor, scale: Tensor, noise: Tensor, center: Tensor):  # type: ignore[override]
        need_grad = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]
        k = noise.shape[0]
        stats = native.try_round_trip_moments(loc, scale, noise, center, need_grad)
        if stats is not None:  # one native pass (engine/native.py), same quantities
            if need_grad:
                ctx.save_for_backward(*stats[2:])
            # own storage for the outputs: an in-place op on them must not touch the saved rows
            return stats[0].clone(), stats[1].clone()
        lo, hi = torch.aminmax(noise)
        bound = loc.abs() + scale * torch.maximum(-lo, hi)
        masked = bool(bound.max() >= _SAFE_ABS_X) if bound.numel() else False
        slab = max(1, min(k, _CHUNK_ELEMS // max(1, loc.numel())))
        starts = range(0, k, slab)
        names = ("m1", "m2", "n0", "n1", "n2", "n3") if need_grad else ("m1", "m2")
        part = {n: loc.new_empty(len(starts), *loc.shape) for n in names}
        for c, k0 in enumerate(starts):
            eps = noise[k0 : k0 + slab]
            y = torch.addcmul(loc, scale, eps).tanh_()  # [slab, ..., D]
            if masked:
                mask = y.abs().le_(ATANH_CLAMP) if need_grad else None  # 1.0: clamp inactive
                y.clamp_(-ATANH_CLAMP, ATANH_CLAMP)
            d = y.atanh_().sub_(center)  # x' - c, in place
            torch.sum(d, 0, out=part["m1"][c])
            if need_grad:
                if masked:
                    assert mask is not None
                    torch.sum(mask, 0, out=part["n0"][c])
                    md = mask * d
                    torch.sum(md, 0, out=part["n2"][c])
                    torch.sum(md.mul_(eps), 0, out=part["n3"][c])
                    torch.sum(mask.mul_(eps), 0, out=part["n1"][c])
                else:
                    torch.sum(eps, 0, out=part["n1"][c])
                    torch.sum(d * eps, 0, out=part["n3"][c])
            torch.sum(d.square_(), 0, out=part["m2"][c])
        mean = {n: t.sum(0).div_(k) for n, t in part.items()}
        if need_grad:
            if not masked:  # mask = 1: n0 = 1, n2 = m1
                mean["n0"], mean["n2"] = torch.ones_like(mean["m1"]), mean["m1"]
            ctx.save_for_backward(mean["n0"], mean["n1"], mean["n2"], mean["n3"])
        return mean["m1"], mean["m2"]

    @staticmethod
    def backward(ctx, g1: Tensor | None, g2: Tensor | None):  # type: ignore[override]
        n0, n1, n2, n3 = ctx.saved_tensors
        g1 = torch.zeros_like(n0) if g1 is None else g1
        g2 = torch.zeros_like(n0) if g2 is None else g2
        # dm1/dx'_k = 1/K, dm2/dx'_k = 2 d_k / K;  dx'_k/dloc = mask_k, dx'_k/dscale = mask_k eps_k
        grad_loc = g1 * n0 + 2.0 * g2 * n2 if ctx.needs_input_grad[0] else None
        grad_scale = g1 * n1 + 2.0 * g2 * n3 if ctx.needs_input_grad[1] else None
        return grad_loc, grad_scale, None, None


def sample_moments(p: TanhNormal, noise: Tensor) -> SampleMoments:
    """Moments of x' = round_trip(p.loc + p.scale*noise) over the K noise draws.

    noise [K, ..., D] ~ N(0, I) (the reparameterisation noise); gradients flow to p.loc and
    p.scale pathwise, as with ``p.rsample``.
    """
    if noise.shape[1:] != p.loc.shape:
        raise ValueError(f"noise {tuple(noise.shape)} must be [K, *{tuple(p.loc.shape)}]")
    center = p.loc.detach()
    m1, m2 = _RoundTripMoments.apply(p.loc, p.scale, noise, center)
    return SampleMoments(center, m1, m2)


def kl_from_moments(moments: SampleMoments, p: TanhNormal, q: TanhNormal) -> Tensor:
    """Monte-Carlo KL(p || q) from the moments of p's samples: [...] (summed over D).

    mean_k [log p(y_k) - log q(y_k)] = sum_D [ -E(x'-mu_p)^2 / 2s_p^2 - log s_p
                                              + E(x'-mu_q)^2 / 2s_q^2 + log s_q ]
    (the tanh Jacobians and the 2*pi constants cancel). ``moments`` must come from p's samples;
    detach them (and p) for a KL whose samples carry no gradient.
    """
    ep = moments.second_moment_about(p.loc)
    eq = moments.second_moment_about(q.loc)
    per_dim = (
        0.5 * eq / q.scale.square()
        - 0.5 * ep / p.scale.square()
        + torch.log(q.scale)
        - torch.log(p.scale)
    )
    return per_dim.sum(-1)


def analytic_kl(p: TanhNormal, q: TanhNormal) -> Tensor:
    """Closed-form KL(N(mu_p, s_p) || N(mu_q, s_q)) of the base Gaussians, summed over D: [...]."""
    var_ratio = (p.scale / q.scale).square()
    t = ((p.loc - q.loc) / q.scale).square()
    return 0.5 * (var_ratio + t - 1.0 - torch.log(var_ratio)).sum(-1)


def mc_kl(
    p: TanhNormal,
    q: TanhNormal,
    num_samples: int,
    generator: torch.Generator,
    *,
    max_divergence: float | None = None,
    analytic: bool = False,
) -> Tensor:
    """KL(p || q) between TanhNormals: [...] (summed over D), optionally clipped to +-max.

    Monte-Carlo with ``num_samples`` reparameterised samples from p (gradients flow through the
    samples; their noise is :func:`kl_noise` of one :func:`draw_key` from ``generator``), or
    the base-Gaussian closed form with ``analytic=True`` (draws nothing).
    """
    if analytic:
        kl = analytic_kl(p, q)
    else:  # one key from the generator, then its stream (module docstring)
        noise = kl_noise(draw_key(generator), (num_samples, *p.loc.shape), p.loc)
        kl = kl_from_moments(sample_moments(p, noise), p, q)
    if max_divergence is not None:
        kl = torch.clamp(kl, -max_divergence, max_divergence)
    return kl
