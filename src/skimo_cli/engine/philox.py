"""The KL noise stream in PyTorch integer ops: Philox4x32-10 and Box-Muller.

The definition the native kernel (``_native.c``, ``skimo_kl_normal``) implements, and what
:func:`skimo_cli.engine.distributions.kl_noise` draws on a GPU. A module of its own so that
the native library's self-check and the distributions import it without importing each other.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

_PHILOX_M = (0xD2511F53, 0xCD9E8D57)
_PHILOX_W = (0x9E3779B9, 0xBB67AE85)
_M32 = 0xFFFFFFFF


def _philox_words(key: int | Tensor, blocks: int, device: torch.device) -> list[Tensor]:
    """Philox4x32-10 of counters (b, 0, 0, 0), b < blocks, with PyTorch int64 ops: the four
    32-bit words [blocks] each. int64 products of two 32-bit values wrap modulo 2^64, so their
    low and high halves are exact after masking."""
    b = torch.arange(blocks, dtype=torch.int64, device=device)
    c0, c1 = b & _M32, b >> 32
    c2, c3 = torch.zeros_like(b), torch.zeros_like(b)
    k0, k1 = key & _M32, key >> 32
    for _ in range(10):
        p0, p1 = c0 * _PHILOX_M[0], c2 * _PHILOX_M[1]
        h0, l0 = (p0 >> 32) & _M32, p0 & _M32
        h1, l1 = (p1 >> 32) & _M32, p1 & _M32
        c0, c1, c2, c3 = h1 ^ c1 ^ k0, l1, h0 ^ c3 ^ k1, l0
        k0, k1 = (k0 + _PHILOX_W[0]) & _M32, (k1 + _PHILOX_W[1]) & _M32
    return [c0, c1, c2, c3]


def _box_muller(a: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
    """rho cos(theta), rho sin(theta) from two 32-bit words (as in _native.c)."""
    u1 = ((a >> 8) + 1).to(torch.float32) * 2.0**-24  # (0, 1]
    u2 = (c >> 8).to(torch.float32) * 2.0**-24  # [0, 1)
    rho = torch.sqrt(-2.0 * torch.log(u1))
    theta = (2.0 * math.pi) * u2
    return rho * torch.cos(theta), rho * torch.sin(theta)


def philox_normal(key: int | Tensor, n: int, device: torch.device | str) -> Tensor:
    """The first ``n`` normals of ``key``'s stream in PyTorch integer ops, float32 [n] on
    ``device`` (``key``: a number, or a 0-dim int64 tensor on ``device``, read on the device): normal 64 g + 16 j + l comes from Philox block 16 g + l, its words (r0, r1) for
    j = 0, 1 (cos, sin) and (r2, r3) for j = 2, 3 (the definition in ``_native.c``)."""
    groups = -(-n // 64)
    r = [w.view(groups, 16) for w in _philox_words(key, 16 * groups, torch.device(device))]
    z0, z1 = _box_muller(r[0], r[1])
    z2, z3 = _box_muller(r[2], r[3])
    return torch.stack([z0, z1, z2, z3], dim=1).reshape(-1)[:n]  # [G, 4, 16] -> n order
